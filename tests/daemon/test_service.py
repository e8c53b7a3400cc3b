"""The Daemon against the lockstep emulated module: API, motion, e-stop, safety paths, telemetry.

Every daemon runs in this process on ``emu://`` (lockstep: simulated time moves
only while the loop waits, about real time on this machine), with the shipped
seed-1 calibration and table. Waits are bounded on the wall clock; timing is
asserted in loop cycles, never in wall time.
"""

from __future__ import annotations

import asyncio
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.daemon.sections import SECTIONS
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.daemon.state import FaultFlag, State
from fo_firmware_host.daemon.telemetry import STATE_CODE, load_telemetry
from fo_firmware_host.emulated import daemon_config, data_dir
from fo_firmware_host.tables import read_table
from protocol import codec
from protocol.schema import AxisMode, Command, FaultBit
from tests.daemon.conftest import LineClient, rpc
from tests.daemon.service_harness import (
    error,
    ok,
    running,
    sim_sleep,
    wait_until,
)

pytestmark = pytest.mark.timeout(90)
OFF = int(AxisStatus.OFF)


async def enabled(client: LineClient) -> None:
    assert (await ok(client, op="enable"))["state"] == "enabled"


def entry_angles(name: str) -> np.ndarray:
    return np.asarray(read_table(data_dir() / "demo_shapes.fot")[name].solution.actuated)


