"""Real-time set-up: how late a 1 kHz loop thread wakes beside a GIL-sharing helper and a hog.

Each case runs in a fresh process for ``--seconds``: a loop thread woken every
1 ms (absolute deadlines) that then does ~150 us of Python, a helper thread in
the same process doing ``--burst-us`` of pure Python every 40 ms (the shape of
the daemon's telemetry writer and process-pool threads: they take the GIL a few
times a second), and ``--hogs`` CPU-bound processes at normal priority (the VR
program's stand-in). Figure: the loop's wake-up lateness (deadline -> its
Python running again) p50 / p99 / p99.9 / max and the share over 1 ms (a late
cycle at 1 kHz) and the periods passed over (missed: the loop woke a whole
period or more after its deadline; the next deadline is the next period). Cases:

- ``fifo, no helper``: the baseline of this run (SCHED_FIFO 20, nothing to share);
- ``fifo, helper normal``: the set-up before the other threads were raised: the
  helper, preempted by the hog while it holds the GIL, stalls the loop
  (priority inversion) until the scheduler gives it the CPU back;
- ``fifo, helper fifo 1``: the helper at SCHED_FIFO 1, Python's 5 ms switch
  interval: a running holder keeps the GIL up to 5 ms;
- ``fifo, helper fifo 1, switch 200 us``: :meth:`RealtimeRequest.full`'s set-up
  (``apply_realtime`` with ``other_threads`` and ``switch_interval_s``);
- ``normal, no helper``: no real-time scheduling at all (the fair scheduler's wake-up
  under the hog);
- ``normal, slice 100 us``: the same, the loop asking the fair scheduler for a 100 us
  slice (``RealtimeRequest.fair_slice_s``, no privilege needed): an earlier deadline
  when it wakes, so it preempts the hog sooner;
- ``normal, helper normal`` and ``normal, helper normal, switch 200 us``: the helper
  beside an unprivileged loop, with Python's 5 ms GIL switch interval and with 200 us
  (a normal user may set that too).

    python bench/realtime.py [--json] [--seconds 8] [--hogs 1] [--burst-us 1000] [--only normal]

The machine may be shared: the figures carry the load average.
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import json
import os
import threading
import time
from typing import Any

import numpy as np

from bench._report import emit, load_row, parser, run_child
from bench.machine import start_hog
from fo_firmware_host.emulated import stop_process
from fo_firmware_host.realtime import (
    FAIR_SLICE_S,
    OTHER_THREADS_PRIORITY,
    SWITCH_INTERVAL_S,
    RealtimeRequest,
    apply_realtime,
)

PERIOD_S = 0.001
HELPER_PERIOD_S = 0.04
LOOP_PRIORITY = 20
#: name -> (loop policy, helper: None / "normal" / "fifo", switch interval s or None,
#: fair-scheduler slice s or None)
CASES: dict[str, tuple[str, str | None, float | None, float | None]] = {
    "fifo, no helper": ("fifo", None, None, None),
    "fifo, helper normal": ("fifo", "normal", None, None),
    "fifo, helper fifo 1": ("fifo", "fifo", None, None),
    "fifo, helper fifo 1, switch 200 us": ("fifo", "fifo", SWITCH_INTERVAL_S, None),
    "normal, no helper": ("normal", None, None, None),
    "normal, slice 100 us": ("normal", None, None, FAIR_SLICE_S),
    "normal, helper normal": ("normal", "normal", None, None),
    "normal, helper normal, switch 200 us": ("normal", "normal", SWITCH_INTERVAL_S, None),
}


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        sum(range(200))


def _case(name: str, seconds: float, burst_s: float) -> dict[str, Any]:
    """One case in this process: the loop in the main thread; its lateness figures."""
    policy, helper, switch, fair_slice = CASES[name]
    stop = threading.Event()

    def helper_main() -> None:
        while not stop.wait(HELPER_PERIOD_S):
            _spin(burst_s)

    if helper is not None:
        threading.Thread(target=helper_main, daemon=True).start()
    request = RealtimeRequest(
        policy="fifo" if policy == "fifo" else None, priority=LOOP_PRIORITY,
        other_threads=OTHER_THREADS_PRIORITY if helper == "fifo" else None,
        switch_interval_s=switch, fair_slice_s=fair_slice)
    grant = apply_realtime(request)
    late = []
    missed = 0
    start = time.perf_counter()
    deadline = start + PERIOD_S
    while deadline < start + seconds:
        wait = deadline - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        late.append(time.perf_counter() - deadline)
        _spin(150e-6)  # the cycle's work
        behind = int((time.perf_counter() - deadline) // PERIOD_S)
        missed += behind  # periods passed over, as the loop passes over SYNCs
        deadline += (behind + 1) * PERIOD_S
    stop.set()
    data = np.array(late[100:]) * 1e6
    p50, p99, p999 = np.percentile(data, [50, 99, 99.9])
    return {"case": name, "wakeups": len(data), "missed_periods": missed,
            "missed_fraction": missed / (len(late) + missed),
            "late_p50_us": round(float(p50), 1),
            "late_p99_us": round(float(p99), 1), "late_p99_9_us": round(float(p999), 1),
            "late_max_us": round(float(data.max()), 1),
            "over_1ms_fraction": float(np.mean(data > 1000.0)),
            "refused": list(grant.refused)}


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=8.0, help="per case (default 8)")
    p.add_argument("--hogs", type=int, default=1, help="CPU-bound processes (default 1)")
    p.add_argument("--burst-us", type=float, default=1000.0,
                   help="the helper's Python work per wake-up, us (default 1000)")
    p.add_argument("--case", choices=sorted(CASES), help=argparse.SUPPRESS)
    p.add_argument("--only", choices=("fifo", "normal"),
                   help="only the cases of this loop policy (the first one is the baseline)")
    args = p.parse_args()
    if args.case:  # a child: one case, one JSON line
        print(json.dumps(_case(args.case, args.seconds, args.burst_us * 1e-6)))
        return 0
    load0 = os.getloadavg()
    hogs = [start_hog() for _ in range(args.hogs)]
    results = []
    try:
        for name in (n for n in CASES if args.only is None or CASES[n][0] == args.only):
            results.append(run_child(__file__, ["--case", name, "--seconds", str(args.seconds),
                                                "--burst-us", str(args.burst_us)],
                                     args.seconds + 60))
    finally:
        for hog in hogs:
            stop_process(hog, timeout=2.0)
    base = results[0]["late_p99_us"]
    figures = {"seconds_per_case": args.seconds, "hogs": args.hogs,
               "helper_burst_us": args.burst_us, "cases": results,
               "baseline_case": results[0]["case"],
               "loadavg_before": load0, "loadavg_after": os.getloadavg()}
    rows = [(r["case"], f"{r['late_p50_us']:.0f} / {r['late_p99_us']:.0f} / "
             f"{r['late_p99_9_us']:.0f} / {r['late_max_us']:.0f} us; over 1 ms "
             f"{r['over_1ms_fraction'] * 100:.2f} %, missed {r['missed_fraction'] * 100:.2f} %",
             "-", f"p99 {r['late_p99_us'] / base:.1f}x") for r in results]
    rows.append(load_row(load0))
    emit(f"loop wake-up lateness at 1 kHz beside a GIL-sharing helper, {args.hogs} hog(s) "
         "(p50 / p99 / p99.9 / max; over 1 ms; p99 vs the baseline)", figures, rows,
         as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
