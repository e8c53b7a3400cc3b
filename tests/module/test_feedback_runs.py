"""The module core fed whole reads two ways, record by record (``Deframer.feed``) and
with runs of Feedback frames kept whole (``Deframer.feed_runs``): the same results,
arrays, counters and events, cycle by cycle, in the steady state and off it."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import pytest

from fo_firmware_host.link import LinkStats, cframing
from fo_firmware_host.module.arrays import FeedbackArrays
from fo_firmware_host.module.core import ModuleCore
from fo_firmware_host.module.values import FeedbackBlock
from protocol import as5040, codec, framing
from protocol.framing import Deframer, FrameRun
from protocol.ids import Record
from protocol.schema import BoardState, BootUp, Feedback, Heartbeat, Message, Sync

NODES = (1, 2, 3, 4, 5, 6)
AXES = 4


def rec(message: Message) -> Record:
    return codec.encode(message)


def feedback(node: int, sync: int, k: int) -> Record:
    return rec(Feedback(
        node=node, sync=sync & 0xFF,
        words=tuple(int(as5040.encode((37 * k + 101 * node + a) % 1024)) for a in range(AXES)),
        motor_counts=tuple(((k * 997 + node * 31 + a) % 65536) - 32768 for a in range(AXES)),
        currents=tuple(0.001 * ((k * 13 + node + 7 * a) % 4001 - 2000) for a in range(AXES))))


def start() -> list[Record]:
    out = []
    for n in NODES:
        out.append(rec(BootUp(node=n, fingerprint=codec.FINGERPRINT, serial_number=100 + n,
                              firmware_version=0x10, axis_count=AXES)))
        out.append(rec(Heartbeat(node=n, state=BoardState.OPERATIONAL, fault_word=0,
                                 uptime_ms=10, cmd_seq=0)))
    return out


def period(k: int, rng: random.Random) -> tuple[list[Record], str]:
    """The records of SYNC period ``k`` and what is odd about it (``""``: steady state)."""
    sync = rec(Sync(node=0, counter=k & 0xFF))
    fbs = [feedback(n, k, k) for n in NODES]
    odd = ["", "", "", "", "", "missing", "order", "twice", "late", "heartbeat", "short",
           "reboot", "split", "node0"][k % 14] if k > 3 else ""
    if odd == "missing":
        del fbs[rng.randrange(len(fbs))]
    elif odd == "order":
        fbs[0], fbs[1] = fbs[1], fbs[0]
    elif odd == "twice":
        fbs.append(feedback(3, k, k + 1))
    elif odd == "late":
        fbs[2] = feedback(3, k - 1, k)
    elif odd == "heartbeat":
        fbs.insert(3, rec(Heartbeat(node=4, state=BoardState.OPERATIONAL, fault_word=0,
                                    uptime_ms=10 + k, cmd_seq=0)))
    elif odd == "short":  # a record too short for its axis count: a decode error
        fbs[4] = Record(fbs[4].can_id, fbs[4].data[:-2])
    elif odd == "reboot":
        fbs.insert(0, rec(BootUp(node=2, fingerprint=codec.FINGERPRINT, serial_number=102,
                                 firmware_version=0x10, axis_count=AXES)))
    elif odd == "node0":
        fbs[5] = Record(Feedback.FUNCTION << 7, fbs[5].data)
    return [sync, *fbs], odd


def wire(records: list[Record], seq: int) -> tuple[bytes, int]:
    return framing.encode_frames(records, seq)


def run_core(reads: list[tuple[float, bytes]], runs: bool, *, native: bool = True
             ) -> dict[str, Any]:
    stats = LinkStats()
    core = ModuleCore(stats, expected=NODES, axes_per_board=AXES, sync_period=0.001)
    events: list[Any] = []
    core.on_event = events.append
    deframer = Deframer()
    arrays = FeedbackArrays(list(NODES), AXES, len(NODES) * AXES, 0.001, currents=True,
                            native=native)
    results, blocks, snapshots = [], 0, []
    cycle, waited = None, False
    for t, data in reads:
        items = deframer.feed_runs(data) if runs else deframer.feed(data)
        for item in items:
            core.receive(t, item)
        while True:  # as the session: collect until done, here for one more read at most
            if cycle is None:
                if not core.has_sync():
                    break
                cycle, waited = core.open_cycle(), False
            if not core.cycle_done(cycle) and not waited:
                waited = True
                break
            result = core.close_cycle(cycle, t)
            cycle = None
            blocks += type(result.feedback) is FeedbackBlock
            arrays.take(result)
            results.append((result.sync, result.index, dict(result.feedback),
                            result.missing, result.late, result.rebooted, result.skipped,
                            result.latency_s, result.sync_to_feedback_s))
            snapshots.append(([(v.last_heard, v.online, v.state) for v in core.boards.values()],
                              arrays.words.copy(), arrays.motor.copy(),
                              arrays.motor_rate.copy(), arrays.current.copy(),
                              arrays.valid.copy(), list(arrays.stale),
                              arrays.currents_of(result), arrays.counts()))
    return {"results": results, "snapshots": snapshots, "blocks": blocks,
            "folded": arrays.folded,
            "stats": stats.as_dict(), "framing": deframer.stats,
            "events": [(e.t, e.node, e.kind, e.text) for e in events]}


def recording(cycles: int, corrupt_every: int = 0) -> list[tuple[float, bytes]]:
    rng = random.Random(5)
    seq = 0
    first, seq = wire(start(), seq)
    reads = [(0.0, first)]
    for k in range(cycles):
        records, odd = period(k, rng)
        data, seq = wire(records, seq)
        if corrupt_every and k % corrupt_every == 3:  # one bit of one frame flipped
            cut = rng.randrange(len(data) - 1)
            data = data[:cut] + bytes([data[cut] ^ 0x10 or 1]) + data[cut + 1:]
        t = 0.01 + k * 0.001
        if odd == "split":  # the period's bytes in two reads, cut inside a frame
            half = len(data) // 2
            reads += [(t, data[:half]), (t + 0.0002, data[half:])]
        else:
            reads.append((t, data))
    return reads


@pytest.mark.parametrize("native", [True, False], ids=["c-fold", "numpy"])
@pytest.mark.parametrize("corrupt_every", [0, 7])
def test_runs_give_what_records_give(corrupt_every: int, native: bool) -> None:
    reads = recording(300, corrupt_every)
    slow, fast = run_core(reads, runs=False), run_core(reads, runs=True, native=native)
    assert slow["blocks"] == slow["folded"] == 0
    assert fast["blocks"] > 150  # the steady state took the run path
    if native and cframing.load() is not None:  # and the C fold, off it the numpy path
        assert 30 < fast["folded"] < fast["blocks"]
    else:
        assert fast["folded"] == 0
    assert len(fast["results"]) == len(slow["results"]) > 250
    for a, b in zip(fast["results"], slow["results"], strict=True):
        assert a == b
    for a, b in zip(fast["snapshots"], slow["snapshots"], strict=True):
        assert a[0] == b[0]  # the boards' views
        for x, y in zip(a[1:], b[1:], strict=True):
            np.testing.assert_array_equal(x, y)  # bit for bit
    assert fast["stats"] == slow["stats"]
    assert fast["framing"] == slow["framing"]
    assert fast["events"] == slow["events"]
    if corrupt_every:
        assert slow["framing"]["crc_errors"] + slow["framing"]["cobs_errors"] > 10
    assert slow["stats"]["decode_errors"] > 0  # the node-0 and short records


def test_a_run_is_its_records() -> None:
    records = [feedback(n, 9, 9) for n in NODES]
    data, _ = wire([rec(Sync(node=0, counter=9)), *records, rec(Sync(node=0, counter=10))], 250)
    out = Deframer().feed_runs(data)
    assert len(out) == 3 and isinstance(out[1], FrameRun)
    assert out[1].count == 6 and out[1].records() == records
    assert [r for item in out for r in (item.records() if isinstance(item, FrameRun)
                                        else [item])] == Deframer().feed(data)
    block = np.frombuffer(out[1].frames, framing.frame_dtype(codec.payload_dtype(Feedback, 4)))
    assert block["can_id"].tolist() == [r.can_id for r in records]
    assert block["seq"].tolist() == [251, 252, 253, 254, 255, 0]
    decoded = [codec.decode(r) for r in records]
    assert block["data"]["words"].tolist() == [list(m.words) for m in decoded]  # type: ignore[attr-defined]
