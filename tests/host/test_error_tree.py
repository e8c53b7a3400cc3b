"""One exception tree: every FOError subclass is drawn in an error module's docstring,
under its real parent, and every name means one thing."""

from __future__ import annotations

import importlib
import pkgutil
import re
from collections import Counter

import fo_firmware_host
import fo_firmware_host.errors
import hil_mock
import protocol
import protocol.errors
import tools
from protocol.errors import FOError

NODE = re.compile(r"^( *)(?:[| ]*\+-- )?(\w+)")


def _drawn(doc: str) -> dict[str, str]:
    """child -> parent, from an ASCII tree (``+-- Name``, children indented under a parent)."""
    parents: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    for line in doc.splitlines():
        if not re.search(r"\+-- \w|^    FOError", line):
            continue
        match = NODE.match(line)
        assert match is not None
        name = match.group(2)
        column = line.index(name)
        while stack and stack[-1][0] >= column:
            stack.pop()
        if stack:
            parents[name] = stack[-1][1]
        stack.append((column, name))
    return parents


def _subclasses(cls: type) -> set[type]:
    out = set()
    for sub in cls.__subclasses__():
        out |= {sub} | _subclasses(sub)
    return out


def _all_errors() -> set[type]:
    for package in (protocol, fo_firmware_host, hil_mock, tools):
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            importlib.import_module(info.name)
    return {c for c in _subclasses(FOError) if not c.__name__.startswith("_")}


def test_every_error_is_drawn_under_its_parent() -> None:
    drawn = _drawn(protocol.errors.__doc__ or "") | _drawn(fo_firmware_host.errors.__doc__ or "")
    errors = _all_errors()
    for cls in errors:
        assert cls.__name__ in drawn, f"{cls.__module__}.{cls.__name__} is not in the tree"
        assert drawn[cls.__name__] in {b.__name__ for b in cls.__bases__}, (
            f"{cls.__name__} is drawn under {drawn[cls.__name__]}, derives from "
            f"{[b.__name__ for b in cls.__bases__]}")
    assert set(drawn) == {c.__name__ for c in errors}, "the tree draws a class that is gone"


def test_one_name_per_error() -> None:
    names = Counter(c.__name__ for c in _all_errors())
    assert [n for n, k in names.items() if k > 1] == []
