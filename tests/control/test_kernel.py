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
import os

import numpy as np
import pytest

from fo_firmware_host import native
from fo_firmware_host.control import kernel
from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.controller import (
    DEFAULT_GAINS,
    AxisController,
    ControllerConfig,
    ControlOutput,
)
from fo_firmware_host.control.friction import stall_compensation
from fo_firmware_host.emulated import base_calibration
from hil_mock.plant import Plant
from hil_mock.plant_params import load_plant
from protocol import as5040

#: gcc and building allowed: the law must build and load here (a failed build is one line on
#: stderr and the numpy law, the same bits: a skip would hide it)
BUILDABLE = native.available() and os.environ.get("FO_NO_BUILD", "") != "1"
pytestmark = pytest.mark.skipif(kernel.load() is None and not BUILDABLE,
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


@pytest.mark.parametrize(("seed", "calls"), [(0, "fastcopy"), (3, "fastcopy"), (0, "ctypes")])
def test_kernel_matches_numpy_bit_for_bit(seed: int, calls: str) -> None:
    """(``calls``: the kernel's input copies and calls through ``fastcopy``, or slice
    assignments and ctypes.)"""
    cal = _cal(seed)
    fast, ref = AxisController(cal), AxisController(cal, native=False)
    assert fast.kernel is not None and ref.kernel is None
    if calls == "ctypes":
        fast.kernel._fast = None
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


def test_the_law_loads_where_it_can_be_built() -> None:
    assert kernel.load() is not None, "the law's kernel did not build or load (see stderr)"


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


CLASSIC_DT = 0.003  # classic CAN's SYNC period


def _classic_pair(cal: AxisCalibration) -> tuple[AxisController, AxisController]:
    cfg = ControllerConfig.classic_host()
    fast, ref = AxisController(cal, cfg), AxisController(cal, cfg, native=False)
    assert fast.kernel is not None and ref.kernel is None
    return fast, ref


def _classic_branches(ref: AxisController, seen: dict[str, int], r: np.ndarray,
                      v: np.ndarray, q: np.ndarray, compiled: bool) -> None:
    """Counts the classic terms the numpy twin took this tick (the kernel must match them),
    on ticks the kernel computed (``compiled``): a term acting only on the numpy path's
    ticks would leave the kernel's twin of it untested."""
    if not compiled:
        return
    ba, pid, cfg = ref.breakaway, ref.pid, ref.config
    assert ba is not None
    lo, hi = cfg.stall_band_rad
    stall = stall_compensation(r - q, v, ref.cal, pid.gains.kp, e_lo=lo, e_hi=hi,
                               v_rest=cfg.stall_v_rest, scale=ref._stall_scale)
    zone = (np.abs(pid._e) > pid.gains.i_zone) & (
        np.copysign(pid.vel_f, pid._e) > pid.gains.i_zone_speed)
    for name, mask in (("stall", stall != 0.0), ("ramp", ba.active), ("hold", ba.hold),
                       ("push", ba.push != 0.0), ("zone", zone)):
        seen[name] += int(np.count_nonzero(mask))


@pytest.mark.parametrize("seed", [0, 2])
def test_classic_kernel_matches_numpy_in_closed_loop(seed: int) -> None:
    """The classic CAN law (stall push, breakaway ramp and hold, integrator zone, delay
    schedule) compiled against numpy, driving the plant at 3 ms: steps that rest (the
    ramp and the hold), sines (the zone), invalid samples, the schedule, a reset."""
    cal = _cal(seed)
    fast, ref = _classic_pair(cal)
    law = fast.kernel
    assert law is not None
    plant = Plant(load_plant(seed=seed), seed=seed)
    seen = dict.fromkeys(("stall", "ramp", "hold", "push", "zone"), 0)
    phase = np.linspace(0.0, np.pi, N)
    for k in range(1500):
        s = plant.sample()
        counts, valid = as5040.counts_of(s.as5040_word), as5040.valid_of(s.as5040_word)
        t, dt = k * CLASSIC_DT, CLASSIC_DT
        if (k // 150) % 2 == 0:  # a step, then rest: the stall push, the ramp, the hold
            level = 0.15 * ((k // 300) % 3 - 1)
            r = np.where(np.arange(N) % 2 == 0, level, -level)
            v, a = np.zeros(N), np.zeros(N)
        else:
            x = 2 * np.pi * t + phase
            r, v, a = 0.2 * np.sin(x), 0.4 * np.pi * np.cos(x), -0.8 * np.pi**2 * np.sin(x)
        if k % 89 == 7:
            valid[k % N] = False  # frozen: the numpy path, then the kernel again
        if k == 500:  # the delay schedule lowers the gains and the stall push
            for c in (fast, ref):
                c.observe_delay(0.004)
        if k in (640, 641):
            dt = 2 * CLASSIC_DT  # a missed SYNC: gains scheduled (the numpy path)
        if k == 1000:
            for c in (fast, ref):
                c.reset()
        ticks = law.ticks
        out = fast.update(counts, valid, s.motor_counts, r, v, dt, a)
        want = ref.update(counts, valid, s.motor_counts, r, v, dt, a)
        _same(out, want, k)
        _classic_branches(ref, seen, r, v, want.angle_rad, law.ticks > ticks)
        plant.step(out.current_a, CLASSIC_DT)
    for name in ("integral", "vel_f", "y_prev", "output"):
        assert getattr(fast.pid, name).tobytes() == getattr(ref.pid, name).tobytes(), name
    assert fast.breakaway is not None and ref.breakaway is not None
    for name in ("push", "e_avg", "e_slow", "active", "hold", "_best", "_quiet"):
        assert (getattr(fast.breakaway, name).tobytes()
                == getattr(ref.breakaway, name).tobytes()), name
    assert all(seen.values()), seen  # every classic term acted somewhere
    assert fast.kernel is not None and fast.kernel.ticks > 1300


def test_classic_kernel_matches_numpy_on_random_inputs() -> None:
    """Random ticks (open loop): readings a few counts either side of a setpoint at rest
    or moving, random motor angles and speeds, the interval on and past the scheduling
    edge, invalid samples, delay changes and resets; the same bits every tick."""
    rng = np.random.default_rng(14)
    cal = _cal(1)
    fast, ref = _classic_pair(cal)
    law = fast.kernel
    assert law is not None
    per_count = 2 * np.pi / 1024
    seen = dict.fromkeys(("stall", "ramp", "hold", "push", "zone"), 0)
    base = rng.integers(0, 1024, N)
    motor_base = rng.uniform(-3000.0, 3000.0, N)
    for k in range(4000):
        counts = (base + rng.integers(-2, 3, N)) % 1024
        if k % 50 == 0:  # a new spot: errors up to a few counts, or far
            base = rng.integers(0, 1024, N)
            motor_base = rng.uniform(-3000.0, 3000.0, N)
        q = ref._rad_of_count[ref._count_base + counts]
        err = rng.choice([0.0, 0.6, 1.2, 2.5, 6.0, 40.0], N) * rng.choice([-1, 1], N)
        r = q + (err + rng.uniform(-0.5, 0.5, N)) * per_count
        v = np.where(rng.random(N) < 0.6, 0.0, rng.normal(0.0, 0.3, N))
        v[rng.random(N) < 0.1] = rng.uniform(-0.002, 0.002)  # just at/past the ramp's rest
        a = rng.normal(0.0, 2.0, N)
        motor = motor_base + rng.normal(0.0, 30.0, N)
        if k % 7 == 0:
            motor = np.rint(motor).astype(np.int64)
        valid = rng.random(N) > 0.005
        dt = float(rng.choice([CLASSIC_DT, CLASSIC_DT, CLASSIC_DT, 0.0034, 0.0029, 0.006]))
        if k % 400 == 399:
            delay = float(rng.uniform(0.0, 0.008))
            for c in (fast, ref):
                c.observe_delay(delay)
        if k % 1300 == 1299:
            for c in (fast, ref):
                c.reset()
        if k % 333 == 0:
            for c in (fast, ref):
                c.clear_faults()
        acc = None if k % 5 == 0 else a
        ticks = law.ticks
        out = fast.update(counts, valid, motor, r, v, dt, acc)
        want = ref.update(counts, valid, motor, r, v, dt, acc)
        _same(out, want, k)
        _classic_branches(ref, seen, r, v, want.angle_rad, law.ticks > ticks)
    assert all(seen.values()), seen
    assert fast.kernel is not None and fast.kernel.ticks > 2000


def test_a_breakaway_array_of_another_length_is_refused() -> None:
    """The C loop indexes every bound array up to n: a ramp array of another length is
    an error at the rebind, not a read past its end."""
    fast, _ = _classic_pair(_cal(0))
    assert fast.breakaway is not None and fast.kernel is not None
    fast.breakaway.e_slow = np.zeros(N - 1)
    with pytest.raises(ValueError, match=r"breakaway\.e_slow"):
        fast.kernel._bind()


def test_safe_state_angles_are_numpys_lookup() -> None:
    """``AxisController.angle_of`` through the kernel (``LawKernel.angles``) and through
    numpy: the same bits for any int64 counts (beyond 0..1023 and negative: masked alike);
    other integer types take numpy's path."""
    cal = _cal(0)
    fast, ref = AxisController(cal), AxisController(cal, native=False)
    assert fast.kernel is not None
    rng = np.random.default_rng(5)
    for counts in (rng.integers(0, 1024, N), rng.integers(-2**40, 2**40, N),
                   np.full(N, 1023), np.zeros(N, np.int64)):
        got = fast.kernel.angles(counts)
        assert got is not None and got.tobytes() == ref.angle_of(counts).tobytes()
        assert fast.angle_of(counts).tobytes() == got.tobytes()
        assert fast.kernel.angles(counts) is not got  # a new array each time
    assert fast.kernel.angles(rng.integers(0, 1024, N).astype(np.int32)) is None
    assert fast.kernel.angles(np.zeros(N - 1, np.int64)) is None
