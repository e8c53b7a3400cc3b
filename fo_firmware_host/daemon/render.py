"""The daemon's render mode: a shape rendered compliant, from the motor currents alone.

How it works: a ``render`` request resolves its target like ``goto-shape`` (table entry,
surface or angles), starts the goto and builds, in a worker thread (forward kinematics
and the statics take a few ms), a
:class:`~fo_firmware_host.compliance.render.CompliantRenderer` around the target's
angles. Each cycle :meth:`RenderMode.setpoint` passes the player's setpoint through
until the goto has arrived, then tares the estimator once the joints rest
(:class:`~fo_firmware_host.compliance.tare.RestTare`: the tensions stop drifting and
stop ramping, about a second after arrival, longer after a deep press) and from then on
replaces the setpoint by the renderer's targets (clamped to the joint limits; the loop
clamps again and keeps the tension envelope). Any other motion (its serial changes),
disable, e-stop or fault ends the mode. The renderer's state (contact node, estimated
force, indentation, fault) is in ``status.render``.
"""

from __future__ import annotations

import asyncio
import time
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.compliance.admittance import ObjectSpec
from fo_firmware_host.compliance.render import CompliantRenderer, RenderState
from fo_firmware_host.compliance.statics import node_statics
from fo_firmware_host.compliance.tare import RestTare
from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ApiError, ErrorCode

if TYPE_CHECKING:
    from fo_firmware_host.control.loop import LoopTick
    from fo_firmware_host.daemon.motion import MotionControl

FloatArray = NDArray[np.float64]

_SAT = int(AxisStatus.SATURATED)


def build_renderer(angles: FloatArray, spec: ObjectSpec, cal: AxisCalibration
                   ) -> CompliantRenderer:
    """The renderer around ``angles`` (forward kinematics, statics: a few ms)."""
    from fo_firmware_host.kinematics import fk

    return CompliantRenderer(angles, node_statics(fk.forward(angles).q), spec, cal)


def warm_up(cal: AxisCalibration) -> None:
    """Build one renderer (at the flat pose) and drop it: the first build loads the
    kinematics and builds the statics' casadi functions, ~1 s that holds the GIL; after
    it a build takes ~15 ms. A real-time daemon calls this before its loop starts, so
    a ``render`` request does not stall the loop (it did: no SYNC read for 20 ms, the
    boards' watchdog tripped)."""
    build_renderer(np.zeros(cal.kt_nm_per_a.shape[0]), ObjectSpec(1.0), cal)


class RenderMode:
    """At most one compliant render at a time, tied to the motion that reached its shape."""

    def __init__(self) -> None:
        self.renderer: CompliantRenderer | None = None
        self.serial: int | None = None
        self.tare: RestTare | None = None
        """Waiting for the joints to rest (None once tared)."""
        self.rested = False
        self.label = ""
        self.steps = 0
        self.step_s = 0.0

    @property
    def active(self) -> bool:
        """A render is set up (on its way, taring or rendering)."""
        return self.renderer is not None

    async def start(self, motion: MotionControl, request: api.Render, now: float,
                    cal: AxisCalibration) -> dict[str, Any]:
        """Resolve and go to the request's shape; render it compliant once there."""
        target = motion.target(request.id, shape=request.shape, angles=request.angles,
                               surface=request.surface)
        spec = ObjectSpec(request.stiffness_n_per_m, request.damping_n_s_per_m)
        try:
            renderer = await asyncio.get_running_loop().run_in_executor(
                None, build_renderer, target.angles, spec, cal)
        except Exception as exc:
            raise ApiError(ErrorCode.BAD_STATE, f"render: no statics for {target.label}: "
                           f"{exc}", request.id) from None
        result = motion.player.goto(target, now)
        self.renderer, self.serial = renderer, motion.player.motion.serial
        self.tare, self.rested = RestTare(), False
        self.label, self.steps, self.step_s = target.label, 0, 0.0
        return {**result, "motion": self.serial, "render": self.as_dict()}

    def stop(self) -> None:
        """End the mode (the display holds the rigid shape)."""
        self.renderer = None
        self.serial = None

    def setpoint(self, motion: MotionControl, tick: LoopTick | None, now: float,
                 setpoint: FloatArray) -> FloatArray:
        """The cycle's setpoint: the player's, or the compliant object's once arrived."""
        r = self.renderer
        if r is None:
            return setpoint
        if motion.player.motion.serial != self.serial:
            self.stop()
            return setpoint
        if tick is None or motion.player.moving(now):
            return setpoint
        dt = tick.dt_s or 1e-3
        if self.tare is not None:
            r.untouched(tick.measured_current_a, tick.measured_rad, dt)
            bias = self.tare.update(r.estimator.tension_n, dt)
            if bias is not None:
                r.tare(bias)
                self.rested, self.tare = self.tare.rested, None
            return setpoint
        t0 = time.perf_counter()
        out = r.step(tick.measured_current_a, (tick.status & _SAT) != 0, dt, tick.measured_rad)
        self.step_s += time.perf_counter() - t0
        self.steps += 1
        return out  # the loop clamps every setpoint to the joint range

    @property
    def rendered(self) -> RenderState | None:
        """The last cycle's render state once rendering (for telemetry), else None."""
        r = self.renderer
        return r.state if r is not None and self.tare is None and self.steps else None

    def as_dict(self) -> dict[str, Any] | None:
        """``status.render``: what is rendered and the last cycle's contact (None: off)."""
        r = self.renderer
        if r is None:
            return None
        phase = "rendering" if self.tare is None else (
            "taring" if self.tare.waited_s > 0 else "moving")
        return {"target": self.label, "phase": phase,
                "stiffness_n_per_m": r.spec.stiffness_n_per_m,
                "damping_n_s_per_m": r.spec.damping, "tared_at_rest": self.rested,
                **r.state.as_dict(),
                "step_us": self.step_s / self.steps * 1e6 if self.steps else None}


__all__ = ["RenderMode", "build_renderer", "warm_up"]
