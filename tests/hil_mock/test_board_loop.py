"""The board loop (classic CAN, POSITION mode): the firmware's own PD law at its physics
tick, its bumpless entry, its clamp, the watchdog and faults that stop it."""

from __future__ import annotations

import pytest

from hil_mock.firmware import REFERENCE_SLOPE_MAX_AGE_S, BoardFirmware, BoardIdentity
from protocol import as5040, codec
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
    Nmt,
    NmtCommand,
    ParamWrite,
)

NODE = 3
T0 = BoardFirmware.BOOT_TIME_S + 0.001
POSITION = (AxisMode.POSITION,) * 4
KP = 0.01  # A per count
KD = 1e-4  # A per motor count/s
LIMIT = 0.3


def _write(fw: BoardFirmware, name: str, value: float, now: float) -> None:
    param = PARAMETERS_BY_NAME[name]
    for axis in range(4):
        (reply,) = fw.handle(ParamWrite(node=NODE, index=param.index, axis=axis,
                                        value=codec.param_to_raw(param, value)), now)
        assert reply.error == 0, name


def operational(*, kd: float = 0.0, tf: float = 0.0, classic: bool = True) -> BoardFirmware:
    fw = BoardFirmware(BoardIdentity(node=NODE, serial_number=7, classic=classic))
    fw.power_on(0.0)
    fw.tick(BoardFirmware.BOOT_TIME_S)
    for name, value in (("position_kp_a_per_count", KP), ("position_kd_a_s_per_count", kd),
                        ("position_filter_s", tf), ("position_current_max_a", LIMIT)):
        _write(fw, name, value, T0)
    fw.handle(Nmt(node=0, command=NmtCommand.START, target=0), T0)
    assert fw.state is BoardState.OPERATIONAL
    return fw


def words(*counts: int, valid: bool = True) -> list[int]:
    return [as5040.encode(c, cof=not valid) for c in counts]


def test_the_loop_drives_feedforward_plus_p_within_its_clamp() -> None:
    fw = operational()
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0)
    fw.handle(CommandSetpoints(node=NODE, setpoints=(0.05, 0.05, -0.05, 0.0)), T0)
    fw.handle(CommandReference(node=NODE, references=(110.5, 90.5, 100.5, 1020.0)), T0)
    fw.position_tick(words(100, 100, 100, 3), [0] * 4, T0 + 0.001)
    # e = ref - (count + 0.5): +10, -10, 0 and the wrap 1020 - 3.5 -> -7.5 counts
    assert fw.currents_out().tolist() == pytest.approx([0.15, -0.05, -0.05, -0.075])
    fw.position_tick(words(0, 200, 100, 3), [0] * 4, T0 + 0.002)  # far off: the clamp
    assert fw.currents_out().tolist() == pytest.approx([LIMIT, -LIMIT, -0.05, -0.075])


def test_entering_position_mode_holds_the_current_until_a_reference() -> None:
    fw = operational()
    fw.handle(AxisModes(node=NODE, modes=(AxisMode.CURRENT,) * 4), T0)
    fw.handle(CommandSetpoints(node=NODE, setpoints=(0.2, -0.1, 0.0, 0.1)), T0)
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0 + 0.001)
    fw.position_tick(words(100, 100, 100, 100), [0] * 4, T0 + 0.002)
    assert fw.currents_out().tolist() == pytest.approx([0.2, -0.1, 0.0, 0.1])  # bumpless
    fw.handle(CommandReference(node=NODE, references=(100.5,) * 4), T0 + 0.002)
    fw.position_tick(words(100, 100, 100, 101), [0] * 4, T0 + 0.003)
    # now ff (the last setpoints) + kp e
    assert fw.currents_out().tolist() == pytest.approx([0.2, -0.1, 0.0, 0.1 - KP])


def test_an_invalid_word_holds_the_last_reading() -> None:
    fw = operational()
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0)
    fw.handle(CommandSetpoints(node=NODE, setpoints=(0.0,) * 4), T0)
    fw.handle(CommandReference(node=NODE, references=(105.5,) * 4), T0)
    fw.position_tick(words(100, 100, 100, 100), [0] * 4, T0 + 0.001)
    fw.position_tick(words(300, 300, 300, 300, valid=False), [0] * 4, T0 + 0.002)
    assert fw.currents_out().tolist() == pytest.approx([5 * KP] * 4)


