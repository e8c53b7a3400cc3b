"""Contact from bearing torques: which node is pressed, and the force on it.

How it works: for every free node ``n`` (1..8, the base 0 is fixed) the force that best
explains the estimated torques is the least-squares solution of ``J_n^T F = tau``
(3 unknowns, 24 equations; ``J_n`` the node's block of
:class:`~fo_firmware_host.compliance.statics.NodeStatics`). The node whose force leaves
the smallest residual wins; a contact is reported when its press ``press_n`` (the
force's component into the surface, along -normal: the quantity an admittance renders)
exceeds ``threshold_n`` (a finger pushes, it never pulls). Pure numpy; the per-node
pseudo-inverses are
computed once per Jacobian refresh (:meth:`ContactSolver.set_statics`).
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


class ContactSolver:
    """Torques (24) -> the best node and its force, for the pose of the last statics."""

    def __init__(self, statics: NodeStatics, threshold_n: float = 0.2,
                 nodes: tuple[int, ...] = tuple(range(1, 9))) -> None:
        self.threshold_n = threshold_n
        self.nodes = nodes
        self.set_statics(statics)

    def set_statics(self, statics: NodeStatics) -> None:
        """A new pose: refresh the per-node pseudo-inverses."""
        self.statics = statics
        self._pinv: list[FloatArray] = [
            np.asarray(np.linalg.pinv(statics.node_jacobian(n).T), dtype=np.float64)
            for n in self.nodes]

    def node_force_map(self, node: int) -> FloatArray:
        """(3, 24): the least-squares force (N) on ``node`` per bearing torque (N m)."""
        out: FloatArray = self._pinv[self.nodes.index(node)]
        return out

    def node_force(self, node: int, torque_nm: FloatArray) -> FloatArray:
        """Least-squares force (N, base frame) on ``node`` explaining ``torque_nm``."""
        out: FloatArray = self.node_force_map(node) @ torque_nm
        return out

    def residual(self, node: int, torque_nm: FloatArray) -> float:
        """RMS torque (N m) that ``node``'s best force leaves unexplained."""
        tau = np.asarray(torque_nm, dtype=np.float64)
        f = self.node_force(node, tau)
        return float(np.linalg.norm(self.statics.node_jacobian(node).T @ f - tau)
                     / np.sqrt(tau.size))

    def solve(self, torque_nm: FloatArray) -> Contact:
        """The contact that best explains ``torque_nm`` (N m, axis order)."""
        tau = np.asarray(torque_nm, dtype=np.float64)
        best: tuple[float, int, FloatArray] | None = None
        for n, pinv in zip(self.nodes, self._pinv, strict=True):
            f = pinv @ tau
            r = float(np.linalg.norm(self.statics.node_jacobian(n).T @ f - tau))
            if best is None or r < best[0]:
                best = (r, n, f)
        assert best is not None
        r, n, f = best
        press = -float(f @ self.statics.normals[n])
        return Contact(n if press >= self.threshold_n else None, f, press,
                       r / np.sqrt(tau.size))


__all__ = ["NO_CONTACT", "Contact", "ContactSolver"]
