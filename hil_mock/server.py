"""Thin edges that expose a :class:`~hil_mock.module.MotorModule` to a host.

Public API (everything else is internal):

* ``Lockstep(module)``: no clock; the test is the clock.
  ``send(*msgs_or_records)`` puts frames on the link now, ``step(dt)`` /
  ``run_until(t)`` advance simulated time and return ``[(t, Record)]`` that
  reached the host, ``messages(dt)`` the same decoded. Deterministic for a seed.
* ``TimerFd``: a one-shot Linux timerfd on CLOCK_MONOTONIC (ctypes), armed with
  absolute ``time.monotonic()`` deadlines; ``fileno()`` for ``loop.add_reader``.
* ``RealTimeDriver(module, send)``: maps simulated time to CLOCK_MONOTONIC
  (``t_sim = monotonic() - t0``), wakes at ``module.next_wakeup()`` (timerfd,
  or ``clock="asyncio"``: ``loop.call_at``, the baseline) and hands every
  frame that reached the host to ``send([(t, Record)])``; ``receive(records)``
  is the host's input. ``hold=True``: the tick in a thread of its own, a SYNC's frames
  written at a fixed instant after it (under a real-time policy), the host's bytes read
  in the SYNC's wake-up (``pull``); ``await call(fn)`` runs ``fn`` where the module runs.
  ``stats``: counters, the SYNC write lateness, the stalls not replayed.
* ``Sleeper(spin_s=0.0).until(deadline)``: a blocking sleep to an absolute
  ``time.monotonic()`` instant (never before it; its last ``spin_s`` spun).
* ``open_pty() -> (master_fd, slave_fd, path)``: a raw-mode pseudo-terminal;
  pyserial opens ``path`` like a real port.
* ``async serve_serial(module, *, stop, injector=None, on_ready=None, clock="timerfd",
  hold=False)``:
  serve on a new pty until ``stop`` is set; ``on_ready(url)`` gets
  ``"serial:///dev/pts/N"``. Frames are ``protocol.framing`` COBS frames with
  one 8-bit sequence number per direction.
* ``async serve_can(module, *, interface, channel, stop, fd=False, ...)``: serve
  on a python-can bus (``virtual``: in-process only; ``udp_multicast`` crosses
  processes). Records over 8 bytes go as CAN FD frames.
* ``EmulatorThread(config, link="serial" | CanLink, faults=None)``: the server
  in a background thread for in-process tests: ``with EmulatorThread(cfg) as emu:
  emu.url``; ``emu.call(fn)`` runs ``fn(module)`` in the server thread.
* ``InProcessLink(module)``: real-time, in-process, no bytes: ``await start()``,
  ``send(record)``, ``await recv(timeout) -> (t, Record) | None``, ``close()``
  (what ``emu://?realtime=1`` needs).

Every await here is bounded; SIGTERM/SIGINT end ``run_server`` cleanly.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import errno
import os
import signal
import struct
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

from hil_mock import framing_native
from hil_mock.bus import Direction, LinkKind
from hil_mock.module import SYNC_RECORDS, ModuleConfig, MotorModule
from protocol import bus_timing, codec
from protocol.errors import FOError
from protocol.framing import encode_frame
from protocol.ids import Record
from protocol.link_url import CanLink
from protocol.schema import (
    CLASSIC_AXES,
    AxisMode,
    AxisModes,
    Command,
    CommandSetpoints,
    Message,
    Nmt,
    NmtCommand,
    Sync,
)

if TYPE_CHECKING:
    from hil_mock.control import Control
    from hil_mock.faults import FaultInjector

T = TypeVar("T")
_SYNC_ID = Sync.FUNCTION << 7
Frames = list[tuple[float, Record]]
#: a byte-level fault hook: (framed bytes, direction) -> bytes really sent.
ByteHook = Callable[[bytes, Direction], bytes]


class EmulatorError(FOError):
    """The emulator could not serve (no pty, no timerfd, bad CAN interface)."""


# ---------------------------------------------------------------- lockstep


class Lockstep:
    """Drive a module in simulated time: nothing reads a clock."""

    def __init__(self, module: MotorModule) -> None:
        self.module = module

    @property
    def t(self) -> float:
        """Simulated time now [s]."""
        return self.module.t

    def send(self, *items: Message | Record, t: float | None = None) -> None:
        """Put messages (encoded here) or records on the link at ``t`` (default: now)."""
        for item in items:
            record = item if isinstance(item, Record) else codec.encode(item)
            self.module.receive(record, t)

    def step(self, dt: float) -> Frames:
        """Advance ``dt`` seconds; the frames that reached the host meanwhile."""
        return self.module.advance(self.module.t + dt)

    def run_until(self, t: float) -> Frames:
        """Advance to simulated time ``t``."""
        return self.module.advance(t)

    def messages(self, dt: float) -> list[tuple[float, Message]]:
        """``step(dt)``, decoded (frames that do not decode are skipped)."""
        out = []
        for when, record in self.step(dt):
            with contextlib.suppress(FOError):
                out.append((when, codec.decode(record)))
        return out


class ScriptedHost:
    """A minimal host for lockstep runs: answers every SYNC with pre-encoded commands.

    ``start()`` sends NMT start (and the axis modes on classic CAN); from then
    on each SYNC is answered ``latency_s`` after it reached the host with one
    command per board (``setpoints`` A on every axis, or per module axis). On
    CAN that is when the SYNC frame is delivered on the shared bus; on the
    serial link, when the bridge's copy would land on an idle link (the SYNC
    time plus its frame time), so the module need not make every host-bound
    delivery an event.
    """

    def __init__(self, module: MotorModule, setpoints: float | list[float] = 0.0, *,
                 latency_s: float = 100e-6) -> None:
        self.module = module
        self.latency_s = latency_s
        self.classic = module.config.link is LinkKind.CLASSIC
        self.syncs = 0
        self.answering = True
        self._seq = 0
        self._cache: list[list[Record]] = []
        self.set_setpoints(setpoints)
        if module.config.link is LinkKind.SERIAL:
            self._sync_flight = module.bus.timing.frame_time(SYNC_RECORDS[0])
            module.sync_listener = self._on_sync
        else:
            module.host_listener = self._on_frame

    def set_setpoints(self, setpoints: float | list[float]) -> None:
        """New setpoints (A) from the next SYNC on."""
        cfg = self.module.config
        values = ([float(setpoints)] * cfg.n_axes if isinstance(setpoints, int | float)
                  else list(setpoints))
        per_board = [tuple(values[(n - 1) * cfg.axes: n * cfg.axes])
                     for n in range(1, cfg.boards + 1)]
        modes = (AxisMode.CURRENT,) * cfg.axes
        if self.classic:
            one = [codec.encode(CommandSetpoints(node=n, setpoints=sp))
                   for n, sp in enumerate(per_board, 1)]
            self._cache = [one] * 256
        else:
            self._cache = [[codec.encode(Command(node=n, seq=s, modes=modes, setpoints=sp))
                            for n, sp in enumerate(per_board, 1)] for s in range(256)]

    def start(self) -> None:
        """Send NMT start to every board (and CURRENT modes on classic CAN)."""
        self.module.receive(codec.encode(Nmt(node=0, command=NmtCommand.START, target=0)))
        if self.classic:
            modes = (AxisMode.CURRENT,) * CLASSIC_AXES
            for n in range(1, self.module.config.boards + 1):
                self.module.receive(codec.encode(AxisModes(node=n, modes=modes)))

    def _on_sync(self, t: float) -> None:
        self._answer(t + self._sync_flight)

    def _on_frame(self, t: float, record: Record) -> None:
        if record.can_id == _SYNC_ID:
            self._answer(t)

    def _answer(self, t: float) -> None:
        if not self.answering:
            return
        self.syncs += 1
        self.module.receive_many(self._cache[self._seq], t + self.latency_s)
        self._seq = (self._seq + 1) & 0xFF


# ---------------------------------------------------------------- timerfd

_CLOCK_MONOTONIC = 1
_TFD_NONBLOCK = os.O_NONBLOCK
_TFD_CLOEXEC = os.O_CLOEXEC
_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_libc: ctypes.CDLL | None = None


def _lib() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        lib = ctypes.CDLL(None, use_errno=True)
        lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.timerfd_create.restype = ctypes.c_int
        lib.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int,
                                        ctypes.POINTER(_Itimerspec), ctypes.c_void_p]
        lib.timerfd_settime.restype = ctypes.c_int
        _libc = lib
    return _libc


_PR_SET_NAME = 15
_PR_SET_TIMERSLACK = 29


def _name_thread(name: bytes) -> None:
    """The calling thread's name for the kernel (``prctl(PR_SET_NAME)``; at most 15 bytes)."""
    with contextlib.suppress(OSError, AttributeError):
        _lib().prctl(_PR_SET_NAME, ctypes.c_char_p(name[:15]), 0, 0, 0)


