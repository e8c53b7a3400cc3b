"""Where a soak's late ticks and latency tail come from: a kernel trace, tick by tick.

How it works: :class:`Ftrace` records the scheduler (``sched_switch``, ``sched_wakeup``),
the kernel's work items (``workqueue_execute_*``: the pty's ``flush_to_ldisc``), user page
faults and the ``write``/``read`` calls of the daemon's loop thread and of the emulator's
threads (its tick thread writes the SYNCs' frames when it holds them), in an ftrace
instance of its own (``/sys/kernel/tracing/instances/<name>``: other tracers are not
disturbed) on the ``mono`` clock, the one the daemon's ticks are stamped with.
:func:`parse` reads the text once, a block at a time (one ``findall`` per kind of event,
the switches and wake-ups kept as numpy columns), a thread's timeline (running, runnable,
asleep) is cut from those columns when first asked for, and :func:`classify` takes each
tick of interest (late, or in the top 1 % of host latency) apart into its stretches,
against each stretch's median over the run (every look-up a binary search: a 40 s
no-real-time trace, 930 k events, 1158 late ticks, parses in 3.7 s and classifies in
0.4 s, where the per-line parse and the per-tick scans took 2.1 + 6.6 s):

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
virtual machine's halted vCPU). Beside the causes, ``machine_silences``
(:func:`silence_figures`): the stretches over 1 ms in which no CPU switched or woke
anything, though the emulator's tick thread wakes every period (the whole machine stood
still: in a VM, the hypervisor ran someone else), and the late ticks that held one.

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
import itertools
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


# One pattern per kind of event, each found in a whole block of the text at once (``findall``
# in C: no Python per line); each starts with a literal, which the regex engine skips to.
_SWITCH = re.compile(rb"\[(\d+)\] \S+ +(\d+\.\d+): sched_switch: prev_comm=(.*?) "
                     rb"prev_pid=(\d+) prev_prio=(\d+) prev_state=(\S+) ==> "
                     rb"next_comm=(.*?) next_pid=(\d+) next_prio=(\d+)$", re.M)
_WAKEUP = re.compile(rb"\] \S+ +(\d+\.\d+): sched_wakeup: comm=.*? pid=(\d+) prio=\d+ "
                     rb"target_cpu=\d+$", re.M)
_OTHER = re.compile(rb"-(\d+) +\[\d+\] \S+ +(\d+\.\d+): (?:(sys_write)\(|(sys_read) ->|"
                    rb"(page_fault_user): |workqueue_execute_start: [^\n]*(flush_to_ldisc)$)",
                    re.M)
_BLOCK = 32 << 20
"""Bytes of text parsed at once."""


@dataclass
class Switches:
    """The ``sched_switch`` events as columns, in time order."""

    t: np.ndarray
    cpu: np.ndarray
    prev: np.ndarray
    runnable: np.ndarray
    """The thread switched out was still runnable (``prev_state`` R: preempted)."""
    next: np.ndarray

    @classmethod
    def of(cls, rows: list[tuple[float, int, int, str, int]]) -> Switches:
        """From (t, cpu, prev tid, prev state, next tid) rows."""
        return cls(np.array([r[0] for r in rows], dtype=float),
                   *(np.array([r[i] for r in rows], dtype=np.int64) for i in (1, 2)),
                   np.array([r[3].startswith("R") for r in rows], dtype=bool),
                   np.array([r[4] for r in rows], dtype=np.int64))


@dataclass
class Trace:
    """A parsed trace: switches per CPU, thread names, per-thread events.

    Built by hand (tests) from ``switches`` rows and ``wakeups`` lists; :func:`parse`
    fills the columns (``switch_columns``, ``wakeup_columns``) instead, which the
    timelines are cut from."""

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
    switch_columns: Switches | None = None
    """The switches as columns (None: made from ``switches`` when first needed)."""
    wakeup_columns: tuple[np.ndarray, np.ndarray] | None = None
    """(t, tid) of every wake-up, in time order (None: ``wakeups`` holds them)."""

    def __post_init__(self) -> None:
        self._cpu: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._timeline: dict[int, tuple[list[float], list[tuple[float, float, str, int]]]] = {}

    def _switches(self) -> Switches:
        if self.switch_columns is None:
            self.switch_columns = Switches.of(self.switches)
        return self.switch_columns

    def on_cpu(self, cpu: int) -> tuple[np.ndarray, np.ndarray]:
        """(switch times, tid switched in) of one CPU."""
        if cpu not in self._cpu:
            sw = self._switches()
            mine = sw.cpu == cpu
            self._cpu[cpu] = (sw.t[mine], sw.next[mine])
        return self._cpu[cpu]

    def ran(self, cpu: int, a: float, b: float) -> dict[int, float]:
        """tid -> seconds it ran on ``cpu`` within [a, b]."""
        ts, tids = self.on_cpu(cpu)
        out: dict[int, float] = collections.defaultdict(float)
        i = max(int(np.searchsorted(ts, a, "right")) - 1, 0)
        j = int(np.searchsorted(ts, b, "left"))
        if i >= j:
            return out
        starts = np.maximum(ts[i:j], a)
        ends = np.minimum(np.append(ts[i + 1:j + 1], b) if j >= len(ts) else ts[i + 1:j + 1], b)
        for tid, s, e in zip(tids[i:j].tolist(), starts.tolist(), ends.tolist(), strict=True):
            if e > s:
                out[tid] += e - s
        return out

    def cpus(self) -> list[int]:
        """The CPUs seen."""
        if not hasattr(self, "_cpus"):
            self._cpus = sorted(int(c) for c in np.unique(self._switches().cpu))
        return self._cpus

    def _wakeups_of(self, tid: int) -> np.ndarray:
        if self.wakeup_columns is None:
            return np.asarray(self.wakeups.get(tid, []), dtype=float)
        t, tids = self.wakeup_columns
        return t[tids == tid]

    def timeline(self, tid: int) -> tuple[list[float], list[tuple[float, float, str, int]]]:
        """(ends, [(start, end, "run" | "wait" | "sleep", cpu)]) of one thread."""
        if tid in self._timeline:
            return self._timeline[tid]
        sw = self._switches()
        mine = np.flatnonzero((sw.prev == tid) | (sw.next == tid))
        woke = self._wakeups_of(tid)
        times = np.concatenate((sw.t[mine], woke))
        kinds = np.concatenate((np.ones(len(mine), dtype=np.int8),
                                np.zeros(len(woke), dtype=np.int8)))
        order = np.lexsort((kinds, times))  # by time, a wake-up before a switch at one instant
        n = len(mine)
        cpu = sw.cpu[mine].tolist()
        switched_in = (sw.next[mine] == tid).tolist()
        runnable = sw.runnable[mine].tolist()
        out: list[tuple[float, float, str, int]] = []
        state, since, on = "", 0.0, -1
        for t, i in zip(times[order].tolist(), order.tolist(), strict=True):
            if i >= n:  # a wake-up
                if state == "sleep":
                    out.append((since, t, state, on))
                    state, since = "wait", t
                continue
            if state:
                out.append((since, t, state, on))
            if switched_in[i]:
                state, since, on = "run", t, cpu[i]
            else:
                state, since, on = ("wait" if runnable[i] else "sleep"), t, cpu[i]
        result = ([e for _, e, _, _ in out], out)
        self._timeline[tid] = result
        return result

    def states(self, tid: int, a: float, b: float) -> list[tuple[float, float, str, int]]:
        """The thread's stretches clipped to [a, b]."""
        ends, spans = self.timeline(tid)
        out = []
        for i in range(bisect.bisect_left(ends, a), len(spans)):
            s, e, st, c = spans[i]
            if s >= b:
                break
            s, e = max(s, a), min(e, b)
            if e > s:
                out.append((s, e, st, c))
        return out


