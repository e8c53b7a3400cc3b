"""Compliant rendering: the per-cycle composition estimator -> contact -> object -> targets.

How it works
------------
Around the rigid shape's solve (actuated targets ``a0``, :mod:`.statics` of that pose)
each cycle:

1. :class:`~.estimator.TorqueEstimator`: measured currents -> external bearing torques;
2. :class:`~.contact.ContactSolver`: torques -> pressed node and force;
3. :class:`~.admittance.Admittance`: press force -> indentation ``delta``;
4. targets ``a = a0 + D_n d``: ``d`` is the object's ``delta`` corrected by
   :class:`~.indent.IndentLoop` so that the node's indentation the encoders measure
   (from where it rested at :meth:`CompliantRenderer.tare`) is ``delta``; ``D_n``
   (24 per node, precomputed) is the
   differential-kinematics step of the dented surface: node ``n`` moves ``d``
   along its inward normal, its neighbours by a Gaussian share of it (``spread_m``),
   solved in least squares through the closure-consistent Jacobian over the actuated
   motions the loops admit, scaled so the pressed node itself moves ``delta`` (at a
   corner the loops couple the four corners: pressing one in by 1 mm moves the others
   by 0.25..0.3 mm, docs/compliance.md). The step costs one 24-vector update,
   so the targets are re-solved every cycle.

Faults fall back to the rigid shape (``delta`` relaxes to 0, ``fault`` names why): an
estimate that is not finite, more than ``max_saturated`` axes on the envelope for
``saturated_cycles`` cycles in a row, a force above ``max_force_n``. A fault latches
until :meth:`CompliantRenderer.clear`. The dent follows the contact solver's node once
that node has won ``switch_cycles`` cycles in a row by a clear margin (its residual
under ``switch_ratio`` of the followed node's; the first contact at once): a press on an
edge node is otherwise taken for its neighbour now and then, and the dent goes there.
Without the margin it still takes over when the followed node is not pressed itself
(its own press under ``contact_threshold_n``): a wrong first pick is put right. Either
way only while the followed node's dent is within ``switch_max_m`` of rest, and the dent
never jumps: the node left keeps its indentation, relaxing at the object's own rate
``k / c`` (no press input), and a node followed again resumes from what it kept (a 4 mm
dent that moved to a neighbour whole while the finger held node 1 down sprang node 1
back against the finger: axis 0 on the tension envelope for 0.8 s; a 1.3 mm one that
stayed on node 1 while a neighbour was followed relaxed out under the finger: 0.9 s;
docs/compliance.md).
Contact is held with hysteresis: once a node is followed, the object yields to that
node's own press estimate until it falls below ``release_n`` with no contact detected
(a 0.4 N press read through the sheath's static band dips under the 0.25 N detection
threshold now and then; each dip relaxed the object and rendered it stiffer).
While nothing touches (no node followed, no press over the threshold) the estimator's
bias follows the tension slowly (:meth:`~.estimator.TorqueEstimator.track`): the loop's
tensions wander after the tare and read as a press on some node.
Pure: ``step`` takes one cycle's samples, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.compliance.admittance import Admittance, ObjectSpec
from fo_firmware_host.compliance.contact import NO_CONTACT, Contact, ContactSolver, NodeFits
from fo_firmware_host.compliance.estimator import EstimatorConfig, TorqueEstimator
from fo_firmware_host.compliance.indent import IndentConfig, IndentLoop
from fo_firmware_host.compliance.statics import NodeStatics
from fo_firmware_host.control.axis_model import AxisCalibration

FloatArray = NDArray[np.float64]

_REST_M = 1e-6
_NO_FORCE = np.zeros(3)
"""An object this close to rest follows no node any more (its relaxation is exponential)."""


@dataclass(frozen=True)
class RenderConfig:
    """How the renderer judges contact and faults."""

    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    indent: IndentConfig | None = field(default_factory=IndentConfig)
    """The dent's correction from the encoders (:mod:`.indent`; None: open loop)."""
    contact_threshold_n: float = 0.25
    release_n: float = 0.1
    spread_m: float = 0.012
    max_force_n: float = 8.0
    max_saturated: int = 6
    saturated_cycles: int = 50
    switch_cycles: int = 20
    switch_ratio: float = 0.7
    switch_max_m: float = 1e-3
    """The dent moves to another node only while the followed one is this close to rest:
    a neighbour wins the fit now and then while the finger holds a deep dent."""


