"""Opt-in real-time process set-up: scheduling policy, CPU affinity, memory lock, GC.

How it works: :func:`apply_realtime` takes a :class:`RealtimeRequest` and asks
the kernel for each part in turn (``sched_setscheduler``, ``sched_setaffinity``,
``mlockall`` through libc). A part the system refuses is not an error: it is
recorded as one line in :attr:`RealtimeGrant.refused` and the caller prints
it as a warning and goes on. The garbage collector is handled by
:class:`GcGuard`: after start-up the live objects are frozen (``gc.freeze``)
and automatic collection is turned off; the cyclic loop then calls
:meth:`GcGuard.idle` where it has slack, which collects the youngest
generation only, so no collection ever lands inside a cycle.

Bytes on a pty or a USB serial port reach the reader through the kernel's
unbound workqueue (``tty_flip_buffer_push`` runs ``flush_to_ldisc`` in a
``kworker/u*`` thread at normal priority), so a CPU-bound program delays a
real-time reader by milliseconds however high the reader's own priority:
measured here with three busy processes, pty latency p99.9 3.9 ms and max 6.8 ms,
against 0.17 ms / 0.48 ms with those workers at SCHED_FIFO (docs/daemon.md,
"real-time set-up"). :class:`KernelWorkers` (``kernel_workers`` in the
request) raises them to SCHED_FIFO while the process runs, looks again four
times a second for workers the kernel started since, and puts the ones it raised
back to normal scheduling when the process exits.

The process's other threads (``other_threads``: the tap writer, executor threads,
the workers' rescan thread; the telemetry writer is a process since session 10) share the loop's
GIL. One of them at normal priority, preempted by a CPU-bound program while it
holds the GIL, stalls the real-time loop until the scheduler gives it the CPU
back (priority inversion: a 1 kHz SCHED_FIFO thread beside a 25 Hz helper doing
0.3 ms of Python, one hog: 2.4-8.3 % of wake-ups over 1 ms late, p99 4-81 ms;
0.0-0.6 % with the helper at SCHED_FIFO 1). :func:`apply_realtime` raises
every other thread of the process to SCHED_FIFO ``other_threads`` (below the
loop, above every normal program) and sets the interpreter's switch interval to
``switch_interval_s``: how long the loop waits for a running GIL holder before
it asks for the GIL (Python's default, 5 ms, is five cycles). Threads started
later inherit their creator's policy.

``cpu_latency_us`` holds the kernel's PM QoS CPU wake-up latency request
(``/dev/cpu_dma_latency``) open for the process's life: 0 keeps idle CPUs polling, so
a wake-up does not wait for a halted CPU (a VM's vCPU exit from HLT). It is opt-in, not
part of :meth:`RealtimeRequest.full`: on this VM it cut CPU and the latency tail but
made the hypervisor's multi-millisecond stalls more frequent (docs/daemon.md).

:func:`placement` says where the emulator (the hardware's stand-in) and the
daemon's loop run when both share one machine (``bench/soak.py``, ``fo demo``):
each pinned to a CPU of its own, the emulator one priority above the loop.

Used by ``fo daemon``, ``fo emulate`` and ``fo calibrate`` (their
``--realtime`` flags, see :func:`add_arguments`) and by ``bench/soak.py``.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import ctypes
import errno
import fcntl
import gc
import json
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field, replace
from typing import Any, ClassVar, Literal

Policy = Literal["fifo", "rr"]
_POLICIES: dict[str, int] = {"fifo": getattr(os, "SCHED_FIFO", 1), "rr": getattr(os, "SCHED_RR", 2)}
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class RealtimeRequest:
    """What a process asks for; ``None`` / ``False`` leaves that part alone."""

    policy: Policy | None = None
    priority: int = 20
    cpus: tuple[int, ...] | None = None
    lock_memory: bool = False
    freeze_gc: bool = False
    kernel_workers: int | None = None
    """SCHED_FIFO priority for the kernel's tty-delivering workers (None: leave them)."""
    other_threads: int | None = None
    """SCHED_FIFO priority for the process's other threads, which share the GIL (None:
    leave them)."""
    switch_interval_s: float | None = None
    """The interpreter's GIL switch interval (None: leave it)."""
    fair_slice_s: float | None = None
    """Under normal scheduling, the slice every thread of the process asks the fair
    scheduler for (``sched_setattr`` ``sched_runtime``, Linux 6.12's EEVDF; no privilege
    needed; threads started later inherit it): a short slice gives a waking thread an early
    deadline, so it preempts a CPU-bound program sooner. None: leave it (the kernel's
    default, ~0.7 ms x (1 + log2 CPUs))."""

    cpu_latency_us: int | None = None
    """The machine's CPU wake-up latency bound held while the process runs (PM QoS:
    ``/dev/cpu_dma_latency``, root only; the kernel drops it when the process ends). 0 keeps
    idle CPUs polling instead of halting, so a timer or a frame wakes its thread at once
    instead of after the halted CPU's wake-up (in this VM: the idle vCPU's exit from HLT,
    the largest part of the emulator's SYNC jitter under SCHED_FIFO). An idle CPU then
    burns its power (bare metal) or its host's time (a VM). None: leave it."""

    best_effort: bool = False
    """The default tuning nobody asked for: a fair-scheduler slice the kernel does not
    take is left out silently (the grant's ``fair_slice_s`` is None), not a refusal."""
    helpers_elsewhere: bool = False
    """With ``cpus``: the helper processes the caller names (``apply_realtime(helpers=)``:
    the daemon's live-shape and re-solver workers and its telemetry writer, every thread
    of each) on the CPUs this process may use outside ``cpus``, so their work never lands
    on the loop's CPU (no privilege needed for one's own processes). The process's own
    threads are not moved (they share the loop's GIL, and one preempted on another CPU
    while holding it would stall the loop): those started after this set-up inherit the
    loop's ``cpus``, those started before it (the daemon's frame-tap writer, the re-solver
    pool's manager thread) keep the affinity they had. Nothing when no other CPU is left."""

    @property
    def empty(self) -> bool:
        """True when nothing is asked for."""
        return (self.policy is None and self.cpus is None and not self.lock_memory
                and not self.freeze_gc and self.kernel_workers is None
                and self.other_threads is None and self.switch_interval_s is None
                and self.fair_slice_s is None and self.cpu_latency_us is None)

    @classmethod
    def full(cls, priority: int = 20, cpus: tuple[int, ...] | None = None) -> RealtimeRequest:
        """SCHED_FIFO at ``priority``, memory locked, GC kept out of the loop, the kernel's
        tty workers raised (:data:`KERNEL_WORKER_PRIORITY`), the other threads too
        (:data:`OTHER_THREADS_PRIORITY`, :data:`SWITCH_INTERVAL_S`); with ``cpus``, the
        helper processes elsewhere."""
        return cls(policy="fifo", priority=priority, cpus=cpus, lock_memory=True,
                   freeze_gc=True, kernel_workers=KERNEL_WORKER_PRIORITY,
                   other_threads=OTHER_THREADS_PRIORITY, switch_interval_s=SWITCH_INTERVAL_S,
                   helpers_elsewhere=cpus is not None)

    @classmethod
    def unprivileged(cls, cpus: tuple[int, ...] | None = None, *, freeze_gc: bool = True,
                     best_effort: bool = False) -> RealtimeRequest:
        """What a normal user may have, the default of every command without a real-time
        policy: the GC kept out of the loop (``freeze_gc``), the 200 us switch interval
        (:data:`SWITCH_INTERVAL_S`) and a short fair-scheduler slice (:data:`FAIR_SLICE_S`);
        with ``cpus``, the helper processes elsewhere; no real-time policy, no memory
        lock."""
        return cls(cpus=cpus, freeze_gc=freeze_gc, switch_interval_s=SWITCH_INTERVAL_S,
                   fair_slice_s=FAIR_SLICE_S, best_effort=best_effort,
                   helpers_elsewhere=cpus is not None)


