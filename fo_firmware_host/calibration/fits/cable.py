"""Step "cable": backlash, stiffness and friction of one cable loop from reversal sweeps.

How it works. The sweeps servo the motor slowly back and forth around joint 0,
so the cable reverses several times. :func:`fit_cable` runs named stages, each
returning a small frozen result (or a :class:`FitError`):

1. :func:`sweep_signals`: joint angle ``q``, motor counts ``mc`` and force,
   all signed so + pulls towards +joint; the joint-referred motor speed.
2. :func:`loaded_cable`: over the loaded samples (``|T|`` large, the cable
   bearing on side ``s = sign(T)``), least squares of
   ``motor = m0 + R q + s R b/2 + (R/K) T``: ratio ``R``, centre ``m0``,
   backlash ``b`` and compliance ``1/K`` (``K`` given by the stop probe when
   known). ``T`` is the measured force minus the gearbox's Coulomb friction,
   which is read in the gap (motor moving, cable slack) unless the probe gave
   it, and the fit is repeated once with it removed.
3. :func:`reversal_backlash`: the model's offset per loaded run; the change at
   each reversal is one backlash sample, whose spread judges the sweeps.
4. :func:`sliding_friction`: the sliding phases (joint moving with the motor,
   cable bearing that way) give ``|T| = Fc + b_v |v|`` per direction.
5. :func:`breakaway`: the peak tension towards the new side before the joint
   starts to slide, per reversal: the static friction.

Why the probe's ``K`` and ``F_g`` win over the sweeps' own: the hysteresis of
a sweep is the backlash plus the windup ``(T_up - T_down)/K``, so an error
``dK`` or ``dF_g`` moves the backlash by ``~2 T dK/K^2`` or ``2 dF_g/K``, which
for a 0.5 deg gap is several % per % of ``K`` or per 0.01 N of ``F_g``; the gap
crossings (a few dozen samples of an accelerating motor) read ``F_g`` up to
0.07 N high, the probe within 0.02 N.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from fo_firmware_host.calibration.fits.failures import (
    FitError,
    InconsistentSweeps,
    MagnetMissing,
    NoMotion,
    NotEnoughData,
)
from fo_firmware_host.calibration.fits.signals import (
    RAD_PER_COUNT,
    BoolArray,
    FloatArray,
    derivative,
    joint_angle,
    runs,
    smooth,
    unwrap_counts,
    unwrap_motor,
)
from fo_firmware_host.calibration.record import Trace
from protocol import as5040


@dataclass(frozen=True)
class CableFit:
    """Backlash, stiffness, friction of one cable loop from slow reversal sweeps.

    Tensions are differential cable tension (N) from the measured current times
    ``newton_per_amp``; the gearbox's own Coulomb friction (``drive_friction_n``,
    found while the motor crosses the backlash gap with no cable load) is taken
    out, so ``coulomb_*`` and ``breakaway_*`` are the cable/sheath's.
    """

    axis: int
    motor_counts_per_rad: float
    """|motor counts per joint rad| (the loaded-cable slope)."""
    motor_zero_counts: float
    """Motor count at joint angle 0 with the loop centred in its backlash."""
    backlash_rad: float
    backlash_spread_rad: float
    stiffness_n_per_rad: float
    """Loop stiffness once the backlash is taken up (N of tension per rad of deflection)."""
    coulomb_pos_n: float
    coulomb_neg_n: float
    coulomb_spread_n: float
    breakaway_pos_n: float
    breakaway_neg_n: float
    breakaway_spread_n: float
    viscous_pos_n_s_per_rad: float
    viscous_neg_n_s_per_rad: float
    drive_friction_n: float
    reversals: int
    residual_rad: float
    """RMS residual of the loaded-cable model (rad of joint angle)."""


@dataclass(frozen=True)
class CableLimits:
    """Acceptance of a cable fit."""

    max_backlash_spread: float = 0.35
    """Relative spread of the per-reversal backlash (above: InconsistentSweeps)."""
    max_coulomb_spread: float = 0.3
    """Relative spread of the per-sweep Coulomb estimates."""
    ratio_tolerance: float = 0.25
    """Allowed relative deviation of the motor/joint ratio from nominal."""
    min_reversals: int = 2


# ----------------------------------------------------------------------------- 1. signals
@dataclass(frozen=True, eq=False)
class SweepSignals:
    """The sweep trace of one axis, signed so that + force pulls towards + joint angle."""

    dt: float
    q: FloatArray
    """Joint angle (rad)."""
    mc: FloatArray
    """Motor counts (unwrapped, times the motor sign)."""
    force: FloatArray
    """Measured force (N): current x N/A x motor sign."""
    vm: FloatArray
    """Joint-referred motor speed (rad/s)."""
    v_move: float
    """Speed above which the motor counts as moving (rad/s)."""
    win: int
    """Smoothing half-window (samples, 10 ms)."""


def sweep_signals(
    trace: Trace,
    axis: int,
    zero_counts: float,
    direction: int,
    motor_sign: int,
    newton_per_amp: float,
    nominal_counts_per_rad: float,
) -> SweepSignals | FitError:
    """Stage 1: the signals of ``axis`` (invalid AS5040 samples interpolated over)."""
    dt = trace.dt
    words = trace.words[:, axis]
    good = as5040.valid_of(words)
    if trace.n_samples < 200 or dt <= 0:
        return NotEnoughData(axis, f"{trace.n_samples} samples")
    if good.mean() < 0.95:
        return MagnetMissing(axis, f"{1 - good.mean():.0%} invalid AS5040 words during the sweeps")
    idx = np.arange(trace.n_samples)
    counts = np.interp(idx, idx[good], unwrap_counts(as5040.counts_of(words[good])))
    q = joint_angle(counts, zero_counts, direction)
    mc = unwrap_motor(trace.motor_counts[:, axis]) * motor_sign
    pm = mc / nominal_counts_per_rad
    force = trace.current_a[:, axis] * newton_per_amp * motor_sign
    if np.ptp(pm) < 0.05:
        return NoMotion(axis, "motor did not move during the sweeps")
    if np.ptp(q) < 0.05:
        return NoMotion(axis, f"joint swept only {np.ptp(q):.3f} rad")
    win = max(3, round(0.01 / dt))
    vm = derivative(pm, dt, win)
    v_move = 0.2 * float(np.percentile(np.abs(vm), 90))
    return SweepSignals(dt, q, mc, force, vm, v_move, win)


# ----------------------------------------------------------------------------- 2. loaded cable
@dataclass(frozen=True, eq=False)
class LoadedCable:
    """The loaded-cable model ``motor = m0 + R q + half_b s + comp T`` and its inputs."""

    m0: float
    ratio: float
    """``R``: motor counts per joint rad."""
    half_b: float
    """Half the backlash, in motor counts."""
    comp: float
    """``R/K``: motor counts per N of tension."""
    drive_friction: float
    """The gearbox's Coulomb friction taken out of the force (N)."""
    tension: FloatArray
    """Force minus the gearbox friction (N)."""
    t_s: FloatArray
    """``tension`` smoothed."""
    s: FloatArray
    """Side the cable bears on: sign of ``t_s``."""
    loaded: BoolArray
    """Samples the model was fitted on."""

    @property
    def backlash_rad(self) -> float:
        """The gap ``b`` in joint rad."""
        return float(2.0 * self.half_b / self.ratio)

    @property
    def stiffness_n_per_rad(self) -> float:
        """``K = R / comp`` (inf when the fit found no compliance)."""
        return float(self.ratio / self.comp) if self.comp > 0 else math.inf

    def offset(self, sig: SweepSignals, a: int, b: int) -> float:
        """Mean backlash offset (rad) of samples ``a:b``: motor minus the model without it."""
        resid = sig.mc[a:b] - self.m0 - self.ratio * sig.q[a:b] - self.comp * self.t_s[a:b]
        return float(np.mean(resid) / self.ratio)


