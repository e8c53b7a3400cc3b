"""The compiled serial framing is the Python path's, byte for byte: the deframer gives
exactly ``Deframer``'s records, runs, counters and sequence state (golden frames, fuzzed,
corrupt and split streams), the command framer exactly the bytes of
``encode_frames(ModuleCore.encode_commands(...))``."""

from __future__ import annotations

import asyncio
import json
import math
import os
import random
import select
import time
import tty
from pathlib import Path

import numpy as np
import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from fo_firmware_host import native
from fo_firmware_host.link import LinkStats, cframing
from fo_firmware_host.link.serial_link import SerialAdapter
from fo_firmware_host.module.core import ModuleCore
from fo_firmware_host.module.values import BoardCommand, CommandBlock, CommandSeqs
from protocol import framing
from protocol.errors import LocalProtocolError
from protocol.framing import Deframer, FrameRun, encode_frames
from protocol.ids import Record
from protocol.link_url import SerialLink
from protocol.schema import AxisMode
from tests.wire_frames import raw_frame

GOLDEN = Path(__file__).parent.parent / "data" / "golden_frames.json"
LIB = cframing.load()
needs_lib = pytest.mark.skipif(LIB is None, reason="no compiled deframer (FO_NO_JIT or no gcc)")


def compiled(*, joined: bool = False) -> cframing.CDeframer:
    assert LIB is not None
    return cframing.CDeframer(LIB, joined=joined)


def hostile_stream(rng: random.Random, frames: int) -> bytes:
    """Valid frames (runs of like Feedback, singles) mixed with every kind of bad one."""
    parts: list[bytes] = []
    seq = rng.randrange(256)
    for _ in range(frames):
        kind = rng.random()
        if kind < 0.5:  # a run of like frames (a SYNC period's Feedback)
            n = rng.randint(1, 7)
            length = rng.choice((0, 3, 26, 64))
            func = rng.choice((1, 3, 0xF))
            recs = [Record(func << 7 | rng.randint(1, 6), rng.randbytes(length))
                    for _ in range(n)]
            wire, seq = encode_frames(recs, seq)
            parts.append(wire)
        elif kind < 0.6:
            seq = (seq + rng.choice((1, 2, 5, 0x7F, 0x80, 0x81, 200, 255))) & 0xFF  # gap, repeat
        elif kind < 0.7:  # flipped bits in a valid frame
            wire = bytearray(framing.encode_frame(Record(rng.randrange(0x800),
                                                         rng.randbytes(rng.randint(0, 64))), seq))
            for _ in range(rng.randint(1, 3)):
                wire[rng.randrange(len(wire))] ^= 1 << rng.randrange(8)
            parts.append(bytes(wire))
        elif kind < 0.75:  # truncated
            wire = framing.encode_frame(Record(0x181, rng.randbytes(26)), seq)
            parts.append(wire[:rng.randint(0, len(wire) - 1)] + b"\x00")
        elif kind < 0.8:  # oversize, with or without its delimiter
            parts.append(bytes(rng.randint(1, 255) for _ in range(rng.randint(200, 400))))
            if rng.random() < 0.5:
                parts.append(b"\x00")
        elif kind < 0.85:  # wrong version, bad length field, id over 11 bits
            data = rng.randbytes(rng.randint(0, 70))
            version = rng.choice((0x00, 0x20, 0x1F, 0xF0))
            length = rng.choice((len(data), len(data) + 1, max(0, len(data) - 1), 65, 255))
            parts.append(raw_frame(version if rng.random() < 0.5 else 0x10, seq,
                                   rng.choice((0x181, 0x800, 0xFFFF)), length, data))
        elif kind < 0.87:  # shorter than a header, CRC right
            body = rng.randbytes(rng.randint(0, 5))
            parts.append(cobs.encode(body + framing.crc16(body).to_bytes(2, "big")) + b"\x00")
        elif kind < 0.9:  # garbage
            parts.append(rng.randbytes(rng.randint(1, 40)))
        elif kind < 0.95:  # empty frames and delimiters
            parts.append(b"\x00" * rng.randint(1, 3))
        else:  # a COBS code pointing past the end
            parts.append(bytes((rng.randint(10, 255), 1, 2)) + b"\x00")
    return b"".join(parts)


def cuts(rng: random.Random, wire: bytes) -> list[bytes]:
    """``wire`` in reads of random length (one byte to a whole stream)."""
    out, k = [], 0
    while k < len(wire):
        n = rng.choice((1, 2, rng.randint(1, 40), rng.randint(1, 400), len(wire)))
        out.append(wire[k:k + n])
        k += n
    return out


