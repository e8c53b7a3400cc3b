"""One handler per API request (the daemon's side of :data:`~.api.OPS`).

How it works: every request class of :mod:`.api` that the server does not
answer itself has exactly one coroutine here, registered with
``@HANDLERS.serves(RequestClass)``; :meth:`Daemon.handle` is one table
lookup (``HANDLERS.serve``). Handlers run on the event loop between two
cycles: they change the motion or queue an intent for the loop task (enable,
clear-fault: they need the session), and ``estop`` acts inside the request
(see :meth:`Daemon.estop`).
"""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ApiError, ErrorCode
from fo_firmware_host.daemon.server import ClientInfo
from fo_firmware_host.daemon.state import Event, FaultFlag, State, TransitionRefused

if TYPE_CHECKING:
    from fo_firmware_host.daemon.service import Daemon

INTENT_TIMEOUT_S = 3.0
HANDLERS: api.Handlers[Daemon] = api.Handlers()
Result = Mapping[str, Any]


@HANDLERS.serves(api.Status)
async def status(daemon: Daemon, client: ClientInfo, request: api.Status) -> Result:
    return daemon.status()


@HANDLERS.serves(api.Estop)
async def estop(daemon: Daemon, client: ClientInfo, request: api.Estop) -> Result:
    return daemon.estop(f"e-stop from client {client.id} ({client.peer})")


@HANDLERS.serves(api.Enable)
async def enable(daemon: Daemon, client: ClientInfo, request: api.Enable) -> Result:
    if daemon.sm.state is not State.IDLE:
        raise TransitionRefused(daemon.sm.state, Event.ENABLE)
    return await daemon.queue_intent("enable", request.id)


@HANDLERS.serves(api.Disable)
async def disable(daemon: Daemon, client: ClientInfo, request: api.Disable) -> Result:
    if daemon.sm.state is not State.ENABLED:
        daemon.sm.try_handle(Event.DISABLE, "disable")
        return daemon.state_result()
    fut = daemon.motion.start_ramp(daemon.now)
    try:
        return await asyncio.wait_for(asyncio.shield(fut), INTENT_TIMEOUT_S)
    except TimeoutError:  # the loop is not ticking: off regardless
        daemon.force_safe()
        daemon.sm.try_handle(Event.DISABLE, "disabled (loop not ticking)")
        return daemon.state_result()


@HANDLERS.serves(api.ClearFault)
async def clear_fault(daemon: Daemon, client: ClientInfo, request: api.ClearFault) -> Result:
    if not daemon.sm.latched:
        raise ApiError(ErrorCode.BAD_STATE,
                       f"clear-fault: nothing latched (state {daemon.sm.state.value})",
                       request.id)
    daemon.sm.handle(Event.CLEAR_FAULT, f"clear-fault from client {client.id}")
    daemon.faults = FaultFlag.NONE
    return await daemon.queue_intent("check", request.id)


@HANDLERS.serves(api.LoadTable)
async def load_table(daemon: Daemon, client: ClientInfo, request: api.LoadTable) -> Result:
    summary = await daemon.motion.load_table(request.table, request.id)
    daemon.report.forget()
    return summary


@HANDLERS.serves(api.SetGains)
async def set_gains(daemon: Daemon, client: ClientInfo, request: api.SetGains) -> Result:
    loop = daemon.loop
    if loop is None:
        raise ApiError(ErrorCode.BAD_STATE, "set-gains: no link to the module", request.id)
    ctrl = loop.controller
    gains = ctrl.pid.gains.broadcast(daemon.cfg.module.n_axes)
    changes = {}
    for name in ("kp", "ki", "kd"):
        value = getattr(request, name)
        if value is None:
            continue
        arr = np.array(getattr(gains, name), dtype=np.float64)
        if request.axes is not None and not isinstance(value, tuple):
            arr[list(request.axes)] = value
        else:
            arr[:] = value
        changes[name] = arr
    try:
        ctrl.set_gains(gains.with_(**changes))
    except ValueError as exc:  # classic CAN's board loop: kp and kd are the boards'
        raise ApiError(ErrorCode.BAD_STATE, f"set-gains: {exc}", request.id) from None
    g = ctrl.pid.gains
    return {k: np.asarray(getattr(g, k)).tolist() for k in ("kp", "ki", "kd")}


