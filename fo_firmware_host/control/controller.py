"""The per-cycle composition: counts in, motor currents and per-axis status out.

Per cycle, for all axes at once::

    q        = counts_to_rad(counts)          held at the last valid sample if invalid
    u_ff     = friction(v_ref) + J * a_ref    feed-forward from the setpoint
               [+ stall push towards r - q]   classic CAN only (friction.stall_compensation)
               [+ breakaway ramp at rest]     classic CAN only (control.breakaway; at rest
                                              inside the band the PID sees the averaged q)
    u_bl     = backlash(demand, q, q_motor)   lost-motion take-up
    dT       = PID(r, q; v_ref, u_ff + u_bl)  clipped to the tension envelope
    I        = dT * r_capstan / (kt * gear)   the board's current setpoint (A)

Classic CAN (``ControllerConfig.board_loop``): the boards run the P and D terms at their
own tick (``control.board_loop``); the law above is the host's estimate of their output,
and what goes to the boards is the reference and the feed-forward current.

The control effort is the *differential cable tension* ``dT`` (N): it is what
the tension limits are written in and what the friction and backlash models
produce. The board takes a motor current; the conversion lives in
``axis_model`` (``tension_to_current``) and nowhere else. Faulted axes command
0 A (the loop stays at its mechanical pretension) until cleared.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntFlag
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.axis_model import (
    AS5040_COUNTS,
    N_AXES,
    RAD_PER_COUNT,
    AxisCalibration,
    SampleGate,
    counts_to_rad,
    motor_counts_to_rad,
)
from fo_firmware_host.control.backlash import BacklashCompensator, BacklashParams
from fo_firmware_host.control.board_loop import (
    board_parameters,
    feedforward_n,
    reference_counts,
)
from fo_firmware_host.control.breakaway import BreakawayConfig, BreakawayRamp
from fo_firmware_host.control.counting import count_nonzero
from fo_firmware_host.control.delay import DelayConfig, DelaySchedule, scheduled_gains
from fo_firmware_host.control.friction import FrictionFeedforward, stall_compensation
from fo_firmware_host.control.kernel import LawKernel, load
from fo_firmware_host.control.pid import PID, PIDGains
from fo_firmware_host.control.supervision import StuckConfig, StuckDetector, TensionSupervisor

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


_COUNT_MASK = AS5040_COUNTS - 1


def _column(cal: AxisCalibration) -> AxisCalibration:
    """``cal`` with its per-axis fields as columns (broadcast against a row of counts)."""
    return replace(cal, zero_offset_counts=cal.zero_offset_counts[:, None],
                   direction=cal.direction[:, None])


class AxisStatus(IntFlag):
    """Per-axis status bits (an axis with no bit set is OK)."""

    OK = 0
    FROZEN = 1
    """This cycle's sample was invalid: angle held, integrator frozen."""
    FAULTED = 2
    """Too many invalid samples in a row: 0 A until cleared."""
    SATURATED = 4
    """Command on the tension envelope this cycle."""
    SATURATED_LONG = 8
    """On the envelope for longer than the supervisor allows."""
    STALE = 16
    """Set by the loop: the board's feedback was missing, its last sample was reused."""
    OFF = 32
    """Set by the loop: motor commanded off (module in the safe state, or board faulted)."""
    STUCK = 64
    """The motor does not follow its command (seized): 0 A, latched until cleared."""
    DEGRADED = 128
    """Set by the loop: the joint encoder failed, the axis runs on its motor encoder
    (``control.degraded``)."""


_FROZEN, _FAULTED = int(AxisStatus.FROZEN), int(AxisStatus.FAULTED)
_SATURATED, _SATURATED_LONG = int(AxisStatus.SATURATED), int(AxisStatus.SATURATED_LONG)
_STUCK = int(AxisStatus.STUCK)

