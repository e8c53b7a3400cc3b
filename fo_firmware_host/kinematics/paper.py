"""The paper's Tables 3 and 4 (figures as printed) and the functions that rerun them.

"Rendered" (Table 4): the paper's error limits (every |d| < 1 mm, a < 10 deg)
*and* physically there: every surface point inside the real surface's domain
with the margin, and no two bodies closer than the clearance
(docs/kinematics.md, "Rendered"). Each Table 4 entry names the limit that
stops it: what fails at the first curvature past rho_max.

Table 4 naming: the paper calls one column "concave" and the other "convex"
and argues (section 4.1) that "concave" renders better because the node
centres then lie on a parallel curve of *smaller* curvature. The node centres
sit h/2 below the surface, which gives the smaller curvature when the centre
of curvature is above the surface: so the paper's concave is our **bowl**
(rho > 0) and its convex our **dome** (rho < 0). We report both names.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .bodies import CLEARANCE
from .ik import resolve, solve
from .solution import IKSolution
from .surfaces import DOMAIN_MARGIN, Cylinder, Paraboloid, Sphere, Surface

TABLE3_CASES: tuple[tuple[float, float], ...] = ((4.0, 2.0), (4.0, -2.0), (4.0, 4.0), (8.0, 2.0))
TABLE3_KO: tuple[float, ...] = (0.0, 0.01, 0.1)

#: Table 3 as printed: (ko, A, B) -> F, Fp, Fo, dm [mm], am [deg], t [s]
PAPER_TABLE3: dict[tuple[float, float, float], dict[str, float]] = {
    (0.0, 4.0, 2.0): {
        "F": 1.1e-9,
        "Fp": 1.1e-9,
        "Fo": 0.4231,
        "dm_mm": 5.9e-7,
        "am_deg": 10.1,
        "t_s": 39,
    },
    (0.0, 4.0, -2.0): {
        "F": 2.5e-9,
        "Fp": 2.5e-9,
        "Fo": 0.4131,
        "dm_mm": 1.7e-6,
        "am_deg": 10.5,
        "t_s": 56,
    },
    (0.0, 4.0, 4.0): {
        "F": 1.6e-9,
        "Fp": 1.6e-9,
        "Fo": 0.6266,
        "dm_mm": 9.4e-7,
        "am_deg": 15.4,
        "t_s": 52,
    },
    (0.0, 8.0, 2.0): {
        "F": 2.5e-9,
        "Fp": 2.5e-9,
        "Fo": 0.4271,
        "dm_mm": 1.3e-6,
        "am_deg": 12.3,
        "t_s": 156,
    },
    (0.01, 4.0, 2.0): {
        "F": 0.0024,
        "Fp": 1.2e-9,
        "Fo": 0.3730,
        "dm_mm": 6.2e-10,
        "am_deg": 11.2,
        "t_s": 63,
    },
    (0.01, 4.0, -2.0): {
        "F": 0.0025,
        "Fp": 1.7e-9,
        "Fo": 0.3994,
        "dm_mm": 1.1e-9,
        "am_deg": 12.0,
        "t_s": 104,
    },
    (0.01, 4.0, 4.0): {
        "F": 0.0037,
        "Fp": 2.5e-9,
        "Fo": 0.5771,
        "dm_mm": 1.4e-9,
        "am_deg": 14.0,
        "t_s": 32,
    },
    (0.01, 8.0, 2.0): {
        "F": 0.0024,
        "Fp": 1.5e-9,
        "Fo": 0.3803,
        "dm_mm": 9.7e-10,
        "am_deg": 12.2,
        "t_s": 162,
    },
    (0.1, 4.0, 2.0): {
        "F": 0.0159,
        "Fp": 0.0062,
        "Fo": 0.1528,
        "dm_mm": 3.0,
        "am_deg": 5.3,
        "t_s": 62,
    },
    (0.1, 4.0, -2.0): {
        "F": 0.0064,
        "Fp": 0.0064,
        "Fo": 3.4e-7,
        "dm_mm": 3.3,
        "am_deg": 1.2e-5,
        "t_s": 49,
    },
    (0.1, 4.0, 4.0): {
        "F": 0.0228,
        "Fp": 0.0086,
        "Fo": 0.2227,
        "dm_mm": 3.7,
        "am_deg": 7.2,
        "t_s": 91,
    },
    (0.1, 8.0, 2.0): {
        "F": 0.0218,
        "Fp": 1.2e-9,
        "Fo": 0.3419,
        "dm_mm": 6.1e-7,
        "am_deg": 11.0,
        "t_s": 161,
    },
}

#: Table 4 as printed (1/m), keyed (kind, our name); the paper's name in PAPER_NAME.
PAPER_TABLE4: dict[tuple[str, str], float] = {
    ("sphere", "bowl"): 3.33,
    ("sphere", "dome"): 3.20,
    ("cylinder", "bowl"): 25.00,
    ("cylinder", "dome"): 16.67,
}
PAPER_NAME = {"bowl": "concave", "dome": "convex"}

TABLE4_KO = 0.05
RENDER_D_MM = 1.0
RENDER_A_DEG = 10.0


def errors_ok(sol: IKSolution) -> bool:
    """The paper's criterion: every position error < 1 mm and orientation error < 10 deg."""
    return sol.converged and sol.dm_mm < RENDER_D_MM and sol.am_deg < RENDER_A_DEG


