"""The daemon state machine: the table, latching, never re-enabling by itself, logging."""

from __future__ import annotations

import logging

import pytest

from fo_firmware_host.daemon.state import (
    LATCHED_STATES,
    TRANSITIONS,
    Event,
    State,
    StateMachine,
    TransitionRefused,
    motors_allowed,
    next_state,
    try_next,
)

S, E = State, Event


@pytest.mark.parametrize(
    ("before", "event", "after"),
    [
        (S.CONNECTING, E.LINK_UP, S.CHECKING),
        (S.CHECKING, E.CHECK_OK, S.IDLE),
        (S.CHECKING, E.CHECK_FAILED, S.FAULT),
        (S.CHECKING, E.LINK_LOST, S.CONNECTING),
        (S.IDLE, E.ENABLE, S.ENABLED),
        (S.IDLE, E.LINK_LOST, S.CONNECTING),
        (S.ENABLED, E.DISABLE, S.IDLE),
        (S.ENABLED, E.FAULT, S.FAULT),
        (S.ENABLED, E.LINK_LOST, S.FAULT),
        (S.FAULT, E.CLEAR_FAULT, S.CHECKING),
        (S.ESTOP, E.CLEAR_FAULT, S.CHECKING),
        (S.FAULT, E.FAULT, S.FAULT),
    ],
)
def test_table_entries(before: State, event: Event, after: State) -> None:
    assert next_state(before, event) is after


def test_estop_from_everywhere_but_stopped_and_shutdown_from_everywhere() -> None:
    for state in State:
        assert try_next(state, E.SHUTDOWN) is S.STOPPED
        expected = None if state is S.STOPPED else S.ESTOP
        assert try_next(state, E.ESTOP) is expected


def test_only_enable_from_idle_leads_to_enabled() -> None:
    into_enabled = {(s, e) for (s, e), after in TRANSITIONS.items() if after is S.ENABLED}
    assert into_enabled == {(S.IDLE, E.ENABLE), (S.ENABLED, E.ENABLE)}
    assert [s for s in State if motors_allowed(s)] == [S.ENABLED]


def test_latched_states_leave_only_by_clear_fault_or_shutdown() -> None:
    for state in LATCHED_STATES:
        exits = {e for (s, e), after in TRANSITIONS.items() if s is state and after is not state}
        assert exits == {E.CLEAR_FAULT, E.SHUTDOWN, E.ESTOP} - ({E.ESTOP} if state is S.ESTOP
                                                                else set())


def test_no_event_sequence_without_enable_reaches_enabled_after_fault() -> None:
    # breadth-first search over every event but ENABLE from FAULT: ENABLED never reached
    seen, frontier = {S.FAULT}, [S.FAULT]
    while frontier:
        state = frontier.pop()
        for event in Event:
            if event is E.ENABLE:
                continue
            after = try_next(state, event)
            if after is not None and after not in seen:
                seen.add(after)
                frontier.append(after)
    assert S.ENABLED not in seen
    assert S.IDLE in seen  # clear-fault -> checking -> idle is possible


@pytest.mark.parametrize(("state", "event"), [(S.FAULT, E.ENABLE), (S.CONNECTING, E.ENABLE),
                                              (S.ESTOP, E.ENABLE), (S.IDLE, E.CLEAR_FAULT),
                                              (S.STOPPED, E.LINK_UP)])
def test_refused(state: State, event: Event) -> None:
    assert try_next(state, event) is None
    with pytest.raises(TransitionRefused, match=f"{event.value} is not allowed in state"):
        next_state(state, event)


def test_machine_logs_every_transition_and_keeps_first_fault_reason(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.DEBUG, logger="fo.daemon.state")
    sm = StateMachine()
    sm.handle(E.LINK_UP, "serial open")
    sm.handle(E.CHECK_OK, "6 boards")
    sm.handle(E.ENABLE, "client 1")
    assert sm.motors_allowed
    sm.handle(E.FAULT, "board 3 silent")
    sm.handle(E.FAULT, "axis 7 encoder invalid")
    assert sm.state is S.FAULT and sm.latched
    assert sm.reason == "board 3 silent"
    assert not sm.can(E.ENABLE)
    assert sm.try_handle(E.ENABLE) is None
    sm.handle(E.CLEAR_FAULT, "client 2")
    assert sm.state is S.CHECKING and not sm.motors_allowed
    assert [t.after for t in sm.history] == [S.CHECKING, S.IDLE, S.ENABLED, S.FAULT, S.FAULT,
                                              S.CHECKING]
    text = caplog.text
    for fragment in ("connecting -> checking on link_up: serial open", "idle -> enabled",
                     "enabled -> fault on fault: board 3 silent", "axis 7 encoder invalid",
                     "fault -> checking on clear_fault"):
        assert fragment in text
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "board 3 silent" in errors[0].getMessage()


def test_history_bounded() -> None:
    sm = StateMachine(history=4)
    for _ in range(10):
        sm.handle(E.LINK_LOST)
    assert len(sm.history) == 4
