"""Inverse kinematics: solutions satisfy the constraints and limits, reach the paper's quality."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fo_firmware_host.kinematics import ik
from fo_firmware_host.kinematics.fk import forward
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY as G
from fo_firmware_host.kinematics.geometry import limit_violation
from fo_firmware_host.kinematics.ik import IKError, check, evaluate, resolve, solve
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.paper import PAPER_TABLE3, rendered, why_not
from fo_firmware_host.kinematics.solution import IKSolution
from fo_firmware_host.kinematics.surfaces import (
    DOMAIN_MARGIN,
    Cylinder,
    Paraboloid,
    Sphere,
    Surface,
)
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


@pytest.mark.parametrize(
    "surface",
    [Paraboloid(5.3, -1.7), Sphere(-2.6), Cylinder(31.0)],
    ids=["paraboloid", "sphere-dome", "cylinder-bowl"],
)
def test_hidden_shape_matches_a_thorough_multistart(surface: Surface) -> None:
    # shapes the solver was not tuned on: the 3-start pipeline reaches the F of 24 yaw starts
    ko = 0.05
    sol = _solve(surface, ko)
    _check_feasible(sol)
    reference = solve(surface, ko, yaw_starts_deg=tuple(float(y) for y in range(0, 360, 15)))
    assert sol.F <= reference.F * (1 + 1e-6) + 1e-12


def test_solution_stays_inside_the_domain() -> None:
    # 69.8 1/m: before the domain rows two corner nodes sat on the cylinder's vertical tangent
    surface = Cylinder(69.8)
    sol = _solve(surface, 0.05)
    _check_feasible(sol)
    assert sol.in_domain and sol.domain_margin >= DOMAIN_MARGIN * (1 - 1e-6)
    assert "domain" in sol.binding  # the margin holds it: the errors grow instead
    assert not rendered(sol) and "domain: margin" in why_not(sol)


def test_verdict_refuses_a_node_on_the_domain_edge() -> None:
    sol = _solve(Cylinder(10.0), 0.05)
    assert rendered(sol)
    # the same pose against the cylinder whose edge passes through the outermost surface point
    c, s = np.cos(sol.yaw), np.sin(sol.yaw)
    x_out = np.max(np.abs(c * sol.nodes[:, 0] - s * sol.nodes[:, 1]))
    edge = check(sol, Cylinder(1.0 / x_out))
    assert edge.domain_margin == pytest.approx(0.0, abs=1e-9)
    assert not edge.in_domain and not rendered(edge)


def test_verdict_refuses_two_colliding_nodes() -> None:
    # closed poses inside the joint limits rarely collide with the paper's 18 mm nodes; with
    # 40 mm wide nodes the flat pose's neighbours (35.5 mm apart) interpenetrate by 4.5 mm
    flat = Paraboloid(0.0, 0.0)
    sol = _solve(flat, 0.05)
    assert rendered(sol) and sol.min_clearance_mm == pytest.approx(17.5, abs=1e-6)
    wide = check(sol, flat, geom=replace(G, w=0.040))
    assert wide.min_clearance_mm == pytest.approx(-4.5, abs=1e-6)
    assert not wide.clear and "collision" in wide.binding
    assert not rendered(wide) and why_not(wide).startswith("collision: nodes 1-")


@pytest.mark.parametrize(
    ("first", "changed"),
    [(Sphere(2.0), Sphere(2.02)), (Cylinder(-10.0), Cylinder(-10.1))],
    ids=["sphere-rods-on-limit", "cylinder-exact-both0"],
)
def test_warm_resolve_stays_on_newton(first: Surface, changed: Surface) -> None:
    # rods on their limit (a singular KKT matrix) and the exact piece (no objective) are
    # re-solved by Newton, not by the 50x slower IPOPT fallback
    warm = resolve(_solve(first, 0.05), changed)
    _SURF[id(warm)] = changed
    _check_feasible(warm)
    assert warm.status == "warm Newton"
    assert warm.F <= solve(changed, 0.05).F * (1 + 1e-6) + 1e-9


def test_warm_resolve_through_an_active_set_change() -> None:
    # a 1 % step that moves joints onto or off their limits: Newton's active-set rounds (each
    # from the last round's point) reach the optimum IPOPT finds from the same start
    first = _solve(Paraboloid(4.0, 4.0), 0.01)
    changed = Paraboloid(4.04, 4.0)
    warm = resolve(first, changed)
    _SURF[id(warm)] = changed
    _check_feasible(warm)
    assert warm.active_limits != first.active_limits
    assert warm.status == "warm Newton"
    prob, mode, x0, p, _ = ik._warm_start(first, changed, FO9, G)
    ref = ik._candidate(prob, ik._ipopt(prob, mode, x0, p), mode, changed, 0.01, 1.0)
    assert ref.feasible() and pytest.approx(ref.ev.F, rel=1e-6) == warm.F
