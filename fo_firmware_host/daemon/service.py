"""The daemon: owns the link, the session and the control loop; plays shapes; watches safety.

    daemon = Daemon(load_config("daemon.toml"))
    exit_code = await daemon.run()          # until SIGTERM (or daemon.request_stop())

How it works. One asyncio task runs everything that touches the module, one
SYNC at a time (``_main``): connect (CONNECTING -> CHECKING: boards,
fingerprints, calibration serials -> IDLE), then per cycle

1. apply the intents the API queued (enable, disable ramp, clear-fault,
   reload): they need the session, so only this task runs them;
2. ``ControlLoop.tick``: send the commands computed last cycle, wait for this
   SYNC's feedback, compute the next commands for the player's setpoint
   (ENABLED) or hold the safe state (every other state: all motors OFF);
3. map the tick to safety events (:meth:`Daemon._supervise`): a board the loop
   faulted (silent/offline -> BOARD_SILENT; FAULT state, reboot -> BOARD_FAULT),
   an axis whose encoder the controller faulted (ENCODER_INVALID), a tension
   command on the envelope too long (OVER_TENSION), ``late_fault_cycles`` late
   cycles in a row (OVERRUN); a lost link (LINK_LOST) comes as an exception.
   Each fault latches FAULT with its reason (:class:`StateMachine` keeps the
   first) and puts the loop in the safe state at once;
4. one telemetry record (every cycle) and, when due, a telemetry event;
5. the live shape: every ``1/shape_hz`` s the measured angles go to a worker
   process that closes the kinematic loops around them and measures dm/am
   against the wanted surface and the deviation from the solver's pose
   (:mod:`.live`).

API requests (:meth:`Daemon.handle`) run on the same event loop between two
cycles. They change the player or queue an intent; ``estop`` puts the loop in
the safe state *inside* the request (the commands already computed for the
next send are replaced by OFF commands), so the very next send is OFF: on
the wire within one cycle of the request, two at most. Nothing re-enables
the motors except a client's ``enable`` from IDLE.

Safety lines, in order: the parser refuses NaN and out-of-limit targets; every
table entry is checked with the same :func:`check_joint_targets` at load (and
entries the solver did not converge are refused); interpolated targets are
checked again; the player clamps to the joint range; the loop clamps again.
Joint limits are ``min(config, calibration)``; the tension cap is
``min(calibration, config)``.

SIGTERM: stop the motion at the acceleration limit (bounded ramp), motors OFF
on the wire, NMT stop, flush telemetry, close the API server, exit 0. SIGHUP:
reload the loaded table (and the start table) from disk.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import logging
import multiprocessing
import signal
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.controller import AxisController, AxisStatus, ControllerConfig
from fo_firmware_host.control.loop import ControlLoop, LoopTick
from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ApiError, ErrorCode, RequestLimits
from fo_firmware_host.daemon.config import DaemonConfig
from fo_firmware_host.daemon.live import SettleTracker, ShapeReport, measure, warm_up
from fo_firmware_host.daemon.player import ShapeIndex, ShapePlayer, Target, finite_or_hold
from fo_firmware_host.daemon.server import ApiServer, ClientInfo
from fo_firmware_host.daemon.state import (
    Event,
    FaultFlag,
    State,
    StateMachine,
    TransitionRefused,
)
from fo_firmware_host.daemon.telemetry import (
    STATE_CODE,
    TelemetryWriter,
    event_data,
    record_dtype,
)
from fo_firmware_host.errors import BoardError, LinkError, LinkLost, LinkTimeout
from fo_firmware_host.session import ModuleSession
from protocol import as5040
from protocol.errors import FileFormatError, FOError
from protocol.schema import STOPPING_FAULTS

log = logging.getLogger("fo.daemon")

FloatArray = NDArray[np.float64]

SHAPE_HZ = 25.0
"""Default live-shape rate (forward kinematics of the measured angles), Hz."""
RAMP_S = 0.5
"""Longest ramp-down (motion brought to rest) before the motors go off (disable, SIGTERM)."""
INTENT_TIMEOUT_S = 3.0
STATUS_CACHE_S = 0.5
"""The costly parts of a status reply (loop/link percentiles, boards, table) are this fresh."""
RECONNECT_S = 0.5
LINK_TIMEOUTS = 3
"""Consecutive SYNC timeouts (each 5 SYNC periods, >= 20 ms) that mean the link is lost."""
_SAT_LONG = np.uint8(int(AxisStatus.SATURATED_LONG))
#: AS5040 word -> telemetry verdict code (one lookup per cycle instead of the bit logic).


def recent_summary(hist: Any, last: int = 2048) -> dict[str, Any]:
    """p50/p99/max (us) of the newest ``last`` samples of a link Histogram.

    ``Histogram.summary`` sorts its whole ring (up to 131072 samples: tens of ms);
    this runs between two cycles, so it must stay in the tens of microseconds.
    """
    count = int(hist.count)
    if not count:
        return {"count": 0}
    data = hist.samples()
    k = min(last, count, len(data))
    recent = data[np.arange(count - k, count) % len(data)]
    p50, p99 = np.percentile(recent, [50, 99])
    return {"count": count, "window": k, "p50_us": round(float(p50) * 1e6, 1),
            "p99_us": round(float(p99) * 1e6, 1), "max_us": round(float(recent.max()) * 1e6, 1)}


def link_figures(stats: Any) -> dict[str, Any]:
    """``LinkStats.as_dict`` without its full-ring percentiles (see :func:`recent_summary`)."""
    out: dict[str, Any] = {f.name: getattr(stats, f.name) for f in dataclasses.fields(stats)
                           if isinstance(getattr(stats, f.name), int)}
    framing = stats.framing()
    if framing:
        out["framing"] = framing
        out["crc_errors"] = framing.get("crc_errors", 0)
        out["seq_gaps"] = framing.get("seq_gaps", 0)
    out["sync_to_feedback"] = recent_summary(stats.sync_to_feedback)
    out["feedback_to_command"] = recent_summary(stats.feedback_to_command)
    return out


def loop_figures(stats: Any) -> dict[str, Any]:
    """``LoopStats.as_dict`` with cheap (recent-window) latency and compute summaries."""
    return {"cycles": stats.cycles, "late": stats.late, "stale": stats.stale,
            "skipped_syncs": stats.skipped_syncs, "board_faults": stats.board_faults,
            "safe_entries": stats.safe_entries, "latency": recent_summary(stats.latency),
            "compute": recent_summary(stats.compute)}


class DaemonError(FOError):
    """The daemon cannot start (configuration, calibration or table refused)."""


def _resolve_online(seed: Any, shape: Any) -> Any:
    """Warm re-solve of ``shape`` from ``seed`` (runs in the worker process)."""
    from fo_firmware_host.kinematics import ik

    return ik.resolve(seed, shape.surface())


class Daemon:
    """The `fo daemon` service (a :class:`~fo_firmware_host.daemon.server.DaemonHandler`)."""

    def __init__(self, cfg: DaemonConfig, *, calibration: AxisCalibration | None = None,
                 controller_config: ControllerConfig | None = None,
                 shape_hz: float = SHAPE_HZ, link_options: Mapping[str, Any] | None = None,
                 connect_timeout: float = 1.0, install_signals: bool = False,
                 online_correction: bool = True) -> None:
        self.cfg = cfg
        self.sm = StateMachine()
        self.faults = FaultFlag.NONE
        self.controller_config = controller_config or ControllerConfig()
        self.shape_hz = shape_hz
        self.link_options = dict(link_options or {})
        self.connect_timeout = connect_timeout
        self.install_signals = install_signals
        self.online_correction = online_correction
        self.calibration_file: Any = None
        self.calibration_source = "nominal"
        self._given_cal = calibration
        self.axis_cal = self._prepare_calibration(calibration or AxisCalibration())
        self.joint_limit = np.minimum(cfg.limits.joint_rad, self.axis_cal.joint_limit_rad)
        self.request_limits = RequestLimits.symmetric(self.joint_limit.tolist(),
                                                      cfg.module.n_axes)
        self.player = ShapePlayer(cfg.limits.velocity_rad_s, cfg.limits.acceleration_rad_s2,
                                  self.joint_limit)
        self.index: ShapeIndex | None = None
        self.server: ApiServer | None = None
        self.telemetry: TelemetryWriter | None = None
        self.session: ModuleSession | None = None
        self.loop: ControlLoop | None = None
        self.settle = SettleTracker()
        self.shape: ShapeReport | None = None
        self.started = time.time()
        self.now = 0.0
        """The loop's clock at the last tick (link clock: simulated on a lockstep emulator)."""
        self.last_tick: LoopTick | None = None
        self.stopping = asyncio.Event()
        self.ready = asyncio.Event()
        """Set once the API listens and the first connection attempt is over."""
        self._intents: list[tuple[str, asyncio.Future[dict[str, Any]]]] = []
        self._late_run = 0
        self._timeouts = 0
        self._ramp: tuple[float, asyncio.Future[dict[str, Any]] | None] | None = None
        self._motion_client: int | None = None
        self._pool: concurrent.futures.Executor | None = None
        self._solver_pool: concurrent.futures.Executor | None = None
        self._shape_future: concurrent.futures.Future[ShapeReport] | None = None
        self._shape_target: Target | None = None
        self._shape_serial = 0
        self._shape_due = 0.0
        self._warm: FloatArray | None = None
        self._correction: concurrent.futures.Future[Any] | None = None
        self._correction_for: tuple[int, Target] | None = None
        self._rate_window: collections.deque[tuple[float, int]] = collections.deque(maxlen=1001)
        self._events_cycle = 0
        self._record: dict[str, Any] | None = None
        self._status_cache: tuple[float, Any, dict[str, Any]] | None = None
        self.estop_latency_cycles: list[int] = []
        self._estop_pending: int | None = None
        self.links_lost = 0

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
            if self._given_cal is not None:
                self.calibration_source = "given"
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
        self.joint_limit = np.minimum(self.cfg.limits.joint_rad, self.axis_cal.joint_limit_rad)
        self.request_limits = RequestLimits.symmetric(self.joint_limit.tolist(),
                                                      self.cfg.module.n_axes)
        self.player = ShapePlayer(self.cfg.limits.velocity_rad_s,
                                  self.cfg.limits.acceleration_rad_s2, self.joint_limit)
        log.info("calibration %s (created %s, tool %s)", path, cal.created, cal.tool_version)

    # ------------------------------------------------------------------ run
    async def run(self) -> int:
        """Serve until :meth:`request_stop` (SIGTERM); return the exit code (0)."""
        self._load_calibration()
        aio = asyncio.get_running_loop()
        # the socket first (it sets the umask while binding), then the writer thread
        self.server = ApiServer(self, self.cfg.api, self.request_limits,
                                stream_hz=self.cfg.limits.stream_hz)
        await self.server.start()
        tel = self.cfg.telemetry
        if tel.enabled:
            self.telemetry = TelemetryWriter(
                tel.directory, n_axes=self.cfg.module.n_axes, n_boards=self.cfg.module.boards,
                chunk_records=tel.chunk_cycles, max_bytes=tel.max_bytes,
                queue_records=tel.queue_cycles).start()
        if self.install_signals:
            aio.add_signal_handler(signal.SIGTERM, self.request_stop)
            aio.add_signal_handler(signal.SIGINT, self.request_stop)
            aio.add_signal_handler(signal.SIGHUP, self.request_reload)
        # worker processes (the kinematics must not hold the loop's GIL): one for the live
        # shape, one for online re-solves (seconds when IPOPT runs); started now, because
        # spawning blocks, which must not happen mid-loop
        ctx = multiprocessing.get_context("forkserver")
        if self.shape_hz > 0:
            self._pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx)
            await asyncio.wrap_future(self._pool.submit(warm_up))
        if self.online_correction:
            self._solver_pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=ctx)
            await asyncio.wrap_future(self._solver_pool.submit(warm_up))
        try:
            if self.cfg.table:
                await self._load_table(self.cfg.table, None)
            await self._main()
        finally:
            await self._shutdown()
            if self.install_signals:
                for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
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
            if self.loop is None:
                if self.sm.state in (State.CONNECTING, State.CHECKING):
                    await self._connect()
                    self.ready.set()
                    if self.loop is None:
                        await self._run_intents_offline()  # answer clear-fault & co. now
                        await self._sleep(RECONNECT_S)
                else:
                    self.ready.set()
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
            self._fault(FaultFlag.CHECK_FAILED, f"check failed: {exc}")
            return
        self.session = session
        self.sm.try_handle(Event.LINK_UP, f"link up on {cfg.link}")
        try:
            problem = self._check_module(session)
            if problem:
                await session.link.close()
                self.session = None
                self._fault(FaultFlag.CHECK_FAILED, problem, event=Event.CHECK_FAILED)
                return
            loop = ControlLoop(session, AxisController(self.axis_cal, self.controller_config),
                               max_stale_cycles=max(0, cfg.control.silent_board_cycles - 1))
            await loop.start()
        except (LinkError, BoardError) as exc:
            await self._drop_link(f"start failed: {exc}")
            self.sm.try_handle(Event.LINK_LOST, f"start failed: {exc}")
            return
        self.loop = loop
        self._force_safe()
        self._late_run = 0
        if self.sm.state is State.CHECKING:
            self.sm.handle(Event.CHECK_OK, "boards, fingerprints and calibration checked")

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
            self._fault(FaultFlag.LINK_LOST, text, event=Event.LINK_LOST)
        else:
            if not self.sm.latched:
                self.faults |= FaultFlag.LINK_LOST
            self.sm.try_handle(Event.LINK_LOST, text)
        self.player.stop(self.now)
        await self._drop_link(text)

    # ------------------------------------------------------------------ the cycle
    def _force_safe(self) -> None:
        """Every motor OFF from the very next send (replaces the commands already computed)."""
        loop = self.loop
        if loop is None:
            return
        loop.enter_safe()

    async def _cycle(self) -> None:
        loop = self.loop
        assert loop is not None
        if self._intents:
            await self._run_intents()
            if self.loop is None:
                return
        enabled = self.sm.state is State.ENABLED
        if not enabled and not loop.safe:
            self._force_safe()
        if enabled:
            self._ramp_step()
            enabled = self.sm.state is State.ENABLED
        if enabled:
            period = (self.session.sync_period if self.session is not None else None) or (
                1.0 / self.cfg.control.rate_hz)
            p, v, a = self.player.sample(self.now + period)
            p = finite_or_hold(np.clip(p, -self.joint_limit, self.joint_limit),
                               loop.setpoint_rad)
            v = np.where(np.isfinite(v), v, 0.0)
            a = np.where(np.isfinite(a), a, 0.0)
            tick = await loop.tick(p, v, a)
        else:
            tick = await loop.tick()
        self.now = tick.t
        self.last_tick = tick
        if self._estop_pending is not None:
            self.estop_latency_cycles.append(tick.cycle - self._estop_pending)
            self._estop_pending = None
        self._supervise(tick)
        self._record_tick(tick)
        self._publish(tick)
        self._live(tick)
        await asyncio.sleep(0)  # let the API in (a lockstep link never waits for real)
        if self.session is not None and self.session.link.lockstep:
            time.sleep(0)  # and let worker threads take the GIL (table loads, telemetry)

    def _supervise(self, tick: LoopTick) -> None:
        loop = self.loop
        session = self.session
        assert loop is not None and session is not None
        ctl = self.cfg.control
        self._late_run = self._late_run + 1 if tick.late else 0
        if self.sm.latched or self.sm.state is State.CHECKING:
            return  # CHECKING: a clear-fault's check (queued) clears the loop's faults first
        if loop.faulted_boards:
            node = min(loop.faulted_boards)
            view = session.boards.get(node)
            label = view.label() if view is not None else f"board {node}"
            bits = view.faults if view is not None else frozenset()
            stopping = sorted(b.name for b in bits if b in STOPPING_FAULTS)
            if stopping:
                self._fault(FaultFlag.BOARD_FAULT, f"{label}: fault {', '.join(stopping)}")
            elif view is None or not view.online or node in tick.missing_boards:
                self._fault(FaultFlag.BOARD_SILENT,
                            f"{label}: no feedback for {ctl.silent_board_cycles} cycles "
                            "(silent or offline)")
            else:
                self._fault(FaultFlag.BOARD_FAULT, f"{label}: rebooted or not operational")
            return
        for node, bits in tick.board_faults.items():
            stopping = sorted(b.name for b in bits if b in STOPPING_FAULTS)
            if stopping:
                view = session.boards.get(node)
                label = view.label() if view is not None else f"board {node}"
                self._fault(FaultFlag.BOARD_FAULT, f"{label}: fault {', '.join(stopping)}")
                return
        if self.sm.state is not State.ENABLED:
            return
        faulted = loop.controller.gate.faulted
        if faulted.any():
            axis = int(np.flatnonzero(faulted)[0])
            self._fault(FaultFlag.ENCODER_INVALID,
                        f"axis {axis}: {loop.controller.config.max_invalid} invalid AS5040 "
                        "samples in a row")
            return
        sat = tick.status & _SAT_LONG
        if sat.any():
            axis = int(np.flatnonzero(sat)[0])
            self._fault(FaultFlag.OVER_TENSION,
                        f"axis {axis}: tension command on the limit for more than "
                        f"{loop.controller.config.max_saturated_s:g} s")
            return
        if self._late_run >= ctl.late_fault_cycles:
            self._fault(FaultFlag.OVERRUN, f"loop overrun: {self._late_run} late cycles in a row")

    def _fault(self, flag: FaultFlag, reason: str, event: Event = Event.FAULT) -> None:
        """Latch FAULT with ``reason``; motors OFF from the next send; the motion ends."""
        if not self.sm.latched:
            self.faults |= flag
        self._force_safe()
        self.sm.try_handle(event, reason)
        self.player.stop(self.now)
        self._fail_ramp("fault: " + reason)

    # ------------------------------------------------------------------ intents
    async def _queue(self, kind: str, rid: api.RequestId) -> dict[str, Any]:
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
                fut.set_result(self._state_result())
            elif not fut.done():
                fut.set_exception(ApiError(ErrorCode.BAD_STATE, f"{kind}: no link to the module"))

    async def _intent(self, kind: str) -> dict[str, Any]:
        loop = self.loop
        assert loop is not None
        if kind == "enable":
            if self.sm.state is not State.IDLE:
                raise TransitionRefused(self.sm.state, Event.ENABLE)
            await loop.clear_faults()  # bumpless restart: setpoint := measured
            self.player.reset(loop.measured_rad, self.now)
            self._late_run = 0
            self.sm.handle(Event.ENABLE, "enabled by a client")
            return self._state_result()
        if kind == "check":
            if self.sm.state is not State.CHECKING:
                return self._state_result()
            await loop.clear_faults()
            self._force_safe()
            problem = self._check_module(loop.session)
            if problem:
                self._fault(FaultFlag.CHECK_FAILED, problem, event=Event.CHECK_FAILED)
            else:
                self.faults = FaultFlag.NONE
                self.sm.handle(Event.CHECK_OK, "faults cleared, module checked")
            return self._state_result()
        if kind == "reload":
            return await self._reload()
        raise AssertionError(kind)

    def _ramp_step(self) -> None:
        if self._ramp is None:
            return
        deadline, fut = self._ramp
        if self.player.moving(self.now) and self.now < deadline:
            return
        self._ramp = None
        self._force_safe()
        self.sm.try_handle(Event.DISABLE, "disabled")
        if fut is not None and not fut.done():
            fut.set_result(self._state_result())

    def _fail_ramp(self, reason: str) -> None:
        if self._ramp is not None:
            _, fut = self._ramp
            self._ramp = None
            if fut is not None and not fut.done():
                fut.set_result({**self._state_result(), "note": reason})

    # ------------------------------------------------------------------ tables
    async def _load_table(self, name: str, rid: api.RequestId) -> dict[str, Any]:
        from fo_firmware_host.tables import read_table

        path = Path(self.cfg.tables) / name
        if not path.is_file():
            raise ApiError(ErrorCode.NOT_FOUND, f"no table {name!r} in {self.cfg.tables}", rid)
        try:
            table = await asyncio.get_running_loop().run_in_executor(None, read_table, path)
        except FileFormatError as exc:
            raise ApiError(ErrorCode.BAD_STATE, f"table refused: {exc}", rid) from None
        index = ShapeIndex(table, self.request_limits, name)
        self.index = index
        self._status_cache = None
        for r in index.refused:
            log.warning("table %s: entry %d (%s) refused: %s", name, r.index, r.name, r.reason)
        log.info("table %s: %d entries, %d playable", name, len(table), len(index.playable))
        return index.summary()

    async def _reload(self) -> dict[str, Any]:
        name = self.index.name if self.index is not None else self.cfg.table
        if not name:
            return {"reloaded": False}
        try:
            return {"reloaded": True, **await self._load_table(name, None)}
        except ApiError as exc:
            log.error("reload of %s failed (keeping the loaded table): %s", name, exc.message)
            raise

    def _need_index(self, rid: api.RequestId) -> ShapeIndex:
        if self.index is None:
            raise ApiError(ErrorCode.NOT_FOUND, "no table loaded (load-table first)", rid)
        return self.index

    def _target(self, rid: api.RequestId, *, shape: str | None = None, entry: int | None = None,
                angles: tuple[float, ...] | None = None,
                surface: api.SurfaceTarget | None = None) -> Target:
        if angles is not None:
            q = api.check_joint_targets(angles, self.request_limits, rid)
            return Target(np.array(q), "angles")
        index = self._need_index(rid)
        if shape is not None:
            return index.by_name(shape, rid)
        if entry is not None:
            return index.by_index(entry, rid)
        assert surface is not None
        return index.by_surface(surface, rid)

    # ------------------------------------------------------------------ DaemonHandler
    def motion_active(self) -> bool:
        return self.sm.state is State.ENABLED and self.player.active(self.now)

    def client_gone(self, client: ClientInfo) -> None:
        if client.id != self._motion_client:
            return
        self._motion_client = None
        kind = self.player.motion.kind
        if kind in ("stream", "play") and self.sm.state is State.ENABLED:
            log.info("client %d gone: its %s stops, the display holds", client.id, kind)
            self.player.stop(self.now)

    async def handle(self, client: ClientInfo, request: api.AnyRequest) -> Mapping[str, Any]:
        rid = request.id
        if isinstance(request, api.Status):
            return self.status()
        if isinstance(request, api.Estop):
            return self.estop(f"e-stop from client {client.id} ({client.peer})")
        if isinstance(request, api.Disable):
            return await self._disable(rid)
        if isinstance(request, api.Enable):
            if self.sm.state is not State.IDLE:
                raise TransitionRefused(self.sm.state, Event.ENABLE)
            return await self._queue("enable", rid)
        if isinstance(request, api.ClearFault):
            if not self.sm.latched:
                raise ApiError(ErrorCode.BAD_STATE,
                               f"clear-fault: nothing latched (state {self.sm.state.value})", rid)
            self.sm.handle(Event.CLEAR_FAULT, f"clear-fault from client {client.id}")
            self.faults = FaultFlag.NONE
            return await self._queue("check", rid)
        if isinstance(request, api.LoadTable):
            return await self._load_table(request.table, rid)
        if isinstance(request, api.SetGains):
            return self._set_gains(request)
        if isinstance(request, (api.GotoShape, api.Play, api.StreamShapes)):
            if self.sm.state is not State.ENABLED:
                raise ApiError(ErrorCode.BAD_STATE,
                               f"{api.OP_OF[type(request)]}: not enabled "
                               f"(state {self.sm.state.value})", rid)
            if self._ramp is not None:
                raise ApiError(ErrorCode.BAD_STATE, "disabling: motion refused", rid)
            result = self._motion(request)
            self._motion_client = client.id
            return result
        raise ApiError(ErrorCode.UNKNOWN_OP, f"{type(request).__name__} is not served here", rid)

    def estop(self, reason: str = "e-stop") -> dict[str, Any]:
        """Motors OFF from the very next send; latched until clear-fault."""
        self._force_safe()
        if self.sm.state is not State.STOPPED:
            if not self.sm.latched:
                self.faults |= FaultFlag.ESTOP
            self.sm.handle(Event.ESTOP, reason)
        self.player.stop(self.now)
        self._fail_ramp(reason)
        if self.last_tick is not None and self._estop_pending is None:
            self._estop_pending = self.last_tick.cycle
        return self._state_result()

    async def _disable(self, rid: api.RequestId) -> dict[str, Any]:
        if self.sm.state is not State.ENABLED:
            self.sm.try_handle(Event.DISABLE, "disable")
            return self._state_result()
        if self._ramp is None:
            fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
            self.player.stop(self.now)
            self._ramp = (self.now + RAMP_S, fut)
        ramp = self._ramp
        assert ramp is not None and ramp[1] is not None
        try:
            return await asyncio.wait_for(asyncio.shield(ramp[1]), INTENT_TIMEOUT_S)
        except TimeoutError:  # the loop is not ticking: off regardless
            self._force_safe()
            self.sm.try_handle(Event.DISABLE, "disabled (loop not ticking)")
            return self._state_result()

    def _motion(self, request: api.GotoShape | api.Play | api.StreamShapes) -> dict[str, Any]:
        rid, now = request.id, self.now
        if isinstance(request, api.GotoShape):
            target = self._target(rid, shape=request.shape, entry=request.entry,
                                  angles=request.angles, surface=request.surface)
            result = self.player.goto(target, now, request.duration_s)
            serial = self.player.motion.serial
            self.settle.start(now, serial)
            self._start_correction(serial, target)
            return {**result, "motion": serial}
        if isinstance(request, api.Play):
            index = self._need_index(rid)
            targets = [index.by_name(name, rid) for name in request.shapes]
            result = self.player.play(targets, now, request.dwell_s, request.duration_s,
                                      request.loop)
            return {**result, "motion": self.player.motion.serial}
        target = self._target(rid, shape=request.shape, angles=request.angles,
                              surface=request.surface)
        return {**self.player.stream(target, now), "motion": self.player.motion.serial}

    def _set_gains(self, request: api.SetGains) -> dict[str, Any]:
        loop = self.loop
        if loop is None:
            raise ApiError(ErrorCode.BAD_STATE, "set-gains: no link to the module", request.id)
        ctrl = loop.controller
        gains = ctrl.pid.gains.broadcast(self.cfg.module.n_axes)
        changes: dict[str, FloatArray] = {}
        for name in ("kp", "ki", "kd"):
            value = getattr(request, name)
            if value is None:
                continue
            arr = np.array(getattr(gains, name), dtype=np.float64)
            if isinstance(value, tuple):
                arr[:] = value
            elif request.axes is not None:
                arr[list(request.axes)] = value
            else:
                arr[:] = value
            changes[name] = arr
        ctrl.set_gains(gains.with_(**changes))
        g = ctrl.pid.gains
        return {k: np.asarray(getattr(g, k)).tolist() for k in ("kp", "ki", "kd")}

    # ------------------------------------------------------------------ online correction
    def _start_correction(self, serial: int, target: Target) -> None:
        if (self._solver_pool is None or target.seed is None or target.shape is None
                or self._correction is not None):
            return
        self._correction = self._solver_pool.submit(_resolve_online, target.seed, target.shape)
        self._correction_for = (serial, target)

    def _poll_correction(self) -> None:
        fut = self._correction
        if fut is None or not fut.done() or self._correction_for is None:
            return
        serial, target = self._correction_for
        self._correction = self._correction_for = None
        try:
            sol = fut.result()
        except Exception as exc:  # a failed re-solve keeps the interpolated target
            log.info("online re-solve of %s failed: %s", target.label, exc)
            return
        if not sol.converged:
            return
        try:
            q = api.check_joint_targets(sol.actuated, self.request_limits, what="re-solved")
        except ApiError as exc:
            log.info("online re-solve of %s outside the limits: %s", target.label, exc.message)
            return
        better = Target(np.array(q), target.label, target.shape, sol, None,
                        note=f"{target.note}; corrected online ({sol.status})")
        if self.player.retarget(serial, better, self.now):
            log.info("goto %s corrected online (%s, %.1f ms)", target.label, sol.status,
                     sol.time_s * 1e3)

    # ------------------------------------------------------------------ live shape
    def _live(self, tick: LoopTick) -> None:
        self._poll_correction()
        fut = self._shape_future
        if fut is not None and fut.done():
            self._shape_future = None
            try:
                report = fut.result()
            except Exception as exc:
                log.warning("live shape failed: %s", exc)
            else:
                self.shape = report
                self._warm = report.q if report.ok else None
                self.settle.update(report, self._shape_serial)
        if self.shape_hz <= 0 or self._pool is None or self._shape_future is not None:
            return
        if tick.t < self._shape_due:
            return
        self._shape_due = tick.t + 1.0 / self.shape_hz
        target = self.player.motion.target
        if target is not self._shape_target:
            self._shape_target = target
            self._warm = None
        self._shape_serial = self.player.motion.serial
        self._shape_future = self._pool.submit(measure, tick.t, tick.measured_rad.copy(),
                                               target, self._warm)

    # ------------------------------------------------------------------ telemetry
    def _record_tick(self, tick: LoopTick) -> None:
        session = self.session
        assert session is not None
        words = tick.words
        nodes = self.cfg.module.nodes
        missing = 0
        for node in tick.missing_boards:
            missing |= 1 << (node - self.cfg.module.first_node)
        board_faults = np.array([session.boards[n].fault_word if n in session.boards else 0
                                 for n in nodes], np.uint16)
        latency = tick.latency_s
        rec: dict[str, Any] = {
            "time": time.time(), "cycle": tick.cycle, "setpoint": tick.setpoint_rad,
            "angle": tick.measured_rad, "tension": tick.tension_n, "current": tick.current_a,
            "encoder": words, "verdict": as5040.verdicts_of(words), "status": tick.status,
            "late": tick.late, "state": STATE_CODE[self.sm.state], "faults": int(self.faults),
            "missing": missing,
            "latency_us": float("nan") if latency is None else latency * 1e6,
            "board_faults": board_faults,
        }
        self._record = rec
        self._rate_window.append((tick.t, tick.cycle))
        if self.telemetry is not None:
            self.telemetry.append(**rec)

    def _last_record(self) -> np.void | None:
        if self.telemetry is not None:
            return self.telemetry.last_record()
        if self._record is None:
            return None
        row = np.zeros(1, record_dtype(self.cfg.module.n_axes, self.cfg.module.boards))
        for key, value in self._record.items():
            row[key] = value
        return row[0]

    def _publish(self, tick: LoopTick) -> None:
        server = self.server
        if server is None or not server.subscribers:
            return
        server.publish(time.monotonic(), lambda: event_data(self._last_record(),
                                                              self._module_figures()))

    def _loop_hz(self) -> float | None:
        w = self._rate_window
        if len(w) < 2 or w[-1][0] <= w[0][0]:
            return None
        return (w[-1][1] - w[0][1]) / (w[-1][0] - w[0][0])

    def _module_figures(self) -> dict[str, Any]:
        loop, session = self.loop, self.session
        out: dict[str, Any] = {
            "state": self.sm.state.value, "reason": self.sm.reason,
            "loop_hz": self._loop_hz(),
            "late_cycles": loop.stats.late if loop is not None else 0,
            "link_errors": 0,
            "telemetry_dropped": self.telemetry.dropped if self.telemetry is not None else 0,
            "motion": self.player.describe(self.now),
        }
        if session is not None:
            s = link_figures(session.stats)
            out["link_errors"] = sum(int(s.get(k, 0)) for k in
                                     ("crc_errors", "decode_errors", "rx_overflows", "tx_errors",
                                      "timeouts", "missing_feedback"))
        if self.shape is not None:
            out["shape"] = {k: v for k, v in self.shape.as_dict().items()
                            if k not in ("nodes_mm", "joints")}
        return out

    # ------------------------------------------------------------------ status
    def _state_result(self) -> dict[str, Any]:
        return {"state": self.sm.state.value, "reason": self.sm.reason,
                "faults": [f.name for f in FaultFlag if f and self.faults & f]}

    def status(self) -> dict[str, Any]:
        """The status reply: state, reason, module, loop figures, table, motion, live shape."""
        loop, session = self.loop, self.session
        out: dict[str, Any] = self._state_result()
        out["link"] = self.cfg.link
        out["calibration"] = self.calibration_source
        out["time"] = self.now
        out["limits"] = {"joint_rad": self.joint_limit.tolist(),
                         "velocity_rad_s": self.cfg.limits.velocity_rad_s,
                         "acceleration_rad_s2": self.cfg.limits.acceleration_rad_s2,
                         "tension_max_n": float(np.max(self.axis_cal.tension_max_n))}
        now = time.monotonic()
        cached = self._status_cache
        if cached is not None and now - cached[0] < STATUS_CACHE_S and cached[1] is session:
            out.update(cached[2])
        else:
            out.update(self._status_heavy(session, loop))
            self._status_cache = (now, session, {k: out[k] for k in ("module", "loop", "table")
                                                 if k in out})
        out["estop_latency_cycles"] = list(self.estop_latency_cycles[-10:])
        out["links_lost"] = self.links_lost
        out["motion"] = self.player.describe(self.now)
        out["settle"] = self.settle.as_dict()
        out["shape"] = self.shape.as_dict() if self.shape is not None else None
        out["shape_hz"] = self.shape_hz
        if self.telemetry is not None:
            out["telemetry"] = {"run": self.telemetry.run, "records": self.telemetry.written,
                                "queued": self.telemetry.queued,
                                "dropped": self.telemetry.dropped}
        return out

    def _status_heavy(self, session: ModuleSession | None, loop: ControlLoop | None
                      ) -> dict[str, Any]:
        """The parts of the status that cost (percentiles, board list): cached 0.5 s."""
        out: dict[str, Any] = {}
        if session is not None:
            out["module"] = {
                "boards": [{"node": n, "serial": v.serial_number, "state":
                            v.state.name.lower() if v.state is not None else None,
                            "online": v.online, "faults": sorted(b.name for b in v.faults)}
                           for n, v in sorted(session.boards.items())],
                "link": link_figures(session.stats),
            }
        if loop is not None:
            out["loop"] = {**loop_figures(loop.stats), "loop_hz": self._loop_hz(),
                           "late_run": self._late_run,
                           "faulted_boards": sorted(loop.faulted_boards), "safe": loop.safe}
        out["table"] = self.index.summary() if self.index is not None else None
        return out

    # ------------------------------------------------------------------ shutdown
    async def _shutdown(self) -> None:
        """Ramp down, motors off, NMT stop, flush telemetry, close the server."""
        loop = self.loop
        try:
            if loop is not None and self.sm.state is State.ENABLED:
                self.player.stop(self.now)
                deadline = self.now + RAMP_S
                while self.player.moving(self.now) and self.now < deadline:
                    await self._cycle()
            if self.loop is not None:
                self._force_safe()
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
        if self.server is not None:
            await self.server.close()
        if self.session is not None:
            with contextlib.suppress(Exception):
                await self.session.link.close()
        self.loop = None
        self.session = None
        for pool in (self._pool, self._solver_pool):
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
        self._pool = self._solver_pool = None
        log.info("stopped")


def run_daemon(cfg: DaemonConfig, **options: Any) -> int:
    """Run the daemon in a fresh event loop with the signal handlers installed."""

    async def main() -> int:
        daemon = Daemon(cfg, install_signals=True, **options)
        return await daemon.run()

    return asyncio.run(main())


__all__ = ["SHAPE_HZ", "Daemon", "DaemonError", "run_daemon"]
