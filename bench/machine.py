"""The machine's own floor for a 1 kHz loop: stalls, wake-up lateness and speed, whatever the code.

How it works. Each case runs in a fresh process pinned to one CPU at SCHED_FIFO
``PRIORITY`` (root; refused, it says so and runs at a normal priority), nothing of the
stack loaded:

- ``stalls``: the thread reads the clock in a tight loop in ``SPIN_WINDOW_S`` windows,
  resting ``REST_S`` between them (the kernel's fair server takes 50 ms of each second
  from a real-time thread that never sleeps while normal work waits: a window under it
  is never cut by that), and keeps every gap over ``GAPS_US[0]``: the CPU taken from a
  thread that wanted it (interrupts and the timer tick, and in a VM the hypervisor's exits
  and other tenants). Per second spun: gaps over each of ``GAPS_US``; the longest; the
  share of time lost; the CPU's steal time (``/proc/stat``) across the case.
- ``wake``: the thread sleeps to absolute deadlines ``PERIOD_S`` apart and does nothing
  else (cyclictest's measurement): how late it runs again, p50 / p99 / p99.9 / max, the
  share over 50 us, how often a whole period late (a 1 kHz loop would skip a SYNC), and
  the period jitter p99 (``bench/emulator.py``'s SYNC jitter figure
  for one wake-up; a SYNC that a host sees passes three: the emulator's timer, the pty's
  kernel worker and the host's read); ``wake, polling``: the same with the CPU wake-up
  latency held at 0 (PM QoS, ``RealtimeRequest.cpu_latency_us``: idle CPUs poll instead of
  halting); ``wake, C``: the bare wake-up in C (the system's ``cc``), the machine without
  the interpreter.
- ``speed``: :func:`speed_us`, a fixed pure-Python workload timed ``SPEED_ROUNDS``
  times in this process (the median), at the start and the end. ``bench/soak.py`` and
  ``bench/emulator.py`` print it before and after their runs (``machine_speed_us``), so
  their figures can be set against the spell of the machine they ran in.

A loop's SYNC period can be no steadier than the bare wake-up and no freer of stalls than
the spinner, whatever its code. Run it alone (it spins each CPU in turn).

    python bench/machine.py [--json] [--seconds 5] [--cpus 0,1] [--cases 'stalls,wake C'] [--hog]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import json
import os
import shutil
import subprocess
import tempfile
import time
from typing import Any

import numpy as np

from bench._report import emit, load_row, parser, run_child
from fo_firmware_host.daemon.workers import die_with_parent
from fo_firmware_host.emulated import stop_process
from fo_firmware_host.realtime import RealtimeRequest, apply_realtime

PRIORITY = 50
PERIOD_S = 0.001
SPIN_WINDOW_S = 0.4
REST_S = 0.1
GAPS_US = (20, 50, 100, 200, 1000)
WAKE_LATE_US = 50.0
SPEED_ROUNDS = 31
HOG = "while True: pass"
CASES = ("stalls", "wake", "wake, polling", "wake, C")
#: ``wake, C``: the same bare wake-up in C (built with the system's ``cc``): what the
#: machine gives without the interpreter; its lateness in ns, one int64 per wake-up, on stdout
WAKE_C = r"""
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <time.h>
int main(int argc, char **argv) {
    long n = atol(argv[1]);
    mlockall(MCL_CURRENT | MCL_FUTURE);  /* as the Python case's process: no page faults */
    int64_t *late = malloc(n * sizeof *late);
    struct timespec at, now;
    clock_gettime(CLOCK_MONOTONIC, &at);
    int64_t behind = 0;  /* whole periods late: passed over, as the Python case does */
    for (long i = 0; i < n; i++) {
        at.tv_nsec += 1000000 * (1 + behind);
        while (at.tv_nsec >= 1000000000) { at.tv_nsec -= 1000000000; at.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &at, NULL);
        clock_gettime(CLOCK_MONOTONIC, &now);
        late[i] = (int64_t)(now.tv_sec - at.tv_sec) * 1000000000 + (now.tv_nsec - at.tv_nsec);
        behind = late[i] / 1000000;
    }
    fwrite(late, sizeof *late, n, stdout);
    return 0;
}
"""


def _work() -> int:
    total = 0
    for i in range(5000):
        total += i * i % 7
    return total


def speed_us(rounds: int = SPEED_ROUNDS) -> float:
    """The median time of a fixed pure-Python workload, us (~0.2 ms in this VM's fast spells,
    ~0.4 ms in its slow ones): the machine's speed now, which on a shared VM drifts."""
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        _work()
        times.append(time.perf_counter() - t0)
    return round(float(np.median(times)) * 1e6, 1)


