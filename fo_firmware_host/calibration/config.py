"""What a calibration run is configured with, and what it talks to: the procedure's
settings (:class:`ProcedureConfig`), one cycle's sample (:class:`Row`) and the
module interface (:class:`ModuleIO`) the steps are written against
(docs/calibration.md)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.calibration.record import Trace
from fo_firmware_host.control.axis_model import AxisCalibration

FloatArray = NDArray[np.float64]

_NOMINAL = AxisCalibration()
NOMINAL_NEWTON_PER_AMP = float(_NOMINAL.newton_per_amp[0])
NOMINAL_COUNTS_PER_RAD = float(_NOMINAL.motor_counts_per_rad[0])
NOMINAL_STIFFNESS = 150.0
"""Loop stiffness (N/rad) of the nominal cable, where the probe gave none."""


# ----------------------------------------------------------------------------- interface
@dataclass(frozen=True, eq=False)
class Row:
    """One cycle's feedback, all axes: what a current law sees."""

    t: float
    words: NDArray[np.uint16]
    motor_counts: NDArray[np.int64]
    current_a: FloatArray


CurrentLaw = Callable[[float, Row], FloatArray | None]
"""``law(t, row)``: currents (A) for the driven axes this cycle, or None to end the drive.

``t`` is module time since the drive started; ``row`` the latest feedback."""


class ModuleIO(Protocol):
    """What the procedure needs from a motor module (link session or emulator)."""

    @property
    def n_axes(self) -> int:
        """Axes of the module."""
        ...

    @property
    def dt(self) -> float:
        """Cycle period (s)."""
        ...

    @property
    def axes_per_board(self) -> int:
        """Axes each board drives (board ``n`` drives axes ``(n - 1) k .. n k - 1``)."""
        ...

    async def board_serials(self) -> list[tuple[int, int]]:
        """(node, serial number) of every board."""
        ...

    async def read_samples(self, n: int) -> Trace:
        """``n`` cycles with every motor at 0 A (motor counts unwrapped, int64)."""
        ...

    async def drive(self, axes: Sequence[int], law: CurrentLaw, seconds: float) -> Trace:
        """Run ``law`` on ``axes`` (others at 0 A) for at most ``seconds``; all columns recorded."""
        ...

    async def stop_all(self) -> None:
        """Every motor to 0 A at once."""
        ...


# ----------------------------------------------------------------------------- config
#: (kp N/rad, kd N s/rad, friction feedforward share) of the sweep servo on classic CAN.
#: On the motor angle, the motor's own mass (~2.2 g joint-referred) sets how much gain a
#: delayed loop takes: with a 3 ms cycle and 2..5 ms from sample to motor a free motor
#: (crossing the backlash) under kp 40, kd 0.3 oscillates, growing 3..14 % a cycle (the
#: serial gains, kp 120, 27..36 %); kp 15, kd 0.2 decays up to 4.5 ms (a linear model of
#: the motor mass and the delay; the gearbox friction damps the rest). So soft a servo
#: lags the sliding friction by F / kp (0.2 rad for 3 N): 80 % of the zero step's sliding
#: force is fed forward in the reference's direction, and the P term holds the rest.
CLASSIC_SERVO = (15.0, 0.2, 0.8)
#: The pushes' overspeed gain on classic CAN (N s/rad): the default 2.0 is a velocity loop
#: of ~900 rad/s on the ~2.2 g motor; with the 9 ms speed window of a 3 ms cycle and a
#: command acting two SYNCs late (real time over slcan) it banged 0..3 N at ~40 Hz, so a
#: push never stalled on its stop (no stiffness probe, "joint still moving") and its
#: sliding force, the sweep's feedforward, read 30-45 % low. 0.3 keeps the loop calm
#: (a linear model of the motor mass and the delay) and the integrator does the rest.
CLASSIC_PUSH_OVERSPEED = 0.3
#: verify's hold per setpoint on classic CAN (s): its law settles in 0.2..0.5 s.
CLASSIC_VERIFY_HOLD_S = 0.5
#: (kp N/rad, kd N s/rad, ki N/(rad s)) of verify's hold on classic CAN: the classic law's
#: gains (30, 0.4, 400) are tuned for commands acting ~2 ms after the sample; behind an
#: adapter that adds a few ms (lockstep ``faults=delay.down=0.0035``: the commands land two
#: and three SYNCs after their sample) they and the stall push limit-cycled at ~12 Hz
#: +-2..7 deg on 9 of 24 axes (seeds 5, 6). Softer gains keep ``kd * delay`` near the
#: tuning's, and verify's law has no stall push (``Hold``): 1 or 0 axes failed per seed.
CLASSIC_VERIFY_GAINS = (20.0, 0.3, 300.0)
#: verify's gross-error tolerance on classic CAN (rad, 3 deg; 2 deg elsewhere). Over slcan
#: in real time that law hunts +-1..2 deg about a hold on the axes of 2.5..3 N Coulomb
#: friction (stick-slip: the quarter-hold means of one run's five such axes swung -2.6..+1.7
#: deg inside the judged half), so the judged mean fell anywhere in 1.1..2.6 deg run to run
#: (`fo demo --link can`, seed 1: 1 and 3 of 24 axes over 2 deg in two runs of three, on
#: b1d99a5 too). The check is for a wrong sign, a runaway or a limit cycle of several deg,
#: not the law's accuracy (docs/control.md, "Classic CAN").
CLASSIC_VERIFY_TOLERANCE_RAD = math.radians(3.0)