#: SCHED_FIFO priority given to the kernel's unbound workers: above every normally
#: scheduled program (the VR program), below the loops they feed.
KERNEL_WORKER_PRIORITY = 1
#: SCHED_FIFO priority of a real-time process's other threads (they share its GIL).
OTHER_THREADS_PRIORITY = 1
#: GIL switch interval of a real-time process, s (Python's default: 0.005).
SWITCH_INTERVAL_S = 0.0002
#: :class:`GcGuard`'s youngest generation is collected once it holds this many objects
#: (CPython's own threshold): a cycle's objects mostly die within a cycle or two, so a
#: collection every cycle cost ~10 us to scan the few that were still alive.
GC_YOUNG = 700
#: Fair-scheduler slice of :meth:`RealtimeRequest.unprivileged`, s.
FAIR_SLICE_S = 100e-6


@dataclass(frozen=True)
class RealtimeGrant:
    """What the system granted; ``refused`` holds one line per refused part."""

    scheduler: str | None = None
    cpus: tuple[int, ...] | None = None
    memory_locked: bool = False
    gc_frozen: bool = False
    kernel_workers: str | None = None
    other_threads: str | None = None
    switch_interval_s: float | None = None
    refused: tuple[str, ...] = field(default=())
    fair_slice_s: float | None = None
    helper_cpus: tuple[int, ...] | None = None
    """Where the helper processes were put (``helpers_elsewhere``; None: left alone)."""
    helpers: int = 0
    """How many helper processes were put there."""
    cpu_latency_us: int | None = None
    """The CPU wake-up latency bound held (None: none asked for, or refused)."""

    @property
    def granted(self) -> bool:
        """True when every part asked for was granted."""
        return not self.refused

    def as_dict(self) -> dict[str, Any]:
        """Strict-JSON form for status and ``--json`` reports."""
        out = asdict(self)
        out["cpus"] = _listed(self.cpus)
        out["helper_cpus"] = _listed(self.helper_cpus)
        out["refused"] = list(self.refused)
        out["granted"] = self.granted
        return out