def dent_steps(statics: NodeStatics, spread_m: float, nodes: tuple[int, ...]) -> FloatArray:
    """``D`` (n_nodes, 24): actuated change per metre of indentation at each node."""
    pts, nrm = statics.points, statics.normals
    # least squares over the motions the loops admit (the row space of J P lies in P's range)
    pinv = np.linalg.pinv(statics.jacobian @ statics.feasible, rcond=1e-6)
    out = np.zeros((pts.shape[0], statics.jacobian.shape[1]))
    for n in nodes:
        w = np.exp(-np.sum((pts - pts[n]) ** 2, axis=1) / (2.0 * spread_m**2))
        w[0] = 0.0  # the base node does not move
        dp = -(w[:, None] * nrm).reshape(-1)
        da = pinv @ dp
        own = -float((statics.node_jacobian(n) @ da) @ nrm[n])
        out[n] = da / own  # the pressed node itself goes in by exactly delta
    return out


@dataclass(frozen=True)
class RenderState:
    """What one cycle rendered (published in status and telemetry)."""

    contact: Contact  # the contact solver's own pick this cycle (it may flicker)
    node: int | None  # the node the object yields at (the followed pick)
    press_n: float  # the estimated press on ``node`` the object yields to, N
    force_n: FloatArray  # (3,) the force fitted on ``node``, N, base frame (0: no node)
    indent_m: float
    fault: str

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"contact": self.contact.as_dict(), "node": self.node, "press_N": self.press_n,
                "indent_mm": self.indent_m * 1e3, "fault": self.fault or None}


