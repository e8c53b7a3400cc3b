"""The virtual object: an admittance turning the estimated press force into an indentation.

How it works
------------
The object yields along the pressed node's inward normal by ``delta`` (m) with

    c delta' + k delta = f        (first order: no virtual mass)

``k`` the wanted stiffness, ``c`` the wanted damping raised to ``min_damping`` (the
coupled loop "admittance -> position loop -> stiff finger -> force estimate" is only
stable while ``c / (k + k_env)`` stays well above the position loop's lag; the floor is
that margin, docs/compliance.md). Exact exponential update per step, so any ``dt`` is
stable. ``delta`` stays within ``[0, max_indent_m]``: the object only yields inwards.
The force goes into the spring unclipped (a negative estimate is noise: clipped at 0
each cycle, the object yielded to the noise's positive half, ~15 % too deep at a
0.4 N press with 0.3-0.5 N of cycle noise); only ``delta`` is clamped.

Energy guard (passivity observer): the port energy ``E = sum f delta' dt`` must cover the
stored ``k delta^2 / 2``; when the object has given out more than it took
(``stored - E > tol_j``), the update is replaced by a pure relaxation towards rest
(no force input) until it has not. ``relax()`` returns to the rigid shape at the
object's own rate (estimation fault, contact lost). Pure: ``step(f, dt)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ObjectSpec:
    """Stiffness and damping of the rendered object and the guard's limits."""

    stiffness_n_per_m: float
    damping_n_s_per_m: float = 0.0
    min_damping_n_s_per_m: float = 150.0
    max_indent_m: float = 0.008
    tol_j: float = 2e-4

    @property
    def damping(self) -> float:
        """The damping applied: the wanted one, at least the stability floor (N s/m)."""
        return max(self.damping_n_s_per_m, self.min_damping_n_s_per_m)


class Admittance:
    """``delta`` (m) of the object under the press force, step by step."""

    def __init__(self, spec: ObjectSpec) -> None:
        if not (spec.stiffness_n_per_m > 0 and math.isfinite(spec.stiffness_n_per_m)):
            raise ValueError(f"stiffness must be > 0 N/m, got {spec.stiffness_n_per_m}")
        self.spec = spec
        self.delta = 0.0
        self.energy_in_j = 0.0
        self.guard_trips = 0

    @property
    def stored_j(self) -> float:
        """Energy held in the object's spring (J)."""
        return 0.5 * self.spec.stiffness_n_per_m * self.delta**2

    def _advance(self, force: float, dt: float) -> float:
        k, c = self.spec.stiffness_n_per_m, self.spec.damping
        target = force / k  # unclipped: the clamp of delta keeps it inward (below)
        new = target + (self.delta - target) * math.exp(-k * dt / c)
        return min(max(new, 0.0), self.spec.max_indent_m)

    def step(self, force_n: float, dt: float) -> float:
        """One cycle with the estimated press force ``force_n`` (N, into the surface)."""
        new = self._advance(force_n, dt)
        work = force_n * (new - self.delta)
        stored_new = 0.5 * self.spec.stiffness_n_per_m * new**2
        if stored_new - (self.energy_in_j + work) > self.spec.tol_j:
            self.guard_trips += 1
            return self.relax(dt)
        self.energy_in_j += work
        self.delta = new
        return new

    def relax(self, dt: float) -> float:
        """Back towards rest with no force (estimation fault, no contact)."""
        new = self._advance(0.0, dt)
        self.energy_in_j = min(self.energy_in_j, 0.5 * self.spec.stiffness_n_per_m * new**2)
        self.delta = new
        return new


__all__ = ["Admittance", "ObjectSpec"]