def _tighten_timer_slack() -> None:
    """The calling thread's timer slack to 1 ns (``prctl(PR_SET_TIMERSLACK)``; no privilege
    needed). A thread at a normal priority has 50 us by default: its sleeps may end up to that
    much after their deadline (the kernel may merge their timers), and each held SYNC's two
    sleeps would; under a real-time policy the kernel uses none anyway."""
    with contextlib.suppress(OSError, AttributeError):
        _lib().prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(1), 0, 0, 0)


class TimerFd:
    """A one-shot Linux timerfd on CLOCK_MONOTONIC, armed with absolute deadlines (re-arming
    it clears its readiness, as :meth:`read` does)."""

    def __init__(self) -> None:
        try:
            lib = _lib()
            fd = lib.timerfd_create(_CLOCK_MONOTONIC, _TFD_NONBLOCK | _TFD_CLOEXEC)
        except (OSError, AttributeError) as exc:
            raise EmulatorError(f"no timerfd on this system ({exc})") from None
        if fd < 0:
            raise EmulatorError(f"timerfd_create failed: {os.strerror(ctypes.get_errno())}")
        self._fd = fd
        self._spec = _Itimerspec()
        self._settime = lib.timerfd_settime
        self._ref = ctypes.byref(self._spec)

    def fileno(self) -> int:
        return self._fd

    def arm(self, deadline: float) -> None:
        """Fire once at ``deadline`` (``time.monotonic()`` seconds; past = at once)."""
        sec = int(deadline)
        nsec = int((deadline - sec) * 1e9)
        if sec <= 0 and nsec <= 0:
            sec, nsec = 0, 1  # zero would disarm
        value = self._spec.it_value
        value.tv_sec, value.tv_nsec = sec, nsec
        if self._settime(self._fd, _TIMER_ABSTIME, self._ref, None) != 0:
            raise EmulatorError(f"timerfd_settime failed: {os.strerror(ctypes.get_errno())}")

    def read(self) -> int:
        """Expirations since the last read (0 if it has not fired)."""
        try:
            return int(struct.unpack("Q", os.read(self._fd, 8))[0])
        except BlockingIOError:
            return 0

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class Sleeper:
    """Blocking sleeps to absolute ``time.monotonic()`` instants: no event-loop turn between
    the wake-up and the caller's next line. ``time.sleep`` is CPython's ``clock_nanosleep``
    on CLOCK_MONOTONIC to an absolute deadline (its own clock read plus the time left,
    rounded up: never before ``deadline``, a fraction of a microsecond after it), at a
    fifth of the instructions of that call through ctypes.

    ``spin_s``: the sleep ends that long before ``deadline`` and the rest is spun (the clock
    read in a loop). A wake-up from ``clock_nanosleep`` comes p50 ~14 / p99 ~32 us late on
    these machines even under SCHED_FIFO (a C loop); one within ``spin_s`` then returns at
    ``deadline`` itself, a later one as it comes (``spin_s`` less late), for about
    ``spin_s`` minus the typical wake-up lateness of CPU each."""

    def __init__(self, spin_s: float = 0.0) -> None:
        self.spin_s = spin_s

    def until(self, deadline: float) -> None:
        """Return at ``deadline`` (at once when it has passed)."""
        monotonic = time.monotonic
        left = deadline - monotonic() - self.spin_s
        if left > 0:
            time.sleep(left)
        while monotonic() < deadline:
            pass


