"""The daemon: owns the link, the session and the control loop; runs, connects, cycles, shuts down.

    daemon = Daemon(load_config("daemon.toml"))
    exit_code = await daemon.run()          # until SIGTERM (or daemon.request_stop())

How it works. One asyncio task runs everything that touches the module, one
SYNC at a time (``_main``): connect (CONNECTING -> CHECKING: boards,
fingerprints, calibration serials -> IDLE), then per cycle (``_cycle``)

1. apply the intents the API queued (enable, clear-fault, reload): they need
   the session, so only this task runs them;
2. ``ControlLoop.tick``: wait for this SYNC's feedback, compute the commands
   for the motion's setpoint (ENABLED, :mod:`.motion`) or hold the safe state
   (every other state: all motors OFF) and send them at once, so nothing
   below adds to the host latency;
3. the tick goes to the pure :class:`~.supervisor.Supervisor`; a fault it
   returns latches FAULT with its reason and puts the loop in the safe state
   at once; a lost link (LINK_LOST) comes as an exception;
4. one telemetry record (:mod:`.figures`) and, when due, a telemetry event;
5. the live shape and online re-solves in worker processes (:mod:`.workers`);
6. the slack: the garbage collector's turn when ``[realtime] gc`` is on (the default)
   (never inside the cycle), then, on a lockstep link, the API's turn (a
   real-time link's waits for feedback give the API its turns).

Each part's wall time is summed (:mod:`.sections`: status ``loop.sections_us``).

API requests run on the same event loop between two cycles, one handler per
request (:mod:`.handlers`). ``estop`` puts the loop in the safe state *inside*
the request (the loop's commands are replaced by OFF commands, which the next
tick sends before it waits for its SYNC): on the wire within one cycle of the
request, two at most. It
cannot be locked out: the server keeps reserved slots for it when the client
limit is reached, and SIGUSR1 is a second way. Nothing re-enables the motors
except a client's ``enable`` from IDLE.

Safety lines, in order: the parser refuses NaN and out-of-limit targets; every
table entry is checked with the same :func:`check_joint_targets` at load;
interpolated targets are checked again; the player clamps to the joint range;
the loop clamps again. Joint limits are ``min(config, calibration)``; the
tension cap is ``min(calibration, config)``.

SIGTERM: stop the motion at the acceleration limit (bounded ramp), motors OFF
on the wire, NMT stop, flush telemetry, close the API server, exit 0. SIGHUP:
reload the loaded table from disk. SIGUSR1: e-stop. See docs/daemon.md.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.controller import AxisController, ControllerConfig
from fo_firmware_host.control.degraded import DegradedAxes
from fo_firmware_host.control.loop import ControlLoop, LoopTick
from fo_firmware_host.daemon import api, startup_check
from fo_firmware_host.daemon.api import ApiError, ErrorCode
from fo_firmware_host.daemon.config import DaemonConfig
from fo_firmware_host.daemon.figures import StatusReport, TickRecorder
from fo_firmware_host.daemon.handlers import HANDLERS, INTENT_TIMEOUT_S
from fo_firmware_host.daemon.motion import RAMP_S, MotionControl
from fo_firmware_host.daemon.render import RenderMode
from fo_firmware_host.daemon.render import warm_up as render_warm_up
from fo_firmware_host.daemon.sections import CycleSections
from fo_firmware_host.daemon.server import ApiServer, ClientInfo
from fo_firmware_host.daemon.state import (
    Event,
    FaultFlag,
    State,
    StateMachine,
    TransitionRefused,
)
from fo_firmware_host.daemon.supervisor import Fault, Supervisor
from fo_firmware_host.daemon.tap import FrameTap
from fo_firmware_host.daemon.telemetry import TelemetryWriter, event_data
from fo_firmware_host.daemon.workers import LiveShape
from fo_firmware_host.errors import BoardError, HostError, LinkError, LinkLost, LinkTimeout
from fo_firmware_host.realtime import GcGuard, RealtimeGrant, RealtimeRequest, apply_realtime
from fo_firmware_host.session import ModuleSession
from fo_firmware_host.systemd import Notifier
from protocol.errors import FileFormatError, FOError

if TYPE_CHECKING:
    from fo_firmware_host.daemon.web import WebServer

log = logging.getLogger("fo.daemon")

SHAPE_HZ = 25.0
"""Default live-shape rate (forward kinematics of the measured angles), Hz."""
RECONNECT_S = 0.5
LINK_TIMEOUTS = 3
"""Consecutive SYNC timeouts (each 5 SYNC periods, >= 20 ms) that mean the link is lost."""
_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP, signal.SIGUSR1)


class DaemonError(HostError):
    """The daemon cannot start (configuration, calibration or table refused)."""


class Daemon:
    """The `fo daemon` service (a :class:`~fo_firmware_host.daemon.server.DaemonHandler`)."""

    def __init__(self, cfg: DaemonConfig, *, calibration: AxisCalibration | None = None,
                 controller_config: ControllerConfig | None = None,
                 shape_hz: float = SHAPE_HZ, link_options: Mapping[str, Any] | None = None,
                 connect_timeout: float = 1.0, install_signals: bool = False,
                 online_correction: bool = True, realtime: RealtimeRequest | None = None
                 ) -> None:
        self.cfg = cfg
        self.sm = StateMachine()
        self.faults = FaultFlag.NONE
        self.controller_config = controller_config or ControllerConfig()
        self._controller_given = controller_config is not None
        self.link_options = dict(link_options or {})
        self.connect_timeout = connect_timeout
        self.install_signals = install_signals
        self.online_correction = online_correction
        self.realtime = realtime if realtime is not None else cfg.realtime.request()
        self.realtime_grant: RealtimeGrant | None = None
        self.gc = GcGuard()
        self.calibration_file: Any = None
        self.calibration_source = "given" if calibration is not None else "nominal"
        self._given_cal = calibration
        self.axis_cal = self._prepare_calibration(calibration or AxisCalibration())
        self.motion = MotionControl(cfg, self.axis_cal.joint_limit_rad)
        self.render = RenderMode()
        """The compliant render (docs/compliance.md): replaces the setpoint once arrived."""
        self.motion_client: int | None = None
        """The client whose motion request was accepted last."""
        self.live = LiveShape(shape_hz)
        self.supervisor = Supervisor(cfg.control, max_invalid=self.controller_config.max_invalid,
                                     max_saturated_s=self.controller_config.max_saturated_s)
        self.server: ApiServer | None = None
        self.web: WebServer | None = None
        """The web page and WebSocket API (when ``[web]`` or ``--web`` asks for it)."""
        self.telemetry: TelemetryWriter | None = None
        self.recorder = TickRecorder(cfg.module, None)
        self.session: ModuleSession | None = None
        self.loop: ControlLoop | None = None
        self.now = 0.0
        """The loop's clock at the last tick (link clock: simulated on a lockstep emulator)."""
        self.last_tick: LoopTick | None = None
        self.stopping = asyncio.Event()
        self.ready = asyncio.Event()
        self.notify = Notifier()  # systemd: READY, STOPPING, watchdog (docs/technician.md)
        """Set once the API listens and the first connection attempt is over."""
        self._intents: list[tuple[str, asyncio.Future[dict[str, Any]]]] = []
        self._timeouts = 0
        self.report = StatusReport(self)
        self.sections = CycleSections()
        """Wall time per part of the cycle (status ``loop.sections_us``, bench/soak.py)."""
        self.estop_latency_cycles: list[int] = []
        self._estop_pending: int | None = None
        self.links_lost = 0
        self.tap: FrameTap | None = None
        """The frame tap (``[tap]``: daemon/tap.py), None without one."""
        self.startup: startup_check.StartupReport | None = None
        """The last start-up check (at connect and after each clear-fault)."""

    # ------------------------------------------------------------------ setup
    def _prepare_calibration(self, cal: AxisCalibration) -> AxisCalibration:
        cap = self.cfg.limits.tension_max_n
        capped = np.minimum(cal.tension_max_n, cap)
        if np.any(capped <= cal.pretension_n):
            raise DaemonError(f"limits.tension_max_n = {cap:g} N is not above the cables' "
                              f"pretension ({float(np.max(cal.pretension_n)):g} N)")
        return replace(cal, tension_max_n=capped).validated()

    def _load_calibration(self) -> None:
        path = self.cfg.calibration
        if path is None or self._given_cal is not None:
            return
        from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration

        cal = read_calibration(path)
        if not bool(np.all(cal.usable)):
            bad = [a.axis for a in cal.axes if a.status != "ok"]
            raise DaemonError(f"{path}: axes {bad} failed calibration; recalibrate them "
                              "(the daemon drives all 24 joints or none)")
        self.calibration_file = cal
        self.calibration_source = str(path)
        self.axis_cal = self._prepare_calibration(to_axis_calibration(cal))
        self.motion.set_limits(self.axis_cal.joint_limit_rad)
        log.info("calibration %s (created %s, tool %s)", path, cal.created, cal.tool_version)

    def _apply_realtime(self) -> None:
        """The real-time set-up of the loop's thread, after start-up (refusals: warnings)."""
        if self.realtime.empty:
            return
        grant = apply_realtime(self.realtime, gc_guard=self.gc, helpers=self._helper_pids())
        for line in grant.refused:
            log.warning("realtime: %s", line)
        log.info("realtime: scheduler %s, cpus %s, memory locked %s, gc frozen %s, other "
                 "threads %s, helper processes on %s", grant.scheduler, grant.cpus,
                 grant.memory_locked, grant.gc_frozen, grant.other_threads, grant.helper_cpus)
        self.realtime_grant = grant

    def _helper_pids(self) -> list[int]:
        """The worker processes and the telemetry writer (``[realtime] cpus``: kept off the
        loop's CPU)."""
        live = self.live.worker.process.pid if self.live.worker is not None else None
        writer = self.telemetry.process if self.telemetry is not None else None
        return [pid for pid in (live, writer.pid if writer is not None else None,
                                *self.motion.resolver.pids()) if pid is not None]

    # ------------------------------------------------------------------ run
    async def run(self) -> int:
        """Serve until :meth:`request_stop` (SIGTERM); return the exit code (0)."""
        self._load_calibration()
        aio = asyncio.get_running_loop()
        # the socket first (it sets the umask while binding), then the writer process
        self.server = ApiServer(self, self.cfg.api, self.motion.request_limits,
                                stream_hz=self.cfg.limits.stream_hz)
        await self.server.start()
        if self.cfg.web is not None:
            from fo_firmware_host.daemon.web import WebServer

            try:
                self.web = WebServer(self.server, self.cfg.web)
                await self.web.start()
            except BaseException:
                await self.server.close()
                raise
        tel = self.cfg.telemetry
        if tel.enabled:
            self.telemetry = TelemetryWriter(
                tel.directory, n_axes=self.cfg.module.n_axes, n_boards=self.cfg.module.boards,
                chunk_records=tel.chunk_cycles, max_bytes=tel.max_bytes,
                queue_records=tel.queue_cycles).start()
            self.recorder.telemetry = self.telemetry
        if self.install_signals:
            aio.add_signal_handler(signal.SIGTERM, self.request_stop)
            aio.add_signal_handler(signal.SIGINT, self.request_stop)
            aio.add_signal_handler(signal.SIGHUP, self.request_reload)
            aio.add_signal_handler(signal.SIGUSR1, lambda: self.estop("e-stop by SIGUSR1"))
        try:
            tap = self.cfg.tap
            if tap is not None:  # the frame tap (its socket, its log, a writer thread)
                self.tap = FrameTap(
                    socket_path=tap.socket or self.cfg.api.socket.with_name("tap.sock"),
                    log_path=tap.log, log_max_bytes=tap.log_max_bytes,
                    queue_frames=tap.queue_frames, socket_mode=self.cfg.api.mode).start()
            # worker processes before the loop: spawning blocks
            await self.live.start()
            if self.online_correction:
                await self.motion.resolver.start()
            if self.cfg.table:
                await self.motion.load_table(self.cfg.table, None)
            render_warm_up(self.axis_cal)  # a first render must not stall the loop
            self._apply_realtime()
            await self._main()
        finally:
            await self._shutdown()
            if self.install_signals:
                for sig in _SIGNALS:
                    aio.remove_signal_handler(sig)
        return 0

    def request_stop(self) -> None:
        """Shut down cleanly (the SIGTERM path)."""
        log.info("stop requested")
        self.stopping.set()

    def request_reload(self) -> None:
        """Reload the loaded table from disk (the SIGHUP path)."""
        log.info("reload requested (SIGHUP)")
        fut = asyncio.get_running_loop().create_future()
        fut.add_done_callback(lambda f: f.exception() if not f.cancelled() else None)
        self._intents.append(("reload", fut))

    async def _main(self) -> None:
        while not self.stopping.is_set():
            self.notify.watchdog()  # every cycle (rate-limited): a stalled loop is restarted
            if self.loop is None:
                if self.sm.state in (State.CONNECTING, State.CHECKING):
                    await self._connect()
                    self.ready.set()
                    self.notify.ready(self.sm.state.value)
                    if self.loop is None:
                        await self._run_intents_offline()  # answer clear-fault & co. now
                        await self._sleep(RECONNECT_S)
                else:
                    self.ready.set()
                    self.notify.ready(self.sm.state.value)
                    await self._run_intents_offline()
                    await self._sleep(0.05)
                continue
            try:
                await self._cycle()
            except LinkTimeout as exc:  # no SYNC for a few periods: lost only if it lasts
                self._timeouts += 1
                if self._timeouts >= LINK_TIMEOUTS:
                    await self._link_lost(f"{exc} ({self._timeouts} times in a row)")
                else:
                    log.warning("%s (%d in a row)", exc, self._timeouts)
            except (LinkLost, LinkError) as exc:
                await self._link_lost(str(exc))
            else:
                self._timeouts = 0

    async def _sleep(self, seconds: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.stopping.wait(), seconds)

    # ------------------------------------------------------------------ connecting
    async def _connect(self) -> None:
        cfg = self.cfg
        try:
            session = await ModuleSession.open(
                cfg.link, connect_timeout=self.connect_timeout, link_options=self.link_options,
                boards=cfg.module.nodes, axes_per_board=cfg.module.axes_per_board,
                sync_hz=cfg.control.rate_hz)
        except (LinkError, BoardError, OSError) as exc:
            log.warning("cannot connect to %s: %s", cfg.link, exc)
            self.sm.try_handle(Event.LINK_LOST, f"cannot connect: {exc}")
            return
        except FOError as exc:  # schema mismatch, refused board
            self.sm.try_handle(Event.LINK_UP, f"link up on {cfg.link}")
            self._fault(Fault(FaultFlag.CHECK_FAILED, f"check failed: {exc}"))
            return
        self.session = session
        if self.tap is not None:
            self.tap.attach(session.link)
        self.sm.try_handle(Event.LINK_UP, f"link up on {cfg.link}")
        try:
            problem = self._check_module(session)
            if problem:
                await session.link.close()
                self.session = None
                self._fault(Fault(FaultFlag.CHECK_FAILED, problem), Event.CHECK_FAILED)
                return
            degraded = (DegradedAxes(self.axis_cal, self.controller_config.max_invalid)
                        if cfg.control.degraded == "allow" else None)
            law = self.controller_config if self._controller_given or not session.classic \
                else ControllerConfig.classic()  # classic CAN's slower, delayed cycle
            loop = ControlLoop(session, AxisController(self.axis_cal, law),
                               max_stale_cycles=max(0, cfg.control.silent_board_cycles - 1),
                               degraded=degraded)
            await loop.start()
            loop.enter_safe()
            problem = await self._look_at_rest(loop)
        except (LinkError, BoardError) as exc:
            await self._drop_link(f"start failed: {exc}")
            self.sm.try_handle(Event.LINK_LOST, f"start failed: {exc}")
            return
        self.loop = loop
        self.force_safe()
        self.supervisor.reset()
        if problem:
            self._fault(Fault(FaultFlag.CHECK_FAILED, problem), Event.CHECK_FAILED)
        elif self.sm.state is State.CHECKING:
            self.sm.handle(Event.CHECK_OK, "boards, fingerprints and calibration checked")

    async def _look_at_rest(self, loop: ControlLoop) -> str:
        """The start-up check (:mod:`.startup_check`), motors off: '' or why it refuses."""
        report = await startup_check.look(loop, calibrated=self.calibration_source != "nominal")
        self.startup = report
        for finding in report.findings:
            log.log(logging.ERROR if finding.severity == "refuse" else logging.WARNING,
                    "start-up check: %s", finding.line)
        refused = report.refusals
        return "check failed: " + "; ".join(f.line for f in refused) if refused else ""

    def _check_module(self, session: ModuleSession) -> str:
        """'' if the module is the one configured and calibrated for, else the reason."""
        serials = []
        for node in self.cfg.module.nodes:
            view = session.boards.get(node)
            if view is None or not view.usable:
                return f"check failed: board {node} not usable"
            if view.axis_count not in (None, self.cfg.module.axes_per_board):
                return (f"check failed: board {node} has {view.axis_count} axes, the config "
                        f"says {self.cfg.module.axes_per_board}")
            serials.append((node, int(view.serial_number or 0)))
        if self.calibration_file is not None:
            from fo_firmware_host.calibration.file import check_matches

            try:
                check_matches(self.calibration_file, serials)
            except FileFormatError as exc:
                return f"check failed: {exc}"
        return ""

    async def _drop_link(self, reason: str) -> None:
        session = self.session
        self.loop = None
        self.session = None
        if session is not None:
            with contextlib.suppress(Exception):
                await session.link.close()
        log.warning("link dropped: %s", reason)

    async def _link_lost(self, reason: str) -> None:
        self.links_lost += 1
        text = f"link lost: {reason}"
        if self.sm.state is State.ENABLED:
            self._fault(Fault(FaultFlag.LINK_LOST, text), Event.LINK_LOST)
        else:
            if not self.sm.latched:
                self.faults |= FaultFlag.LINK_LOST
            self.sm.try_handle(Event.LINK_LOST, text)
        self.motion.player.stop(self.now)
        await self._drop_link(text)

    # ------------------------------------------------------------------ the cycle
    def force_safe(self) -> None:
        """Every motor OFF from the very next send (replaces the commands already computed)."""
        if self.loop is not None:
            self.loop.enter_safe()

    async def _cycle(self) -> None:
        loop = self.loop
        assert loop is not None
        sections = self.sections
        sections.start()
        if self._intents:
            await self._run_intents()
            if self.loop is None:
                return
        sections.lap("intents")
        if self.sm.state is not State.ENABLED and not loop.safe:
            self.force_safe()
        setpoint: tuple[Any, ...] = ()
        if self.sm.state is State.ENABLED:
            self._ramp_step()
        if self.sm.state is State.ENABLED:
            period = (self.session.sync_period if self.session is not None else None) or (
                1.0 / self.cfg.control.rate_hz)
            p, v, a = self.motion.setpoint(self.now + period, loop.setpoint_rad)
            setpoint = (self.render.setpoint(self.motion, self.last_tick, self.now, p), v, a)
        sections.lap("motion")
        tick = await loop.tick(*setpoint)
        sections.lap("tick")
        self.now = tick.t
        self.last_tick = tick
        if self._estop_pending is not None:
            self.estop_latency_cycles.append(tick.cycle - self._estop_pending)
            self._estop_pending = None
        self._supervise(tick)
        sections.lap("supervise")
        session = self.session
        boards = session.boards if session is not None else {}
        self.recorder.record(tick, boards, self.sm.state, self.faults, self.render.rendered)
        sections.lap("telemetry")
        self._publish()
        sections.lap("publish")
        self.motion.correct(self.now)
        motion = self.motion.player.motion
        self.live.step(tick.t, tick.measured_rad, motion.target, motion.serial)
        self.gc.idle()  # the commands are out: the slack until the next SYNC
        sections.lap("live_shape")
        if session is None or session.link.lockstep:
            # let the API in: a lockstep link never waits for real (a real-time one yields
            # to the API in every wait for its feedback, so an extra turn costs ~20 us)
            await asyncio.sleep(0)
            time.sleep(0)  # and let worker threads take the GIL (table loads, the tap)
        sections.lap("api")

    def _supervise(self, tick: LoopTick) -> None:
        loop, session = self.loop, self.session
        assert loop is not None and session is not None
        fault = self.supervisor.observe(
            tick, faulted_boards=loop.faulted_boards, boards=session.boards,
            encoder_faulted=loop.controller.gate.faulted, loop_fault=loop.fault,
            enabled=self.sm.state is State.ENABLED,
            # CHECKING: the check a clear-fault queued runs before the loop is judged again
            latched=self.sm.latched or self.sm.state is State.CHECKING)
        if fault is not None:
            self._fault(fault)
        if loop.degraded is not None and loop.degraded.any_degraded:
            for a, err in loop.degraded.announce():
                log.warning("axis %d: joint encoder failed, the axis runs degraded on its motor "
                            "encoder (expected accuracy +-%.2f deg)", a, np.degrees(err))

    def _fault(self, fault: Fault, event: Event = Event.FAULT) -> None:
        """Latch FAULT with the fault's reason; motors OFF from the next send; the motion ends."""
        if not self.sm.latched:
            self.faults |= fault.flag
        self.force_safe()
        self.sm.try_handle(event, fault.reason)
        self.motion.player.stop(self.now)
        self.motion.end_ramp({**self.state_result(), "note": "fault: " + fault.reason})

    def _ramp_step(self) -> None:
        fut = self.motion.ramp_done(self.now)
        if fut is None:
            return
        self.force_safe()
        self.sm.try_handle(Event.DISABLE, "disabled")
        if not fut.done():
            fut.set_result(self.state_result())

    def estop(self, reason: str = "e-stop") -> dict[str, Any]:
        """Motors OFF from the very next send; latched until clear-fault."""
        self.force_safe()
        if self.sm.state is not State.STOPPED:
            if not self.sm.latched:
                self.faults |= FaultFlag.ESTOP
            self.sm.handle(Event.ESTOP, reason)
        self.motion.player.stop(self.now)
        self.motion.end_ramp({**self.state_result(), "note": reason})
        if self.last_tick is not None and self._estop_pending is None:
            self._estop_pending = self.last_tick.cycle
        return self.state_result()

    # ------------------------------------------------------------------ intents
    async def queue_intent(self, kind: str, rid: api.RequestId) -> dict[str, Any]:
        """Have the loop task run ``kind`` (enable, check) before its next cycle; its answer."""
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._intents.append((kind, fut))
        try:
            return await asyncio.wait_for(asyncio.shield(fut), INTENT_TIMEOUT_S)
        except TimeoutError:
            raise ApiError(ErrorCode.INTERNAL, f"{kind}: the loop did not answer within "
                           f"{INTENT_TIMEOUT_S:g} s", rid) from None

    async def _run_intents(self) -> None:
        intents, self._intents = self._intents, []
        for kind, fut in intents:
            try:
                result = await self._intent(kind)
            except (LinkLost, LinkError) as exc:
                if not fut.done():
                    fut.set_exception(ApiError(ErrorCode.BAD_STATE, f"{kind}: {exc}"))
                await self._link_lost(str(exc))
                return
            except FOError as exc:
                if not fut.done():
                    fut.set_exception(exc)
                continue
            if not fut.done():
                fut.set_result(result)

    async def _run_intents_offline(self) -> None:
        intents, self._intents = self._intents, []
        for kind, fut in intents:
            if kind == "reload":
                with contextlib.suppress(FOError):
                    await self._reload()
                if not fut.done():
                    fut.set_result({"reloaded": True})
            elif kind == "check" and not fut.done():
                fut.set_result(self.state_result())
            elif not fut.done():
                fut.set_exception(ApiError(ErrorCode.BAD_STATE, f"{kind}: no link to the module"))

    async def _intent(self, kind: str) -> dict[str, Any]:
        loop = self.loop
        assert loop is not None
        if kind == "enable":
            if self.sm.state is not State.IDLE:
                raise TransitionRefused(self.sm.state, Event.ENABLE)
            await loop.clear_faults()  # bumpless restart: setpoint := measured
            self.motion.player.reset(loop.measured_rad, self.now)
            self.supervisor.reset()
            self.sm.handle(Event.ENABLE, "enabled by a client")
            return self.state_result()
        if kind == "check":
            if self.sm.state is not State.CHECKING:
                return self.state_result()
            await loop.clear_faults()
            self.force_safe()
            problem = self._check_module(loop.session) or await self._look_at_rest(loop)
            if problem:
                self._fault(Fault(FaultFlag.CHECK_FAILED, problem), Event.CHECK_FAILED)
            else:
                self.faults = FaultFlag.NONE
                self.sm.handle(Event.CHECK_OK, "faults cleared, module checked")
            return self.state_result()
        if kind == "reload":
            return await self._reload()
        raise AssertionError(kind)

    async def _reload(self) -> dict[str, Any]:
        result = await self.motion.reload()
        self.report.forget()
        return result

    # ------------------------------------------------------------------ DaemonHandler
    def motion_active(self) -> bool:
        return self.sm.state is State.ENABLED and self.motion.player.active(self.now)

    def client_gone(self, client: ClientInfo) -> None:
        if client.id != self.motion_client:
            return
        self.motion_client = None
        if self.sm.state is State.ENABLED and self.motion.player.motion.kind == "stream":
            log.info("client %d gone: its stream stops, the display holds", client.id)
            self.motion.client_gone(self.now)

    async def handle(self, client: ClientInfo, request: api.AnyRequest) -> Mapping[str, Any]:
        return await HANDLERS.serve(self, client, request)

    # ------------------------------------------------------------------ status
    def _publish(self) -> None:
        server = self.server
        if server is not None:  # the event is built and sent after the next commands are out
            server.publish_soon(time.monotonic(), self._event_data)

    def _event_data(self) -> dict[str, Any]:
        return event_data(self.recorder.last_record(), self.report.module())

    def state_result(self) -> dict[str, Any]:
        """State, reason and the latched fault flags (the answer of state changes)."""
        return {"state": self.sm.state.value, "reason": self.sm.reason,
                "faults": [f.name for f in FaultFlag if f and self.faults & f]}

    def status(self) -> dict[str, Any]:
        """The status reply (see :class:`~.figures.StatusReport`)."""
        return self.report.status()

    # ------------------------------------------------------------------ shutdown
    async def _shutdown(self) -> None:
        """Ramp down, motors off, NMT stop, flush telemetry, close the server."""
        self.notify.stopping()
        self.gc.disarm()
        player = self.motion.player
        try:
            if self.loop is not None and self.sm.state is State.ENABLED:
                player.stop(self.now)
                deadline = self.now + RAMP_S
                while player.moving(self.now) and self.now < deadline:
                    await self._cycle()
            if self.loop is not None:
                self.force_safe()
                for _ in range(3):  # OFF on the wire, feedback still recorded
                    await self._cycle()
                if self.loop is not None:
                    await self.loop.stop()
        except (FOError, OSError) as exc:
            log.warning("shutdown: %s (the boards' watchdogs stop the motors)", exc)
        self.sm.try_handle(Event.SHUTDOWN, "shutdown")
        for _, fut in self._intents:
            if not fut.done():
                fut.set_exception(ApiError(ErrorCode.BAD_STATE, "daemon stopping"))
        self._intents.clear()
        if self.telemetry is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.telemetry.close)
        if self.web is not None:
            await self.web.close()
        if self.server is not None:
            await self.server.close()
        if self.session is not None:
            with contextlib.suppress(Exception):
                await self.session.link.close()
        if self.tap is not None:
            self.tap.close()
        self.loop = None
        self.session = None
        self.live.close()
        self.motion.resolver.close()
        log.info("stopped")


def run_daemon(cfg: DaemonConfig, **options: Any) -> int:
    """Run the daemon in a fresh event loop with the signal handlers installed."""

    async def main() -> int:
        daemon = Daemon(cfg, install_signals=True, **options)
        return await daemon.run()

    return asyncio.run(main())


__all__ = ["SHAPE_HZ", "Daemon", "DaemonError", "run_daemon"]
