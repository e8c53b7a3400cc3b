"""Synchronised trapezoid: arrive together within limits; re-target; pass-through."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.control import kernel
from fo_firmware_host.control.trajectory import StreamPassThrough, SyncTrapezoid, optimal_duration

N = 24


def _run(gen: SyncTrapezoid, t_from: float, t_to: float, dt: float = 0.0005) -> np.ndarray:
    ts = np.arange(t_from, t_to, dt)
    return np.array([gen.sample(t)[0] for t in ts])


def _check_limits(pos: np.ndarray, dt: float, vmax: np.ndarray, amax: np.ndarray) -> None:
    v = np.diff(pos, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    assert np.all(np.abs(v) <= vmax * 1.001 + 1e-9)
    assert np.all(np.abs(a) <= amax * 1.01 + 1e-6)


def test_arrive_together_within_limits() -> None:
    rng = np.random.default_rng(3)
    start = rng.uniform(-0.4, 0.4, N)
    target = rng.uniform(-0.4, 0.4, N)
    vmax = rng.uniform(0.5, 2.0, N)
    amax = rng.uniform(5.0, 20.0, N)
    gen = SyncTrapezoid(vmax, amax, start)
    T = gen.move_to(target, now=1.0)
    assert np.max(optimal_duration(target - start, np.zeros(N), vmax, amax)) == T
    dt = 0.0005
    pos = _run(gen, 1.0, 1.0 + T + 0.05, dt)
    _check_limits(pos, dt, vmax, amax)
    np.testing.assert_allclose(pos[-1], target, atol=1e-9)
    # every axis is still short of its target shortly before T: they arrive together
    p_before = gen.sample(1.0 + 0.9 * T)[0]
    remaining = np.abs(target - p_before)
    moving = np.abs(target - start) > 1e-3
    assert np.all(remaining[moving] > 1e-5)
    p_end, v_end, _ = gen.sample(1.0 + T - 1e-9)
    np.testing.assert_allclose(p_end, target, atol=1e-6)
    np.testing.assert_allclose(v_end, 0.0, atol=1e-5 * amax.max())


def test_retarget_mid_motion_is_continuous() -> None:
    vmax = np.full(N, 1.0)
    amax = np.full(N, 10.0)
    gen = SyncTrapezoid(vmax, amax, np.zeros(N))
    gen.move_to(np.linspace(-0.4, 0.4, N), now=0.0)
    t_switch = 0.2
    p_a, v_a, _ = gen.sample(t_switch)
    new_target = -np.linspace(-0.4, 0.4, N)  # reverse every axis
    T2 = gen.move_to(new_target, now=t_switch)
    p_b, v_b, _ = gen.sample(t_switch)
    np.testing.assert_allclose(p_b, p_a, atol=1e-12)
    np.testing.assert_allclose(v_b, v_a, atol=1e-9)
    dt = 0.0005
    pos = _run(gen, t_switch, t_switch + T2 + 0.05, dt)
    _check_limits(pos, dt, vmax, amax)
    np.testing.assert_allclose(pos[-1], new_target, atol=1e-9)


def test_targets_clamped_to_joint_range() -> None:
    gen = SyncTrapezoid(1.0, 10.0, np.zeros(N), limit=0.436)
    gen.move_to(np.full(N, 2.0), now=0.0)
    assert np.all(gen.target == 0.436)


def test_pass_through() -> None:
    st = StreamPassThrough(vmax=1.0, amax=50.0, n_axes=N, limit=0.436)
    p, v, a = st.update(np.full(N, 0.1), 0.001)
    np.testing.assert_allclose(p, 0.1)
    np.testing.assert_allclose(v, 0.0)
    p, v, a = st.update(np.full(N, 0.1005), 0.001)
    np.testing.assert_allclose(p, 0.1005)
    np.testing.assert_allclose(v, 0.5)
    np.testing.assert_allclose(a, 50.0)  # clipped
    p, v, _ = st.update(np.full(N, 0.5), 0.001)  # a jump: passed (clamped), velocity clipped
    np.testing.assert_allclose(p, 0.436)
    np.testing.assert_allclose(v, 1.0)


@pytest.mark.skipif(kernel.load() is None, reason="no compiled law here (no gcc, or FO_NO_JIT=1)")
def test_compiled_sample_gives_numpys_bits() -> None:
    """Inside a move the C loop and numpy give the same bits, re-targeted mid-motion (a
    start velocity), on every phase; swapping two additions in the C fails this."""
    rng = np.random.default_rng(7)
    vmax, amax = rng.uniform(0.5, 3.0, N), rng.uniform(2.0, 30.0, N)
    start = rng.uniform(-1.0, 1.0, N)
    fast, ref = SyncTrapezoid(vmax, amax, start, 1.2), SyncTrapezoid(
        vmax, amax, start, 1.2, native=False)
    assert fast._c is not None and ref._c is None
    t, phases = 0.0, set()
    for k in range(12):
        target = rng.uniform(-1.5, 1.5, N)
        duration = fast.move_to(target, t)
        assert duration == ref.move_to(target, t)
        steps = int(duration * 1e3) - 1 if k % 2 else int(rng.integers(20, 400))
        for _ in range(steps):  # every other move to its end, the others cut short
            t += 0.001
            for x, y in zip(fast.sample(t), ref.sample(t), strict=True):
                assert x.tobytes() == y.tobytes(), t
            tau = t - ref.t0
            phases.update(np.where(tau < ref.t1, 1, np.where(tau < ref.t1 + ref.tc, 2, 3)))
    assert phases == {1, 2, 3}
