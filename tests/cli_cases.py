"""Hostile and clumsy input for every `fo` option that takes a number or a path.

One table, used by ``tests/test_cli_inputs.py`` (in process, each case must be
refused in one line naming the option) and by ``bench/hostile.py`` (each case
in its own process, counted: clear errors, tracebacks, hangs, silently
accepted, data lost). Placeholders in an argv, filled by :func:`make_sandbox`:

    {dir}      an existing directory holding a file (a rename or write shows)
    {file}     an existing regular file with content to keep
    {missing}  a path under a directory that does not exist
    {spec}     a valid one-shape table spec (so only the bad option is wrong)
    {long}     a socket path longer than a Unix socket allows
    {fifo}     a named pipe: a path that is not a regular file (like /dev/full, but
               in the sandbox: unfixed code run as root replaces what it is given)

``/proc/...`` stands for a directory nobody (root included) can write in.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Case:
    """One bad invocation: ``fo ARGV...``; the error must name ``option``."""

    argv: tuple[str, ...]
    option: str

    @property
    def name(self) -> str:
        return " ".join(self.argv)


def _cases(option: str, prefix: str, *values: str, suffix: str = "") -> list[Case]:
    """``fo PREFIX [OPTION] VALUE SUFFIX`` for each value (OPTION unless PREFIX ends with it
    or with ``-o``, or OPTION is a positional argument)."""
    head, tail = prefix.split(), suffix.split()
    if option.startswith("-") and head[-1] not in (option, "-o"):
        head.append(option)
    return [Case((*head, v, *tail), option) for v in values]


NUMBERS = ("nan", "inf", "-inf", "1e308", "", "x")
DURATIONS = ("nan", "inf", "-1", "0")

CASES: list[Case] = [
    # fo solve shape
    *_cases("--sphere", "solve shape", *NUMBERS),
    *_cases("--cylinder", "solve shape", "nan", "-1e308"),
    Case(("solve", "shape", "--paraboloid", "nan", "1"), "--paraboloid"),
    Case(("solve", "shape", "--paraboloid", "1", "inf"), "--paraboloid"),
    *_cases("--ko", "solve shape --sphere 3", "nan", "-1", "inf"),
    *_cases("--kp", "solve shape --sphere 3", "nan", "0", "-1"),
    # fo solve table
    *_cases("spec", "solve table", "{missing}", "{dir}", "", suffix="-o {dir}/new.fot"),
    *_cases("--output", "solve table {spec} -o", "{dir}", "{fifo}", "{missing}",
            "/proc/new.fot", ""),
    *_cases("--workers", "solve table {spec} -o {dir}/new.fot", "0", "-3", "nan"),
    *_cases("--plot", "solve table {spec} -o {dir}/new.fot", "{dir}", "{missing}"),
    # fo dbc
    *_cases("--axes", "dbc", "99", "0", "-1", "nan"),
    *_cases("--boards", "dbc", "0", "200", "-1"),
    *_cases("--output", "dbc -o", "{dir}", "{fifo}", "{missing}", "/proc/fo.dbc", ""),
    # fo protocol
    *_cases("--docs", "protocol", "{dir}", "{fifo}", "{missing}", "/proc/protocol.md"),
    # fo emulate
    *_cases("--sync-hz", "emulate --serial", "1e9", "nan", "inf", "-1", "0.001"),
    *_cases("--duration", "emulate --serial", *DURATIONS),
    *_cases("--boards", "emulate --serial", "0", "128", "nan"),
    *_cases("--axes", "emulate --serial", "0", "11"),
    *_cases("--seed", "emulate --serial", "-1", "1e3"),
    *_cases("--spin-us", "emulate --serial", "-1", "nan", "1e6"),
    *_cases("--truth", "emulate --serial --duration 1", "{dir}", "{missing}", "{fifo}"),
    *_cases("--plant", "emulate --serial --duration 1", "{missing}", "{dir}"),
    *_cases("--scenario", "emulate --serial --duration 1", "{missing}", "{dir}"),
    *_cases("--bitrate", "emulate --can virtual/fo --duration 1", "0", "-1", "1e12"),
    *_cases("--data-bitrate", "emulate --can virtual/fo --fd --duration 1", "0"),
    # fo monitor
    *_cases("--count", "monitor emu://", "-5", "0", "nan"),
    *_cases("--duration", "monitor emu://", *DURATIONS),
    *_cases("--board", "monitor emu:// --count 1", "0", "-1"),
    *_cases("--replay", "monitor", "{missing}", "{dir}"),
    *_cases("--plant", "emulate --serial --duration 1", "{fifo}"),
    *_cases("--config", "daemon --link emu://", "{fifo}"),
    *_cases("--log", "monitor emu:// --count 1", "{dir}", "{missing}"),
    *_cases("link", "monitor --count 1", "emu://?seed=1&seed=2", "emu://?realtime=yes",
            "emu://?sync_hz=nan", "emu://?seed=-1", "emu://?axes=99"),
    # fo daemon (+ the real-time options it takes)
    *_cases("--shape-hz", "daemon --link emu://", "nan", "-1", "inf", "1e9"),
    *_cases("--socket", "daemon --link emu://", "{dir}", "{long}"),
    *_cases("--telemetry", "daemon --link emu://", "{file}", "/proc/telemetry"),
    *_cases("--config", "daemon --link emu://", "{missing}", "{dir}"),
    *_cases("--calibration", "daemon --link emu://", "{missing}", "{dir}"),
    *_cases("--tables", "daemon --link emu://", "{missing}", "{file}"),
    *_cases("--link", "daemon --link", "emu://?seed=1&seed=2", "emu://?realtime=yes",
            "emu://?boards=0"),
    *_cases("--rt-priority", "daemon --link emu://", "nan", "0", "100"),
    *_cases("--cpus", "daemon --link emu://", "-1", "x"),
    # fo ctl (no daemon needed: refused before connecting)
    *_cases("--timeout", "ctl", *DURATIONS, suffix="status"),
    Case(("ctl", "goto", "--angles", "0,nan,0"), "--angles"),
    Case(("ctl", "goto", "--angles", "inf"), "--angles"),
    Case(("ctl", "goto", "--surface", "sphere:rho=nan"), "--surface"),
    *_cases("--duration", "ctl goto flat", "nan", "-1", "inf"),
    *_cases("--entry", "ctl goto", "-1", "nan"),
    *_cases("--stiffness", "ctl render dome", "nan", "0", "-5", "inf"),
    *_cases("--damping", "ctl render dome --stiffness 300", "nan", "-1"),
    *_cases("--dwell", "ctl play flat", "nan", "-1"),
    *_cases("--duration", "ctl play flat", "nan"),
    *_cases("--rate", "ctl stream", "0", "nan", "-1", suffix="-"),
    *_cases("file", "ctl stream", "{missing}", "{dir}"),
    *_cases("--token-file", "ctl --tcp 127.0.0.1:9", "{missing}", "{dir}", suffix="status"),
    *_cases("--tcp", "ctl", "127.0.0.1:99999", "127.0.0.1:-1", suffix="status"),
    *_cases("--kp", "ctl set-gains", "nan", "1,inf"),
    *_cases("--kd", "ctl set-gains", "-inf"),
    *_cases("--count", "ctl subscribe", "-1"),
    *_cases("--rate", "ctl subscribe", "nan", "0"),
    *_cases("--rate", "ctl watch", "inf"),
    # fo demo
    *_cases("--seed", "demo", "-1"),
    *_cases("--stiffness", "demo --touch", "nan", "0", "-1", "inf"),
    *_cases("--sync-hz", "demo", "nan", "0", "-5", "1e9"),
    *_cases("--link", "demo", "ftp", "slcan"),
    *_cases("--out", "demo", "{file}", "/proc/demo", "{fifo}"),
    *_cases("--degraded", "demo", "sometimes", ""),
    # fo calibrate
    *_cases("--output", "calibrate all --link emu:// -y --axes 0 -o", "{dir}", "{fifo}",
            "{missing}"),
    *_cases("--parallel", "calibrate all --link emu:// -y --axes 0 --parallel", "0", "-1", "nan"),
    *_cases("--record", "calibrate all --link emu:// -y --axes 0 --record", "{file}"),
    *_cases("--link", "calibrate check -y --link", "emu://?seed=1&seed=2",
            "emu://?realtime=yes", "serial://relative"),
    *_cases("dir", "calibrate fit", "{missing}", "{file}"),
    *_cases("--output", "calibrate check --link emu:// -y --axes 0 -o", "{file}"),
    *_cases("--output", "calibrate cable --link emu:// -y --axes 0 -o", "{file}"),
    *_cases("--axes", "calibrate zero --link emu:// -y --axes", "24", "x", suffix="-o {file}"),
    *_cases("--daemon", "monitor --daemon", "{missing}", "{dir}", "{long}"),
    # fo params, fo telemetry, fo emulate-ctl
    *_cases("--board", "params list emu://", "0", "128", "nan"),
    *_cases("--axis", "params get emu:// current_limit_a", "-1", "x"),
    *_cases("--timeout", "params list emu://", *DURATIONS),
    *_cases("link", "params list", "emu://?seed=1&seed=2", "emu://?realtime=yes"),
    *_cases("DIR", "telemetry", "{missing}", "{file}"),
    *_cases("--plot", "telemetry {dir}", "{dir}", "{missing}", "/proc/t.png"),
    *_cases("--export", "telemetry {dir}", "{dir}", "{fifo}", "{missing}"),
    *_cases("--timeout", "emulate-ctl {dir}/ctl.sock", *DURATIONS, suffix="help"),
]

SPEC = """version = 1
description = "one shape"

[[shape]]
name = "bowl"
kind = "sphere"
rho = 3.0
ko = 0.05
"""
KEPT = b"data that must survive\n"


def make_sandbox(root: Path) -> dict[str, str]:
    """Create the placeholder files under ``root``; return the placeholder values."""
    (root / "adir").mkdir()
    (root / "adir" / "inside.txt").write_bytes(KEPT)
    (root / "kept.txt").write_bytes(KEPT)
    (root / "spec.toml").write_text(SPEC)
    os.mkfifo(root / "pipe")
    return {
        "dir": str(root / "adir"),
        "file": str(root / "kept.txt"),
        "missing": str(root / "no" / "such" / "file"),
        "spec": str(root / "spec.toml"),
        "long": str(root / ("s" * 120) / "daemon.sock"),
        "fifo": str(root / "pipe"),
    }


def fill(case: Case, values: dict[str, str]) -> list[str]:
    """The argv of ``case`` with its placeholders filled."""
    return [arg.format(**values) for arg in case.argv]


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` and its content (None unless a regular file)."""
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(root.rglob("*"))}
