"""Contact from bearing torques: which node is pressed, and the force on it.

How it works: for every free node ``n`` (1..8, the base 0 is fixed) the force that best
explains the estimated torques is the least-squares solution of ``J_n^T F = tau``
(3 unknowns, 24 equations; ``J_n`` the node's block of
:class:`~fo_firmware_host.compliance.statics.NodeStatics`). The node whose force leaves
the smallest residual wins; a contact is reported when its press ``press_n`` (the
force's component into the surface, along -normal: the quantity an admittance renders)
exceeds ``threshold_n`` (a finger pushes, it never pulls). Everything is linear in
``tau``: the per-node force maps ``P_n = (J_n^T)^+``, press rows ``-n_n^T P_n`` and
residual maps ``J_n^T P_n - I`` are stacked into one matrix per pose
(:meth:`ContactSolver.set_statics`), so one cycle's fit of all nodes is one
matrix-vector product (:meth:`ContactSolver.fit`; the renderer's per-cycle budget).
Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.compliance.statics import NodeStatics

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Contact:
    """The estimated contact of one cycle (``node`` None: nothing touches)."""

    node: int | None
    force_n: FloatArray  # (3,) force on the mesh, base frame, N
    press_n: float  # component into the surface (-normal), N
    residual_nm: float  # rms torque left unexplained, N m

    def as_dict(self) -> dict[str, object]:
        """JSON-ready form (status, telemetry)."""
        return {"node": self.node, "force_N": [float(f) for f in self.force_n],
                "press_N": self.press_n, "residual_mNm": self.residual_nm * 1e3}


NO_CONTACT = Contact(None, np.zeros(3), 0.0, 0.0)


@dataclass(frozen=True)
class NodeFits:
    """One cycle's least-squares fit of every free node (arrays in ``nodes`` order)."""

    forces_n: FloatArray  # (m, 3) force on each node, base frame, N
    press_n: FloatArray  # (m,) its component into the surface, N
    residual_nm: FloatArray  # (m,) rms torque each leaves unexplained, N m


class ContactSolver:
    """Torques (24) -> the best node and its force, for the pose of the last statics."""

    def __init__(self, statics: NodeStatics, threshold_n: float = 0.2,
                 nodes: tuple[int, ...] = tuple(range(1, 9))) -> None:
        self.threshold_n = threshold_n
        self.nodes = nodes
        self.set_statics(statics)

    def set_statics(self, statics: NodeStatics) -> None:
        """A new pose: refresh the stacked per-node maps."""
        self.statics = statics
        self._index = {n: i for i, n in enumerate(self.nodes)}
        n_ax = statics.jacobian.shape[1]
        pinv = [np.asarray(np.linalg.pinv(statics.node_jacobian(n).T), dtype=np.float64)
                for n in self.nodes]
        press = [-statics.normals[n] @ p for n, p in zip(self.nodes, pinv, strict=True)]
        resid = [statics.node_jacobian(n).T @ p - np.eye(n_ax)
                 for n, p in zip(self.nodes, pinv, strict=True)]
        m = len(self.nodes)
        self._pinv = pinv
        self._split = (3 * m, 4 * m)
        self._maps: FloatArray = np.vstack([*pinv, np.vstack(press), *resid])
        self._rms = 1.0 / np.sqrt(n_ax)

    def node_force_map(self, node: int) -> FloatArray:
        """(3, 24): the least-squares force (N) on ``node`` per bearing torque (N m)."""
        return self._pinv[self._index[node]]

    def node_force(self, node: int, torque_nm: FloatArray) -> FloatArray:
        """Least-squares force (N, base frame) on ``node`` explaining ``torque_nm``."""
        out: FloatArray = self.node_force_map(node) @ torque_nm
        return out

    def residual(self, node: int, torque_nm: FloatArray) -> float:
        """RMS torque (N m) that ``node``'s best force leaves unexplained."""
        return float(self.fit(torque_nm).residual_nm[self._index[node]])

    def fit(self, torque_nm: FloatArray) -> NodeFits:
        """Every free node's force, press and residual for ``torque_nm`` (one product)."""
        y = self._maps @ torque_nm
        a, b = self._split
        res = y[b:].reshape(len(self.nodes), -1)
        return NodeFits(y[:a].reshape(-1, 3), y[a:b],
                        np.sqrt(np.einsum("ij,ij->i", res, res)) * self._rms)

    def index(self, node: int) -> int:
        """``node``'s row in a :class:`NodeFits`."""
        return self._index[node]

    def pick(self, fits: NodeFits) -> Contact:
        """The contact of one cycle's fits: the smallest residual, if it presses."""
        i = int(fits.residual_nm.argmin())
        press = float(fits.press_n[i])
        return Contact(self.nodes[i] if press >= self.threshold_n else None, fits.forces_n[i],
                       press, float(fits.residual_nm[i]))

    def solve(self, torque_nm: FloatArray) -> Contact:
        """The contact that best explains ``torque_nm`` (N m, axis order)."""
        return self.pick(self.fit(np.asarray(torque_nm, dtype=np.float64)))


__all__ = ["NO_CONTACT", "Contact", "ContactSolver", "NodeFits"]
