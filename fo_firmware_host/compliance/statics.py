"""Statics of the closed mesh: node forces <-> torques on the 24 actuated axial bearings.

How it works
------------
The node surface points ``p(q)`` (eq. 8) follow the spanning tree of the mesh and
depend on all 48 joints ``q = [alpha; beta; tau; l]``; the loop closure
``r(q) = 0`` (24 equations) ties the 24 passive joints (rod roll tau, rod length l)
to the 24 actuated ones. A virtual motion of the actuated angles ``da`` moves the
passive joints by ``dp = -R_p^+ R_a da`` (``R = dr/dq``), so the nodes move by
``J da`` with

    J = dP/da - dP/dp R_p^+ R_a        (3 N x 24, base frame, m/rad)

Since the passive joints carry no torque, virtual work gives the bearing torques of
node forces ``F`` (3 N, N) as ``tau = J^T F`` (N m, axis order). Near the flat pose
``R_p`` loses rank (docs/kinematics.md); the pseudo-inverse then takes the
least-norm passive motion and the estimate there is ill-posed (reported as the
conditioning of the node's block). The casadi expressions are evaluated by casadi's
VM (~2 ms): callers refresh ``J`` when the rigid shape changes, not every cycle.

The 9-node mesh is over-actuated at a general pose: ``R_p`` has rank 23, so one
combination of the actuated angles is fixed by the loops (``feasible`` projects onto
the others) and one passive motion is left to the passive joints alone (a node force
along it loads no bearing: it can be neither sensed nor resisted).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY, Geometry
from fo_firmware_host.kinematics.mesh import FO9, Mesh
from fo_firmware_host.kinematics.symbolic import loop_residuals_24, node_frames

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class NodeStatics:
    """The pose's node points, normals and the actuated Jacobian ``J`` (3 N x 24)."""

    points: FloatArray  # (N, 3) surface points, m
    normals: FloatArray  # (N, 3) node z axes
    jacobian: FloatArray  # (3 N, 24): d points / d actuated angles, m/rad
    feasible: FloatArray  # (24, 24): projector onto the actuated motions the loops allow

    def node_jacobian(self, node: int) -> FloatArray:
        """The (3, 24) block of node ``node`` (0-based, 0 = base)."""
        out: FloatArray = self.jacobian[3 * node : 3 * node + 3]
        return out

    def torques(self, node: int, force: FloatArray) -> FloatArray:
        """Bearing torques (N m, axis order) of ``force`` (N, base frame) on ``node``."""
        out: FloatArray = self.node_jacobian(node).T @ np.asarray(force, dtype=np.float64)
        return out

    def press_capacity(self, node: int, limit_nm: FloatArray) -> tuple[float, int]:
        """The largest press (N, along -normal) on ``node`` that keeps every bearing's
        torque within ``limit_nm`` (per axis: the tension envelope times the pulley
        radius), and the axis that reaches its limit first."""
        lever = np.abs(self.torques(node, -self.normals[node]))  # N m per N of press
        per_axis = np.asarray(limit_nm, dtype=np.float64) / np.maximum(lever, 1e-12)
        axis = int(per_axis.argmin())
        return float(per_axis[axis]), axis


@lru_cache(maxsize=4)
def _functions(mesh: Mesh, geom: Geometry) -> Any:
    n = mesh.n_links
    q = ca.SX.sym("q", 4 * n)
    frames = node_frames(q, mesh, geom)
    points = ca.vertcat(*[F[:3, 3] + 0.5 * geom.h * F[:3, 2] for F in frames])
    normals = ca.vertcat(*[F[:3, 2] for F in frames])
    res = loop_residuals_24(q, mesh, geom)
    return ca.Function("fo_statics", [q], [points, normals, ca.jacobian(points, q),
                                             ca.jacobian(res, q)])


def actuated_columns(n_links: int) -> NDArray[np.intp]:
    """Columns of ``q.reshape(-1)`` in axis order (axis 2k = alpha k, 2k+1 = beta k)."""
    cols = np.empty(2 * n_links, dtype=np.intp)
    cols[0::2] = np.arange(n_links)
    cols[1::2] = n_links + np.arange(n_links)
    return cols


def node_statics(q: FloatArray, mesh: Mesh = FO9, geom: Geometry = DEFAULT_GEOMETRY
                 ) -> NodeStatics:
    """Node points, normals and the closure-consistent actuated Jacobian at joints ``q``.

    ``q`` is a closed joint array ``(4, n_links)`` (forward kinematics or a solve).
    """
    n = mesh.n_links
    pts, nrm, dP, dR = (np.asarray(v) for v in _functions(mesh, geom)(np.ravel(q)))
    act = actuated_columns(n)
    pas = np.arange(2 * n, 4 * n)
    rp_pinv = np.linalg.pinv(dR[:, pas], rcond=1e-9)
    dpas = -rp_pinv @ dR[:, act]
    jac = dP[:, act] + dP[:, pas] @ dpas
    # actuated motions the closure admits: R_a da in the range of R_p
    gap = dR[:, act] - dR[:, pas] @ (rp_pinv @ dR[:, act])
    _, s, vt = np.linalg.svd(gap)
    # relative to R_a: where R_p has full rank the gap is round-off and nothing is cut
    scale = max(float(np.linalg.norm(dR[:, act], 2)), 1e-300)
    rows = vt[: int(np.sum(s > 1e-9 * scale))]
    feasible = np.eye(act.size) - rows.T @ rows
    return NodeStatics(pts.reshape(-1, 3), nrm.reshape(-1, 3), jac, feasible)


__all__ = ["NodeStatics", "actuated_columns", "node_statics"]