def _lstsq(x: FloatArray, y: FloatArray) -> FloatArray:
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return np.asarray(coef)


def loaded_cable(
    sig: SweepSignals,
    axis: int,
    nominal_counts_per_rad: float,
    stiffness_n_per_rad: float,
    drive_friction_n: float,
) -> LoadedCable | FitError:
    """Stage 2: fit the loaded-cable model (twice: the gearbox friction read in the gap)."""
    known_k = math.isfinite(stiffness_n_per_rad) and stiffness_n_per_rad > 0
    known_f = math.isfinite(drive_friction_n)
    drive_friction = drive_friction_n if known_f else 0.0
    scale = float(np.percentile(np.abs(smooth(sig.force, 2 * sig.win)), 90))
    coef = np.zeros(4)
    loaded = np.zeros(sig.q.size, dtype=bool)
    for _ in range(2):
        tension = _tension(sig, drive_friction)
        t_s = smooth(tension, 2 * sig.win)
        loaded = np.abs(t_s) > 0.35 * scale
        s = np.sign(t_s)
        if loaded.sum() < 50:
            return NotEnoughData(axis, "too few loaded-cable samples")
        ones = np.ones(int(loaded.sum()))
        if known_k:
            c_k = nominal_counts_per_rad / stiffness_n_per_rad
            x = np.column_stack([ones, sig.q[loaded], s[loaded]])
            coef = np.append(_lstsq(x, (sig.mc - c_k * t_s)[loaded]), c_k)
        else:
            x = np.column_stack([ones, sig.q[loaded], s[loaded], t_s[loaded]])
            coef = _lstsq(x, sig.mc[loaded])
        m0, ratio, half_b = coef[:3]
        if ratio <= 0:
            return InconsistentSweeps(axis, "motor and joint moved against each other")
        defl = (sig.mc - m0 - ratio * sig.q) / ratio
        gap = (
            (np.abs(defl) < 0.6 * abs(half_b / ratio)) & (np.abs(sig.vm) > sig.v_move) & ~loaded
        )
        if not known_f and gap.sum() >= 10:
            drive_friction = float(np.median(sig.force[gap] * np.sign(sig.vm[gap])))
    tension = _tension(sig, drive_friction)
    t_s = smooth(tension, 2 * sig.win)
    m0, ratio, half_b, comp = (float(c) for c in coef)
    return LoadedCable(m0, ratio, half_b, comp, drive_friction, tension, t_s, np.sign(t_s), loaded)