def _set_scheduler(policy: Policy, priority: int) -> str:
    code = _POLICIES[policy]
    lo, hi = os.sched_get_priority_min(code), os.sched_get_priority_max(code)
    if not lo <= priority <= hi:
        raise ValueError(f"priority {priority} outside {lo}..{hi} for SCHED_{policy.upper()}")
    os.sched_setscheduler(0, code, os.sched_param(priority))
    return f"{policy}:{priority}"


def _lock_memory() -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))


def apply_realtime(request: RealtimeRequest, *, gc_guard: GcGuard | None = None,
                   helpers: Iterable[int] = ()) -> RealtimeGrant:
    """Ask for each part of ``request``; never raises for a refusal.

    ``freeze_gc`` is granted by arming ``gc_guard`` (a new one when ``None``);
    call it after start-up, once the long-lived objects exist. ``helpers``: the
    process ids that ``helpers_elsewhere`` moves off ``cpus``.
    """
    refused: list[str] = []
    scheduler = cpus = helper_cpus = None
    moved = 0
    locked = frozen = False
    if request.policy is not None:
        try:
            scheduler = _set_scheduler(request.policy, request.priority)
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"SCHED_{request.policy.upper()} priority {request.priority} "
                           f"refused: {_reason(exc)}")
    if request.cpus is not None:
        try:
            usable = os.sched_getaffinity(0)
            os.sched_setaffinity(0, request.cpus)
            cpus = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"CPU affinity {list(request.cpus)} refused: {_reason(exc)}")
        else:
            rest = tuple(sorted(usable - set(cpus)))
            if request.helpers_elsewhere and rest:
                moved, error = _move_processes(helpers, rest)
                if moved:
                    helper_cpus = rest
                if error is not None:
                    refused.append(f"helper processes on CPUs {list(rest)} refused: "
                                   f"{_reason(error)}")
    if request.lock_memory:
        try:
            _lock_memory()
            locked = True
        except (OSError, AttributeError) as exc:
            refused.append(f"memory lock (mlockall) refused: {_reason(exc)}")
    if request.freeze_gc:
        (gc_guard or GcGuard()).arm()
        frozen = True
    workers = threads = None
    if request.kernel_workers is not None:
        try:
            raised = KernelWorkers.start(request.kernel_workers, request.other_threads)
            workers = f"fifo:{request.kernel_workers} ({raised} threads)"
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"kernel tty workers at SCHED_FIFO {request.kernel_workers} "
                           f"refused: {_reason(exc)}")
    if request.other_threads is not None:
        try:
            raised = _raise_other_threads(request.other_threads)
            threads = f"fifo:{request.other_threads} ({raised} threads)"
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"the process's other threads at SCHED_FIFO "
                           f"{request.other_threads} refused: {_reason(exc)}")
    if request.switch_interval_s is not None:
        sys.setswitchinterval(request.switch_interval_s)
    fair_slice = None
    if request.fair_slice_s is not None:
        try:
            fair_slice = _set_fair_slice(request.fair_slice_s)
        except (OSError, ValueError) as exc:
            if not request.best_effort:
                refused.append(f"fair-scheduler slice {request.fair_slice_s * 1e6:.0f} us "
                               f"refused: {_reason(exc)}")
    latency = None
    if request.cpu_latency_us is not None:
        try:
            latency = _hold_cpu_latency(request.cpu_latency_us)
        except OSError as exc:
            refused.append(f"CPU wake-up latency {request.cpu_latency_us} us "
                           f"({CPU_LATENCY_FILE}) refused: {_reason(exc)}")
    return RealtimeGrant(scheduler, cpus, locked, frozen, workers, threads,
                         request.switch_interval_s, tuple(refused), fair_slice, helper_cpus,
                         moved, latency)


