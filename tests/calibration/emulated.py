"""``fo emulate --serial`` in its own process, for the real-time tests and bench/calibrate.py.

    with emulator_process(seed=5, faults="stuck=13@0") as url:   # serial:///dev/pts/N
        ...
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def realtime_priority(pid: int, priority: int = 20) -> bool:
    """SCHED_FIFO for process ``pid`` (it blocks on its timerfd between events); False when
    the system refuses."""
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError):
        return False
    return True


@contextmanager
def emulator_process(seed: int, faults: str | None = None, *, realtime: bool = False,
                     start_timeout: float = 30.0) -> Iterator[str]:
    """Start ``fo emulate --serial --json --seed SEED`` (``realtime``: under SCHED_FIFO where
    granted); yield its link URL; terminate it (bounded) afterwards."""
    argv = [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--json",
            "--seed", str(seed)]
    if faults:
        argv += ["--faults", faults]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        if realtime:
            realtime_priority(proc.pid)
        assert proc.stdout is not None
        line = _readline(proc, start_timeout)
        yield str(json.loads(line)["link"])
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def _readline(proc: subprocess.Popen[str], timeout: float) -> str:
    import selectors

    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout):
            raise RuntimeError(f"fo emulate printed no link within {timeout:.0f} s")
    line = proc.stdout.readline()
    if not line:
        raise RuntimeError(f"fo emulate exited ({proc.wait(5)}) before printing its link")
    return line
