"""Prototype: the control loop's steady cycle on its own thread with blocking reads.

The same ``ControlLoop.tick`` over the same ``ModuleSession`` and serial link, over a
pty to ``fo emulate --serial --realtime``, run three ways in one process, alternated
(docs/daemon.md, "The SYNC loop on a thread, and the steady wait"):

- ``asyncio``: awaited on the event loop (the daemon's way: the port's reader
  callback, the inbox's future and timer, two loop iterations per SYNC);
- ``steady``: the same on the event loop, the serial link's steady wait on (a
  ``select`` on the port and the loop's selector while the loop is idle: the link's
  default; ``asyncio`` is it turned off);
- ``thread``: a thread owns the port; ``tick()`` is driven as a plain coroutine
  (``coro.send(None)``): every await below it completes at once, because the link's
  wait is a ``select`` on the port with the deadline and an ``os.read`` (no event loop,
  future, timer or wake-up).

Figures: CPU per cycle of the thread that runs the loop (``time.thread_time``) over
``--seconds`` idle (safe ticks) and playing (a slow sine on every axis), the ticks
counted, late ticks.

    python bench/thread_loop.py [--seconds 10] [--rounds 2] [--json]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import asyncio
import os
import select
import tempfile
import threading
import time
from collections.abc import Coroutine
from typing import Any

import numpy as np

from bench._report import emit, parser
from fo_firmware_host.calibration.file import to_axis_calibration
from fo_firmware_host.control.controller import AxisController
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.emulated import (
    calibration_from_truth,
    read_truth,
    start_emulator,
    stop_process,
)
from fo_firmware_host.errors import LinkTimeout
from fo_firmware_host.link.base import Item
from fo_firmware_host.link.serial_link import SerialAdapter
from fo_firmware_host.realtime import placement
from fo_firmware_host.session import ModuleSession


def drive(coro: Coroutine[Any, Any, Any]) -> Any:
    """Run a coroutine that never suspends to its end; its value."""
    try:
        coro.send(None)
    except StopIteration as stop:
        return stop.value
    coro.close()
    raise RuntimeError("the coroutine suspended (an await that waits for the event loop)")


class Blocking:
    """The serial link's waits as blocking ``select`` + read on the calling thread (the
    ``thread`` way: ``attach`` takes the port from the event loop, ``detach`` gives it
    back)."""

    def __init__(self, link: SerialAdapter) -> None:
        self.link = link
        self._orig = link.recv_item

    async def recv_item(self, deadline: float) -> Item | None:
        link = self.link
        item = link.inbox.pop_item()
        while item is None:
            timeout = deadline - time.monotonic()
            if timeout <= 0:
                return None
            if select.select((link._fd,), (), (), timeout)[0]:
                link._on_readable()
            item = link.inbox.pop_item()
        return item

    def attach(self) -> None:
        link = self.link
        assert link._loop is not None
        link._loop.remove_reader(link._fd)
        link.recv_item = self.recv_item  # type: ignore[method-assign]

    def detach(self) -> None:
        link = self.link
        assert link._loop is not None
        link.recv_item = self._orig  # type: ignore[method-assign]
        link._loop.add_reader(link._fd, link._on_readable)


def _sine(n: int, t: float) -> np.ndarray:
    return 0.15 * np.sin(2 * np.pi * 0.5 * t + np.arange(n) * 0.3)


def _fifo(priority: int, cpus: tuple[int, ...] | None) -> bool:
    try:
        if cpus:
            os.sched_setaffinity(0, cpus)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        return False
    return True


def _phase_figures(loop: ControlLoop, cpu: float, wall: float, c0: int, l0: int
                   ) -> dict[str, Any]:
    cycles = loop.stats.cycles - c0
    return {"cycles": cycles, "wall_s": round(wall, 2),
            "cpu_us_per_cycle": round(cpu / max(cycles, 1) * 1e6, 1),
            "late": loop.stats.late - l0}


async def _phase_async(loop: ControlLoop, seconds: float, play: bool) -> dict[str, Any]:
    c0, l0 = loop.stats.cycles, loop.stats.late
    w0, cpu0 = time.monotonic(), time.thread_time()
    end = w0 + seconds
    n = loop.n_axes
    timeouts = 0
    while (now := time.monotonic()) < end:
        try:
            if play:
                await loop.tick(_sine(n, now - w0))
            else:
                await loop.tick()
        except LinkTimeout:
            timeouts += 1
    out = _phase_figures(loop, time.thread_time() - cpu0, time.monotonic() - w0, c0, l0)
    out["timeouts"] = timeouts
    return out


def _phase_thread(loop: ControlLoop, seconds: float, play: bool, rt: tuple[int, Any] | None
                  ) -> dict[str, Any]:
    out: dict[str, Any] = {}

    def run() -> None:
        if rt is not None:
            _fifo(*rt)
        c0, l0 = loop.stats.cycles, loop.stats.late
        w0, cpu0 = time.monotonic(), time.thread_time()
        end = w0 + seconds
        n = loop.n_axes
        timeouts = 0
        try:
            while (now := time.monotonic()) < end:
                try:
                    if play:
                        drive(loop.tick(_sine(n, now - w0)))
                    else:
                        drive(loop.tick())
                except LinkTimeout:  # the daemon's way: a few in a row are tolerated
                    timeouts += 1
        except BaseException as exc:  # reported, not raised in the thread
            out["error"] = repr(exc)
        out["timeouts"] = timeouts
        out.update(_phase_figures(loop, time.thread_time() - cpu0, time.monotonic() - w0,
                                  c0, l0))

    th = threading.Thread(target=run, name="fo-sync-loop")
    th.start()
    th.join()
    return out


async def _bench(url: str, truth: dict[str, Any], serials: list[int], seconds: float,
                 rounds: int, rt: tuple[int, Any] | None) -> dict[str, Any]:
    cal = to_axis_calibration(calibration_from_truth(truth, serials))
    session = await ModuleSession.open(url, boards=range(1, 7), sync_hz=1000.0)
    link = session.link
    assert isinstance(link, SerialAdapter)
    loop = ControlLoop(session, AxisController(cal))
    await loop.start()
    blocking = Blocking(link)
    runs: list[dict[str, Any]] = []
    try:
        for r in range(rounds):
            for way in ("asyncio", "steady", "thread"):
                for play in (False, True):
                    if play:
                        await loop.clear_faults()
                    else:
                        loop.enter_safe()
                    if way == "thread":
                        blocking.attach()
                        fig = _phase_thread(loop, seconds, play, rt)
                        blocking.detach()
                    else:
                        link.blocking_wait = way == "steady"
                        fig = await _phase_async(loop, seconds, play)
                        link.blocking_wait = True
                    fig.update(way=way, phase="playing" if play else "idle", round=r,
                               loadavg=os.getloadavg()[0])
                    runs.append(fig)
                    if "error" in fig:
                        raise RuntimeError(fig["error"])
    finally:
        loop.enter_safe()
        await loop.stop()
        await session.close()
    return {"runs": runs}


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--no-realtime", dest="realtime", action="store_false")
    args = p.parse_args()
    place = placement(20) if args.realtime else None
    rt = (place.loop_priority, place.loop_cpus) if place else None
    with tempfile.TemporaryDirectory(prefix="fo-thread-loop-") as tmpdir:
        tmp = Path(tmpdir)
        emu, info = start_emulator(args.seed, tmp / "truth.json", tmp / "emulate.log",
                                   extra=place.emulator_args() if place else [])
        try:
            if rt is not None:
                _fifo(*rt)  # the asyncio way's thread (the main one)
            res = asyncio.run(_bench(info["link"], read_truth(tmp / "truth.json"),
                                     info["serials"], args.seconds, args.rounds, rt))
        finally:
            stop_process(emu)
    res["loadavg_end"] = os.getloadavg()
    rows = [(f"{r['way']} {r['phase']} #{r['round']}", f"{r['cpu_us_per_cycle']} us "
             f"({r['cycles']} cycles, {r['late']} late, {r['timeouts']} timeouts,"
             f" load {r['loadavg']:.1f})", "-", "-")
            for r in res["runs"]]
    emit(__doc__.splitlines()[0], res, rows, as_json=args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
