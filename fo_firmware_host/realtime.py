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
request) raises them to SCHED_FIFO while the process runs, looks again every
few seconds for workers the kernel started since, and puts the ones it raised
back to normal scheduling when the process exits.

Used by ``fo daemon``, ``fo emulate`` and ``fo calibrate`` (their
``--realtime`` flags, see :func:`add_arguments`) and by ``bench/soak.py``.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import ctypes
import gc
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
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

    @property
    def empty(self) -> bool:
        """True when nothing is asked for."""
        return (self.policy is None and self.cpus is None and not self.lock_memory
                and not self.freeze_gc and self.kernel_workers is None)

    @classmethod
    def full(cls, priority: int = 20, cpus: tuple[int, ...] | None = None) -> RealtimeRequest:
        """SCHED_FIFO at ``priority``, memory locked, GC kept out of the loop, the kernel's
        tty workers raised (:data:`KERNEL_WORKER_PRIORITY`)."""
        return cls(policy="fifo", priority=priority, cpus=cpus, lock_memory=True,
                   freeze_gc=True, kernel_workers=KERNEL_WORKER_PRIORITY)


#: SCHED_FIFO priority given to the kernel's unbound workers: above every normally
#: scheduled program (the VR program), below the loops they feed.
KERNEL_WORKER_PRIORITY = 1


@dataclass(frozen=True)
class RealtimeGrant:
    """What the system granted; ``refused`` holds one line per refused part."""

    scheduler: str | None = None
    cpus: tuple[int, ...] | None = None
    memory_locked: bool = False
    gc_frozen: bool = False
    kernel_workers: str | None = None
    refused: tuple[str, ...] = field(default=())

    @property
    def granted(self) -> bool:
        """True when every part asked for was granted."""
        return not self.refused

    def as_dict(self) -> dict[str, Any]:
        """Strict-JSON form for status and ``--json`` reports."""
        out = asdict(self)
        out["cpus"] = list(self.cpus) if self.cpus is not None else None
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


def apply_realtime(request: RealtimeRequest, *, gc_guard: GcGuard | None = None
                   ) -> RealtimeGrant:
    """Ask for each part of ``request``; never raises for a refusal.

    ``freeze_gc`` is granted by arming ``gc_guard`` (a new one when ``None``);
    call it after start-up, once the long-lived objects exist.
    """
    refused: list[str] = []
    scheduler = cpus = None
    locked = frozen = False
    if request.policy is not None:
        try:
            scheduler = _set_scheduler(request.policy, request.priority)
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"SCHED_{request.policy.upper()} priority {request.priority} "
                           f"refused: {_reason(exc)}")
    if request.cpus is not None:
        try:
            os.sched_setaffinity(0, request.cpus)
            cpus = tuple(sorted(os.sched_getaffinity(0)))
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"CPU affinity {list(request.cpus)} refused: {_reason(exc)}")
    if request.lock_memory:
        try:
            _lock_memory()
            locked = True
        except (OSError, AttributeError) as exc:
            refused.append(f"memory lock (mlockall) refused: {_reason(exc)}")
    if request.freeze_gc:
        (gc_guard or GcGuard()).arm()
        frozen = True
    workers = None
    if request.kernel_workers is not None:
        try:
            raised = KernelWorkers.start(request.kernel_workers)
            workers = f"fifo:{request.kernel_workers} ({raised} threads)"
        except (OSError, ValueError, AttributeError) as exc:
            refused.append(f"kernel tty workers at SCHED_FIFO {request.kernel_workers} "
                           f"refused: {_reason(exc)}")
    return RealtimeGrant(scheduler, cpus, locked, frozen, workers, tuple(refused))


