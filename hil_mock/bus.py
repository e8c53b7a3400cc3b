"""Frame timing on the emulated link, so an overloaded bus falls behind like a real one.

How it works. A :class:`Medium` sends one frame at a time. Frames are
submitted with the time they are ready; when the medium is free, the next
frame starts: on CAN the ready frame with the lowest id wins arbitration
(one shared medium for both directions), on the serial bridge each
direction is its own FIFO medium (USB is full duplex; towards the host, frames
ready at the same instant leave in id order, as they come off the boards' bus
behind the bridge: a SYNC's feedback before the heartbeats due with it). A frame is delivered
when its last bit has left. ``advance(t)`` returns every frame delivered by
time ``t``; frames whose arbitration happened before ``t`` are committed
(a later, higher-priority frame cannot overtake one already on the wire).
Busy time is accumulated so the load can be reported. Each medium keeps the
time of its next event (``next_event``) up to date, so the module's event
loop asks it in O(1). On CAN that is the next arbitration or delivery; a FIFO
medium has no arbitration to wait for, so its only events are deliveries: a
waiting frame is committed at ``advance`` once its start has passed (no frame
submitted later can be ready before a start that has already passed, so the
order is the same as if it had been committed at its start). A FIFO medium keeps its
waiting list sorted (a frame ready ahead of one waiting, the serial bridge's SYNC copy
each ms, is inserted at its place; a sorted list is a heap too) and starts frames by
walking it, without heap pops.

The serial link's two FIFO media are compiled where they can be (:func:`fifo_medium`: the
C twin ``Fifo`` of ``hil_mock/bus.c``, a CPython extension built by ``plant_native``'s
helper like the boards' and the framing's; ``FO_NO_JIT=1``, no gcc or no Python headers:
:class:`Medium`, the reference): the same deliveries, times and counts after every call
(``tests/hil_mock/test_bus.py`` runs both side by side).
"""

from __future__ import annotations

import heapq
from bisect import insort
from collections import deque
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from itertools import pairwise, repeat
from operator import attrgetter
from pathlib import Path
from types import ModuleType
from typing import Protocol

from hil_mock import plant_native
from protocol import bus_timing, framing
from protocol.ids import Record

SOURCE = Path(__file__).with_name("bus.c").read_text()
#: the compiled FIFO's table of frame times by data length (longer ones: asked of the Python
#: table)
_TABLE = 256


class Direction(Enum):
    """Which way a frame travels."""

    TO_MODULE = "to module"
    TO_HOST = "to host"


class LinkKind(Enum):
    """The physical link the module is reached by."""

    SERIAL = "serial"
    CLASSIC = "classic"
    FD = "fd"


_NEVER = float("inf")
_ID_SHIFT = 40  # ties_by_id: the id above any submission count
_DATA = attrgetter("data")



@dataclass(frozen=True)
class Timing:
    """Bit rates of the link."""

    kind: LinkKind = LinkKind.SERIAL
    bitrate: float = 1e6
    data_bitrate: float = 5e6
    serial_bytes_s: float = bus_timing.USB_FULL_SPEED_BYTES_S

    def frame_time(self, record: Record) -> float:
        """Seconds ``record`` occupies the medium (worst-case stuffing on CAN)."""
        if self.kind is LinkKind.CLASSIC:
            return bus_timing.classic_time_s(len(record.data), self.bitrate)
        if self.kind is LinkKind.FD:
            if len(record.data) <= 8:
                return bus_timing.classic_time_s(len(record.data), self.bitrate)
            return bus_timing.fd_time_s(len(record.data), self.bitrate, self.data_bitrate)
        framed = len(record.data) + framing.MIN_FRAME + 2  # COBS overhead + delimiter
        return framed / self.serial_bytes_s


class _FrameTimes(dict[int, float]):
    """Frame time by data length, computed on first use."""

    def __init__(self, timing: Timing) -> None:
        super().__init__()
        self._timing = timing

    def __missing__(self, length: int) -> float:
        duration = self[length] = self._timing.frame_time(Record(0, bytes(length)))
        return duration


Delivered = list[tuple[float, Record, Direction]]


