"""The bus model: batch submission against one frame at a time, the serial FIFO against a
plain model."""

from __future__ import annotations

import random

import pytest

from hil_mock import bus
from hil_mock.bus import Direction, LinkKind, Medium, Timing, Wire, fifo_medium
from protocol.ids import Record

compiled = pytest.mark.skipif(bus._compiled() is None, reason="the compiled FIFO is not built")
IMPLEMENTATIONS = [pytest.param(False, id="python"), pytest.param(True, id="compiled",
                                                                   marks=compiled)]


def medium(timing: Timing, *, arbitrate: bool, ties_by_id: bool, c: bool) -> Wire:
    """A Python medium, or a FIFO compiled where ``c``."""
    if c and not arbitrate:
        return fifo_medium(timing, ties_by_id=ties_by_id)
    return Medium(timing, arbitrate=arbitrate, ties_by_id=ties_by_id)


@pytest.mark.parametrize("c", IMPLEMENTATIONS)
@pytest.mark.parametrize("kind, ties_by_id", [(LinkKind.SERIAL, False), (LinkKind.SERIAL, True),
                                              (LinkKind.FD, False)])
def test_submit_many_is_submit_in_turn(kind: LinkKind, ties_by_id: bool, c: bool) -> None:
    """Batches of frames (some ready at once, some later, some earlier than frames already
    waiting, some overflowing a full queue) give the same next event, deliveries, times,
    drops and busy time as submitting them one by one."""
    rng = random.Random(5)
    timing = Timing(kind)
    arbitrate = kind is not LinkKind.SERIAL
    one, many = (medium(timing, arbitrate=arbitrate, ties_by_id=ties_by_id, c=c)
                 for _ in range(2))
    got_one: list[tuple[float, Record, Direction]] = []
    got_many: list[tuple[float, Record, Direction]] = []
    now = 0.0
    for _ in range(400):
        now += rng.choice([0.0, 20e-6, 100e-6, 1e-3])
        records = [Record(rng.randrange(1, 0x7FF), bytes(rng.randrange(0, 30)))
                   for _ in range(rng.randrange(0, 12))]
        if rng.random() < 0.5:  # a tick's feedback: ids in order (a batch kept whole)
            records.sort(key=lambda r: r.can_id)
        ready = now + rng.choice([0.0, 40e-6, 100e-6])
        for record in records:
            one.submit(record, ready, Direction.TO_HOST, now)
        many.submit_many(records, ready, Direction.TO_HOST, now)
        assert many.next_event == one.next_event  # the module's event loop reads it
        if rng.random() < 0.3:  # drained now and then only: the queue fills up
            got_one += one.advance(now)
            got_many += many.advance(now)
    got_one += one.advance(now + 1.0)
    got_many += many.advance(now + 1.0)
    assert many.overflows == one.overflows > 0
    assert got_many == got_one and len(got_one) > 500
    assert (many.busy_s, many.frames, many.backlog()) == (one.busy_s, one.frames, one.backlog())