def _tension(sig: SweepSignals, drive_friction: float) -> FloatArray:
    """The force less the gearbox friction, which opposes the motor's motion: Coulomb, in
    full as soon as the motor counts moved over the speed's window. (A band blending it in
    up to ``v_move`` left it in the tension of a motor creeping while its cable wound up, as
    the stick-slipping sweeps of a delayed link do a third of the time: the backlash of a
    0.6 deg gap read ``2 F_g / K`` (~0.2 deg) low.)"""
    return np.asarray(sig.force - drive_friction * np.sign(sig.vm))


def _residual_rad(sig: SweepSignals, model: LoadedCable) -> float:
    fitted = model.m0 + model.ratio * sig.q + model.half_b * model.s + model.comp * model.t_s
    return float(np.sqrt(np.mean(((sig.mc - fitted)[model.loaded] / model.ratio) ** 2)))


# ----------------------------------------------------------------------------- 3. backlash
@dataclass(frozen=True)
class ReversalBacklash:
    """The backlash seen at each reversal of the sweeps."""

    per_reversal_rad: tuple[float, ...]
    spread_rad: float


def reversal_backlash(
    sig: SweepSignals, model: LoadedCable, axis: int, lim: CableLimits
) -> ReversalBacklash | FitError:
    """Stage 3: per-reversal backlash from the model's offset on each loaded run."""
    offsets: list[tuple[float, float]] = []
    for a, b in runs(model.loaded):
        if b - a >= 20:
            offsets.append((float(np.sign(np.median(model.s[a:b]))), model.offset(sig, a, b)))
    per_rev = [abs(o2 - o1) for (s1, o1), (s2, o2) in itertools.pairwise(offsets) if s1 != s2]
    if len(per_rev) < lim.min_reversals:
        return NotEnoughData(axis, f"{len(per_rev)} reversals seen, need {lim.min_reversals}")
    spread = float(np.std(per_rev))
    backlash = model.backlash_rad
    if backlash < 0 or spread > lim.max_backlash_spread * backlash + 0.1 * RAD_PER_COUNT:
        return InconsistentSweeps(
            axis,
            f"backlash per reversal spreads {math.degrees(spread):.2f} deg "
            f"around {math.degrees(backlash):.2f} deg",
        )
    return ReversalBacklash(tuple(per_rev), spread)