# ---------------------------------------------------------------- real time


@dataclass
class DriverStats:
    """What a real-time driver counted.

    On a host-paced link each SYNC's frames are due at one instant (the SYNC plus
    ``batch_s``); how late they were handed to the link after it is kept in
    :attr:`SYNC_LATE_BUCKET_US` buckets (the last one: that much or more), so the
    emulator's own share of the SYNC jitter a host sees can be told from the rest
    (the pty, the host's wake-up).
    """

    SYNC_LATE_BUCKET_US: ClassVar[int] = 10
    SYNC_LATE_BUCKETS: ClassVar[int] = 2000

    wakeups: int = 0
    frames_out: int = 0
    frames_in: int = 0
    max_lateness_s: float = 0.0  # how late advance ran after the event it woke for
    stalls: int = 0  # wake-ups over ``RealTimeDriver.STALL_S`` late: the clock base moved on
    stalled_s: float = 0.0  # the time those stalls took out of the module's clock
    timer_sets: int = 0  # timerfd (re)armed: once per wake-up on the event loop, never held
    held: bool = False  # the SYNC's frames held to their instant by the tick thread
    sync_late: list[int] = field(default_factory=lambda: [0] * DriverStats.SYNC_LATE_BUCKETS)
    sync_late_max_s: float = 0.0

    def add_sync_late(self, late: float) -> None:
        """Count one SYNC's frames handed over ``late`` seconds after their instant."""
        if late > self.sync_late_max_s:
            self.sync_late_max_s = late
        bucket = int(late * 1e6) // self.SYNC_LATE_BUCKET_US if late > 0 else 0
        self.sync_late[bucket if bucket < self.SYNC_LATE_BUCKETS else -1] += 1

    def sync_lateness(self) -> dict[str, float] | None:
        """``{"n", "p50_us", "p99_us", "p999_us", "max_us"}`` of the SYNC write lateness
        (percentiles to the bucket's upper edge), or None when no SYNC was written."""
        n = sum(self.sync_late)
        if n == 0:
            return None
        out: dict[str, float] = {"n": float(n)}
        for name, q in (("p50_us", 0.5), ("p99_us", 0.99), ("p999_us", 0.999)):
            seen = 0
            for bucket, count in enumerate(self.sync_late):
                seen += count
                if seen >= q * n:
                    out[name] = float((bucket + 1) * self.SYNC_LATE_BUCKET_US)
                    break
        out["max_us"] = self.sync_late_max_s * 1e6
        return out


