"""A virtual fingertip pressing on the emulated mesh: the truth compliance is judged against.

How it works
------------
A rigid sphere (radius 8 mm) in the module frame (the base node's frame, z up). Two
modes, switched by :meth:`Fingertip.press`, :meth:`Fingertip.move`, :meth:`Fingertip.off`:

* **press** (force mode): a force of magnitude ``F(t)`` on node N's surface point,
  along the node's surface normal, pressing in. ``hz = 0``: a linear ramp to F over
  ``ramp`` s, then held; ``hz > 0``: ``F (1 - cos(2 pi hz t)) / 2``. The sphere sits
  where penalty contact with that force would put it (touching the node's top, sunk by
  ``F / k``), so both modes report the same kind of state.
* **move** (position mode): the sphere's centre goes along a straight line to a point
  at a speed, then stays. The force follows from penalty contact with the nodes' top
  faces (squares of the node width at ``h/2`` above the centre, on the node frame):
  ``f = k d + c d'`` (never pulling) along the normal of the closest face point, for
  every node the sphere touches.

The statics come from :class:`hil_mock.mechanism.Mechanism` (the emulator's own
model): a force ``F`` at a point of node n loads the joints with ``tau = J^T F``,
handed to the plant through ``Plant.set_external_torque``. The pose and its Jacobian
are refreshed every ``pose_dt`` (20 ms) while the finger is on; in between, node points
move linearly with the joint angles (``p = p0 + J (q - q0)``).

The penalty spring is much stiffer than the joints behind a node (~1 g of joint
inertia reflected to a node): one force per 1 ms physics tick would be unstable, so in
contact the tick is cut into substeps short enough for the contact mode
(``omega h <= 0.5``), each with its own force. Nothing here draws random numbers or
reads a clock: a lockstep run stays reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil_mock.mechanism import N_AXES, N_NODES, NODE_HEIGHT, NODE_WIDTH, Mechanism, Pose
from hil_mock.plant import Plant

FloatArray = NDArray[np.float64]

RADIUS = 8e-3  # sphere radius [m]
STIFFNESS = 20e3  # penalty stiffness [N/m]
DAMPING = 3.0  # penalty damping [N s/m]
POSE_DT = 20e-3  # pose and Jacobian refresh while on [s]
DEFAULT_SPEED = 10e-3  # move speed [m/s]
#: where the sphere waits before its first move: 40 mm above the base node's top
PARK = np.array([0.0, 0.0, 0.5 * NODE_HEIGHT + 40e-3])
MAX_FORCE = 20.0  # largest force a press may ask for [N]
MAX_SUBSTEPS = 32
RECORD_DT = 0.01  # track row interval while recording [s]
MAX_RECORDS = 100_000  # track rows kept (the oldest go first)
#: columns of the recorded track (``--truth FILE``'s "finger" section)
TRACK_COLUMNS = ("t", "mode", "x_mm", "y_mm", "z_mm", "fx_N", "fy_N", "fz_N", "node",
                 "indentation_mm")
_OMEGA_H = 0.5
_TOP = np.array([0.0, 0.0, 0.5 * NODE_HEIGHT])  # surface point in a node's frame
_HALF_W = 0.5 * NODE_WIDTH
_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Press:
    """Force mode: ``force`` N on ``node`` (1..8), ``hz`` (0: ramp over ``ramp`` s)."""

    node: int
    force: float
    hz: float
    ramp: float
    t0: float

    def magnitude(self, t: float) -> float:
        """The force profile at module time ``t`` [N]."""
        s = max(t - self.t0, 0.0)
        if self.hz > 0.0:
            return self.force * 0.5 * (1.0 - math.cos(2.0 * math.pi * self.hz * s))
        if self.ramp > 0.0 and s < self.ramp:
            return self.force * s / self.ramp
        return self.force


@dataclass(frozen=True)
class Move:
    """Position mode: from ``start`` to ``target`` (m) at ``speed`` (m/s) from ``t0``."""

    start: FloatArray
    target: FloatArray
    speed: float
    t0: float

    def position(self, t: float) -> FloatArray:
        """Sphere centre at module time ``t`` (m)."""
        span = float(np.linalg.norm(self.target - self.start))
        if span == 0.0:
            return self.target.copy()
        frac = min(max(t - self.t0, 0.0) * self.speed / span, 1.0)
        out: FloatArray = self.start + frac * (self.target - self.start)
        return out

    def velocity(self, t: float) -> FloatArray:
        """Sphere centre velocity at ``t`` (m/s)."""
        span = float(np.linalg.norm(self.target - self.start))
        if span == 0.0 or (t - self.t0) * self.speed >= span:
            return np.zeros(3)
        out: FloatArray = (self.target - self.start) * (self.speed / span)
        return out


@dataclass(frozen=True)
class Contact:
    """The contact at one instant: force on the mesh (module frame) and where it acts."""

    force: FloatArray  # (3,) total force the finger applies to the mesh [N]
    node: int | None  # node carrying the largest share (None: no contact)
    indentation: float  # deepest penetration of the sphere into a node top [m]
    torque: FloatArray  # (24,) joint torques [N m]


_NO_TORQUE = np.zeros(N_AXES)


class Fingertip:
    """The virtual finger of one module's plant (off until told otherwise)."""

    def __init__(self, plant: Plant, *, radius: float = RADIUS, stiffness: float = STIFFNESS,
                 damping: float = DAMPING, pose_dt: float = POSE_DT) -> None:
        if plant.n_axes != N_AXES:
            raise ValueError(f"the fingertip needs the 9-node mesh's {N_AXES} axes, "
                             f"the plant has {plant.n_axes}")
        self.plant = plant
        self.radius = radius
        self.stiffness = stiffness
        self.damping = damping
        self.pose_dt = pose_dt
        self.mode: Press | Move | None = None
        self.position = PARK.copy()
        self.contact = Contact(np.zeros(3), None, 0.0, _NO_TORQUE)
        self._mechanism = Mechanism()
        self._pose: Pose | None = None
        self._pose_t = -math.inf
        self._surface = np.zeros((N_NODES, 3))
        self._omega = 0.0
        self._press_cache: tuple[tuple[int, int], FloatArray, FloatArray] | None = None
        self._inv_inertia = 1.0 / plant.params.joint_inertia
        #: when True, a row of the finger's state every RECORD_DT while it is on
        self.recording = False
        self.track: deque[list[Any]] = deque(maxlen=MAX_RECORDS)
        self._next_record = 0.0

    # ------------------------------------------------------------ commands
    @property
    def active(self) -> bool:
        """True while the finger is pressing or moving (or still touching)."""
        return self.mode is not None

    def press(self, node: int, force: float, hz: float = 0.0, ramp: float = 0.0,
              now: float = 0.0) -> None:
        """Force mode on ``node`` (1..8) from ``now``."""
        if not 1 <= node < N_NODES:
            raise ValueError(f"node {node}: the free nodes are 1..{N_NODES - 1} "
                             f"(0 is the fixed base)")
        if not 0.0 <= force <= MAX_FORCE:
            raise ValueError(f"force {force:g} N outside 0..{MAX_FORCE:g} N")
        if not hz >= 0.0 or not ramp >= 0.0:
            raise ValueError("hz and ramp must be >= 0")
        self.mode = Press(node, float(force), float(hz), float(ramp), now)

    def move(self, target: FloatArray, speed: float = DEFAULT_SPEED, now: float = 0.0) -> None:
        """Position mode: go to ``target`` (m, module frame) at ``speed`` (m/s) from ``now``."""
        goal = np.asarray(target, dtype=np.float64)
        if goal.shape != (3,) or not np.isfinite(goal).all():
            raise ValueError("a move needs a finite x, y, z")
        if not speed > 0.0:
            raise ValueError(f"speed {speed:g} must be > 0")
        self.mode = Move(self.position.copy(), goal, float(speed), now)

    def off(self, now: float = 0.0) -> None:
        """Lift the finger: no force from now on (it stays where it is)."""
        self.mode = None
        self.contact = Contact(np.zeros(3), None, 0.0, _NO_TORQUE)
        self.plant.set_external_torque(0.0)
        self._pose = None
        if self.recording:
            self._record(now)

    # ------------------------------------------------------------ physics
    def _current_pose(self, now: float) -> Pose:
        if self._pose is None or now - self._pose_t >= self.pose_dt - 1e-12:
            cold = 8 if self._pose is None else 0
            pose = self._pose = self._mechanism.pose(self.plant.joint_angle, iterations=cold)
            self._pose_t = now
            self._surface = pose.surface
            # the fastest contact mode: a node's effective mass along z from the joint
            # inertias behind it, on the penalty spring and damper
            jz = pose.d_centre[:, 2, :]
            inv_mass = float(np.max((jz * jz) @ self._inv_inertia))
            self._omega = math.sqrt(self.stiffness * inv_mass) + self.damping * inv_mass
        return self._pose

    def step(self, currents: FloatArray, dt: float, now: float) -> None:
        """One physics tick of ``dt`` ending at ``now + dt``: forces, then the plant."""
        mode = self.mode
        if mode is None:
            self.plant.step(currents, dt)
            return
        pose = self._current_pose(now)
        if isinstance(mode, Press):
            self.contact = self._press(pose, mode, now + dt)
            self.plant.set_external_torque(self.contact.torque)
            self.plant.step(currents, dt)
        else:
            n_sub = self._substeps(pose, mode, now, dt)
            h = dt / n_sub
            for k in range(n_sub):
                t = now + k * h
                self.position = mode.position(t)
                self.contact = self._penalty(pose, self.position, mode.velocity(t))
                self.plant.set_external_torque(self.contact.torque)
                self.plant.step(currents, h)
            self.position = mode.position(now + dt)
        if self.recording and now + dt >= self._next_record:
            self._record(now + dt)

    def _record(self, t: float) -> None:
        c = self.contact
        mode = 0 if self.mode is None else (1 if isinstance(self.mode, Press) else 2)
        self.track.append([t, mode, *(float(v) * 1e3 for v in self.position),
                           *(float(v) for v in c.force), c.node, c.indentation * 1e3])
        self._next_record = t + RECORD_DT

    def track_json(self) -> dict[str, Any]:
        """The recorded track: ``{"columns": [...], "rows": [[...], ...]}`` (mode 0 off,
        1 press, 2 move; node null when apart)."""
        return {"columns": list(TRACK_COLUMNS), "record_dt_s": RECORD_DT,
                "rows": [list(row) for row in self.track]}

    def _press(self, pose: Pose, mode: Press, t: float) -> Contact:
        jac, top0 = self._press_geometry(pose, mode.node)
        normal = pose.rot[mode.node][:, 2]  # held between pose refreshes
        top = top0 + jac @ (self.plant.joint_angle - pose.actuated)
        magnitude = mode.magnitude(t)
        force = -magnitude * normal
        sink = magnitude / self.stiffness
        self.position = top + (self.radius - sink) * normal
        return Contact(force, mode.node, sink, jac.T @ force)

    def _press_geometry(self, pose: Pose, node: int) -> tuple[FloatArray, FloatArray]:
        """Jacobian and position of ``node``'s surface point, once per pose."""
        key = (id(pose), node)
        if self._press_cache is None or self._press_cache[0] != key:
            self._press_cache = (key, pose.point_jacobian(node, _TOP), pose.point(node, _TOP))
        return self._press_cache[1], self._press_cache[2]

    def _penalty(self, pose: Pose, centre: FloatArray, velocity: FloatArray) -> Contact:
        q = self.plant.joint_angle
        dq = q - pose.actuated
        # the sphere in every node's frame (origins to first order in dq)
        origins = pose.centre + pose.d_centre @ dq
        local = np.einsum("nji,nj->ni", pose.rot, centre - origins)
        reach = self.radius + _HALF_W
        near = np.flatnonzero((local[:, 2] < 0.5 * NODE_HEIGHT + self.radius)
                              & (np.abs(local[:, 0]) < reach) & (np.abs(local[:, 1]) < reach))
        total = np.zeros(3)
        if near.size == 0:
            return Contact(total, None, 0.0, _NO_TORQUE)
        qd = self.plant.joint_velocity
        torque = np.zeros(N_AXES)
        best, best_f, deepest = None, 0.0, 0.0
        for node in near.tolist():
            x, y, z = local[node]
            closest = np.array([min(max(x, -_HALF_W), _HALF_W), min(max(y, -_HALF_W), _HALF_W),
                                0.5 * NODE_HEIGHT])
            gap = local[node] - closest
            dist = float(np.linalg.norm(gap))
            if z < 0.5 * NODE_HEIGHT and closest[0] == x and closest[1] == y:
                depth, out = self.radius + 0.5 * NODE_HEIGHT - z, _UP  # centre below the top
            elif dist < self.radius:
                depth, out = self.radius - dist, gap / max(dist, 1e-12)
            else:
                continue
            normal = pose.rot[node] @ out  # from the node towards the sphere
            jac = pose.point_jacobian(node, closest)
            rate = float(normal @ (jac @ qd - velocity))  # d(depth)/dt
            f = self.stiffness * depth + self.damping * rate
            if f <= 0.0:
                continue
            force = -f * normal
            total += force
            torque += jac.T @ force
            if f > best_f:
                best, best_f = node, f
            deepest = max(deepest, depth)
        return Contact(total, best, deepest, torque)

    def _substeps(self, pose: Pose, mode: Move, now: float, dt: float) -> int:
        """Substeps that keep a contact stable (1 while the sphere is clear of every node)."""
        centre = mode.position(now + dt)
        near = np.linalg.norm(self._surface - centre, axis=1) < self.radius + NODE_WIDTH
        if not near.any() and self.contact.node is None:
            return 1
        return min(MAX_SUBSTEPS, max(1, math.ceil(self._omega * dt / _OMEGA_H)))

    # ------------------------------------------------------------ truth
    def truth(self) -> dict[str, Any]:
        """The finger's state for the ``truth`` answer (mm and N, module frame)."""
        mode = "off" if self.mode is None else ("press" if isinstance(self.mode, Press)
                                                else "move")
        return _truth(mode, self.position, self.contact)

    @staticmethod
    def idle_truth() -> dict[str, Any]:
        """The ``truth`` of a finger never used: off, parked."""
        return _truth("off", PARK, Contact(np.zeros(3), None, 0.0, _NO_TORQUE))


def _truth(mode: str, position: FloatArray, c: Contact) -> dict[str, Any]:
    return {
        "mode": mode,
        "pos_mm": [float(v) * 1e3 for v in position],
        "force_N": [float(v) for v in c.force],
        "force_norm_N": float(np.linalg.norm(c.force)),
        "node": c.node,
        "indentation_mm": c.indentation * 1e3,
    }