def _may_move(daemon: Daemon, request: api.MotionRequest) -> None:
    if daemon.sm.state is not State.ENABLED:
        raise ApiError(ErrorCode.BAD_STATE, f"{api.OP_OF[type(request)]}: not enabled "
                       f"(state {daemon.sm.state.value})", request.id)
    if daemon.motion.ramp is not None:
        raise ApiError(ErrorCode.BAD_STATE, "disabling: motion refused", request.id)


@HANDLERS.serves(api.GotoShape)
async def goto_shape(daemon: Daemon, client: ClientInfo, request: api.GotoShape) -> Result:
    _may_move(daemon, request)
    result = daemon.motion.goto(request, daemon.now)
    daemon.live.settle.start(daemon.now, result["motion"])
    daemon.motion_client = client.id
    return result


@HANDLERS.serves(api.Play)
async def play(daemon: Daemon, client: ClientInfo, request: api.Play) -> Result:
    _may_move(daemon, request)
    result = daemon.motion.play(request, daemon.now)
    daemon.motion_client = client.id
    return result


@HANDLERS.serves(api.StreamShapes)
async def stream_shapes(daemon: Daemon, client: ClientInfo, request: api.StreamShapes
                        ) -> Result:
    _may_move(daemon, request)
    result = daemon.motion.stream(request, daemon.now)
    daemon.motion_client = client.id
    return result


@HANDLERS.serves(api.Render)
async def render(daemon: Daemon, client: ClientInfo, request: api.Render) -> Result:
    _may_move(daemon, request)
    result = await daemon.render.start(daemon.motion, request, daemon.now, daemon.axis_cal)
    daemon.live.settle.start(daemon.now, result["motion"])
    daemon.motion_client = client.id
    return result


VIEW_GRID = 13
"""Surface samples per side in the ``view`` reply."""


@HANDLERS.serves(api.View)
async def view(daemon: Daemon, client: ClientInfo, request: api.View) -> Result:
    motion = daemon.motion.player.motion
    target = motion.target
    index = daemon.motion.index
    report = daemon.live.report
    predicted = target.solution.nodes if target is not None and target.solution else None
    measured = report.nodes if report is not None and report.ok else None
    out: dict[str, Any] = {
        "state": daemon.sm.state.value,
        "motion": motion.kind,
        "target": target.label if target is not None else None,
        "shapes": index.table.names() if index is not None else [],
        "predicted": None if predicted is None else np.asarray(predicted).tolist(),
        "measured": None if measured is None else np.asarray(measured).tolist(),
        "surface": None,
    }
    nodes = predicted if predicted is not None else measured
    if target is not None and target.shape is not None and nodes is not None:
        out["surface"] = surface_grid(target.shape.surface(), np.asarray(nodes))
    return out


def surface_grid(surface: Any, nodes: np.ndarray, n: int = VIEW_GRID) -> dict[str, Any]:
    """The wanted surface sampled over the nodes' footprint (m), its height offset fitted to
    the nodes (the view draws its shape; the errors are in ``status.shape``)."""
    lo, hi = nodes[:, :2].min(axis=0), nodes[:, :2].max(axis=0)
    pad = 0.15 * (hi - lo)
    xs = np.linspace(lo[0] - pad[0], hi[0] + pad[0], n)
    ys = np.linspace(lo[1] - pad[1], hi[1] + pad[1], n)
    gx, gy = np.meshgrid(xs, ys)
    z = np.asarray(surface.height(gx, gy), dtype=np.float64)
    offset = float(np.mean(nodes[:, 2] - surface.height(nodes[:, 0], nodes[:, 1])))
    return {"x": xs.tolist(), "y": ys.tolist(), "z": (z + offset).tolist()}


__all__ = ["HANDLERS", "INTENT_TIMEOUT_S", "surface_grid"]
