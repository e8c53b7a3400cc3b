"""The `fo` entry point: lazy subcommand imports, usage errors, --version, strict JSON."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import pkgutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import tools
from fo_firmware_host import strict_json
from tools import cli

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("cantools", "casadi", "matplotlib", "numpy", "scipy", "dask")


def _modules_after(code: str) -> list[str]:
    """The heavy packages a fresh interpreter has imported after running ``code``."""
    probe = f"import sys\n{code}\nprint(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                         text=True, timeout=60, check=True)
    return out.stdout.split()


def test_help_imports_no_heavy_package() -> None:
    assert _modules_after("import tools.cli") == []
    assert _modules_after("import tools.cli; tools.cli.build_parser('')") == []


def test_ctl_imports_no_heavy_package() -> None:
    code = "import tools.cli; tools.cli.build_parser('ctl').parse_args(['ctl', 'status'])"
    assert _modules_after(code) == []


def _strict(text: str) -> Any:
    def refuse(name: str) -> None:
        raise ValueError(f"non-strict JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def test_table_matches_the_modules() -> None:
    """Every module with ``register`` is listed, under the names and help it registers."""
    registering = {
        f"tools.{m.name}" for m in pkgutil.iter_modules(tools.__path__)
        if hasattr(importlib.import_module(f"tools.{m.name}"), "register")
    }
    assert registering == {module for module, _ in cli.COMMANDS.values()}
    for name, (module, help_text) in cli.COMMANDS.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        assert [(a.dest, a.help) for a in sub._choices_actions] == [(name, help_text)]


def test_no_arguments_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert "usage: fo" in capsys.readouterr().err


def test_unknown_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["no-such-command"]) == 2
    assert "invalid choice: 'no-such-command'" in capsys.readouterr().err


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("fo ")


def test_a_subcommand_still_parses_fully() -> None:
    args = cli.build_parser("dbc").parse_args(["dbc", "--boards", "3"])
    assert args.boards == 3 and callable(args.func)


def test_strict_json_maps_non_finite_to_null() -> None:
    text = strict_json.dumps({"nan": math.nan, "inf": [math.inf, -math.inf],
                              "np": np.float32(1.5), "arr": np.array([1.0, np.nan])})
    assert _strict(text) == {"nan": None, "inf": [None, None], "np": 1.5, "arr": [1.0, None]}


def test_infeasible_solve_prints_strict_json(capsys: pytest.CaptureFixture[str]) -> None:
    cli.main(["solve", "shape", "--sphere", "-1000", "--json"])
    out = _strict(capsys.readouterr().out)
    assert out["converged"] is False and out["F"] is None