async def test_api_requests_and_errors(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        st = await ok(c, op="status")
        assert st["state"] == "idle" and st["calibration"].endswith("demo_calibration_seed1.json")
        assert st["table"]["playable"] == st["table"]["entries"] == 12
        assert [b["serial"] for b in st["module"]["boards"]]
        assert await error(c, op="goto-shape", shape="bowl") == "bad-state"  # not enabled
        assert await error(c, op="clear-fault") == "bad-state"  # nothing latched
        assert await error(c, op="load-table", table="../etc/passwd") == "out-of-range"
        assert await error(c, op="load-table", table="missing.fot") == "not-found"
        await enabled(c)
        assert await error(c, op="enable") == "bad-state"
        assert await error(c, op="goto-shape", shape="nope") == "not-found"
        assert await error(c, op="goto-shape", entry=99) == "not-found"
        assert await error(c, op="goto-shape", angles=[0.5] * 24) == "outside-limits"
        assert await error(c, op="goto-shape", angles=[0.0] * 23) == "out-of-range"
        assert await error(c, op="goto-shape", shape="bowl", entry=1) == "conflicting-fields"
        assert await error(c, op="goto-shape", surface={"kind": "sphere", "rho": 9.0}) == \
            "not-found"  # outside the grid
        r = await ok(c, op="goto-shape", surface={"kind": "sphere", "rho": 2.25})
        assert "interpolated" in r["note"] and r["duration_s"] > 0
        r = await ok(c, op="goto-shape", shape="bowl", duration_s=0.01)
        assert r["stretched_from_s"] == 0.01 and r["duration_s"] > 0.01
        r = await ok(c, op="goto-shape", shape="dome", duration_s=1.0)
        assert r["duration_s"] == pytest.approx(1.0)
        r = await ok(c, op="set-gains", kp=250.0, axes=[0, 1])
        assert r["kp"][0] == 250.0 and r["kp"][2] == 300.0
        st = await ok(c, op="status")
        assert st["motion"]["kind"] == "goto" and st["motion"]["target"] == "dome"
        assert (await ok(c, op="disable"))["state"] == "idle"
        assert daemon.loop is not None and daemon.loop.safe


async def test_corrupt_table_is_refused(tmp_path: Path) -> None:
    tables = tmp_path / "tables"
    tables.mkdir()
    good = tables / "good.fot"
    shutil.copy(data_dir() / "demo_shapes.fot", good)
    data = bytearray(good.read_bytes())
    data[200] ^= 0x01
    (tables / "bad.fot").write_bytes(bytes(data))
    cfg = daemon_config(tmp_path, tables=tables, table="good.fot")
    async with running(tmp_path, cfg=cfg) as (daemon, c):
        reply = await c.call(rpc("load-table", {"table": "bad.fot"}))
        assert reply["error"]["data"]["code"] == "bad-state" and "CRC" in reply["error"]["message"]
        assert daemon.motion.index is not None and daemon.motion.index.name == "good.fot"  # kept


async def test_ownership_and_takeover(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c1):
        c2 = await LineClient.unix(daemon.cfg.api.socket)
        try:
            await enabled(c1)
            await ok(c1, op="play", shapes=["bowl", "flat"], dwell_s=0.05, loop=True)
            assert daemon.motion_active()
            assert await error(c2, op="goto-shape", shape="dome") == "busy"
            await ok(c2, op="goto-shape", shape="dome", takeover=True)
            msg = await c1.read()
            assert msg is not None and msg.get("method") == "motion-taken-over"
            await ok(c2, op="estop")  # any client may stop
        finally:
            await c2.close()


async def test_goto_tracks_the_table_entry(tmp_path: Path) -> None:
    async with running(tmp_path, shape_hz=25.0) as (daemon, c):
        await enabled(c)
        r = await ok(c, op="goto-shape", shape="bowl")
        await sim_sleep(daemon, r["duration_s"] + 0.4)
        tick = daemon.last_tick
        assert tick is not None and not daemon.motion.player.moving(daemon.now)
        want = entry_angles("bowl")
        np.testing.assert_allclose(tick.setpoint_rad, want, atol=1e-9)
        assert np.max(np.abs(tick.measured_rad - want)) < np.radians(1.5)
        st = await wait_until(lambda: daemon.live.report is not None and daemon.live.report.ok
                              and daemon.live.report.target == "bowl", what="a live shape")
        assert st
        assert daemon.live.report is not None and daemon.live.report.node_err_mm is not None
        assert daemon.live.report.node_err_mm < 2.0 and daemon.live.report.dm_mm is not None


async def test_stream_holds_after_idle_timeout(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        for rho in (1.5, 1.75, 2.0, 2.25, 2.5):
            await ok(c, op="stream-shapes", surface={"kind": "sphere", "rho": rho})
            await sim_sleep(daemon, 0.02)
        assert daemon.motion_active()
        await sim_sleep(daemon, daemon.motion.player.stream_idle_s + 0.3)
        assert not daemon.motion_active()
        assert daemon.sm.state is State.ENABLED  # holding, not off
        p1 = daemon.last_tick.setpoint_rad.copy()  # type: ignore[union-attr]
        await sim_sleep(daemon, 0.05)
        np.testing.assert_array_equal(daemon.last_tick.setpoint_rad, p1)  # type: ignore[union-attr]


def _record_commands(daemon: Daemon) -> list[tuple[int, State, list[bool]]]:
    """Wrap the link's send: (loop cycle, daemon state, per Command record: all axes OFF)."""
    assert daemon.session is not None
    link = daemon.session.link
    sent: list[tuple[int, State, list[bool]]] = []
    orig = link.send

    async def send(records: Any) -> None:
        offs = []
        for rec in records:
            msg = codec.decode(rec)
            if isinstance(msg, Command):
                offs.append(all(m is AxisMode.OFF for m in msg.modes))
        if offs:
            cycle = daemon.last_tick.cycle if daemon.last_tick is not None else 0
            sent.append((cycle, daemon.sm.state, offs))
        await orig(records)

    link.send = send  # type: ignore[method-assign]
    return sent


async def test_estop_reaches_the_wire_within_two_cycles(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        await ok(c, op="goto-shape", shape="bowl")
        await sim_sleep(daemon, 0.1)
        sent = _record_commands(daemon)
        await sim_sleep(daemon, 0.01)
        assert sent and not any(all(offs) for _, _, offs in sent)  # driving
        assert (await ok(c, op="estop"))["state"] == "estop"
        await sim_sleep(daemon, 0.05)
        after = [(cycle, offs) for cycle, state, offs in sent if state is State.ESTOP]
        assert len(after) > 10
        assert all(all(offs) for _, offs in after)  # the very first send in estop is OFF
        assert daemon.estop_latency_cycles and daemon.estop_latency_cycles[-1] <= 2
        # latched: never re-enabled by itself; clear-fault leads to idle, not enabled
        assert await error(c, op="enable") == "bad-state"
        assert (await ok(c, op="clear-fault"))["state"] == "idle"
        await sim_sleep(daemon, 0.05)
        assert daemon.sm.state is State.IDLE and daemon.loop is not None and daemon.loop.safe


async def _expect_fault(daemon: Daemon, c: LineClient, flag: FaultFlag, words: str,
                        timeout: float = 30.0) -> dict[str, Any]:
    await wait_until(lambda: daemon.sm.state is State.FAULT, timeout, f"fault {flag.name}")
    st = await ok(c, op="status")
    assert st["state"] == "fault", st
    assert flag.name in st["faults"], st
    assert words in st["reason"], st["reason"]
    assert daemon.loop is None or daemon.loop.safe
    await sim_sleep(daemon, 0.1) if daemon.loop is not None else await asyncio.sleep(0.2)
    assert daemon.sm.state is State.FAULT  # latched, never re-enabled by itself
    if daemon.last_tick is not None and daemon.loop is not None:
        assert np.all(daemon.last_tick.status & OFF)
        assert not np.any(daemon.last_tick.current_a)
    return st


async def test_silent_board_faults(tmp_path: Path) -> None:
    async with running(tmp_path, link="emu://?seed=1&faults=silence=3@0.5-9") as (daemon, c):
        await enabled(c)
        await _expect_fault(daemon, c, FaultFlag.BOARD_SILENT, "board 3")


async def test_invalid_encoder_faults(tmp_path: Path) -> None:
    async with running(tmp_path, link="emu://?seed=1&faults=magnet_loss=5@0.5") as (daemon, c):
        await enabled(c)
        await _expect_fault(daemon, c, FaultFlag.ENCODER_INVALID, "axis 5")


async def test_board_reset_faults(tmp_path: Path) -> None:
    # a rebooting board is silent first (it answers again only after its BootUp)
    async with running(tmp_path, link="emu://?seed=1&faults=reset=2@0.5") as (daemon, c):
        await enabled(c)
        await wait_until(lambda: daemon.sm.state is State.FAULT, 30.0, "fault")
        assert daemon.faults & (FaultFlag.BOARD_SILENT | FaultFlag.BOARD_FAULT)
        assert "board 2" in daemon.sm.reason


async def test_board_fault_faults(tmp_path: Path) -> None:
    # a board latches a stopping fault (over-current), injected in its firmware
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        await sim_sleep(daemon, 0.05)
        assert daemon.session is not None
        module = daemon.session.link.module  # type: ignore[attr-defined]
        module.board(3)._raise(FaultBit.OVER_CURRENT, module.t, axis=1)
        await _expect_fault(daemon, c, FaultFlag.BOARD_FAULT, "board 3")
        assert "OVER_CURRENT" in daemon.sm.reason


async def test_over_tension_faults(tmp_path: Path) -> None:
    # a tension cap just above the pretension: the envelope is too small to move the joints
    async with running(tmp_path, limits={"tension_max_n": 3.6}) as (daemon, c):
        await enabled(c)
        await ok(c, op="goto-shape", shape="trough")
        await _expect_fault(daemon, c, FaultFlag.OVER_TENSION, "tension")


async def test_overrun_faults(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        loop = daemon.loop
        assert loop is not None
        orig = loop.tick

        async def late_tick(*args: Any, **kw: Any) -> Any:  # missing every SYNC at half rate
            return (await orig(*args, **kw))._replace(late=True, divider=2)

        loop.tick = late_tick  # type: ignore[method-assign]
        st = await _expect_fault(daemon, c, FaultFlag.OVERRUN, "late cycles")
        assert str(daemon.cfg.control.late_fault_cycles) in st["reason"]


async def test_link_loss_faults_then_clear_reconnects(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        assert daemon.session is not None
        await daemon.session.link.close()
        await _expect_fault(daemon, c, FaultFlag.LINK_LOST, "link lost")
        assert daemon.loop is None
        assert (await ok(c, op="clear-fault"))["state"] in ("checking", "connecting", "idle")
        await wait_until(lambda: daemon.sm.state is State.IDLE, what="reconnected, idle")
        assert daemon.loop is not None and daemon.loop.safe


async def test_telemetry_holds_every_cycle(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        await ok(c, op="goto-shape", shape="saddle")
        await sim_sleep(daemon, 0.3)
        await ok(c, op="estop")
        await sim_sleep(daemon, 0.05)
        telemetry = daemon.telemetry
        assert telemetry is not None
    summary = telemetry.summary
    assert summary is not None and summary.dropped == 0
    t = load_telemetry(tmp_path / "telemetry", run="latest")
    assert len(t) == summary.records > 300
    assert np.all(np.diff(t["cycle"].astype(np.int64)) == 1)  # every cycle, none dropped
    states = set(t["state"].tolist())
    assert {STATE_CODE[State.IDLE], STATE_CODE[State.ENABLED], STATE_CODE[State.ESTOP]} <= states
    driving = t[t["state"] == STATE_CODE[State.ENABLED]]
    assert np.any(driving["current"] != 0) and np.all(np.isfinite(driving["setpoint"]))
    stopped = t[t["state"] == STATE_CODE[State.ESTOP]][2:]
    assert len(stopped) and np.all(stopped["current"] == 0) and np.all(stopped["status"] & OFF)
    assert np.all(t["verdict"][t["state"] == STATE_CODE[State.ENABLED]] == 0)


def test_every_op_has_one_handler() -> None:
    from fo_firmware_host.daemon.handlers import HANDLERS

    assert HANDLERS.missing() == set()


async def test_play_loop_outlives_its_client(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        player = await LineClient.unix(daemon.cfg.api.socket)
        await ok(player, op="play", shapes=["bowl", "flat"], dwell_s=0.05, loop=True)
        await player.close()  # like `fo ctl play ... --loop`: the client exits at once
        await wait_until(lambda: daemon.motion_client is None, what="the client gone")
        await sim_sleep(daemon, 1.0)
        assert daemon.motion.player.motion.kind == "play" and daemon.motion_active()
        st = await ok(c, op="status")
        assert st["motion"]["kind"] == "play"


async def test_stream_stops_with_its_client(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        streamer = await LineClient.unix(daemon.cfg.api.socket)
        await ok(streamer, op="stream-shapes", shape="bowl")
        await streamer.close()
        await wait_until(lambda: daemon.motion_client is None, what="the client gone")
        await sim_sleep(daemon, 0.05)
        assert daemon.motion.player.motion.kind != "stream"
        assert daemon.sm.state is State.ENABLED  # holding


async def test_gc_kept_out_of_the_cycle_by_default(tmp_path: Path) -> None:
    """No real-time set-up asked for: the GC guard (no privilege needed) still runs, and
    the daemon leaves nothing frozen when it stops."""
    import gc

    async with running(tmp_path) as (daemon, _):
        assert daemon.realtime_grant is not None and daemon.realtime_grant.gc_frozen
        assert daemon.realtime_grant.scheduler is None and not gc.isenabled()
        await wait_until(lambda: daemon.gc.idle_calls > 10, what="gc in the slack")
    assert gc.isenabled() and gc.get_freeze_count() == 0


async def test_realtime_grant_and_refusals_in_status(tmp_path: Path,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    import gc
    import os

    from fo_firmware_host.realtime import RealtimeRequest

    cpus = tuple(sorted(os.sched_getaffinity(0)))
    cfg = daemon_config(tmp_path)
    caplog.set_level("WARNING", logger="fo.daemon")
    # no scheduling policy here: a lockstep loop never blocks, it must not run SCHED_FIFO
    for request, refused in ((RealtimeRequest(cpus=cpus, freeze_gc=True), 0),
                             (RealtimeRequest(cpus=(4095,)), 1)):
        caplog.clear()
        daemon = Daemon(cfg, shape_hz=0.0, online_correction=False, realtime=request)
        task = asyncio.create_task(daemon.run())
        try:
            await wait_until(lambda d=daemon: d.realtime_grant is not None, what="the grant")
            st = daemon.status()["realtime"]
            assert len(st["refused"]) == refused and st["granted"] is (refused == 0)
            if refused:
                assert "CPU affinity [4095] refused" in st["refused"][0]
                lines = [r.getMessage() for r in caplog.records if "realtime:" in r.getMessage()
                         and r.levelname == "WARNING"]
                assert lines == ["realtime: " + st["refused"][0]]  # one line, and on it goes
            else:
                assert st["cpus"] == list(cpus) and st["gc_frozen"] and not gc.isenabled()
                await wait_until(lambda d=daemon: d.gc.idle_calls > 10, what="gc in the slack")
        finally:
            daemon.request_stop()
            await asyncio.wait_for(task, 20)
        assert gc.isenabled()


async def test_estop_gets_through_with_every_client_slot_taken(tmp_path: Path) -> None:
    from fo_firmware_host.daemon.server import MAX_CLIENTS

    async with running(tmp_path) as (daemon, c):
        await enabled(c)
        assert daemon.server is not None
        idle = [await LineClient.unix(daemon.cfg.api.socket) for _ in range(MAX_CLIENTS - 1)]
        try:
            await wait_until(lambda: len(daemon.server.clients) == MAX_CLIENTS,  # type: ignore[union-attr]
                             what="the client limit")
            late = await LineClient.unix(daemon.cfg.api.socket)
            assert await error(late, op="enable") == "overloaded"  # only estop gets through
            await late.close()
            stop = await LineClient.unix(daemon.cfg.api.socket)
            assert (await ok(stop, op="estop"))["state"] == "estop"
            await stop.close()
            await sim_sleep(daemon, 0.01)
            assert daemon.sm.state is State.ESTOP and daemon.loop is not None and daemon.loop.safe
        finally:
            for client in idle:
                await client.close()


async def test_status_and_telemetry_show_the_pacing_state(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await sim_sleep(daemon, 0.05)
        st = await ok(c, op="status")
        assert st["pacing"]["divider"] == 1 and st["pacing"]["degradations"] == 0
        assert set(st["loop"]["sections_us"]) == set(SECTIONS)
        assert st["loop"]["sections_us"]["tick"] > 0
        loop = daemon.loop
        assert loop is not None
        for _ in range(loop.pacing.config.window):  # a window of late ticks: half rate
            loop.pacing.observe(True, 0.001)
        await sim_sleep(daemon, 0.05)
        st = await ok(c, op="status")
        assert st["pacing"]["divider"] == 2 and st["pacing"]["degradations"] == 1
        rec = daemon.recorder.last_record()
        assert rec is not None and rec["divider"] == 2 and rec["degradations"] == 1
    rows = load_telemetry(tmp_path / "telemetry")
    assert set(np.unique(rows["divider"])) == {1, 2}
    assert rows["degradations"][-1] == 1