def _blocks(path: Path) -> Iterable[bytes]:
    """The file's bytes in blocks of about :data:`_BLOCK`, each ending at a line's end."""
    with open(path, "rb") as f:
        rest = b""
        while chunk := f.read(_BLOCK):
            chunk = rest + chunk
            cut = chunk.rfind(b"\n") + 1
            if cut == 0:
                rest = chunk
                continue
            rest = chunk[cut:]
            yield chunk[:cut]
        if rest:
            yield rest + b"\n"


def _pairs(a: Iterable[Any], b: Iterable[Any]) -> Iterable[Any]:
    """a0, b0, a1, b1, ..."""
    return itertools.chain.from_iterable(zip(a, b, strict=True))


def _twice(flags: list[bool]) -> Iterable[bool]:
    return itertools.chain.from_iterable(zip(flags, flags, strict=True))


def _numbers(column: Iterable[bytes], dtype: type) -> np.ndarray:
    return np.asarray(list(column), dtype=np.bytes_).astype(dtype)


def parse(path: Path, since: float = 0.0) -> Trace:
    """Read an ftrace text file (events before ``since`` skipped), streamed once."""
    tr = Trace()
    sw_parts: list[tuple[np.ndarray, ...]] = []
    wk_parts: list[tuple[np.ndarray, np.ndarray]] = []
    names: dict[bytes, tuple[bytes, bytes]] = {}
    others: list[tuple[float, int, bytes]] = []
    for block in _blocks(path):
        rows = _SWITCH.findall(block)
        if rows:
            cpu, ts, pcomm, ppid, pprio, pstate, ncomm, npid, nprio = zip(*rows, strict=True)
            t = _numbers(ts, float)
            keep = t >= since
            # each switch names both threads (tid -> (comm, prio)), the last one seen kept
            named = zip(_pairs(ppid, npid), _pairs(zip(pcomm, pprio, strict=True),
                                                   zip(ncomm, nprio, strict=True)), strict=True)
            names.update(itertools.compress(named, _twice(keep.tolist())))
            sw_parts.append((t[keep], _numbers(cpu, np.int64)[keep],
                             _numbers(ppid, np.int64)[keep],
                             np.array([s.startswith(b"R") for s in pstate], dtype=bool)[keep],
                             _numbers(npid, np.int64)[keep]))
        rows = _WAKEUP.findall(block)
        if rows:
            ts, pid = zip(*rows, strict=True)
            t = _numbers(ts, float)
            keep = t >= since
            wk_parts.append((t[keep], _numbers(pid, np.int64)[keep]))
        for tid, ts, write, read, fault, flush in _OTHER.findall(block):
            t0 = float(ts)
            if t0 >= since:
                others.append((t0, int(tid), write or read or fault or flush))
    tr.switch_columns = Switches(*(np.concatenate(c) for c in zip(*sw_parts, strict=True))) \
        if sw_parts else Switches.of([])
    wt = np.concatenate([w[0] for w in wk_parts]) if wk_parts else np.zeros(0)
    wtid = np.concatenate([w[1] for w in wk_parts]) if wk_parts else np.zeros(0, dtype=np.int64)
    tr.wakeup_columns = (wt, wtid)
    for tid_b, (comm_b, prio_b) in names.items():
        tr.comm[int(tid_b)] = comm_b.decode(errors="replace")
        tr.prio[int(tid_b)] = int(prio_b)
    where = {b"sys_write": tr.writes, b"sys_read": tr.reads, b"page_fault_user": tr.faults}
    for t0, tid, kind in others:
        if kind == b"flush_to_ldisc":
            tr.ldisc.append((t0, tid))
        else:
            where[kind][tid].append(t0)
    tr.start = min([float(x.min()) for x in (tr.switch_columns.t, wt) if len(x)]
                   + [o[0] for o in others], default=tr.start)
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