class RealTimeDriver:
    """Advance a module against CLOCK_MONOTONIC; wake for ``module.next_wakeup()``.

    The module is a discrete-event model: whenever ``advance`` runs, it handles
    every event in simulated-time order, so waking late never changes what
    happens, only when frames reach the host. Hence wake-ups other than a
    SYNC are batched at least ``batch_s`` apart (like USB, which moves bulk
    data in 1 ms frames anyway); a SYNC is woken for on time, on serial
    ``batch_s`` after it: its copy and the boards' answers then go out together
    at a fixed offset, and frames to the boards wait for that wake-up
    (``MotorModule.next_host_wakeup``).

    ``hold`` (serial over a pty, under a real-time policy) makes that offset exact and
    takes the tick off the event loop: a thread of its own (:meth:`start`; it inherits
    the process's real-time policy) sleeps to ``READ_LEAD_S`` before each SYNC, takes
    what the host sent since the last wake-up (``pull``, set by the edge, which then does
    not watch the pty: :meth:`receive` counts those frames from the module's clock, the
    last SYNC's write instant, so a command read then is in time for this SYNC),
    advances the module ``batch_s`` past the SYNC, sleeps to that instant (its last
    ``SPIN_S`` spun) and hands the frames over (the edge's ``send_at``: its wait and write
    with the GIL released where compiled; else :class:`Sleeper` and ``send``), then runs
    the requests queued by :meth:`call` by then: at a SYNC boundary (the module's clock
    is that write instant), after the write, so no request holds a write back. The write
    so no longer depends on how late the wake-up ran or how long the advance took, as
    long as both fit in ``READ_LEAD_S + batch_s``. Prompt under SCHED_FIFO; under a
    loaded fair scheduler a sleep can overrun by milliseconds, so the tool asks for it
    only when the real-time policy was granted.

    ``max_idle_s`` bounds the sleep so board timers (heartbeat, watchdog) run
    even when no SYNC is due (``sync_hz = 0``: the host is the clock). A wake-up
    more than ``STALL_S`` late means this process was stalled (stopped, paging,
    starved): :meth:`now` moves the clock base on by the lateness instead of
    replaying the stalled time (a real module's time goes on and the host's frames
    meanwhile reach it as they come, so its boards never see the host silent for
    the emulator's stall; counted in ``stats.stalls``).
    ``idle`` (e.g. ``fo_firmware_host.realtime.GcGuard.idle``, passed in by the
    tool: this package imports only ``protocol``) runs after a wake-up that
    leaves at least ``IDLE_SLACK_S`` before the next one, at most every
    ``IDLE_EVERY_S``: where the garbage collector can run without delaying a SYNC.
    """

    IDLE_SLACK_S = 0.0002
    IDLE_EVERY_S = 0.005
    #: a wake-up this much later than its instant: a stall of this process, not replayed
    #: (under the boards' 50 ms watchdog: a shorter lateness is caught up, frames late).
    STALL_S = 0.02
    #: held: how long before a SYNC its wake-up reads the host's bytes, so that reading them,
    #: the boards taking them and the SYNC's own advance fit before the write ``batch_s``
    #: after it (at load 10: write lateness p99 90 us at 0, 30..50 us at 100 us)
    READ_LEAD_S = 0.0001
    #: held: the last stretch before a SYNC's write instant spun, not slept (:class:`Sleeper`)
    SPIN_S = 15e-6
    #: two deadlines this close are the same wake-up (a discrete-event module does not mind
    #: when it wakes)
    _SAME_S = 1e-6

    def __init__(self, module: MotorModule, send: Callable[[Frames], None], *,
                 clock: str = "timerfd", max_idle_s: float = 0.005,
                 batch_s: float = 0.00025, idle: Callable[[], None] | None = None,
                 hold: bool = False, spin_s: float | None = None) -> None:
        if clock not in ("timerfd", "asyncio"):
            raise EmulatorError(f"unknown clock {clock!r} (timerfd or asyncio)")
        self.module = module
        self._send = send
        self.clock = clock
        self.max_idle_s = max_idle_s
        self.batch_s = batch_s
        self._last_wake = 0.0
        self.t0 = time.monotonic() - module.t
        self.stats = DriverStats()
        self._timer: TimerFd | None = None
        self._handle: asyncio.TimerHandle | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._target = float("inf")  # the pending wake-up's simulated time (none yet)
        self._armed: float | None = None  # the deadline the timer is set for, while pending
        self._idle = idle
        self._idle_at = 0.0
        self._sync_due: float | None = None  # the wake-up pending is a SYNC's: due then
        #: held on a host-paced link: the edge's read of the host's bytes, run at each
        #: wake-up (it calls :meth:`receive`) instead of a wake-up of its own
        self.pull: Callable[[], None] | None = None
        #: held: the edge's ``send_at(frames, deadline, spin_s) -> the clock at the write``
        #: (the wait and the write without the GIL); None: :class:`Sleeper`, then ``send``
        self.send_at: Callable[[Frames, float, float], float] | None = None
        self._paced = module.host_paced  # fixed for a module's life (its link and SYNC rate)
        # held: a tick thread's sleeps; ``clock="asyncio"`` (the benchmark's baseline) never
        self._held = hold and self._paced and clock == "timerfd"
        self.stats.held = self._held
        # held: the SYNC's wake-up comes READ_LEAD_S before it (less when the period is short)
        period = 1.0 / module.config.sync_hz if self._paced else 0.0
        self._lead = max(0.0, min(self.READ_LEAD_S, period - batch_s)) if self._held else 0.0
        self._sleeper = Sleeper(self.SPIN_S if spin_s is None else spin_s)
        self._thread: threading.Thread | None = None
        self._halt = threading.Event()
        self._calls: deque[Callable[[], None]] = deque()  # for the tick thread, in order
        #: what ended the tick thread (re-raised by :meth:`check`)
        self.error: BaseException | None = None

    @property
    def reads_at_wakeup(self) -> bool:
        """Whether the edge should leave the host's bytes to ``pull`` (held, host-paced)."""
        return self._held

    def now(self) -> float:
        """Simulated time that corresponds to now; after a stall (a wake-up more than
        ``STALL_S`` late) the clock base first moves on by the lateness."""
        t = time.monotonic() - self.t0
        late = t - self._target
        if late > self.STALL_S:
            self.t0 += late
            self.stats.stalls += 1
            self.stats.stalled_s += late
            t -= late
        return t

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Start waking on ``loop`` (held: in a thread of its own)."""
        self._loop = loop
        self.t0 = time.monotonic() - self.module.t
        self._armed = None
        if self._held:
            self._plan()
            self._halt.clear()
            self._thread = threading.Thread(target=self._tick_loop, name="hil_mock-tick",
                                            daemon=True)
            self._thread.start()
            return
        if self.clock == "timerfd":
            self._timer = TimerFd()
            loop.add_reader(self._timer.fileno(), self._wake)
        self._arm()

    def stop(self) -> None:
        """Stop waking (idempotent)."""
        if self._thread is not None:
            self._halt.set()
            self._thread.join(5.0)
            self._thread = None
        if self._timer is not None and self._loop is not None:
            self._loop.remove_reader(self._timer.fileno())
            self._timer.close()
            self._timer = None
        if self._handle is not None:
            self._handle.cancel()
            self._handle = None
        self._armed = None

    def check(self) -> None:
        """Raise if the tick thread failed."""
        if self.error is not None:
            raise EmulatorError(f"the emulator's tick failed: {self.error!r}") from self.error

    async def call(self, fn: Callable[[], T]) -> T:
        """``fn()`` where the module may be touched: held, in the tick thread right after its
        next SYNC write (the module's clock at that write instant; before the next read);
        else in this event loop, after what is due on it. Cancelled before it runs, ``fn``
        is not run."""
        if self._thread is None:
            await asyncio.sleep(0)
            return fn()
        self.check()  # a dead tick thread would never run it
        future: Future[T] = Future()

        def run() -> None:
            if not future.set_running_or_notify_cancel():
                return  # its caller gave up (cancelled): not run, and nothing to answer
            try:
                future.set_result(fn())
            except BaseException as exc:
                future.set_exception(exc)

        self._calls.append(run)
        return await asyncio.wrap_future(future)

    def receive(self, records: Iterable[Record]) -> None:
        """Frames from the host, arriving now.

        When ``module.host_paced`` they are only queued (at now, the module's clock may be
        behind): a frame to the boards is no reason to wake (``next_host_wakeup``), so the
        next wake-up handles them in time order, without a re-arm per read. Read by
        ``pull`` (held) they count from the module's clock, the last SYNC's write instant:
        they came after it and before this wake-up (see docs/emulator.md "Time modes").
        """
        module = self.module
        records = list(records)
        self.stats.frames_in += len(records)
        if self.pull is not None:  # the wake-up reading them looks at the clock itself
            module.receive_many(records, module.t)
            return
        now = self.now()
        paced = self._paced
        if not paced:
            self._pump(now)
        module.receive_many(records, now)
        if not paced:
            self._arm()

    def pump(self) -> None:
        """Advance to now, send what reached the host, re-arm."""
        self._pump(self.now())
        self._arm()

    def _pump(self, now: float, due: float | None = None) -> None:
        """Advance to ``now`` (simulated) and send; ``due``: the instant a SYNC's frames
        are due at (counted in the stats)."""
        out = self.module.advance(now)
        if out:
            self._hand_over(out, due if due is not None and now >= due else None)

    def _hand_over(self, out: Frames, due: float | None) -> None:
        if due is not None:
            self.stats.add_sync_late(self.now() - due)
        self.stats.frames_out += len(out)
        self._send(out)

    # ------------------------------------------------------------ held: the tick thread

    def _tick_loop(self) -> None:
        _name_thread(b"hil_mock-tick")  # so that ps, perf and ftrace name it
        _tighten_timer_slack()
        try:
            while not self._halt.is_set():
                left = self.t0 + self._target - time.monotonic()
                if left > 0:
                    time.sleep(left)
                self._tick()
        except BaseException as exc:  # re-raised in the event loop's thread by check()
            self.error = exc

    def _tick(self) -> None:
        """One held wake-up, ``READ_LEAD_S`` before a SYNC: read, advance to the SYNC's write
        instant, sleep to it, write; then the requests queued before the write."""
        stats = self.stats
        stats.wakeups += 1
        if self.pull is not None:
            self.pull()
        now = self._woken()
        due = self._sync_due
        if due is not None and due > now:
            self._last_wake = due
            out = self.module.advance(due)
            # planned before the write, so the write is the last thing before this wake-up
            # ends and the pty's kernel worker (below this process's priority) can run
            self._plan()
            if out:
                self._hand_over_at(out, due)
        else:
            self._last_wake = now
            self._pump(now, due)
            self._plan()
        calls = self._calls
        for _ in range(len(calls)):  # those queued before the write: one boundary a wake-up
            calls.popleft()()
        self._idle_turn(now)

    def _hand_over_at(self, out: Frames, due: float) -> None:
        """Hand a SYNC's frames over at their instant ``due`` (simulated): through the
        edge's ``send_at`` (its wait and write without the GIL) where it has one."""
        deadline = self.t0 + due
        if self.send_at is None:
            self._sleeper.until(deadline)
            self._hand_over(out, due)
            return
        self.stats.frames_out += len(out)
        self.stats.add_sync_late(self.send_at(out, deadline, self._sleeper.spin_s) - deadline)

    # ------------------------------------------------------------ not held: the event loop

    def _wake(self) -> None:
        # the timerfd's expiration count is not read: ``_arm`` below re-arms the timer,
        # which clears it (and its readiness)
        self._handle = None
        self._armed = None
        self.stats.wakeups += 1
        now = self._woken()
        self._last_wake = now
        self._pump(now, self._sync_due)
        self._arm()
        self._idle_turn(now)

    def _woken(self) -> float:
        """Now (simulated), the wake-up's lateness counted."""
        now = self.now()
        late = now - self._target
        if late > self.stats.max_lateness_s:
            self.stats.max_lateness_s = late
        return now

    def _idle_turn(self, now: float) -> None:
        """The edge's idle work, every ``IDLE_EVERY_S`` when the next wake-up leaves slack."""
        if self._idle is not None and now >= self._idle_at and \
                self._target - self.now() >= self.IDLE_SLACK_S:
            self._idle_at = now + self.IDLE_EVERY_S
            self._idle()

    def _plan(self) -> None:
        """The next wake-up's simulated time (``_target``) and the instant a SYNC's frames
        are due at when it is that SYNC's (``_sync_due``)."""
        module = self.module
        batched = module.next_host_wakeup()
        if batched < self._last_wake + self.batch_s:
            batched = self._last_wake + self.batch_s
        sync_t = module.next_sync
        if self._paced and not self._held:
            sync_t += self.batch_s
        wake_sync = sync_t - self._lead
        target = min(batched, wake_sync, module.t + self.max_idle_s)
        self._sync_due = None
        if self._paced and target == wake_sync:
            self._sync_due = sync_t + self.batch_s if self._held else sync_t
        self._target = target

    def _arm(self) -> None:
        self._plan()
        deadline = self.t0 + self._target
        armed = self._armed
        if armed is not None and -self._SAME_S < deadline - armed < self._SAME_S:
            return  # still pending for that instant (host bytes came)
        self._armed = deadline
        if self._timer is not None:
            self._timer.arm(deadline)
            self.stats.timer_sets += 1
        elif self._loop is not None:
            if self._handle is not None:
                self._handle.cancel()
            self._handle = self._loop.call_at(deadline - time.monotonic() + self._loop.time(),
                                              self._wake)


# ---------------------------------------------------------------- serial over a pty


def open_pty() -> tuple[int, int, str]:
    """A pseudo-terminal in raw mode: (master fd, slave fd, slave path).

    The server keeps the slave open so a client closing it does not hang up
    the master; pyserial flushes stale input when it opens the port.
    """
    try:
        master, slave = os.openpty()
    except OSError as exc:
        raise EmulatorError(f"cannot open a pseudo-terminal: {exc}") from None
    tty.setraw(slave)
    tty.setraw(master)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class SerialEdge:
    """Bytes of a pty master <-> a real-time driver, COBS-framed both ways (the compiled
    twins of ``protocol.framing``'s, ``hil_mock.framing_native``, where they load)."""

    #: bytes buffered for a slow reader before new output is dropped.
    PENDING_LIMIT = 256 * 1024

    def __init__(self, master_fd: int, driver_factory: Callable[[Callable[[Frames], None]],
                                                                RealTimeDriver],
                 byte_hook: ByteHook | None = None) -> None:
        self.fd = master_fd
        self.deframer = framing_native.make_deframer()
        self._encode = framing_native.encoder()
        self._write_at = framing_native.writer()
        self.byte_hook = byte_hook
        self._seq = 0
        self._pending = bytearray()
        self._writer = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self.dropped_bytes = 0
        self.driver = driver_factory(self.send)

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        if self.driver.reads_at_wakeup:  # read in the SYNC's wake-up, not a wake-up of its own
            self.driver.pull = self._on_readable
            self.driver.send_at = self.send_at
        else:
            loop.add_reader(self.fd, self._on_readable)
        self.driver.start(loop)

    def stop(self) -> None:
        self.driver.stop()
        if self._loop is not None:
            if self.driver.pull is None:
                self._loop.remove_reader(self.fd)
            if self._writer:
                self._loop.remove_writer(self.fd)
            self._writer = False

    def _read(self) -> bytes:
        """What the host wrote (b"" when nothing is there)."""
        try:
            return os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:  # EIO: no slave open (cannot happen while we hold it)
            if exc.errno != errno.EIO:
                raise
            return b""

    def _on_readable(self) -> None:
        data = self._read()
        if not data:
            return
        if self.byte_hook is not None:
            data = self.byte_hook(data, Direction.TO_MODULE)
        records = self.deframer.feed(data)
        if records:
            self.driver.receive(records)

    def send(self, frames: Frames) -> None:
        """Frame and write what reached the host (all of them in one write)."""
        self._write(self._frame(frames))

    def send_at(self, frames: Frames, deadline: float, spin_s: float) -> float:
        """:meth:`send` at ``deadline`` (``time.monotonic()`` s): framed first, then the wait
        and the write, with the GIL released where compiled (``framing_native.writer``: no
        other thread of the process can then hold the write back), else :class:`Sleeper`
        and :meth:`send`'s write; the clock just before the write."""
        data = self._frame(frames)
        write_at = self._write_at
        if write_at is None or self._pending:
            Sleeper(spin_s).until(deadline)
            wrote = time.monotonic()
            self._write(data)
            return wrote
        n, err, wrote = write_at(self.fd, data, deadline, spin_s)
        if n < 0:
            if err not in (errno.EAGAIN, errno.EINTR, errno.EIO):
                raise OSError(err, os.strerror(err))
            n = len(data) if err == errno.EIO else 0  # EIO: nobody listening
        if n < len(data):
            self._queue(data[n:])
        return wrote

    def _frame(self, frames: Frames) -> bytes:
        """The wire bytes of ``frames``, each with the next sequence number."""
        hook = self.byte_hook
        seq = self._seq
        if hook is None:
            data, seq = self._encode(frames, seq)
        else:  # the byte-level faults see each frame
            chunks = []
            for _, record in frames:
                chunks.append(hook(encode_frame(record, seq), Direction.TO_HOST))
                seq = (seq + 1) & 0xFF
            data = b"".join(chunks)
        self._seq = seq
        return data

    def _write(self, data: bytes) -> None:
        if self._pending:
            self._queue(data)
            if self.driver.reads_at_wakeup:  # the tick thread writes: no writer on the loop
                self._flush()
            return
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            n = len(data)  # nobody listening
        if n < len(data):
            self._queue(data[n:])

    def _queue(self, data: bytes) -> None:
        if len(self._pending) + len(data) > self.PENDING_LIMIT:
            self.dropped_bytes += len(data)
            return
        self._pending += data
        if not self._writer and self._loop is not None and not self.driver.reads_at_wakeup:
            self._loop.add_writer(self.fd, self._flush)
            self._writer = True

    def _flush(self) -> None:
        try:
            n = os.write(self.fd, self._pending)
        except BlockingIOError:
            return
        del self._pending[:n]
        if not self._pending and self._writer and self._loop is not None:
            self._loop.remove_writer(self.fd)
            self._writer = False


async def _wait(stop: asyncio.Event, duration: float | None, check: Callable[[], None]) -> None:
    """Wait for ``stop`` (or ``duration``), waking each second to run ``check``."""
    loop = asyncio.get_running_loop()
    end = None if duration is None else loop.time() + duration
    while not stop.is_set():
        left = 1.0 if end is None else min(1.0, end - loop.time())
        if left <= 0:
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=left)
        check()


