"""Where a soak's late ticks and latency tail come from: a kernel trace, tick by tick.

How it works: :class:`Ftrace` records the scheduler (``sched_switch``, ``sched_wakeup``),
the kernel's work items (``workqueue_execute_*``: the pty's ``flush_to_ldisc``), user page
faults and the ``write``/``read`` calls of the daemon's loop thread and of the emulator's
threads (its tick thread writes the SYNCs' frames when it holds them), in an ftrace
instance of its own (``/sys/kernel/tracing/instances/<name>``: other tracers are not
disturbed) on the ``mono`` clock, the one the daemon's ticks are stamped with.
:func:`parse` turns the text into per-thread timelines (running, runnable, asleep) and
:func:`classify` takes each tick of interest (late, or in the top 1 % of host latency)
apart into its stretches, against each stretch's median over the run:

- ``emulator``: the emulator's write of this SYNC's frames came late (its main thread
  runnable but not running: ``preempted by <who>``; asleep while one of its own threads
  ran: ``GIL held by <thread>``; asleep else: ``woke late``, its timer's wake-up; else
  ``ran long``);
- ``delivery``: that write -> the daemon's read of it (the pty's kernel worker waiting, the
  loop's thread woken but not running, or the loop still busy with the tick before:
  ``previous tick``);
- ``host``: the daemon's read -> its commands out (host latency: runnable, ``preempted by
  <who>``; asleep while a thread of its own ran, ``GIL held by <thread>``; ``page faults``;
  else ``CPU``: the work itself, the law's compute when it is half the excess, else the
  pump and the send).

The largest excess names the tick's cause; ``who`` is another process's thread named by
its command and scheduling class (``rt<prio>`` for a real-time one), so another job's
real-time work on the same CPUs shows as such. A real-time thread left runnable while a
normally scheduled one ran is ``rt kept waiting``: the kernel did not preempt that one,
either its fair server (50 ms a second for normal work once real-time work took the rest)
or, far more often on these machines, a kernel without full preemption (``PREEMPT_NONE``,
the default of a ``PREEMPT_DYNAMIC`` build without ``preempt=full``): a program inside
the kernel keeps the CPU until it returns to user space, 1-3 ms in the quiet trace of
session 11. Runnable while a CPU's idle task ran: ``on an idle CPU slow to wake`` (a
virtual machine's halted vCPU).

    python bench/soak.py --seconds 25 --hog --realtime --trace DIR   # records and classifies
    python bench/soak_trace.py DIR [--json]                          # again, from DIR
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import bisect
import collections
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

TRACING = Path("/sys/kernel/tracing")
EVENTS = ("sched:sched_switch", "sched:sched_wakeup", "workqueue:workqueue_execute_start",
          "exceptions:page_fault_user", "syscalls:sys_enter_write", "syscalls:sys_exit_read")
_FILTERED = ("syscalls/sys_enter_write", "syscalls/sys_exit_read", "exceptions/page_fault_user")


class Ftrace:
    """An ftrace instance recording :data:`EVENTS` (``with Ftrace(name) as tr: ...``)."""

    def __init__(self, name: str = "fo-soak", buffer_kb: int = 100_000) -> None:
        self.dir = TRACING / "instances" / name
        self.buffer_kb = buffer_kb

    def _put(self, rel: str, text: str) -> None:
        (self.dir / rel).write_text(text)

    def __enter__(self) -> Ftrace:
        self.dir.mkdir(exist_ok=True)
        self._put("tracing_on", "0")
        self._put("trace_clock", "mono")
        self._put("buffer_size_kb", str(self.buffer_kb))
        self._put("set_event", "\n".join(EVENTS) + "\n")
        self._put("trace", "")
        self._put("tracing_on", "1")
        return self

    def follow(self, pids: Iterable[int]) -> None:
        """Keep the system calls and page faults of these threads only."""
        cond = " || ".join(f"common_pid == {p}" for p in pids)
        for rel in _FILTERED:
            self._put(f"events/{rel}/filter", cond)

    def save(self, path: Path) -> None:
        """Stop and write the trace's text to ``path``."""
        self._put("tracing_on", "0")
        with open(self.dir / "trace", "rb") as src, open(path, "wb") as dst:
            while chunk := src.read(1 << 20):
                dst.write(chunk)

    def __exit__(self, *exc: object) -> None:
        self._put("tracing_on", "0")
        for rel in _FILTERED:
            self._put(f"events/{rel}/filter", "0")
        self._put("set_event", "")
        self._put("trace", "")
        self.dir.rmdir()


