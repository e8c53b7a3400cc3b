"""The daemon's state machine: one transition table, pure (no I/O, no clock).

How it works: the daemon is in one :class:`State`; an :class:`Event` moves it
along :data:`TRANSITIONS`. Motors may carry current only in ENABLED. A fault
(from the loop's safety checks or a board) latches FAULT; an e-stop latches
ESTOP from anywhere. Both are left only by an explicit CLEAR_FAULT, which
leads back to CHECKING (boards and calibration re-checked), then IDLE with
the motors off: nothing in the table leads to ENABLED except ENABLE from
IDLE, and only a client sends ENABLE, so the daemon never re-enables on its
own. SHUTDOWN (SIGTERM) ends everything in STOPPED. An event with no entry
for the current state is refused: :func:`next_state` raises
:class:`TransitionRefused`, :func:`try_next` returns None.

    CONNECTING --link_up--> CHECKING --check_ok--> IDLE --enable--> ENABLED
    ENABLED --disable--> IDLE
    CHECKING/IDLE --link_lost--> CONNECTING          (motors already off)
    CHECKING --check_failed--> FAULT
    CONNECTING/CHECKING/IDLE/ENABLED --fault--> FAULT   (ENABLED --link_lost--> FAULT)
    any but STOPPED --estop--> ESTOP
    FAULT/ESTOP --clear_fault--> CHECKING
    any --shutdown--> STOPPED

:class:`StateMachine` wraps the table with the current state, the reason of
the last transition and a log line per transition (``logging``, logger
``fo.daemon.state``).
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Final

from fo_firmware_host.errors import HostError

log = logging.getLogger("fo.daemon.state")


class State(enum.Enum):
    """What the daemon is doing."""

    CONNECTING = "connecting"
    """Opening the link; retried until it comes up."""
    CHECKING = "checking"
    """Boards present, schema fingerprints, calibration matches the module's serials."""
    IDLE = "idle"
    """Checked; motors off (0 A, cables at pretension)."""
    ENABLED = "enabled"
    """The control loop drives the motors (holding or moving)."""
    FAULT = "fault"
    """Motors off after a fault; latched until clear-fault."""
    ESTOP = "estop"
    """Motors off after an e-stop; latched until clear-fault."""
    STOPPED = "stopped"
    """Shut down (terminal): motors off, telemetry flushed."""


class Event(enum.Enum):
    """What moves the daemon between states."""

    LINK_UP = "link_up"
    LINK_LOST = "link_lost"
    CHECK_OK = "check_ok"
    CHECK_FAILED = "check_failed"
    ENABLE = "enable"
    DISABLE = "disable"
    FAULT = "fault"
    ESTOP = "estop"
    CLEAR_FAULT = "clear_fault"
    SHUTDOWN = "shutdown"


class FaultFlag(enum.IntFlag):
    """Why the daemon faulted (the telemetry ``faults`` word; several may be set)."""

    NONE = 0
    LINK_LOST = 1
    """The port or bus went away (or no SYNC arrived)."""
    BOARD_SILENT = 2
    """A board missed ``silent_board_cycles`` cycles in a row, or went offline."""
    BOARD_FAULT = 4
    """A board latched a fault (its own fault word is recorded too)."""
    ENCODER_INVALID = 8
    """An axis had too many invalid AS5040 samples in a row."""
    OVER_TENSION = 16
    """A tension command sat on the envelope for too long."""
    OVERRUN = 32
    """``late_fault_cycles`` late cycles in a row."""
    CHECK_FAILED = 64
    """Boards, fingerprints or calibration did not match at check time."""
    ESTOP = 128
    """An e-stop was requested."""
    LOOP_FAULT = 256
    """The control loop stopped itself: a seized motor, or lateness its pacing could not absorb."""


class TransitionRefused(HostError):
    """An event the table does not allow in the current state."""

    def __init__(self, state: State, event: Event) -> None:
        super().__init__(f"{event.value} is not allowed in state {state.value}")
        self.state = state
        self.event = event


