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
  at a speed, then stays (``off`` lifts it back to ``PARK``). The force follows from
  penalty contact with the nodes' top faces (squares of the node width at ``h/2``
  above the centre, on the node frame): ``f = k d + c d'`` (never pulling) along the
  normal of the closest face point, for every node the sphere touches.

The statics come from :class:`hil_mock.mechanism.Mechanism` (the emulator's own
model): a force ``F`` at a point of node n loads the joints with ``tau = J^T F``,
handed to the plant through ``Plant.set_external_torque``. The rods' roll and length
are fitted to the joint angles when the finger comes on (from off; a control command
fits them first, step by step: :meth:`Fingertip.fit_steps`) and held while it is on;
the pose and its Jacobian are refreshed every ``pose_dt`` (20 ms) (every 200 ms
while a moving sphere is over 10 mm from every node); in between, node points move
linearly with the joint angles (``p = p0 + J (q - q0)``).

The penalty spring is much stiffer than the joints behind a node (a few grams of joint
inertia reflected to a node): an explicit force held over a 1 ms physics tick would be
unstable (``omega dt`` ~ 2..5). So the force for each tick is implicit (backward Euler
of the spring and damper against the node's effective mass, the plant's other forces on
the node estimated from its last tick, :meth:`Fingertip._contact`): one plant step per
tick, stable for any stiffness, exactly ``k d`` at rest. Nothing here draws random
numbers or reads a clock: a lockstep run stays reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from hil_mock.mechanism import N_AXES, N_NODES, NODE_HEIGHT, NODE_WIDTH, Mechanism, Pose
from hil_mock.plant import Plant

if TYPE_CHECKING:
    from hil_mock.module import MotorModule

FloatArray = NDArray[np.float64]

RADIUS = 8e-3  # sphere radius [m]
STIFFNESS = 20e3  # penalty stiffness [N/m]
DAMPING = 3.0  # penalty damping [N s/m]
POSE_DT = 20e-3  # pose and Jacobian refresh while on [s]
DEFAULT_SPEED = 10e-3  # move speed [m/s]
#: where the sphere waits before its first move: 40 mm above the base node's top
PARK = np.array([0.0, 0.0, 0.5 * NODE_HEIGHT + 40e-3])
MAX_FORCE = 20.0  # largest force a press may ask for [N]
RECORD_DT = 0.01  # track row interval while recording [s]
MAX_RECORDS = 100_000  # track rows kept (the oldest go first)
#: columns of the recorded track (``--truth FILE``'s "finger" section)
TRACK_COLUMNS = ("t", "mode", "x_mm", "y_mm", "z_mm", "fx_N", "fy_N", "fz_N", "node",
                 "indentation_mm")
_FAR = 10e-3  # this far from every node, the pose is refreshed only every _FAR_POSE_DT
_FAR_POSE_DT = 0.2
_TOP = np.array([0.0, 0.0, 0.5 * NODE_HEIGHT])  # surface point in a node's frame
_HALF_W = 0.5 * NODE_WIDTH
_UP = np.array([0.0, 0.0, 1.0])


def check_press(node: float, force: float, hz: float, ramp: float) -> None:
    """ValueError (one line, ``key=value`` named) unless these make a press."""
    if node != int(node) or not 1 <= node < N_NODES:
        raise ValueError(f"node={node:g}: the free nodes are 1..{N_NODES - 1} "
                         f"(0 is the fixed base)")
    if not 0.0 <= force <= MAX_FORCE:
        raise ValueError(f"force={force:g} outside 0..{MAX_FORCE:g} N")
    for key, value in (("hz", hz), ("ramp", ramp)):
        if not value >= 0.0:
            raise ValueError(f"{key}={value:g} is negative")


def check_speed(speed: float) -> None:
    """ValueError unless ``speed`` can carry a move (> 0)."""
    if not speed > 0.0:
        raise ValueError(f"speed={speed:g} must be > 0")


