"""The compiled law against the numpy law: the same bits, tick after tick, in a closed loop.

One controller (compiled kernel) drives the emulated plant (hil_mock, lockstep); a twin
built with ``native=False`` gets the very same inputs every tick. Along the run: sine
references with per-axis phases (reversals), steps that ride the tension envelope
(limits), invalid samples (a frozen axis, one faulted and cleared), a seized motor (the
detector latches), float counts (degraded stand-ins), a disabled axis, a gain change,
the delay schedule, half rate (scheduled gains), a reset, a period refined in small
steps. Every output and the integrators must be identical; the kernel must have taken
most ticks.
"""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from fo_firmware_host import native
from fo_firmware_host.control import kernel
from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.controller import DEFAULT_GAINS, AxisController, ControlOutput
from fo_firmware_host.emulated import base_calibration
from hil_mock.plant import Plant
from hil_mock.plant_params import load_plant
from protocol import as5040

pytestmark = pytest.mark.skipif(kernel.load() is None,
                                reason="no compiled law here (no gcc, or FO_NO_JIT=1)")

N = 24
DT = 0.001


def _cal(seed: int) -> AxisCalibration:
    params = load_plant(seed=seed)
    cal = base_calibration(params)
    rng = np.random.default_rng(seed)
    cal.coulomb_pos_n[:] = rng.uniform(0.5, 1.5, N)
    cal.coulomb_neg_n[:] = rng.uniform(0.5, 1.5, N)
    cal.viscous_pos_n_s_per_rad[:] = rng.uniform(0.0, 0.3, N)
    cal.viscous_neg_n_s_per_rad[:] = rng.uniform(0.0, 0.3, N)
    cal.backlash_rad[:] = rng.uniform(0.005, 0.02, N)
    cal.inertia_n_s2_per_rad[:] = rng.uniform(0.0, 0.01, N)
    return cal.validated()


def _same(a: ControlOutput, b: ControlOutput, k: int) -> None:
    for name in ("current_a", "tension_n", "status", "angle_rad"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (
            f"tick {k}: {name} differs on axes {np.flatnonzero(x != y).tolist()}")


@pytest.mark.parametrize("seed", [0, 3])
def test_kernel_matches_numpy_bit_for_bit(seed: int) -> None:
    cal = _cal(seed)
    fast, ref = AxisController(cal), AxisController(cal, native=False)
    assert fast.kernel is not None and ref.kernel is None
    both = (fast, ref)
    plant = Plant(load_plant(seed=seed), seed=seed)
    phase = np.linspace(0.0, np.pi, N)
    saturated = frozen = faulted = stuck_seen = 0
    for k in range(3000):
        t = k * DT
        s = plant.sample()
        counts, valid = as5040.counts_of(s.as5040_word), as5040.valid_of(s.as5040_word)
        motor = s.motor_counts.copy()
        dt = DT
        w = 2 * np.pi * (1.0 + 0.5 * np.sin(phase))
        x = w * t + phase
        r, v, a = 0.3 * np.sin(x), 0.3 * w * np.cos(x), -0.3 * w**2 * np.sin(x)
        if 1200 <= k < 1400:  # steps: the envelope bites
            r, v, a = np.where(np.arange(N) % 2 == 0, 0.4, -0.4), np.zeros(N), np.zeros(N)
        if k % 97 == 5:
            valid[k % N] = False  # single invalid samples: frozen
        if 500 <= k < 507:
            valid[3] = False  # 7 in a row: axis 3 faults (latched)
        if k == 800:
            for c in both:
                c.clear_faults()
        if k == 1500:  # axis 7's motor seizes
            plant.stuck_motor([7])
        if k == 1800:
            plant.stuck_motor([7], stuck=False)
        if k == 1900:
            for c in both:
                c.clear_faults()
        c_in: np.ndarray = counts
        if 2000 <= k < 2050:  # degraded stand-ins: float counts
            c_in = counts.astype(np.float64) + 0.25
        if k == 2100:
            enabled = np.ones(N, dtype=bool)
            enabled[11] = False
            for c in both:
                c.set_enabled(enabled)
        if k == 2200:
            for c in both:
                c.set_enabled(np.ones(N, dtype=bool))
        if k == 2300:
            g = DEFAULT_GAINS.with_(kp=250.0, kd=3.5)
            for c in both:
                c.set_gains(g)
        if k == 2350:  # the delay schedule lowers the gains and the gap take-up
            for c in both:
                c.observe_delay(0.002)
        if 2400 <= k < 2500 and k % 2 == 0:
            dt = 2 * DT  # half rate: gains scheduled (the numpy path)
        if k == 2600:
            for c in both:
                c.reset()
        if k >= 2700:  # the SYNC clock refines the period every 32 SYNCs (factors in place)
            dt = DT * (1.0 + 1e-6 * (k // 32 % 3))
        acc = None if k % 3 == 0 else a
        out = fast.update(c_in, valid, motor, r, v, dt, acc)
        want = ref.update(c_in, valid, motor, r, v, dt, acc)
        _same(out, want, k)
        saturated += int(np.count_nonzero(out.status & 4))
        frozen += int(np.count_nonzero(out.status & 1))
        faulted += int(np.count_nonzero(out.status & 2))
        stuck_seen += int(np.count_nonzero(out.status & 64))
        plant.step(out.current_a, DT)
    for name in ("integral", "vel_f", "y_prev", "output"):
        assert getattr(fast.pid, name).tobytes() == getattr(ref.pid, name).tobytes(), name
    assert fast._core.tobytes() == ref._core.tobytes()
    # the run went where it should: every branch was exercised, most ticks compiled
    assert saturated and frozen and faulted and stuck_seen
    assert fast.kernel.ticks > 2000
    # every numpy tick above replaced arrays (a rebind each): the addresses kept are only
    # those of the arrays bound now, not one per rebind
    assert len(fast.kernel._ptrs) <= len(kernel.SHARED)


def test_law_calls_keep_the_gil() -> None:
    """A release per call let a busy thread hold the loop up to the switch interval."""
    assert isinstance(kernel.load(), ctypes.PyDLL)


def test_numpy_only_when_disabled(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FO_NO_JIT", "1")
    assert not native.available()
    native.load_source.cache_clear()
    try:
        assert kernel.load() is None
        assert AxisController(_cal(0)).kernel is None
    finally:
        native.load_source.cache_clear()
