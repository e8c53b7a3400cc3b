"""The link inbox: a whole read queued at once is what queueing its records one by one is."""

from __future__ import annotations

import asyncio

from hypothesis import given
from hypothesis import strategies as st

from fo_firmware_host.link.base import Inbox, LinkStats
from protocol.ids import Record


@given(st.lists(st.integers(0, 12), max_size=8), st.integers(1, 10))
def test_put_all_is_put_of_each(reads: list[int], limit: int) -> None:
    one, many = LinkStats(), LinkStats()
    by_one, by_read = Inbox(one, limit=limit), Inbox(many, limit=limit)
    serial = 0
    for t, size in enumerate(reads):
        records = [Record(0x180 | (serial + i) % 127 + 1, bytes([i])) for i in range(size)]
        serial += size
        for record in records:
            by_one.put(float(t), record)
        by_read.put_all(float(t), records)
    assert [by_read.pop() for _ in range(len(by_read))] == \
        [by_one.pop() for _ in range(len(by_one))]
    assert (many.frames_rx, many.rx_overflows) == (one.frames_rx, one.rx_overflows)


async def test_put_all_wakes_the_waiter_once_with_every_record() -> None:
    inbox = Inbox(LinkStats())
    loop = asyncio.get_running_loop()
    records = [Record(0x181, b"a"), Record(0x182, b"b")]
    loop.call_soon(inbox.put_all, 1.0, records)
    assert await inbox.get(loop.time() + 1.0) == (1.0, records[0])
    assert inbox.pop() == (1.0, records[1])
