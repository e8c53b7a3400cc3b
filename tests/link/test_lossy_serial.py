"""10,000 cycles over a serial link that corrupts 1 % and drops 1 % of the frames (lockstep)."""

from __future__ import annotations

from typing import Any

from hil_mock.bus import Direction
from hil_mock.module import ModuleConfig
from protocol import framing
from protocol.ids import Record
from protocol.schema import BoardState, FaultBit
from tests.link.conftest import adapter, emu_session, hold, module

CYCLES = 10_000
ERROR_KEYS = ("crc_errors", "cobs_errors", "truncated", "oversize", "bad_version", "bad_length")


async def test_ten_thousand_lossy_cycles() -> None:
    m = module(ModuleConfig(physics_dt=0.002))
    s = await emu_session("emu://?faults=corrupt=0.01@0.2,drop=0.01@0.2,seed=11", module=m,
                          boards=range(1, 7))
    link = adapter(s)
    hook = link.byte_filter
    assert hook is not None
    sent_up: list[Record] = []
    clean = framing.Deframer()

    def spy(data: bytes, direction: Any) -> bytes:
        if direction is Direction.TO_HOST:
            sent_up.extend(clean.feed(data))
        return hook(data, direction)

    link.byte_filter = spy
    received: list[Record] = []
    put = link.inbox.put

    def spy_put(t: float, record: Record) -> None:
        received.append(record)
        put(t, record)

    link.inbox.put = spy_put  # type: ignore[method-assign]
    await s.start()
    await s.cycle()
    missing = inferred = 0
    for _ in range(CYCLES):
        result = await s.cycle(hold(s))
        missing += len(result.missing)
        inferred += result.sync_inferred
        assert set(result.feedback) | result.missing == {1, 2, 3, 4, 5, 6}
    stats = s.stats.as_dict()
    injector = link.injector
    assert injector is not None
    corrupt_up = sum(1 for r in injector.log if r.kind == "corrupt" and r.detail.get("up") == 1)
    corrupt_down = sum(1 for r in injector.log if r.kind == "corrupt" and r.detail.get("up") == 0)
    drops_up = sum(1 for r in injector.log if r.kind == "drop" and r.detail.get("up") == 1)
    # about 1 % of ~13 frames per cycle each way
    assert 600 < corrupt_up < 1100 and 300 < corrupt_down < 700 and 600 < drops_up < 1100
    framing_stats = stats["framing"]
    errors = sum(framing_stats[k] for k in ERROR_KEYS)
    # every corrupted frame was counted (a flipped delimiter merges two frames into one error)
    assert errors >= corrupt_up - 10 and framing_stats["seq_gaps"] >= corrupt_up
    # ... and none was decoded as valid: what the host got is exactly a subsequence of what
    # the module sent, and every record decoded
    it = iter(sent_up)
    assert all(any(r == x for x in it) for r in received)
    assert len(received) == len(sent_up) - framing_stats["seq_gaps"]
    assert stats["decode_errors"] == 0
    module_side = link.module_framing
    assert sum(module_side[k] for k in ERROR_KEYS) >= corrupt_down - 10
    # the cycles said what was missing: about one board-cycle per lost feedback frame
    assert missing == stats["missing_feedback"] > 0
    assert 0.5 * (corrupt_up + drops_up) * 6 / 13 < missing < 2 * (corrupt_up + drops_up)
    assert inferred > 0  # lost SYNC copies were inferred from the feedback
    # and the module kept running: nobody tripped the watchdog
    assert all(v.state is BoardState.OPERATIONAL for v in s.boards.values())
    assert not any(FaultBit.WATCHDOG in v.faults for v in s.boards.values())
    await s.close()