_LINE = re.compile(r"^\s*.+?-(\d+)\s+\[(\d+)\]\s+\S+\s+([\d.]+): (\w+)(?::\s|\(|\s->)(.*)$")
_SWITCH = re.compile(r"prev_comm=(.*) prev_pid=(\d+) prev_prio=(\d+) prev_state=(\S+) ==> "
                     r"next_comm=(.*) next_pid=(\d+) next_prio=(\d+)")
_WAKEUP = re.compile(r"comm=(.*) pid=(\d+) prio=(\d+) target_cpu=(\d+)")


@dataclass
class Trace:
    """A parsed trace: switches per CPU, thread names, per-thread events."""

    switches: list[tuple[float, int, int, str, int]] = field(default_factory=list)
    """(t, cpu, prev tid, prev state, next tid)"""
    wakeups: dict[int, list[float]] = field(default_factory=lambda: collections.defaultdict(list))
    faults: dict[int, list[float]] = field(default_factory=lambda: collections.defaultdict(list))
    writes: dict[int, list[float]] = field(default_factory=lambda: collections.defaultdict(list))
    reads: dict[int, list[float]] = field(default_factory=lambda: collections.defaultdict(list))
    ldisc: list[tuple[float, int]] = field(default_factory=list)
    """(t, worker tid) of each ``flush_to_ldisc`` start (the pty's delivery)."""
    comm: dict[int, str] = field(default_factory=dict)
    prio: dict[int, int] = field(default_factory=dict)
    start: float = float("inf")
    """The first event's time (an overwritten ring keeps only the newest)."""

    def __post_init__(self) -> None:
        self._cpu: dict[int, tuple[list[float], list[int]]] = {}
        self._timeline: dict[int, tuple[list[float], list[tuple[float, float, str, int]]]] = {}

    def on_cpu(self, cpu: int) -> tuple[list[float], list[int]]:
        """(switch times, tid switched in) of one CPU."""
        if cpu not in self._cpu:
            ts, tids = [], []
            for t, c, _, _, nxt in self.switches:
                if c == cpu:
                    ts.append(t)
                    tids.append(nxt)
            self._cpu[cpu] = (ts, tids)
        return self._cpu[cpu]

    def ran(self, cpu: int, a: float, b: float) -> dict[int, float]:
        """tid -> seconds it ran on ``cpu`` within [a, b]."""
        ts, tids = self.on_cpu(cpu)
        out: dict[int, float] = collections.defaultdict(float)
        i = max(bisect.bisect_right(ts, a) - 1, 0)
        while i < len(ts) and ts[i] < b:
            s, e = max(ts[i], a), min(ts[i + 1] if i + 1 < len(ts) else b, b)
            if e > s:
                out[tids[i]] += e - s
            i += 1
        return out

    def cpus(self) -> list[int]:
        """The CPUs seen."""
        if not hasattr(self, "_cpus"):
            self._cpus = sorted({c for _, c, _, _, _ in self.switches})
        return self._cpus

    def timeline(self, tid: int) -> tuple[list[float], list[tuple[float, float, str, int]]]:
        """(ends, [(start, end, "run" | "wait" | "sleep", cpu)]) of one thread."""
        if tid in self._timeline:
            return self._timeline[tid]
        events: list[tuple[float, int, int, int, str, int]] = [
            (t, 1, c, prev, st, nxt) for t, c, prev, st, nxt in self.switches
            if prev == tid or nxt == tid]
        events += [(t, 0, -1, 0, "", 0) for t in self.wakeups.get(tid, [])]
        events.sort(key=lambda e: (e[0], e[1]))
        out: list[tuple[float, float, str, int]] = []
        state, since, cpu = "", 0.0, -1
        for t, kind, c, _prev, st, nxt in events:
            if kind == 0:
                if state == "sleep":
                    out.append((since, t, state, cpu))
                    state, since = "wait", t
                continue
            if state:
                out.append((since, t, state, cpu))
            if nxt == tid:
                state, since, cpu = "run", t, c
            else:
                state, since, cpu = ("wait" if st.startswith("R") else "sleep"), t, c
        result = ([e for _, e, _, _ in out], out)
        self._timeline[tid] = result
        return result

    def states(self, tid: int, a: float, b: float) -> list[tuple[float, float, str, int]]:
        """The thread's stretches clipped to [a, b]."""
        ends, spans = self.timeline(tid)
        out = []
        for s, e, st, c in spans[bisect.bisect_left(ends, a):]:
            if s >= b:
                break
            s, e = max(s, a), min(e, b)
            if e > s:
                out.append((s, e, st, c))
        return out


