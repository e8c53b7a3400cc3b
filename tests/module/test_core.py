"""The module core fed records directly (no link, no emulator), as h11's tests feed bytes."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.link import LinkStats
from fo_firmware_host.module.arrays import FeedbackArrays
from fo_firmware_host.module.core import REPORTING, ModuleCore
from fo_firmware_host.module.health import Health, board_health
from fo_firmware_host.module.values import BoardCommand, CycleResult, make_command
from protocol import as5040, codec, framing
from protocol.errors import LocalProtocolError
from protocol.ids import Record
from protocol.schema import (
    BOARD_AXIS,
    PARAMETERS_BY_NAME,
    STOPPING_FAULTS,
    WARNING_FAULTS,
    AxisMode,
    BoardState,
    BootUp,
    Command,
    FaultBit,
    FaultEvent,
    Feedback,
    Heartbeat,
    Message,
    ParamError,
    ParamReply,
    ParamWrite,
    Sync,
)

GOOD = int(as5040.encode(512))  # a valid AS5040 word, angle 512


def rec(message: Message) -> Record:
    return codec.encode(message)


def boot(node: int, serial: int = 100, fingerprint: int = codec.FINGERPRINT) -> Record:
    return rec(BootUp(node=node, fingerprint=fingerprint, serial_number=serial + node,
                      firmware_version=0x10, axis_count=4))


def beat(node: int, state: BoardState, fault_word: int = 0, uptime_ms: int = 1000) -> Record:
    return rec(Heartbeat(node=node, state=state, fault_word=fault_word, uptime_ms=uptime_ms,
                         cmd_seq=0))


def feedback(node: int, sync: int, motor: tuple[int, ...] = (0, 0, 0, 0),
             word: int = GOOD) -> Record:
    return rec(Feedback(node=node, sync=sync, words=(word,) * 4, motor_counts=motor,
                        currents=(0.0,) * 4))


def connected(nodes: tuple[int, ...] = (1, 2), t: float = 0.0) -> ModuleCore:
    core = ModuleCore(LinkStats(), expected=nodes)
    for n in nodes:
        core.receive(t, boot(n))
        core.receive(t, beat(n, BoardState.PRE_OPERATIONAL))
    core.settle()
    return core


def one_cycle(core: ModuleCore, counter: int, t: float, nodes: tuple[int, ...] = (1, 2),
              motor: tuple[int, ...] = (0, 0, 0, 0)) -> CycleResult:
    core.receive(t, rec(Sync(node=0, counter=counter)))
    for n in nodes:
        core.receive(t + 0.0002, feedback(n, counter, motor))
    cycle = core.open_cycle()
    assert core.cycle_done(cycle)
    return core.close_cycle(cycle, t + 0.0003)


def test_bootup_finds_and_refuses_boards() -> None:
    core = ModuleCore(LinkStats())
    core.receive(0.0, boot(1))
    core.receive(0.0, boot(2, fingerprint=0x1234))
    assert core.nodes() == [1]
    view = core.boards[1]
    assert view.state is BoardState.PRE_OPERATIONAL and view.axis_count == 4
    assert view.serial_number == 101 and view.usable
    assert "fingerprint 0x00001234" in (core.boards[2].refused or "")
    assert [e.kind for e in core.events] == ["found", "refused"]


def test_heartbeat_faults_are_named_and_latched_until_cleared() -> None:
    core = connected((1,))
    word = 1 << FaultBit.SEQUENCE | 1 << 9  # an unnamed bit counts as INTERNAL
    core.receive(0.1, beat(1, BoardState.OPERATIONAL, word))
    assert core.boards[1].faults == {FaultBit.SEQUENCE, FaultBit.INTERNAL}
    assert core.events[-1].kind == "fault" and "SEQUENCE" in core.events[-1].text


def test_sync_and_feedback_make_one_cycle_result() -> None:
    core = connected()
    result = one_cycle(core, 7, 1.0)
    assert result.sync == 7 and result.complete and not result.sync_inferred
    assert set(result.feedback) == {1, 2} and result.feedback[1].words == (GOOD,) * 4
    assert result.sync_to_feedback_s == pytest.approx(0.0002)


def test_missing_board_and_late_feedback() -> None:
    core = connected()
    core.receive(1.0, rec(Sync(node=0, counter=1)))
    core.receive(1.0002, feedback(1, 1))
    cycle = core.open_cycle()
    assert not core.cycle_done(cycle)  # board 2 still owed: the caller waits to its deadline
    result = core.close_cycle(cycle, 1.0008)
    assert result.missing == {2} and not result.complete
    core.receive(1.0009, feedback(2, 1))  # too late for its cycle
    nxt = one_cycle(core, 2, 1.001)
    assert nxt.late == {2} and core.stats.late_feedback == 1


def test_lost_sync_inferred_from_feedback_and_skips_counted() -> None:
    core = connected()
    one_cycle(core, 254, 1.0)
    for n in (1, 2):  # SYNC 255's copy lost, 0 came: feedback proves 255 happened
        core.receive(1.001, feedback(n, 255))
    core.receive(1.002, rec(Sync(node=0, counter=0)))
    cycle = core.open_cycle()
    result = core.close_cycle(cycle, 1.0021)
    assert result.sync == 0 and result.skipped == 1 and core.stats.sync_missed == 1


def test_counter_unwrapped_and_period_measured_through_bursts() -> None:
    """Records that arrive in one read share a time stamp: the index and the period come
    from the SYNC counter, so module time still increases by one period per SYNC."""
    core = connected()
    arrays = FeedbackArrays([1, 2], 4, 8, 0.001)
    stamps = []
    t = 0.0
    for k in range(1, 1001):
        if k % 5 == 0:  # every 5th read carries 5 cycles at once
            t = k * 0.001
        result = one_cycle(core, k & 0xFF, t)
        arrays.take(result)
        stamps.append(arrays.t)
        assert result.index == k - 1
    assert core.sync_period == pytest.approx(0.001, rel=0.01)
    assert np.all(np.diff(stamps) == pytest.approx(0.001))


def test_parameter_reply_matched_by_key_and_unasked_refusal_is_an_event() -> None:
    core = connected((1,))
    param = PARAMETERS_BY_NAME["current_limit_a"]
    key = (1, param.index, 2)
    core.expect(key)
    core.receive(0.1, rec(ParamReply(node=1, index=param.index, axis=3, error=ParamError.OK,
                                     value=0)))
    assert core.reply(key) is None  # another axis: not this request
    core.receive(0.1, rec(ParamReply(node=1, index=param.index, axis=2, error=ParamError.OK,
                                     value=5)))
    reply = core.reply(key)
    assert reply is not None and reply.value == 5 and core.reply(key) is None
    core.receive(0.2, rec(ParamReply(node=1, index=param.index, axis=BOARD_AXIS,
                                     error=ParamError.READ_ONLY, value=0)))
    assert core.events[-1].kind == "param" and "READ_ONLY" in core.events[-1].text


def test_reboot_is_reported_once_and_written_parameters_restored() -> None:
    core = connected((1,))
    core.written((1, 0x10, 0), 1234)
    core.receive(0.5, boot(1))
    result = one_cycle(core, 1, 0.6, nodes=(1,))
    assert result.rebooted == {1} and core.boards[1].reboots == 1
    records = core.encode_commands([make_command(1, [0.0] * 4)])
    writes = [codec.decode(r) for r in records if isinstance(codec.decode(r), ParamWrite)]
    assert writes == [ParamWrite(node=1, index=0x10, axis=0, value=1234)]
    assert not one_cycle(core, 2, 0.601, nodes=(1,)).rebooted
    assert all(not isinstance(codec.decode(r), ParamWrite)
               for r in core.encode_commands([make_command(1, [0.0] * 4)]))


def test_commands_numbered_per_board() -> None:
    core = connected()
    seqs = []
    for _ in range(3):
        for r in core.encode_commands([make_command(1, [0.1] * 4), make_command(2, [0.0] * 4)]):
            msg = codec.decode(r)
            assert isinstance(msg, Command)
            seqs.append((msg.node, msg.seq))
    assert seqs == [(1, 0), (2, 0), (1, 1), (2, 1), (1, 2), (2, 2)]


def test_commands_encode_as_the_generated_encoder_does() -> None:
    """The core packs a Command in one struct call: the same bytes as ``codec.encode`` for
    every value (rounding halves to even, the limits of int16, 1 to 20 axes), and the same
    error where a value does not fit."""
    rng = np.random.default_rng(3)
    core = ModuleCore(LinkStats())
    for k in (1, 4, 20):
        for _ in range(50):
            amps = rng.uniform(-32.7, 32.7, k).round(rng.integers(1, 5))  # halves too
            amps[rng.integers(k)] = rng.choice([0.0005, -0.0015, 32.767, -32.768, -0.0])
            modes = tuple(rng.choice(list(AxisMode), k))
            seq = core._seq.get(3, 0)
            setpoints = tuple(amps.tolist())
            want = codec.encode(Command(node=3, seq=seq, modes=modes, setpoints=setpoints))
            assert core.encode_commands([BoardCommand(3, setpoints, modes)]) == [want]
    off = (AxisMode.OFF,) * 4
    for bad in ((40.0, 0.0, 0.0, 0.0), (float("nan"),) * 4, (float("inf"),) * 4, (0.0,) * 3):
        with pytest.raises(LocalProtocolError) as fast:
            core.encode_commands([BoardCommand(2, bad, off)])
        with pytest.raises(LocalProtocolError) as generated:
            codec.encode(Command(node=2, seq=0, modes=off, setpoints=bad))
        assert str(fast.value) == str(generated.value)
    with pytest.raises(LocalProtocolError, match="node 0"):
        core.encode_commands([BoardCommand(0, (0.0,) * 4, off)])


def test_silent_board_goes_offline() -> None:
    core = connected()
    for k in range(1, 500):
        t = k * 0.001
        core.receive(t, rec(Sync(node=0, counter=k & 0xFF)))
        core.receive(t, feedback(1, k & 0xFF))
        result = core.close_cycle(core.open_cycle(), t + 0.0008)
    assert result.offline == {2} and not core.boards[2].online
    assert board_health(result, core.boards[2], 2).health is Health.SILENT


@pytest.mark.parametrize("bit", sorted(FaultBit))
def test_health_of_every_fault_bit(bit: FaultBit) -> None:
    """A latched warning (SEQUENCE, COMMAND_INVALID, ENCODER_INVALID) lets motion go on;
    every stopping fault stops it."""
    core = connected((1,))
    state = BoardState.FAULT if bit in STOPPING_FAULTS else BoardState.OPERATIONAL
    core.receive(0.1, beat(1, state, 1 << int(bit)))
    verdict = board_health(one_cycle(core, 1, 0.2, nodes=(1,)), core.boards[1], 1)
    if bit in WARNING_FAULTS:
        assert verdict.health is Health.WARNING and not verdict.stops
        assert verdict.warnings == {bit}
    else:
        assert verdict.health is Health.STOPPING and verdict.stops
        assert bit.name in verdict.reason


def test_health_rebooted_and_stale() -> None:
    core = connected((1,))
    result = one_cycle(core, 1, 0.1, nodes=(1,))
    view = core.boards[1]
    assert board_health(result, view, 1, stale=3, max_stale=3).health is Health.OK
    verdict = board_health(result, view, 1, stale=4, max_stale=3)
    assert verdict.health is Health.SILENT and "4 SYNCs" in verdict.reason
    core.receive(0.2, boot(1))
    rebooted = one_cycle(core, 2, 0.3, nodes=(1,))
    assert board_health(rebooted, core.boards[1], 1).health is Health.REBOOTED


def test_arrays_unwrap_motor_counts_across_16_bits_and_hold_stale_boards() -> None:
    core = connected()
    arrays = FeedbackArrays([1, 2], 4, 8, 0.001)
    path = [32000, 32767, -32768, -30000, 32700, 0]
    for k, c in enumerate(path):
        mirrored = (-c + 0x8000) % 0x10000 - 0x8000  # -c on the 16-bit ring
        arrays.take(one_cycle(core, k, k * 0.001, motor=(c, mirrored, 0, 0)))
    expected = 32000 + int(np.sum(np.diff(np.unwrap(np.array(path, float), period=65536.0))))
    assert arrays.motor.dtype == np.int64
    assert arrays.motor[0] == expected and arrays.motor[1] == -expected
    assert arrays.have_motor and arrays.valid.all() and (arrays.counts() == 512).all()
    # board 2 silent one cycle: its words held, stale 1; board 1 answers with a bad word
    core.receive(0.01, rec(Sync(node=0, counter=9)))
    core.receive(0.0101, feedback(1, 9, word=GOOD ^ 1))  # parity broken
    arrays.take(core.close_cycle(core.open_cycle(), 0.0109))
    assert arrays.stale == [0, 1]
    assert not arrays.valid[:4].any() and arrays.valid[4:].all()
    assert arrays.motor_age[4:].tolist() == [1] * 4 and arrays.motor_age[:4].tolist() == [0] * 4


def test_sync_after_a_pause_is_new_whatever_its_counter() -> None:
    """The host did not read for a while and 200 SYNCs were lost on the way: on the 8-bit
    ring 200 ahead looks 56 *behind*, but a SYNC record always comes after the last."""
    core = connected()
    for k in range(10):
        one_cycle(core, k, k * 0.001)
    result = one_cycle(core, 9 + 200, 0.300)
    assert result.index == 9 + 200 and result.skipped == 199
    core.receive(0.3002, feedback(1, 9 + 199))  # feedback: the nearest way round, so late
    assert core.stats.late_feedback == 1


def _feedback_of(node: int, sync: int, axes: int) -> Record:
    return rec(Feedback(node=node, sync=sync, words=(GOOD,) * axes, motor_counts=(0,) * axes,
                        currents=(0.0,) * axes))


@pytest.mark.parametrize("as_run", [False, True])
def test_feedback_with_another_axis_count_than_the_bootup_is_counted_and_dropped(
        as_run: bool) -> None:
    """A board whose Feedback carries 3 axes after a BootUp of 4: the frame is dropped,
    counted and named once (an event); the board is missing from the cycle, and the
    arrays (which would have raised numpy's ValueError) hold its last sample."""
    nodes = (1, 2)
    core = connected(nodes)
    arrays = FeedbackArrays(list(nodes), 4, 8, 0.001)
    arrays.take(one_cycle(core, 1, 1.0))
    for k in (2, 3):
        t = 1.0 + k * 0.001
        records = [rec(Sync(node=0, counter=k)), _feedback_of(1, k, 3), _feedback_of(2, k, 3)]
        if as_run:  # the serial reader's shape: one read's Feedback as one FrameRun
            data, _ = framing.encode_frames(records, 0)
            items = framing.Deframer().feed_runs(data)
            assert any(isinstance(item, framing.FrameRun) for item in items)
        else:
            items = list(records)
        for item in items:
            core.receive(t, item)
        cycle = core.open_cycle()
        result = core.close_cycle(cycle, t + 0.0008)
        assert result.missing == {1, 2} and not result.feedback
        arrays.take(result)  # no ValueError: both boards held, stale
        assert arrays.stale == [k - 1, k - 1]
    assert core.stats.axis_count_errors == 4
    named = [e for e in core.events if e.kind == "axes"]
    assert [e.node for e in named] == [1, 2]  # once per board, not once per frame
    assert "3 axes" in named[0].text and "BootUp said 4" in named[0].text
    assert core.boards[1].online  # still heard: the loop's staleness faults it, not silence
    # the board sends 4 axes again: taken, and a later mismatch is named again
    result = one_cycle(core, 4, 1.004)
    assert set(result.feedback) == {1, 2}
    core.receive(1.005, rec(Sync(node=0, counter=5)))
    core.receive(1.0052, _feedback_of(1, 5, 3))
    assert [e.node for e in core.events if e.kind == "axes"] == [1, 2, 1]


@pytest.mark.parametrize("as_run", [False, True])
def test_feedback_before_its_boards_bootup_waits_for_the_bootup(as_run: bool) -> None:
    """Boards that boot answer the SYNC due with their BootUps, and on the boards' bus that
    feedback wins arbitration (0x181.. before 0x681..): it is kept until the BootUp
    identifies its board, then it is in that SYNC's cycle. Never taken in: a refused
    board's, one of another axis count than its BootUp's (counted), one for a SYNC
    whose cycle is over."""
    core = ModuleCore(LinkStats(), expected=(1, 2, 3, 4))
    records = [rec(Sync(node=0, counter=7)), feedback(1, 7), feedback(2, 7),
               _feedback_of(3, 7, 3), feedback(4, 7)]
    if as_run:  # the serial reader's shape: one read's Feedback as one FrameRun
        data, _ = framing.encode_frames(records, 0)
        items: list[Record | framing.FrameRun] = list(framing.Deframer().feed_runs(data))
        assert any(isinstance(item, framing.FrameRun) for item in items)
    else:
        items = list(records)
    for item in items:
        core.receive(0.0201, item)
    core.receive(0.0202, boot(1))
    core.receive(0.0202, boot(2, fingerprint=0x1234))  # refused
    core.receive(0.0202, boot(3))  # 4 axes: its 3-axis feedback is dropped
    for n in (1, 2, 3):
        core.receive(0.0203, beat(n, BoardState.PRE_OPERATIONAL))
    cycle = core.open_cycle()
    assert [v.node for v in cycle.expected] == [1, 3]  # 4 not identified yet
    assert not core.cycle_done(cycle)  # 3 owes its feedback
    result = core.close_cycle(cycle, 0.0208)
    assert result.sync == 7 and set(result.feedback) == {1} and result.missing == {3}
    assert result.feedback[1].words == (GOOD,) * 4 and result.feedback[1].t == 0.0201
    assert core.stats.axis_count_errors == 1 and core.stats.late_feedback == 0
    core.receive(0.0209, boot(4))  # its SYNC's cycle is over: its feedback is not taken
    core.receive(0.021, rec(Sync(node=0, counter=8)))
    cycle = core.open_cycle()
    assert not cycle.slot.boards and cycle.slot.block is None


def test_heartbeats_as_field_values_move_the_view_as_the_message_path() -> None:
    """The heartbeat's steady case is taken from its field values at once: over random
    heartbeats (states, fault words, uptimes that go on or fall, boards gone silent and
    back, a board never identified) the views and events are those of the message path."""
    rng = np.random.default_rng(3)
    fast, slow = connected((1, 2, 3)), connected((1, 2, 3))
    states = [BoardState.PRE_OPERATIONAL, BoardState.OPERATIONAL, BoardState.FAULT]
    uptime = {n: 1000 for n in (1, 2, 3, 4)}
    for k in range(1500):
        t = k * 0.01
        node = int(rng.integers(1, 5))
        uptime[node] = int(uptime[node] + 100 if rng.random() < 0.95 else rng.integers(0, 500))
        state = states[0] if rng.random() < 0.8 else states[int(rng.integers(0, 3))]
        fault = 0 if rng.random() < 0.9 else int(rng.integers(0, 1 << 16))
        record = beat(node, state, fault, uptime[node])
        fast.receive(t, record)
        slow._on_heartbeat(t, codec.decode(record))  # the message path, as before
        if k % 300 == 299:  # silence: boards go offline, then come back
            fast.check_silence(t + 1.0)
            slow.check_silence(t + 1.0)
    assert fast.boards == slow.boards
    assert [(e.t, e.node, e.kind, e.text) for e in fast.events] == \
        [(e.t, e.node, e.kind, e.text) for e in slow.events]
    assert {e.kind for e in fast.events} >= {"fault", "rebooted", "lost", "back"}


def _sets_by_hand(core: ModuleCore) -> tuple[object, ...]:
    """What ``board_sets`` holds, made from the views as the cycle made it before."""
    boards, expected = core.boards, core.expected
    waited = tuple(v for v in boards.values() if v.usable and v.state in REPORTING
                   and (expected is None or v.node in expected))
    return (waited, frozenset(v.node for v in waited),
            frozenset(n for n, v in boards.items() if v.identified),
            frozenset(n for n, v in boards.items() if not v.online and v.identified),
            tuple(v for v in boards.values() if v.fault_word),
            frozenset(n for n, v in boards.items()
                      if v.identified and v.state is BoardState.OPERATIONAL))


def test_board_sets_follow_every_change_of_a_board_between_cycles() -> None:
    """The per-cycle board sets are kept until a view changes: after each change (a new
    board, a state, a fault, going silent, a reboot, a refusal, the connect's own write)
    they are what the views say at that moment, and a cycle's result uses them."""
    core = connected((1, 2, 3))
    watchdog = 1 << FaultBit.WATCHDOG
    changes: list[tuple[str, object]] = [
        ("operational", lambda: [core.receive(0.01, beat(n, BoardState.OPERATIONAL))
                                 for n in (1, 2, 3)]),
        ("fault", lambda: core.receive(0.02, beat(2, BoardState.FAULT, watchdog))),
        ("same beat", lambda: core.receive(0.03, beat(2, BoardState.FAULT, watchdog))),
        ("cleared", lambda: core.receive(0.04, beat(2, BoardState.OPERATIONAL))),
        ("written", lambda: setattr(core.view(3), "state", BoardState.BOOTING)),
        ("new board", lambda: core.receive(0.05, boot(4))),
        ("refused", lambda: core.receive(0.06, boot(5, fingerprint=0x1234))),
        ("silent", lambda: core.check_silence(10.0)),
        ("heard again", lambda: core.receive(10.01, beat(1, BoardState.OPERATIONAL))),
        ("rebooted", lambda: core.receive(10.02, boot(1))),
    ]
    assert core.board_sets() == _sets_by_hand(core)
    for name, change in changes:
        before = core.board_sets()
        change()  # type: ignore[operator]
        assert core.board_sets() == _sets_by_hand(core), name
        if name == "same beat":
            assert core.board_sets() is before  # nothing changed: nothing made again
    result = one_cycle(core, 9, 10.1, nodes=(1,))
    assert result.offline == {2, 3, 4} and result.faults == {}
    core.receive(10.2, beat(1, BoardState.OPERATIONAL, 1 << FaultBit.SEQUENCE))
    assert one_cycle(core, 10, 10.3, nodes=(1,)).faults == {1: {FaultBit.SEQUENCE}}


def test_board_sets_and_held_feedback_over_random_record_streams() -> None:
    """Random streams (BootUps accepted or refused, of 4 or 3 axes; heartbeats of any
    state and fault word; fault events; SYNCs with feedback of right and wrong axis counts,
    for the newest SYNC or an older one, record by record or as one run; cycles; silence;
    forget; ``expected`` set again): after every step the cached board sets are what the
    views say, and a cycle's feedback is from a board identified when it came, or held
    and then admitted by the board's next BootUp (accepted, of its axis count)."""
    rng = np.random.default_rng(8)
    for _ in range(40):
        core = ModuleCore(LinkStats(), expected=(1, 2, 3) if rng.random() < 0.5 else None,
                          axes_per_board=4 if rng.random() < 0.5 else None)
        boots: dict[int, list[tuple[float, bool, int]]] = {}  # node: (t, accepted, axes)
        t, counter = 0.0, 0
        for _ in range(300):
            t += float(rng.choice([0.0002, 0.001, 0.01, 0.15]))
            node, r = int(rng.integers(1, 7)), rng.random()
            if r < 0.12:
                axes = 4 if rng.random() < 0.7 else 3
                core.receive(t, rec(BootUp(
                    node=node, serial_number=int(rng.integers(1, 3)), firmware_version=0x10,
                    fingerprint=codec.FINGERPRINT if rng.random() < 0.7 else 0x1234,
                    axis_count=axes)))
                boots.setdefault(node, []).append((t, core.boards[node].identified, axes))
            elif r < 0.3:
                core.receive(t, beat(node, BoardState(int(rng.integers(0, 5))),
                                     0 if rng.random() < 0.7 else int(rng.integers(1 << 16)),
                                     int(rng.integers(0, 9000))))
            elif r < 0.34:
                core.receive(t, rec(FaultEvent(node=node, fault_word=int(rng.integers(1 << 16)),
                                               axis=BOARD_AXIS, bit=FaultBit.WATCHDOG,
                                               detail=0)))
            elif r < 0.64:
                if rng.random() < 0.6:
                    counter = (counter + int(rng.choice([1, 1, 2, 100]))) & 0xFF
                    core.receive(t, rec(Sync(node=0, counter=counter)))
                sync = counter if rng.random() < 0.8 else (counter - 2) & 0xFF
                records = [feedback(n, sync) if rng.random() < 0.8 else _feedback_of(n, sync, 3)
                           for n in range(1, 7) if rng.random() < 0.7]
                items: list[Record | framing.FrameRun] = list(records)
                if records and rng.random() < 0.5:
                    items = list(framing.Deframer().feed_runs(framing.encode_frames(records,
                                                                                    0)[0]))
                for item in items:
                    core.receive(t + 1e-4, item)
            elif r < 0.84 and core.has_sync():
                cycle = core.open_cycle()
                core.cycle_done(cycle)
                result = core.close_cycle(cycle, t)
                for n, fb in result.feedback.items():
                    before = [b for b in boots.get(n, []) if b[0] <= fb.t]
                    after = [b for b in boots.get(n, []) if b[0] > fb.t]
                    if before and before[-1][1]:  # identified when it came
                        assert len(fb.words) == before[-1][2]
                    else:  # held until its BootUp
                        assert after and after[0][1] and after[0][2] == len(fb.words)
                    assert fb.sync == result.sync
            elif r < 0.9:
                core.check_silence(t)
            elif r < 0.91:
                core.forget()
                boots.clear()
            elif r < 0.93:
                core.expected = frozenset(int(n) for n in rng.choice(6, 2) + 1) \
                    if rng.random() < 0.7 else None
            assert core.board_sets() == _sets_by_hand(core)


def test_command_numbers_follow_the_node_by_value_not_by_its_int_type() -> None:
    """A node given as a numpy integer (or any integer type) is the same board as the int:
    one run of sequence numbers (the dict they lived in before ``CommandSeqs`` held one key
    for both; two runs would show the board a gap, a SEQUENCE fault)."""
    core = connected()
    got = []
    for node in (np.int64(1), 1, np.int32(1), 1):
        (record,) = core.encode_commands([make_command(node, [0.1] * 4)])  # type: ignore[arg-type]
        msg = codec.decode(record)
        assert isinstance(msg, Command)
        got.append(msg.seq)
    assert got == [0, 1, 2, 3]
    seqs = core.wire_seqs()
    assert seqs is not None and dict(seqs) == {1: 4} and seqs[np.int64(1)] == 4
    del seqs[np.uint8(1)]
    assert 1 not in seqs and len(seqs) == 0
