"""Forward kinematics: closed poses survive round trips; impossible angles fail clearly."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics.fk import FKError, actuated_of, close, forward
from fo_firmware_host.kinematics.geometry import flat_pose, limit_violation
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.transforms import loop_residual_m, node_frames, surface_points


def _closed_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q0 = flat_pose(12) + rng.normal(size=(4, 12)) * np.array([[0.15], [0.15], [0.1], [0.002]])
    q = close(q0)
    assert loop_residual_m(q, FO9) < 1e-11
    return q


@pytest.mark.parametrize("seed", range(6))
def test_round_trip(seed: int) -> None:
    q = _closed_pose(seed)
    if limit_violation(q) > 0:
        pytest.skip("random pose outside the limits")
    # warm start near the true passive joints, as in the daemon's cycle
    warm = q.copy()
    warm[2:] += np.random.default_rng(seed).normal(size=(2, 12)) * np.array([[0.01], [3e-4]])
    res = forward(actuated_of(q), warm=warm)
    np.testing.assert_allclose(res.q, q, atol=1e-9)
    assert res.loop_residual_m < 1e-12
    np.testing.assert_allclose(res.nodes, surface_points(node_frames(q, FO9)), atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(res.normals, axis=1), 1.0)
    # and the actuated angles come back in axis order
    np.testing.assert_array_equal(res.actuated, actuated_of(q))


def test_cold_start_finds_a_closed_pose_with_these_angles() -> None:
    # without a warm start FK may land on another assembly mode: it must still be closed,
    # inside the limits, and keep exactly the actuated angles it was given
    q = _closed_pose(1)
    res = forward(actuated_of(q))
    assert res.loop_residual_m < 1e-9
    assert limit_violation(res.q) <= 1e-9
    np.testing.assert_array_equal(res.actuated, actuated_of(q))


def test_flat_pose() -> None:
    res = forward(np.zeros(24))
    assert res.loop_residual_m < 1e-12
    np.testing.assert_allclose(res.normals[:, 2], 1.0)


def test_warm_start_tracks_small_motion() -> None:
    q = _closed_pose(1)
    prev = forward(actuated_of(q), warm=q)
    # move along the closure manifold: a nearby closed pose, then FK from the previous result
    q2 = close(q + 1e-3 * np.random.default_rng(9).normal(size=q.shape))
    res = forward(actuated_of(q2), warm=prev)
    np.testing.assert_allclose(res.q, q2, atol=1e-9)


def test_warm_start_holds_a_singular_pose_with_rods_on_their_limit() -> None:
    # ko = 0.01, A = 4, B = 2: 8 rods at l_min and a singular closure (a free in-plane
    # stretch). A minimum-norm Newton step drifts just past l_min; the step must keep the
    # rods on the limit along the free direction, not have the pose refused for a cold start
    # that lands 7.5 mm away. (Along that direction the angles do not fix the pose: 1 um.)
    from fo_firmware_host.kinematics.ik import resolve, solve
    from fo_firmware_host.kinematics.surfaces import Paraboloid

    first = solve(Paraboloid(4.0, 2.0), 0.01)
    assert sum(name.startswith("l[") for name in first.active_limits) == 8
    moved = resolve(first, Paraboloid(4.004, 2.0), check_bodies=False)
    warm = np.stack([first.alpha, first.beta, first.tau, first.l])
    res = forward(moved.actuated, warm=warm)
    assert res.iterations <= 3 and limit_violation(res.q) <= 1e-9
    np.testing.assert_allclose(res.nodes, moved.nodes, atol=1e-6)


def test_impossible_angles_fail_clearly() -> None:
    with pytest.raises(FKError, match=r"limit|closed"):
        forward(np.full(24, 0.6))  # beyond the bearing limits
    with pytest.raises(FKError, match=r"24 actuated"):
        forward(np.zeros(5))