def parse(path: Path, since: float = 0.0) -> Trace:
    """Read an ftrace text file (events before ``since`` skipped)."""
    tr = Trace()
    with open(path, errors="replace") as f:
        for line in f:
            m = _LINE.match(line)
            if m is None:
                continue
            tid_s, cpu_s, ts_s, event, rest = m.groups()
            ts = float(ts_s)
            if ts < since:
                continue
            if ts < tr.start:
                tr.start = ts
            tid = int(tid_s)
            if event == "sched_switch":
                s = _SWITCH.match(rest)
                if s is None:
                    continue
                prev, nxt = int(s.group(2)), int(s.group(6))
                tr.comm[prev], tr.comm[nxt] = s.group(1), s.group(5)
                tr.prio[prev], tr.prio[nxt] = int(s.group(3)), int(s.group(7))
                tr.switches.append((ts, int(cpu_s), prev, s.group(4), nxt))
            elif event == "sched_wakeup":
                w = _WAKEUP.match(rest)
                if w is not None:
                    tr.wakeups[int(w.group(2))].append(ts)
            elif event == "workqueue_execute_start":
                if rest.endswith("flush_to_ldisc"):
                    tr.ldisc.append((ts, tid))
            elif event == "page_fault_user":
                tr.faults[tid].append(ts)
            elif event == "sys_write":
                tr.writes[tid].append(ts)
            elif event == "sys_read":
                tr.reads[tid].append(ts)
    return tr


@dataclass
class Run:
    """What :func:`classify` needs besides the trace (``bench/soak.py --trace`` saves it)."""

    t: np.ndarray
    """Each tick's SYNC time (CLOCK_MONOTONIC s)."""
    end: np.ndarray
    """Each tick's end (its commands written), s."""
    late: np.ndarray
    latency: np.ndarray
    """Host latency per tick, s (NaN: none)."""
    compute: np.ndarray
    """The law's compute per tick, s."""
    daemon: int
    threads: dict[int, str]
    """The daemon's threads (native id -> name; the loop's is the process id)."""
    emulator: int
    emulator_tasks: list[int]
    period_s: float = 1e-3
    """The SYNC period of the run (1 ms on serial, 3 ms on classic CAN)."""

    def name(self, tid: int, tr: Trace) -> str:
        if tid in self.threads:
            return "daemon " + self.threads[tid]
        if tid == self.emulator:
            return "emulator main"
        if tid in self.emulator_tasks:  # by its name: the tick thread is hil_mock-tick
            return f"emulator thread {tr.comm.get(tid, '?')}"
        comm = tr.comm.get(tid, "?")
        comm = re.sub(r"[-/:]\d+.*$", "", comm) if comm.startswith("kworker") else comm
        prio = tr.prio.get(tid, 120)
        return f"{comm} (rt{99 - prio})" if prio < 100 else comm


def _before(times: list[float], t: float) -> float | None:
    i = bisect.bisect_right(times, t)
    return times[i - 1] if i else None


def _after(times: list[float], t: float) -> float:
    i = bisect.bisect_left(times, t)
    return times[i] if i < len(times) else np.nan


def _last_in(times: list[float], a: float, b: float) -> float:
    """The last of ``times`` in [a, b] (NaN: none)."""
    t = _before(times, b)
    return t if t is not None and t >= a else np.nan


#: a SYNC's write is looked for from this long before its usual instant, s
SLOT_S = 0.4e-3


def _blame(tr: Trace, run: Run, tid: int, a: float, b: float, own: set[int], excess: float
           ) -> tuple[str, float, dict[str, float]]:
    """What kept thread ``tid`` from running in [a, b], when it explains at least
    :data:`BLAME_SHARE` of ``excess``: ("preempted" | "GIL" | "rt kept waiting", seconds,
    who); ("", 0, {}) when it ran (the work itself)."""
    waited: dict[str, float] = collections.defaultdict(float)
    gil: dict[str, float] = collections.defaultdict(float)
    normal: dict[str, float] = collections.defaultdict(float)
    rt_thread = tr.prio.get(tid, 120) < 100
    for s, e, st, cpu in tr.states(tid, a, b):
        if st == "wait":
            for other, d in tr.ran(cpu, s, e).items():
                waited[run.name(other, tr)] += d
                if rt_thread and tr.prio.get(other, 120) >= 100:
                    normal[run.name(other, tr)] += d
        elif st == "sleep":
            for cpu2 in tr.cpus():
                for other, d in tr.ran(cpu2, s, e).items():
                    if other in own and other != tid:
                        gil[run.name(other, tr)] += d
    floor = max(BLAME_SHARE * excess, BLAME_MIN_S)
    w, g, n = sum(waited.values()), sum(gil.values()), sum(normal.values())
    if n >= floor:  # a real-time thread runnable while a normal one ran: not preempted
        return "rt kept waiting", n, dict(normal)
    if w >= g and w >= floor:
        return "preempted", w, dict(waited)
    if g >= floor:
        return "GIL", g, dict(gil)
    return "", 0.0, {}


