"""Instructions per control tick of the serial steady path (callgrind), replayed over a pty.

How it works. The emulated module's wire bytes to the host are recorded once
(``bench._pump.record``: ``emu://`` lockstep, deterministic for a seed) and cut into SYNC
periods. The replay opens a real pty, a ``SerialAdapter`` session on it and a
``ControlLoop`` (the shipped calibration, the daemon's law) in the phase asked for:
``idle`` (the safe state: motors off, the daemon's baseline), ``hold`` (enabled, setpoint
held) or ``play`` (enabled, a setpoint moving by a count or two with its velocity, the
player's shape of input). Each tick writes one period's bytes to the pty, then runs
``ControlLoop.tick`` (the steady read, the fold, the law, the commands framed and
written), then drains the commands. The event loop's clock is the recording's module
time (so the loop is never late and the pacing never moves: the same path every run);
the bytes are in the pty before the tick, so the tick never suspends and is driven as
one coroutine step inside the counted call. ``--record`` adds the daemon's telemetry
record of each tick (``daemon.figures.TickRecorder.record``, into its own ring: the
writer's shared ring takes the same ``put``).

Counted: only inside the one ``functools.reduce`` call that runs the ticks (callgrind's
``--toggle-collect``, as ``bench/module_cost.py``): user-space instructions per tick,
which other load on the machine does not move (the kernel's share of the pty's read
and write is not in it). The harness's own pty write and drain (the same in every
checkout) are in it. ``--against DIR`` runs the same script on another checkout (its
modules first on the path) for a before / after in one sitting; ``--profile`` prints a
cProfile of the ticks instead (calls per tick, the top functions).

    python bench/tick_cost.py [--ticks 1000] [--phases idle,hold,play] [--against DIR]
                              [--record] [--json] [--profile]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import asyncio
import functools
import json
import os
import subprocess
import tempfile
from collections.abc import Callable
from typing import Any

PHASES = ("idle", "hold", "play")
#: ticks run before the counted ones (the fold's first cycles, the law's first binds)
WARMUP = 200
SEED = 1


def _checkout() -> str:
    return os.environ.get("FO_COST_CHECKOUT") or str(Path(__file__).resolve().parent.parent)


async def _ticks(recording: dict[str, Any], phase: str, n: int,
                 run: Callable[[Callable[[int], None], int], None], record: bool
                 ) -> dict[str, Any]:
    """Set up the replay in ``phase`` and hand ``run`` the tick body and its count
    (``record``: each tick's telemetry record too)."""
    import base64

    import numpy as np

    from bench._pump import AXES, BOARDS, PERIOD, _drain
    from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration
    from fo_firmware_host.control.controller import AxisController, ControllerConfig
    from fo_firmware_host.control.loop import ControlLoop
    from fo_firmware_host.daemon.config import ModuleLayout
    from fo_firmware_host.daemon.figures import TickRecorder
    from fo_firmware_host.daemon.state import FaultFlag, State
    from fo_firmware_host.emulated import shipped_calibration
    from fo_firmware_host.errors import BoardTimeout
    from fo_firmware_host.link import open_link, serial_link
    from fo_firmware_host.session import ModuleSession
    from hil_mock.server import open_pty

    prefix = base64.b64decode(recording["prefix"])
    periods = [base64.b64decode(p) for p in recording["periods"]]
    if len(periods) < WARMUP + n + 10:
        raise SystemExit(f"tick_cost: the recording has {len(periods)} periods")
    loop = asyncio.get_running_loop()
    clock = [0.0]
    calls = [0]
    master, slave, path = open_pty()
    try:
        link = await open_link(f"serial://{path}?baud=2000000")
        session = ModuleSession(link, boards=range(1, BOARDS + 1), sync_hz=1 / PERIOD,
                                host_sync=False, sync_timeout=1.0, feedback_timeout=1.0)
        try:
            os.write(master, prefix)
            await session.connect(30.0)
            await asyncio.sleep(0.2)
            while len(link.inbox) or session.core.has_sync():
                await session.next_feedback()
            # from here the loop's clock is the module's: one period per tick
            # (still within a tick: every arrival on the SYNC's line; the steady wait takes
            # the bytes as if it had blocked for them, as a host waiting for its SYNC does)
            serial_link._WAITING_S = 0.0

            def now() -> float:
                calls[0] += 1
                return clock[0]

            loop.time = now  # type: ignore[method-assign]
            at = [0]

            def feed() -> None:
                k = at[0]
                at[0] = k + 1
                clock[0] = 10.0 + k * PERIOD + 0.3e-3
                os.write(master, periods[k])

            cal = to_axis_calibration(read_calibration(shipped_calibration()))
            control = ControlLoop(session, AxisController(cal, ControllerConfig()))

            async def no_reply(*args: Any, **kwargs: Any) -> float:
                # the start's round trips (control.delay) have no answer in a recording
                raise BoardTimeout(1, "a replay does not answer")

            session.read_param = no_reply  # type: ignore[method-assign]
            feed()
            await control.start()
            _drain(master)
            base = control.setpoint_rad.copy()
            amplitude = 1.5 * 2 * np.pi / 1024  # counts, joint rad
            if phase == "idle":
                control.enter_safe()
            recorder = TickRecorder(ModuleLayout(BOARDS, AXES), None) if record else None
            state = State.IDLE if phase == "idle" else State.ENABLED

            def tick(k: int) -> None:
                feed()
                args: tuple[Any, ...] = ()
                if phase == "play":
                    w = 2 * np.pi * 0.5 * k * PERIOD
                    args = (base + amplitude * np.sin(w), np.full(AXES * BOARDS,
                                                                  amplitude * np.cos(w)))
                coro = control.tick(*args)
                try:
                    coro.send(None)
                except StopIteration as done:
                    if recorder is not None:
                        recorder.record(done.value, session.boards, state, FaultFlag.NONE)
                else:
                    coro.close()
                    raise SystemExit("tick_cost: a tick suspended (its bytes were not read)")
                _drain(master)

            for k in range(WARMUP):
                tick(k)
            steady0 = session.steady_cycles
            calls0 = calls[0]
            run(tick, n)
            out = {"steady_ticks": session.steady_cycles - steady0, "safe": control.safe,
                   "clock_readings_per_tick": (calls[0] - calls0) / n,
                   "late": control.stats.late, "fault": control.fault,
                   "safe_entries": control.stats.safe_entries,
                   "faulted_boards": sorted(control.faulted_boards),
                   "nonfinite_axes": control.nonfinite_axes.tolist()}
        finally:
            loop.time = type(loop).time.__get__(loop)  # type: ignore[method-assign]
            await session.close()
    finally:
        os.close(master)
        os.close(slave)
    return out


def run_phase(recording_file: str, phase: str, n: int, mode: str, record: bool) -> None:
    """What the measured process runs: the phase's ticks under ``mode`` (``count``: inside
    one ``functools.reduce`` for callgrind; ``profile``: under cProfile); ``record``: each
    tick's telemetry record too."""
    import faulthandler

    recording = json.loads(Path(recording_file).read_text())
    faulthandler.dump_traceback_later(1800, exit=True)  # a tick that waits never ends

    def counted(body: Callable[[int], None], count: int) -> None:
        functools.reduce(lambda _, k: body(k + WARMUP), range(count), None)

    def profiled(body: Callable[[int], None], count: int) -> None:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
        for k in range(count):
            body(k + WARMUP)
        prof.disable()
        stats = pstats.Stats(prof)
        calls = sum(v[1] for v in stats.stats.values())  # type: ignore[attr-defined]
        print(f"{phase}: {calls / count:.1f} Python calls per tick")
        stats.sort_stats("tottime").print_stats(30)

    out = asyncio.run(_ticks(recording, phase, n, counted if mode == "count" else profiled,
                             record))
    print(json.dumps(out))


def _total(path: Path) -> int:
    for line in path.read_text().splitlines():
        if line.startswith(("summary:", "totals:")):
            return int(line.split()[1])
    raise SystemExit(f"{path}: no instruction total")


def instructions(checkout: str, recording_file: Path, phase: str, n: int, tmp: Path,
                 record: bool) -> tuple[float, dict[str, Any]]:
    """Instructions per tick of ``phase`` in ``checkout`` (one process under callgrind)."""
    env = {**os.environ, "PYTHONPATH": checkout, "FO_COST_CHECKOUT": checkout,
           "OPENBLAS_NUM_THREADS": "1"}
    out = tmp / "cg"
    proc = subprocess.run(
        ["valgrind", "--tool=callgrind", "--collect-atstart=no",
         "--toggle-collect=functools_reduce", "--dump-after=functools_reduce",
         f"--callgrind-out-file={out}", sys.executable, __file__, "--run", str(recording_file),
         phase, str(n), "count", str(int(record))],
        env=env, cwd=checkout, check=True, capture_output=True, text=True, timeout=3600)
    info = json.loads(proc.stdout.strip().splitlines()[-1])
    dumps = sorted(tmp.glob("cg.*"))
    total = sum(_total(p) for p in dumps)
    for p in tmp.glob("cg*"):
        p.unlink()
    return total / n, info


def main() -> None:
    sys.path.insert(0, _checkout())
    from bench._report import emit, parser

    p = parser(__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=1000, help="counted ticks per phase")
    p.add_argument("--phases", default=",".join(PHASES), help="comma-separated phases")
    p.add_argument("--against", default=None, help="another checkout, measured alike")
    p.add_argument("--profile", action="store_true", help="a cProfile of the ticks instead")
    p.add_argument("--record", action="store_true",
                   help="each tick's telemetry record too (the daemon's TickRecorder)")
    p.add_argument("--run", nargs=5, metavar=("REC", "PHASE", "N", "MODE", "RECORD"),
                   help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.run:
        run_phase(args.run[0], args.run[1], int(args.run[2]), args.run[3],
                  args.run[4] == "1")
        return
    from bench._pump import record

    phases = [s for s in args.phases.split(",") if s]
    here = _checkout()
    trees = {"this": here, **({"against": os.path.abspath(args.against)} if args.against else {})}
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        rec = tmp / "recording.json"
        rec.write_text(json.dumps(record(WARMUP + args.ticks + 20, SEED)))
        if args.profile:
            for phase in phases:
                subprocess.run([sys.executable, __file__, "--run", str(rec), phase,
                                str(args.ticks), "profile", str(int(args.record))], check=True,
                               env={**os.environ, "PYTHONPATH": here})
            return
        figures: dict[str, dict[str, float]] = {tree: {} for tree in trees}
        infos: dict[str, dict[str, Any]] = {tree: {} for tree in trees}
        for phase in phases:
            for tree, checkout in trees.items():
                figures[tree][phase], infos[tree][phase] = instructions(
                    checkout, rec, phase, args.ticks, tmp, args.record)
    rows = [(f"{phase} ({tree})", f"{figures[tree][phase]:,.0f}", "-", "-")
            for phase in phases for tree in trees]
    emit("instructions per control tick (serial steady path, replayed)",
         {"ticks": args.ticks, "telemetry_record": args.record,
          "instructions_per_tick": figures, "runs": infos}, rows,
         as_json=args.json)


if __name__ == "__main__":
    main()