@pytest.mark.parametrize("c", IMPLEMENTATIONS)
@pytest.mark.parametrize("ties_by_id", [False, True])
def test_serial_medium_is_a_fifo_by_ready_time(ties_by_id: bool, c: bool) -> None:
    """A serial direction delivers every frame in order of ready time (ties: submission
    order, or the id first with ``ties_by_id``: the host-bound side, where a SYNC's
    feedback leaves before the heartbeats due with it), each started when it is ready and
    the one before has left, whatever order they were submitted in and however the
    advances cut the stream: against a plain model."""
    rng = random.Random(11)
    timing = Timing(LinkKind.SERIAL)
    wire = medium(timing, arbitrate=False, ties_by_id=ties_by_id, c=c)
    submitted: list[tuple[float, int, Record]] = []
    got: list[tuple[float, Record, Direction]] = []
    now = 0.0
    for k in range(3000):
        now += rng.choice([0.0, 5e-6, 30e-6, 200e-6])
        if wire.backlog() < 40:
            record = Record(rng.randrange(1, 0x7FF), bytes(rng.randrange(0, 40)))
            # often out of order; with ties_by_id never ready by now: a frame already on the
            # wire is not overtaken by a later one of a lower id ready at the same instant
            soon = 1e-6 if ties_by_id else 0.0
            ready = now + rng.choice([soon, soon, 10e-6, 50e-6, 300e-6])
            submitted.append((ready, k, record))
            wire.submit(record, ready, Direction.TO_HOST, now)
        if rng.random() < 0.4:
            got += wire.advance(now)
    got += wire.advance(now + 1.0)
    expected: list[tuple[float, Record, Direction]] = []
    free_at = 0.0
    def key(s: tuple[float, int, Record]) -> tuple[float, int, int]:
        return (s[0], s[2].can_id if ties_by_id else 0, s[1])

    for ready, _, record in sorted(submitted, key=key):
        free_at = max(ready, free_at) + timing.frame_time(record)
        expected.append((free_at, record, Direction.TO_HOST))
    assert wire.overflows == 0 and len(got) > 2000
    assert got == expected


class _Subrecord(Record):
    """A record of another type (the compiled medium reads its fields as attributes)."""


@compiled
@pytest.mark.parametrize("ties_by_id", [False, True])
def test_the_compiled_fifo_is_the_python_one(ties_by_id: bool) -> None:
    """The compiled FIFO against the Python one, call for call, on a random stream of single
    and batched submissions (in and out of order, ids sorted or not, empty batches, lengths
    past its table, a record subclass, a full queue with and without the sender's now)
    cut by advances and deliveries: the same frames, times, next event, busy time, counts
    and backlog after every call."""
    rng = random.Random(23 + ties_by_id)
    timing = Timing(LinkKind.SERIAL)
    python = Medium(timing, arbitrate=False, ties_by_id=ties_by_id)
    c = fifo_medium(timing, ties_by_id=ties_by_id)
    assert type(c) is not Medium

    def state(m: Wire) -> tuple[float, float, int, int, int, float | None]:
        return m.next_event, m.busy_s, m.frames, m.overflows, m.backlog(), m.next_delivery()

    def record() -> Record:
        kind = Record if rng.random() < 0.9 else _Subrecord
        size = rng.choice([0, 4, 8, 30, 64]) if rng.random() < 0.95 else rng.randrange(250, 400)
        return kind(rng.randrange(0, 0x800), bytes(size))

    now = 0.0
    delivered = 0
    for _ in range(6000):
        now += rng.choice([0.0, 0.0, 5e-6, 40e-6, 300e-6, 2e-3])
        ready = now + rng.choice([-30e-6, 0.0, 0.0, 1e-6, 40e-6, 200e-6])
        sender_now = now if rng.random() < 0.8 else None
        op = rng.random()
        if op < 0.35:
            r = record()
            python.submit(r, ready, Direction.TO_HOST, sender_now)
            c.submit(r, ready, Direction.TO_HOST, sender_now)
        elif op < 0.7:
            records = [record() for _ in range(rng.choice([0, 1, 6, 6, 7, 13, 40]))]
            if rng.random() < 0.5:
                records.sort(key=lambda r: r.can_id)
            python.submit_many(records, ready, Direction.TO_HOST, sender_now)
            c.submit_many(records, ready, Direction.TO_HOST, sender_now)
        elif op < 0.85:
            got = python.advance(now)
            assert c.advance(now) == got
            delivered += len(got)
        else:
            pairs = python.deliveries(now)
            assert c.deliveries(now) == pairs
            delivered += len(pairs)
        assert state(c) == state(python)
    assert c.deliveries(now + 10.0) == python.deliveries(now + 10.0)
    assert state(c) == state(python)
    assert python.overflows > 0 and delivered > 5000
