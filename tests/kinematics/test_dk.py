"""The differential-kinematics step: closed, inside the limits, close to a full re-solve."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics.geometry import limit_violation
from fo_firmware_host.kinematics.ik import dk_step, resolve, solve
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.surfaces import Cylinder, Paraboloid, Sphere, Surface
from fo_firmware_host.kinematics.transforms import loop_residual_m


def _q(sol: object) -> np.ndarray:
    return np.stack([sol.alpha, sol.beta, sol.tau, sol.l])  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("surfaces", "ko"),
    [
        ([Paraboloid(4.0 * (1 + 0.01 * k), 2.0) for k in range(8)], 0.1),
        ([Sphere(2.0 * (1 + 0.01 * k)) for k in range(8)], 0.05),
        ([Cylinder(-10.0 * (1 + 0.01 * k)) for k in range(8)], 0.05),
    ],
    ids=["paraboloid", "sphere", "cylinder"],
)
def test_dk_steps_track_the_full_resolve(surfaces: list[Surface], ko: float) -> None:
    state = exact = solve(surfaces[0], ko)
    for surface in surfaces[1:]:
        state = dk_step(state, surface)
        exact = resolve(exact, surface, check_bodies=False)
        q = _q(state)
        assert state.converged and state.status == "dk step"
        assert loop_residual_m(q, FO9) <= 1e-9 and limit_violation(q) == 0.0
        assert state.F <= exact.F * 1.05 + 1e-5
        if state.mode != "both0":  # (both0: d = a = 0 on a manifold of exact poses)
            # 1 % steps: the first-order update stays within 0.1 mm of the exact optimum
            assert np.max(np.linalg.norm(state.nodes - exact.nodes, axis=1)) < 1e-4


def test_dk_step_is_pure() -> None:
    first = solve(Paraboloid(4.0, -2.0), 0.01)
    before = _q(first).copy()
    a = dk_step(first, Paraboloid(4.04, -2.0))
    b = dk_step(first, Paraboloid(4.04, -2.0))
    np.testing.assert_array_equal(_q(first), before)  # the state is not modified
    np.testing.assert_array_equal(_q(a), _q(b))
    assert a.d.shape == (8,) and a.a.shape == (8,)  # predicted errors of the new pose
