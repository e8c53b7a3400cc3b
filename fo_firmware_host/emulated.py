"""The emulated motor module as benches, tests and the demo use it (public helpers).

    proc, info = start_emulator(seed=1, truth=tmp / "truth.json", log=tmp / "emulate.log")
    cal = calibration_from_truth(read_truth(tmp / "truth.json"), info["serials"])
    cfg = daemon_config(tmp, info["link"])          # shipped calibration and table
    ...
    stop_process(proc)

The emulator runs as its own process, ``python -m tools.cli emulate --serial
--json ...`` (real time over a pty, as in the lab); its first stdout line is
the JSON ``info`` (link URL, boards, axes, serials). The ground truth comes
from the JSON file that ``fo emulate --truth FILE`` writes, never from
importing the emulator (``fo_firmware_host`` does not import ``hil_mock``).
See docs/daemon.md ("Running it on the emulated module").
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Protocol

from fo_firmware_host.errors import HostError

if TYPE_CHECKING:
    from fo_firmware_host.calibration.file import Calibration
    from fo_firmware_host.control.axis_model import AxisCalibration
    from fo_firmware_host.daemon.config import DaemonConfig

DEMO_SEED = 1
"""The seed whose shipped calibration (made from the emulator's truth) ships with the package."""
DEMO_TABLE = "demo_shapes.fot"
START_TIMEOUT_S = 60.0
"""How long ``fo emulate`` may take to print its link: ~1 s on a quiet machine; 30 s
was once not enough at load 18 on 2 cores (the imports alone)."""


class EmulatorProcessError(HostError):
    """The emulator process did not start or did not print its link."""


def data_dir() -> Path:
    """The package's data directory (shipped tables, calibrations, example config)."""
    import fo_firmware_host.data

    return Path(fo_firmware_host.data.__file__).resolve().parent


def shipped_calibration(seed: int = DEMO_SEED) -> Path:
    """The calibration file made from the seed's emulator truth (only seed 1 ships)."""
    return data_dir() / f"demo_calibration_seed{seed}.json"


def fo_command(*args: str) -> list[str]:
    """The argv of an ``fo`` subcommand run with this interpreter."""
    return [sys.executable, "-m", "tools.cli", *args]


def read_truth(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ground truth JSON written by ``fo emulate --truth FILE``."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise EmulatorProcessError(f"{p}: cannot read the emulator's truth: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("axes"), list):
        raise EmulatorProcessError(f"{p}: not an emulator truth file (no 'axes' list)")
    return data


class PlantConstants(Protocol):
    """The ground-truth arrays (one value per axis) :func:`base_calibration` reads: the
    shape of ``hil_mock.plant_params.PlantParams``, named here without importing it."""

    enc_offset: Any
    enc_direction: Any
    motor_cpr: Any
    gear_ratio: Any
    joint_radius: Any
    capstan_radius: Any
    kt: Any


def base_calibration(p: PlantConstants) -> AxisCalibration:
    """What the calibration tool gives without motion (mounting and drive constants),
    straight from an in-process emulator's truth: for lockstep control tests and benches."""
    import numpy as np

    from fo_firmware_host.control.axis_model import AxisCalibration

    cal = AxisCalibration()
    cal.zero_offset_counts[:] = p.enc_offset
    cal.direction[:] = p.enc_direction
    cal.motor_counts_per_rad[:] = (
        p.motor_cpr / (2 * np.pi) * p.gear_ratio * (p.joint_radius / p.capstan_radius)
    )
    cal.kt_nm_per_a[:] = p.kt
    cal.gear_ratio[:] = p.gear_ratio
    cal.capstan_radius_m[:] = p.capstan_radius
    return cal.validated()


def truth_errors(truth: dict[str, Any], zero: float, direction: int, backlash: float,
                 coulomb: float) -> dict[str, float]:
    """A calibrated axis against its truth (one ``axes`` entry of ``fo emulate --truth``):
    zero error (counts), direction ok (1/0), backlash and Coulomb relative errors."""
    from fo_firmware_host.calibration.fits import wrap_counts

    return {
        "zero_counts": float(wrap_counts(zero - truth["zero_offset_counts"])),
        "direction_ok": float(direction == truth["direction"]),
        "backlash_rel": backlash / math.radians(truth["backlash_deg"]) - 1.0,
        "coulomb_rel": coulomb / truth["sliding_tension_N"] - 1.0,
    }


def calibration_from_truth(truth: dict[str, Any], serials: Sequence[int]) -> Calibration:
    """A calibration file's content from the emulator's ground truth (``fo emulate --truth``).

    What a perfect `fo calibrate` run would find: zero offsets, directions,
    backlash, the sliding friction as Coulomb force, the drive constants.
    """
    from fo_firmware_host.calibration.file import AxisEntry, Calibration, Drive

    axes = []
    for a in truth["axes"]:
        p = a["params"]
        r_joint, r_drum = p["joint_radius_mm"] * 1e-3, p["capstan_radius_mm"] * 1e-3
        axes.append(AxisEntry(
            int(a["axis"]),
            zero_offset_counts=float(a["zero_offset_counts"]) % 1024.0,
            direction=int(a["direction"]),
            motor_sign=1,
            motor_counts_per_rad=p["motor_encoder_cpr"] / (2 * math.pi) * p["gear_ratio"]
            * r_joint / r_drum,
            backlash_rad=math.radians(a["backlash_deg"]),
            coulomb_pos_n=float(a["sliding_tension_N"]),
            coulomb_neg_n=float(a["sliding_tension_N"]),
            drive=Drive(kt_nm_per_a=p["motor_kt_Nm_per_A"], gear_ratio=p["gear_ratio"],
                        capstan_radius_m=r_drum, pretension_n=float(a["pretension_N"])),
            quality={"source_truth": 1.0},
        ))
    boards = tuple((n + 1, int(s)) for n, s in enumerate(serials))
    return Calibration(boards, tuple(axes), "emulator-truth", "2026-01-01T00:00:00Z")


def start_emulator(seed: int, truth: Path, log: Path, *, sync_hz: float | None = None,
                   extra: Sequence[str] = (), timeout: float = START_TIMEOUT_S,
                   link: str = "serial") -> tuple[subprocess.Popen[str], dict[str, Any]]:
    """``fo emulate --serial --json`` in its own process; its info line once it serves.

    ``extra`` is appended to the command line (``--faults ...``, ``--realtime``).
    ``link``: ``serial`` (the bridge on a pty) or ``slcan`` (classic CAN behind an SLCAN
    adapter on a pty, ``can://slcan/dev/pts/N``). ``sync_hz`` None: the emulator's own
    rate for the link (1 kHz, ``CLASSIC_SYNC_HZ`` on classic CAN). The process dies with
    its parent (Linux ``PR_SET_PDEATHSIG``).
    """
    from fo_firmware_host.daemon.workers import die_with_parent

    if link not in ("serial", "slcan"):
        raise ValueError(f"link {link!r} is not serial or slcan")
    rate = () if sync_hz is None else ("--sync-hz", f"{sync_hz:g}")
    cmd = fo_command("emulate", f"--{link}", "--json", "--seed", str(seed), "--truth", str(truth),
                     *rate, *extra)
    with log.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True,
                                preexec_fn=die_with_parent)
    assert proc.stdout is not None
    info = _first_line(proc, proc.stdout, timeout)
    if info is None:
        stop_process(proc)
        raise EmulatorProcessError(f"fo emulate exited with {proc.returncode} or printed no "
                                   f"link within {timeout:g} s; {log}: {_tail(log)}")
    return proc, info


def _tail(log: Path, lines: int = 5) -> str:
    """The last lines of a log, on one line (it may live in a directory about to go)."""
    try:
        text = log.read_text(errors="replace").strip().splitlines()[-lines:]
    except OSError as exc:
        return f"unreadable ({exc.strerror or exc})"
    return " | ".join(text) or "empty"


@contextlib.contextmanager
def emulator_process(seed: int, faults: str | None = None, *, plant: str | None = None,
                     realtime: bool = False, link: str = "serial", sync_hz: float | None = None,
                     extra: Sequence[str] = ()) -> Iterator[str]:
    """``fo emulate --serial`` (``link="slcan"``: ``--slcan``) for the length of a ``with``
    block; yields its link URL.

    ``realtime``: the emulator asks for SCHED_FIFO & co. (``fo emulate --realtime``);
    ``sync_hz`` None: the link's own rate; ``extra``: more options (``--rt-priority 30``).
    """
    extra = [*(["--faults", faults] if faults else []), *(["--plant", plant] if plant else []),
             *(["--realtime"] if realtime else []), *extra]
    with tempfile.TemporaryDirectory(prefix="fo-emulate-") as tmp:
        proc, info = start_emulator(seed, Path(tmp) / "truth.json", Path(tmp) / "emulate.log",
                                    extra=extra, link=link, sync_hz=sync_hz)
        try:
            yield str(info["link"])
        finally:
            stop_process(proc)


def _first_line(proc: subprocess.Popen[str], out: IO[str], timeout: float
                ) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        ready, _, _ = select.select([out], [], [], 0.2)
        if ready:
            line = out.readline()  # the emulator prints one whole line, flushed
            if not line:
                return None
            try:
                info = json.loads(line)
            except ValueError:
                return None
            return info if isinstance(info, dict) else None
    return None


def stop_process(proc: subprocess.Popen[Any] | None, timeout: float = 15.0) -> int | None:
    """SIGTERM, wait up to ``timeout`` s, then SIGKILL; the exit code (None if no process)."""
    if proc is None:
        return None
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def daemon_config(tmp: Path, link: str = f"emu://?seed={DEMO_SEED}", **changes: Any
                  ) -> DaemonConfig:
    """A daemon config on ``link`` with the shipped calibration and table, files in ``tmp``.

    ``limits={...}`` changes single limits; every other keyword replaces a field.
    """
    from fo_firmware_host.daemon.config import (
        ApiSettings,
        DaemonConfig,
        Limits,
        TelemetrySettings,
    )

    cfg = DaemonConfig(link=link, calibration=shipped_calibration(DEMO_SEED), tables=data_dir(),
                       table=DEMO_TABLE, api=ApiSettings(socket=tmp / "fo.sock"),
                       telemetry=TelemetrySettings(directory=tmp / "telemetry"))
    limits = changes.pop("limits", None)
    if limits:
        cfg = dataclasses.replace(cfg, limits=dataclasses.replace(Limits(), **limits))
    return dataclasses.replace(cfg, **changes)


__all__ = [
    "DEMO_SEED",
    "DEMO_TABLE",
    "EmulatorProcessError",
    "calibration_from_truth",
    "daemon_config",
    "data_dir",
    "emulator_process",
    "fo_command",
    "read_truth",
    "shipped_calibration",
    "start_emulator",
    "stop_process",
    "truth_errors",
]