#: no CPU's switch or wake-up for longer than this, s: the machine stood still
SILENCE_S = 1e-3
#: a stretch not running names the cause when it is this share of the excess ...
BLAME_SHARE = 0.3
#: ... and at least this long, s (a wake-up's own latency is ~10-30 us)
BLAME_MIN_S = 40e-6


def silences(tr: Trace, a: float, b: float, over_s: float = SILENCE_S) -> np.ndarray:
    """(start, end) rows of every stretch in [a, b] longer than ``over_s`` in which no CPU
    recorded a switch or a wake-up: the whole machine stopped (in a VM, the hypervisor ran
    someone else), for the emulator's tick thread is woken every period. Counted from the
    latest CPU's first switch on (each CPU's ring keeps its own newest events)."""
    sw = tr._switches()
    if not len(sw.t):
        return np.zeros((0, 2))
    woke = tr.wakeup_columns[0] if tr.wakeup_columns is not None else np.concatenate(
        [np.asarray(v, dtype=float) for v in tr.wakeups.values()] or [np.zeros(0)])
    a = max(a, *(float(sw.t[sw.cpu == c].min()) for c in tr.cpus()))
    t = np.sort(np.concatenate((sw.t, woke)))
    t = np.concatenate(([a], t[(t > a) & (t < b)], [b]))
    gap = np.diff(t)
    long = np.flatnonzero(gap > over_s)
    return np.column_stack((t[long], t[long + 1]))


