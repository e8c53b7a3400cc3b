"""Motion: the shape player, the loaded table, the disable ramp and online corrections.

How it works: :class:`MotionControl` turns motion requests (goto-shape, play,
stream-shapes) into player motions against the loaded table
(:class:`~fo_firmware_host.daemon.player.ShapeIndex`), gives the loop one
clamped, finite setpoint per cycle (:meth:`MotionControl.setpoint`), and
keeps the disable ramp: ``disable`` stops the motion at the acceleration
limit and the motors go off once it is at rest (or after ``RAMP_S``).
Interpolated surface targets are re-solved in a worker
(:class:`~fo_firmware_host.daemon.workers.Resolver`) and the running goto is
retargeted when the better solution is inside the limits. Joint limits are
``min(config, calibration)``. No I/O except the table file read (in a
thread); the state machine stays with the service.
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ApiError, ErrorCode, RequestLimits
from fo_firmware_host.daemon.config import DaemonConfig
from fo_firmware_host.daemon.player import ShapeIndex, ShapePlayer, Target, finite_or_hold
from fo_firmware_host.daemon.workers import Resolver
from protocol.errors import FileFormatError

log = logging.getLogger("fo.daemon")

FloatArray = NDArray[np.float64]
Triple = tuple[FloatArray, FloatArray, FloatArray]

RAMP_S = 0.5
"""Longest ramp-down (motion brought to rest) before the motors go off (disable, SIGTERM)."""


class MotionControl:
    """Motion requests -> the player's setpoints, within the joint limits."""

    def __init__(self, cfg: DaemonConfig, joint_limit: FloatArray) -> None:
        self.cfg = cfg
        self.index: ShapeIndex | None = None
        self.resolver = Resolver()
        self.ramp: tuple[float, asyncio.Future[dict[str, Any]]] | None = None
        """(deadline, answer of the disable request) while ramping down."""
        self._lim = self._neg_lim = np.zeros(0)  # the joint limit and its negation, cached
        self.set_limits(joint_limit)

    def set_limits(self, joint_limit: FloatArray) -> None:
        """New joint limits (``min(config, calibration)``, rad); a fresh player."""
        lim = self.cfg.limits
        self.joint_limit = np.minimum(lim.joint_rad, joint_limit)
        self.request_limits = RequestLimits.symmetric(self.joint_limit.tolist(),
                                                      self.cfg.module.n_axes)
        self.player = ShapePlayer(lim.velocity_rad_s, lim.acceleration_rad_s2, self.joint_limit)

    # ------------------------------------------------------------------ tables
    async def load_table(self, name: str, rid: api.RequestId) -> dict[str, Any]:
        """Read ``name`` from the table directory (in a thread); its summary."""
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
        for r in index.refused:
            log.warning("table %s: entry %d (%s) refused: %s", name, r.index, r.name, r.reason)
        log.info("table %s: %d entries, %d playable", name, len(table), len(index.playable))
        return index.summary()

    async def reload(self) -> dict[str, Any]:
        """Read the loaded table again (SIGHUP); the old one stays if the new one is refused."""
        name = self.index.name if self.index is not None else self.cfg.table
        if not name:
            return {"reloaded": False}
        try:
            return {"reloaded": True, **await self.load_table(name, None)}
        except ApiError as exc:
            log.error("reload of %s failed (keeping the loaded table): %s", name, exc.message)
            raise

    def _need_index(self, rid: api.RequestId) -> ShapeIndex:
        if self.index is None:
            raise ApiError(ErrorCode.NOT_FOUND, "no table loaded (load-table first)", rid)
        return self.index

    def target(self, rid: api.RequestId, *, shape: str | None = None, entry: int | None = None,
               angles: tuple[float, ...] | None = None,
               surface: api.SurfaceTarget | None = None) -> Target:
        """The target a request names (checked against the limits)."""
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

    # ------------------------------------------------------------------ requests
    def goto(self, request: api.GotoShape, now: float) -> dict[str, Any]:
        target = self.target(request.id, shape=request.shape, entry=request.entry,
                             angles=request.angles, surface=request.surface)
        result = self.player.goto(target, now, request.duration_s)
        serial = self.player.motion.serial
        self.resolver.submit(serial, target)
        return {**result, "motion": serial}

    def play(self, request: api.Play, now: float) -> dict[str, Any]:
        index = self._need_index(request.id)
        targets = [index.by_name(name, request.id) for name in request.shapes]
        result = self.player.play(targets, now, request.dwell_s, request.duration_s,
                                  request.loop)
        return {**result, "motion": self.player.motion.serial}

    def stream(self, request: api.StreamShapes, now: float) -> dict[str, Any]:
        target = self.target(request.id, shape=request.shape, angles=request.angles,
                             surface=request.surface)
        return {**self.player.stream(target, now), "motion": self.player.motion.serial}

    def client_gone(self, now: float) -> None:
        """The motion's client left: a stream stops (the display holds); goto and play go on."""
        if self.player.motion.kind == "stream":
            self.player.stop(now)

    # ------------------------------------------------------------------ per cycle
    def setpoint(self, at: float, hold: FloatArray) -> Triple:
        """The player's sample for time ``at``: clamped to the limits, NaN -> ``hold``."""
        block = self.player.sample_block(at)  # a new array: clamped in place
        p = block[0]
        lim = self.joint_limit
        if lim is not self._lim:
            self._lim, self._neg_lim = lim, -lim
        # minimum/maximum: np.clip's bits for ~4 us less; NaN passes both, as it does clip
        np.minimum(np.maximum(p, self._neg_lim, out=p), lim, out=p)
        # all finite (every cycle but a faulty one): one check of the three rows, no
        # replacements (~3 us less than a check and a np.where of each)
        if np.count_nonzero(np.isfinite(block)) < block.size:
            v, a = block[1], block[2]
            return (finite_or_hold(p, hold), np.where(np.isfinite(v), v, 0.0),
                    np.where(np.isfinite(a), a, 0.0))
        return p, block[1], block[2]

    def correct(self, now: float) -> None:
        """Retarget the running goto when its online re-solve is done and inside the limits."""
        done = self.resolver.poll()
        if done is None:
            return
        serial, target, sol = done
        if not sol.converged:
            return
        try:
            q = api.check_joint_targets(sol.actuated, self.request_limits, what="re-solved")
        except ApiError as exc:
            log.info("online re-solve of %s outside the limits: %s", target.label, exc.message)
            return
        better = Target(np.array(q), target.label, target.shape, sol, None,
                        note=f"{target.note}; corrected online ({sol.status})")
        if self.player.retarget(serial, better, now):
            log.info("goto %s corrected online (%s, %.1f ms)", target.label, sol.status,
                     sol.time_s * 1e3)

    # ------------------------------------------------------------------ the disable ramp
    def start_ramp(self, now: float) -> asyncio.Future[dict[str, Any]]:
        """Stop the motion; the future is answered when it is at rest (see :meth:`ramp_done`)."""
        if self.ramp is None:
            self.player.stop(now)
            self.ramp = (now + RAMP_S, asyncio.get_running_loop().create_future())
        return self.ramp[1]

    def ramp_done(self, now: float) -> asyncio.Future[dict[str, Any]] | None:
        """The ramp's future once the motion is at rest or the ramp timed out, else None."""
        if self.ramp is None:
            return None
        deadline, fut = self.ramp
        if self.player.moving(now) and now < deadline:
            return None
        self.ramp = None
        return fut

    def end_ramp(self, result: dict[str, Any]) -> None:
        """A fault or e-stop cut the ramp short: answer the disable with ``result``."""
        if self.ramp is not None:
            _, fut = self.ramp
            self.ramp = None
            if not fut.done():
                fut.set_result(result)


__all__ = ["RAMP_S", "MotionControl"]
