"""The result of one inverse-kinematics solve: the contract between solver, tables and daemon."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .bodies import CLEARANCE
from .surfaces import DOMAIN_MARGIN

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class IKSolution:
    """Joint values, predicted node poses and errors for one wanted surface.

    Joint arrays are in link order (docs/kinematics.md), radians and metres.
    ``nodes`` are the 9 node surface points ps (eq. 8) in the base frame, metres;
    ``normals`` the node z axes r_i; ``d`` (m) and ``a`` (rad) the errors of
    nodes 2..9 (eq. 9, and eq. 10 read as atan2(|r x n|, r.n)).
    """

    alpha: FloatArray  # (12,)
    beta: FloatArray  # (12,)
    tau: FloatArray  # (12,)
    l: FloatArray  # (12,)  # noqa: E741
    yaw: float  # base yaw psi, rad
    nodes: FloatArray  # (9, 3)
    normals: FloatArray  # (9, 3)
    d: FloatArray  # (8,)
    a: FloatArray  # (8,)
    F: float
    Fp: float
    Fo: float
    ko: float
    kp: float
    loop_residual_m: float
    converged: bool
    status: str
    time_s: float
    iterations: int = 0
    active_limits: tuple[str, ...] = field(default_factory=tuple)
    # warm re-solve state (added by the solver; defaults keep older constructors valid)
    mode: str = ""  # piece of the optimum: smooth, pos0 (d=0), ori0 (a=0), both0
    lam_g: FloatArray | None = field(default=None, repr=False, compare=False)  # multipliers
    # physical checks (docs/kinematics.md, "Rendered"); NaN = not checked (e.g. read from a
    # table: `kinematics.ik.check` fills them in)
    domain_margin: float = float("nan")  # least 1 - rho^2 s over the nodes (inf: no domain)
    min_clearance_mm: float = float("nan")  # least gap between bodies (< 0: interpenetrate)
    clearance_between: str = ""  # the closest bodies, e.g. "nodes 2-3"

    @property
    def in_domain(self) -> bool:
        """Every node's surface point inside the real surface with the margin (False: unchecked)."""
        return bool(self.domain_margin >= DOMAIN_MARGIN * (1.0 - 1e-6))

    @property
    def clear(self) -> bool:
        """No two bodies closer than the clearance (False: unchecked)."""
        return bool(self.min_clearance_mm >= CLEARANCE * 1e3 * (1.0 - 1e-6))

    @property
    def binding(self) -> tuple[str, ...]:
        """The kinds of limit the pose sits on: "joint limit", "domain", "collision"."""
        out = []
        if self.active_limits:
            out.append("joint limit")
        if self.domain_margin <= DOMAIN_MARGIN * (1.0 + 1e-4):
            out.append("domain")
        if self.min_clearance_mm < CLEARANCE * 1e3 * (1.0 - 1e-6):
            out.append("collision")
        return tuple(out)

    @property
    def dm_mm(self) -> float:
        """Largest absolute position error, mm."""
        return float(np.max(np.abs(self.d)) * 1e3)

    @property
    def am_deg(self) -> float:
        """Largest orientation error, degrees."""
        return float(np.degrees(np.max(np.abs(self.a))))

    @property
    def actuated(self) -> FloatArray:
        """The 24 actuated angles in axis order: link k alpha -> axis 2k, beta -> 2k+1."""
        out = np.empty(24)
        out[0::2] = self.alpha
        out[1::2] = self.beta
        return out