def assert_same(py: Deframer, c: cframing.CDeframer) -> None:
    assert c.stats == py.stats
    assert c.last_seq == py.last_seq


@needs_lib
def test_golden_frames() -> None:
    golden = json.loads(GOLDEN.read_text())
    for wire in golden.values():
        data = bytes.fromhex(wire)
        py, c = Deframer(), compiled()
        got = c.feed(data)
        assert got == py.feed(data) and len(got) == 1
        assert_same(py, c)


@needs_lib
@pytest.mark.parametrize("seed", range(40))
def test_fuzzed_streams_give_the_same_records_and_counters(seed: int) -> None:
    rng = random.Random(seed)
    joined, runs = seed % 2 == 1, seed % 4 >= 2
    py, c = Deframer(joined=joined), compiled(joined=joined)
    wire = rng.randbytes(rng.randint(0, 30)) + hostile_stream(rng, 300)
    for k, chunk in enumerate(cuts(rng, wire)):
        if runs:
            assert c.feed_runs(chunk) == py.feed_runs(chunk), k
        else:
            assert c.feed(chunk) == py.feed(chunk), k
        assert_same(py, c)
        if rng.random() < 0.01:
            py.reset()
            c.reset()
    bad = sum(v for k, v in py.stats.items() if k not in ("frames", "bytes"))
    assert py.stats["frames"] > 100 and bad > 20  # the stream exercised both


@needs_lib
@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600), st.integers(0, 600), st.booleans())
def test_random_bytes_give_the_same(noise: bytes, cut: int, joined: bool) -> None:
    py, c = Deframer(joined=joined), compiled(joined=joined)
    for part in (noise[:cut], noise[cut:]):
        assert c.feed_runs(part) == py.feed_runs(part)
        assert_same(py, c)