class KernelWorkers:
    """The kernel's unbound workqueue threads (``kworker/u*``) at SCHED_FIFO, process-wide.

    :meth:`start` raises the ones running now (raising ``OSError`` when the first is
    refused, e.g. without CAP_SYS_NICE) and starts a thread, at normal priority, that
    raises new ones every :attr:`RESCAN_S`; at exit the raised ones still at that
    priority go back to SCHED_OTHER.
    """

    RESCAN_S = 2.0
    _KTHREADD_CHILDREN = "/proc/2/task/2/children"
    _lock: ClassVar[threading.Lock] = threading.Lock()
    _priority: ClassVar[int | None] = None
    _raised: ClassVar[set[int]] = set()

    @classmethod
    def start(cls, priority: int) -> int:
        """Raise the workers to ``priority`` (once per process); how many run raised."""
        with cls._lock:
            if cls._priority is None:
                cls._raise(priority, strict=True)
                cls._priority = priority
                threading.Thread(target=cls._rescan, name="kernel-workers",
                                 daemon=True).start()
                atexit.register(cls.restore)
            return len(cls._raised)

    @classmethod
    def restore(cls) -> None:
        """Put the workers this process raised back to normal scheduling."""
        with cls._lock:
            for tid in cls._raised:
                with contextlib.suppress(OSError):
                    if os.sched_getscheduler(tid) == _POLICIES["fifo"]:
                        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            cls._raised.clear()
            cls._priority = None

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
    def _rescan(cls) -> None:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        while True:
            time.sleep(cls.RESCAN_S)
            with cls._lock:
                if cls._priority is None:
                    return
                cls._raise(cls._priority)


def _unbound_workers() -> list[int]:
    with open(KernelWorkers._KTHREADD_CHILDREN) as f:
        children = f.read().split()
    out = []
    for pid in children:
        try:
            with open(f"/proc/{pid}/comm") as f:
                if f.read().startswith("kworker/u"):
                    out.append(int(pid))
        except OSError:
            continue
    return out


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
    again) and disables automatic collection; :meth:`idle` collects the
    youngest generation when the loop has slack, and a full collection
    every ``full_every`` idle calls.
    """

    def __init__(self, full_every: int = 1000) -> None:
        self.armed = False
        self.collections = 0
        self._full_every = full_every
        self._idle_calls = 0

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
        self._idle_calls += 1
        generation = 2 if self._idle_calls % self._full_every == 0 else 0
        gc.collect(generation)
        self.collections += 1

    def disarm(self) -> None:
        """Automatic collection back on (the frozen objects stay frozen)."""
        gc.enable()
        self.armed = False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The shared ``--realtime`` / ``--rt-*`` / ``--cpus`` options of a command."""
    group = parser.add_argument_group("real-time set-up (opt-in; refusals are warnings)")
    group.add_argument("--realtime", action="store_true",
                       help="SCHED_FIFO, memory locked, GC kept out of the loop")
    group.add_argument("--rt-policy", choices=sorted(_POLICIES), default=None,
                       help="scheduling policy (implies --realtime)")
    group.add_argument("--rt-priority", type=_priority, default=20,
                       help="real-time priority 1..99 (default 20)")
    group.add_argument("--cpus", type=_cpu_list, default=None,
                       help="CPU affinity, e.g. 1 or 0,1")
    group.add_argument("--no-rt-kernel-workers", dest="rt_kernel_workers",
                       action="store_false",
                       help="with --realtime: leave the kernel's tty workers at normal "
                            "priority")


def request_from_args(args: argparse.Namespace) -> RealtimeRequest:
    """The request that the options of :func:`add_arguments` describe."""
    if args.realtime or args.rt_policy:
        return RealtimeRequest(policy=args.rt_policy or "fifo", priority=args.rt_priority,
                               cpus=args.cpus, lock_memory=True, freeze_gc=True,
                               kernel_workers=KERNEL_WORKER_PRIORITY
                               if args.rt_kernel_workers else None)
    return RealtimeRequest(cpus=args.cpus)


def _priority(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"{value} outside 1..99")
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