#: The PM QoS file of the machine's CPU wake-up latency bound (root only).
CPU_LATENCY_FILE = "/dev/cpu_dma_latency"
_cpu_latency_fd: int | None = None
_CPU_LATENCY_MAX = 2**31 - 1


def _hold_cpu_latency(us: int) -> int:
    """Ask for a CPU wake-up latency of at most ``us`` until the process ends (the kernel
    keeps a request while its file is open); a second call replaces the first. ``us``
    back."""
    global _cpu_latency_fd
    if not 0 <= us <= _CPU_LATENCY_MAX:  # the kernel's request is an s32
        raise OSError(errno.EINVAL, f"{us} us outside 0..{_CPU_LATENCY_MAX}")
    if _cpu_latency_fd is None:
        _cpu_latency_fd = os.open(CPU_LATENCY_FILE, os.O_WRONLY | os.O_CLOEXEC)
    os.write(_cpu_latency_fd, us.to_bytes(4, sys.byteorder, signed=True))
    return us


def _move_processes(pids: Iterable[int], cpus: tuple[int, ...]
                    ) -> tuple[int, OSError | ValueError | None]:
    """Every thread of each process in ``pids`` onto ``cpus``: how many processes were
    moved, and the first refusal (None: none). One that ended meanwhile is skipped; one
    refused does not keep the others where they were."""
    moved, error = 0, None
    for pid in pids:
        try:
            tasks = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except FileNotFoundError:
            continue
        try:
            for tid in tasks:
                with contextlib.suppress(ProcessLookupError):
                    os.sched_setaffinity(tid, cpus)
        except (OSError, ValueError) as exc:
            error = error or exc
            continue
        moved += 1
    return moved, error


class _SchedAttr(ctypes.Structure):
    """``struct sched_attr`` (SCHED_ATTR_SIZE_VER0, 48 bytes)."""

    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32),
                ("sched_flags", ctypes.c_uint64), ("sched_nice", ctypes.c_int32),
                ("sched_priority", ctypes.c_uint32), ("sched_runtime", ctypes.c_uint64),
                ("sched_deadline", ctypes.c_uint64), ("sched_period", ctypes.c_uint64)]


