"""Geometry constants of the FO's basic element (docs/kinematics.md), in one place.

Every length is in metres, every angle in radians. The joint vector ``q`` used
throughout the kinematics has shape ``(4, n_links)``: rows alpha, beta
(actuated axial bearings), tau (rod roll) and l (rod length), columns in link
order.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Row of each joint kind in ``q``.
ALPHA, BETA, TAU, LENGTH = 0, 1, 2, 3
JOINT_NAMES: tuple[str, str, str, str] = ("alpha", "beta", "tau", "l")


@dataclass(frozen=True)
class Geometry:
    """The basic element: bearing offset, bearing height, node size and joint limits."""

    e: float = 3e-3  # bearing offset from the node centre along the link, m
    zb: float = 0.0  # bearing height above the node centre, m
    h: float = 22e-3  # node height, m (surface point ps = pc + h/2 along z)
    w: float = 18e-3  # node width, m (drawing only)
    alpha_max: float = 0.436  # |alpha| limit, rad
    beta_max: float = 0.436  # |beta| limit, rad
    tau_max: float = 0.524  # |tau| limit, rad
    l_min: float = 22e-3  # rod length limits, m
    l_max: float = 37e-3

    @property
    def l_mid(self) -> float:
        """Mid-range rod length, m."""
        return 0.5 * (self.l_min + self.l_max)

    @property
    def spacing(self) -> float:
        """Nominal node distance of the flat mesh (mid-range rod plus two offsets), m."""
        return self.l_mid + 2.0 * self.e

    def bounds(self, n_links: int) -> tuple[FloatArray, FloatArray]:
        """Lower and upper joint limits, each of shape ``(4, n_links)``."""
        hi = np.array([self.alpha_max, self.beta_max, self.tau_max, self.l_max])
        lo = np.array([-self.alpha_max, -self.beta_max, -self.tau_max, self.l_min])
        return (np.repeat(lo[:, None], n_links, axis=1), np.repeat(hi[:, None], n_links, axis=1))

    def as_dict(self) -> dict[str, float]:
        """The constants as a plain dict (for table headers and JSON)."""
        return {k: float(v) for k, v in asdict(self).items()}


DEFAULT_GEOMETRY = Geometry()


def flat_pose(n_links: int, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """The flat pose: all angles zero, every rod at mid length (closes every grid loop)."""
    q = np.zeros((4, n_links))
    q[LENGTH] = geom.l_mid
    return q


@lru_cache(maxsize=16)
def limits(geom: Geometry, n_links: int) -> tuple[FloatArray, FloatArray]:
    """``geom.bounds(n_links)``, computed once and read-only (for the hot paths)."""
    lo, hi = geom.bounds(n_links)
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def limit_violation(q: FloatArray, geom: Geometry = DEFAULT_GEOMETRY) -> float:
    """Largest violation of a joint limit (0 inside), in the joint's own unit."""
    lo, hi = limits(geom, q.shape[1])
    return float(max((lo - q).max(), (q - hi).max(), 0.0))


def active_limits(
    q: FloatArray, geom: Geometry = DEFAULT_GEOMETRY, tol: float = 1e-7
) -> tuple[str, ...]:
    """Names such as ``alpha[3]=max`` of the limits a pose sits on (within ``tol``)."""
    lo, hi = limits(geom, q.shape[1])
    at_lo, at_hi = (q - lo) <= tol * _JUDGED_IN, (hi - q) <= tol * _JUDGED_IN
    if not (at_lo.any() or at_hi.any()):
        return ()
    names_lo, names_hi = _limit_names(q.shape[1])
    return tuple(sorted(names_lo[at_lo].tolist() + names_hi[at_hi].tolist()))


_JUDGED_IN = np.array([1.0, 1.0, 1.0, 1e-3])[:, None]  # active limits: lengths judged in mm


@lru_cache(maxsize=8)
def _limit_names(n_links: int) -> tuple[NDArray[np.object_], NDArray[np.object_]]:
    """The names ``alpha[3]=min`` / ``...=max`` of every limit, shape ``(4, n_links)`` each."""
    def names(end: str) -> NDArray[np.object_]:
        return np.array([[f"{name}[{col}]={end}" for col in range(n_links)]
                         for name in JOINT_NAMES], dtype=object)

    return names("min"), names("max")
