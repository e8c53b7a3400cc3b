"""The emulator's own model of the 9-node mesh: pose from the 24 joint angles, and statics.

How it works
------------
This is deliberately written apart from the host's kinematics (``fo_firmware_host``,
casadi): the fingertip's truth must not share a bug with the estimator it judges. Only
the paper's dimensions and the project's conventions (docs/kinematics.md) are common;
``tests/hil_mock/test_mechanism.py`` checks that both sides agree on a pose.

* Mesh: nodes 0..8 (0 = the fixed base, then +x, (+x,+y), +y, (-x,+y), -x, (-x,-y),
  -y, (+x,-y)), 12 links directed inner -> outer in the order of :data:`LINKS`.
  Emulated axis ``a`` is link ``a // 2``'s alpha (even ``a``) or beta (odd ``a``): the
  boards' axis order is the kinematics' actuated order and the plant's joint angle is
  the kinematic angle in rad (the host's calibration maps AS5040 counts onto it).
* Link i -> j: ``Rz(psi) T(e,0,zb) Ry(alpha) Rx(tau) T(l,0,0) Ry(beta) T(e,0,-zb)
  Rz(-psi)``, composed here as rotation + translation (never 4x4 chains), batched
  over a leading axis of joint sets.
* Closure: 8 links form a spanning tree from the base (:data:`TREE_LINK`); each of
  the other 4 (:data:`CUT_LINKS`) must land on its outer node's tree pose: 6
  residuals each (position, vee of the rotation's skew part), 24 for the 24 passive
  joints (rod roll tau and length l). The plant's 24 joints are independent axes, so
  their angles seldom close exactly (a press deflects them as no closed mesh could),
  and the passive joints alone cannot always make up for it (out of the plane they
  do nothing). So the rods' roll and length come from a fit (:meth:`Mechanism.fit`:
  the angles' own closure on the passive joints alone where there is one, else the
  closed pose nearest to the angles, minimum-norm Gauss-Newton over all 48 joints with
  the angles weighted 10x stiffer than the rods' roll and lengths in cm), made when
  asked (the fingertip: when it comes on) and then held: the frames are taken at the
  angles as they are with those rods, a function of the angles alone. (A fit that
  kept chasing the closure under a press made the mesh creep: the contact point's
  lever on beta grew by half in 0.8 s, until that joint slipped.)
  ``Pose.residual`` says how far from closed the angles are.
* Statics (virtual work): a force ``F`` at a point ``p`` of node n loads the joints
  with ``tau = J^T F``, ``J = dp/dqa + dp/dqp S`` the motion of ``p`` per axis angle
  with the passive joints following as the loops make them, ``S = -Cp^+ Ca``
  (:attr:`Mechanism.passive_follow`, taken where the rods are fitted and held with
  them). This is the real mesh's statics: its rods telescope and roll freely, so they
  carry no generalised force, and a press is shared by the closed loops (Lagrange:
  ``tau_a = -(dp/dqa^T F + Ca^T lam)``, ``Cp^T lam = -dp/dqp^T F``). The plant's 24
  axes are independent bodies with no loop to carry that share, so the share is put on
  them here. (Until round 2 the passive joints were held and a corner's load split half
  and half over its two paths: that reads a corner press at 0.41 of the loops' torque
  on its bearings and made the host's estimate of a corner 2x low.) ``Cp`` is rank
  deficient (the flat pose: 19 of 24; the symmetric dome: 23) and ill-conditioned near
  it: the least-norm pseudo-inverse leaves the loops' indeterminate internal preload
  at zero, and modes held with under 1 % of the best lever are cut
  (:data:`_FOLLOW_RCOND`). A corner's frame is still the mean of its two paths' (the
  plant's angles do not close under a press; :func:`statics_frames`).
* Derivatives: each link's own is a central finite difference of :func:`link_poses`;
  a joint of link k turns every body beyond it, ``dT_b = (T_in dL T_out^-1) T_b``.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# ---------------------------------------------------------------- shared constants
#: bearing offset from the node centre along the link [m] (docs/kinematics.md)
BEARING_OFFSET = 3e-3
#: bearing height above the node centre [m]
BEARING_HEIGHT = 0.0
#: node height [m]: the surface point sits NODE_HEIGHT / 2 above the centre
NODE_HEIGHT = 22e-3
#: node width [m]: the top face is NODE_WIDTH x NODE_WIDTH
NODE_WIDTH = 18e-3
#: rod length of the flat pose (mid-range of 22..37 mm) [m]
ROD_MID = 29.5e-3

N_NODES = 9
#: grid position of each node (x, y in spacings)
GRID = np.array([(0, 0), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)])
#: (inner, outer) node of each link, in axis order (axes 2k, 2k+1 = link k)
LINKS = ((0, 1), (0, 3), (0, 5), (0, 7), (1, 2), (1, 8), (3, 2), (3, 4), (5, 4), (5, 6),
         (7, 6), (7, 8))
N_LINKS = len(LINKS)
N_AXES = 2 * N_LINKS
#: the tree link that reaches each node (None for the base)
TREE_LINK: tuple[int | None, ...] = (None, 0, 4, 1, 7, 2, 9, 3, 5)
#: links outside the tree: each closes one loop
CUT_LINKS = (6, 8, 10, 11)
#: nodes in an order where every node's tree parent comes first
_TREE_ORDER = (1, 3, 5, 7, 2, 4, 6, 8)

_PSI = np.array([np.arctan2(*(GRID[j] - GRID[i])[::-1]) for i, j in LINKS])
_CPSI, _SPSI = np.cos(_PSI), np.sin(_PSI)


_RZ = np.zeros((N_LINKS, 3, 3))
_RZ[:, 0, 0], _RZ[:, 0, 1], _RZ[:, 1, 0], _RZ[:, 1, 1] = _CPSI, -_SPSI, _SPSI, _CPSI
_RZ[:, 2, 2] = 1.0
_RZT = np.ascontiguousarray(np.swapaxes(_RZ, -1, -2))


def link_poses(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rotation ``(..., 12, 3, 3)`` and translation ``(..., 12, 3)`` of every link.

    ``q`` is ``(..., 4, 12)``: rows alpha, beta, tau, l. Written out element by element
    (``Ry(alpha) Rx(tau) Ry(beta)`` in the link's own frame, x along the link), then
    turned by ``Rz(psi)``.
    """
    ca, sa = np.cos(q[..., 0, :]), np.sin(q[..., 0, :])
    cb, sb = np.cos(q[..., 1, :]), np.sin(q[..., 1, :])
    ct, st = np.cos(q[..., 2, :]), np.sin(q[..., 2, :])
    length = q[..., 3, :]
    m = np.empty((*ca.shape, 3, 3))
    m[..., 0, 0] = ca * cb - sa * ct * sb
    m[..., 0, 1] = sa * st
    m[..., 0, 2] = ca * sb + sa * ct * cb
    m[..., 1, 0] = st * sb
    m[..., 1, 1] = ct
    m[..., 1, 2] = -st * cb
    m[..., 2, 0] = -sa * cb - ca * ct * sb
    m[..., 2, 1] = ca * st
    m[..., 2, 2] = ca * ct * cb - sa * sb
    e, zb = BEARING_OFFSET, BEARING_HEIGHT
    local = np.empty((*ca.shape, 3))  # bearing + rod + bearing, in the link's frame
    local[..., 0] = e + length * ca + e * m[..., 0, 0] - zb * m[..., 0, 2]
    local[..., 1] = e * m[..., 1, 0] - zb * m[..., 1, 2]
    local[..., 2] = zb - length * sa + e * m[..., 2, 0] - zb * m[..., 2, 2]
    rot = _RZ @ m @ _RZT
    pos = (_RZ @ local[..., None])[..., 0]
    return rot, pos