@needs_lib
def test_every_single_bit_flip_gives_the_same() -> None:
    good = framing.encode_frame(Record(0x181, bytes(range(26))), 7)
    for bit in range(8 * (len(good) - 1)):
        wire = bytearray(good)
        wire[bit // 8] ^= 1 << (bit % 8)
        py, c = Deframer(), compiled()
        assert c.feed(bytes(wire) + good) == py.feed(bytes(wire) + good)
        assert_same(py, c)


@needs_lib
def test_a_steady_read_is_one_run() -> None:
    """A SYNC and six Feedbacks: a Record and one FrameRun, the run's frames decoded."""
    feedback = [Record(0x180 | n, bytes(26)) for n in range(1, 7)]
    wire, _ = encode_frames([Record(0x080, b"\x05"), *feedback], 0)
    out = compiled().feed_runs(wire)
    assert out[0] == Record(0x080, b"\x05")
    run = out[1]
    assert isinstance(run, FrameRun) and run.count == 6 and run.records() == feedback


def _steady_read(counter: int, after: list[Record], *, axes: int = 4) -> list[Record]:
    """A SYNC, the six boards' Feedback for it, then ``after``."""
    data = bytes((counter, axes)) + bytes(range(6 * axes))
    return [Record(0x080, bytes((counter,))),
            *[Record(0x180 | n, data) for n in range(1, 7)], *after]


@needs_lib
def test_the_steady_read_takes_what_follows_the_feedback_as_feed_runs_would() -> None:
    """Frames after the Feedback (heartbeats, a BootUp, the next SYNC) are taken with the
    read, grouped as ``feed_runs`` groups them; a Feedback among them, an error, a gap,
    more than the receiver holds, a read cut short: the read is left untouched."""
    beat = [Record(0x700 | n, bytes((5, 0, 0, n, 0, 0, 0, 9))) for n in range(1, 7)]
    boot = Record(0x680 | 3, bytes(range(12)))
    cases = {  # the frames after the Feedback: taken?
        (): True, (beat[1],): True, (beat[0], beat[4]): True, (beat[2], boot, beat[3]): True,
        (Record(0x080, b"\x08"),): True, tuple(beat * 2) + tuple(beat[:4]): True,
        tuple(beat * 3): False, (Record(0x182, bytes(26)),): False,
        (Record(0x185, bytes(5)),): False,
    }
    receiver = cframing.SteadyReceiver(LIB, tuple(range(1, 7)), 4)
    for k, (after, taken) in enumerate(cases.items()):
        primer, seq = encode_frames([beat[0]], k)
        wire, _ = encode_frames(_steady_read(7, list(after)), seq)
        reads = [wire]
        if not after:  # a gap, garbage, a bad CRC, a cut: never taken
            gap, _ = encode_frames(_steady_read(7, []), seq + 1)
            flipped = bytearray(wire)
            flipped[-3] ^= 0x40
            reads += [gap, b"\x03\x55" + wire, bytes(flipped), wire[:-1], wire[:-40]]
        for read in reads:
            c, ref = compiled(), compiled()
            c.feed_runs(primer)
            ref.feed_runs(primer)
            before = dict(c.stats)
            counter = receiver.take(c, read)
            expected = ref.feed_runs(read)
            if read is wire and taken:
                assert counter == 7, after
                assert receiver.records(counter, receiver.frames()) == expected
                assert receiver.after() == expected[2:]
            else:
                assert counter == -1, after
                assert c.stats == before
                assert c.feed_runs(read) == expected
            assert c.stats == ref.stats and c.last_seq == ref.last_seq


@needs_lib
def test_a_read_longer_than_the_buffer_grows_it() -> None:
    recs = [Record(0x181, bytes([k % 256]) * 64) for k in range(1500)]  # ~110 kB
    wire, _ = encode_frames(recs, 0)
    c = compiled()
    assert c.feed(wire) == recs and c.stats["frames"] == 1500


async def test_without_jit_the_python_path_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FO_NO_JIT", "1")
    native.load_source.cache_clear()
    try:
        assert cframing.load() is None
        assert type(cframing.make_deframer(joined=True)) is Deframer
        assert cframing.command_framer() is None
        no = np.zeros(8, dtype=bool)
        assert cframing.feedback_fold(2, 4, no, np.zeros(8, dtype=np.int64), no) is None
        link = SerialAdapter(SerialLink("/dev/null"))
        assert type(link._deframer) is Deframer
        one = [BoardCommand(1, (0.1,), (AxisMode.CURRENT,))]
        assert not link.send_commands(one, CommandSeqs())  # the session encodes the records
        assert not link.send_commands(CommandBlock((1,), np.array([0.1])), CommandSeqs())
    finally:
        monkeypatch.delenv("FO_NO_JIT")
        native.load_source.cache_clear()
    if LIB is not None:
        assert type(cframing.make_deframer()) is cframing.CDeframer


@needs_lib
@pytest.mark.parametrize("split", [0, 1, framing.MAX_ENCODED // 2])
def test_the_buffer_bound_is_the_same(split: int) -> None:
    """Partial frames right at the buffer's bound, in one read or two, then a good one."""
    good = framing.encode_frame(Record(0x181, bytes(26)), 3)
    for n in range(framing.MAX_ENCODED - 2, framing.MAX_ENCODED + 3):
        for end in (b"", b"\x00"):
            junk = bytes([7]) * n + end
            py, c = Deframer(), compiled()
            for part in (junk[:split], junk[split:], good):
                assert c.feed(part) == py.feed(part)
                assert_same(py, c)


# ---------------------------------------------------------------- the command framer
def tick(rng: random.Random) -> list[BoardCommand]:
    """One tick's commands: a few boards, values at rounding halves, limits and beyond."""
    k = rng.choice((1, 4, 4, 4, 7, 20))
    nodes = rng.sample(range(1, 128), rng.randint(1, 8))
    special = (0.0005, 0.0015, -0.0025, 32.767, -32.768, 32.7675, -32.7685, 1e-9, -0.0)
    out = []
    for node in nodes:
        sp = tuple(rng.choice(special) if rng.random() < 0.3 else rng.uniform(-5, 5)
                   for _ in range(k))
        out.append(BoardCommand(node, sp, tuple(rng.choice(list(AxisMode)) for _ in range(k))))
    return out


def bad(commands: list[BoardCommand], rng: random.Random) -> list[BoardCommand]:
    """One setpoint that no record holds (over the i16 range, NaN, infinite)."""
    b = rng.randrange(len(commands))
    sp = list(commands[b].setpoints)
    sp[rng.randrange(len(sp))] = rng.choice((33.0, -40.0, math.nan, math.inf))
    return [*commands[:b], commands[b]._replace(setpoints=tuple(sp)), *commands[b + 1:]]


@needs_lib
@pytest.mark.parametrize("seed", range(10))
def test_framed_commands_are_the_record_paths_bytes(seed: int) -> None:
    rng = random.Random(seed)
    framer = cframing.command_framer()
    assert framer is not None
    py_core, c_core = ModuleCore(LinkStats()), ModuleCore(LinkStats())
    seq = rng.randrange(256)
    for _ in range(200):
        commands = tick(rng)
        if rng.random() < 0.1:
            commands = bad(commands, rng)
        seqs = c_core.wire_seqs()
        assert seqs is not None
        before = dict(seqs)
        wire = framer.frame(commands, seqs, seq)
        try:
            expected, next_seq = encode_frames(py_core.encode_commands(commands), seq)
        except LocalProtocolError:
            assert wire is None and seqs == before
            with pytest.raises(LocalProtocolError):  # the session's record path names it
                c_core.encode_commands(commands)
            continue
        assert wire == expected
        assert seqs == py_core.wire_seqs()
        seq = next_seq


_KEPT: dict[int, np.ndarray] = {}


def block_of(commands: list[BoardCommand], rng: random.Random) -> CommandBlock:
    """``commands``' nodes and setpoints as the loop's arrays, some axes OFF (or none); now
    and then a read-only mask used again (as the loop's OFF block's, whose modes a framer
    keeps)."""
    setpoints = np.array([x for c in commands for x in c.setpoints])
    off = None if rng.random() < 0.5 else np.array([rng.random() < 0.2 for _ in setpoints])
    if off is not None and rng.random() < 0.4:
        off = _KEPT.get(off.size, off)
        off.setflags(write=False)
        _KEPT[off.size] = off
    return CommandBlock(tuple(c.node for c in commands), setpoints, off)


@needs_lib
@pytest.mark.parametrize("seed", range(10))
def test_a_command_block_is_framed_as_its_tuples(seed: int) -> None:
    """The loop's arrays framed without tuples: the bytes (and sequence numbers) of its
    ``commands()`` framed, which are the record path's; None where those are None."""
    rng = random.Random(seed)
    framer = cframing.command_framer()
    assert framer is not None
    block_core, tuple_core, py_core = (ModuleCore(LinkStats()) for _ in range(3))
    seq, framed = rng.randrange(256), 0
    for _ in range(200):
        commands = tick(rng)
        if rng.random() < 0.1:
            commands = bad(commands, rng)
        block = block_of(commands, rng)
        seqs, tuple_seqs = block_core.wire_seqs(), tuple_core.wire_seqs()
        assert seqs is not None and tuple_seqs is not None
        wire = framer.frame(block, seqs, seq)
        assert wire == framer.frame(block.commands(), tuple_seqs, seq)
        assert seqs == tuple_seqs
        if wire is None:
            continue
        expected, seq = encode_frames(py_core.encode_commands(block.commands()), seq)
        assert wire == expected and seqs == py_core.wire_seqs()
        framed += 1
    assert framed > 50  # the rest: k = 20 (over a record), the bad values


@needs_lib
def test_a_read_only_view_of_a_changing_mask_is_framed_as_it_is_now() -> None:
    """A framer keeps the modes of a read-only mask that owns its data (the loop's OFF
    block's), not of a read-only view whose base still changes (``np.broadcast_to``, a
    view made read-only): an axis turned OFF in the base since is framed OFF, not left
    at CURRENT."""
    framer = cframing.command_framer()
    assert framer is not None
    nodes, setpoints = (1, 2), np.full(8, 0.5)
    base = np.zeros(8, dtype=bool)
    view = base.view()
    view.setflags(write=False)
    owned = np.ones(8, dtype=bool)
    owned.setflags(write=False)
    for off, change in ((view, True), (owned, False)):
        c_core, py_core = ModuleCore(LinkStats()), ModuleCore(LinkStats())
        seqs = c_core.wire_seqs()
        assert seqs is not None
        for k in range(3):
            if change and k == 1:
                base[5] = True  # the same read-only view, now with an axis OFF
            block = CommandBlock(nodes, setpoints, off)
            expected, _ = encode_frames(py_core.encode_commands(block.commands()), k)
            assert framer.frame(block, seqs, k) == expected, (k, change)


def test_a_command_block_is_its_commands() -> None:
    block = CommandBlock((2, 5), np.array([0.5, -1.0, 0.0, 2.0]), np.array([0, 1, 0, 0], bool))
    on, off = AxisMode.CURRENT, AxisMode.OFF
    assert len(block) == 2
    assert block.commands() == [BoardCommand(2, (0.5, -1.0), (on, off)),
                                BoardCommand(5, (0.0, 2.0), (on, on))]
    assert CommandBlock((1,), np.zeros(3)).commands() == [BoardCommand(1, (0.0,) * 3, (on,) * 3)]


@needs_lib
def test_ticks_the_framer_leaves_to_the_record_path() -> None:
    framer = cframing.command_framer()
    assert framer is not None
    one = BoardCommand(1, (0.1, 0.2), (AxisMode.CURRENT,) * 2)
    uneven = CommandBlock((1, 2), np.zeros(3))  # 3 setpoints for 2 boards
    twice = CommandBlock((1, 1), np.zeros(2))
    for commands in ([], [one, one], uneven, twice, CommandBlock((), np.zeros(0)),
                     [one, BoardCommand(2, (0.1,), (AxisMode.CURRENT,))],
                     [BoardCommand(1, (0.1, 0.2), (AxisMode.CURRENT,))],
                     [BoardCommand(0, (0.1,), (AxisMode.CURRENT,))],
                     [BoardCommand(1, (0.1,) * 21, (AxisMode.CURRENT,) * 21)],
                     [BoardCommand(1, ("x",), (AxisMode.CURRENT,))]):  # type: ignore[arg-type]
        seqs = CommandSeqs()
        assert framer.frame(commands, seqs, 0) is None and not seqs


async def test_the_serial_link_writes_the_same_bytes_either_way() -> None:
    """``send_commands`` (the C framer, or False without it) and ``send`` of the records:
    the same bytes on a real pty, the same frame numbering and counters."""
    commands = [BoardCommand(n, (0.25 * n, -0.0015, 1.0, 0.0005), (AxisMode.CURRENT,) * 4)
                for n in range(1, 7)]
    wires = []
    for fast in (True, False):
        master, slave = os.openpty()
        tty.setraw(master)
        link = SerialAdapter(SerialLink(os.ttyname(slave)))
        await link.open()
        try:
            core = ModuleCore(link.stats)
            for _ in range(3):
                seqs = core.wire_seqs()
                assert seqs is not None
                if not (fast and link.send_commands(commands, seqs)):
                    await link.send(core.encode_commands(commands))
            got, deadline = b"", time.monotonic() + 10.0
            while got.count(b"\x00") < 18 and time.monotonic() < deadline:
                if select.select([master], [], [], 0.5)[0]:
                    got += os.read(master, 4096)
            wires.append((got, link.stats.frames_tx, link.stats.bytes_tx))
        finally:
            await link.close()
            os.close(master)
            os.close(slave)
    assert wires[0] == wires[1]
    core = ModuleCore(LinkStats())
    assert Deframer().feed(wires[0][0]) == [r for _ in range(3)
                                            for r in core.encode_commands(commands)]
    assert wires[0][1:] == (18, len(wires[0][0]))


@needs_lib
async def test_the_c_send_behind_a_full_port_queues_the_rest_in_order() -> None:
    """The C call's write cut short by a full port (nobody reads the pty): the rest is
    queued and the later ticks behind it (framed in C, not written), and once the port is
    read every byte arrives once, in order: the records of every tick, numbered once."""
    commands = [BoardCommand(n, (0.25 * n, -0.0015, 1.0, 0.0005), (AxisMode.CURRENT,) * 4)
                for n in range(1, 7)]
    master, slave = os.openpty()
    tty.setraw(master)
    link = SerialAdapter(SerialLink(os.ttyname(slave)))
    await link.open()
    try:
        core = ModuleCore(link.stats)
        ticks = 0
        while len(link._pending) < 20000:  # (the pty takes a few kB, then cuts writes short)
            seqs = core.wire_seqs()
            assert seqs is not None and link.send_commands(commands, seqs)
            ticks += 1
            assert ticks < 5000, "the port never filled"
        got, deadline = b"", time.monotonic() + 30.0
        while len(got) < link.stats.bytes_tx and time.monotonic() < deadline:
            while select.select([master], [], [], 0)[0]:
                got += os.read(master, 65536)
            await asyncio.sleep(0.001)  # the loop writes what is queued
        assert not link._pending
        reference = ModuleCore(LinkStats())
        assert Deframer().feed(got) == [r for _ in range(ticks)
                                        for r in reference.encode_commands(commands)]
        assert len(got) == link.stats.bytes_tx and link.stats.frames_tx == 6 * ticks
        assert link.stats.tx_errors == 0
    finally:
        await link.close()
        os.close(master)
        os.close(slave)
