"""`fo emulate` in another process for tests: start it, read its JSON line, stop it."""

from __future__ import annotations

import json
import select
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


@contextmanager
def emulate(*args: str, timeout: float = 60.0) -> Iterator[dict[str, Any]]:
    """``fo emulate --serial --json ARGS``; yields its JSON line; SIGTERM must end it with 0."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--json", *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        if not select.select([proc.stdout], [], [], timeout)[0]:
            raise AssertionError("fo emulate printed nothing in time")
        yield json.loads(proc.stdout.readline())
    finally:
        proc.terminate()
        try:
            assert proc.wait(10) == 0  # SIGTERM ends serving cleanly
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