def _byte_hook(injector: FaultInjector | None) -> ByteHook | None:
    return injector.attach_byte_edge() if injector is not None else None


async def serve_serial(module: MotorModule, *, stop: asyncio.Event,
                       injector: FaultInjector | None = None,
                       on_ready: Callable[[str], None] | None = None,
                       clock: str = "timerfd", duration: float | None = None,
                       pty: tuple[int, int, str] | None = None,
                       idle: Callable[[], None] | None = None, hold: bool = False,
                       spin_s: float | None = None,
                       on_driver: Callable[[RealTimeDriver], None] | None = None
                       ) -> SerialEdge:
    """Serve ``module`` on a pseudo-terminal until ``stop`` is set (or ``duration`` ends);
    ``hold``, ``spin_s``: each SYNC's frames written at their instant, from a tick thread
    (see :class:`RealTimeDriver`); ``on_driver`` gets the driver once it runs."""
    master, slave, path = pty or open_pty()
    loop = asyncio.get_running_loop()
    edge = SerialEdge(master, lambda send: RealTimeDriver(module, send, clock=clock, idle=idle,
                                                          hold=hold, spin_s=spin_s),
                      _byte_hook(injector))
    edge.start(loop)
    try:
        if on_driver is not None:
            on_driver(edge.driver)
        if on_ready is not None:
            on_ready(f"serial://{path}")
        await _wait(stop, duration, edge.driver.check)
    finally:
        edge.stop()
        if pty is None:
            os.close(master)
            os.close(slave)
    return edge


