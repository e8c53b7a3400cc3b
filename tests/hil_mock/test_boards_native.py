"""The compiled supervision of all boards against the boards' own (Python) supervision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil_mock import boards_native
from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.plant import Sample
from protocol import as5040, codec
from protocol.codec import param_to_raw
from protocol.ids import Record
from protocol.schema import (
    PARAMETERS_BY_NAME,
    AxisMode,
    AxisModes,
    BoardState,
    Command,
    CommandReference,
    CommandSetpoints,
    FaultBit,
    FaultEvent,
    Message,
    Nmt,
    NmtCommand,
    ParamWrite,
)

pytestmark = pytest.mark.skipif(boards_native.load() is None,
                                reason="no compiled supervision here (no gcc, or FO_NO_JIT=1)")

BOARDS, AXES = 6, 4
VALID = [as5040.encode(a) for a in range(0, 1024, 7)]
LIMIT = PARAMETERS_BY_NAME["current_limit_a"]
STUCK_MS = PARAMETERS_BY_NAME["stuck_timeout_ms"]


def _module(link: LinkKind, compiled: bool) -> tuple[MotorModule, list[tuple[float, Record]]]:
    """A module whose boards' answers are collected (no plant, no bus: the readings are the
    test's), every board booted and started."""
    module = MotorModule(ModuleConfig(boards=BOARDS, axes=AXES, link=link))
    if not compiled:
        module._supervise = None
    sent: list[tuple[float, Record]] = []
    module._emit_records = lambda records, ready: sent.extend(  # type: ignore[method-assign]
        (ready, r) for r in records)
    for board in module.boards:
        board.tick(0.03)
        board.handle(Nmt(node=0, command=NmtCommand.START, target=0), 0.03)
    return module, sent


def _state(module: MotorModule) -> str:
    return repr([(b.state, b.fault_word, b.setpoints, b.modes, b._last_motor, b._swing_lo,
                  b._swing_hi, b._stuck_since, b._over_current, b._invalid_run,
                  b._invalid_any, b._supervising, b.drive.tolist()) for b in module.boards])