def test_the_reference_is_extrapolated_at_its_slope_for_a_while() -> None:
    fw = operational()
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0)
    fw.handle(CommandSetpoints(node=NODE, setpoints=(0.0,) * 4), T0)
    fw.handle(CommandReference(node=NODE, references=(100.5,) * 4), T0)
    fw.handle(CommandReference(node=NODE, references=(103.5,) * 4), T0 + 0.003)  # 1 count/ms
    fw.position_tick(words(103, 103, 103, 103), [0] * 4, T0 + 0.004)
    assert fw.currents_out().tolist() == pytest.approx([KP] * 4)  # r = 104.5
    late = T0 + 0.003 + 2 * REFERENCE_SLOPE_MAX_AGE_S  # no further than the limit
    fw.position_tick(words(103, 103, 103, 103), [0] * 4, late)
    assert fw.currents_out().tolist() == pytest.approx(
        [KP * REFERENCE_SLOPE_MAX_AGE_S * 1000.0] * 4)


def test_the_d_term_acts_on_the_motor_encoders_filtered_velocity() -> None:
    fw = operational(kd=KD)
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0)
    fw.handle(CommandSetpoints(node=NODE, setpoints=(0.0,) * 4), T0)
    fw.handle(CommandReference(node=NODE, references=(100.5,) * 4), T0)
    fw.position_tick(words(100, 100, 100, 100), [0, 0, 0, 0], T0 + 0.001)
    assert fw.currents_out().tolist() == pytest.approx([0.0] * 4)  # no kick at the start
    fw.position_tick(words(100, 100, 100, 100), [1, -1, 0, 0], T0 + 0.002)
    # one count in 1 ms, unfiltered (tf 0): 1000 counts/s
    assert fw.currents_out().tolist() == pytest.approx([-0.1, 0.1, 0.0, 0.0])


def test_the_references_feed_the_watchdog_and_a_trip_stops_the_loop() -> None:
    fw = operational()
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0)
    fw.handle(CommandSetpoints(node=NODE, setpoints=(0.1,) * 4), T0)
    now = T0
    for _ in range(100):  # 0.3 s of references only
        now += 0.003
        fw.handle(CommandReference(node=NODE, references=(100.5,) * 4), now)
        fw.position_tick(words(100, 100, 100, 100), [0] * 4, now)
        assert not fw.tick(now) or fw.state is BoardState.OPERATIONAL
    assert fw.state is BoardState.OPERATIONAL
    assert fw.currents_out().tolist() == pytest.approx([0.1] * 4)
    out = fw.tick(now + 0.06)  # nothing for 60 ms: the watchdog
    assert any(isinstance(m, FaultEvent) and m.bit == FaultBit.WATCHDOG for m in out)
    assert fw.state is BoardState.FAULT and not fw.position_axes
    fw.position_tick(words(0, 0, 0, 0), [0] * 4, now + 0.061)
    assert fw.currents_out().tolist() == [0.0] * 4
    fw.handle(CommandReference(node=NODE, references=(0.0,) * 4), now + 0.062)
    fw.position_tick(words(0, 0, 0, 0), [0] * 4, now + 0.063)
    assert fw.currents_out().tolist() == [0.0] * 4  # latched: nothing drives


def test_off_mode_stops_the_loop() -> None:
    fw = operational()
    fw.handle(AxisModes(node=NODE, modes=POSITION), T0)
    fw.handle(CommandReference(node=NODE, references=(110.5,) * 4), T0)
    fw.position_tick(words(100, 100, 100, 100), [0] * 4, T0 + 0.001)
    assert fw.currents_out().tolist() == pytest.approx([10 * KP] * 4)
    fw.handle(AxisModes(node=NODE, modes=(AxisMode.OFF, *POSITION[1:])), T0 + 0.002)
    fw.position_tick(words(100, 100, 100, 100), [0] * 4, T0 + 0.003)
    assert fw.currents_out().tolist() == pytest.approx([0.0] + [10 * KP] * 3)


def test_position_mode_is_refused_on_the_full_layout() -> None:
    fw = operational(classic=False)
    out = fw.handle(Command(node=NODE, seq=0, modes=POSITION, setpoints=(0.1,) * 4), T0)
    assert [m.bit for m in out if isinstance(m, FaultEvent)] == [FaultBit.COMMAND_INVALID]
    assert fw.modes == [int(AxisMode.OFF)] * 4 and not fw.position_axes
    assert fw.currents_out().tolist() == [0.0] * 4
