"""Link transforms, loop closure and node poses in numpy (the reference implementation).

Conventions (docs/kinematics.md): the pose of node j in node i for link i -> j is

    iTj = Rz(psi_u) T(e,0,zb) Ry(alpha) Rx(tau) T(l,0,0) Ry(beta) T(e,0,-zb) Rz(-psi_u)

Every function is vectorised over links; ``q`` has shape ``(4, n_links)``
(rows alpha, beta, tau, l). :mod:`.symbolic` builds the same expressions in
casadi for the solvers; the tests check that both agree.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .geometry import DEFAULT_GEOMETRY, Geometry
from .mesh import Mesh

FloatArray = NDArray[np.float64]


def rot(axis: int, angle: FloatArray | float) -> FloatArray:
    """Homogeneous rotations about x (0), y (1) or z (2); shape ``angle.shape + (4, 4)``."""
    ang = np.asarray(angle, dtype=float)
    c, s = np.cos(ang), np.sin(ang)
    out = np.zeros((*ang.shape, 4, 4))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., 3, 3] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def trans(x: FloatArray | float, y: FloatArray | float, z: FloatArray | float) -> FloatArray:
    """Homogeneous translations; broadcast over the arguments."""
    x, y, z = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float), np.asarray(z, float))
    out = np.zeros((*x.shape, 4, 4))
    out[..., [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    out[..., 0, 3], out[..., 1, 3], out[..., 2, 3] = x, y, z
    return out


def link_transforms(
    q: FloatArray, psi: FloatArray, geom: Geometry = DEFAULT_GEOMETRY
) -> FloatArray:
    """iTj of every link, shape ``(n_links, 4, 4)``."""
    alpha, beta, tau, length = q
    zero = np.zeros_like(alpha)
    mats = (
        rot(2, psi),
        trans(geom.e + zero, 0.0, geom.zb),
        rot(1, alpha),
        rot(0, tau),
        trans(length, 0.0, 0.0),
        rot(1, beta),
        trans(geom.e + zero, 0.0, -geom.zb),
        rot(2, -psi),
    )
    out = mats[0]
    for m in mats[1:]:
        out = out @ m
    return out


def inverse(T: FloatArray) -> FloatArray:
    """Inverse of homogeneous transforms (batched)."""
    R, p = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, p)
    out[..., 3, 3] = 1.0
    return out


def loop_products(q: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """Product of the link transforms around every loop (identity when closed), (n_loops, 4, 4)."""
    T = link_transforms(q, mesh.psi, geom)
    Ti = inverse(T)
    out = np.empty((len(mesh.loops), 4, 4))
    for k, loop in enumerate(mesh.loops):
        P = np.eye(4)
        for link, sign in loop:
            P = P @ (T[link] if sign > 0 else Ti[link])
        out[k] = P
    return out


def loop_residuals_48(q: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """The paper's equations (4)-(7): first 3 rows of P - I for every loop, 12 per loop."""
    P = loop_products(q, mesh, geom)
    return (P[:, :3, :] - np.eye(4)[:3]).reshape(-1)


def vee_skew(R: FloatArray) -> FloatArray:
    """vee((R - R^T) / 2): sin(angle) times the rotation axis (batched)."""
    return 0.5 * np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )


def loop_residuals_24(q: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """An independent set, 6 per loop: position of P (m) and vee((R - R^T) / 2) of P."""
    P = loop_products(q, mesh, geom)
    return np.concatenate([P[:, :3, 3], vee_skew(P[:, :3, :3])], axis=1).reshape(-1)


def loop_residual_m(q: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> float:
    """Largest absolute entry of the 48 loop equations (m; rotation entries count as m per m)."""
    return float(np.max(np.abs(loop_residuals_48(q, mesh, geom))))


def node_frames(q: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """Pose of every node in the base frame along the spanning tree, ``(n_nodes, 4, 4)``."""
    T = link_transforms(q, mesh.psi, geom)
    Ti = inverse(T)
    out = np.empty((mesh.n_nodes, 4, 4))
    for i, path in enumerate(mesh.tree):
        P = np.eye(4)
        for link, sign in path:
            P = P @ (T[link] if sign > 0 else Ti[link])
        out[i] = P
    return out


def surface_points(frames: FloatArray, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """Eq. 8: ps_i = 1T_i [0, 0, h/2, 1], shape ``(n_nodes, 3)``."""
    return frames[:, :3, 3] + 0.5 * geom.h * frames[:, :3, 2]


def node_normals(frames: FloatArray) -> FloatArray:
    """r_i = (ps_i - pc_i) / |ps_i - pc_i|: the node z axes, ``(n_nodes, 3)``."""
    return frames[:, :3, 2].copy()
