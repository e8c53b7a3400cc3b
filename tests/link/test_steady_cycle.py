"""The steady cycle in one C call (``ModuleSession.steady``: ``cframing.SteadyReceiver``
and ``ModuleCore.steady_cycle``) against the general path, the reference: the same recorded
module bytes replayed over a real pty both ways give the same results, arrays, counters,
events and board views, with garbage, a lost frame, a fault, a reboot, a split read, two
periods in one read and a repeated period in the middle (the steady path hands over to
the general one at each, or takes the read and queues what came behind the feedback:
the fault heartbeat, the BootUp, the second period; and takes over again). The host
answers every cycle with a ``CommandBlock`` (some axes OFF, now and then a value no
record holds): framed and written
by one C call (``CommandFramer.send``) or encoded as records and framed in Python, the
same bytes on the wire, byte for byte, and the same counters."""

from __future__ import annotations

import asyncio
import math
import os
import random
from typing import Any

import numpy as np
import pytest

from bench import _pump
from fo_firmware_host.errors import LinkTimeout
from fo_firmware_host.link import cframing, open_link
from fo_firmware_host.module.arrays import FeedbackArrays
from fo_firmware_host.session import CommandBlock, ModuleSession
from hil_mock.server import open_pty
from protocol import codec, framing
from protocol.errors import LocalProtocolError
from protocol.schema import BoardState, BootUp, FaultBit, Heartbeat

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="no pseudo-terminals")

CYCLES = 260
BOARDS, AXES = _pump.BOARDS, _pump.AXES


_RECORDED: list[tuple[bytes, tuple[bytes, ...]]] = []


async def _record() -> None:
    if not _RECORDED:
        prefix, periods = _pump._bytes(await _pump._record(CYCLES, 5))
        _RECORDED.append((prefix, tuple(periods)))


def _recording() -> tuple[bytes, tuple[bytes, ...]]:
    return _RECORDED[0]


def _frames(data: bytes) -> list[bytes]:
    """The delimited frames of ``data`` (each with its delimiter)."""
    return [chunk + b"\0" for chunk in data.split(b"\0")[:-1]]


def _boot_frame(prefix: bytes, node: int) -> bytes:
    """Board ``node``'s BootUp as the prefix carried it, framed again (sequence 0)."""
    records = framing.Deframer(joined=True).feed(prefix)
    boot = next(r for r in records if r.can_id == (BootUp.FUNCTION << 7 | node))
    return framing.encode_frames([boot], 0)[0]


def _stream() -> list[bytes | None]:
    """One write per cycle (None: nothing written, the inbox holds that cycle already)."""
    prefix, recorded = _recording()
    periods: list[bytes | None] = list(recorded)
    fault = codec.encode(Heartbeat(node=2, state=BoardState.FAULT,
                                   fault_word=1 << FaultBit.WATCHDOG, uptime_ms=0,
                                   cmd_seq=0))
    garbage = b"\x03\x55\x66\x00"  # a frame whose CRC fails
    edits = {
        40: lambda p: garbage + p,
        70: lambda p: b"".join(f for i, f in enumerate(_frames(p)) if i != 3),  # board 3 lost
        100: lambda p: p + framing.encode_frames([fault], 7)[0],
        130: lambda p: p + _boot_frame(prefix, 3),
    }
    for k, edit in edits.items():
        data = periods[k]
        assert data is not None
        periods[k] = edit(data)
    a, b = recorded[160], recorded[161]  # a read ends inside a frame
    periods[160], periods[161] = a[:-7], a[-7:] + b
    periods[190], periods[191] = recorded[190] + recorded[191], None  # two periods, one read
    periods[220] = recorded[219]  # a period again: its SYNC and frames repeated
    return periods


def _cycle_summary(result: Any, arrays: FeedbackArrays) -> tuple[Any, ...]:
    return (result.sync, result.index, sorted(result.missing), sorted(result.late),
            sorted(result.offline), sorted(result.rebooted),
            {n: sorted(b.name for b in bits) for n, bits in result.faults.items()},
            result.sync_inferred, result.skipped, type(result.feedback).__name__,
            {n: (f.words, f.motor_counts, f.currents) for n, f in result.feedback.items()},
            arrays.words.tolist(), arrays.valid.tolist(), arrays.motor.tolist(),
            arrays.motor_rate.tolist(), arrays.counts().tolist(),
            [None if c != c else c for c in arrays.currents_of(result).tolist()])  # NaN: None