def silence_figures(tr: Trace, run: Run) -> dict[str, Any]:
    """How often the machine stood still over 1 ms in the run, and the late ticks whose SYNC
    to commands span held such a stretch."""
    if not len(run.t):
        return {}
    quiet = silences(tr, float(run.t[0]), float(run.end[-1]))
    lengths = quiet[:, 1] - quiet[:, 0]
    late = np.flatnonzero(run.late)
    # a late tick [t, end] overlaps a stretch [s, e] when s < end and e > t
    i = np.searchsorted(quiet[:, 0], run.end[late])
    held = sum(1 for k, j in zip(late.tolist(), i.tolist(), strict=True)
               if j and quiet[j - 1, 1] > run.t[k])
    return {"over_1_ms": len(quiet), "over_2_ms": int(np.sum(lengths > 2e-3)),
            "max_ms": round(float(lengths.max()) * 1e3, 2) if len(quiet) else 0.0,
            "late_ticks_held": held, "late_ticks": len(late)}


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
    flushes = sorted(tr.ldisc, key=lambda x: x[0])  # the pty's deliveries, by time
    flush_t = np.array([x[0] for x in flushes], dtype=float)
    faults = np.sort(np.asarray(tr.faults.get(run.daemon, []), dtype=float))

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
                i = int(np.searchsorted(flush_t, wrote[k]))  # the first delivery after it
                if not kind and i < len(flush_t) and flush_t[i] <= arrive[k]:
                    kind, _, who = _blame(tr, run, flushes[i][1], wrote[k], arrive[k], set(),
                                          excess[part])
                    label = f"delivery: tty worker {kind or 'slow'} "
                else:
                    label = f"delivery: loop woken, {kind or 'slow'} "
        else:
            kind, _, who = _blame(tr, run, run.daemon, arrive[k], end[k], daemon_own,
                                  excess[part])
            n_faults = int(np.searchsorted(faults, end[k], "right")
                           - np.searchsorted(faults, arrive[k], "left"))
            if kind:
                label = f"host: {kind} "
            elif n_faults > 0:
                label, detail["faults"] = "host: page faults", n_faults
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
            "thread_runs": _thread_runs(tr, run),
            "machine_silences": silence_figures(tr, run)}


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
    print("the machine still over 1 ms:", out["machine_silences"])
    for name, figures in out["thread_runs"].items():
        print(f"  {name}: {figures}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
