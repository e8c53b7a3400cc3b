"""Backlash take-up: pushes across the gap, vanishes when engaged, no kick at rest."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.control.backlash import BacklashCompensator, BacklashParams

N = 24
B = np.full(N, np.radians(2.0))


def _comp(**kw: float) -> BacklashCompensator:
    params = BacklashParams(k_gap_n_per_rad=100.0, u_smooth_n=0.2, preload_n=1.0, **kw)
    return BacklashCompensator(B, params)


def test_gap_term_pushes_towards_demanded_side_and_vanishes_when_engaged() -> None:
    comp = _comp()
    q = np.zeros(N)
    zeros = np.zeros(N)
    # motor at the -side of the gap, controller demands +force: push +
    u = comp.update(np.full(N, 2.0), q, q - B / 2, zeros, 0.001)
    assert np.all(u > 0.0)
    np.testing.assert_allclose(u, 100.0 * np.tanh(10.0) * B, rtol=1e-9)
    # loop bearing on the + side (and stretched under load): nothing to add
    u = comp.update(np.full(N, 2.0), q, q + B / 2 + 1e-3, zeros, 0.001)
    np.testing.assert_allclose(u, 0.0)
    # demanded -force while bearing on +: push -
    u = comp.update(np.full(N, -2.0), q, q + B / 2, zeros, 0.001)
    assert np.all(u < 0.0)


def test_no_kick_at_rest() -> None:
    comp = _comp()
    rng = np.random.default_rng(0)
    q = np.zeros(N)
    worst = 0.0
    prev = np.zeros(N)
    worst_step = 0.0
    for _ in range(2000):
        demand = rng.normal(0.0, 0.01, N)  # a PID hovering around zero force at rest
        qm = rng.uniform(-B / 2, B / 2)  # anywhere in the gap
        u = comp.update(demand, q, qm, np.zeros(N), 0.001)
        worst = max(worst, float(np.max(np.abs(u))))
        worst_step = max(worst_step, float(np.max(np.abs(u - prev))))
        prev = u
    # bounded by k_gap * b * tanh(0.04/0.2) ~ 0.7 N even in the worst draw, tiny on average
    assert worst < 100.0 * B[0] * np.tanh(0.05 / 0.2)


def test_preload_pulse_only_on_reversal() -> None:
    comp = _comp()
    q = np.zeros(N)
    out = []
    for k in range(400):
        v = 0.5 if k < 200 else -0.5
        out.append(comp.update(np.zeros(N), q, None, np.full(N, v), 0.001)[0])
    u = np.array(out)
    assert abs(u[150]) < 1e-6  # steady motion: nothing
    assert u[200] < -0.5  # reversal: a pulse in the new direction
    assert abs(u[399]) < 1e-4  # and it decays
    rest = _comp()
    for _ in range(100):
        r = rest.update(np.zeros(N), q, None, np.zeros(N), 0.001)
        np.testing.assert_allclose(r, 0.0)  # at rest: exactly zero