def _blocks(n: int) -> list[CommandBlock]:
    """One block of commands per cycle: currents within +-2 A, some axes OFF now and then,
    and a value no record holds (over the 16-bit range, NaN) in a few."""
    rng = random.Random(3)
    nodes = tuple(range(1, BOARDS + 1))
    out = []
    for k in range(n):
        sp = np.array([rng.uniform(-2.0, 2.0) for _ in range(BOARDS * AXES)])
        off = None if rng.random() < 0.7 else np.array([rng.random() < 0.3 for _ in sp])
        if k % 37 == 5:
            sp[rng.randrange(sp.size)] = rng.choice((40.0, math.nan))
        out.append(CommandBlock(nodes, sp, off))
    return out


def _read_all(fd: int, into: bytearray) -> None:
    try:
        while chunk := os.read(fd, 65536):
            into += chunk
    except BlockingIOError:
        pass


async def _replay(steady: bool) -> dict[str, Any]:
    prefix, _ = _recording()
    master, slave, path = open_pty()
    try:
        link = await open_link(f"serial://{path}?baud=2000000")
        # waits long beside any pty delay on a loaded machine, silence longer than all
        # of them: the two runs' results must not depend on when bytes arrive
        session = ModuleSession(link, boards=range(1, BOARDS + 1), sync_hz=1000.0,
                                host_sync=False, sync_timeout=0.25, feedback_timeout=0.25,
                                silence_timeout=30.0)
        session.steady = steady
        if not steady:  # the record path, framed in Python
            link._framer = None  # type: ignore[attr-defined]
        os.set_blocking(master, False)
        wire = bytearray()
        try:
            os.write(master, prefix)
            await session.connect(5.0)
            await asyncio.sleep(0.1)
            while len(link.inbox) or session.core.has_sync():
                await session.next_feedback()
            arrays = FeedbackArrays(session.nodes(), AXES, BOARDS * AXES, 0.001)
            cycles: list[Any] = []
            _read_all(master, wire)
            wire.clear()  # what connect sent
            stream = _stream()
            for data, block in zip(stream, _blocks(len(stream)), strict=True):
                if data is not None:
                    assert os.write(master, data) == len(data)
                try:
                    result = await session.next_feedback()
                except LinkTimeout:
                    cycles.append("timeout")
                    continue
                arrays.take(result)
                cycles.append(_cycle_summary(result, arrays))
                try:
                    await session.send_commands(block)
                except LocalProtocolError as exc:
                    cycles.append(f"refused: {exc}")
                _read_all(master, wire)
            stats = session.stats.as_dict()
            for name in ("sync_to_feedback", "feedback_to_command"):
                stats[name] = stats[name]["count"]
            core = session.core
            return {
                "cycles": cycles, "stats": stats, "framing": session.stats.framing(),
                "last_seq": link._deframer.last_seq,  # type: ignore[attr-defined]
                "events": [(e.node, e.kind, e.text) for e in session.events],
                "boards": {n: (v.state, v.fault_word, v.online, v.reboots, v.axes_wrong,
                               v.uptime_ms) for n, v in session.boards.items()},
                "consumed": core._consumed, "last": core._last and core._last[:2],
                "steady_cycles": session.steady_cycles, "folded": arrays.folded,
                "wire": bytes(wire), "seqs": dict(core.wire_seqs() or {}),
                "frames_tx": link.stats.frames_tx, "bytes_tx": link.stats.bytes_tx,
            }
        finally:
            await session.close()
    finally:
        os.close(master)
        os.close(slave)


async def test_the_steady_cycle_matches_the_general_path_through_every_break() -> None:
    await _record()
    general = await _replay(steady=False)
    fast = await _replay(steady=True)
    assert general["steady_cycles"] == 0
    if cframing.load() is not None:  # FO_NO_JIT=1, no gcc: both are the general path
        # most cycles (not those with something else in their read, or a read the pty
        # delivered in parts)
        assert fast["steady_cycles"] > CYCLES // 2
    assert "timeout" in general["cycles"]  # the repeated period's SYNC is not a new one
    for k, (a, b) in enumerate(zip(general["cycles"], fast["cycles"], strict=True)):
        assert a == b, f"cycle {k}"
    for key in ("stats", "framing", "last_seq", "events", "boards", "consumed", "last",
                "folded", "seqs", "frames_tx", "bytes_tx"):
        assert general[key] == fast[key], key
    assert general["wire"] == fast["wire"]  # the host's bytes, framed in C or in Python
    assert len(general["wire"]) == general["bytes_tx"]
    assert sum(isinstance(c, str) and c.startswith("refused") for c in general["cycles"]) >= 3
    framing_stats = general["framing"]
    assert framing_stats["truncated"] == 1 and framing_stats["seq_gaps"] > 0
    assert general["stats"]["missing_feedback"] >= 1 and general["stats"]["late_feedback"] >= 1
    assert any(kind == "rebooted" for _, kind, _ in general["events"])
    assert any(kind == "fault" for _, kind, _ in general["events"])
