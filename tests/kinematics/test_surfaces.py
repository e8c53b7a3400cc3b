"""Surfaces: gradients, exact spheres and cylinders, numpy and casadi agree."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from fo_firmware_host.kinematics.surfaces import (
    Cylinder,
    FunctionSurface,
    Paraboloid,
    Sphere,
    Surface,
)

SURFACES: list[Surface] = [
    Paraboloid(4.0, -2.0),
    Sphere(5.0),
    Sphere(-8.0),
    Cylinder(20.0),
    FunctionSurface(
        lambda x, y: 0.011 + 0.002 * np.sin(40 * x) * y,
        lambda x, y: (0.08 * np.cos(40 * x) * y, 0.002 * np.sin(40 * x)),
    ),
]
XY = np.array([[0.01, 0.02], [-0.03, 0.015], [0.02, -0.04]])


@pytest.mark.parametrize("surface", SURFACES, ids=lambda s: s.describe())
def test_gradient_matches_finite_differences(surface: Surface) -> None:
    x, y, h = XY[:, 0], XY[:, 1], 1e-7
    fx, fy = surface.gradient(x, y)
    np.testing.assert_allclose(
        fx, (surface.height(x + h, y) - surface.height(x - h, y)) / (2 * h), atol=1e-7
    )
    np.testing.assert_allclose(
        fy, (surface.height(x, y + h) - surface.height(x, y - h)) / (2 * h), atol=1e-7
    )
    n = surface.normal(x, y)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0)


@pytest.mark.parametrize("surface", SURFACES, ids=lambda s: s.describe())
def test_symbolic_matches_numpy(surface: Surface) -> None:
    X, Y = ca.SX.sym("x"), ca.SX.sym("y")
    P = ca.SX.sym("p", len(surface.params()))
    fn = ca.Function("f", [X, Y, P], list(surface.symbolic(X, Y, P)))
    for x, y in XY:
        z, fx, fy = (float(v) for v in fn(x, y, surface.params()))
        gx, gy = surface.gradient(np.array(x), np.array(y))
        assert z == pytest.approx(float(surface.height(np.array(x), np.array(y))), abs=1e-15)
        assert (fx, fy) == pytest.approx((float(gx), float(gy)), abs=1e-12)


@pytest.mark.parametrize("rho", [5.0, -8.0, 30.0])
def test_sphere_and_cylinder_are_exact(rho: float) -> None:
    z0 = 0.011
    centre = z0 + 1.0 / rho  # centre of curvature on the z axis
    x, y = XY[:, 0] * 0.5, XY[:, 1] * 0.5
    z = Sphere(rho).height(x, y)
    np.testing.assert_allclose(np.sqrt(x**2 + y**2 + (z - centre) ** 2), abs(1.0 / rho), rtol=1e-12)
    zc = Cylinder(rho).height(x, y)
    np.testing.assert_allclose(np.sqrt(x**2 + (zc - centre) ** 2), abs(1.0 / rho), rtol=1e-12)
    assert np.isnan(Sphere(rho).height(np.array(2.0 / abs(rho)), np.array(0.0)))
