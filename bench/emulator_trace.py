"""Where the real-time emulator's SYNC jitter comes from: a kernel trace, SYNC by SYNC.

How it works: ``bench/emulator.py --trace DIR`` records the scheduler, the pty's kernel
work and the write/read calls of the emulator's threads and of the bench's host
(:class:`bench.soak_trace.Ftrace`, the ``mono`` clock the host stamps with) and saves the
host's arrival stamp of every SYNC. :func:`classify` takes each SYNC the host saw apart
into three stretches, each against the 1 ms grid the emulator's writes keep (their
median offset):

- ``emulator``: the tick thread's write of that SYNC's frames, late against the grid;
- ``delivery``: that write -> the pty's kernel worker starting ``flush_to_ldisc``;
- ``host``: that start -> the host's stamp (its wake-up and its read).

A jitter period (two arrivals) is blamed on the arrival further off its median, and
that arrival on the stretch with the largest excess over its median; the emulator's
part by what its tick thread did from its first wake-up's instant to the write:
``ran long`` (it ran through the window: the read and the advance did not fit),
``woke late`` (asleep past its first wake-up or past the write instant: the timer),
``GIL held by <thread>`` (asleep while another thread of the emulator ran),
``preempted by <who>``; the others by who ran on the CPU while the worker or the host
was runnable (``waited for <who>``), else ``woke late``.

    python bench/emulator.py --seconds 10 --realtime --no-baseline --trace DIR
    python bench/emulator_trace.py DIR [--json]        # again, from DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import collections
import json
import re
from typing import Any

import numpy as np

from bench.soak_trace import Trace, parse

#: the SYNC period the bench runs at, s
PERIOD_S = 1e-3
#: how long before its write instant the held tick thread wakes (READ_LEAD_S + batch_s), s
WINDOW_S = 350e-6
#: a stretch not running (waiting, GIL) names the cause when at least this long, s
BLAME_MIN_S = 20e-6


def _grid(times: np.ndarray) -> tuple[float, np.ndarray]:
    """(the grid's first instant, each time's lateness on it): the 1 ms grid at the median
    offset of ``times``."""
    k = np.round((times - times[0]) / PERIOD_S)
    g0 = times[0] + float(np.median(times - times[0] - k * PERIOD_S))
    return g0, times - (g0 + np.round((times - g0) / PERIOD_S) * PERIOD_S)


def _name(tr: Trace, tid: int, names: dict[int, str]) -> str:
    if tid in names:
        return names[tid]
    comm = tr.comm.get(tid, "?")
    comm = re.sub(r"[-/:]\d+.*$", "", comm) if comm.startswith("kworker") else comm
    prio = tr.prio.get(tid, 120)
    return f"{comm} (rt{99 - prio})" if prio < 100 else comm


def _waited(tr: Trace, tid: int, a: float, b: float, names: dict[int, str]) -> dict[str, float]:
    """Who ran on the CPU while ``tid`` was runnable in [a, b] (s by name)."""
    out: dict[str, float] = collections.defaultdict(float)
    for s, e, st, cpu in tr.states(tid, a, b):
        if st == "wait":
            for other, d in tr.ran(cpu, s, e).items():
                out[_name(tr, other, names)] += d
    return out


def _emulator_cause(tr: Trace, tick: int, own: set[int], instant: float, wrote: float,
                    run_median: float, names: dict[int, str]) -> str:
    """What the tick thread did from its first wake-up's instant to the write."""
    a = instant - WINDOW_S
    states = tr.states(tick, a - 2 * PERIOD_S, wrote)
    woke = a
    for s, e, st, _ in states:  # the sleep that covers its first wake-up's instant
        if st == "sleep" and s <= a < e:
            woke = e
    run = wait = asleep_late = 0.0
    gil: dict[str, float] = collections.defaultdict(float)
    for s, e, st, _ in tr.states(tick, a, wrote):
        if st == "run":
            run += e - s
        elif st == "wait":
            wait += e - s
        elif s > woke - 1e-9:  # asleep after the first wake-up: the GIL, or the 2nd sleep
            asleep_late += max(0.0, e - max(s, instant))  # ... still asleep past the instant
            for cpu in tr.cpus():
                for other, d in tr.ran(cpu, s, e).items():
                    if other in own and other != tick:
                        gil[_name(tr, other, names)] += d
    held = sum(gil.values())
    parts = {"woke late": woke - a + max(0.0, asleep_late - held), "ran long": run - run_median,
             "preempted": wait, "GIL": held}
    cause = max(parts, key=lambda k: parts[k])
    if cause == "preempted" and wait >= BLAME_MIN_S:
        who = _waited(tr, tick, a, wrote, names)
        return f"emulator: preempted by {max(who, key=lambda k: who[k])}" if who else \
            "emulator: preempted"
    if cause == "GIL" and parts["GIL"] >= BLAME_MIN_S:
        return f"emulator: GIL held by {max(gil, key=lambda k: gil[k])}"
    return "emulator: woke late" if cause == "woke late" else "emulator: ran long"