def _paths() -> NDArray[np.bool_]:
    """``(12, 13)``: does link k move body b (nodes 0..8, then the 4 cut landing poses)?"""
    moves = np.zeros((N_LINKS, N_NODES + len(CUT_LINKS)), dtype=np.bool_)
    for node in range(N_NODES):
        n = node
        while (k := TREE_LINK[n]) is not None:
            moves[k, node] = True
            n = LINKS[k][0]
    for c, k in enumerate(CUT_LINKS):
        moves[:, N_NODES + c] = moves[:, LINKS[k][0]]
        moves[k, N_NODES + c] = True
    return moves


_MOVES48 = np.tile(_paths(), (4, 1))  # by joint v = row * 12 + link
_INNER = np.array([i for i, _ in LINKS])
_CUT_OUTER = np.array([LINKS[k][1] for k in CUT_LINKS])
#: the corners (each reached by a tree link and a cut link) and their cut bodies
_CORNERS = _CUT_OUTER
_CUT_BODIES = N_NODES + np.arange(len(CUT_LINKS))


def _bodies(lr: FloatArray, lp: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Poses of the 13 bodies (9 node frames along the tree, then the cut links' landing
    poses) from the link poses of one joint set."""
    rot = np.empty((N_NODES + len(CUT_LINKS), 3, 3))
    pos = np.empty((N_NODES + len(CUT_LINKS), 3))
    rot[0], pos[0] = np.eye(3), 0.0
    for node in _TREE_ORDER:
        k = TREE_LINK[node]
        assert k is not None
        parent = LINKS[k][0]
        rot[node] = rot[parent] @ lr[k]
        pos[node] = pos[parent] + rot[parent] @ lp[k]
    for c, k in enumerate(CUT_LINKS):
        inner = LINKS[k][0]
        rot[N_NODES + c] = rot[inner] @ lr[k]
        pos[N_NODES + c] = pos[inner] + rot[inner] @ lp[k]
    return rot, pos


def _load_paths(rot: FloatArray, pos: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Bodies' poses (or their derivatives) -> the nodes' statics poses: a corner's is
    the mean of its two paths (the tree's and its cut link's), every other node's the
    tree's."""
    r, p = rot[..., :N_NODES, :, :].copy(), pos[..., :N_NODES, :].copy()
    r[..., _CORNERS, :, :] = 0.5 * (r[..., _CORNERS, :, :] + rot[..., _CUT_BODIES, :, :])
    p[..., _CORNERS, :] = 0.5 * (p[..., _CORNERS, :] + pos[..., _CUT_BODIES, :])
    return r, p


def statics_frames(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The frames whose derivatives the statics use, for a joint array ``(4, 12)``:
    rotations (9, 3, 3) and centre points (9, 3), module frame [m]; each node along the
    tree, each corner the mean of its two paths (no closure: the joints as given)."""
    return _load_paths(*_bodies(*link_poses(np.asarray(q, dtype=np.float64))))


def _vee(e: FloatArray) -> FloatArray:
    """vee((E - E^T) / 2), batched."""
    return 0.5 * np.stack([e[..., 2, 1] - e[..., 1, 2], e[..., 0, 2] - e[..., 2, 0],
                           e[..., 1, 0] - e[..., 0, 1]], axis=-1)


def closure_residual(rot: FloatArray, pos: FloatArray) -> FloatArray:
    """The 24 closure residuals (m; rad for small angles) of the bodies' poses."""
    rj, pj = rot[_CUT_OUTER], pos[_CUT_OUTER]
    rc, pc = rot[N_NODES:], pos[N_NODES:]
    rjt = np.swapaxes(rj, -1, -2)
    dp = (rjt @ (pc - pj)[..., None])[..., 0]
    out: FloatArray = np.concatenate([dp, _vee(rjt @ rc)], axis=-1).reshape(-1)
    return out


def joint_array(actuated: FloatArray, passive: FloatArray) -> FloatArray:
    """``(4, 12)`` joints from the 24 axis angles (axis order) and ``[tau; l]`` (24)."""
    q = np.empty((4, N_LINKS))
    q[0], q[1] = actuated[0::2], actuated[1::2]
    q[2], q[3] = passive[:N_LINKS], passive[N_LINKS:]
    return q


def flat_passive() -> FloatArray:
    """Passive joints of the flat pose: no roll, rods at mid length."""
    return np.concatenate([np.zeros(N_LINKS), np.full(N_LINKS, ROD_MID)])


#: finite-difference step per joint row (rad for the angles, m for the rods)
_FD_STEP = np.array([1e-6, 1e-6, 1e-6, 1e-8])
#: column weights of the minimum-norm closure steps: the axis angles 10x stiffer than
#: the rods' roll (rad), the rods' length in cm
_SCALE = np.concatenate([np.full(2 * N_LINKS, 0.1), np.ones(N_LINKS), np.full(N_LINKS, 1e-2)])
#: relative singular-value cut of those steps (the flat pose is singular)
_RCOND = 1e-6
#: relative singular-value cut of the loops' passive motion: modes the loops hold with
#: under 1 % of their best lever are left free (the real rods' and joints' compliance
#: takes them; the least-squares load on them grows as 1 / sigma and threw the plant's
#: joints about near the flat pose). The dome's weakest mode is at 2.3 %.
_FOLLOW_RCOND = 1e-2
#: joint index v = row * 12 + link of the axis angles (axis order) and of tau, l
_ACT = np.empty(N_AXES, dtype=np.intp)
_ACT[0::2], _ACT[1::2] = np.arange(N_LINKS), N_LINKS + np.arange(N_LINKS)
_PAS = np.arange(2 * N_LINKS, 4 * N_LINKS)


def pose_derivatives(q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Bodies' poses and their derivatives along each of the 48 joints (v = row*12 + link).

    Each link's own derivative is a central finite difference of :func:`link_poses`;
    a joint of link k turns everything beyond it: ``dT_b = (T_in dL T_out^-1) T_b``.
    Returns ``rot (13,3,3), pos (13,3), d_rot (48,13,3,3), d_pos (48,13,3)``.
    """
    step = _FD_STEP[:, None] * np.eye(4)[:, :, None]  # (4 rows, 4, 1)
    batch = np.concatenate([q[None], q + step, q - step])  # (9, 4, 12)
    lr, lp = link_poses(batch)
    inv_2h = (0.5 / _FD_STEP)[:, None, None, None]
    dlr = ((lr[1:5] - lr[5:]) * inv_2h).reshape(4 * N_LINKS, 3, 3)  # v = row * 12 + k
    dlp = ((lp[1:5] - lp[5:]) * inv_2h[..., 0]).reshape(4 * N_LINKS, 3)
    rot, pos = _bodies(lr[0], lp[0])
    r_in = np.tile(rot[_INNER], (4, 1, 1))  # (48, 3, 3) pose of each joint's inner node
    r_out = r_in @ np.tile(lr[0], (4, 1, 1))
    p_out = np.tile(pos[_INNER] + (rot[_INNER] @ lp[0][..., None])[..., 0], (4, 1))
    g_rot = r_in @ dlr @ np.swapaxes(r_out, -1, -2)
    g_pos = (r_in @ dlp[..., None] - g_rot @ p_out[..., None])[..., 0]
    moves = _MOVES48[:, :, None]  # (48, 13, 1)
    d_rot = (g_rot[:, None] @ rot[None]) * moves[..., None]
    d_pos = (g_rot @ pos.T).swapaxes(-1, -2) + g_pos[:, None, :]
    d_pos *= moves
    return rot, pos, d_rot, d_pos


def closure_jacobian(rot: FloatArray, pos: FloatArray, d_rot: FloatArray,
                     d_pos: FloatArray) -> FloatArray:
    """``(24, 48)``: derivative of :func:`closure_residual` along each joint."""
    rj, pj = rot[_CUT_OUTER], pos[_CUT_OUTER]
    rc, pc = rot[N_NODES:], pos[N_NODES:]
    drj, dpj = d_rot[:, _CUT_OUTER], d_pos[:, _CUT_OUTER]
    drc, dpc = d_rot[:, N_NODES:], d_pos[:, N_NODES:]
    rjt = np.swapaxes(rj, -1, -2)
    drjt = np.swapaxes(drj, -1, -2)
    d_dp = (drjt @ (pc - pj)[..., None] + rjt @ (dpc - dpj)[..., None])[..., 0]
    d_e = drjt @ rc + rjt @ drc
    out: FloatArray = np.concatenate([d_dp, _vee(d_e)], axis=-1).reshape(4 * N_LINKS, 24).T
    return out


@dataclass(frozen=True)
class Pose:
    """The mesh at one set of joint angles (module frame = the base node's frame, m)."""

    actuated: FloatArray  # (24,) axis order
    passive: FloatArray  # (24,) tau of links 0..11, then l
    rot: FloatArray  # (9, 3, 3) node frames
    centre: FloatArray  # (9, 3) node centre points
    residual: float  # largest |closure residual| at these joints (m / rad)
    d_rot: FloatArray  # (9, 3, 3, 24) derivative of each frame along the closure
    d_centre: FloatArray  # (9, 3, 24)

    @property
    def normals(self) -> FloatArray:
        """Node z axes (surface normals), (9, 3)."""
        out: FloatArray = self.rot[:, :, 2]
        return out

    @property
    def surface(self) -> FloatArray:
        """Surface points ``pc + h/2 z`` of the nodes, (9, 3)."""
        out: FloatArray = self.centre + 0.5 * NODE_HEIGHT * self.normals
        return out

    def point(self, node: int, local: FloatArray) -> FloatArray:
        """Module-frame position of a point given in ``node``'s frame."""
        out: FloatArray = self.centre[node] + self.rot[node] @ local
        return out

    def point_jacobian(self, node: int, local: FloatArray) -> FloatArray:
        """``(3, 24)``: how a point fixed in ``node``'s frame moves per axis angle."""
        out: FloatArray = self.d_centre[node] + np.einsum("ijk,j->ik", self.d_rot[node], local)
        return out

    def torques(self, node: int, local: FloatArray, force: FloatArray) -> FloatArray:
        """Joint torques (24, N m) of ``force`` (N, module frame) applied at a node point:
        ``tau = J^T F`` (virtual work)."""
        out: FloatArray = self.point_jacobian(node, local).T @ force
        return out


class Mechanism:
    """Pose and statics of the mesh with the rods' roll and length of the last :meth:`fit`."""

    def __init__(self) -> None:
        #: tau of links 0..11, then l [rad, m]: the flat pose until fitted
        self.passive = flat_passive()
        #: (24 passive, 24 axes): how the loops move the passive joints per axis angle
        #: (``-Cp^+ Ca``), taken where the rods were fitted and held with them
        self.passive_follow = _passive_follow(np.zeros(N_AXES), self.passive)

    def fit(self, actuated: FloatArray, steps: int = 20) -> float:
        """Fit the rods' roll and length to the 24 axis angles [rad]; returns the closure
        residual left (m / rad). Up to ``steps`` Gauss-Newton steps on the passive joints
        alone from the last fit (the flat pose at first: the angles' own closure, where
        there is one), else as many minimum-norm steps over all 48 joints (the closed
        pose nearest to them). Starting from the last fit keeps the rods where they
        were along the mesh's one unheld "breathing" mode: refitted from the flat pose
        after a press, they could land millimetres away and the fingertip missed the
        node it was sent to."""
        work = self.fit_steps(actuated, steps)
        while True:
            try:
                next(work)
            except StopIteration as done:
                return float(done.value)

    def fit_steps(self, actuated: FloatArray, steps: int = 20) -> Generator[None, None, float]:
        """:meth:`fit` one closure step at a time: yields after each (a step costs about
        1 ms, the whole fit 5-30 ms: a real-time emulator runs its SYNCs in between,
        ``hil_mock.control``), returns the residual left. The rods change at the end."""
        x = np.empty(4 * N_LINKS)
        x[_ACT], x[_PAS] = _axis_angles(actuated), self.passive
        fit, closed = yield from _converge(x, steps, _PAS)
        if not closed:
            fit, _ = yield from _converge(x, steps, slice(None))
        x[_PAS] = fit[_PAS]
        follow = _passive_follow(x[_ACT], x[_PAS])
        yield
        self.passive, self.passive_follow = x[_PAS].copy(), follow
        return float(np.max(np.abs(_closure_step(x, _PAS)[4])))

    def pose(self, actuated: FloatArray) -> Pose:
        """The mesh at the 24 axis angles [rad] as they are, with the fitted rods: the
        frames and statics Jacobians of :func:`statics_frames`."""
        act = _axis_angles(actuated)
        rot, pos, d_rot, d_pos = pose_derivatives(joint_array(act, self.passive))
        res = float(np.max(np.abs(closure_residual(rot, pos))))
        rot, pos = _load_paths(rot, pos)
        follow = self.passive_follow
        d_rot_q, d_pos_q = _load_paths(  # (24 axes, 9, ...): the loops' passive motion too
            d_rot[_ACT] + np.einsum("pa,p...->a...", follow, d_rot[_PAS]),
            d_pos[_ACT] + np.einsum("pa,p...->a...", follow, d_pos[_PAS]))
        return Pose(act.copy(), self.passive.copy(), rot, pos, res,
                    np.moveaxis(d_rot_q, 0, -1), np.moveaxis(d_pos_q, 0, -1))


def _passive_follow(actuated: FloatArray, passive: FloatArray) -> FloatArray:
    """``-Cp^+ Ca`` (24 x 24) at these joints: the passive motion that keeps the loops
    closed under an actuated one (least squares, least norm: SI units, unweighted)."""
    jac = closure_jacobian(*pose_derivatives(joint_array(actuated, passive)))
    out: FloatArray = -np.linalg.pinv(jac[:, _PAS], rcond=_FOLLOW_RCOND) @ jac[:, _ACT]
    return out


def _axis_angles(actuated: FloatArray) -> FloatArray:
    act = np.asarray(actuated, dtype=np.float64)
    if act.shape != (N_AXES,):
        raise ValueError(f"the mesh has {N_AXES} axes, got {act.shape}")
    return act


def _converge(x: FloatArray, steps: int, cols: slice | NDArray[np.intp]
              ) -> Generator[None, None, tuple[FloatArray, bool]]:
    """Up to ``steps`` closure steps over ``cols`` (yielding after each): the joints, and
    whether they close.

    Stops early at a least-squares point that does not close (the residual no longer
    falls): the measured angles of a loaded mesh have no exact closure over the passive
    joints alone, and the steps after that only creep along the mesh's unheld
    "breathing" mode (each 0.65 of the last: measured) without closing anything, so the
    rods stay where they were and the fit costs 2-9 closure steps instead of 20 (19 ms
    -> ~5 ms, which a real-time emulator spends inside one SYNC period when the finger
    comes on: a 20-37 ms stall, the host's "no SYNC within 20 ms", before)."""
    last = math.inf
    for _ in range(steps):
        step = _closure_step(x, cols)
        res = float(np.max(np.abs(step[4])))
        if not res > 1e-12:
            return x, True
        if not res < last * (1.0 - _STALLED):
            return x, False
        last = res
        x = x + step[6]
        yield
    return x, bool(np.max(np.abs(_closure_step(x, cols)[4])) <= 1e-12)


#: a closure step that lowers the residual by less than this share has stalled
_STALLED = 1e-6


def _closure_step(x: FloatArray, cols: slice | NDArray[np.intp]) -> tuple[FloatArray, ...]:
    """Poses and derivatives at the joints ``x`` (48, v = row*12 + link), the residual,
    its Jacobian and the weighted minimum-norm Gauss-Newton step over ``cols``."""
    rot, pos, d_rot, d_pos = pose_derivatives(x.reshape(4, N_LINKS))
    res = closure_residual(rot, pos)
    jac = closure_jacobian(rot, pos, d_rot, d_pos)
    step = np.zeros(4 * N_LINKS)
    scale = _SCALE[cols]
    step[cols] = -scale * np.linalg.lstsq(jac[:, cols] * scale, res, rcond=_RCOND)[0]
    return rot, pos, d_rot, d_pos, res, jac, step
