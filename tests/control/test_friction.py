"""Friction feed-forward: sign, direction dependence, smoothness."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.friction import friction_feedforward


def _cal() -> AxisCalibration:
    cal = AxisCalibration()
    cal.coulomb_pos_n[:] = 0.5
    cal.coulomb_neg_n[:] = 0.8
    cal.viscous_pos_n_s_per_rad[:] = 0.2
    cal.viscous_neg_n_s_per_rad[:] = 0.1
    return cal


def test_sign_and_zero_at_rest() -> None:
    cal = _cal()
    np.testing.assert_allclose(friction_feedforward(np.zeros(24), cal), 0.0)
    assert np.all(friction_feedforward(np.full(24, 0.5), cal) > 0)
    assert np.all(friction_feedforward(np.full(24, -0.5), cal) < 0)


def test_direction_dependent_values() -> None:
    cal = _cal()
    up = friction_feedforward(np.full(24, 1.0), cal, v_smooth=0.01)
    down = friction_feedforward(np.full(24, -1.0), cal, v_smooth=0.01)
    np.testing.assert_allclose(up, 0.5 + 0.2, rtol=1e-6)
    np.testing.assert_allclose(down, -(0.8 + 0.1), rtol=1e-6)


def test_smooth_near_zero() -> None:
    cal = _cal()
    v = np.linspace(-0.05, 0.05, 24 * 100).reshape(100, 24)
    u = np.array([friction_feedforward(row, cal, v_smooth=0.02) for row in v]).ravel()
    steps = np.abs(np.diff(u))
    dv = 0.1 / (v.size - 1)
    # slope bounded by Fc_max / v_smooth + viscous: no jump through zero
    assert steps.max() <= (0.8 / 0.02 + 0.2) * dv * 1.01
    assert np.all(np.diff(u) >= -1e-12)  # monotone in velocity


def test_per_axis_parameters() -> None:
    cal = _cal()
    cal.coulomb_pos_n[5] = 0.0
    cal.viscous_pos_n_s_per_rad[5] = 0.0
    u = friction_feedforward(np.full(24, 1.0), cal)
    assert u[5] == 0.0 and u[4] > 0.0


def test_stall_push_tops_the_p_term_up_to_the_coulomb_force() -> None:
    from fo_firmware_host.control.friction import stall_compensation

    cal, kp = _cal(), 2.0
    band = {"e_lo": 0.01, "e_hi": 0.04, "v_rest": 0.05}
    rest = np.zeros(24)
    e = np.full(24, 0.05)  # past the band: the push plus kp e make scale * Fc
    np.testing.assert_allclose(stall_compensation(e, rest, cal, kp, **band, scale=1.5) + kp * e,
                               1.5 * 0.5)
    np.testing.assert_allclose(stall_compensation(-e, rest, cal, kp, **band, scale=1.5) - kp * e,
                               -1.5 * 0.8)  # direction-dependent Coulomb force
    # inside e_lo nothing (the integrator finishes), and kp e above the force adds nothing
    np.testing.assert_allclose(stall_compensation(np.full(24, 0.009), rest, cal, kp, **band), 0)
    np.testing.assert_allclose(stall_compensation(e, rest, cal, 100.0, **band), 0.0)
    # halfway through the band, half the force; a moving setpoint fades it out
    half = stall_compensation(np.full(24, 0.025), rest, cal, 0.0, **band)
    np.testing.assert_allclose(half, 0.25)
    moving = stall_compensation(e, np.full(24, 0.05), cal, kp, e_lo=0.01, e_hi=0.04, v_rest=0.05)
    np.testing.assert_allclose(moving, 0.0)
