"""The paper's Tables 3 and 4 (figures as printed) and the functions that rerun them.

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

from .ik import resolve, solve
from .solution import IKSolution
from .surfaces import Cylinder, Paraboloid, Sphere, Surface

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


def rendered(sol: IKSolution) -> bool:
    """The paper's criterion: every position error < 1 mm and orientation error < 10 deg."""
    return sol.converged and sol.dm_mm < RENDER_D_MM and sol.am_deg < RENDER_A_DEG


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


def _make(kind: str) -> Callable[[float], Surface]:
    return (lambda r: Sphere(r)) if kind == "sphere" else (lambda r: Cylinder(r))


def max_curvature(
    kind: str, side: str, ko: float = TABLE4_KO, step: float | None = None, bisect: int = 6
) -> CurvatureResult:
    """Sweep |rho| up by continuation (warm re-solves) until not rendered, then bisect."""
    t0 = time.perf_counter()
    make = _make(kind)
    sign = 1.0 if side == "bowl" else -1.0
    step = step if step is not None else (2.0 if kind == "cylinder" else 0.25)
    rho = step
    sol = solve(make(sign * rho), ko)
    solves = 1
    good: tuple[float, IKSolution] | None = (rho, sol) if rendered(sol) else None
    bad = None if good else rho
    while good is not None and bad is None and rho < 400 * step:
        rho += step
        nxt = resolve(good[1], make(sign * rho))
        solves += 1
        if not rendered(nxt):
            nxt = solve(make(sign * rho), ko)
            solves += 1
        if rendered(nxt):
            good = (rho, nxt)
        else:
            bad = rho
    if good is None:
        return CurvatureResult(kind, side, 0.0, sol, solves, time.perf_counter() - t0)
    lo, hi = good[0], bad if bad is not None else good[0]
    best = good[1]
    for _ in range(bisect if bad is not None else 0):
        mid = 0.5 * (lo + hi)
        s = resolve(best, make(sign * mid))
        solves += 1
        if not rendered(s):
            s = solve(make(sign * mid), ko)
            solves += 1
        if rendered(s):
            lo, best = mid, s
        else:
            hi = mid
    return CurvatureResult(kind, side, float(lo), best, solves, time.perf_counter() - t0)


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