# ---------------------------------------------------------------- python-can


class CanEdge:
    """A python-can bus <-> a real-time driver."""

    def __init__(self, bus: Any, module: MotorModule, *, fd: bool, clock: str = "timerfd",
                 idle: Callable[[], None] | None = None) -> None:
        self.bus = bus
        self.fd = fd
        self.tx_errors = 0
        self.driver = RealTimeDriver(module, self.send, clock=clock, idle=idle)
        self._notifier: Any = None

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        import can

        self._notifier = can.Notifier(self.bus, [self._on_message], timeout=0.1, loop=loop)
        self.driver.start(loop)

    def stop(self) -> None:
        self.driver.stop()
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None

    def check(self) -> None:
        """Raise if the reader thread died."""
        if self._notifier is not None and self._notifier.exception is not None:
            raise EmulatorError(f"CAN reader failed: {self._notifier.exception}")

    def _on_message(self, msg: Any) -> None:
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return
        self.driver.receive([Record(msg.arbitration_id, bytes(msg.data))])

    def send(self, frames: Frames) -> None:
        import can

        for _, record in frames:
            data = record.data
            is_fd = self.fd and len(data) > 8
            if is_fd:
                data = data + bytes(bus_timing.fd_length(len(data)) - len(data))
            msg = can.Message(arbitration_id=record.can_id, data=data, is_extended_id=False,
                              is_fd=is_fd, bitrate_switch=is_fd)
            try:
                self.bus.send(msg, timeout=0.001)
            except can.CanError:
                self.tx_errors += 1


