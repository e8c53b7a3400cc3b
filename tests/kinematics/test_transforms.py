"""Kinematic identities: the flat pose closes, numpy and casadi agree, derivatives match."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY as G
from fo_firmware_host.kinematics.geometry import flat_pose
from fo_firmware_host.kinematics.mesh import FO9, Mesh, design1, design2
from fo_firmware_host.kinematics.symbolic import kinematics_functions
from fo_firmware_host.kinematics.transforms import (
    link_transforms,
    loop_residual_m,
    loop_residuals_24,
    loop_residuals_48,
    node_frames,
    rot,
    surface_points,
    trans,
)


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return flat_pose(n) + rng.normal(size=(4, n)) * np.array([[0.2], [0.2], [0.2], [0.003]])


@pytest.mark.parametrize("mesh", [design1(1), design1(2), design1(3)], ids=lambda m: m.name)
def test_flat_pose_closes(mesh: Mesh) -> None:
    q = flat_pose(mesh.n_links)
    assert loop_residual_m(q, mesh) < 1e-15
    ps = surface_points(node_frames(q, mesh))
    np.testing.assert_allclose(ps[:, 2], G.h / 2, atol=1e-15)
    np.testing.assert_allclose(ps[:, :2], mesh.grid * G.spacing, atol=1e-15)


def test_random_pose_does_not_close() -> None:
    q = _random_q(np.random.default_rng(3), 12)
    assert loop_residual_m(q, FO9) > 1e-3


def test_link_transform_is_the_design_product() -> None:
    rng = np.random.default_rng(0)
    q = _random_q(rng, 12)
    T = link_transforms(q, FO9.psi)
    for k in range(12):
        a, b, t, length = q[:, k]
        psi = FO9.psi[k]
        ref = (
            rot(2, psi)
            @ trans(G.e, 0, G.zb)
            @ rot(1, a)
            @ rot(0, t)
            @ trans(length, 0, 0)
            @ rot(1, b)
            @ trans(G.e, 0, -G.zb)
            @ rot(2, -psi)
        )
        np.testing.assert_allclose(T[k], ref, atol=1e-15)
    # Ry(alpha) with alpha > 0 turns the link downwards (right-handed about y)
    q0 = flat_pose(12)
    q0[0, 0] = 0.3
    assert link_transforms(q0, FO9.psi)[0][2, 3] < 0


@pytest.mark.parametrize("mesh", [FO9, design2(2)], ids=lambda m: m.name)
def test_casadi_matches_numpy(mesh: Mesh) -> None:
    fns = kinematics_functions(mesh)
    q = _random_q(np.random.default_rng(1), mesh.n_links)
    flat = q.reshape(-1)
    np.testing.assert_allclose(
        np.array(fns["res24"](flat)).ravel(), loop_residuals_24(q, mesh), atol=1e-14
    )
    np.testing.assert_allclose(
        np.array(fns["res48"](flat)).ravel(), loop_residuals_48(q, mesh), atol=1e-14
    )
    frames = np.array(fns["frames"](flat)).reshape(mesh.n_nodes, 4, 4)
    np.testing.assert_allclose(frames, node_frames(q, mesh), atol=1e-14)


def test_jacobian_matches_finite_differences() -> None:
    fns = kinematics_functions(FO9)
    q = _random_q(np.random.default_rng(2), 12).reshape(-1)
    J = np.array(fns["jac24"](q))
    h = 1e-6
    fd = np.empty_like(J)
    for i in range(q.size):
        dq = np.zeros_like(q)
        dq[i] = h
        fd[:, i] = (
            loop_residuals_24((q + dq).reshape(4, 12), FO9)
            - loop_residuals_24((q - dq).reshape(4, 12), FO9)
        ) / (2 * h)
    np.testing.assert_allclose(J, fd, atol=1e-8)


def test_flat_pose_is_singular() -> None:
    fns = kinematics_functions(FO9)
    J_flat = np.array(fns["jac24"](flat_pose(12).reshape(-1)))
    assert np.linalg.matrix_rank(J_flat, tol=1e-9) == 20
    J = np.array(fns["jac24"](_random_q(np.random.default_rng(4), 12).reshape(-1)))
    assert np.linalg.matrix_rank(J, tol=1e-9) == 24


@pytest.mark.parametrize("mesh", [design1(2), design1(3), design2(2)], ids=lambda m: m.name)
def test_symbolic_frames_on_larger_meshes(mesh: Mesh) -> None:
    fns = kinematics_functions(mesh)
    q = _random_q(np.random.default_rng(5), mesh.n_links)
    frames = np.array(fns["frames"](q.reshape(-1))).reshape(mesh.n_nodes, 4, 4)
    np.testing.assert_allclose(frames, node_frames(q, mesh), atol=1e-13)