#: machine -> (sched_setattr, sched_getattr) system call numbers.
_SCHED_ATTR_CALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}


def _set_fair_slice(seconds: float) -> float:
    """Ask the fair scheduler for a ``seconds`` slice for every thread of the process
    under normal scheduling (the caller first; each keeps its policy and niceness, a
    thread at a real-time policy is left as it is); the slice granted (``OSError`` where
    the kernel has no such request or keeps its own; a thread that ended meanwhile is
    skipped)."""
    calls = _SCHED_ATTR_CALLS.get(os.uname().machine)
    if calls is None:
        raise OSError(errno.ENOSYS, os.strerror(errno.ENOSYS))
    normal = (os.SCHED_OTHER, getattr(os, "SCHED_BATCH", 3))
    if os.sched_getscheduler(0) not in normal:
        raise ValueError("only under normal scheduling")
    libc = ctypes.CDLL(None, use_errno=True)
    runtime = round(seconds * 1e9)  # int() of 100 * 1e-6 s would ask for 99 999 ns: refused
    me = threading.get_native_id()
    others = [int(t) for t in os.listdir("/proc/self/task") if int(t) != me]
    for tid in (0, *others):
        try:  # each thread keeps its policy and niceness; a real-time one is left alone
            policy = os.sched_getscheduler(tid)
            nice = os.getpriority(os.PRIO_PROCESS, tid)
        except ProcessLookupError:
            continue  # a thread that just ended
        if policy not in normal:
            continue
        attr = _SchedAttr(ctypes.sizeof(_SchedAttr), policy, 0, nice, 0, runtime, 0, 0)
        if libc.syscall(calls[0], tid, ctypes.byref(attr), 0) != 0:
            err = ctypes.get_errno()
            if tid and err == errno.ESRCH:
                continue
            raise OSError(err, os.strerror(err))
    got = _SchedAttr()
    if libc.syscall(calls[1], 0, ctypes.byref(got), ctypes.sizeof(got), 0) != 0:
        raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    if got.sched_runtime != runtime:
        raise OSError(errno.EOPNOTSUPP, "this kernel keeps its own slice (Linux >= 6.12 "
                      "takes one)")
    return got.sched_runtime / 1e9


def _raise_other_threads(priority: int) -> int:
    """Every thread of this process but the caller to SCHED_FIFO ``priority``; how many
    (``OSError`` when one is refused)."""
    me, param, raised = threading.get_native_id(), os.sched_param(priority), 0
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        if tid == me:
            continue
        try:
            os.sched_setscheduler(tid, _POLICIES["fifo"], param)
        except ProcessLookupError:
            continue  # a thread that just ended
        raised += 1
    return raised


