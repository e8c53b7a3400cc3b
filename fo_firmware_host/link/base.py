"""The small abstract link every adapter implements, its inbox and its statistics.

How it works: an adapter turns its transport (a serial port, a python-can bus,
the in-process emulator) into two things: ``send(records)`` and a bounded
:class:`Inbox` of ``(t, Record)`` pairs that its reader fills (the serial
reader queues a run of like frames as one ``(t, FrameRun)``: ``recv`` hands
out its records one by one, ``recv_item`` the run whole, for the module
core). ``recv(deadline)`` waits on the inbox until ``deadline`` on the link's own clock (``now()``:
the event loop's clock for real links, simulated time for a lockstep
emulator) and returns None on timeout: every wait is bounded. A reader that
dies calls :meth:`Inbox.fail`; the next ``recv`` (once the frames already
queued are taken) raises :class:`~fo_firmware_host.errors.LinkLost`, so a
dead reader stops motion instead of hanging it.

A frame observer (:data:`FrameHook`, the daemon's tap: ``daemon/tap.py``) may be set
with :meth:`Link.set_tap`: it is called with ``(t, record, rx)`` for every record the
inbox takes (rx) and every record :meth:`Link.send` puts on the link (tx, before the
adapter's ``_send``). Unset, a record costs one ``is None`` test.
"""

from __future__ import annotations

import abc
import asyncio
import collections
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from fo_firmware_host.errors import LinkLost
from protocol.framing import FrameRun
from protocol.ids import Record

if TYPE_CHECKING:
    from fo_firmware_host.link.cframing import SteadyReceiver
    from fo_firmware_host.module.values import CommandSeqs, TickCommands

#: a received record and the time it arrived, on the link's clock.
Received = tuple[float, Record]
#: what the inbox holds: a received record, or a run of them, and when it arrived.
Item = tuple[float, Record | FrameRun]
#: a frame observer: (link time, record, True if received / False if sent); must not block.
FrameHook = Callable[[float, Record, bool], None]


class Histogram:
    """Latency samples (seconds): a bounded ring for percentiles plus a running count."""

    def __init__(self, capacity: int = 1 << 17) -> None:
        self._ring = np.zeros(capacity)
        self.count = 0

    def add(self, seconds: float) -> None:
        """Record one sample."""
        self._ring[self.count % len(self._ring)] = seconds
        self.count += 1

    def samples(self) -> np.ndarray:
        """The samples kept (the newest ``capacity``)."""
        return self._ring[: min(self.count, len(self._ring))]

    def percentile(self, q: float) -> float | None:
        """The ``q``-th percentile in seconds, or None without samples."""
        data = self.samples()
        return float(np.percentile(data, q)) if len(data) else None

    def buckets(self) -> list[tuple[float, int]]:
        """(upper edge s, count) on a 1-2-5 scale from 1 us to 1 s (last bucket: the rest)."""
        edges = [m * 10.0**e for e in range(-6, 0) for m in (1, 2, 5)] + [1.0]
        counts = np.histogram(self.samples(), bins=[0.0, *edges, np.inf])[0]
        return [(edge, int(c)) for edge, c in zip([*edges, np.inf], counts, strict=True)]

    def summary(self, last: int | None = None) -> dict[str, Any]:
        """Count and p50/p99/max in microseconds (of the newest ``last`` samples if given).

        ``last`` keeps the cost in tens of microseconds (the whole ring takes ms).
        """
        data = self.samples()
        if not len(data):
            return {"count": 0}
        out: dict[str, Any] = {"count": self.count}
        if last is not None and last < len(data):
            data = data[np.arange(self.count - last, self.count) % len(data)]
            out["window"] = last
        p50, p99 = np.percentile(data, [50, 99])
        return {**out, "p50_us": round(float(p50) * 1e6, 1),
                "p99_us": round(float(p99) * 1e6, 1), "max_us": round(float(data.max()) * 1e6, 1)}


