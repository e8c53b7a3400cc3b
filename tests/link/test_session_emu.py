"""ModuleSession against the lockstep emulated module (emu://): discovery, cycles, faults."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from fo_firmware_host.errors import (
    BoardMissing,
    BoardSchemaMismatch,
    BoardStateError,
    LinkLost,
    ParamRefused,
)
from fo_firmware_host.session import ModuleSession, decode_faults, make_command, make_off
from hil_mock.bus import LinkKind
from hil_mock.faults import FaultInjector
from hil_mock.module import ModuleConfig
from protocol import as5040
from protocol.errors import LocalProtocolError
from protocol.schema import (
    PARAMETERS_BY_NAME,
    AxisMode,
    BoardState,
    BootUp,
    FaultBit,
    Feedback,
    ParamError,
)
from tests.link.conftest import adapter, emu_session, hold, module


async def test_discovers_boards_and_cycles(session: ModuleSession) -> None:
    assert session.nodes() == [1, 2, 3, 4, 5, 6]
    assert not session.host_sync and session.sync_period == pytest.approx(0.001)
    assert all(v.state is BoardState.PRE_OPERATIONAL for v in session.boards.values())
    await session.start()
    result = await session.cycle()
    for _ in range(200):
        result = await session.cycle(hold(session, 0.2))
        assert result.complete and not result.late and not result.faults
        assert set(result.feedback) == {1, 2, 3, 4, 5, 6}
    fb = result.feedback[3]
    assert len(fb.words) == 4 and all(fb.valid())
    assert all(isinstance(s, as5040.Sample) and s.valid for s in fb.samples())
    assert fb.currents is not None and min(fb.currents) > 0.1  # the motors really draw current
    assert result.latency_s is not None and result.sync_to_feedback_s is not None
    stats = session.stats.as_dict()
    assert stats["cycles"] == 201 and stats["missing_feedback"] == 0
    assert stats["sync_to_feedback"]["count"] == 201
    assert stats["crc_errors"] == 0 and stats["timeouts"] == 0
    assert all(v.state is BoardState.OPERATIONAL for v in session.boards.values())


async def test_no_commands_means_watchdog_fault(session: ModuleSession) -> None:
    """No keep-alive: the session sends nothing on its own, so the watchdog trips."""
    await session.start()
    for _ in range(80):
        result = await session.cycle()  # no commands
    assert all(FaultBit.WATCHDOG in bits for bits in result.faults.values())
    assert all(v.state is BoardState.FAULT for v in session.boards.values())
    for _ in range(20):  # faults stay latched until asked
        result = await session.cycle()
    assert len(result.faults) == 6
    await session.clear_faults()
    assert all(v.state is BoardState.PRE_OPERATIONAL and not v.faults
               for v in session.boards.values())


async def test_wrong_fingerprint_refuses_that_board() -> None:
    m = module()
    board = m.board(3)
    board.identity = dataclasses.replace(board.identity, fingerprint=0xDEADBEEF)
    with pytest.raises(BoardSchemaMismatch, match=r"board 3: serial \d+: schema fingerprint "
                       r"0xDEADBEEF differs"):
        await emu_session(module=m, boards=range(1, 7))
    m = module()
    m.board(3).identity = dataclasses.replace(m.board(3).identity, fingerprint=0xDEADBEEF)
    s = await emu_session(module=m, boards=range(1, 7), require_all=False)
    assert s.nodes() == [1, 2, 4, 5, 6] and "fingerprint" in (s.boards[3].refused or "")
    with pytest.raises(BoardStateError, match="board 3"):
        await s.cycle([make_off(3, 4)])
    await s.start()
    await s.cycle()
    result = await s.cycle(hold(s))
    assert result.complete and set(result.feedback) == {1, 2, 4, 5, 6}


async def test_board_missing_at_start() -> None:
    m = module()
    m.board(4).power_off()
    with pytest.raises(BoardMissing, match="board 4: expected but not heard"):
        await emu_session(module=m, boards=range(1, 7))
    m = module()
    m.board(4).power_off()
    s = await emu_session(module=m, boards=range(1, 7), require_all=False)
    assert s.nodes() == [1, 2, 3, 5, 6]
    await s.start()
    await s.cycle()
    result = await s.cycle(hold(s))
    assert result.complete and 4 not in result.feedback


async def test_board_heard_only_by_heartbeat_is_asked_to_reannounce() -> None:
    m = module()
    m.advance(0.5)  # the module booted long before the host came
    s = await emu_session(module=m, boards=range(1, 7))
    assert s.nodes() == [1, 2, 3, 4, 5, 6]
    assert all(v.serial_number is not None for v in s.boards.values())


async def test_board_silent_mid_run() -> None:
    s = await emu_session("emu://?faults=silence=2@0.3-0.8", boards=range(1, 7))
    await s.start()
    await s.cycle()
    missing_seen = offline_seen = back = False
    for _ in range(1200):
        result = await s.cycle(hold(s))
        assert set(result.feedback) >= {1, 3, 4, 5, 6}
        missing_seen |= result.missing == {2}
        offline_seen |= 2 in result.offline
        if offline_seen and 2 in result.feedback:
            back = True
    assert missing_seen and offline_seen and back
    assert s.boards[2].usable
    kinds = [(e.node, e.kind) for e in s.events]
    assert (2, "lost") in kinds and (2, "back") in kinds


async def test_board_reboot_mid_run_is_reinitialised() -> None:
    s = await emu_session("emu://?faults=reset=3@0.4", boards=range(1, 7))
    assert await s.write_param(3, "current_limit_a", 1.2, axis=1) == pytest.approx(1.2)
    await s.start()
    await s.cycle()
    rebooted = []
    for _ in range(600):
        result = await s.cycle(hold(s))
        if result.rebooted:
            rebooted.append(result.rebooted)
    assert rebooted == [frozenset({3})]
    assert s.boards[3].reboots == 1 and s.boards[3].state is BoardState.PRE_OPERATIONAL
    assert all(s.boards[n].state is BoardState.OPERATIONAL for n in (1, 2, 4, 5, 6))
    assert await s.read_param(3, "current_limit_a", 1) == pytest.approx(1.2)  # restored
    await s.start([3])
    result = await s.cycle(hold(s))
    assert s.boards[3].state is BoardState.OPERATIONAL and result.complete


async def test_parameter_writes_refused_by_the_board(session: ModuleSession) -> None:
    assert await session.read_param(2, "heartbeat_period_ms") == 100
    assert await session.write_param(2, "heartbeat_period_ms", 50) == 50
    with pytest.raises(ParamRefused, match="board 2: parameter serial_number refused: "
                       "READ_ONLY") as info:
        await session.write_param(2, "serial_number", 7)
    assert info.value.node == 2 and info.value.error is ParamError.READ_ONLY
    with pytest.raises(ParamRefused, match="board 5 axis 7: parameter current_limit_a refused: "
                       "BAD_AXIS"):
        await session.write_param(5, "current_limit_a", 1.0, axis=7)
    await session.start()
    await session.cycle()
    with pytest.raises(ParamRefused, match="WRONG_STATE"):
        await session.write_param(1, "watchdog_timeout_ms", 100)
    with pytest.raises(LocalProtocolError, match="outside"):
        await session.write_param(1, "current_limit_a", 9.0, axis=0)
    with pytest.raises(LocalProtocolError, match="needs an axis"):
        await session.read_param(1, "current_limit_a")
    params = await session.list_params(4)
    limit = PARAMETERS_BY_NAME["current_limit_a"].default
    assert params["axis_count"] == 4 and params["current_limit_a"] == [limit] * 4


async def test_a_lost_parameter_request_is_sent_again() -> None:
    s = await emu_session("emu://?faults=drop.down=1@0.5-0.52", boards=range(1, 7))
    try:
        while s.link.now() < 0.5:
            await s.cycle()
        t0 = s.link.now()
        assert await s.read_param(2, "heartbeat_period_ms") == 100  # its first request lost
        assert s.link.now() - t0 > 0.02 and s.stats.timeouts == 0
        injector = adapter(s).injector
        assert injector is not None and injector.counts["drop"] >= 1
    finally:
        await s.close()


async def test_classic_can_layout_slow_frames() -> None:
    m = module(ModuleConfig(link=LinkKind.CLASSIC, sync_hz=300))
    s = await emu_session(module=m, boards=range(1, 7))
    assert s.classic
    await s.start()
    await s.cycle()
    slow = 0
    for _ in range(64):
        result = await s.cycle(hold(s, 0.1))
        assert result.complete
        fb = result.feedback[1]
        assert fb.motor_counts is not None  # every SYNC: the law differentiates them
        if fb.currents is not None:
            slow += 1
    assert slow == 8  # every slow_divider-th SYNC
    assert not result.faults


async def test_host_is_the_clock_when_the_module_sends_no_sync() -> None:
    s = await emu_session("emu://?sync_hz=0", boards=range(1, 7))
    assert s.host_sync
    await s.start()
    await s.cycle()
    for _ in range(50):
        result = await s.cycle(hold(s))
        assert result.complete


async def test_feedback_ahead_of_the_bootups_is_in_the_first_cycle() -> None:
    """The boards boot together while the host listens and answer the SYNC due with their
    BootUps; that feedback reaches the host ahead of the BootUps (as on the boards' bus,
    where it wins arbitration): the first cycle after connect has every board's feedback
    for that SYNC, without waiting to its deadline."""
    s = await emu_session(connect=False, boards=range(1, 7))
    wire: list[tuple[int, bytes]] = []
    s.link.set_tap(lambda t, record, rx: wire.append((record.can_id, record.data)))
    try:
        await s.connect(1.0)
        ids = [can_id for can_id, _ in wire]
        first = [ids.index(Feedback.FUNCTION << 7 | n) for n in range(1, 7)]
        assert max(first) < min(ids.index(BootUp.FUNCTION << 7 | n) for n in range(1, 7))
        sync = wire[first[0]][1][0]  # the SYNC counter those feedback frames name
        result = await s.cycle()
        assert result.sync == sync and result.complete and set(result.feedback) == set(range(1, 7))
        assert s.stats.timeouts == 0 and s.stats.missing_feedback == 0
    finally:
        await s.close()


async def test_closed_link_raises_link_lost(session: ModuleSession) -> None:
    await session.cycle()  # what connect's listening already brought
    await session.close()
    with pytest.raises(LinkLost):  # sending
        await session.cycle(hold(session))
    with pytest.raises(LinkLost):  # waiting for the next SYNC
        await session.cycle()


def test_fault_words_decode_to_names() -> None:
    assert decode_faults(0) == frozenset()
    assert decode_faults(1 << 0 | 1 << 6) == {FaultBit.WATCHDOG, FaultBit.SEQUENCE}
    assert FaultBit.INTERNAL in decode_faults(1 << 9)


def test_make_command_is_pure() -> None:
    cmd = make_command(2, [0.1, 0.2], AxisMode.CURRENT)
    assert cmd.modes == (AxisMode.CURRENT,) * 2 and cmd.setpoints == (0.1, 0.2)
    with pytest.raises(LocalProtocolError):
        make_command(2, [0.1, 0.2], [AxisMode.OFF])


@pytest.mark.parametrize("fed", [True, False])
async def test_start_feeds_the_watchdog_until_every_board_confirms(fed: bool) -> None:
    """A START confirmed late (the frames to the host held 80 ms, the watchdog allows 50:
    a loaded PC's round trip) trips no watchdog when the start is fed, and does unfed."""
    m = module()
    s = await emu_session(module=m, boards=range(1, 7))
    FaultInjector(m, "delay.up=0.08@0-0.01")
    off = [make_off(n, 4) for n in s.nodes()]
    t0 = s.link.now()
    await s.start(feed=off if fed else ())
    assert s.link.now() - t0 > 0.05  # confirmed after the watchdog's timeout
    assert all(v.state is BoardState.OPERATIONAL for v in s.boards.values())
    faults: set[int] = set()
    for _ in range(100):
        result = await s.cycle(off)
        faults |= {n for n, bits in result.faults.items() if FaultBit.WATCHDOG in bits}
    assert faults == (set() if fed else set(s.nodes()))
    await s.close()


@pytest.mark.parametrize("call", ["send_commands", "next_feedback"])
async def test_a_task_waiting_for_the_session_is_not_overtaken(
        session: ModuleSession, call: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The lock-free paths (a tick framed by the link, the steady cycle) run only when
    nobody waits for the session: a task woken by the lock's release goes first (else a
    tick overtakes a queued request, or the SYNC's deadline taken before the wait has run
    out by the time the lock is had: a spurious LinkTimeout)."""
    order: list[str] = []
    monkeypatch.setattr(session, "_framed", lambda tick, sync: order.append("framed") or True)
    monkeypatch.setattr(session, "steady", True)
    monkeypatch.setattr(session, "_steady_cycle", lambda deadline: order.append("steady"))
    while session.core.has_sync():  # (a SYNC already here skips the steady cycle)
        await session.next_feedback()
        order.clear()
    lock = session._lock
    await lock.acquire()

    async def waiter() -> None:
        async with lock:
            order.append("waiter")

    task = asyncio.create_task(waiter())
    await asyncio.sleep(0)  # it waits for the lock
    lock.release()  # it is woken, not yet run
    if call == "send_commands":
        await session.send_commands([make_off(n, 4) for n in session.nodes()])
    else:
        await session.next_feedback()
    await task
    assert order[0] == "waiter", order