def _messages(rng: np.random.Generator, k: int) -> list[tuple[int, Message]]:
    """What the boards hear before SYNC ``k``: mostly a command per board (setpoints that
    hold for a while, wander or swing, now and then an axis off or a setpoint at the
    limit), sometimes a limit or stuck timeout changed, a board stopped, reset or cleared."""
    out: list[tuple[int, Message]] = []
    for node in range(1, BOARDS + 1):
        if rng.random() < 0.9:
            base = [0.2, -0.1, 0.06, 0.3][(k // 97 + node) % 4]
            holding = (k // 50 + node) % 3 == 0  # the same setpoints for 50 SYNCs
            sp = [base + (0.0 if holding or rng.random() < 0.5 else rng.normal(0.0, 0.03))
                  for _ in range(AXES)]
            if rng.random() < 0.02:
                sp[int(rng.integers(AXES))] = float(rng.choice([0.0, 0.01, 1.5, -3.0]))
            modes = [AxisMode.CURRENT] * AXES
            if rng.random() < 0.01:
                modes[int(rng.integers(AXES))] = AxisMode.OFF
            out.append((node, Command(node=node, seq=k & 0xFF, modes=tuple(modes),
                                      setpoints=tuple(sp))))
        r = rng.random()
        axis = int(rng.integers(AXES))
        if r < 0.004:
            value = float(rng.choice([0.0, 0.25, 0.5, 1.0]))
            out.append((node, ParamWrite(node=node, index=LIMIT.index, axis=axis,
                                         value=param_to_raw(LIMIT, value))))
        elif r < 0.008:
            out.append((node, ParamWrite(node=node, index=STUCK_MS.index, axis=axis,
                                         value=int(rng.choice([10, 30, 200])))))
        elif r < 0.011:
            command = rng.choice([NmtCommand.STOP, NmtCommand.START, NmtCommand.CLEAR_FAULT,
                                  NmtCommand.RESET])
            out.append((node, Nmt(node=0, command=command, target=node)))
        elif r < 0.012:
            out.append((node, Nmt(node=0, command=NmtCommand.START, target=node)))
    return out


def _same_answer(compiled: MotorModule, python: MotorModule,
                 sent_c: list[tuple[float, Record]], sent_p: list[tuple[float, Record]],
                 k: int) -> set[FaultBit]:
    """The compiled and the Python module sent the same frames at SYNC ``k`` and are in
    the same state; the fault bits the frames raised (the sent lists emptied)."""
    assert sent_c == sent_p, k
    bits = {codec.decode(r).bit for _, r in sent_c  # type: ignore[attr-defined]
            if r.can_id >> 7 == FaultEvent.FUNCTION}
    sent_c.clear()
    sent_p.clear()
    assert _state(compiled) == _state(python), k
    return bits


def _readings(rng: np.random.Generator, k: int, counts: np.ndarray,
              module: MotorModule) -> Sample:
    """One SYNC's readings: motors that turn or stand still (seized), magnets lost for a
    while on some axes, currents near the setpoints, near or over a limit."""
    n = BOARDS * AXES
    moving = rng.random(n) < (0.2 if (k // 150) % 2 else 0.9)
    counts = counts + moving * rng.integers(-3, 4, n)
    words = np.array(rng.choice(VALID, n), dtype=np.uint16)
    lost = ((np.arange(n) + k // 40) % 11 == 0) & (rng.random(n) < 0.9) & (k // 200 % 3 == 0)
    words[lost] ^= 0x0001  # parity broken
    drive = module._currents
    currents = drive + rng.normal(0.0, 0.005, n)
    spikes = rng.random(n) < 0.01
    currents[spikes] = rng.choice([1.3, -1.3, 0.85, 4.0], int(spikes.sum()))
    return Sample(words, counts.astype(np.int64), np.round(currents, 3))


@pytest.mark.parametrize("link", [LinkKind.SERIAL, LinkKind.CLASSIC])
def test_compiled_supervision_answers_as_the_boards_do(link: LinkKind) -> None:
    """Two modules hear the same commands, parameter changes and lifecycle moves and see the
    same readings (seized motors, lost magnets, currents near and over the limits) for 3000
    SYNCs; one supervises in C, one board by board in Python: the same records at the same
    times after every SYNC, the same board state, and the faults do happen."""
    rng = np.random.default_rng(5)
    compiled, sent_c = _module(link, True)
    python, sent_p = _module(link, False)
    counts = np.zeros(BOARDS * AXES, dtype=np.int64)
    bits: set[int] = set()
    results: list[str] = []
    supervise = compiled._supervise
    assert supervise is not None

    def counted(*args: object) -> boards_native.Found:
        found = supervise(*args)  # type: ignore[arg-type]
        results.append(type(found).__name__)
        return found

    compiled._supervise = counted  # type: ignore[assignment]
    for k in range(3000):
        now = 0.04 + k * 1e-3
        for node, message in _messages(rng, k):
            assert compiled.board(node).handle(message, now) == \
                python.board(node).handle(message, now)
        if k % 500 == 250:
            compiled.board(2).power_off()
            python.board(2).power_off()
        elif k % 500 == 300:
            compiled.board(2).power_on(now)
            python.board(2).power_on(now)
        for module in (compiled, python):
            for board in module.boards:
                board.tick(now)
        sample = _readings(rng, k, counts, compiled)
        counts = sample.motor_counts
        for module in (compiled, python):
            block = module._feedback_block
            packed = None if block is None else block.pack(
                k & 0xFF, sample.as5040_word, sample.motor_counts, sample.current_A)
            module._boards_answer(k & 0xFF, now, sample, packed)
        bits |= _same_answer(compiled, python, sent_c, sent_p, k)
    assert {FaultBit.ENCODER_INVALID, FaultBit.OVER_CURRENT, FaultBit.MOTOR_STUCK} <= bits
    # the compiled call took the SYNCs (a quiet SYNC needs none): quiet ones, ones with a
    # fault or a board not answering, and declined none
    assert results.count("NoneType") > 100 and results.count("list") > 100, results
    assert "bool" not in results


def test_compiled_supervision_declines_what_it_does_not_take() -> None:
    """A board state the Python code does not make from the wire (a NaN setpoint from a
    message made in-process), an integer time or a non-finite current: the compiled call
    declines (False) and changes nothing, so the module supervises that SYNC in Python."""
    module, _ = _module(LinkKind.SERIAL, True)
    supervise = module._supervise
    assert supervise is not None
    words = np.array(VALID[:BOARDS * AXES], dtype=np.uint16)
    counts = np.arange(BOARDS * AXES, dtype=np.int64)
    currents = np.full(BOARDS * AXES, 0.1)
    assert supervise(words, counts, currents, 0.05) is None  # all answered, nothing raised
    assert [b._last_motor for b in module.boards] == counts.reshape(BOARDS, AXES).tolist()
    held = module.board(1)._last_motor  # a list someone holds is replaced, not changed
    assert supervise(words, counts + 2, currents, 0.051) is None
    assert held == counts[:AXES].tolist()
    assert module.board(1)._last_motor == [c + 2 for c in held]
    before = _state(module)
    odd = currents.copy()
    odd[3] = np.inf
    assert supervise(words, counts + 1, currents, 1) is False
    assert supervise(words, counts + 1, odd, 0.06) is False
    assert _state(module) == before
    module.board(3).handle(Command(node=3, seq=1, modes=(AxisMode.CURRENT,) * AXES,
                                   setpoints=(float("nan"), 0.1, 0.1, 0.1)), 0.06)
    before = _state(module)
    assert supervise(words, counts + 1, currents, 0.06) is False
    assert _state(module) == before


def test_compiled_supervision_treats_position_axes_as_the_boards_do() -> None:
    """Classic CAN's board loop: axes in POSITION mode (their setpoints the feed-forward,
    references coming in turn) mixed with CURRENT and OFF axes, motors seized or turning,
    currents near and over the limits: the C and the Python supervision give the same
    records and board state (a POSITION axis opens no stuck window: MOTOR_STUCK watches
    CURRENT axes only) and the faults do happen."""
    rng = np.random.default_rng(11)
    compiled, sent_c = _module(LinkKind.CLASSIC, True)
    python, sent_p = _module(LinkKind.CLASSIC, False)
    counts = np.zeros(BOARDS * AXES, dtype=np.int64)
    bits: set[int] = set()
    in_position = 0
    choices = (AxisMode.POSITION, AxisMode.POSITION, AxisMode.CURRENT, AxisMode.OFF)
    supervise = compiled._supervise
    assert supervise is not None
    declined = 0

    def counted(*args: object) -> boards_native.Found:
        nonlocal declined
        found = supervise(*args)  # type: ignore[arg-type]
        declined += found is False
        return found

    compiled._supervise = counted  # type: ignore[assignment]
    for k in range(2000):
        now = 0.04 + k * 1e-3
        messages: list[tuple[int, Message]] = []
        for node in range(1, BOARDS + 1):
            if k % 300 == 0 or rng.random() < 0.002:
                modes = tuple(choices[int(i)] for i in rng.integers(len(choices), size=AXES))
                messages.append((node, AxisModes(node=node, modes=modes)))
            if (k + node) % 2:
                messages.append((node, CommandReference(node=node, references=tuple(
                    float(r) for r in rng.uniform(0.0, 1023.0, AXES).round(2)))))
            else:
                base = [0.2, -0.1, 0.06, 0.3][(k // 97 + node) % 4]
                sp = [base + (0.0 if (k // 50 + node) % 3 == 0 else rng.normal(0.0, 0.03))
                      for _ in range(AXES)]
                messages.append((node, CommandSetpoints(node=node, setpoints=tuple(sp))))
            if k == 400 and node == 4:  # its noise is over-current from now on
                messages.append((node, ParamWrite(node=node, index=LIMIT.index, axis=2,
                                                  value=param_to_raw(LIMIT, 0.0))))
            if rng.random() < 0.003:
                messages.append((node, Nmt(node=0, command=NmtCommand.CLEAR_FAULT, target=node)))
                messages.append((node, Nmt(node=0, command=NmtCommand.START, target=node)))
        for node, message in messages:
            assert compiled.board(node).handle(message, now) == \
                python.board(node).handle(message, now)
        for module in (compiled, python):
            for board in module.boards:
                board.tick(now)
        in_position += sum(b.modes.count(int(AxisMode.POSITION)) for b in compiled.boards)
        sample = _readings(rng, k, counts, compiled)
        counts = sample.motor_counts
        for module in (compiled, python):
            module._boards_answer(k & 0xFF, now, sample, None)
        bits |= _same_answer(compiled, python, sent_c, sent_p, k)
    assert in_position > 2000 * BOARDS  # a POSITION axis on most boards most of the time
    assert declined == 0  # the compiled call took every SYNC
    assert {FaultBit.ENCODER_INVALID, FaultBit.OVER_CURRENT} <= bits, bits


def test_compiled_timers_say_whether_any_boards_tick_would_act() -> None:
    """``timers(boards)(now)`` is True exactly when some board's ``tick(now)`` returns a
    message or changes its state, over random boards: unpowered, booting before and at
    their boot, operational near the watchdog's timeout, heartbeats just before, at and
    after their instant; True too where a value is not of the kinds the Python makes."""
    rng = np.random.default_rng(9)
    module = MotorModule(ModuleConfig(boards=3))
    due = boards_native.timers(module.boards)
    assert due is not None
    seen = {True: 0, False: 0}
    for _ in range(3000):
        now = float(rng.uniform(0.0, 2.0))
        for board in module.boards:
            board.powered = bool(rng.random() < 0.9)
            board.state = rng.choice([BoardState.BOOTING, BoardState.PRE_OPERATIONAL,
                                      BoardState.OPERATIONAL, BoardState.STOPPED,
                                      BoardState.FAULT])
            board._boot_done_at = now + float(rng.choice([-1e-3, 0.0, 1e-3, 0.02]))
            board._last_command_at = now - float(rng.choice([0.0, 0.01, 0.05, 0.0501]))
            board._next_heartbeat = now + float(rng.choice([-1e-3, -1e-10, 0.0, 1e-10,
                                                            2e-9, 1e-3]))
        before = _timer_state(module)
        expected = [board.tick(now) for board in module.boards]
        acted = any(expected) or _timer_state(module) != before
        for board, snapshot in zip(module.boards, before, strict=True):  # undo the ticks
            (board.state, board.fault_word, board._booted_at, board._next_heartbeat) = snapshot
        assert due(now) is acted
        seen[acted] += 1
    assert min(seen.values()) > 100
    for board in module.boards:  # nothing due at 0.5 s ...
        board.powered, board.state = True, BoardState.PRE_OPERATIONAL
        board._next_heartbeat = 0.6
    assert due(0.5) is False
    module.boards[1]._next_heartbeat = 1  # ... an int: not a kind it reads, the Python runs
    assert due(0.5) is True


def _timer_state(module: MotorModule) -> list[tuple[object, ...]]:
    return [(b.state, b.fault_word, b._booted_at, b._next_heartbeat) for b in module.boards]


def test_compiled_quiet_limit_is_the_boards_smallest() -> None:
    """``quiet_limit(boards)()`` is the module's smallest ``BoardFirmware.quiet_limit()`` over
    random boards: states, power, invalid runs, supervision timers, setpoint lists equal to
    their swing window's or not (the same list, equal floats, a NaN in the same object or
    not), limits; -1.0 where a value is not of the kinds it reads (the general path then)."""
    rng = np.random.default_rng(13)
    module = MotorModule(ModuleConfig(boards=3))
    limit = boards_native.quiet_limit(module.boards)
    assert limit is not None
    seen = {True: 0, False: 0}
    for _ in range(3000):
        for board in module.boards:
            p = rng.random(5)
            board.state = BoardState.OPERATIONAL if p[0] < 0.9 else BoardState.STOPPED
            board.powered = bool(p[1] < 0.95)
            board._invalid_any = bool(p[2] < 0.05)
            board._supervising = bool(p[3] < 0.05)
            sp = [float(v) for v in rng.choice([0.1, 0.2, -0.05], board.n_axes)]
            if rng.random() < 0.05:
                sp[1] = math.nan
            board.setpoints = sp
            r = rng.random()
            board._swing_lo = sp if r < 0.4 else list(sp) if r < 0.8 else [v + 0.01 for v in sp]
            board._swing_hi = sp if rng.random() < 0.5 else list(sp)
            board._limit_min = float(rng.choice([1.0, 0.5, 0.25]))
        expected = module._boards_quiet_limit()
        assert limit() == expected
        seen[expected > 0] += 1
    assert min(seen.values()) > 300
    for board in module.boards:
        board.state, board.powered, board._invalid_any, board._supervising = (
            BoardState.OPERATIONAL, True, False, False)
        board._swing_lo = board._swing_hi = board.setpoints = [1.0] * board.n_axes
        board._limit_min = 1.0
    module.boards[1]._limit_min = 0.25
    assert limit() == module._boards_quiet_limit() == 0.25
    module.boards[2]._swing_lo = [1.0, 1.0, 1.0, 1]  # equal for Python, but an int: not a
    assert module._boards_quiet_limit() == 0.25 and limit() == -1.0  # kind it reads
