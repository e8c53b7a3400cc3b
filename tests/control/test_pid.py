"""Laws of the vectorised PID."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.control.pid import PID, PIDGains

N = 24
DT = 0.001


def _pid(**kw: float) -> PID:
    base: dict[str, float] = {"kp": 100.0, "ki": 1000.0, "kd": 2.0, "tf": 0.002, "tt": 0.01}
    base.update(kw)
    return PID(PIDGains(**base), N)


def test_derivative_ignores_setpoint_steps() -> None:
    pid = _pid(ki=0.0)
    y = np.zeros(N)
    u0 = pid.update(np.zeros(N), y, DT).copy()
    u1 = pid.update(np.full(N, 0.2), y, DT)
    # a setpoint step reaches the output through P only: no derivative kick
    np.testing.assert_allclose(u1 - u0, 100.0 * 0.2)


def test_derivative_acts_on_measurement() -> None:
    pid = _pid(ki=0.0, kp=0.0)
    pid.update(np.zeros(N), np.zeros(N), DT)
    u = pid.update(np.zeros(N), np.full(N, 0.001), DT)
    assert np.all(u < 0.0)  # opposes the motion


def test_first_sample_has_no_derivative_kick() -> None:
    pid = _pid(ki=0.0, kp=0.0)
    u = pid.update(np.zeros(N), np.full(N, 0.3), DT)
    np.testing.assert_allclose(u, 0.0)


def _windup_run(tt: float) -> tuple[float, int]:
    """Saturated plant for 1 s, then the error reverses: integrator peak and recovery cycles."""
    pid = _pid(kd=0.0, tt=tt)
    y = np.zeros(N)
    peak = 0.0
    for _ in range(1000):  # plant stuck: error 0.1 rad, output limited to 1 N
        pid.update(np.full(N, 0.1), y, DT, lo=-1.0, hi=1.0)
        peak = max(peak, float(np.max(np.abs(pid.integral))))
    cycles = 0
    while pid.update(np.full(N, -0.001), y, DT, lo=-1.0, hi=1.0)[0] > 0.0:
        cycles += 1
        if cycles > 100_000:
            break
    return peak, cycles


def test_anti_windup_engages() -> None:
    peak_bc, recover_bc = _windup_run(tt=0.01)
    peak_off, recover_off = _windup_run(tt=1e12)  # back-calculation effectively off
    assert peak_bc <= 1.0 + 1e-9  # tracks the limit
    assert peak_off >= 1.0 - 1e-9  # hard clamp only
    assert recover_bc < 20
    assert recover_bc < recover_off


def test_output_limits_respected_per_axis() -> None:
    pid = _pid()
    rng = np.random.default_rng(1)
    lo = -rng.uniform(0.5, 3.0, N)
    hi = rng.uniform(0.5, 3.0, N)
    for _ in range(200):
        u = pid.update(rng.normal(0, 1, N), rng.normal(0, 1, N), DT, lo=lo, hi=hi)
        assert np.all(u >= lo) and np.all(u <= hi)
    assert pid.saturated.any()


def test_bumpless_enable() -> None:
    pid = _pid()
    pid.set_enabled(np.zeros(N, dtype=bool), manual=0.7)
    r, y = np.full(N, 0.05), np.zeros(N)
    for _ in range(50):
        u = pid.update(r, y, DT)
        np.testing.assert_allclose(u, 0.7)
    pid.set_enabled(np.ones(N, dtype=bool))
    u = pid.update(r, y, DT)
    # continues from the manual output (only one cycle of integration apart)
    np.testing.assert_allclose(u, 0.7, atol=1000.0 * 0.05 * DT + 1e-9)


def test_bumpless_gain_change() -> None:
    pid = _pid()
    r = np.full(N, 0.05)
    y = np.zeros(N)
    for _ in range(20):
        before = pid.update(r, y, DT).copy()
    pid.set_gains(PIDGains(kp=400.0, ki=1000.0, kd=8.0, tf=0.002, tt=0.01))
    after = pid.update(r, y, DT)
    np.testing.assert_allclose(after, before, atol=1000.0 * 0.05 * DT + 1e-9)
    # but the new gains are in force: a measurement change now costs 400 N/rad
    nxt = pid.update(r, y + 0.001, DT)
    assert np.all(after - nxt > 0.3)


def test_freeze_holds_integrator_and_derivative() -> None:
    pid = _pid()
    freeze = np.zeros(N, dtype=bool)
    freeze[3] = True
    pid.update(np.zeros(N), np.zeros(N), DT)
    i0 = pid.integral.copy()
    for k in range(10):
        pid.update(np.full(N, 0.1), np.full(N, 0.001 * k), DT, freeze=freeze)
    assert pid.integral[3] == i0[3]
    assert pid.vel_f[3] == 0.0
    assert pid.integral[0] > i0[0]


def test_integrator_dead_band() -> None:
    pid = _pid(i_deadband=0.01)
    for _ in range(100):
        pid.update(np.full(N, 0.005), np.zeros(N), DT)
    np.testing.assert_allclose(pid.integral, 0.0)
    pid.update(np.full(N, 0.02), np.zeros(N), DT)
    assert np.all(pid.integral > 0.0)


def test_a_skipped_sample_keeps_the_velocity_estimate() -> None:
    """A ramp sampled with one 2 ms gap: the filtered velocity stays the ramp's slope."""
    pid = _pid(kp=0.0, ki=0.0, kd=1.0)
    t = 0.0
    for dt in [DT] * 50 + [2 * DT] + [DT] * 3:
        t += dt
        u = pid.update(np.zeros(N), np.full(N, 0.5 * t), dt)
    np.testing.assert_allclose(pid.vel_f, 0.5, rtol=1e-6)
    np.testing.assert_allclose(u, -0.5, rtol=1e-6)