# ----------------------------------------------------------------------------- 4. friction
@dataclass(frozen=True)
class SlidingFriction:
    """``|T| = coulomb + viscous |v|`` per side (+1, -1) from the sliding phases."""

    coulomb_n: dict[int, float]
    viscous_n_s_per_rad: dict[int, float]
    spread_n: float
    """RMS scatter of the phases around their side's line (N)."""


def sliding_friction(
    sig: SweepSignals, model: LoadedCable, axis: int, lim: CableLimits
) -> SlidingFriction | FitError:
    """Stage 4: the sliding phases (joint moving with the motor, cable bearing that way)."""
    win, s = sig.win, model.s
    vj_slow = derivative(sig.q, sig.dt, 4 * win)  # through stick-slip
    sliding = (
        model.loaded
        & (np.abs(sig.vm) > sig.v_move)
        & (np.abs(vj_slow) > 0.5 * np.abs(sig.vm))
        & (np.sign(vj_slow) == s)
    )
    phases: dict[int, list[tuple[float, float]]] = {1: [], -1: []}
    for a, b in runs(sliding):
        if b - a < 3 * win:
            continue
        a2 = a + (b - a) // 4  # skip the slip after breakaway
        side = int(np.sign(np.median(s[a2:b])))
        phases[side].append(
            (float(np.mean(np.abs(vj_slow[a2:b]))), float(np.mean(np.abs(model.tension[a2:b]))))
        )
    slipping = {side: not pts for side, pts in phases.items()}
    for side, pts in phases.items():
        if slipping[side]:  # stick-slip: no phase as long as the window, the slips themselves
            pts.extend(_slips(sig, model, side))
    fc: dict[int, float] = {}
    visc: dict[int, float] = {}
    spreads: list[float] = []
    for side, pts in phases.items():
        if not pts:
            return NotEnoughData(axis, f"no sliding phase towards {'+' if side > 0 else '-'}")
        v = np.array([p[0] for p in pts])
        f = np.array([p[1] for p in pts])
        # a line only through phases at the sweeps' own speeds: a slip's speed is the
        # stick-slip's, not the sweep's, so a slope through slips is noise (seed 6 axis 9
        # over a delayed link: three slips at 1.9..2.4 rad/s gave 0.78 N s/rad and a
        # Coulomb of 1.46 N against 3.1) and their mean tension is the Coulomb friction
        fit_line = not slipping[side] and np.ptp(v) > 0.2 * np.mean(v)
        slope, icpt = np.polyfit(v, f, 1) if fit_line else (0.0, np.mean(f))
        if slope < 0:
            slope, icpt = 0.0, float(np.mean(f))
        visc[side] = float(slope)
        fc[side] = float(icpt)
        spreads.extend(f - (fc[side] + visc[side] * v))
    spread = float(np.std(spreads)) if len(spreads) > 1 else 0.0
    if spread > lim.max_coulomb_spread * min(fc.values()):
        return InconsistentSweeps(axis, f"Coulomb friction spreads {spread:.2f} N between sweeps")
    return SlidingFriction(fc, visc, spread)


def _slips(sig: SweepSignals, model: LoadedCable, side: int) -> list[tuple[float, float]]:
    """(mean |joint speed|, mean |tension|) over the slips of each loaded run towards
    ``side`` of a joint that stick-slips: over a slip from rest to rest the joint's
    momentum does not change, so the mean tension over its slips is the kinetic friction
    (plus the viscous share at their mean speed), however high the tension rose to break
    it free and however low it fell as the spring of the soft servo and cable unloaded
    (a delayed link's sweeps, whose joint never slides as long as the window of
    :func:`sliding_friction`). One point per run, its slips pooled: a single slip of a
    few samples is too short to average on its own."""
    vj = derivative(sig.q, sig.dt, 1)
    out: list[tuple[float, float]] = []
    for a, b in runs(model.loaded & (model.s == side)):
        moving = np.zeros(b - a, dtype=bool)
        for c, d in runs(side * vj[a:b] > sig.v_move):
            if d - c >= 3 and side * (sig.q[a + d - 1] - sig.q[a + c]) >= 3 * RAD_PER_COUNT:
                moving[c:d] = True
        if moving.sum() >= 3 * sig.win:
            speed, tension = np.abs(vj[a:b][moving]), np.abs(model.tension[a:b][moving])
            out.append((float(np.mean(speed)), float(np.mean(tension))))
    return out