class Wire(Protocol):
    """What the module and the bus use of a medium (:class:`Medium` or its compiled FIFO)."""

    @property
    def next_event(self) -> float: ...
    @property
    def busy_s(self) -> float: ...
    @property
    def frames(self) -> int: ...
    @property
    def overflows(self) -> int: ...
    @property
    def timing(self) -> Timing: ...

    def submit(self, record: Record, ready: float, direction: Direction,
               now: float | None = None) -> None: ...
    def submit_many(self, records: list[Record], ready: float, direction: Direction,
                    now: float | None = None) -> None: ...
    def advance(self, t: float) -> Delivered: ...
    def deliveries(self, t: float) -> list[tuple[float, Record]]: ...
    def backlog(self) -> int: ...
    def next_delivery(self) -> float | None: ...


class Medium:
    """One wire that carries one frame at a time."""

    #: frames a sender may queue before new ones are dropped (a CAN controller's TX queue).
    QUEUE_LIMIT = 64

    def __init__(self, timing: Timing, *, arbitrate: bool, ties_by_id: bool = False) -> None:
        self.timing = timing
        self.arbitrate = arbitrate
        #: FIFO: frames ready at the same instant go in CAN id order (the order key is the
        #: id above the submission count)
        self.ties_by_id = ties_by_id
        self._last_key = (-_NEVER, 0)  # ties_by_id: no waiting frame sorts after this
        self._waiting: list[tuple[float, int, Record, Direction]] = []  # by ready time
        self._contending: list[tuple[int, int, float, Record, Direction]] = []  # ready now
        self._in_flight: deque[tuple[float, Record, Direction]] = deque()  # ends in order
        self._free_at = 0.0
        self._order = 0
        self._max_ready = -_NEVER  # no frame was ready later than this (a bound)
        self._times = _FrameTimes(timing)
        self.busy_s = 0.0
        self.frames = 0
        self.overflows = 0
        #: earliest time something happens here (an arbitration or a delivery).
        self.next_event = _NEVER

    def submit(self, record: Record, ready: float, direction: Direction,
               now: float | None = None) -> None:
        """Queue ``record``, ready to send at ``ready`` (dropped if the queue is full).

        ``now`` (the sender's time) lets a FIFO medium that is advanced lazily first start
        the frames whose turn has come, so only frames still waiting count against the queue.
        """
        if len(self._waiting) + len(self._contending) >= self.QUEUE_LIMIT:
            if now is not None and not self.arbitrate:
                self._start_until(now)
            if len(self._waiting) + len(self._contending) >= self.QUEUE_LIMIT:
                self.overflows += 1
                return
        self._order += 1
        order = self._order
        waiting = self._waiting
        if self.arbitrate:
            heapq.heappush(waiting, (ready, order, record, direction))
        else:  # FIFO: the list kept sorted (an entry ahead of one waiting goes in at its place)
            in_order = ready >= self._max_ready or not waiting
            if self.ties_by_id:
                order += record.can_id << _ID_SHIFT
                in_order = (ready, order) >= self._last_key
                if in_order:
                    self._last_key = (ready, order)
            if in_order:
                waiting.append((ready, order, record, direction))
            else:
                insort(waiting, (ready, order, record, direction))
        if ready > self._max_ready:
            self._max_ready = ready
        start = ready if ready > self._free_at else self._free_at
        if not self.arbitrate:  # FIFO: the next event is this frame's delivery at the earliest
            start += self._times[len(record.data)]
        if start < self.next_event:
            self.next_event = start

    def submit_many(self, records: list[Record], ready: float, direction: Direction,
                    now: float | None = None) -> None:
        """``submit`` of each of ``records`` in turn, all ready at ``ready`` (one call for
        the frames a cycle puts on the link at once: the boards' feedback, the host's
        commands)."""
        waiting = self._waiting
        if len(waiting) + len(self._contending) + len(records) > self.QUEUE_LIMIT:
            if now is not None and not self.arbitrate and ready > now:
                # what ``submit`` does once the queue is full, done first: the frames whose
                # start has passed (none of the new ones: they are not ready by now)
                self._start_until(now)
            if len(waiting) + len(self._contending) + len(records) > self.QUEUE_LIMIT:
                for record in records:  # some would find the queue full: one by one
                    self.submit(record, ready, direction, now)
                return
        times = self._times
        order = self._order
        start = ready if ready > self._free_at else self._free_at
        if self.ties_by_id:
            keys = [order + i + (r.can_id << _ID_SHIFT) for i, r in enumerate(records, 1)]
            in_order = not records or ((ready, keys[0]) > self._last_key
                                       and all(a < b for a, b in pairwise(keys)))
            # in order, the last key is the largest
            last = (ready, keys[-1] if records and in_order else max(keys, default=0))
            if last > self._last_key:
                self._last_key = last
        else:
            keys = list(range(order + 1, order + 1 + len(records)))
            in_order = not waiting or ready >= self._max_ready
        if in_order:
            # no frame waiting sorts later: pushed in turn, each new entry would stay where
            # it lands (no smaller than its parent), so the heap (FIFO: the sorted list) is the
            # list extended
            waiting += zip(repeat(ready), keys, records, repeat(direction))
            self._max_ready = ready
        elif self.arbitrate:
            push = heapq.heappush
            for key, record in zip(keys, records, strict=True):
                push(waiting, (ready, key, record, direction))
        else:
            waiting += zip(repeat(ready), keys, records, repeat(direction))
            waiting.sort()  # (ready, order) is unique: records are never compared
        self._order = order + len(records)
        if not records:
            first = _NEVER
        elif self.arbitrate:
            first = start
        else:  # FIFO: the earliest delivery of the new frames (the shortest one's, started now)
            first = start + times[min(map(len, map(_DATA, records)))]
        if first < self.next_event:
            self.next_event = first

    def backlog(self) -> int:
        """Frames waiting or on the wire."""
        return len(self._waiting) + len(self._contending) + len(self._in_flight)

    def _start_until(self, t: float) -> None:
        """Put on the wire, in turn, every frame whose transmission starts by ``t``."""
        if not self.arbitrate:
            self._start_fifo_until(t)
            return
        waiting, contending, flight = self._waiting, self._contending, self._in_flight
        pop, push = heapq.heappop, heapq.heappush
        times = self._times
        free_at = self._free_at
        busy_s, frames = self.busy_s, self.frames  # counted in locals, stored once
        while True:
            if contending:
                start = free_at
            elif waiting:
                start = waiting[0][0]
                if start < free_at:
                    start = free_at
            else:
                break
            if start > t:
                break
            # every frame ready by now contends; the lowest id wins
            while waiting and waiting[0][0] <= start:
                ready, order, record, direction = pop(waiting)
                push(contending, (record.can_id, order, ready, record, direction))
            _, _, _, record, direction = pop(contending)
            duration = times[len(record.data)]
            free_at = start + duration
            busy_s += duration
            frames += 1
            flight.append((free_at, record, direction))
        self._free_at = free_at
        self.busy_s, self.frames = busy_s, frames

    def _start_fifo_until(self, t: float) -> None:
        """``_start_until`` of a FIFO medium: the sorted waiting list walked in order (no
        heap pops), what was started cut off at once."""
        waiting = self._waiting
        times, flight = self._times, self._in_flight
        free_at, busy_s = self._free_at, self.busy_s
        started = 0
        for ready, _, record, direction in waiting:
            start = ready if ready > free_at else free_at
            if start > t:
                break
            duration = times[len(record.data)]
            free_at = start + duration
            busy_s += duration
            flight.append((free_at, record, direction))
            started += 1
        del waiting[:started]
        self._free_at, self.busy_s = free_at, busy_s
        self.frames += started

    def advance(self, t: float) -> list[tuple[float, Record, Direction]]:
        """Frames whose transmission ended by ``t``, in delivery order."""
        if self.next_event > t:
            return []
        # hot path (called once per frame event): locals, and the frame time cached by length
        self._start_until(t)
        waiting, contending, flight = self._waiting, self._contending, self._in_flight
        times = self._times
        free_at = self._free_at
        if flight and flight[-1][0] <= t:  # all of them (they end in order): at once
            done = list(flight)
            flight.clear()
        elif flight and flight[0][0] <= t:
            done = [flight.popleft()]
            while flight and flight[0][0] <= t:
                done.append(flight.popleft())
        else:
            done = []
        # next event: the next start (FIFO: that frame's delivery) or the next delivery
        if contending:
            start = free_at
        elif waiting:
            head = waiting[0]
            start = head[0]
            if start < free_at:
                start = free_at
            if not self.arbitrate:
                start += times[len(head[2].data)]
        else:
            start = _NEVER
        end = flight[0][0] if flight else _NEVER
        self.next_event = end if end < start else start
        return done

    def deliveries(self, t: float) -> list[tuple[float, Record]]:
        """``advance(t)`` as ``(delivery time, record)`` pairs (what reaches the host)."""
        return [(when, record) for when, record, _ in self.advance(t)]

    def next_delivery(self) -> float | None:
        """Earliest time something happens on this medium (a delivery or an arbitration)."""
        return None if self.next_event == _NEVER else self.next_event