def open_can(interface: str, channel: str, *, fd: bool = False, bitrate: int = 1_000_000,
             data_bitrate: int = 5_000_000) -> Any:
    """A python-can bus (``receive_own_messages=False``); EmulatorError if it cannot open."""
    try:
        import can

        kwargs: dict[str, Any] = {"receive_own_messages": False}
        if interface != "virtual":
            kwargs.update(bitrate=bitrate, fd=fd)
            if fd:
                kwargs["data_bitrate"] = data_bitrate
        return can.Bus(interface=interface, channel=channel, **kwargs)
    except Exception as exc:  # python-can raises many kinds
        raise EmulatorError(f"cannot open CAN bus {interface}/{channel}: {exc}") from None


async def serve_can(module: MotorModule, *, interface: str, channel: str, stop: asyncio.Event,
                    fd: bool = False, bitrate: int = 1_000_000, data_bitrate: int = 5_000_000,
                    on_ready: Callable[[str], None] | None = None, clock: str = "timerfd",
                    duration: float | None = None, idle: Callable[[], None] | None = None,
                    on_driver: Callable[[RealTimeDriver], None] | None = None) -> CanEdge:
    """Serve ``module`` on a python-can bus until ``stop`` is set (or ``duration`` ends);
    ``on_driver`` gets the driver once it runs."""
    bus = open_can(interface, channel, fd=fd, bitrate=bitrate, data_bitrate=data_bitrate)
    edge = CanEdge(bus, module, fd=fd, clock=clock, idle=idle)
    try:
        edge.start(asyncio.get_running_loop())
        if on_driver is not None:
            on_driver(edge.driver)
        if on_ready is not None:
            on_ready(CanLink(interface, channel, bitrate, fd, data_bitrate).url())
        await _wait(stop, duration, edge.check)
    finally:
        edge.stop()
        bus.shutdown()
    return edge


# ---------------------------------------------------------------- whole server


async def serve(module: MotorModule, link: str | CanLink, *, stop: asyncio.Event,
                injector: FaultInjector | None = None,
                on_ready: Callable[[str], None] | None = None, clock: str = "timerfd",
                duration: float | None = None, idle: Callable[[], None] | None = None,
                hold: bool = False, spin_s: float | None = None,
                on_driver: Callable[[RealTimeDriver], None] | None = None) -> DriverStats:
    """Serve on ``"serial"``, ``"slcan"`` (a new pty each) or a :class:`CanLink`, until ``stop``;
    the driver's counters at the end. ``hold``, ``spin_s``: see :func:`serve_serial` (serial
    only); ``on_driver`` gets the driver once it runs."""
    edge: SerialEdge | CanEdge
    if isinstance(link, CanLink):
        if injector is not None:
            injector.install()
        edge = await serve_can(module, interface=link.interface, channel=link.channel,
                               stop=stop, fd=link.fd, bitrate=link.bitrate,
                               data_bitrate=link.data_bitrate, on_ready=on_ready, clock=clock,
                               duration=duration, idle=idle, on_driver=on_driver)
    elif link == "serial":
        if injector is not None:
            injector.install()
        edge = await serve_serial(module, stop=stop, injector=injector, on_ready=on_ready,
                                  clock=clock, duration=duration, idle=idle, hold=hold,
                                  spin_s=spin_s, on_driver=on_driver)
    elif link == "slcan":  # the CAN bus behind an SLCAN adapter on a pty (hil_mock/slcan.py)
        from hil_mock.slcan import serve_slcan

        if injector is not None:
            injector.install()
        edge = await serve_slcan(module, stop=stop, on_ready=on_ready, clock=clock,
                                 duration=duration, idle=idle, on_driver=on_driver)
    else:
        raise EmulatorError(f"unknown link {link!r} (serial or a CanLink)")
    return edge.driver.stats