#: a stretch not running names the cause when it is this share of the excess ...
BLAME_SHARE = 0.3
#: ... and at least this long, s (a wake-up's own latency is ~10-30 us)
BLAME_MIN_S = 40e-6


def classify(tr: Trace, run: Run, top_share: float = 0.01) -> dict[str, Any]:
    """Cause counts of the late ticks and of the top ``top_share`` host latencies."""
    keep = run.t > tr.start + 0.01  # ticks the trace saw from their SYNC on
    t, end, late = run.t[keep], run.end[keep], run.late[keep]
    lat = np.nan_to_num(run.latency[keep])
    arrive = end - lat
    emu_own = {run.emulator, *run.emulator_tasks}
    # the emulator's thread that writes the SYNCs' frames: its tick thread when it holds
    # them, else the main thread (the one with the most writes)
    writer = max(sorted(emu_own), key=lambda tid: len(tr.writes.get(tid, [])))
    emu_w = tr.writes.get(writer, [])
    host_r = tr.reads.get(run.daemon, [])
    n = len(t)
    # the emulator's write of SYNC k: the last before the host read it, in SYNC k's slot
    # (from SLOT_S before its usual instant on; when the host read it later, the loop was
    # behind and a later SYNC's write would not be this one's)
    first = np.array([_after(emu_w, t[k] - SLOT_S) for k in range(n)])
    usual = float(np.nanmedian(first - t)) if n else 0.0
    slot = t + usual - SLOT_S
    # a write later than its slot (a stalled emulator: it then writes this SYNC's frames
    # and the next's at once) is the first one after the slot, if before the host's read
    wrote = np.array([_last_in(emu_w, slot[k], min(arrive[k], slot[k] + run.period_s))
                      for k in range(n)])
    for k in np.flatnonzero(~np.isfinite(wrote)):
        late_write = _after(emu_w, slot[k])
        wrote[k] = late_write if late_write <= arrive[k] else np.nan
    read = np.array([_before(host_r, end[k] - 1e-9) or np.nan for k in range(n)])
    emu_part = wrote - t
    delivery = arrive - wrote
    base = {name: float(np.nanmedian(x)) for name, x in
            (("emulator", emu_part), ("delivery", delivery), ("host", lat))}
    compute = run.compute[keep]
    base_compute = float(np.nanmedian(compute)) if np.isfinite(compute).any() else 0.0
    daemon_own = set(run.threads)

    def cause(k: int) -> tuple[str, dict[str, Any]]:
        excess = {"emulator": emu_part[k] - base["emulator"],
                  "delivery": delivery[k] - base["delivery"], "host": lat[k] - base["host"]}
        excess = {key: (0.0 if not np.isfinite(v) else float(v)) for key, v in excess.items()}
        part = max(excess, key=lambda key: excess[key])
        detail: dict[str, Any] = {"excess_us": {key: round(v * 1e6) for key, v in excess.items()}}
        if part == "emulator" and not np.isfinite(wrote[k]):  # no write of it in the slot
            kind, who, label = "", {}, "emulator: its write not seen"
        elif part == "emulator":
            a = wrote[k] - max(excess[part], 0.0) - 2e-4
            kind, _, who = _blame(tr, run, writer, a, wrote[k], emu_own, excess[part])
            if kind:
                label = f"emulator: {kind} "
            else:
                asleep = sum(e - s for s, e, st, _ in tr.states(writer, a, wrote[k])
                             if st == "sleep")
                label = "emulator: woke late (asleep)" if asleep > 0.5 * excess[part] \
                    else "emulator: ran long"
        elif part == "delivery":
            prev_end = end[k - 1] if k else -np.inf
            if prev_end > wrote[k]:
                kind, who = "previous tick", {}
                label = "delivery: the loop busy with the tick before"
            else:
                kind, _, who = _blame(tr, run, run.daemon, wrote[k], arrive[k], daemon_own,
                                      excess[part])
                workers = [w for ts, w in tr.ldisc if wrote[k] <= ts <= arrive[k]]
                if not kind and workers:
                    kind, _, who = _blame(tr, run, workers[0], wrote[k], arrive[k], set(),
                                          excess[part])
                    label = f"delivery: tty worker {kind or 'slow'} "
                else:
                    label = f"delivery: loop woken, {kind or 'slow'} "
        else:
            kind, _, who = _blame(tr, run, run.daemon, arrive[k], end[k], daemon_own,
                                  excess[part])
            faults = [x for x in tr.faults.get(run.daemon, []) if arrive[k] <= x <= end[k]]
            if kind:
                label = f"host: {kind} "
            elif faults:
                label, who = "host: page faults", {"faults": len(faults)}
            elif not np.isfinite(compute[k]):
                label = "host: CPU"
            elif compute[k] - base_compute > 0.5 * excess[part]:
                label = "host: CPU, the law"
            else:
                label = "host: CPU, the pump and the send"
        top = max(who, key=lambda key: who[key]) if who else ""
        if kind in ("preempted", "GIL", "rt kept waiting") and top.startswith("swapper"):
            # runnable beside the idle task: an idle CPU slow to take it (a VM's halted vCPU)
            label = label.replace(f"{kind} ", "") + "on an idle CPU slow to wake"
        elif kind in ("preempted", "GIL", "rt kept waiting") and top:
            label += f"by {top}" if kind != "GIL" else f"held by {top}"
        detail["who_us"] = {key: round(v * 1e6) for key, v in sorted(
            who.items(), key=lambda kv: -kv[1])[:3]}
        detail["read_to_end_us"] = round((end[k] - read[k]) * 1e6) if np.isfinite(read[k]) else None
        return label.strip(), detail

    def tally(ticks: np.ndarray) -> dict[str, Any]:
        counts: collections.Counter[str] = collections.Counter()
        examples: dict[str, Any] = {}
        for k in ticks:
            label, detail = cause(int(k))
            counts[label] += 1
            examples.setdefault(label, {"tick": int(k), "t": round(float(t[k]), 6), **detail})
        return {"count": len(ticks), "causes": dict(counts.most_common()),
                "example": examples}

    order = np.argsort(lat)
    top = np.sort(order[-max(int(n * top_share), 1):]) if n else order
    return {"baseline_us": {k: round(v * 1e6, 1) for k, v in base.items()},
            "ticks": int(n), "late": tally(np.flatnonzero(late)),
            "latency_top": {"threshold_us": round(float(lat[top].min()) * 1e6, 1)
                            if len(top) else None, **tally(top)},
            "thread_runs": _thread_runs(tr, run)}


