"""bench/emulator_trace.py: a late SYNC is blamed on what the kernel trace shows held it back
(the held tick thread ran long, slept on the GIL, the pty's worker or the host waited)."""

from __future__ import annotations

import numpy as np

from bench import emulator_trace as et
from bench.soak_trace import Trace

TICK, MAIN, HOST, WORKER, OTHER, HOG = 100, 101, 200, 300, 400, 500
PRIO = {TICK: 79, MAIN: 79, HOST: 78, WORKER: 98, OTHER: 70, HOG: 120}
N = 300
US = 1e-6
RAN_LONG, GIL, DELIVERY, HOST_LATE = 100, 150, 200, 250


def _trace() -> tuple[Trace, list[float]]:
    """300 SYNCs 1 ms apart: the tick thread wakes 350 us before each write instant, runs
    150 us, wakes 2 us before the instant and writes at it; the worker flushes 15 us later,
    the host stamps 35 us after the write. Four SYNCs are late, each for one reason."""
    tr = Trace()
    tr.comm.update({tid: "python" for tid in PRIO})
    tr.prio.update(PRIO)
    cpu: dict[int, list[tuple[float, float, int]]] = {0: [], 1: []}
    arrivals = []

    def run(c: int, tid: int, start: float, end: float, woken: float | None = None) -> None:
        cpu[c].append((start, end, tid))
        tr.wakeups[tid].append(start if woken is None else woken)

    for k in range(N):
        instant = 1.0 + k * 1e-3
        run(0, TICK, instant - 350 * US, instant - 200 * US)
        wrote = instant
        if k == RAN_LONG:  # the advance ran through the window
            cpu[0][-1] = (instant - 350 * US, instant + 155 * US, TICK)
            wrote = instant + 150 * US
        elif k == GIL:  # woke for the write, slept on the GIL while the event loop ran
            run(0, TICK, instant - 2 * US, instant - 1 * US)
            run(1, MAIN, instant - 2 * US, instant + 148 * US)
            run(0, TICK, instant + 148 * US, instant + 153 * US)
            wrote = instant + 150 * US
        else:
            run(0, TICK, instant - 2 * US, instant + 3 * US)
        tr.writes[TICK].append(wrote)
        flush, stamp, host_run = wrote + 15 * US, wrote + 35 * US, wrote + 20 * US
        if k == DELIVERY:  # the worker runnable behind another real-time job
            run(1, OTHER, wrote, wrote + 200 * US)
            flush, host_run, stamp = wrote + 200 * US, wrote + 205 * US, wrote + 220 * US
        elif k == HOST_LATE:  # the host runnable behind it
            run(1, OTHER, wrote + 18 * US, wrote + 220 * US)
            host_run, stamp = wrote + 220 * US, wrote + 235 * US
        run(1, WORKER, flush, flush + 3 * US, woken=wrote + 5 * US)
        tr.ldisc.append((flush, WORKER))
        run(1, HOST, host_run, host_run + 20 * US, woken=wrote + 20 * US)
        arrivals.append(stamp)
    for c, segments in cpu.items():  # the hog fills every gap; each thread leaves asleep
        segments.sort()
        prev, last_end = HOG, 0.0
        for start, end, tid in segments:
            if start > last_end and prev != HOG:
                tr.switches.append((last_end, c, prev, "S", HOG))
                prev = HOG
            tr.switches.append((start, c, prev, "R" if prev == HOG else "S", tid))
            prev, last_end = tid, end
        tr.switches.append((last_end, c, prev, "S", HOG))
    tr.switches.sort()
    for times in tr.wakeups.values():
        times.sort()
    tr.start = 0.5
    return tr, arrivals


def test_each_late_sync_is_blamed_on_what_held_it_back() -> None:
    tr, arrivals = _trace()
    names = {TICK: "emulator hil_mock-tick", MAIN: "emulator python", HOST: "bench host"}
    out = et.classify(tr, np.asarray(arrivals), HOST, TICK, {TICK, MAIN}, names,
                      top_share=8 / (N - 1))
    # each late arrival makes the two periods around it the largest
    assert out["jitter_top"]["causes"] == {
        "emulator: ran long": 2, "emulator: GIL held by emulator python": 2,
        "delivery: waited for python (rt29)": 2, "host: waited for python (rt29)": 2}
    assert out["late_writes"]["causes"] == {"emulator: ran long": 1,
                                            "emulator: GIL held by emulator python": 1}
    assert out["stretches"]["emulator"]["p50_us"] == 0.0
    assert out["stretches"]["delivery"]["p50_us"] == 15.0
    assert out["stretches"]["host"]["p50_us"] == 20.0
    # the same trace with the event loop's thread not the emulator's: its write's sleep
    # simply ended late (the timer)
    out = et.classify(tr, np.asarray(arrivals), HOST, TICK, {TICK}, names,
                      top_share=8 / (N - 1))
    assert out["late_writes"]["causes"] == {"emulator: ran long": 1, "emulator: woke late": 1}