@lru_cache(maxsize=1)
def _compiled() -> ModuleType | None:
    """The compiled FIFO medium's extension (built on first use), or None (see top)."""
    path = plant_native.built("bus", SOURCE, plant_native.EXT_CFLAGS)
    return None if path is None else plant_native.extension_module("_fo_bus", path)


def fifo_medium(timing: Timing, *, ties_by_id: bool = False) -> Wire:
    """``Medium(timing, arbitrate=False, ties_by_id=ties_by_id)``, compiled where it can be."""
    extension = _compiled()
    if extension is None:
        return Medium(timing, arbitrate=False, ties_by_id=ties_by_id)
    times = _FrameTimes(timing)
    wire: Wire = extension.Fifo(timing, ties_by_id, tuple(times[n] for n in range(_TABLE)),
                                times, Medium.QUEUE_LIMIT, Record)
    return wire


def _end_time(item: tuple[float, Record, Direction]) -> float:
    return item[0]


class Bus:
    """The link between host and module: one CAN medium, or two serial directions."""

    def __init__(self, timing: Timing) -> None:
        self.timing = timing
        self._to_module: Wire
        self._to_host: Wire
        if timing.kind is LinkKind.SERIAL:
            self._to_module = fifo_medium(timing)
            self._to_host = fifo_medium(timing, ties_by_id=True)
        else:
            self._to_module = self._to_host = Medium(timing, arbitrate=True)
        self._media = {Direction.TO_MODULE: self._to_module, Direction.TO_HOST: self._to_host}
        self._unique = list({id(m): m for m in self._media.values()}.values())
        #: the distinct media (one on CAN; to module, then to host on serial): the module's
        #: event loop reads their ``next_event`` directly.
        self.media: tuple[Wire, ...] = tuple(self._unique)

    def medium(self, direction: Direction) -> Wire:
        """The medium that carries frames travelling ``direction``."""
        return self._to_host if direction is Direction.TO_HOST else self._to_module

    def submit(self, record: Record, ready: float, direction: Direction) -> None:
        """Queue a frame travelling ``direction``."""
        # an ``is`` test instead of self._media[direction]: Enum.__hash__ is Python code and
        # this runs once per frame
        medium = self._to_host if direction is Direction.TO_HOST else self._to_module
        medium.submit(record, ready, direction)

    def advance(self, t: float) -> Delivered:
        """Every frame delivered by ``t``, in time order."""
        media = self.media
        first = media[0]
        done = first.advance(t) if first.next_event <= t else []
        if len(media) > 1 and media[1].next_event <= t:
            more = media[1].advance(t)
            if more:
                if done:  # each list is in time order already: a stable merge
                    done += more
                    done.sort(key=_end_time)
                else:
                    done = more
        return done

    def next_event(self) -> float:
        """Earliest pending event time on any medium (inf if none)."""
        media = self.media
        if len(media) == 1:
            return media[0].next_event
        a, b = media[0].next_event, media[1].next_event
        return a if a < b else b

    def next_delivery(self) -> float | None:
        """Earliest pending event time on any medium (None if none)."""
        t = self.next_event()
        return None if t == _NEVER else t

    def load(self, elapsed_s: float) -> dict[str, float]:
        """Busy share of each medium over ``elapsed_s`` seconds."""
        if elapsed_s <= 0:
            return {}
        if self.timing.kind is LinkKind.SERIAL:
            return {
                "to_module": self._media[Direction.TO_MODULE].busy_s / elapsed_s,
                "to_host": self._media[Direction.TO_HOST].busy_s / elapsed_s,
            }
        return {"can": self._media[Direction.TO_HOST].busy_s / elapsed_s}

    def backlog(self) -> int:
        """Frames queued or in flight."""
        return sum(m.backlog() for m in self._unique)

    def overflows(self) -> int:
        """Frames dropped because a sender's queue was full."""
        return sum(m.overflows for m in self._unique)