S, E = State, Event
TRANSITIONS: Final[dict[tuple[State, Event], State]] = {
    (S.CONNECTING, E.LINK_UP): S.CHECKING,
    (S.CONNECTING, E.LINK_LOST): S.CONNECTING,
    (S.CONNECTING, E.FAULT): S.FAULT,
    (S.CHECKING, E.CHECK_OK): S.IDLE,
    (S.CHECKING, E.CHECK_FAILED): S.FAULT,
    (S.CHECKING, E.LINK_LOST): S.CONNECTING,
    (S.CHECKING, E.FAULT): S.FAULT,
    (S.IDLE, E.ENABLE): S.ENABLED,
    (S.IDLE, E.DISABLE): S.IDLE,
    (S.IDLE, E.LINK_LOST): S.CONNECTING,
    (S.IDLE, E.FAULT): S.FAULT,
    (S.ENABLED, E.ENABLE): S.ENABLED,
    (S.ENABLED, E.DISABLE): S.IDLE,
    (S.ENABLED, E.LINK_LOST): S.FAULT,
    (S.ENABLED, E.FAULT): S.FAULT,
    (S.FAULT, E.FAULT): S.FAULT,
    (S.FAULT, E.LINK_LOST): S.FAULT,
    (S.FAULT, E.DISABLE): S.FAULT,
    (S.FAULT, E.CLEAR_FAULT): S.CHECKING,
    (S.ESTOP, E.FAULT): S.ESTOP,
    (S.ESTOP, E.LINK_LOST): S.ESTOP,
    (S.ESTOP, E.DISABLE): S.ESTOP,
    (S.ESTOP, E.CLEAR_FAULT): S.CHECKING,
    **{(s, E.ESTOP): S.ESTOP for s in State if s is not S.STOPPED},
    **{(s, E.SHUTDOWN): S.STOPPED for s in State},
}

#: states in which the motors may carry current.
MOTOR_STATES: Final = frozenset({S.ENABLED})
#: latched states: only CLEAR_FAULT (or SHUTDOWN) leaves them.
LATCHED_STATES: Final = frozenset({S.FAULT, S.ESTOP})


def try_next(state: State, event: Event) -> State | None:
    """The state after ``event``, or None when the table does not allow it."""
    return TRANSITIONS.get((state, event))


def next_state(state: State, event: Event) -> State:
    """The state after ``event``; :class:`TransitionRefused` when not allowed."""
    after = TRANSITIONS.get((state, event))
    if after is None:
        raise TransitionRefused(state, event)
    return after


def motors_allowed(state: State) -> bool:
    """Whether the daemon in ``state`` may send non-zero motor commands."""
    return state in MOTOR_STATES


@dataclass(frozen=True, slots=True)
class Transition:
    """One applied transition (``before is after`` for a self-loop)."""

    before: State
    event: Event
    after: State
    reason: str


class StateMachine:
    """The current state, its reason, and the log of every transition."""

    def __init__(self, state: State = State.CONNECTING, history: int = 64) -> None:
        self.state = state
        self.reason = "starting"
        """Why the daemon is in ``state`` (for a latched state: the first fault's reason)."""
        self.history: list[Transition] = []
        self._history_len = history

    @property
    def motors_allowed(self) -> bool:
        """Whether motors may carry current now."""
        return motors_allowed(self.state)

    @property
    def latched(self) -> bool:
        """True in FAULT or ESTOP."""
        return self.state in LATCHED_STATES

    def can(self, event: Event) -> bool:
        """Whether ``event`` is allowed now."""
        return (self.state, event) in TRANSITIONS

    def handle(self, event: Event, reason: str = "") -> Transition:
        """Apply ``event`` (raise :class:`TransitionRefused` if not allowed) and log it.

        In a latched state the first reason is kept: a later fault is logged
        but does not overwrite why the daemon stopped.
        """
        before = self.state
        after = next_state(before, event)
        reason = reason or event.value
        step = Transition(before, event, after, reason)
        if after is before and before in LATCHED_STATES:
            log.warning("%s (still %s: %s): %s", event.value, before.value, self.reason, reason)
        elif after is before:
            log.debug("%s stays %s: %s", event.value, before.value, reason)
            self.reason = reason
        else:
            level = logging.ERROR if after in LATCHED_STATES else logging.INFO
            log.log(level, "%s -> %s on %s: %s", before.value, after.value, event.value, reason)
            self.reason = reason
        self.state = after
        self.history.append(step)
        del self.history[: -self._history_len]
        return step

    def try_handle(self, event: Event, reason: str = "") -> Transition | None:
        """Like :meth:`handle`, but return None (logged at debug) when not allowed."""
        if not self.can(event):
            log.debug("ignored %s in %s: %s", event.value, self.state.value, reason)
            return None
        return self.handle(event, reason)


__all__ = [
    "LATCHED_STATES",
    "MOTOR_STATES",
    "TRANSITIONS",
    "Event",
    "FaultFlag",
    "State",
    "StateMachine",
    "Transition",
    "TransitionRefused",
    "motors_allowed",
    "next_state",
    "try_next",
]