DEFAULT_GAINS = PIDGains(
    kp=300.0, ki=2000.0, kd=4.0, tf=0.002, tt=0.01, vel_weight=1.0, i_deadband=RAD_PER_COUNT,
    full_rate_dt=0.0011,
)
"""Tuned on the default plant, seed 0, with the D term on the motor encoder (docs/control.md)."""

DEFAULT_BACKLASH = BacklashParams(k_gap_n_per_rad=30.0, u_smooth_n=0.2)
"""Gap take-up tuned on the default plant (higher gains kick at reversal: docs/control.md)."""

BOARD_LOOP_GAINS = PIDGains(
    kp=450.0, ki=2500.0, kd=5.0, tf=0.002, tt=0.05, vel_weight=1.0, i_deadband=RAD_PER_COUNT,
    full_rate_dt=0.0034,
)
"""Classic CAN's board loop (docs/control.md, "Board loop"): kp, kd and tf are the boards'
(their 1 ms tick from their own encoders), ki the host's at its 3 ms cycle (not scheduled
there: ``full_rate_dt`` past the period); tuned on seeds 0..2 (docs/control.md, "Board
loop": the serial law's 300 / 4 / 2000 left one axis of seed 2 at 264 ms). The
back-calculation's ``tt`` is 50 ms, not the serial law's 10 ms: the host's estimate of the
boards' output saturates on single one-count flickers of a reading near the setpoint (kp
is 2.8 N a count against a 5 N envelope), and at 10 ms each such cycle took ~0.3 N off the
integrator that was to unstick a stalled joint (issue 14: seeds 3 / 5 at 219 / 234 ms);
past ~80 ms the step's own saturation unwinds too slowly (overshoot, late slips)."""

BOARD_LOOP_HOLD = BreakawayConfig(e_start=3.0 * RAD_PER_COUNT, start=0.0, rate=0.0, cap=0.0,
                                  t_quiet=math.inf)
"""The board loop's use of the breakaway ramp (``control.breakaway``): its hold alone (no
push: the boards' P term, 2.8 N a count at 1 kHz, is that), so that at rest within 3 counts
the host's law (its integrator, and its estimate of the boards' output) sees the reading
averaged over 12 ms, the true error below a count, not the one-count flicker: a joint
stalled 1.0..1.5 counts short is integrated out at its true error instead of on the
readings past the 1-count dead band alone (docs/control.md, "Board loop")."""

BOARD_LOOP_LEAD_WEIGHT = 0.05
"""The board loop's references lead the setpoint by the average SYNC -> commands sent (a
first-order average, this weight for each tick's): they act from when they land, and the
boards extrapolate them from then (``hil_mock.firmware``)."""

CLASSIC_GAINS = PIDGains(
    kp=30.0, ki=400.0, kd=0.4, tf=0.002, tt=0.01, vel_weight=1.0, i_deadband=RAD_PER_COUNT,
    i_zone=0.03, full_rate_dt=0.0034,
)
"""The host-side law for classic CAN before the board loop (``classic_host``; calibration's
verify), tuned (docs/control.md, "Classic CAN"): a 3 ms cycle whose commands take effect
~2 ms after the sample (12 feedback frames go first), so the D term on the motor encoder
must stay low (kd * delay / motor mass ~0.5: the motor's own mode rings above it;
over slcan in real time the pty, the ASCII lines and the host add 1..3 ms, hence kd 0.4,
not the 0.5 that lockstep alone would take) and kp with it (damping ratio ~0.7 on the
joint + motor mass); gains scheduled past the 3 ms SYNC period (pacing); outside 0.03 rad the
integrator waits while the axis closes the error itself (a step's transient would wind it
up into overshoot), and integrates once friction stalls it."""

CLASSIC_DELAY = DelayConfig(tuned_s=0.0026, hold_s=0.0015)
"""The classic law's gains follow the measured delay past classic CAN's own (lockstep:
~2.5 ms from SYNC to the commands landing, a param read's round trip included) with the
3 ms cycle's held command as the fixed lag; its stall push follows ``f`` too
(docs/control.md, "Classic CAN": 2 ms more limit-cycled at 6..12 deg)."""