def classify(tr: Trace, arrivals: np.ndarray, host: int, tick: int, own: set[int],
             names: dict[int, str], top_share: float = 0.01) -> dict[str, Any]:
    """Stretch percentiles and the cause counts of the top ``top_share`` jitter periods."""
    writes = np.asarray(tr.writes.get(tick, []))
    arrivals = arrivals[(arrivals > tr.start + 0.01) & (arrivals > writes[0] if len(writes)
                                                       else False)]
    idx = np.searchsorted(writes, arrivals) - 1
    wrote = writes[idx]  # the last write of the tick thread before each arrival
    _, w_late = _grid(wrote)
    instant = wrote - w_late
    ldisc = np.asarray(sorted(t for t, _ in tr.ldisc))
    j = np.searchsorted(ldisc, wrote)
    flush = np.where(j < len(ldisc), ldisc[np.minimum(j, len(ldisc) - 1)], np.nan)
    flush = np.where(flush < arrivals, flush, np.nan)
    stretches = {"emulator": w_late, "delivery": flush - wrote, "host": arrivals - flush}
    med = {k: float(np.nanmedian(v)) for k, v in stretches.items()}
    # the tick thread's running time per SYNC, first wake-up's instant -> write
    runs = np.array([sum(e - s for s, e, st, _ in tr.states(tick, t - WINDOW_S, w)
                         if st == "run") for t, w in zip(instant, wrote, strict=True)])
    run_median = float(np.median(runs))

    def cause(k: int) -> str:
        excess = {key: float(v[k]) - med[key] for key, v in stretches.items()
                  if np.isfinite(v[k])}
        part = max(excess, key=lambda key: excess[key]) if excess else "emulator"
        if part == "emulator":
            return _emulator_cause(tr, tick, own, instant[k], wrote[k], run_median, names)
        tid = host if part == "host" else next(
            (w for t, w in tr.ldisc if t == flush[k]), None)
        a, b = (wrote[k], flush[k]) if part == "delivery" else (flush[k], arrivals[k])
        who = _waited(tr, tid, a, b, names) if tid is not None else {}
        if who and sum(who.values()) >= BLAME_MIN_S:
            return f"{part}: waited for {max(who, key=lambda key: who[key])}"
        return f"{part}: {'kernel worker woke late' if part == 'delivery' else 'woke late'}"

    periods = np.diff(arrivals)
    jitter = np.abs(periods - PERIOD_S)
    _, a_late = _grid(arrivals)
    a_dev = np.abs(a_late - np.median(a_late))
    top = np.argsort(jitter)[-max(int(len(jitter) * top_share), 1):]
    counts: collections.Counter[str] = collections.Counter()
    for i in top:
        counts[cause(int(i + 1) if a_dev[i + 1] >= a_dev[i] else int(i))] += 1
    late_writes: collections.Counter[str] = collections.Counter(
        _emulator_cause(tr, tick, own, instant[k], wrote[k], run_median, names)
        for k in np.flatnonzero(w_late - med["emulator"] > BLAME_MIN_S))

    def pct(x: np.ndarray) -> dict[str, float]:
        x = x[np.isfinite(x)] * 1e6
        return {f"p{q:g}_us": round(float(np.percentile(x, q)), 1) for q in (50, 90, 99)} | \
            {"max_us": round(float(x.max()), 1)}

    return {"syncs": len(arrivals),
            "jitter_p99_us": round(float(np.percentile(jitter, 99)) * 1e6, 1),
            "stretches": {k: pct(v) for k, v in stretches.items()},
            "tick_run_us": pct(runs),
            "jitter_top": {"count": len(top),
                           "threshold_us": round(float(jitter[top].min()) * 1e6, 1),
                           "causes": dict(counts.most_common())},
            "late_writes": {"over_us": round((med["emulator"] + BLAME_MIN_S) * 1e6, 1),
                            "count": int(sum(late_writes.values())),
                            "causes": dict(late_writes.most_common())}}


def analyse(directory: Path) -> dict[str, Any]:
    """:func:`classify` of a run saved by ``bench/emulator.py --trace`` in ``directory``."""
    meta = json.loads((directory / "run.json").read_text())
    arrivals = np.load(directory / "arrivals.npy")
    tr = parse(directory / "trace.txt", float(arrivals[0]) - 0.05 if len(arrivals) else 0.0)
    names = {int(k): f"emulator {v}" for k, v in meta["emulator_threads"].items()}
    names[int(meta["host"])] = "bench host"
    tick = meta["tick"]
    if tick is None:  # an emulator that does not name its tick thread: the one writing most
        tick = max(meta["emulator_threads"], key=lambda tid: len(tr.writes.get(int(tid), [])))
    tick = int(tick)
    return classify(tr, arrivals, int(meta["host"]), tick,
                    {int(k) for k in meta["emulator_threads"]}, names)


def main() -> int:
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("directory", type=Path)
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    out = analyse(args.directory)
    if args.json:
        from fo_firmware_host.strict_json import dumps

        print(dumps(out))
        return 0
    print(f"{out['syncs']} SYNCs, jitter p99 {out['jitter_p99_us']} us")
    for name, figures in (*out["stretches"].items(), ("tick thread running", out["tick_run_us"])):
        print(f"  {name}: {figures}")
    for what in ("jitter_top", "late_writes"):
        print(f"{what}: {out[what]['count']}")
        for label, count in out[what]["causes"].items():
            print(f"  {count:5d}  {label}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
