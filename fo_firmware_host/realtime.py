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

Used by ``fo daemon``, ``fo emulate`` and ``fo calibrate`` (their
``--realtime`` flags, see :func:`add_arguments`) and by ``bench/soak.py``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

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

    @property
    def empty(self) -> bool:
        """True when nothing is asked for."""
        return (self.policy is None and self.cpus is None and not self.lock_memory
                and not self.freeze_gc)

    @classmethod
    def full(cls, priority: int = 20, cpus: tuple[int, ...] | None = None) -> RealtimeRequest:
        """SCHED_FIFO at ``priority``, memory locked, GC kept out of the loop."""
        return cls(policy="fifo", priority=priority, cpus=cpus, lock_memory=True,
                   freeze_gc=True)


@dataclass(frozen=True)
class RealtimeGrant:
    """What the system granted; ``refused`` holds one line per refused part."""

    scheduler: str | None = None
    cpus: tuple[int, ...] | None = None
    memory_locked: bool = False
    gc_frozen: bool = False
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
    return RealtimeGrant(scheduler, cpus, locked, frozen, tuple(refused))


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


def request_from_args(args: argparse.Namespace) -> RealtimeRequest:
    """The request that the options of :func:`add_arguments` describe."""
    if args.realtime or args.rt_policy:
        return RealtimeRequest(policy=args.rt_policy or "fifo", priority=args.rt_priority,
                               cpus=args.cpus, lock_memory=True, freeze_gc=True)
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