@dataclass(frozen=True)
class ControllerConfig:
    """Everything but the calibration: gains and which compensations are on."""

    gains: PIDGains = DEFAULT_GAINS
    backlash: BacklashParams = DEFAULT_BACKLASH
    friction_v_smooth: float = 0.02
    """Velocity scale of the friction feed-forward's smooth sign (rad/s)."""
    friction_scale: float = 1.0
    """Fraction of the calibrated friction fed forward (0 disables)."""
    inertia_scale: float = 1.0
    """Fraction of the calibrated inertia fed forward (0 disables)."""
    use_motor_encoder: bool = True
    """Use motor counts for the backlash take-up (else the model-based pre-load)."""
    d_on_motor: bool = True
    """Differentiate the joint-referred motor angle for the D term (needs motor counts)."""
    fusion_tau_s: float = 0.0
    """Joint/motor encoder fusion time constant (s); 0 uses the joint encoder alone.

    The loop's angle is ``q_motor - lowpass(q_motor - q_joint)``: the joint encoder
    sets it below ``1/(2 pi tau)``, the 20x finer motor encoder above. Averaging
    the (noise-dithered) 10-bit joint readings resolves sub-count errors at rest
    and keeps one-count flicker (kp * 0.35 deg, near the breakaway force) from
    kicking the joint out of stiction.
    """
    max_invalid: int = 5
    """Invalid samples in a row that fault an axis."""
    max_saturated_s: float = 0.25
    """Time on the tension envelope after which an axis is reported."""
    max_slew_n_per_s: float = np.inf
    """Rate limit of the tension command (N per second of true time; inf: none)."""
    stuck: StuckConfig | None = StuckConfig()
    """Seized-motor detection (needs motor counts); None disables it."""
    stall_scale: float = 0.0
    """Fraction of the calibrated Coulomb force pushed towards the joint error while the
    setpoint rests (``friction.stall_compensation``; 0 disables)."""
    stall_band_rad: tuple[float, float] = (1.5 * RAD_PER_COUNT, 4.0 * RAD_PER_COUNT)
    """Error range over which that push ramps from 0 to full."""
    stall_v_rest: float = 0.05
    """Setpoint speed (rad/s) at which that push has faded out."""
    breakaway: BreakawayConfig | None = None
    """The breakaway ramp for stalled axes at rest (``control.breakaway``); None: off."""
    delay: DelayConfig | None = DelayConfig()
    """Gains scheduled on the measured transport delay (``control.delay``); None: off."""
    board_loop: bool = False
    """Classic CAN: the boards run the P and D terms (``control.board_loop``): the gains'
    kp, kd and tf are written to them at enable, the commands carry references."""

    @classmethod
    def classic(cls) -> ControllerConfig:
        """The law for classic CAN: the board loop (:data:`BOARD_LOOP_GAINS`; the host's
        integrator and feed-forward, no gap take-up, no delay schedule: the P and D terms
        act 1 ms after the boards' own readings whatever the bus does; at rest near the
        setpoint the host's law sees the averaged reading, :data:`BOARD_LOOP_HOLD`)."""
        return cls(gains=BOARD_LOOP_GAINS, backlash=BacklashParams(), delay=None,
                   board_loop=True, breakaway=BOARD_LOOP_HOLD)

    @classmethod
    def classic_host(cls) -> ControllerConfig:
        """The host-side law for classic CAN's 3 ms cycle: :data:`CLASSIC_GAINS`, no gap take-up
        (its kick at reversal is what a delayed, low-gain loop cannot absorb), and 1.5x
        the Coulomb force pushed towards errors past 1.5..4 counts while the setpoint
        rests (kp 30 alone stalls 5..17 counts short: docs/control.md, "Classic CAN"),
        and the breakaway ramp for the last counts at rest (``control.breakaway``); gains
        and stall push scheduled on the measured transport delay (:data:`CLASSIC_DELAY`)."""
        return cls(gains=CLASSIC_GAINS, backlash=BacklashParams(), stall_scale=1.5,
                   breakaway=BreakawayConfig(), delay=CLASSIC_DELAY)

    @classmethod
    def plain(cls, gains: PIDGains = DEFAULT_GAINS) -> ControllerConfig:
        """Plain PID with the same gains: no feed-forward, no compensation.

        What a user of simple-pid gets: derivative on measurement only (no
        setpoint velocity), no integrator dead band, no friction, inertia or
        backlash terms. The derivative filter and back-calculation stay, so
        the comparison isolates the compensation.
        """
        return cls(
            gains=gains.with_(vel_weight=0.0, i_deadband=0.0),
            backlash=BacklashParams(),
            friction_scale=0.0,
            inertia_scale=0.0,
            use_motor_encoder=False,
            d_on_motor=False,
            fusion_tau_s=0.0,
            delay=None,
        )