class KernelWorkers:
    """The kernel's unbound workqueue threads (``kworker/u*``) at SCHED_FIFO, machine-wide.

    :meth:`start` raises the ones running now (raising ``OSError`` when the first is
    refused, e.g. without CAP_SYS_NICE) and starts a thread (at normal priority, or
    SCHED_FIFO ``thread_priority``: it shares the caller's GIL) that raises new ones
    every :attr:`RESCAN_S`. The workers are one machine-wide setting shared by every
    real-time process (the emulator and the daemon both ask), so the processes that
    hold it are listed in :attr:`HOLDERS` with the workers they raised: at exit a
    process leaves the list, and the last live one puts every listed worker back to
    SCHED_OTHER. (Before, each put back its own at exit and left the others' loop
    with normal-priority tty delivery until their next rescan: watched during a
    soak on a shared machine, 0.4-1.2 s windows with 4-5 of the workers back at
    normal priority.)
    """

    RESCAN_S = 0.25
    """How often to look for new workers. The kernel starts one when its idle ones are
    busy, and a new one takes the next work item first (its pool's most recently idle):
    in a quiet 5-minute soak under ``--realtime`` a worker started at normal priority
    delivered SYNCs for 0.38 s before the rescan (every 2 s then) raised it, and two of
    the run's 18 skipped SYNCs were its (one waited 1.0 ms behind a normal program).
    A rescan reads one ``/proc`` file (70-100 us of kernel time at load 11, GIL released)."""
    HOLDERS = "/dev/shm/fo-kernel-workers.json"
    _KTHREADD_CHILDREN = "/proc/2/task/2/children"
    _lock: ClassVar[threading.Lock] = threading.Lock()
    _priority: ClassVar[int | None] = None
    _raised: ClassVar[set[int]] = set()

    @classmethod
    def start(cls, priority: int, thread_priority: int | None = None) -> int:
        """Raise the workers to ``priority`` (once per process); how many this process
        raised."""
        with cls._lock:
            if cls._priority is None:
                cls._raise(priority, strict=True)
                cls._priority = priority
                cls._share(add=True)
                threading.Thread(target=cls._rescan, args=(thread_priority,),
                                 name="kernel-workers", daemon=True).start()
                atexit.register(cls.restore)
            return len(cls._raised)

    @classmethod
    def restore(cls) -> None:
        """Leave the holders; the last one puts the listed workers back to normal
        scheduling."""
        with cls._lock:
            if cls._priority is None:
                return
            others, listed = cls._share(add=False)
            if not others:
                for tid in listed | cls._raised:
                    with contextlib.suppress(OSError):
                        if os.sched_getscheduler(tid) == _POLICIES["fifo"]:
                            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            cls._raised.clear()
            cls._priority = None

    @classmethod
    def _share(cls, *, add: bool) -> tuple[set[int], set[int]]:
        """Under the holders file's lock: this process in (``add``) or out, dead holders
        pruned, this process's raised workers listed; (the other live holders, the
        listed workers). Without the file: (none, none)."""
        try:
            fd = os.open(cls.HOLDERS, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError:
            return set(), set()
        with os.fdopen(fd, "r+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)  # released when the file closes
            try:
                state = json.loads(f.read() or "{}")
                holders = {int(p) for p in state.get("holders", [])}
                listed = {int(t) for t in state.get("raised", [])}
            except (ValueError, TypeError, AttributeError):
                holders, listed = set(), set()
            me = os.getpid()
            others = {p for p in holders if p != me and _alive(p)}
            listed |= cls._raised
            mine = {me} if add else set()
            f.seek(0)
            f.truncate()
            f.write(json.dumps({"holders": sorted(others | mine),
                                "raised": sorted(listed) if others or add else []}))
        return others, listed

    @classmethod
    def _raise(cls, priority: int, *, strict: bool = False) -> None:
        param = os.sched_param(priority)
        for tid in _unbound_workers():
            try:
                if os.sched_getscheduler(tid) != _POLICIES["fifo"]:
                    os.sched_setscheduler(tid, _POLICIES["fifo"], param)
                    cls._raised.add(tid)
            except ProcessLookupError:
                continue  # a worker that just exited
            except OSError:
                if strict:
                    raise

    @classmethod
    def _rescan(cls, thread_priority: int | None) -> None:
        with contextlib.suppress(OSError, AttributeError):
            if thread_priority is None:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            else:
                os.sched_setscheduler(0, _POLICIES["fifo"], os.sched_param(thread_priority))
        while True:
            time.sleep(cls.RESCAN_S)
            with cls._lock:
                if cls._priority is None:
                    return
                before = len(cls._raised)
                cls._raise(cls._priority)
                if len(cls._raised) > before:
                    cls._share(add=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _unbound_workers() -> list[int]:
    """The kernel's ``kworker/u*`` threads; a thread's name is read once (names are cached
    per thread id, so a rescan reads one file when no worker was started since)."""
    with open(KernelWorkers._KTHREADD_CHILDREN) as f:
        children = [int(pid) for pid in f.read().split()]
    names = _KTHREAD_NAMES
    out = []
    for pid in children:
        name = names.get(pid)
        if name is None:
            try:
                with open(f"/proc/{pid}/comm") as f:
                    name = names[pid] = f.read()
            except OSError:
                continue
        if name.startswith("kworker/u"):
            out.append(pid)
    for gone in names.keys() - set(children):
        del names[gone]
    return out


#: kernel thread id -> its name as last read (a worker keeps its ``kworker/u`` prefix).
_KTHREAD_NAMES: dict[int, str] = {}


@dataclass(frozen=True)
class Placement:
    """Where the emulator and the daemon's loop run when both share one machine."""

    emulator_cpus: tuple[int, ...] | None
    loop_cpus: tuple[int, ...] | None
    emulator_priority: int
    loop_priority: int

    def emulator_args(self, realtime: bool = True) -> list[str]:
        """``fo emulate`` options for this placement (``realtime`` False: the CPUs alone)."""
        return _args(self.emulator_priority, self.emulator_cpus, realtime)

    def loop_args(self, realtime: bool = True) -> list[str]:
        """``fo daemon`` / ``fo calibrate`` options for this placement."""
        return _args(self.loop_priority, self.loop_cpus, realtime)

    def as_dict(self) -> dict[str, Any]:
        """Strict-JSON form for reports."""
        return {"emulator_cpus": _listed(self.emulator_cpus), "loop_cpus": _listed(self.loop_cpus),
                "emulator_priority": self.emulator_priority, "loop_priority": self.loop_priority}


def placement(priority: int = 20, *, pin: bool = True) -> Placement:
    """The emulator on the first CPU this process may use, one priority above the loop
    (it stands for the hardware, which nothing on the host preempts); the loop on the
    last CPU. Unpinned with ``pin`` False or a single CPU. Measured on 2 cores with a
    hog (docs/daemon.md, "Real-time set-up"): steadier than both floating."""
    cpus = sorted(os.sched_getaffinity(0))
    if not pin or len(cpus) < 2:
        return Placement(None, None, priority + 1, priority)
    return Placement((cpus[0],), (cpus[-1],), priority + 1, priority)


def _args(priority: int, cpus: tuple[int, ...] | None, realtime: bool) -> list[str]:
    out = ["--realtime", "--rt-priority", str(priority)] if realtime else []
    return out + (["--cpus", ",".join(map(str, cpus))] if cpus is not None else [])


def _listed(cpus: tuple[int, ...] | None) -> list[int] | None:
    return list(cpus) if cpus is not None else None


@contextlib.contextmanager
def fifo_while(priority: int = 20) -> Iterator[bool]:
    """SCHED_FIFO for the calling thread inside the block (True where granted), and its
    old policy back after: for short real-time runs inside a longer process (tests)."""
    try:
        old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
        _set_scheduler("fifo", priority)
    except (OSError, ValueError, AttributeError):
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, old_policy, old_param)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.errno is not None:
        return os.strerror(exc.errno)
    return str(exc) or type(exc).__name__


class GcGuard:
    """Keeps the cyclic garbage collector out of a periodic loop.

    :meth:`arm` freezes what exists (start-up objects are never scanned
    again) and disables automatic collection; :meth:`idle` collects when the
    loop has slack: the youngest generation once it holds ``young`` objects
    (``gc.get_count()[0]``: containers made and still alive since the last
    collection; a loop whose objects die within a cycle or two then pays for
    neither the call nor scanning them), the middle one every
    ``middle_every`` idle calls, and everything every ``full_every``. A full
    collection is kept rare because it also empties the interpreter's free
    lists (tuples, floats, lists, dicts): a loop that churns tuples then pays
    ~0.4-1 ms for it (the daemon at 1 kHz: 400-700 us, once a second, when it
    was the only periodic collection), against ~10 us for the middle one,
    which takes what outlived a young collection.
    """

    def __init__(self, full_every: int = 600_000, young: int = GC_YOUNG,
                 middle_every: int = 1000) -> None:
        self.armed = False
        self.collections = 0
        self._full_every = full_every
        self._middle_every = middle_every
        self._young = young
        self.idle_calls = 0
        """Times :meth:`idle` was called while armed (each may or may not collect)."""

    def arm(self) -> None:
        """Freeze the live objects and turn automatic collection off."""
        gc.collect()
        gc.freeze()
        gc.disable()
        self.armed = True

    def idle(self) -> None:
        """Collect a little, where the caller knows it has time to spare."""
        if not self.armed:
            return
        self.idle_calls += 1
        if self.idle_calls % self._full_every == 0:
            gc.collect(2)
        elif self.idle_calls % self._middle_every == 0:
            gc.collect(1)
        elif gc.get_count()[0] >= self._young:
            gc.collect(0)
        else:
            return
        self.collections += 1

    def disarm(self) -> None:
        """Automatic collection back on, the frozen objects collectable again (a daemon run
        inside a longer process, such as a test run, leaves nothing frozen behind)."""
        if self.armed:
            gc.unfreeze()
        gc.enable()
        self.armed = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The shared ``--realtime`` / ``--rt-*`` / ``--cpus`` options of a command."""
    group = parser.add_argument_group("real-time set-up (opt-in; refusals are warnings)")
    group.add_argument("--realtime", action="store_true",
                       help="SCHED_FIFO, memory locked, GC kept out of the loop, the "
                            "process's other threads at SCHED_FIFO 1")
    group.add_argument("--rt-policy", choices=sorted(_POLICIES), default=None,
                       help="scheduling policy (implies --realtime)")
    group.add_argument("--rt-priority", type=_priority, default=None,
                       help="real-time priority 1..99 (default 20)")
    group.add_argument("--cpus", type=_cpu_list, default=None,
                       help="CPU affinity, e.g. 1 or 0,1 (the daemon: its loop's thread; its "
                            "helper processes then run on the other CPUs)")
    group.add_argument("--no-user-tuning", dest="user_tuning", action="store_false",
                       help="without --realtime: leave the scheduler's slice and the GIL "
                            "switch interval at the system's defaults (by default the "
                            "process asks for a 100 us fair-scheduler slice and a 200 us "
                            "switch interval, which need no privilege)")
    group.add_argument("--cpu-latency-us", type=_latency, default=None, metavar="US",
                       help="hold the machine's CPU wake-up latency at US while running "
                            f"(PM QoS {CPU_LATENCY_FILE}, root only; 0: idle CPUs poll "
                            "instead of halting)")
    group.add_argument("--no-rt-kernel-workers", dest="rt_kernel_workers",
                       action="store_false",
                       help="with --realtime: leave the kernel's tty workers at normal "
                            "priority")


def request_from_args(args: argparse.Namespace) -> RealtimeRequest:
    """The request that the options of :func:`add_arguments` describe."""
    if args.realtime or args.rt_policy:
        full = RealtimeRequest.full(20 if args.rt_priority is None else args.rt_priority,
                                    args.cpus)
        request = replace(full, policy=args.rt_policy or "fifo",
                          kernel_workers=full.kernel_workers if args.rt_kernel_workers else None)
    elif args.user_tuning:
        request = RealtimeRequest.unprivileged(args.cpus, freeze_gc=False, best_effort=True)
    else:
        request = RealtimeRequest(cpus=args.cpus, helpers_elsewhere=args.cpus is not None)
    return replace(request, cpu_latency_us=args.cpu_latency_us)


def _whole(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def _priority(text: str) -> int:
    value = _whole(text)
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value} outside 1..99")
    return value


def _latency(text: str) -> int:
    value = _whole(text)
    if not 0 <= value <= _CPU_LATENCY_MAX:
        raise argparse.ArgumentTypeError(f"{value} outside 0..{_CPU_LATENCY_MAX}")
    return value


def _cpu_list(text: str) -> tuple[int, ...]:
    try:
        cpus = tuple(sorted({int(part) for part in text.split(",") if part.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected CPU numbers like 1 or 0,1"
                                         ) from None
    if not cpus or min(cpus) < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected CPU numbers like 1 or 0,1")
    return cpus