def _thread_runs(tr: Trace, run: Run) -> dict[str, Any]:
    """CPU time and longest stretch on a CPU of every thread but the two main ones."""
    if not len(run.t):
        return {}
    a, b = float(run.t[0]), float(run.end[-1])
    out = {}
    for tid in [*run.threads, *run.emulator_tasks]:
        if tid in (run.daemon, run.emulator):
            continue
        spans = [(s, e) for s, e, st, _ in tr.states(tid, a, b) if st == "run"]
        if spans:
            out[f"{run.name(tid, tr)} {tid}"] = {
                "runs": len(spans), "cpu_ms": round(sum(e - s for s, e in spans) * 1e3, 2),
                "longest_us": round(max(e - s for s, e in spans) * 1e6)}
    return out


def load_run(directory: Path) -> Run:
    """The run saved by ``bench/soak.py --trace`` in ``directory``."""
    d = np.load(directory / "ticks.npz")
    meta = json.loads((directory / "run.json").read_text())
    compute = d["compute"] if "compute" in d else np.full(len(d["t"]), np.nan)
    return Run(d["t"], d["end"], d["late"], d["latency"], compute, int(meta["daemon"]),
               {int(k): v for k, v in meta["threads"].items()}, int(meta["emulator"]),
               [int(x) for x in meta["emulator_tasks"]], float(meta.get("period_s", 1e-3)))


def analyse(directory: Path) -> dict[str, Any]:
    """:func:`classify` of a saved run (``trace.txt``, ``ticks.npz``, ``run.json``)."""
    run = load_run(directory)
    since = float(run.t[0]) - 0.05 if len(run.t) else 0.0
    return classify(parse(directory / "trace.txt", since), run)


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
    for what in ("late", "latency_top"):
        print(f"{what}: {out[what]['count']} ticks")
        for label, count in out[what]["causes"].items():
            print(f"  {count:5d}  {label}")
    print("baseline (median) us:", out["baseline_us"])
    for name, figures in out["thread_runs"].items():
        print(f"  {name}: {figures}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