def test_gains_are_scheduled_past_full_rate_dt() -> None:
    g = PIDGains(kp=300.0, ki=0.0, kd=4.0, full_rate_dt=0.001)
    for dt, kp, kd in ((0.001, 300.0, 4.0), (0.002, 200.0, 2.0)):
        pid = PID(g, N)
        pid.update(np.zeros(N), np.zeros(N), dt)
        u = pid.update(np.full(N, 0.01), np.full(N, 0.001 * dt / 0.001), dt)
        e, v = 0.01 - 0.001 * dt / 0.001, 0.001 / 0.001 * (1 - np.exp(-dt / 0.002))
        np.testing.assert_allclose(u, kp * e - kd * v, rtol=1e-9)


def test_rate_limit_bounds_each_step() -> None:
    pid = _pid(kd=0.0)
    out = [pid.update(np.full(N, 1.0), np.zeros(N), DT, max_step=0.5)[0] for _ in range(20)]
    assert out[0] == 0.5 and np.all(np.diff(out) <= 0.5 + 1e-12)
    assert max(out) >= 10.0  # it gets there, one step at a time


def test_integrator_zone_waits_while_the_axis_closes_the_error() -> None:
    """Outside ``i_zone`` an axis moving towards the setpoint does not wind the integrator
    up; one that friction stalls there integrates; inside the zone it always does."""
    pid = _pid(kp=0.0, kd=0.0, i_zone=0.03)
    target = np.full(N, 0.2)
    y = np.zeros(N)
    pid.update(target, y, DT)
    before = pid.integral.copy()
    closing = y.copy()
    for _ in range(5):  # 1 rad/s towards the setpoint, 0.2 rad away
        closing = closing + 1.0 * DT
        pid.update(target, closing, DT)
    np.testing.assert_allclose(pid.integral, before)
    for _ in range(20):  # stalled there: integrates once the filtered rate has decayed
        pid.update(target, closing, DT)
    assert np.all(pid.integral > before + 0.5)
    near = _pid(kp=0.0, kd=0.0, i_zone=0.03)
    y = np.full(N, 0.18)
    near.update(target, y, DT)
    for _ in range(5):  # inside the zone: integrates while closing too
        y = y + 1.0 * DT
        near.update(target, y, DT)
    assert np.all(near.integral > 0.0)


def test_a_new_interval_updates_the_factors_in_place() -> None:
    # the compiled law (control/kernel.py) holds these arrays: the SYNC clock refines the
    # period every 32 SYNCs, and a new array each time made it rebind (~300 us a tick)
    pid = _pid()
    pid.interval(0.001)
    held = (pid._a, pid._a_rate, pid._b, pid._ki_dt)
    pid.interval(0.0010001)
    assert all(x is y for x, y in zip((pid._a, pid._a_rate, pid._b, pid._ki_dt), held,
                                      strict=True))
    fresh = _pid()
    fresh.interval(0.0010001)
    for name in ("_a", "_a_rate", "_b", "_ki_dt"):
        assert getattr(pid, name).tobytes() == getattr(fresh, name).tobytes(), name
    assert not pid._zeros.any()  # the first interval made its own arrays