def start_hog() -> subprocess.Popen[bytes]:
    """One CPU-bound process at normal priority (dies with this one)."""
    return subprocess.Popen([sys.executable, "-c", HOG], preexec_fn=die_with_parent)


def _steal_ms(cpu: int) -> float:
    """The CPU's steal time so far (``/proc/stat``, in USER_HZ ticks), ms."""
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(f"cpu{cpu} "):
                return int(line.split()[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    return 0.0


def stall_figures(gaps_us: np.ndarray, spun_s: float) -> dict[str, Any]:
    """Gaps per second over each threshold, the longest and the share of time lost."""
    figures: dict[str, Any] = {f"over_{g}_us_per_s": round(float(np.sum(gaps_us > g)) / spun_s, 1)
                               for g in GAPS_US}
    figures["max_us"] = round(float(gaps_us.max()), 1) if gaps_us.size else 0.0
    figures["lost_fraction"] = float(gaps_us.sum()) * 1e-6 / spun_s
    return figures


def _stalls(seconds: float) -> dict[str, Any]:
    pc = time.perf_counter_ns
    threshold = GAPS_US[0] * 1000
    gaps: list[int] = []
    spun = 0
    end_all = time.monotonic() + seconds
    while time.monotonic() < end_all:
        start = last = pc()
        end = start + int(SPIN_WINDOW_S * 1e9)
        while last < end:
            now = pc()
            if now - last > threshold:
                gaps.append(now - last)
            last = now
        spun += last - start
        time.sleep(REST_S)
    return {"spun_s": round(spun * 1e-9, 2),
            **stall_figures(np.array(gaps, dtype=float) * 1e-3, spun * 1e-9)}


def wake_figures(late_us: np.ndarray) -> dict[str, Any]:
    """Wake-up lateness p50 / p99 / p99.9 / max, the share over ``WAKE_LATE_US``, how often
    a whole period late (per minute: a 1 kHz loop's skipped SYNC), and the period jitter
    p99 (``|period - PERIOD_S|`` between wake-ups: ``bench/emulator.py``'s SYNC jitter, of
    one bare wake-up instead of a SYNC's three)."""
    p50, p99, p999 = np.percentile(late_us, [50, 99, 99.9])
    return {"wakeups": int(late_us.size), "late_p50_us": round(float(p50), 1),
            "late_p99_us": round(float(p99), 1), "late_p99_9_us": round(float(p999), 1),
            "late_max_us": round(float(late_us.max()), 1),
            "over_50_us_fraction": float(np.mean(late_us > WAKE_LATE_US)),
            "over_period_per_min": round(float(np.sum(late_us > PERIOD_S * 1e6))
                                         / (late_us.size * PERIOD_S) * 60.0, 1),
            "jitter_p99_us": round(float(np.percentile(np.abs(np.diff(late_us)), 99)), 1)}


def _wake(seconds: float) -> dict[str, Any]:
    late = []  # a wake-up a period late stands in for the one passed over (as a SYNC would)
    start = time.perf_counter()
    deadline = start + PERIOD_S
    while deadline < start + seconds:
        wait = deadline - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        now = time.perf_counter()
        late.append(now - deadline)
        deadline += (int((now - deadline) // PERIOD_S) + 1) * PERIOD_S
    return wake_figures(np.array(late[100:]) * 1e6)


def _build_wake_c(directory: Path) -> Path:
    """:data:`WAKE_C` built with the system's ``cc`` in ``directory``."""
    src, exe = directory / "wake.c", directory / "wake"
    src.write_text(WAKE_C)
    subprocess.run(["cc", "-O2", "-o", str(exe), str(src)], check=True, timeout=60)
    return exe


def _wake_c(exe: Path, seconds: float) -> dict[str, Any]:
    """:func:`_wake` in C, a child of this process: its scheduling, CPU and wake-up latency
    request hold for the child; it locks its own memory."""
    out = subprocess.run([str(exe), str(round(seconds / PERIOD_S))], capture_output=True,
                         check=True, timeout=seconds + 30).stdout
    return wake_figures(np.frombuffer(out, dtype=np.int64)[100:] * 1e-3)


def _case(name: str, cpu: int, seconds: float) -> dict[str, Any]:
    """One case in this process on ``cpu``."""
    if name == "wake, C" and shutil.which("cc") is None:
        return {"case": name, "cpu": cpu, "skipped": "no C compiler (cc)"}
    grant = apply_realtime(RealtimeRequest(
        policy="fifo", priority=PRIORITY, cpus=(cpu,), lock_memory=True, freeze_gc=True,
        cpu_latency_us=0 if name == "wake, polling" else None))
    with tempfile.TemporaryDirectory(prefix="fo-machine-") as tmp:
        exe = _build_wake_c(Path(tmp)) if name == "wake, C" else None  # before the clock
        steal0 = _steal_ms(cpu)
        figures = (_stalls(seconds) if name == "stalls" else
                   _wake(seconds) if exe is None else _wake_c(exe, seconds))
        steal = (_steal_ms(cpu) - steal0) / seconds
    return {"case": name, "cpu": cpu, **figures, "steal_ms_per_s": round(steal, 2),
            "refused": list(grant.refused)}


def _cases(text: str) -> tuple[str, ...]:
    by_key = {name.replace(",", ""): name for name in CASES}
    try:
        return tuple(by_key[key.strip()] for key in text.split(","))
    except KeyError as exc:
        raise argparse.ArgumentTypeError(f"no case {exc}; cases: {', '.join(by_key)}") from None


def _cpus(text: str) -> list[int]:
    return [int(c) for c in text.split(",")]


def _row(r: dict[str, Any]) -> tuple[str, str, str, str]:
    name = f"{r['case']}, CPU {r['cpu']}"
    if "skipped" in r:
        return (name, f"skipped: {r['skipped']}", "-", "-")
    if r["refused"]:
        name += " (refused: " + "; ".join(r["refused"]) + ")"
    if r["case"] == "stalls":
        value = (f"gaps/s over 20/50/100/200 us: {r['over_20_us_per_s']:g} / "
                 f"{r['over_50_us_per_s']:g} / {r['over_100_us_per_s']:g} / "
                 f"{r['over_200_us_per_s']:g}; max {r['max_us']:.0f} us; lost "
                 f"{r['lost_fraction'] * 100:.2f} %")
    else:
        value = (f"{r['late_p50_us']:.0f} / {r['late_p99_us']:.0f} / {r['late_p99_9_us']:.0f} / "
                 f"{r['late_max_us']:.0f} us; over 50 us {r['over_50_us_fraction'] * 100:.2f} %; "
                 f"a period late {r['over_period_per_min']:g}/min; "
                 f"period jitter p99 {r['jitter_p99_us']:.0f} us")
    return (name, value + f"; steal {r['steal_ms_per_s']:g} ms/s", "-", "-")


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="per case (default 5)")
    p.add_argument("--cpus", type=_cpus, default=sorted(os.sched_getaffinity(0)),
                   help="CPUs to probe, comma-separated (default: every CPU allowed)")
    p.add_argument("--cases", type=_cases, default=CASES,
                   help="cases to run, comma-separated: stalls, wake, wake polling, wake C "
                        "(default: all)")
    p.add_argument("--hog", action="store_true",
                   help="a CPU-bound process at normal priority beside every case (the soak's "
                        "--hog: the machine busy as a lab PC running a VR program is)")
    p.add_argument("--case", choices=CASES, help="run one case here (a child)")
    args = p.parse_args()
    if args.case:
        print(json.dumps(_case(args.case, args.cpus[0], args.seconds)))
        return 0
    load0 = os.getloadavg()
    speed0 = speed_us()
    results = []
    hog = start_hog() if args.hog else None
    try:
        for name in args.cases:
            for cpu in args.cpus:
                results.append(run_child(__file__, ["--case", name, "--cpus", str(cpu),
                                                    "--seconds", str(args.seconds)],
                                         args.seconds + 60))
    finally:
        stop_process(hog, timeout=2.0)
    figures = {"seconds_per_case": args.seconds, "hog": args.hog, "cases": results,
               "speed_us": [speed0, speed_us()],
               "loadavg_before": load0, "loadavg_after": os.getloadavg()}
    rows = [_row(r) for r in results]
    rows.append(("speed: a fixed workload before / after", "{} / {} us".format(
        *figures["speed_us"]), "-", "-"))
    rows.append(load_row(load0))
    emit(f"the machine's floor{', beside a hog' if args.hog else ''}: stalls of a spinning "
         "thread (gaps/s), wake-up lateness (p50 / p99 / p99.9 / max), speed", figures, rows,
         as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
