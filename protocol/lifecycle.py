"""The board lifecycle: one transition table, run by the emulated firmware and the host.

How it works: a board is in one :class:`~protocol.schema.BoardState`; an
:class:`Event` moves it along :data:`TRANSITIONS`. Motors may be powered
only in OPERATIONAL; a fault latches (FAULT) until an explicit CLEAR_FAULT,
which leads to PRE_OPERATIONAL, never straight back to motion. Reset leads
to BOOTING from anywhere. An event with no entry for the current state is
not allowed: :func:`next_state` raises, :func:`try_next` returns None.

    BOOTING --boot_done--> PRE_OPERATIONAL --start--> OPERATIONAL
    PRE_OPERATIONAL/OPERATIONAL --stop--> STOPPED --start--> OPERATIONAL
    OPERATIONAL/STOPPED --enter_pre_operational--> PRE_OPERATIONAL
    PRE_OPERATIONAL/OPERATIONAL/STOPPED --fault--> FAULT --clear_fault--> PRE_OPERATIONAL
    any --reset--> BOOTING
"""

from __future__ import annotations

import enum
from typing import Final

from protocol.errors import LocalProtocolError
from protocol.schema import BoardState, NmtCommand


class Event(enum.Enum):
    """What moves a board between states."""

    BOOT_DONE = "boot_done"
    START = "start"
    STOP = "stop"
    ENTER_PRE_OPERATIONAL = "enter_pre_operational"
    FAULT = "fault"
    CLEAR_FAULT = "clear_fault"
    RESET = "reset"


S = BoardState
TRANSITIONS: Final[dict[tuple[BoardState, Event], BoardState]] = {
    (S.BOOTING, Event.BOOT_DONE): S.PRE_OPERATIONAL,
    (S.PRE_OPERATIONAL, Event.START): S.OPERATIONAL,
    (S.STOPPED, Event.START): S.OPERATIONAL,
    (S.OPERATIONAL, Event.START): S.OPERATIONAL,
    (S.PRE_OPERATIONAL, Event.STOP): S.STOPPED,
    (S.OPERATIONAL, Event.STOP): S.STOPPED,
    (S.STOPPED, Event.STOP): S.STOPPED,
    (S.PRE_OPERATIONAL, Event.ENTER_PRE_OPERATIONAL): S.PRE_OPERATIONAL,
    (S.OPERATIONAL, Event.ENTER_PRE_OPERATIONAL): S.PRE_OPERATIONAL,
    (S.STOPPED, Event.ENTER_PRE_OPERATIONAL): S.PRE_OPERATIONAL,
    (S.PRE_OPERATIONAL, Event.FAULT): S.FAULT,
    (S.OPERATIONAL, Event.FAULT): S.FAULT,
    (S.STOPPED, Event.FAULT): S.FAULT,
    (S.FAULT, Event.FAULT): S.FAULT,
    (S.FAULT, Event.CLEAR_FAULT): S.PRE_OPERATIONAL,
    **{(state, Event.RESET): S.BOOTING for state in BoardState},
}

#: the event each NMT command raises.
NMT_EVENTS: Final[dict[NmtCommand, Event]] = {
    NmtCommand.START: Event.START,
    NmtCommand.STOP: Event.STOP,
    NmtCommand.ENTER_PRE_OPERATIONAL: Event.ENTER_PRE_OPERATIONAL,
    NmtCommand.RESET: Event.RESET,
    NmtCommand.CLEAR_FAULT: Event.CLEAR_FAULT,
}


def try_next(state: BoardState, event: Event) -> BoardState | None:
    """The state after ``event``, or None when the table does not allow it."""
    return TRANSITIONS.get((state, event))


def next_state(state: BoardState, event: Event) -> BoardState:
    """The state after ``event``; LocalProtocolError when the table does not allow it."""
    after = TRANSITIONS.get((state, event))
    if after is None:
        raise LocalProtocolError(f"{event.value} is not allowed in state {state.name}")
    return after


def motors_allowed(state: BoardState) -> bool:
    """Whether a board in ``state`` may power its motors."""
    return state is BoardState.OPERATIONAL