# ----------------------------------------------------------------------------- 5. breakaway
@dataclass(frozen=True)
class Breakaway:
    """Static friction per side: the median peak tension before the joint slides (N)."""

    pos_n: float
    neg_n: float
    spread_n: float


def breakaway(sig: SweepSignals, model: LoadedCable, friction: SlidingFriction) -> Breakaway:
    """Stage 5: per loaded run, the peak tension towards its side until the joint goes."""
    t_peak = smooth(model.tension, 3)
    peaks: dict[int, list[float]] = {1: [], -1: []}
    for a, b in runs(model.loaded):
        side = int(np.sign(np.median(model.s[a:b])))
        went = np.flatnonzero(side * (sig.q[a:b] - sig.q[a]) > 2.5 * RAD_PER_COUNT)
        if went.size and went[0] >= 2:
            go = a + int(went[0])
            end = a + int(np.argmax(side * sig.force[a:go])) + 1
            peaks[side].append(float(np.max(side * t_peak[a : end + sig.win])))
    brk = {k: float(np.median(v)) if v else friction.coulomb_n[k] for k, v in peaks.items()}
    all_peaks = [p - brk[k] for k, v in peaks.items() for p in v]
    return Breakaway(brk[1], brk[-1], float(np.std(all_peaks)) if len(all_peaks) > 1 else 0.0)


# ----------------------------------------------------------------------------- the fit
def fit_cable(
    trace: Trace,
    axis: int,
    zero_counts: float,
    direction: int,
    motor_sign: int,
    newton_per_amp: float,
    nominal_counts_per_rad: float,
    stiffness_n_per_rad: float = math.nan,
    limits: CableLimits | None = None,
    drive_friction_n: float = math.nan,
) -> CableFit | FitError:
    """Fit backlash, stiffness and friction from motor-servoed reversal sweeps of ``axis``.

    The stages of the module docstring, in order; the first failure is returned.
    ``stiffness_n_per_rad`` and ``drive_friction_n`` (the stiffness probe's, from
    the zero step) replace the sweeps' own estimates when given (finite).
    """
    lim = limits or CableLimits()
    sig = sweep_signals(
        trace, axis, zero_counts, direction, motor_sign, newton_per_amp, nominal_counts_per_rad
    )
    if isinstance(sig, FitError):
        return sig
    model = loaded_cable(sig, axis, nominal_counts_per_rad, stiffness_n_per_rad, drive_friction_n)
    if isinstance(model, FitError):
        return model
    backlash = reversal_backlash(sig, model, axis, lim)
    if isinstance(backlash, FitError):
        return backlash
    if abs(model.ratio / nominal_counts_per_rad - 1.0) > lim.ratio_tolerance:
        return InconsistentSweeps(
            axis,
            f"motor/joint ratio {model.ratio:.0f} counts/rad, nominal {nominal_counts_per_rad:.0f}",
        )
    friction = sliding_friction(sig, model, axis, lim)
    if isinstance(friction, FitError):
        return friction
    brk = breakaway(sig, model, friction)
    return CableFit(
        axis=axis,
        motor_counts_per_rad=model.ratio,
        motor_zero_counts=model.m0 * motor_sign,
        backlash_rad=model.backlash_rad,
        backlash_spread_rad=backlash.spread_rad,
        stiffness_n_per_rad=model.stiffness_n_per_rad,
        coulomb_pos_n=friction.coulomb_n[1],
        coulomb_neg_n=friction.coulomb_n[-1],
        coulomb_spread_n=friction.spread_n,
        breakaway_pos_n=brk.pos_n,
        breakaway_neg_n=brk.neg_n,
        breakaway_spread_n=brk.spread_n,
        viscous_pos_n_s_per_rad=friction.viscous_n_s_per_rad[1],
        viscous_neg_n_s_per_rad=friction.viscous_n_s_per_rad[-1],
        drive_friction_n=model.drive_friction,
        reversals=len(backlash.per_reversal_rad),
        residual_rad=_residual_rad(sig, model),
    )
