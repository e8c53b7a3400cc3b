"""The board firmware state machine, table driven: lifecycle, parameters, watchdog, feedback."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from hil_mock import boards_native, plant_native
from hil_mock.firmware import (
    HEARTBEAT_STAGGER_MS,
    BoardFirmware,
    BoardIdentity,
    FeedbackBlock,
    SteadyCommands,
)
from protocol import as5040, codec, lifecycle
from protocol.ids import Record
from protocol.lifecycle import Event
from protocol.schema import (
    BOARD_AXIS,
    PARAMETERS_BY_NAME,
    AxisMode,
    AxisModes,
    BoardState,
    BootUp,
    Command,
    CommandSetpoints,
    FaultBit,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    FeedbackCurrent,
    FeedbackMotor,
    Heartbeat,
    Message,
    Nmt,
    NmtCommand,
    ParamError,
    ParamRead,
    ParamReply,
    ParamWrite,
    Sync,
)

NODE = 2
BOOT = BoardFirmware.BOOT_TIME_S
S = BoardState
CURRENT = (AxisMode.CURRENT,) * 4
WORDS = [as5040.encode(100 + a) for a in range(4)]


def board(classic: bool = False) -> BoardFirmware:
    fw = BoardFirmware(BoardIdentity(node=NODE, serial_number=0x1234, classic=classic))
    fw.power_on(0.0)
    return fw


def booted(classic: bool = False) -> BoardFirmware:
    fw = board(classic)
    fw.tick(BOOT)
    assert fw.state is S.PRE_OPERATIONAL
    return fw


def nmt(command: NmtCommand, target: int = 0) -> Nmt:
    return Nmt(node=0, command=command, target=target)


def command(seq: int, amps: float = 0.2) -> Command:
    return Command(node=NODE, seq=seq & 0xFF, modes=CURRENT, setpoints=(amps,) * 4)


def in_state(state: BoardState) -> tuple[BoardFirmware, float]:
    """A booted board brought into ``state``; returns it and the time now."""
    fw = booted()
    now = BOOT + 0.001
    if state in (S.OPERATIONAL, S.FAULT):
        fw.handle(nmt(NmtCommand.START), now)
    if state is S.STOPPED:
        fw.handle(nmt(NmtCommand.STOP), now)
    if state is S.FAULT:
        now += 0.2
        fw.tick(now)  # no command: the watchdog trips
    assert fw.state is state
    return fw, now


def float_raw(value: float) -> int:
    return int.from_bytes(struct.pack("<f", value), "little")


# ------------------------------------------------------------ boot and heartbeat


def test_boot_announces_fingerprint_then_heartbeats() -> None:
    fw = board()
    assert fw.state is S.BOOTING
    assert fw.tick(BOOT / 2) == []
    assert fw.handle(nmt(NmtCommand.START), BOOT / 2) == []  # deaf while booting
    out = fw.tick(BOOT)
    boot = out[0]
    assert isinstance(boot, BootUp)
    assert (boot.node, boot.fingerprint, boot.serial_number, boot.axis_count) == (
        NODE, codec.FINGERPRINT, 0x1234, 4)
    assert isinstance(out[1], Heartbeat) and out[1].state is S.PRE_OPERATIONAL
    beats = [m for k in range(1, 1001) for m in fw.tick(BOOT + k * 0.001)
             if isinstance(m, Heartbeat)]
    # every heartbeat_period_ms = 100 ms, board 2's offset by 7 ms from its boot
    assert [b.uptime_ms for b in beats] == pytest.approx(
        [100 * k + HEARTBEAT_STAGGER_MS for k in range(1, 10)], abs=1)
    for msg in [boot, *beats]:
        assert codec.decode(codec.encode(msg)) == msg


def test_a_state_changes_heartbeat_leaves_the_periodic_ones_where_they_were() -> None:
    """The beat that announces a new state comes at once and is extra: the periodic beats
    keep their grid (else boards started by one broadcast NMT would all beat together)."""
    fw = board()
    fw.tick(BOOT)
    beats: list[tuple[int, BoardState]] = []
    for k in range(1, 400):
        now = BOOT + k * 0.001
        out = fw.handle(nmt(NmtCommand.STOP), now) if k == 150 else []
        out += fw.tick(now)
        beats += [(k, m.state) for m in out if isinstance(m, Heartbeat)]
    grid = [100 * j + HEARTBEAT_STAGGER_MS for j in range(1, 4)]
    assert beats == [(grid[0], S.PRE_OPERATIONAL), (150, S.STOPPED),
                     (grid[1], S.STOPPED), (grid[2], S.STOPPED)]


# ------------------------------------------------------------ lifecycle table

NMT_CASES = [
    (state, cmd)
    for state in (S.PRE_OPERATIONAL, S.OPERATIONAL, S.STOPPED, S.FAULT)
    for cmd in NmtCommand
]


@pytest.mark.parametrize(("state", "cmd"), NMT_CASES,
                         ids=[f"{s.name}-{c.name}" for s, c in NMT_CASES])
def test_nmt_follows_the_lifecycle_table(state: BoardState, cmd: NmtCommand) -> None:
    fw, now = in_state(state)
    out = fw.handle(nmt(cmd), now)
    event = lifecycle.NMT_EVENTS[cmd]
    after = lifecycle.try_next(state, event)
    expected = state if after is None else after  # BOOTING is 0: no `or`
    assert fw.state is expected
    if expected is not state and event is not Event.RESET:
        assert any(isinstance(m, Heartbeat) and m.state is expected for m in out)
    if event is Event.RESET:
        assert fw.fault_word == 0
        assert isinstance(fw.tick(now + BOOT)[0], BootUp)  # boots again
    if state is S.FAULT and event is not Event.CLEAR_FAULT and event is not Event.RESET:
        assert fw.fault_word & (1 << FaultBit.WATCHDOG)  # still latched


def test_nmt_for_another_board_is_ignored() -> None:
    fw, now = in_state(S.PRE_OPERATIONAL)
    assert fw.handle(nmt(NmtCommand.START, target=NODE + 1), now) == []
    assert fw.state is S.PRE_OPERATIONAL
    fw.handle(nmt(NmtCommand.START, target=NODE), now)
    assert fw.state is S.OPERATIONAL


def test_motors_are_driven_only_when_operational() -> None:
    fw, now = in_state(S.OPERATIONAL)
    fw.handle(command(0, 0.5), now)
    assert fw.currents_out().tolist() == [0.5] * 4
    fw.handle(nmt(NmtCommand.STOP), now)
    assert fw.currents_out().tolist() == [0.0] * 4
    assert fw.handle(command(1, 0.5), now) == []
    assert fw.currents_out().tolist() == [0.0] * 4


def test_setpoints_are_clamped_to_the_current_limit() -> None:
    fw, now = in_state(S.OPERATIONAL)
    fw.handle(command(0, 2.5), now)
    limit = PARAMETERS_BY_NAME["current_limit_a"].default
    assert fw.currents_out().tolist() == [limit] * 4


# ------------------------------------------------------------ parameters


def _p(name: str) -> int:
    return PARAMETERS_BY_NAME[name].index


PARAM_CASES: list[tuple[str, BoardState, Message, ParamError]] = [
    ("unknown read", S.PRE_OPERATIONAL, ParamRead(node=NODE, index=0x7777, axis=BOARD_AXIS),
     ParamError.UNKNOWN_PARAMETER),
    ("unknown write", S.PRE_OPERATIONAL,
     ParamWrite(node=NODE, index=0x7777, axis=BOARD_AXIS, value=1), ParamError.UNKNOWN_PARAMETER),
    ("below range", S.PRE_OPERATIONAL,
     ParamWrite(node=NODE, index=_p("watchdog_timeout_ms"), axis=BOARD_AXIS, value=2),
     ParamError.OUT_OF_RANGE),
    ("above range float", S.PRE_OPERATIONAL,
     ParamWrite(node=NODE, index=_p("current_limit_a"), axis=1, value=float_raw(9.0)),
     ParamError.OUT_OF_RANGE),
    ("nan", S.PRE_OPERATIONAL,
     ParamWrite(node=NODE, index=_p("current_limit_a"), axis=1, value=0x7FC00000),
     ParamError.OUT_OF_RANGE),
    ("read only", S.PRE_OPERATIONAL,
     ParamWrite(node=NODE, index=_p("serial_number"), axis=BOARD_AXIS, value=7),
     ParamError.READ_ONLY),
    ("bad axis per-axis", S.PRE_OPERATIONAL,
     ParamRead(node=NODE, index=_p("current_limit_a"), axis=4), ParamError.BAD_AXIS),
    ("bad axis board param", S.PRE_OPERATIONAL,
     ParamRead(node=NODE, index=_p("watchdog_timeout_ms"), axis=0), ParamError.BAD_AXIS),
    ("wrong state", S.OPERATIONAL,
     ParamWrite(node=NODE, index=_p("watchdog_timeout_ms"), axis=BOARD_AXIS, value=100),
     ParamError.WRONG_STATE),
    ("write ok", S.PRE_OPERATIONAL,
     ParamWrite(node=NODE, index=_p("current_limit_a"), axis=3, value=float_raw(1.0)),
     ParamError.OK),
    ("write ok operational", S.OPERATIONAL,
     ParamWrite(node=NODE, index=_p("current_limit_a"), axis=0, value=float_raw(0.5)),
     ParamError.OK),
    ("read ok", S.STOPPED, ParamRead(node=NODE, index=_p("fingerprint"), axis=BOARD_AXIS),
     ParamError.OK),
]


@pytest.mark.parametrize(("state", "request_", "error"), [c[1:] for c in PARAM_CASES],
                         ids=[c[0] for c in PARAM_CASES])
def test_parameter_replies(state: BoardState, request_: Message, error: ParamError) -> None:
    fw, now = in_state(state)
    out = fw.handle(request_, now)
    assert len(out) == 1
    reply = out[0]
    assert isinstance(reply, ParamReply)
    assert reply.error is error
    assert (reply.index, reply.axis) == (request_.index, request_.axis)  # type: ignore[attr-defined]
    if error is ParamError.OK and isinstance(request_, ParamWrite):
        assert reply.value == request_.value
        again = fw.handle(ParamRead(node=NODE, index=request_.index, axis=request_.axis), now)
        assert again == [reply]
    if isinstance(request_, ParamRead) and error is ParamError.OK:
        assert reply.value == codec.FINGERPRINT


def test_parameters_return_to_defaults_on_reset() -> None:
    fw, now = in_state(S.PRE_OPERATIONAL)
    idx = _p("heartbeat_period_ms")
    fw.handle(ParamWrite(node=NODE, index=idx, axis=BOARD_AXIS, value=500), now)
    fw.handle(nmt(NmtCommand.RESET), now)
    fw.tick(now + BOOT)
    reply = fw.handle(ParamRead(node=NODE, index=idx, axis=BOARD_AXIS), now + BOOT)[0]
    assert isinstance(reply, ParamReply) and reply.value == 100


# ------------------------------------------------------------ watchdog


def _run_until_trip(fw: BoardFirmware, start: float, feed: list[Message]
                    ) -> tuple[float, list[Message]]:
    """Tick every 1 ms from ``start``, handling ``feed`` each tick, until FAULT (max 1 s)."""
    for k in range(1, 1000):
        now = start + k * 0.001
        for msg in feed:
            fw.handle(msg, now)
        out = fw.tick(now)
        if fw.state is S.FAULT:
            return now, out
    raise AssertionError("watchdog never tripped")


def test_watchdog_trips_within_timeout_and_stays_latched() -> None:
    fw, now = in_state(S.OPERATIONAL)
    for k in range(100):  # commands every 10 ms keep it alive for 1 s
        now += 0.010
        fw.handle(command(k), now)
        assert not fw.tick(now) or fw.state is S.OPERATIONAL
    last_command = now
    assert fw.state is S.OPERATIONAL and fw.fault_word == 0
    tripped, out = _run_until_trip(fw, now, [])
    timeout = 0.050
    assert last_command + timeout - 1e-9 <= tripped <= last_command + timeout + 0.0011
    event = next(m for m in out if isinstance(m, FaultEvent))
    assert event.bit == FaultBit.WATCHDOG and event.fault_word == 1 << FaultBit.WATCHDOG
    assert fw.currents_out().tolist() == [0.0] * 4
    # latched: commands, start and time do not clear it
    for k in range(50):
        fw.handle(command(100 + k), tripped + k * 0.01)
        fw.handle(nmt(NmtCommand.START), tripped + k * 0.01)
        fw.tick(tripped + k * 0.01)
    assert fw.state is S.FAULT and fw.fault_word & 1 << FaultBit.WATCHDOG
    assert fw.currents_out().tolist() == [0.0] * 4
    out = fw.handle(nmt(NmtCommand.CLEAR_FAULT), tripped + 1.0)
    assert fw.state is S.PRE_OPERATIONAL and fw.fault_word == 0
    assert isinstance(out[-1], Heartbeat) and out[-1].fault_word == 0


def test_watchdog_timeout_is_the_parameter() -> None:
    fw, now = in_state(S.PRE_OPERATIONAL)
    fw.handle(ParamWrite(node=NODE, index=_p("watchdog_timeout_ms"), axis=BOARD_AXIS,
                         value=20), now)
    fw.handle(nmt(NmtCommand.START), now)
    tripped, _ = _run_until_trip(fw, now, [])
    assert now + 0.020 - 1e-9 <= tripped <= now + 0.0211


@pytest.mark.parametrize("feed", [
    [ParamRead(node=NODE, index=1, axis=BOARD_AXIS)],
    [Sync(node=0, counter=1)],
    [AxisModes(node=NODE, modes=CURRENT)],
    [Command(node=NODE + 1, seq=0, modes=CURRENT, setpoints=(0.1,) * 4)],  # another board's
], ids=["param-read", "sync", "axis-modes", "other-board"])
def test_only_commands_feed_the_watchdog(feed: list[Message]) -> None:
    fw, now = in_state(S.OPERATIONAL)
    tripped, _ = _run_until_trip(fw, now, feed)
    assert tripped <= now + 0.0511


def test_classic_setpoints_feed_the_watchdog() -> None:
    fw = booted(classic=True)
    now = BOOT + 0.001
    fw.handle(nmt(NmtCommand.START), now)
    fw.handle(AxisModes(node=NODE, modes=CURRENT), now)
    for k in range(1, 500):
        fw.handle(CommandSetpoints(node=NODE, setpoints=(0.1, 0.2, 0.3, 0.4)), now + k * 0.001)
        fw.tick(now + k * 0.001)
    assert fw.state is S.OPERATIONAL
    assert fw.currents_out().tolist() == pytest.approx([0.1, 0.2, 0.3, 0.4])


def test_sequence_jump_is_a_warning() -> None:
    fw, now = in_state(S.OPERATIONAL)
    fw.handle(command(0), now)
    out = fw.handle(command(5), now)
    assert [m.bit for m in out if isinstance(m, FaultEvent)] == [FaultBit.SEQUENCE]
    assert fw.state is S.OPERATIONAL
    assert fw.handle(command(5), now) == []  # a duplicate is ignored


# ------------------------------------------------------------ feedback on SYNC


def _sample(fw: BoardFirmware, counter: int, now: float) -> list[Message]:
    return fw.sample(counter, WORDS, [10, -20, 30, 70000], [0.1, -0.2, 0.0, 0.05], now)


@pytest.mark.parametrize("state", [S.PRE_OPERATIONAL, S.OPERATIONAL])
def test_full_layout_feedback_every_sync(state: BoardState) -> None:
    fw, now = in_state(state)
    out = _sample(fw, 7, now)
    assert len(out) == 1
    fb = out[0]
    assert isinstance(fb, Feedback)
    assert fb.sync == 7 and list(fb.words) == WORDS
    assert fb.motor_counts == (10, -20, 30, 70000 - 65536)  # 16-bit wrap
    assert codec.decode(codec.encode(fb)) == fb


@pytest.mark.parametrize("native", [True, False])
def test_feedback_block_packs_what_each_board_encodes(native: bool) -> None:
    """The block of every board's feedback (compiled or numpy) holds, board by board, the
    bytes a board's own Feedback encodes: motor counters wrapped to 16 bits, currents
    clamped to the wire's +-32 A and rounded to its mA; the two packers agree on readings
    no board encodes too (NaN currents, infinities)."""
    if native and plant_native.load() is None:
        pytest.skip("no compiled kernel here (no gcc, or FO_NO_JIT=1)")
    boards, axes = 6, 4
    block = FeedbackBlock(boards, axes, native=native)
    assert (block._packer is not None) == native
    rng = np.random.default_rng(9)
    for counter in range(0, 256, 5):
        words = rng.integers(0, 0x10000, boards * axes).astype(np.uint16)
        counts = rng.integers(-200_000, 200_000, boards * axes)
        currents = rng.choice([-40.0, -32.0, -0.0105, 0.0005, 0.0015, 31.9996, 33.0],
                              boards * axes) + rng.normal(0.0, 0.5, boards * axes)
        packed = block.pack(counter, words, counts, currents)
        for b in range(boards):
            at = slice(b * axes, (b + 1) * axes)
            motor16 = [((c + 0x8000) & 0xFFFF) - 0x8000 for c in counts[at].tolist()]
            amps = [min(max(c, -32.0), 32.0) for c in currents[at].tolist()]
            expected = codec.encode(Feedback(node=b + 1, sync=counter,
                                             words=tuple(words[at].tolist()),
                                             motor_counts=tuple(motor16),
                                             currents=tuple(amps))).data
            assert packed[b * block.stride:(b + 1) * block.stride] == expected, (counter, b)
    if native:
        plain = FeedbackBlock(boards, axes, native=False)
        odd = np.array([np.nan, np.inf, -np.inf, 1e300, -1e-300, 0.0] * 4)
        words, counts = np.zeros(24, dtype=np.uint16), np.arange(24) * 0x9000
        with np.errstate(invalid="ignore"):  # numpy's cast of NaN warns
            assert block.pack(7, words, counts, odd) == plain.pack(7, words, counts, odd)


def test_no_feedback_when_stopped() -> None:
    fw, now = in_state(S.STOPPED)
    assert _sample(fw, 1, now) == []


def test_classic_layout_sends_motor_counts_every_sync_currents_every_divider() -> None:
    fw = booted(classic=True)
    now = BOOT + 0.001
    fw.handle(ParamWrite(node=NODE, index=_p("slow_divider"), axis=BOARD_AXIS, value=4), now)
    kinds = [[type(m) for m in _sample(fw, c, now + c * 0.001)] for c in range(12)]
    for c, got in enumerate(kinds):
        due = (c - NODE) % 4 == 0  # every 4th SYNC, staggered by node (schema.slow_due)
        expected = [FeedbackAngles, FeedbackMotor] + ([FeedbackCurrent] if due else [])
        assert got == expected, c
    for msg in _sample(fw, 0, now):
        record = codec.encode(msg)
        assert len(record.data) <= 8
        assert codec.decode(record) == msg


def test_invalid_encoder_words_raise_a_warning_once() -> None:
    fw, now = in_state(S.OPERATIONAL)
    bad = [WORDS[0] ^ 1, *WORDS[1:]]  # parity error on axis 0
    events = []
    for c in range(20):
        fw.handle(command(c), now + c * 0.001)
        events += [m for m in fw.sample(c, bad, [0] * 4, [0.0] * 4, now + c * 0.001)
                   if isinstance(m, FaultEvent)]
    assert [(e.bit, e.axis) for e in events] == [(FaultBit.ENCODER_INVALID, 0)]
    assert fw.state is S.OPERATIONAL  # a warning, not a stop


def test_over_current_stops_the_board() -> None:
    fw, now = in_state(S.OPERATIONAL)
    out: list[Message] = []
    for c in range(5):
        fw.handle(command(c, 1.0), now + c * 0.001)
        out += fw.sample(c, WORDS, [c] * 4, [1.0, 2.5, 0.0, 0.0], now + c * 0.001)
    events = [m for m in out if isinstance(m, FaultEvent)]
    assert [(e.bit, e.axis, e.detail) for e in events] == [(FaultBit.OVER_CURRENT, 1, 2500)]
    assert fw.state is S.FAULT


def test_brown_out_latches_after_boot() -> None:
    fw = BoardFirmware(BoardIdentity(node=NODE, serial_number=1))
    fw.power_on(0.0, brown_out=True)
    out = fw.tick(BOOT)
    assert isinstance(out[0], BootUp)
    assert any(isinstance(m, FaultEvent) and m.bit == FaultBit.BROWN_OUT for m in out)
    assert fw.state is S.FAULT


def test_powered_off_board_is_silent() -> None:
    fw, now = in_state(S.OPERATIONAL)
    fw.power_off()
    assert fw.tick(now + 1.0) == []
    assert fw.handle(nmt(NmtCommand.STOP), now) == []
    assert _sample(fw, 0, now) == []


# ------------------------------------------------------------ a cycle's commands at once


def _six_boards() -> tuple[list[BoardFirmware], np.ndarray]:
    """Six operational boards driving slices of one array, each given a first command."""
    drive = np.zeros(24)
    boards = [BoardFirmware(BoardIdentity(node=n, serial_number=n), drive=drive[4 * n - 4:4 * n])
              for n in range(1, 7)]
    for fw in boards:
        fw.power_on(0.0)
        fw.tick(BOOT)
        fw.handle(nmt(NmtCommand.START), BOOT)
        fw.handle(Command(node=fw.node, seq=0, modes=CURRENT, setpoints=(0.1,) * 4), BOOT)
    return boards, drive


def _state(boards: list[BoardFirmware], drive: np.ndarray) -> list[object]:
    return [drive.tolist()] + [(fw.setpoints, fw._cmd_seq, fw._last_command_at, fw.fault_word,
                                fw.state) for fw in boards]


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("odd", ["none", "jump", "duplicate", "clamped", "mode", "order",
                                 "stopped", "short"])
def test_steady_commands_are_each_boards_command_or_nothing(odd: str, compiled: bool) -> None:
    """``SteadyCommands.take`` (and its compiled twin, ``boards_native.steady_commands``) of
    one command per board leaves every board as handling each command does; where one
    record is not its board's steady command (a sequence jump, a duplicate, a setpoint over
    the limit, another mode, boards out of order, a stopped board, a short record) it
    declines and changes nothing, and each record's own path gives the general result."""
    fast, fast_drive = _six_boards()
    slow, slow_drive = _six_boards()
    messages = [Command(node=n, seq=1, modes=CURRENT, setpoints=(0.01 * n, -0.2, 0.3, 0.0))
                for n in range(1, 7)]
    if odd == "jump":
        messages[2] = Command(node=3, seq=5, modes=CURRENT, setpoints=(0.2,) * 4)
    if odd == "duplicate":
        messages[4] = Command(node=5, seq=0, modes=CURRENT, setpoints=(0.2,) * 4)
    if odd == "clamped":
        messages[1] = Command(node=2, seq=1, modes=CURRENT, setpoints=(9.0, 0.0, 0.0, 0.0))
    if odd == "mode":
        messages[0] = Command(node=1, seq=1, modes=(AxisMode.OFF, *CURRENT[1:]),
                              setpoints=(0.2,) * 4)
    if odd == "order":
        messages[0], messages[1] = messages[1], messages[0]
    if odd == "stopped":
        for boards in (fast, slow):
            boards[3].handle(nmt(NmtCommand.STOP), BOOT)
    frames = [(BOOT + 0.001 + 1e-5 * k, codec.encode(m), None) for k, m in enumerate(messages)]
    dropped = None
    if odd == "short":  # does not decode: the module counts it and drops it
        dropped = Record(frames[5][1].can_id, frames[5][1].data[:-2])
        frames[5] = (frames[5][0], dropped, None)
    take = boards_native.steady_commands(fast, fast_drive) if compiled \
        else SteadyCommands(fast, fast_drive).take
    if take is None:
        pytest.skip("no compiled boards' paths here (no gcc, or FO_NO_JIT=1)")
    before = _state(fast, fast_drive)
    taken = take(frames)
    assert taken is (odd == "none")
    if not taken:
        assert _state(fast, fast_drive) == before
        for when, record, _ in frames:
            fw = fast[(record.can_id & 0x7F) - 1]
            if record != dropped and not fw.take_command(record.data, when):
                fw.handle(codec.decode(record), when)
    for when, record, _ in frames:
        if record != dropped:
            slow[(record.can_id & 0x7F) - 1].handle(codec.decode(record), when)
    assert _state(fast, fast_drive) == _state(slow, slow_drive)
