"""Inverse kinematics: solutions satisfy the constraints and limits, reach the paper's quality."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics.fk import forward
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY as G
from fo_firmware_host.kinematics.geometry import limit_violation
from fo_firmware_host.kinematics.ik import IKError, evaluate, resolve, solve
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.paper import PAPER_TABLE3
from fo_firmware_host.kinematics.solution import IKSolution
from fo_firmware_host.kinematics.surfaces import Cylinder, Paraboloid, Surface
from fo_firmware_host.kinematics.transforms import loop_residual_m


def _joints(sol: IKSolution) -> np.ndarray:
    return np.stack([sol.alpha, sol.beta, sol.tau, sol.l])


def _check_feasible(sol: IKSolution) -> None:
    q = _joints(sol)
    assert sol.converged
    assert loop_residual_m(q, FO9) <= 1e-9  # independent numpy check of the 48 equations
    assert limit_violation(q, G) == 0.0
    ev = evaluate(q, sol.yaw, _SURF[id(sol)], sol.ko, sol.kp, FO9, G)
    assert pytest.approx(sol.F, rel=1e-9, abs=1e-15) == ev.F


_SURF: dict[int, Surface] = {}


def _solve(surface: Surface, ko: float) -> IKSolution:
    sol = solve(surface, ko)
    _SURF[id(sol)] = surface
    return sol


@pytest.mark.parametrize(("ko", "A", "B"), [(0.1, 4.0, -2.0), (0.01, 8.0, 2.0)])
def test_paper_case_no_worse_than_paper(ko: float, A: float, B: float) -> None:
    sol = _solve(Paraboloid(A, B), ko)
    _check_feasible(sol)
    assert PAPER_TABLE3[(ko, A, B)]["F"] >= sol.F
    # the reported nodes are where forward kinematics puts them
    fk = forward(sol.actuated, warm=_joints(sol))
    np.testing.assert_allclose(fk.nodes, sol.nodes, atol=1e-9)


def test_ko_zero_returns_exact_positions() -> None:
    sol = _solve(Paraboloid(4.0, 2.0), 0.0)
    _check_feasible(sol)
    assert sol.Fp <= 1e-9
    assert sol.mode == "pos0"


def test_cylinder_within_limits_is_rendered_exactly() -> None:
    surface = Cylinder(10.0)
    sol = _solve(surface, 0.05)
    _check_feasible(sol)
    assert sol.dm_mm < 1e-6 and sol.am_deg < 1e-6
    # forward kinematics of the actuated angles alone lands every node on the cylinder
    fk = forward(sol.actuated, warm=_joints(sol))
    c, s = np.cos(sol.yaw), np.sin(sol.yaw)
    pw = fk.nodes @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    np.testing.assert_allclose(surface.height(pw[:, 0], pw[:, 1]), pw[:, 2], atol=1e-9)


def test_warm_resolve_reaches_cold_solution() -> None:
    first = _solve(Paraboloid(4.0, 2.0), 0.1)
    changed = Paraboloid(4.04, 2.0)
    warm = resolve(first, changed)
    _SURF[id(warm)] = changed
    _check_feasible(warm)
    cold = solve(changed, 0.1)
    assert pytest.approx(cold.F, rel=1e-6) == warm.F


def test_bad_weights_refused() -> None:
    with pytest.raises(IKError):
        solve(Paraboloid(4.0, 2.0), 0.0, 0.0)
