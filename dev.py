#!/usr/bin/env python3
"""Set up the project in ./.venv (when missing or stale) and run its main job or its tests.

    python3 dev.py demo   # the whole system on the emulated motor module (extra: plot)
    python3 dev.py test   # lint, type-check and the full test suite (every extra)

Needs only Python >= 3.11 and its venv module. Extra arguments after the
command go to `fo demo` or to pytest.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
STAMP = VENV / ".installed"


def _run(*cmd: str | Path) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


EXTRAS = {"demo": ("plot",), "test": ("test",)}
"""The pip extras each command installs (pyproject.toml; ``test`` includes every other)."""


def ensure_venv(extras: tuple[str, ...]) -> None:
    """Create .venv and install the project with ``extras``, once per pyproject change.

    The stamp records the pyproject hash and the extras installed so far, so
    ``dev.py test`` after ``dev.py demo`` adds the test extras, and the reverse
    installs nothing.
    """
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    done: set[str] = set()
    if STAMP.exists() and (BIN / "fo").exists():
        old_digest, _, old_extras = STAMP.read_text().partition("\n")
        if old_digest == digest:
            done = set(filter(None, old_extras.split(",")))
    wanted = done | set(extras)
    if "test" in done or wanted == done:
        return
    if not (BIN / "python").exists():
        print(f"creating virtual environment in {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    _run(BIN / "python", "-m", "pip", "install", "--quiet", "--upgrade", "pip")
    _run(BIN / "python", "-m", "pip", "install", "--quiet", "-e", f".[{','.join(sorted(wanted))}]")
    STAMP.write_text(digest + "\n" + ",".join(sorted(wanted)))


def main(argv: list[str]) -> int:
    if sys.version_info < (3, 11):  # noqa: UP036 - dev.py may run on an older python3
        print("dev.py: Python >= 3.11 is needed", file=sys.stderr)
        return 2
    if not argv or argv[0] not in ("demo", "test"):
        print(__doc__)
        return 2
    command, rest = argv[0], argv[1:]
    ensure_venv(EXTRAS[command])
    try:
        if command == "demo":
            _run(BIN / "fo", "demo", *rest)
        else:
            _run(BIN / "ruff", "check", ".")
            _run(BIN / "mypy")
            _run(BIN / "python", "-m", "pytest", *rest)
    except subprocess.CalledProcessError as exc:
        return exc.returncode or 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