class CompliantRenderer:
    """Joint targets of a compliant object around a rigid solve, one cycle at a time."""

    def __init__(self, rigid_rad: FloatArray, statics: NodeStatics, spec: ObjectSpec,
                 cal: AxisCalibration, config: RenderConfig = RenderConfig()) -> None:
        self.rigid = np.asarray(rigid_rad, dtype=np.float64).copy()
        self.config = config
        self.spec = spec
        self.estimator = TorqueEstimator(cal, config.estimator)
        self.solver = ContactSolver(statics, config.contact_threshold_n)
        self.dents = dent_steps(statics, config.spread_m, self.solver.nodes)
        self.admittance = Admittance(spec)
        self.kept = np.zeros(self.dents.shape[0])
        """Per node, the indentation a node no longer followed keeps, relaxing (m)."""
        self._kept_any = False
        self.indent = IndentLoop(statics, config.indent or IndentConfig(),
                                 spec.damping / spec.stiffness_n_per_m)
        self.node: int | None = None
        self.fault = ""
        self._other = 0
        self._sat_run = 0
        self.targets = self.rigid.copy()
        self._velocity = np.zeros_like(self.rigid)
        self.state = RenderState(NO_CONTACT, None, 0.0, _NO_FORCE, 0.0, "")

    def untouched(self, current_a: FloatArray, measured_rad: FloatArray, dt: float) -> None:
        """One cycle of the shape at rest with nothing touching, before :meth:`tare`."""
        self.estimator.update(current_a, np.zeros_like(self.rigid), dt)
        self.indent.observe(measured_rad, dt)

    def tare(self, bias_n: FloatArray | None = None) -> None:
        """Nothing touches now: the estimator's no-contact bias (see its ``tare``), the
        nodes' rest."""
        self.estimator.tare(bias_n)
        self.indent.tare()

    def clear(self) -> None:
        """Clear a latched estimation fault (the object renders again)."""
        self.fault = ""

    def _judge(self, tau: FloatArray, saturated: NDArray[np.bool_]) -> str:
        if not math.isfinite(float(tau.sum())):  # NaN and inf reach the sum
            return "force estimate not finite"
        n_sat = int(np.count_nonzero(saturated))
        self._sat_run = self._sat_run + 1 if n_sat > self.config.max_saturated else 0
        if self._sat_run >= self.config.saturated_cycles:
            return f"{n_sat} axes on the tension envelope for {self._sat_run} cycles"
        return ""

    def _pick(self, contact: Contact, fits: NodeFits) -> None:
        """Follow the contact solver's node once it has won ``switch_cycles`` in a row,
        each time leaving under ``switch_ratio`` of the followed node's residual or
        with the followed node not pressed itself; the dent stays on the last node while
        it relaxes."""
        if contact.node == self.node or contact.node is None:
            self._other = 0
            if contact.node is None and self.admittance.delta <= _REST_M:
                self.node = None
            return
        if self.node is not None:
            i = self.solver.index(self.node)
            if fits.press_n[i] >= self.config.contact_threshold_n and (
                    contact.residual_nm >= self.config.switch_ratio * fits.residual_nm[i]):
                self._other = 0  # a pressed neighbour that explains it about as well: noise
                return
        self._other += 1
        if self.node is None or (self._other >= self.config.switch_cycles
                                 and self.admittance.delta <= self.config.switch_max_m):
            self._other = 0
            self._follow(contact.node)

    def _follow(self, node: int) -> None:
        """Yield at ``node`` from the indentation it kept; the node left keeps its own."""
        adm = self.admittance
        if self.node is not None:
            self.kept[self.node] = adm.delta
        adm.delta, self.kept[node] = float(self.kept[node]), 0.0
        adm.energy_in_j = adm.stored_j  # what it kept was put in by an earlier press
        self.indent.correction_m = 0.0  # the correction was the other node's
        self.node = node
        self._kept_any = bool(self.kept.max() > _REST_M)

    def step(self, current_a: FloatArray, saturated: NDArray[np.bool_], dt: float,
             measured_rad: FloatArray | None = None) -> FloatArray:
        """One cycle: measured currents (A), the axes on the tension envelope, ``dt`` (s),
        the measured joint angles (rad; None: the dent is not corrected from them);
        the joint targets (rad, axis order). The friction's direction comes from the
        targets' own motion (the last step's change)."""
        tau = self.estimator.update(current_a, self._velocity, dt)
        measured = measured_rad if self.config.indent is not None else None
        if measured is not None:
            self.indent.observe(measured, dt)
        fault = self.fault or self._judge(tau, saturated)
        contact = NO_CONTACT
        force, fitted = 0.0, _NO_FORCE
        if not fault:
            fits = self.solver.fit(tau)
            contact = self.solver.pick(fits)
            self._pick(contact, fits)
            if self.node is None and contact.node is None:
                self.estimator.track(dt)  # untouched: the bias follows the loop's wander
            if self.node is not None:
                i = self.solver.index(self.node)
                fitted, press = fits.forces_n[i], float(fits.press_n[i])
                held = contact.node is not None or press >= self.config.release_n
                force = press if held else 0.0
                if force > self.config.max_force_n:
                    fault = f"force estimate {force:.1f} N above {self.config.max_force_n} N"
            if not fault:
                self.admittance.step(force, dt)
        if fault:
            self.fault = fault
            self.admittance.relax(dt)
        node, delta = self.node, self.admittance.delta
        self.state = RenderState(contact, node, force, fitted, delta, self.fault)
        dent = self.indent.dent(node, delta, dt) if measured is not None else delta
        out: FloatArray = self.rigid.copy() if node is None or dent <= 0.0 else (
            self.rigid + self.dents[node] * dent)
        if self._kept_any:
            self.kept *= math.exp(-self.spec.stiffness_n_per_m * dt / self.spec.damping)
            self._kept_any = bool(self.kept.max() > _REST_M)
            out += self.kept @ self.dents
        self._velocity = (out - self.targets) / dt if dt > 0 else self._velocity
        self.targets = out
        return out


__all__ = ["CompliantRenderer", "RenderConfig", "RenderState", "dent_steps"]