@dataclass
class LinkStats:
    """What a link and the session above it counted."""

    frames_tx: int = 0
    frames_rx: int = 0
    bytes_tx: int = 0
    bytes_rx: int = 0
    decode_errors: int = 0  # records that are not valid messages
    axis_count_errors: int = 0  # feedback of another axis count than the board's BootUp
    rx_overflows: int = 0  # records dropped because the inbox was full
    tx_errors: int = 0
    timeouts: int = 0  # waits that hit their deadline (SYNC, feedback, replies)
    cycles: int = 0
    missing_feedback: int = 0  # board-cycles with no feedback by the deadline
    late_feedback: int = 0  # feedback that came after its cycle's deadline
    sync_missed: int = 0  # SYNC counters skipped (or inferred from feedback)
    late_commands: int = 0  # commands sent after the next SYNC had already arrived
    reconnects: int = 0
    #: SYNC arrival -> last feedback of that cycle.
    sync_to_feedback: Histogram = field(default_factory=Histogram)
    #: last feedback of a cycle -> the next commands sent.
    feedback_to_command: Histogram = field(default_factory=Histogram)
    #: deframer counters (serial); summed into the report.
    deframer: list[dict[str, int]] = field(default_factory=list)

    def framing(self) -> dict[str, int]:
        """Sum of every deframer's counters (serial links; empty otherwise)."""
        total: dict[str, int] = {}
        for counters in self.deframer:
            for key, value in counters.items():
                total[key] = total.get(key, 0) + value
        return total

    @property
    def crc_errors(self) -> int:
        """Serial frames dropped for a bad CRC."""
        return self.framing().get("crc_errors", 0)

    @property
    def seq_gaps(self) -> int:
        """Serial frames missing according to the frame sequence numbers."""
        return self.framing().get("seq_gaps", 0)

    def as_dict(self, last: int | None = None) -> dict[str, Any]:
        """Every counter and the two latency summaries (see :meth:`Histogram.summary`)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, int):
                out[f.name] = value
        framing = self.framing()
        if framing:
            out["framing"] = framing
            out["crc_errors"] = framing.get("crc_errors", 0)
            out["seq_gaps"] = framing.get("seq_gaps", 0)
        out["sync_to_feedback"] = self.sync_to_feedback.summary(last)
        out["feedback_to_command"] = self.feedback_to_command.summary(last)
        return out


def _frames(item: Item) -> int:
    record = item[1]
    return record.count if type(record) is FrameRun else 1


class Inbox:
    """A bounded queue of received records (or runs) with one waiter and a fault slot."""

    def __init__(self, stats: LinkStats, limit: int = 8192) -> None:
        self._items: collections.deque[Item] = collections.deque()
        self._limit = limit
        self._stats = stats
        self._waiter: asyncio.Future[None] | None = None
        self.fault: BaseException | None = None
        self.tap: FrameHook | None = None
        #: the event loop its reader runs in, when the adapter knows it (else looked up)
        self.loop: asyncio.AbstractEventLoop | None = None

    def __len__(self) -> int:
        return len(self._items)

    def put(self, t: float, record: Record) -> None:
        """Queue a record (the oldest is dropped and counted when full)."""
        if len(self._items) >= self._limit:
            self._items.popleft()
            self._stats.rx_overflows += 1
        self._items.append((t, record))
        self._stats.frames_rx += 1
        if self.tap is not None:
            self.tap(t, record, True)
        self._wake()

    def put_many(self, t: float, records: Sequence[Record | FrameRun]) -> None:
        """Queue the records (and runs) of one read, all arrived at ``t`` (as :meth:`put`
        each, with one wake-up; a run is one entry, its frames counted)."""
        if not records:
            return
        items = self._items
        items.extend([(t, record) for record in records])
        over = len(items) - self._limit
        if over > 0:  # the oldest dropped and their frames counted, as put does
            self._stats.rx_overflows += sum(_frames(items.popleft()) for _ in range(over))
        frames = len(records)
        runs = [r for r in records if isinstance(r, FrameRun)]
        if runs:
            frames += sum(r.count - 1 for r in runs)
        self._stats.frames_rx += frames
        tap = self.tap
        if tap is not None:
            for record in records:
                for each in record.records() if isinstance(record, FrameRun) else (record,):
                    tap(t, each, True)
        self._wake()

    def fail(self, exc: BaseException) -> None:
        """The reader died: later waits raise LinkLost."""
        if self.fault is None:
            self.fault = exc
        self._wake()

    def clear_fault(self) -> None:
        """Forget a fault (after the adapter reopened its transport)."""
        self.fault = None

    def _wake(self) -> None:
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def pop_item(self) -> Item | None:
        """The oldest record or run, None if empty; raises LinkLost when empty after a
        fault."""
        if self._items:
            return self._items.popleft()
        if self.fault is not None:
            raise LinkLost(f"link lost: {self.fault}") from self.fault
        return None

    def pop(self) -> Received | None:
        """The oldest record (a run's records one by one), as :meth:`pop_item`."""
        item = self.pop_item()
        if item is None:
            return None
        t, record = item
        if isinstance(record, Record):
            return t, record
        first, *rest = record.records()
        self._items.extendleft([(t, each) for each in reversed(rest)])
        return t, first

    async def get_item(self, deadline: float) -> Item | None:
        """The oldest record or run, waiting until ``deadline`` (event-loop time); None on
        timeout."""
        item = self.pop_item()
        if item is None:
            await self._wait(deadline)
            item = self.pop_item()
        return item

    async def get(self, deadline: float) -> Received | None:
        """The oldest record (a run's one by one), as :meth:`get_item`."""
        item = self.pop()
        if item is None:
            await self._wait(deadline)
            item = self.pop()
        return item

    async def _wait(self, deadline: float) -> None:
        """Until something is queued, the reader fails, or ``deadline`` (event-loop time)."""
        loop = self.loop or asyncio.get_running_loop()
        if deadline - loop.time() <= 0:
            return
        waiter = self._waiter = loop.create_future()
        handle = loop.call_at(deadline, self._wake)
        try:
            await waiter
        finally:
            handle.cancel()
            self._waiter = None


class Link(abc.ABC):
    """A link to one motor module: send records, receive timed records, close."""

    #: True when the boards use the classic CAN layout (8-byte frames).
    classic: bool = False
    #: the URL the link was opened with.
    url: str = ""
    #: True when the link's clock is simulated and never waits for real time (emu://).
    lockstep: bool = False

    def __init__(self) -> None:
        self.stats = LinkStats()
        self.inbox = Inbox(self.stats)
        self.tap: FrameHook | None = None

    def set_tap(self, tap: FrameHook | None) -> None:
        """Observe every record received and sent (None: stop)."""
        self.tap = self.inbox.tap = tap

    def now(self) -> float:
        """The link's clock (seconds): event-loop time, or simulated time in lockstep."""
        return asyncio.get_running_loop().time()

    async def send(self, records: Sequence[Record]) -> None:
        """Put ``records`` on the link, in order (bounded; LinkLost when the link is gone)."""
        tap = self.tap
        if tap is not None:
            t = self.now()
            for record in records:
                tap(t, record, False)
        await self._send(records)

    @abc.abstractmethod
    async def _send(self, records: Sequence[Record]) -> None:
        """The adapter's send (see :meth:`send`)."""

    def send_commands(self, commands: TickCommands, seqs: CommandSeqs) -> bool:
        """Put one tick of Commands on the link straight from their values (Command
        sequence numbers from ``seqs``, advanced in place), the bytes :meth:`send` would
        put for the records ``ModuleCore.encode_commands`` makes, without an await; False
        where this link cannot (nothing sent: the caller encodes the records and calls
        :meth:`send`)."""
        return False

    async def recv(self, deadline: float) -> Received | None:
        """The next record and its arrival time, or None once ``deadline`` (``now()``) passed."""
        return await self.inbox.get(deadline)

    def recv_nowait(self) -> Received | None:
        """A record already received, or None."""
        return self.inbox.pop()

    async def recv_item(self, deadline: float) -> Item | None:
        """:meth:`recv`, a run of records whole where the adapter queues them (serial)."""
        return await self.recv(deadline)

    def recv_item_nowait(self) -> Item | None:
        """:meth:`recv_nowait`, a run whole where the adapter queues them (serial)."""
        return self.recv_nowait()

    def steady_receiver(self, nodes: tuple[int, ...], n_axes: int) -> SteadyReceiver | None:
        """The compiled steady read of this link for ``nodes`` of ``n_axes`` axes (the
        module session's steady cycle: docs/link.md), or None where it has none."""
        return None

    def recv_steady(self, deadline: float, receiver: SteadyReceiver) -> tuple[float, int] | None:
        """Wait (without an await) for the next read and take it as the steady cycle's:
        its arrival time and SYNC counter (``receiver`` holds its frames; the caller counts
        them in ``stats.frames_rx`` or queues their records). None: nothing
        taken (the read, if any, is in the inbox; the deadline passed; or the event loop
        has work): the caller takes the general path."""
        return None

    async def reopen(self, timeout: float) -> None:
        """Reopen the transport after a loss (serial ports); LinkLost if it cannot."""
        raise LinkLost(f"{self.url}: this link cannot be reopened")

    @abc.abstractmethod
    async def close(self) -> None:
        """Release the transport (idempotent)."""

    async def __aenter__(self) -> Link:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
