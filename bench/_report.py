"""Shared output of the benchmarks: a readable table, or one JSON object with --json."""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from typing import Any

from rich.console import Console
from rich.table import Table

from fo_firmware_host import strict_json


def parser(description: str) -> argparse.ArgumentParser:
    """An argument parser with the common --json flag."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    return p


def emit(title: str, figures: dict[str, Any], rows: list[tuple[str, str, str, str]], *,
         as_json: bool) -> None:
    """Print ``figures`` as JSON, or ``rows`` (figure, value, target, verdict) as a table."""
    if as_json:
        print(strict_json.dumps({"machine": platform.processor() or platform.machine(), **figures}))
        return
    table = Table(title=title)
    for column in ("figure", "value", "target", "verdict"):
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    Console().print(table)


def verdict(ok: bool) -> str:
    """'met' or 'MISSED'."""
    return "met" if ok else "MISSED"


def run_child(script: str, args: list[str], timeout: float) -> dict[str, Any]:
    """Run ``script`` with ``args`` in a fresh interpreter; the JSON object it printed."""
    out = subprocess.run([sys.executable, script, *args], capture_output=True, text=True,
                         timeout=timeout, check=True)
    return dict(json.loads(out.stdout))


def load_row(before: tuple[float, float, float]) -> tuple[str, str, str, str]:
    """The table row of the 1-minute load average before the run and now."""
    return ("load average before / after", f"{before[0]:.2f} / {os.getloadavg()[0]:.2f}",
            "-", "-")
