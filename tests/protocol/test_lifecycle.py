"""The board lifecycle transition table."""

from __future__ import annotations

import pytest

from protocol import lifecycle
from protocol.errors import LocalProtocolError
from protocol.lifecycle import Event
from protocol.schema import BoardState as S
from protocol.schema import NmtCommand

CASES = [
    (S.BOOTING, Event.BOOT_DONE, S.PRE_OPERATIONAL),
    (S.PRE_OPERATIONAL, Event.START, S.OPERATIONAL),
    (S.OPERATIONAL, Event.STOP, S.STOPPED),
    (S.STOPPED, Event.START, S.OPERATIONAL),
    (S.OPERATIONAL, Event.FAULT, S.FAULT),
    (S.FAULT, Event.CLEAR_FAULT, S.PRE_OPERATIONAL),
    (S.FAULT, Event.RESET, S.BOOTING),
    (S.OPERATIONAL, Event.RESET, S.BOOTING),
]
REFUSED = [
    (S.FAULT, Event.START),  # a latched fault needs an explicit clear first
    (S.BOOTING, Event.START),
    (S.OPERATIONAL, Event.CLEAR_FAULT),
    (S.PRE_OPERATIONAL, Event.BOOT_DONE),
]


@pytest.mark.parametrize(("state", "event", "after"), CASES)
def test_allowed(state: S, event: Event, after: S) -> None:
    assert lifecycle.next_state(state, event) is after


@pytest.mark.parametrize(("state", "event"), REFUSED)
def test_refused(state: S, event: Event) -> None:
    assert lifecycle.try_next(state, event) is None
    with pytest.raises(LocalProtocolError):
        lifecycle.next_state(state, event)


def test_no_path_from_fault_to_motion_without_clear() -> None:
    for event in Event:
        after = lifecycle.try_next(S.FAULT, event)
        assert after is None or not lifecycle.motors_allowed(after)


def test_every_nmt_command_maps_to_an_event() -> None:
    assert set(lifecycle.NMT_EVENTS) == set(NmtCommand)


def test_every_fault_bit_is_either_stopping_or_a_warning() -> None:
    from protocol.schema import STOPPING_FAULTS, WARNING_FAULTS, FaultBit

    assert frozenset(FaultBit) == STOPPING_FAULTS | WARNING_FAULTS
    assert not STOPPING_FAULTS & WARNING_FAULTS
    assert {FaultBit.SEQUENCE, FaultBit.COMMAND_INVALID, FaultBit.ENCODER_INVALID} == WARNING_FAULTS
