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
* Closure: 8 links form a spanning tree from the base (:data:`TREE_PARENT`); each of
  the other 4 (:data:`CUT_LINKS`) must land on its outer node's tree pose: 6
  residuals each (position, vee of the rotation's skew part), 24 for the 24 passive
  joints (rod roll tau and length l). The plant's 24 joints are independent axes, so
  the measured angles seldom close exactly; the passive joints are the damped
  least-squares (Levenberg-Marquardt) fit, warm-started from the last one.
* Statics (virtual work): with actuated ``qa`` and passive ``qp`` and the closure
  ``c(qa, qp) = 0``, a node point ``p`` moves by ``dp = (dp/dqa + dp/dqp S) dqa`` with
  ``S = -Cp^+ Ca``; a force ``F`` there loads the joints with ``tau = J^T F``. Every
  derivative is a central finite difference of this module's own pose function,
  evaluated as one batch of 97 joint sets.
"""

from __future__ import annotations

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
#: rods weighted in cm in the least-squares closure (as angles in rad)
_PASSIVE_SCALE = np.concatenate([np.ones(N_LINKS), np.full(N_LINKS, 1e-2)])
#: Tikhonov weight of the passive fit towards the flat pose (scaled units: rad, cm)
_DAMPING = 1e-3
_FLAT = np.concatenate([np.zeros(N_LINKS), np.full(N_LINKS, ROD_MID)])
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
    residual: float  # largest |closure residual| left (m / rad)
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
    """Pose and statics of the mesh, warm-started from the previous call."""

    def __init__(self, iterations: int = 2) -> None:
        self.iterations = iterations
        self._passive = flat_passive()

    def reset(self) -> None:
        """Forget the warm start (the next call starts from the flat pose)."""
        self._passive = flat_passive()

    def pose(self, actuated: FloatArray, iterations: int = 0) -> Pose:
        """The pose at the 24 axis angles [rad], with its derivatives.

        One evaluation at the last passive joints, corrected by one damped Gauss-Newton
        step to first order (what a caller at a few hundred Hz needs: the angles move
        little between calls); ``iterations`` full steps first (a cold start).
        """
        act = np.asarray(actuated, dtype=np.float64)
        if act.shape != (N_AXES,):
            raise ValueError(f"the mesh has {N_AXES} axes, got {act.shape}")
        passive = self._passive
        for it in range(iterations + 1):
            rot, pos, d_rot, d_pos = pose_derivatives(joint_array(act, passive))
            res = closure_residual(rot, pos)
            jac = closure_jacobian(rot, pos, d_rot, d_pos)
            cp = jac[:, _PAS] * _PASSIVE_SCALE
            lhs = cp.T @ cp + _DAMPING**2 * np.eye(2 * N_LINKS)
            pull = (passive - _FLAT) / _PASSIVE_SCALE
            step = -_PASSIVE_SCALE * np.linalg.solve(lhs, cp.T @ res + _DAMPING**2 * pull)
            if it < iterations:
                passive = passive + step
        self._passive = passive + step
        rot = rot + np.tensordot(step, d_rot[_PAS], (0, 0))
        pos = pos + np.tensordot(step, d_pos[_PAS], (0, 0))
        left = float(np.max(np.abs(res + jac[:, _PAS] @ step)))
        # S = dqp/dqa of the damped fit: passive motion per actuated motion
        sens = -_PASSIVE_SCALE[:, None] * np.linalg.solve(lhs, cp.T @ jac[:, _ACT])
        d_rot_q = np.moveaxis(d_rot[_ACT] + np.tensordot(sens, d_rot[_PAS], (0, 0)), 0, -1)
        d_pos_q = np.moveaxis(d_pos[_ACT] + np.tensordot(sens, d_pos[_PAS], (0, 0)), 0, -1)
        return Pose(act.copy(), self._passive.copy(), rot[:N_NODES], pos[:N_NODES], left,
                    d_rot_q[:N_NODES], d_pos_q[:N_NODES])