def warm_up() -> None:
    """Fit and pose a throw-away mechanism once: in a fresh real-time emulator (SCHED_FIFO,
    memory locked) the first fit, LAPACK's first calls, took 16-105 ms, and the first
    ``finger`` command held the SYNC back that long, once over the host's three 20 ms
    timeouts (measured: link lost). ``fo emulate`` calls it before its real-time set-up
    when it takes control commands."""
    mech = Mechanism()
    mech.fit(np.zeros(N_AXES))
    mech.pose(np.zeros(N_AXES)).point_jacobian(1, _TOP)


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

    @classmethod
    def attach(cls, module: MotorModule) -> Fingertip:
        """A fingertip on ``module``'s plant, hooked into its physics step."""
        finger = cls(module.plant)
        module.physics_step = finger.step
        return finger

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
        self._fitted_t = -math.inf  # plant time of the last :meth:`fit_steps`
        self._gap = 0.0  # the sphere's distance to the nearest node top at the last tick
        self._touching = np.zeros(N_NODES, dtype=np.bool_)
        self._v_prev = np.zeros(N_NODES)
        self._f_prev = np.zeros(N_NODES)
        self._press_cache: tuple[Pose, int, FloatArray, FloatArray] | None = None
        self._inv_inertia = 1.0 / plant.params.joint_inertia
        #: when True, a row of the finger's state every RECORD_DT while it is on
        self.recording = False
        self.track: deque[list[Any]] = deque(maxlen=MAX_RECORDS)
        self._next_record = 0.0

    # ------------------------------------------------------------ commands
    def press(self, node: int, force: float, hz: float = 0.0, ramp: float = 0.0,
              now: float = 0.0) -> None:
        """Force mode on ``node`` (1..8) from ``now`` (ValueError: see :func:`check_press`)."""
        check_press(node, force, hz, ramp)
        self.mode = Press(int(node), float(force), float(hz), float(ramp), now)

    def move(self, target: FloatArray, speed: float = DEFAULT_SPEED, now: float = 0.0) -> None:
        """Position mode: go to ``target`` (m, module frame) at ``speed`` (m/s) from ``now``."""
        goal = np.asarray(target, dtype=np.float64)
        if goal.shape != (3,) or not np.isfinite(goal).all():
            raise ValueError("a move needs a finite x, y, z")
        check_speed(speed)
        self.mode = Move(self.position.copy(), goal, float(speed), now)

    def off(self, now: float = 0.0) -> None:
        """Lift the finger: no force from now on, and back to ``PARK``, where the next
        move starts. Left where it was, under a dent the object gives back once the
        finger is off, the next move came on inside the node top: a penalty kick of tens
        of N that threw axis 0 by 0.1-0.2 rad, read by the next render as a press
        (the "phantom dent" of ``bench/compliance.py --realtime``, measured)."""
        self.mode = None
        self.position = PARK.copy()
        self.contact = Contact(np.zeros(3), None, 0.0, _NO_TORQUE)
        self.plant.set_external_torque(0.0)
        self._pose = None
        if self.recording:
            self._record(now)

    def fit_steps(self) -> Generator[None, None, None]:
        """Fit the rods to the joint angles now, one closure step at a time
        (:meth:`Mechanism.fit_steps`); the tick that turns the finger on within
        ``pose_dt`` of it does not fit again. A real-time emulator runs this before a
        command turns the finger on (``hil_mock.control``), its SYNCs in between: that
        tick's fit, 5-8 ms quiet and 20-30 ms under load, held the SYNC back that long."""
        yield from self._mechanism.fit_steps(self.plant.joint_angle)
        self._fitted_t = self.plant.t

    # ------------------------------------------------------------ physics
    def _current_pose(self, now: float, max_age: float) -> Pose:
        if self._pose is None or now - self._pose_t >= max_age - 1e-12:
            if self._pose is None and now - self._fitted_t > self.pose_dt:
                self._mechanism.fit(self.plant.joint_angle)  # just on: rods fitted now
            self._pose = self._mechanism.pose(self.plant.joint_angle)
            self._pose_t = now
        return self._pose

    def step(self, currents: FloatArray, dt: float, now: float) -> None:
        """One physics tick of ``dt`` ending at ``now + dt``: forces, then the plant."""
        mode = self.mode
        if mode is None:
            self.plant.step(currents, dt)
            return
        far = isinstance(mode, Move) and self._gap > _FAR
        pose = self._current_pose(now, _FAR_POSE_DT if far else self.pose_dt)
        if isinstance(mode, Press):
            self.contact = self._press(pose, mode, now + dt)
            self.plant.set_external_torque(self.contact.torque)
            self.plant.step(currents, dt)
        else:
            self.position = mode.position(now + dt)
            self.contact = self._contact(pose, self.position, mode.velocity(now), dt)
            self.plant.set_external_torque(self.contact.torque)
            self.plant.step(currents, dt)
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
        normal = pose.normals[mode.node]  # held between pose refreshes
        normal = normal / np.linalg.norm(normal)
        top = top0 + jac @ (self.plant.joint_angle - pose.actuated)
        magnitude = mode.magnitude(t)
        force = -magnitude * normal
        sink = magnitude / self.stiffness
        self.position = top + (self.radius - sink) * normal
        return Contact(force, mode.node, sink, jac.T @ force)

    def _press_geometry(self, pose: Pose, node: int) -> tuple[FloatArray, FloatArray]:
        """Jacobian and position of ``node``'s surface point, once per pose."""
        cache = self._press_cache
        if cache is None or cache[0] is not pose or cache[1] != node:
            cache = self._press_cache = (pose, node, pose.point_jacobian(node, _TOP),
                                         pose.point(node, _TOP))
        return cache[2], cache[3]

    def _touches(self, pose: Pose, centre: FloatArray
                 ) -> Iterator[tuple[int, float, FloatArray, FloatArray]]:
        """``(node, depth, push, jac)`` for each node top the sphere overlaps: ``push``
        the unit direction the finger pushes the node (module frame), ``jac`` the (3, 24)
        Jacobian of the contact point."""
        local = self._local(pose, centre, self.plant.joint_angle)
        gaps = self._gaps(local)
        self._gap = float(gaps.min())
        for node in np.flatnonzero(gaps < 0.0).tolist():
            x, y, z = local[node]
            closest = np.array([min(max(x, -_HALF_W), _HALF_W), min(max(y, -_HALF_W), _HALF_W),
                                0.5 * NODE_HEIGHT])
            gap = local[node] - closest
            dist = float(np.linalg.norm(gap))
            if z < 0.5 * NODE_HEIGHT and closest[0] == x and closest[1] == y:
                depth, out = self.radius + 0.5 * NODE_HEIGHT - z, _UP  # centre below the top
            else:
                depth, out = self.radius - dist, gap / max(dist, 1e-12)
            yield node, depth, -(pose.rot[node] @ out), pose.point_jacobian(node, closest)

    def _contact(self, pose: Pose, centre: FloatArray, velocity: FloatArray, dt: float
                 ) -> Contact:
        """The contact force over the coming tick of ``dt`` (0: at rest, explicitly).

        Implicit penalty (backward Euler of the spring and damper against the node's
        effective mass ``m`` along the push, from the joint inertias behind it), with
        the node's other forces ``F_o`` estimated from its last tick:
        ``f = (k d + a (w - v) - g F_o) / (1 + g)``, ``a = k dt + c``, ``g = a dt / m``,
        ``v``/``w`` the node's and the sphere's speeds along the push. At rest
        (``F_o = -f``) it is ``k d`` exactly; for any stiffness it is stable.
        """
        k, c = self.stiffness, self.damping
        a = k * dt + c
        qd = self.plant.joint_velocity
        total, torque = np.zeros(3), np.zeros(N_AXES)
        touching = np.zeros(N_NODES, dtype=np.bool_)
        best, best_f, deepest = None, 0.0, 0.0
        for node, depth, push, jac in self._touches(pose, centre):
            ju = push @ jac
            g = a * dt * float((ju * ju) @ self._inv_inertia)  # a dt / m (0 on the base)
            v = float(ju @ qd)
            g_other = 0.0  # g F_o, F_o = m dv/dt - f_prev: what the rest did last tick
            if self._touching[node] and dt > 0.0:
                g_other = a * (v - self._v_prev[node]) - g * self._f_prev[node]
            f = max((k * depth + a * (float(push @ velocity) - v) - g_other) / (1.0 + g), 0.0)
            touching[node] = True
            self._v_prev[node], self._f_prev[node] = v, f
            if f == 0.0:
                continue
            force = f * push
            total += force
            torque += jac.T @ force
            if f > best_f:
                best, best_f = node, f
            deepest = max(deepest, depth)
        self._touching = touching
        return Contact(total, best, deepest, torque)

    def touch(self, centre: FloatArray) -> Contact:
        """The penalty contact of the sphere at rest at ``centre`` (m) with the mesh as
        the plant holds it now (nothing is applied, nothing remembered)."""
        pose = self._current_pose(self.plant.t, self.pose_dt)
        saved = self._touching, self._v_prev.copy(), self._f_prev.copy()
        try:
            return self._contact(pose, np.asarray(centre, dtype=np.float64), np.zeros(3), 0.0)
        finally:
            self._touching, self._v_prev, self._f_prev = saved

    def _local(self, pose: Pose, centre: FloatArray, q: FloatArray) -> FloatArray:
        """The sphere's centre in every node's frame, (9, 3) (origins to first order)."""
        origins = pose.centre + pose.d_centre @ (q - pose.actuated)
        out: FloatArray = np.einsum("nji,nj->ni", pose.rot, centre - origins)
        return out

    def _gaps(self, local: FloatArray) -> FloatArray:
        """Distance from the sphere to each node's top face (negative: overlap), (9,)."""
        over = np.maximum(np.abs(local[:, :2]) - _HALF_W, 0.0)
        above = local[:, 2] - 0.5 * NODE_HEIGHT
        out: FloatArray = np.sqrt((over**2).sum(axis=1) + above**2) - self.radius
        return np.where((above < 0.0) & (over.sum(axis=1) == 0.0), above - self.radius, out)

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
        "torque_Nm": [float(v) for v in c.torque],
    }