def run_server(module: MotorModule, link: str | CanLink, *,
               injector: FaultInjector | None = None,
               on_ready: Callable[[str], None] | None = None, clock: str = "timerfd",
               duration: float | None = None, idle: Callable[[], None] | None = None,
               hold: bool = False, spin_s: float | None = None,
               control_path: str | None = None, control: Control | None = None) -> DriverStats:
    """Run ``serve`` in a new event loop until SIGTERM/SIGINT (or ``duration``); the
    driver's counters at the end.

    ``idle``, ``hold``, ``spin_s``: see :class:`RealTimeDriver`. ``control_path``: also listen
    for control requests there (``hil_mock.control``; ``control`` or a new one with
    ``injector``), from before ``on_ready`` until the end, each run where the module runs
    (``RealTimeDriver.call``); the socket file is removed at exit.
    """
    if control_path is not None and control is None:
        from hil_mock.control import Control
        from hil_mock.faults import FaultInjector

        injector = injector or FaultInjector(module)
        control = Control(module, injector)
    elif control is not None and injector is None:
        injector = control.injector

    async def main() -> DriverStats:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        listener = None
        drivers: list[RealTimeDriver] = []  # the one serving, once it runs

        async def call(fn: Callable[[], Any]) -> Any:
            return await drivers[0].call(fn) if drivers else fn()

        try:
            if control_path is not None and control is not None:
                from hil_mock.control import serve_control

                listener = await serve_control(control_path, control, call=call)
            return await serve(module, link, stop=stop, injector=injector, on_ready=on_ready,
                               clock=clock, duration=duration, idle=idle, hold=hold,
                               spin_s=spin_s, on_driver=drivers.append)
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            if listener is not None:
                from hil_mock.control import remove_socket

                listener.close()
                remove_socket(control_path or "")

    return asyncio.run(main())


# ---------------------------------------------------------------- in-process helpers


@dataclass
class _ThreadState:
    loop: asyncio.AbstractEventLoop | None = None
    stop: asyncio.Event | None = None
    url: str | None = None
    error: BaseException | None = None
    ready: threading.Event = field(default_factory=threading.Event)


class EmulatorThread:
    """The server in a background thread (in-process tests): ``with EmulatorThread(...) as e``."""

    def __init__(self, config: ModuleConfig | None = None, link: str | CanLink = "serial", *,
                 faults: str | None = None, module: MotorModule | None = None,
                 clock: str = "timerfd") -> None:
        self.module = module or MotorModule(config or ModuleConfig())
        self.link = link
        self.clock = clock
        self.injector: FaultInjector | None = None
        if faults:
            from hil_mock.faults import FaultInjector

            self.injector = FaultInjector(self.module, faults)
        self._state = _ThreadState()
        self._thread = threading.Thread(target=self._run, name="hil_mock-server", daemon=True)

    @property
    def url(self) -> str:
        """The link URL the host opens."""
        assert self._state.url is not None, "not started"
        return self._state.url

    def start(self, timeout: float = 10.0) -> EmulatorThread:
        """Start serving; return once the link is open."""
        self._thread.start()
        if not self._state.ready.wait(timeout):
            raise EmulatorError("emulator thread did not start in time")
        if self._state.error is not None:
            raise EmulatorError(f"emulator failed to start: {self._state.error}")
        return self

    def call(self, fn: Callable[[MotorModule], T], timeout: float = 5.0) -> T:
        """Run ``fn(module)`` in the server thread (the module is not thread-safe)."""
        loop = self._state.loop
        assert loop is not None, "not started"
        future: Future[T] = Future()

        def run() -> None:
            try:
                future.set_result(fn(self.module))
            except BaseException as exc:
                future.set_exception(exc)

        loop.call_soon_threadsafe(run)
        return future.result(timeout)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop serving and join the thread."""
        state = self._state
        if state.loop is not None and state.stop is not None and not state.loop.is_closed():
            with contextlib.suppress(RuntimeError):
                state.loop.call_soon_threadsafe(state.stop.set)
        self._thread.join(timeout)

    def __enter__(self) -> EmulatorThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        state = self._state

        def ready(url: str) -> None:
            state.url = url
            state.ready.set()

        async def main() -> None:
            state.loop = asyncio.get_running_loop()
            state.stop = asyncio.Event()
            await serve(self.module, self.link, stop=state.stop, injector=self.injector,
                        on_ready=ready, clock=self.clock)

        try:
            asyncio.run(main())
        except BaseException as exc:
            state.error = exc
        finally:
            state.ready.set()


class InProcessLink:
    """A real-time in-process link to a module (no bytes): records in, timed records out."""

    def __init__(self, module: MotorModule, *, clock: str = "timerfd",
                 queue_limit: int = 100_000) -> None:
        self.module = module
        self._queue: asyncio.Queue[tuple[float, Record]] = asyncio.Queue(queue_limit)
        self.dropped = 0
        self.driver = RealTimeDriver(module, self._put, clock=clock)

    def _put(self, frames: Frames) -> None:
        for item in frames:
            try:
                self._queue.put_nowait(item)
            except asyncio.QueueFull:
                self.dropped += 1

    async def start(self) -> None:
        """Start the clock on the running loop."""
        self.driver.start(asyncio.get_running_loop())

    def send(self, *records: Record) -> None:
        """The host puts records on the link now."""
        self.driver.receive(records)

    async def recv(self, timeout: float) -> tuple[float, Record] | None:
        """The next frame that reached the host, or None after ``timeout`` seconds."""
        try:
            return await asyncio.wait_for(self._queue.get(), timeout)
        except TimeoutError:
            return None

    def close(self) -> None:
        """Stop the clock."""
        self.driver.stop()