def rendered(sol: IKSolution) -> bool:
    """The paper's error criterion, and the pose physically there (in the domain, clear)."""
    return errors_ok(sol) and sol.in_domain and sol.clear


def why_not(sol: IKSolution) -> str:
    """The limit that keeps ``sol`` from being rendered ("" if it is rendered).

    "collision: ..." (bodies closer than the clearance), else, when the errors are too
    large, the constraints that hold the pose there: "joint limit: ...", "domain: ..."
    (a surface point on the domain margin), or "kinematics" (none active: the loops
    alone); "no closed pose" when the solver found none.
    """
    if not sol.converged:
        return f"no closed pose ({sol.status})"
    if not sol.clear:
        return (f"collision: {sol.clearance_between} at {sol.min_clearance_mm:.2f} mm"
                f" (< {CLEARANCE * 1e3:g} mm)")
    if not sol.in_domain:
        return f"domain: margin {sol.domain_margin:.3g} < {DOMAIN_MARGIN:g}"
    if errors_ok(sol):
        return ""
    err = f"dm {sol.dm_mm:.2f} mm, am {sol.am_deg:.1f} deg"
    kinds = []
    if sol.active_limits:
        kinds.append("joint limit: " + ", ".join(sol.active_limits))
    if "domain" in sol.binding:
        kinds.append(f"domain: margin {sol.domain_margin:.3g}")
    return "; ".join(kinds) + f" ({err})" if kinds else f"kinematics ({err})"


def table3(
    ko_values: tuple[float, ...] = TABLE3_KO, cases: tuple[tuple[float, float], ...] = TABLE3_CASES
) -> list[tuple[float, float, float, IKSolution]]:
    """Cold-solve every Table 3 case: list of (ko, A, B, solution)."""
    return [(ko, A, B, solve(Paraboloid(A, B), ko)) for ko in ko_values for A, B in cases]


@dataclass(frozen=True)
class CurvatureResult:
    """Largest rendered curvature of one shape kind and bending direction."""

    kind: str
    side: str  # bowl or dome
    rho_max: float  # 1/m, magnitude
    solution: IKSolution  # at rho_max
    solves: int
    time_s: float
    binding: str = ""  # why_not() at the first curvature past rho_max
    points: tuple[tuple[float, IKSolution], ...] = ()  # every (signed rho, solution) tried


def _make(kind: str) -> Callable[[float], Surface]:
    return (lambda r: Sphere(r)) if kind == "sphere" else (lambda r: Cylinder(r))


def max_curvature(
    kind: str, side: str, ko: float = TABLE4_KO, step: float | None = None, bisect: int = 6
) -> CurvatureResult:
    """Sweep |rho| up by continuation (warm re-solves) until not rendered, then bisect.

    A warm re-solve that is not rendered is retried cold (all yaw branches, a
    collision-free candidate first).
    """
    t0 = time.perf_counter()
    make = _make(kind)
    sign = 1.0 if side == "bowl" else -1.0
    step = step if step is not None else (2.0 if kind == "cylinder" else 0.25)
    points: list[tuple[float, IKSolution]] = []

    def attempt(rho: float, warm: IKSolution | None) -> IKSolution:
        surface = make(sign * rho)
        sol = resolve(warm, surface) if warm is not None else solve(surface, ko)
        if warm is not None and not rendered(sol):
            sol = solve(surface, ko)
        points.append((sign * rho, sol))
        return sol

    rho = step
    sol = attempt(rho, None)
    good: tuple[float, IKSolution] | None = (rho, sol) if rendered(sol) else None
    bad: tuple[float, IKSolution] | None = None if good else (rho, sol)
    while good is not None and bad is None and rho < 400 * step:
        rho += step
        nxt = attempt(rho, good[1])
        if rendered(nxt):
            good = (rho, nxt)
        else:
            bad = (rho, nxt)
    solves = len(points)
    if good is None:
        assert bad is not None
        return CurvatureResult(kind, side, 0.0, sol, solves, time.perf_counter() - t0,
                               why_not(bad[1]), tuple(points))
    lo, best = good
    hi = bad
    for _ in range(bisect if hi is not None else 0):
        assert hi is not None
        mid = 0.5 * (lo + hi[0])
        s = attempt(mid, best)
        if rendered(s):
            lo, best = mid, s
        else:
            hi = (mid, s)
    binding = why_not(hi[1]) if hi is not None else "none up to the sweep's end"
    return CurvatureResult(kind, side, float(lo), best, len(points), time.perf_counter() - t0,
                           binding, tuple(points))


def table4(ko: float = TABLE4_KO) -> list[CurvatureResult]:
    """Every Table 4 entry: sphere and cylinder, bowl and dome."""
    return [
        max_curvature(kind, side, ko)
        for kind in ("sphere", "cylinder")
        for side in ("bowl", "dome")
    ]


def summary(sol: IKSolution) -> dict[str, float]:
    """The Table 3 figures of a solution."""
    return {
        "F": sol.F,
        "Fp": sol.Fp,
        "Fo": sol.Fo,
        "dm_mm": sol.dm_mm,
        "am_deg": sol.am_deg,
        "yaw_deg": float(np.degrees(sol.yaw)),
        "t_s": sol.time_s,
    }