@dataclass(frozen=True)
class ProcedureConfig:
    """Settings of a calibration run (recorded with it)."""

    current_limit_a: float = 0.35
    """Hard clip of every command (A); 0.35 A is ~6.7 N, over the worst breakaway."""
    axes_at_once: int = 1
    """Axes driven together (1 = one at a time)."""
    check_samples: int = 200
    zero_method: str = "stops"
    """"stops" (automatic) or "jig" (FO on the flat jig, technician confirms)."""
    stop_angle_rad: float = 0.436
    push_speed_rad_s: float = 2.0
    """Joint-referred motor speed of the pushes to the stops."""
    push_rate_n_s: float = 40.0
    """How fast a push's force grows while the axis does not move (N/s)."""
    push_overspeed_n_s_per_rad: float = 2.0
    """Force a push takes off per rad/s the motor runs above its speed (N s/rad): what
    keeps a joint that breaks free from racing into the stop."""
    probe_force_n: tuple[float, float] = (1.0, 4.4)
    """Stiffness probe on each stop (zero step): the force is swept between these
    levels (N) with the joint pinned on the stop; both cables stay taut below
    ``2 T0`` (>= 5.1 N for the module's pretension), so the slope is the loop
    stiffness the sweeps' windup needs."""
    probe_rate_n_s: float = 30.0
    """How fast the probe's force changes (N/s): slow against the ~40 Hz motor mode."""
    probe_cycles: int = 1
    """Up-and-down ramps of the probe per stop (0: no probe)."""
    stop_compliance_rad_per_n: float = 1.2e-4
    """Give of a stop under the probe (joint rad per N of drum tension), in series
    with the cable: the design's 50 N m/rad stop at the 6 mm joint pulley."""
    direction_move_rad: float = 0.15
    """A direction push ends once the joint moved 5 counts, or the motor this far
    (joint-referred; more than the largest backlash, so a joint that does not follow
    is a fault)."""
    sweep_amplitude_rad: float = 0.15
    """Motor-side amplitude of the sweeps when the axis' friction is not known."""
    sweep_joint_travel_rad: float = 0.08
    """Joint travel wanted each way of the centre once the motor has taken up the
    lost motion: the motor amplitude is this plus ``sweep_lost_motion_rad`` plus
    the friction's windup and servo lag (``F (1/K + 1/kp)``, from the stop pushes'
    sliding force and the probe's stiffness), so a high-friction, wide-gap axis is
    swept as far as a light one."""
    sweep_lost_motion_rad: float = 0.035
    """Allowance for half the widest backlash (4 deg)."""
    sweep_amplitude_max_rad: float = 0.25
    sweep_speeds_rad_s: tuple[float, ...] = (0.5, 1.0)
    servo_kp_n_per_rad: float = 120.0
    servo_kd_n_s_per_rad: float = 0.6
    servo_friction_ff: float = 0.0
    """Share of the axis' sliding force (zero step) the sweep servo adds ahead of its
    reference's motion, so a servo soft enough for a slow, delayed link still tracks."""
    verify_step_rad: float = 0.1
    verify_hold_s: float = 0.15
    verify_tolerance_rad: float = 0.035
    """A gross-error check (wrong sign, runaway, limit cycle), not the loop's accuracy."""
    verify_gains: tuple[float, float, float] = (150.0, 1.0, 800.0)
    """(kp N/rad, kd N s/rad, ki N/(rad s)) of the control core during verify: softer
    than its defaults, which limit-cycle with one cycle of transport delay."""
    classic_can: bool = False
    """The link is classic CAN: verify runs ``ControllerConfig.classic_host()`` without its stall
    push (set by :meth:`for_classic_can`)."""
    newton_per_amp: float = NOMINAL_NEWTON_PER_AMP
    nominal_counts_per_rad: float = NOMINAL_COUNTS_PER_RAD

    def for_classic_can(self) -> ProcedureConfig:
        """The servo and verify gains for classic CAN's 3 ms cycle, whose commands act ~2 ms
        after the sample (docs/control.md, "Classic CAN"): the defaults limit-cycle there."""
        kp, kd, ff = CLASSIC_SERVO
        return replace(self, servo_kp_n_per_rad=kp, servo_kd_n_s_per_rad=kd, servo_friction_ff=ff,
                       verify_gains=CLASSIC_VERIFY_GAINS,
                       verify_tolerance_rad=CLASSIC_VERIFY_TOLERANCE_RAD,
                       verify_hold_s=CLASSIC_VERIFY_HOLD_S, classic_can=True,
                       push_overspeed_n_s_per_rad=CLASSIC_PUSH_OVERSPEED)

    def to_json(self) -> dict[str, Any]:
        """Plain values, for the recording index."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> ProcedureConfig:
        """Inverse of ``to_json`` (unknown keys ignored)."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):
            if f.name in doc:
                v = doc[f.name]
                kwargs[f.name] = tuple(v) if isinstance(v, list) else v
        return cls(**kwargs)