class ControlOutput(NamedTuple):
    """One cycle's result for all axes (a named tuple: the compiled law's is built
    straight from its values, ~1.9 k instructions less than a dataclass's init)."""

    current_a: FloatArray
    """Motor current setpoints (A): what goes to the boards."""
    tension_n: FloatArray
    """The same command as differential cable tension (N)."""
    status: NDArray[np.uint8]
    """``AxisStatus`` bits per axis."""
    angle_rad: FloatArray
    """The joint angle the loop used (held where frozen)."""
    reference_counts: FloatArray | None = None
    """The board loop (``ControllerConfig.board_loop``): the joint-angle references in raw
    AS5040 counts; ``current_a`` is then the feed-forward, ``tension_n`` the estimate."""


class AxisController:
    """Per-axis joint-angle control of the whole module, one ``update`` per SYNC."""

    def __init__(
        self,
        cal: AxisCalibration | None = None,
        config: ControllerConfig | None = None,
        *,
        native: bool = True,
    ) -> None:
        """``native=False`` runs the numpy law alone (the kernel's reference)."""
        self.cal = (cal or AxisCalibration()).validated()
        self.config = config or ControllerConfig()
        n = self.cal.zero_offset_counts.shape[0]
        self.pid = PID(self.config.gains, n)
        self.gate = SampleGate(self.config.max_invalid, n)
        self.backlash = BacklashCompensator(self.cal.backlash_rad, self.config.backlash)
        self.supervisor = TensionSupervisor(self.cal, self.config.max_saturated_s)
        self.stuck = StuckDetector(n, self.config.stuck)
        bc = self.config.breakaway
        self.breakaway = None if bc is None else BreakawayRamp(n, bc)
        dc = self.config.delay
        self.delay = None if dc is None else DelaySchedule(dc)
        self._stall_scale = self.config.stall_scale
        self._lead_s = 0.0  # the board loop: how far its references lead (observe_delay)
        self.round_trip_s = 0.0
        """The link's round trip (a parameter read's, measured by ``ControlLoop.start``):
        the board loop's references lead by it too (the way up to the host and down)."""
        self._core = np.zeros(n)
        self._defl: FloatArray | None = None
        self._amp_per_n = 1.0 / self.cal.newton_per_amp
        self._zeros = np.zeros(n)
        # per cycle, constants of the calibration computed once (the same products: the
        # same bits): every axis' angle of each of the 1024 counts, looked up by integer
        # counts (counts_to_rad folds any integer to its count: c & 1023 gives the same)
        self._rad_of_count = counts_to_rad(
            np.arange(AS5040_COUNTS)[None, :], _column(self.cal)).ravel()
        self._count_base = np.arange(n) * AS5040_COUNTS
        self._count_mask = np.full(n, _COUNT_MASK)  # (a Python int operand: ~1.8 k more)
        self._friction = FrictionFeedforward(self.cal, self.config.friction_v_smooth,
                                             self.config.friction_scale)
        self._inertia_ff = self.config.inertia_scale * self.cal.inertia_n_s2_per_rad
        self._lo, self._hi = self.supervisor.lo, self.supervisor.hi
        bp = self.config.backlash
        self._backlash_on = bool(np.any(bp.k_gap_n_per_rad) or np.any(bp.preload_n))
        if self.config.board_loop and self._backlash_on:
            raise ValueError("the board loop takes no gap take-up (its feed-forward is the "
                             "law's output less the PID's part)")
        self._slew_inf = not np.isfinite(self.config.max_slew_n_per_s)
        self.kernel: LawKernel | None = None
        """The compiled common path (``control.kernel``); None: numpy only (FO_NO_JIT=1,
        no gcc, or a configuration it does not cover)."""
        if native and self._kernel_covers() and (lib := load()) is not None:
            self.kernel = LawKernel(self, lib)

    def _kernel_covers(self) -> bool:
        """Whether the configuration's law is the kernel's (per tick it also needs every
        sample valid, integer counts, a plain PID step and, with the breakaway ramp, its
        averages started: :meth:`update`)."""
        cfg = self.config
        return (cfg.fusion_tau_s == 0.0 and self._slew_inf
                and (cfg.friction_scale == 0.0 or self._friction._unit)
                and not self.backlash._preload_on and cfg.max_saturated_s >= 0.0)

    def angle_of(self, counts: NDArray[np.integer] | FloatArray) -> FloatArray:
        """``counts_to_rad(counts, cal)``: integer counts (0..1023, an AS5040 word's) looked
        up in the calibration's table (the same bits, ~2 us less), float ones (degraded
        mode's stand-ins) computed."""
        c = np.asarray(counts)
        if c.dtype.kind in "iu":
            kernel = self.kernel  # (compiled: ~6 k instructions less than numpy's three calls)
            got = None if kernel is None else kernel.angles(c)
            if got is not None:
                return got
            whole: NDArray[np.integer] = c
            return self._rad_of_count[self._count_base + (whole & self._count_mask)]
        return counts_to_rad(c, self.cal)

    def set_gains(self, gains: PIDGains) -> None:
        """Change gains without a bump in the output. The board loop
        (``ControllerConfig.board_loop``): kp, kd and tf are the boards' (written at enable),
        so a change of them is refused (ValueError, nothing changed); ki is the host's."""
        if self.config.board_loop:
            n = self._core.shape[0]
            now, new = self.pid.gains.broadcast(n), gains.broadcast(n)
            if not all(np.array_equal(getattr(now, k), getattr(new, k))
                       for k in ("kp", "kd", "tf")):
                raise ValueError("the board loop's kp, kd and tf are the boards' (written at "
                                 "enable): change them in the law's gains, not at run time")
        self.pid.set_gains(gains)

    def observe_delay(self, sync_to_send_s: float) -> None:
        """One tick's SYNC arrival -> commands sent (``control.delay``): reschedules the
        gains (bumpless) and the gap take-up when the transport delay moved them; the board
        loop's references lead by its average (``BOARD_LOOP_LEAD_WEIGHT``)."""
        if self.config.board_loop:
            self._lead_s += BOARD_LOOP_LEAD_WEIGHT * (sync_to_send_s - self._lead_s)
        if self.delay is None:
            return
        f = self.delay.observe(sync_to_send_s)
        if f is not None:
            cfg = self.config
            self.pid.set_gains(scheduled_gains(cfg.gains, self.delay.cfg, f))
            bp = cfg.backlash
            self.backlash.params = replace(bp, k_gap_n_per_rad=bp.k_gap_n_per_rad * f)
            self._stall_scale = cfg.stall_scale * f  # a stiffness too (classic CAN)

    def set_enabled(self, enabled: BoolArray) -> None:
        """Enable/disable axes; enabling is bumpless (continues from 0 N)."""
        self.pid.set_enabled(enabled, 0.0)

    def reset(self) -> None:
        """Forget the dynamic state (integrators, filters, timers), not latched faults.

        For a (re)start: the next ``update`` continues from 0 N without a derivative kick.
        """
        self.pid.reset()
        self.backlash.s_lag[:] = 0.0
        self.supervisor.saturated_s[:] = 0.0
        self.stuck.reset()
        if self.breakaway is not None:
            self.breakaway.reset()
        self._core[:] = 0.0
        self._defl = None

    def clear_faults(self, axes: BoolArray | None = None) -> None:
        """Clear latched axis faults; cleared axes restart with a fresh integrator."""
        mask = np.ones(self._core.shape, dtype=bool) if axes is None else np.asarray(axes, bool)
        was = (self.gate.faulted | self.stuck.stuck) & mask
        self.gate.clear(mask)
        self.stuck.clear(mask)
        self.pid.reset(was)

    def update(
        self,
        measured_counts: NDArray[np.integer] | FloatArray,
        valid_mask: BoolArray,
        motor_counts: NDArray[np.integer] | FloatArray | None,
        setpoint_rad: FloatArray,
        setpoint_vel: FloatArray,
        dt: float,
        setpoint_acc: FloatArray | None = None,
    ) -> ControlOutput:
        """One control cycle for all axes."""
        out = self._update(measured_counts, valid_mask, motor_counts, setpoint_rad,
                           setpoint_vel, dt, setpoint_acc)
        if not self.config.board_loop:
            return out
        return self._board_loop(out, setpoint_rad, setpoint_vel, setpoint_acc)

    def board_parameters(self) -> dict[str, FloatArray]:
        """The board loop's per-axis parameters (``control.board_loop``), by name."""
        return board_parameters(self.cal, self.config.gains, self._lo, self._hi)

    def _board_loop(self, out: ControlOutput, setpoint_rad: FloatArray,
                    setpoint_vel: FloatArray, setpoint_acc: FloatArray | None
                    ) -> ControlOutput:
        """``out`` (the law: the estimate) as the board loop's commands."""
        # the law's feed-forward (friction, inertia) is its output less the PID's part
        # (``_core``, kernel and numpy alike; no gap take-up in this configuration)
        ff = feedforward_n(self.pid.integral, out.tension_n - self._core, self.pid.gains,
                           setpoint_vel, self._lo, self._hi)
        faulted = self.gate.faulted | self.stuck.stuck
        if count_nonzero(faulted):
            ff = np.where(faulted, 0.0, ff)
        # a reference acts from when it lands, the SYNC's way up, the host's turn and the
        # way down after its setpoint's time: it leads by that (and stays in the joint
        # range, as the setpoint does)
        lim, lead = self.cal.joint_limit_rad, self._lead_s + self.round_trip_s
        reference = reference_counts(np.minimum(np.maximum(
            setpoint_rad + setpoint_vel * lead, -lim), lim), self.cal)
        return ControlOutput(ff * self._amp_per_n, out.tension_n, out.status, out.angle_rad,
                             reference)

    def _update(
        self,
        measured_counts: NDArray[np.integer] | FloatArray,
        valid_mask: BoolArray,
        motor_counts: NDArray[np.integer] | FloatArray | None,
        setpoint_rad: FloatArray,
        setpoint_vel: FloatArray,
        dt: float,
        setpoint_acc: FloatArray | None = None,
    ) -> ControlOutput:
        """The law (the host's own output, or the board loop's estimate)."""
        cal, cfg = self.cal, self.config
        counts = np.asarray(measured_counts)
        kernel = self.kernel
        if kernel is not None and counts.dtype.kind in "iu" and self.pid.plain_step(dt) \
                and count_nonzero(valid_mask) == counts.size \
                and (motor_counts is not None or not self._backlash_on) \
                and (self.breakaway is None or self.breakaway.started):
            # the common path, compiled (the same bits: ``control.kernel``); its
            # (current, tension, status, angle) straight into the tuple, no references
            return tuple.__new__(ControlOutput, (*kernel.update(
                counts, motor_counts if cfg.use_motor_encoder else None, setpoint_rad,
                setpoint_vel, setpoint_acc, dt), None))
        q, frozen = self.gate.update(self.angle_of(counts), valid_mask)
        stuck = self.stuck.stuck
        faulted = self.gate.faulted | stuck if count_nonzero(stuck) else self.gate.faulted
        ff = self._zeros
        if cfg.friction_scale != 0.0:
            ff = self._friction(setpoint_vel)
        if setpoint_acc is not None and cfg.inertia_scale != 0.0:
            ff = ff + self._inertia_ff * setpoint_acc
        if self._stall_scale != 0.0:
            lo_e, hi_e = cfg.stall_band_rad
            ff = ff + stall_compensation(  # the kp in force (delay schedule, set_gains)
                setpoint_rad - q, setpoint_vel, cal, self.pid.gains.kp, e_lo=lo_e, e_hi=hi_e,
                v_rest=cfg.stall_v_rest, scale=self._stall_scale,
            )
        qm = None
        if cfg.use_motor_encoder and motor_counts is not None:
            qm = motor_counts_to_rad(motor_counts, cal)
        q_loop = q
        if qm is not None and cfg.fusion_tau_s > 0.0:
            d = qm - q
            if self._defl is None:
                self._defl = d
            else:
                a = 1.0 - np.exp(-dt / cfg.fusion_tau_s)  # exact for any dt
                self._defl = np.where(frozen, self._defl, self._defl + a * (d - self._defl))
            q_loop = qm - self._defl
        if self.breakaway is not None:  # classic CAN: the last counts at rest
            ff = ff + self.breakaway.update(
                setpoint_rad - q, self.pid.vel_f, self._core, setpoint_vel, frozen, cal, dt)
            q_loop = self.breakaway.loop_angle(q_loop, setpoint_rad)
        bl = self._zeros
        if self._backlash_on:
            bl = self.backlash.update(self._core + ff, q, qm, setpoint_vel, dt)
        sup = self.supervisor
        held = faulted if self.gate.all_valid else frozen | faulted
        u = self.pid.update(
            setpoint_rad,
            q_loop,
            dt,
            setpoint_vel=setpoint_vel,
            feedforward=ff + bl,
            lo=self._lo,
            hi=self._hi,
            freeze=held,
            rate_source=qm if cfg.d_on_motor else None,
            max_step=None if self._slew_inf else cfg.max_slew_n_per_s * dt,
        )
        any_faulted = count_nonzero(faulted)
        if any_faulted:
            u = np.where(faulted, 0.0, u)
        u = sup.apply(u, dt)
        self._core = u - bl - ff
        if qm is not None and cfg.stuck is not None and self.stuck.due(dt):
            stuck = self.stuck.judge(qm, u, setpoint_rad - q, ~held)
        # count_nonzero (numpy's C count, control.counting): ndarray.any() costs ~10 times more
        if (count_nonzero(frozen) or any_faulted or count_nonzero(sup.saturated)
                or count_nonzero(stuck)):
            status = (
                frozen * _FROZEN
                + faulted * _FAULTED
                + sup.saturated * _SATURATED
                + sup.saturated_long * _SATURATED_LONG
                + stuck * _STUCK
            ).astype(np.uint8)
        else:  # all OK: skip the arithmetic (saturated_long implies saturated)
            status = np.zeros(self._core.shape, dtype=np.uint8)
        # == tension_to_current(u, cal), with the constant cached
        return ControlOutput(u * self._amp_per_n, u, status, q)



__all__ = [
    "BOARD_LOOP_GAINS",
    "BOARD_LOOP_HOLD",
    "CLASSIC_GAINS",
    "DEFAULT_GAINS",
    "N_AXES",
    "AxisController",
    "AxisStatus",
    "ControlOutput",
    "ControllerConfig",
]
