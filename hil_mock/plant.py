"""Physics of N Bowden-cable axes (motor, gearbox, pull-pull cable loop, joint, encoders).

How it works
------------
Every axis is two bodies in cable coordinates (metres of cable):
``u`` = cable at the motor drum (motor shaft angle * r_drum / gear ratio, minus any
cable slip on the drum) and
``z`` = cable at the joint pulley (joint angle * r_joint). Pure numpy over the axes;
no I/O, no clock: ``step(current_cmd, dt)`` advances the simulated time by ``dt``.

* Current loop: first order with the board's bandwidth towards the command, clipped
  to the current limit and to what the supply can drive against the back-EMF:
  ``di/dt = 2 pi f_bw (clip(i_cmd, (-V - k_t w)/R, (V - k_t w)/R) - i)`` (exact
  exponential update per substep).
* Motor: ``M_m du'' = (k_t/G) i - dT - c_m du' - F_gear sign(du')`` with
  ``G = r_drum/N``, ``M_m = J_rotor/G^2``; the gearbox Coulomb term is a velocity-level
  (stick exactly at rest) friction.
* Cable loop: stretch ``x = u - z``; backlash is a dead zone of half-width
  ``b r_j / 2`` (``xe = x - clip(x, -b r_j/2, b r_j/2)``); each cable carries
  ``T_A = max(0, T0 + k xe)``, ``T_B = max(0, T0 - k xe)`` plus a stretch-rate damping
  ``c_c`` while out of the dead zone. Net tension at the drum ``dT = T_A - T_B + F_d``.
* Sheath friction, capstan law ``T_out = T_in exp(-mu theta)``, lumped at the joint
  end: moving ``+`` the joint gets ``F+ = T_A e^-s - T_B e^s``, moving ``-`` it gets
  ``F- = T_A e^s - T_B e^-s`` (``s = mu theta = -ln(1 - friction_frac)``; at rest
  ``s`` is ``stiction_ratio`` times larger). Velocity-level Coulomb (time-stepping
  Karnopp): the joint stays exactly at rest while the force needed to hold it lies in
  ``[F+, F-]`` (static); otherwise it slides with the kinetic force. Hence the
  friction grows with tension (pretension and load), and stick-slip is real.
  Viscous sheath and bearing drag act on ``z'``.
* Joint: ``M_j dz'' = F_cable - c_z dz' + tau_ext/r_j - F_stop``, ``M_j = J/r_j^2``;
  hard stops at ``|q| = joint_limit`` are stiff spring-dampers treated by backward
  Euler, engaged when the step would end beyond the stop, so their stiffness never
  limits the step and a collision never gains energy.
* Integrator: semi-implicit (symplectic) Euler with ``ceil(dt/h_max)`` substeps, where
  ``h_max`` keeps ``omega_cable h <= 0.65`` for the stiffest axis (stability needs < 2;
  the cable mode's frequency is then 1.8 % high) and the explicit damping small: one
  substep per 1 ms for the defaults, more for stiffer files, stable for any ``dt``. It
  conserves ``discrete_energy()`` exactly for a lossless linear cable (no drift).
* Read-outs at the sampling instant (``sample()``): AS5040 word (10 bit, mounting
  offset, direction, 0.12 deg rms transition noise, status bits from the field
  strength, even parity), incremental motor encoder counts, and the measured motor
  current (noise, ADC quantisation).

Plant faults (``magnet_loss``, ``parity_errors``, ``stuck_motor``, ``cable_slip``) are
methods; each is recorded in ``fault_log`` and passed to ``on_fault`` if set.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hil_mock import plant_native
from hil_mock.plant_params import PlantParams
from protocol.as5040 import encode_words, valid_of

FloatArray = NDArray[np.float64]
Axes = int | Sequence[int] | None

COUNTS_PER_REV = 1024
# parity of the 10 angle bits once shifted into bits 15..6 (bit 0 of the word)
_PARITY10 = (np.bitwise_count(np.arange(COUNTS_PER_REV, dtype=np.uint16)) & 1).astype(np.uint16)
# angle part of the word by count: bits 15..6 and their parity in bit 0 (XOR the status in)
_ANGLE_WORD = (np.arange(COUNTS_PER_REV, dtype=np.uint16) << np.uint16(6)) | _PARITY10
_CPR_JOINT = COUNTS_PER_REV / (2.0 * math.pi)
_OMEGA_H_MAX = 0.65  # max omega*h of the cable mode per substep (stability limit is 2)

# AS5040 field strength bands [mT] (data sheet: in range 45..75 mT). Our simplified,
# static reading of the MagINC/MagDEC indicator: weak -> MagDEC, strong -> MagINC,
# far out of range -> both (and LIN); nearly no magnet -> COF too (angle invalid).
FIELD_OK_LO, FIELD_OK_HI = 45.0, 75.0
FIELD_RED_LO, FIELD_RED_HI = 25.0, 135.0
FIELD_COF_LO = 10.0


@dataclass(frozen=True)
class FaultEvent:
    """One plant-level fault injected (or cleared) at simulated time ``t``."""

    t: float
    kind: str
    axes: tuple[int, ...]
    detail: dict[str, float] = field(default_factory=dict)


class Sample(NamedTuple):
    """What a board reads on SYNC: per axis AS5040 word, motor counts, motor current.

    Two summaries the compiled read-out gives for free (None where it was not used):
    ``words_valid``, whether every word is a valid AS5040 reading
    (``protocol.as5040.is_valid``), and ``peak_current_A``, the largest ``|current_A|``
    (NaN if a reading is).
    """

    as5040_word: NDArray[np.uint16]
    motor_counts: NDArray[np.int64]
    current_A: FloatArray
    words_valid: bool | None = None
    peak_current_A: float | None = None


class Plant:
    """N axes of motor + Bowden cable + joint + encoders, stepped with a given ``dt``."""

    def __init__(
        self,
        params: PlantParams,
        seed: int = 0,
        on_fault: Callable[[FaultEvent], None] | None = None,
        *,
        native: bool = True,
    ) -> None:
        """``native``: step with the compiled kernel where it can be had
        (:mod:`hil_mock.plant_native`; the same results as numpy, faster)."""
        p = params
        self.params = p
        self.n_axes = p.n_axes
        self.on_fault = on_fault
        self.fault_log: list[FaultEvent] = []
        self._seed = seed

        # cable-coordinate constants
        self._G = p.capstan_radius / p.gear_ratio  # m of cable per motor rad
        self._Mm = p.rotor_inertia / self._G**2
        self._kF = p.kt / self._G
        self._cm = p.motor_viscous / self._G**2
        self._Fgear = p.gear_friction / p.capstan_radius
        self._rj = p.joint_radius
        self._Mj = p.joint_inertia / p.joint_radius**2
        self._cz = p.sheath_viscous + p.joint_damping / p.joint_radius**2
        self._Kstop = p.stop_stiffness / p.joint_radius**2
        self._Cstop = p.stop_damping / p.joint_radius**2
        self._zlim = p.joint_limit * p.joint_radius
        self._hb = 0.5 * p.backlash * p.joint_radius
        s_k = -np.log1p(-p.friction_frac)
        self._ek = np.exp(s_k)
        self._es = np.exp(s_k * p.stiction_ratio)
        self._k = p.cable_stiffness
        self._T0 = p.pretension
        self._cc = p.cable_damping
        self._sigma_counts = p.enc_noise * _CPR_JOINT
        self._motor_cpr_per_m = p.motor_cpr / (2.0 * math.pi) / self._G
        self._enc_offset = p.enc_offset
        self._enc_gain = p.enc_direction * _CPR_JOINT / p.joint_radius
        self._inoise = p.current_noise
        self._has_lsb = p.current_lsb > 0.0
        self._all_lsb = bool(self._has_lsb.all())
        self._lsb = p.current_lsb
        self._inv_lsb = 1.0 / np.where(self._has_lsb, p.current_lsb, 1.0)

        # fast path: the supply clamp only matters when a motor runs faster than where
        # its headroom falls below the current limit
        w_fast = (p.supply_v - p.resistance * p.current_limit) / p.kt
        self._vfast = 0.9 * np.maximum(w_fast, 0.0) * self._G
        inv_m = 1.0 / self._Mm + 1.0 / self._Mj
        omega = np.sqrt(2.0 * self._k * inv_m)
        damp = (2.0 * self._cc + self._cm + self._cz) * inv_m  # explicit damping rate
        h_damp = 0.5 / np.maximum(damp, 1e-12)
        self.h_max = float(min(np.min(_OMEGA_H_MAX / omega), np.min(h_damp)))
        self._h_cache: tuple[float, tuple[FloatArray, ...]] | None = None
        self._limit = p.current_limit
        self._neg_limit = -p.current_limit
        # the two cables of every axis as the rows of (2, n) arrays: row 0 cable A (stretch
        # x = u - z), row 1 cable B (stretch -x); the dead zone is symmetric, so row 1's
        # numbers are exactly row 0's negated and one numpy call serves both cables
        n = self.n_axes
        self._hb2 = np.stack([self._hb, self._hb])
        self._nhb2 = -self._hb2
        self._k2 = np.stack([self._k, self._k])
        self._T02 = np.stack([self._T0, self._T0])
        self._zero2 = np.zeros((2, n))
        self._zero = np.zeros(n)
        self._cc2 = 2.0 * self._cc
        self._x2 = np.empty((2, n))  # scratch: stretch of cable A, of cable B
        self._t2 = np.empty((2, n))  # scratch: tensions T_A, T_B
        self._w2 = np.empty((2, n))  # scratch: friction band, upper and lower bound
        self._w2b = np.empty((2, n))
        # the dynamic state, one block (rows: plant_native.STATE_ROWS) the compiled kernel
        # steps in place; _i, _u, _vu, _z, _vz are views of its rows. The compiled functions
        # hold the addresses of these arrays and of _cmd, _free, _fext, _slip, _u0 and
        # _status_word: write them in place (``a[...] = v``), never rebind them
        self._state = np.zeros((len(plant_native.STATE_ROWS), n))
        self._i, self._u, self._vu, self._z, self._vz = self._state
        self._cmd = np.zeros(n)  # the kernel's copy of the commanded currents
        self._fext = np.zeros(n)
        self._free = np.ones(n)  # 0.0 where the motor is stuck
        compiled = plant_native.load() if native else None
        self._kernel: plant_native.Kernel | None = compiled.step if compiled else None
        self._sampler: plant_native.Sampler | None = compiled.sample if compiled else None
        self._readout: plant_native.Readout | None = compiled.readout if compiled else None
        arguments = compiled.arguments if compiled else plant_native.extension_arguments
        self._arguments = arguments
        self._slip = np.zeros(n)  # cable slipped on the drum [m]: drum = u + slip
        self._u0 = np.zeros(n)  # incremental motor encoder zero
        self._status_word = np.zeros(n, dtype=np.uint16)  # AS5040 status bits + parity
        sensors = (self._enc_offset, self._enc_gain, self._sigma_counts, self._inoise,
                   self._inv_lsb, self._lsb, self._motor_cpr_per_m)
        assert len(sensors) == len(plant_native.SENSOR_ROWS)
        self._sensors = np.ascontiguousarray(np.stack(np.broadcast_arrays(*sensors)),
                                             dtype=np.float64)
        self._noise = np.empty(2 * n)
        self._out_words = np.empty(n, dtype=np.uint16)
        self._out_counts = np.empty(n, dtype=np.int64)
        self._out_current = np.empty(n)
        self._out_peak = np.empty(1)
        self._sample_args = arguments(
            n, self._sensors, self._state, self._slip, self._u0, self._status_word,
            _ANGLE_WORD, self._noise, self._out_words, self._out_counts, self._out_current,
            self._out_peak)
        #: the kernel's constant table for the last step length and its whole argument list
        #: (the state, command, free and external-force arrays are never reallocated)
        self._kernel_h: tuple[float, int, FloatArray, tuple[Any, ...]] | None = None
        #: the bytes of an all-False mask over the axes (masks are tested by bytes)
        self._no_axis = bytes(self.n_axes)
        self._h_last = self.h_max
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Power-on state: at rest at ``initial_angle``, cable centred, no faults, t = 0."""
        n = self.n_axes
        p = self.params
        self.t = 0.0
        self._rng = np.random.default_rng(self._seed)
        self._state[:] = 0.0
        self._z[:] = p.initial_angle * self._rj
        self._u[:] = self._z
        self._slip[:] = 0.0
        self._u0[:] = self._u
        self._fext[:] = 0.0
        self._free[:] = 1.0
        self._field = p.field_mT.copy()
        self._parity_p = np.zeros(n)
        self._any_parity = False
        self._refresh_status()
        self.fault_log.clear()

    def _vec(self, value: ArrayLike) -> FloatArray:
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            return np.full(self.n_axes, float(arr))
        if arr.shape != (self.n_axes,):
            raise ValueError(f"expected {self.n_axes} values, got shape {arr.shape}")
        return arr

    def _constants(self, h: float) -> tuple[FloatArray, ...]:
        """Per-substep coefficient arrays for step length ``h`` (cached), in the order
        ``step`` unpacks them."""
        if self._h_cache is not None and self._h_cache[0] == h:
            return self._h_cache[1]
        p = self.params
        a_h = 2.0 * math.pi * p.current_bw * h
        alpha = -np.expm1(-a_h)  # exact first-order update over h
        g_m = h / self._Mm
        g_j = h / self._Mj
        ek, es = self._ek, self._es
        fg = g_m * self._Fgear
        # friction widths per N of T_A / T_B, as velocity impulses
        k1, k2 = g_j * (1.0 - 1.0 / ek), g_j * (ek - 1.0)
        s1, s2 = g_j * (1.0 - 1.0 / es), g_j * (es - 1.0)
        c: tuple[FloatArray, ...] = (
            1.0 - alpha,  # keep_i
            alpha / a_h,  # avg_i: mean of the exponential over the substep
            p.kt / (self._G * p.resistance),  # emf_r
            p.supply_v / p.resistance,  # vs_r
            g_m * self._kF,  # gkF
            g_m,
            1.0 - g_m * self._cm,  # keep_vu
            fg,
            -fg,  # negated once here, not in every substep
            g_j,
            1.0 - g_j * self._cz,  # keep_vz
            g_j * self._Kstop,  # gK
            1.0 / (1.0 + g_j * (self._Cstop + h * self._Kstop)),  # inv_den
            # friction bands as rows (upper, lower) = T * (a) + T[::-1] * (b): upper =
            # T_A k1 + T_B k2, lower = -(T_A k2 + T_B k1) (kinetic; s1, s2 static)
            np.stack([k1, -k1]), np.stack([k2, -k2]),
            np.stack([s1, -s1]), np.stack([s2, -s2]),
            np.full(self.n_axes, h),  # h as an array: a Python float operand costs more
        )
        self._h_cache = (h, c)
        return c

    # ------------------------------------------------------------------ dynamics
    def step(self, current_cmd_A: ArrayLike, dt: float) -> None:
        """Advance by ``dt`` seconds with the commanded motor currents held constant."""
        if not dt > 0.0:
            raise ValueError("dt must be > 0")
        cmd = current_cmd_A if type(current_cmd_A) is np.ndarray and current_cmd_A.shape == (
            self.n_axes,) else self._vec(current_cmd_A)
        n_sub = max(1, math.ceil(dt / self.h_max - 1e-9))
        h = dt / n_sub
        if self._kernel is not None:
            np.copyto(self._cmd, cmd)
            self._kernel(*self._kernel_arguments(n_sub, h))
        else:
            self._numpy_step(cmd, n_sub, h)
        self._h_last = h
        self.t += dt

    def _kernel_arguments(self, n_sub: int, h: float) -> tuple[Any, ...]:
        """The compiled kernel's arguments for ``n_sub`` substeps of ``h``: its constant
        table for ``h`` and the ctypes objects (cached for the last ``h`` and ``n_sub``)."""
        cached = self._kernel_h
        if cached is not None and cached[0] == h:
            if cached[1] == n_sub:
                return cached[3]
            table = cached[2]
        else:
            (keep_i, avg_i, emf_r, vs_r, gkF, g_m, keep_vu, fg, _, g_j, keep_vz, gK, inv_den,
             kin_a, kin_b, sta_a, sta_b, _) = self._constants(h)
            rows = (keep_i, avg_i, emf_r, vs_r, gkF, g_m, keep_vu, fg, g_j, keep_vz, gK,
                    inv_den, kin_a[0], kin_b[0], sta_a[0], sta_b[0], self._hb, self._k,
                    self._T0, self._cc2, self._zlim, self._vfast, self._limit)
            assert len(rows) == len(plant_native.CONSTANT_ROWS)
            table = np.ascontiguousarray(np.stack(np.broadcast_arrays(*rows)),
                                         dtype=np.float64)
        arguments = self._arguments(self.n_axes, n_sub, h, table, self._state,
                                           self._cmd, self._free, self._fext)
        self._kernel_h = (h, n_sub, table, arguments)  # the table is kept alive with them
        return arguments

    def _numpy_step(self, cmd: FloatArray, n_sub: int, h: float) -> None:
        """The substeps in numpy (where the compiled kernel is not available)."""
        # every numpy call costs ~0.5 us on 24 axes, a reduction like ``mask.any()`` ~2 us;
        # so masks are tested through their bytes and the constants come from one tuple
        cmd = np.minimum(np.maximum(cmd, self._neg_limit), self._limit)
        (keep_i, avg_i, emf_r, vs_r, gkF, g_m, keep_vu, fg, nfg, g_j, keep_vz, gK, inv_den,
         kin_a, kin_b, sta_a, sta_b, hs) = self._constants(h)
        hb2, nhb2, k2, T02, zero2, zero = (self._hb2, self._nhb2, self._k2, self._T02,
                                           self._zero2, self._zero)
        cc2, zl, nzl, free, fast = self._cc2, self._zlim, -self._zlim, self._free, self._vfast
        x2, t2, w2, w2b = self._x2, self._t2, self._w2, self._w2b
        x_a, x_b, ta, tb, t_rev, w_hi, w_lo = x2[0], x2[1], t2[0], t2[1], t2[::-1], w2[0], w2[1]
        gfext = g_j * self._fext
        none = self._no_axis
        maximum, minimum, absolute, where = np.maximum, np.minimum, np.abs, np.where
        subtract, multiply, add = np.subtract, np.multiply, np.add
        i, u, vu, z, vz = self._i, self._u, self._vu, self._z, self._vz
        for _ in range(n_sub):
            # current loop; the supply clamps it against the back-EMF only at high speed
            tgt = cmd
            if (absolute(vu) >= fast).tobytes() != none:  # >=: fast is 0 for a weak supply
                e = vu * emf_r
                tgt = minimum(maximum(cmd, -vs_r - e), vs_r - e)
            di = i - tgt
            i_mean = tgt + di * avg_i
            i = tgt + di * keep_i
            # cable loop (u: cable at the drum): dead zone, pretension, slack, damping; both
            # cables at once (rows: stretch x = u - z of cable A, -x of cable B)
            subtract(u, z, x_a)
            subtract(z, u, x_b)
            xe2 = x2 - minimum(maximum(x2, nhb2), hb2)
            maximum(T02 + k2 * xe2, zero2, out=t2)
            dtn = ta - tb + (cc2 * (vu - vz)) * (xe2[0] != zero)
            # motor side, gearbox Coulomb friction at velocity level
            au = vu * keep_vu + gkF * i_mean - g_m * dtn
            vu = (au - minimum(maximum(au, nfg), fg)) * free
            # joint side: trial velocity without sheath friction; a hard stop is engaged
            # when the step would end beyond it (backward Euler in position and speed)
            v0 = vz * keep_vz + gfext + g_j * dtn
            hit = None
            if (absolute(z) + hs * absolute(v0) > zl).tobytes() != none:  # may end past a stop
                zp = z + hs * v0
                over = np.sign(zp - minimum(maximum(zp, nzl), zl))
                hit = over != 0.0
                v0 = v0 - gK * (z - over * zl) * hit
            # capstan friction: kinetic band [lower, upper], static band while at rest
            add(multiply(t2, kin_a, w2), multiply(t_rev, kin_b, w2b), w2)
            vk = v0 - minimum(maximum(v0, w_lo), w_hi)
            rest = vz == zero
            if rest.tobytes() != none:
                add(multiply(t2, sta_a, w2), multiply(t_rev, sta_b, w2b), w2)
                np.copyto(vk, 0.0, where=rest & (v0 <= w_hi) & (v0 >= w_lo))
            vz = vk if hit is None else where(hit, vk * inv_den, vk)
            u = u + hs * vu
            z = z + hs * vz
        self._state[...] = (i, u, vu, z, vz)

    def set_state(
        self,
        joint_angle: ArrayLike | None = None,
        joint_velocity: ArrayLike | None = None,
        drum_angle_at_joint: ArrayLike | None = None,
        motor_velocity: ArrayLike | None = None,
        current: ArrayLike | None = None,
    ) -> None:
        """Place the plant in a given state (tests, scenario set-up); angles in rad."""
        if joint_angle is not None:
            self._z[:] = self._vec(joint_angle) * self._rj
        if joint_velocity is not None:
            self._vz[:] = self._vec(joint_velocity) * self._rj
        if drum_angle_at_joint is not None:
            self._u[:] = self._vec(drum_angle_at_joint) * self._rj - self._slip
        if motor_velocity is not None:
            self._vu[:] = self._vec(motor_velocity) * self._G * self._free
        if current is not None:
            self._i[:] = self._vec(current)

    def set_external_torque(self, torque_Nm: ArrayLike) -> None:
        """Torque applied to the joints from outside (a finger, a load), N m, held."""
        self._fext[:] = self._vec(torque_Nm) / self._rj

    # ------------------------------------------------------------------ truth read-outs
    @property
    def joint_angle(self) -> FloatArray:
        """True joint angles [rad]."""
        return self._z / self._rj

    @property
    def joint_velocity(self) -> FloatArray:
        """True joint velocities [rad/s]."""
        return self._vz / self._rj

    @property
    def motor_angle(self) -> FloatArray:
        """True motor shaft angles [rad] (before the gearbox)."""
        return (self._u + self._slip) / self._G

    @property
    def motor_velocity(self) -> FloatArray:
        """True motor shaft speeds [rad/s]."""
        return self._vu / self._G

    @property
    def drum_angle_at_joint(self) -> FloatArray:
        """Motor drum position expressed as a joint angle [rad]: cable at the drum / r_joint."""
        return (self._u + self._slip) / self._rj

    @property
    def current(self) -> FloatArray:
        """True motor currents [A]."""
        return self._i.copy()

    def cable_tensions(self) -> tuple[FloatArray, FloatArray]:
        """Spring tensions (T_A, T_B) of the two cables at the drum [N]."""
        x = self._u - self._z
        kx = self._k * (x - np.clip(x, -self._hb, self._hb))
        return np.maximum(self._T0 + kx, 0.0), np.maximum(self._T0 - kx, 0.0)

    def net_tension(self) -> FloatArray:
        """Net spring tension T_A - T_B at the drum [N] (what moves the joint)."""
        ta, tb = self.cable_tensions()
        return ta - tb

    def energy(self) -> FloatArray:
        """Mechanical energy per axis [J]: kinetic + cable springs + hard-stop springs."""
        ta, tb = self.cable_tensions()
        k = self._k
        spring = 0.5 * (ta**2 + tb**2 - 2.0 * self._T0**2) / k
        pen = self._z - np.clip(self._z, -self._zlim, self._zlim)
        out: FloatArray = (
            0.5 * self._Mm * self._vu**2
            + 0.5 * self._Mj * self._vz**2
            + spring
            + 0.5 * self._Kstop * pen**2
        )
        return out

    def discrete_energy(self) -> FloatArray:
        """The energy the integrator conserves for a lossless linear cable [J].

        Symplectic Euler keeps ``E - (h/2) v . grad V`` exactly constant for a linear
        spring (``E`` itself oscillates by O(omega h)); with losses it must not grow.
        """
        corr = 0.5 * self._h_last * (self._vu - self._vz) * self.net_tension()
        out: FloatArray = self.energy() - corr
        return out

    def breakaway_tension(self) -> FloatArray:
        """Net drum tension at which a resting, unloaded joint starts to slide [N].

        From ``F+ = 0`` with ``T_A,B = T0 +- dT/2`` (both cables taut):
        ``dT = 2 T0 tanh(s_static)``, capped at the slack limit.
        """
        s = np.log(self._es)
        return np.asarray(2.0 * self._T0 * np.tanh(s), dtype=np.float64)

    # ------------------------------------------------------------------ sensors
    def motor_counts(self) -> NDArray[np.int64]:
        """Incremental motor encoder counts since power-on (or ``zero_motor_counter``)."""
        drum = self._u + self._slip - self._u0
        return np.floor(drum * self._motor_cpr_per_m).astype(np.int64)

    def zero_motor_counter(self, axes: Axes = None) -> None:
        """Restart the incremental motor encoders at 0 (what a board reset does)."""
        idx = self._axes(axes)
        self._u0[idx] = self._u[idx] + self._slip[idx]

    def measured_current(self) -> FloatArray:
        """Motor current as the board's ADC reads it [A]: noise, then quantisation."""
        return self._adc(self._i + self._inoise * self._rng.standard_normal(self.n_axes))

    def _adc(self, raw: FloatArray) -> FloatArray:
        if self._all_lsb:  # the usual case: every axis quantised
            out: FloatArray = np.round(raw * self._inv_lsb) * self._lsb
            return out
        return np.where(self._has_lsb, np.round(raw * self._inv_lsb) * self._lsb, raw)

    def _refresh_status(self) -> None:
        """Recompute the cached AS5040 status bits from the field strength."""
        b = self._field
        red = (b < FIELD_RED_LO) | (b > FIELD_RED_HI)
        self._cof = b < FIELD_COF_LO
        self._lin = red
        self._mag_inc = (b > FIELD_OK_HI) | red
        self._mag_dec = (b < FIELD_OK_LO) | red
        ones = np.ones(self.n_axes, dtype=np.bool_)
        zero = np.zeros(self.n_axes, dtype=np.int64)
        # status part of the word with its parity (the angle bits are 0 here)
        self._status_word[:] = encode_words(
            zero, ones, self._cof, self._lin, self._mag_inc, self._mag_dec
        )
        self._any_cof = bool(self._cof.any())
        # a word's validity rests on its status bits alone while its parity is right (the
        # angle bits come with their own parity: _ANGLE_WORD)
        self._status_valid = bool(valid_of(self._status_word).all())

    def as5040_counts(self, noise: FloatArray | None = None) -> NDArray[np.int64]:
        """AS5040 angle counts 0..1023 now (garbage where the CORDIC overflows)."""
        if noise is None:
            noise = self._rng.standard_normal(self.n_axes)
        raw = self._enc_offset + self._z * self._enc_gain + self._sigma_counts * noise
        counts = np.floor(raw).astype(np.int64) & 0x3FF
        if self._any_cof:
            garbage = self._rng.integers(0, COUNTS_PER_REV, size=self.n_axes)
            counts = np.where(self._cof, garbage, counts)
        return counts

    def as5040_status(self) -> dict[str, NDArray[np.bool_]]:
        """AS5040 status bits (ocf, cof, lin, mag_inc, mag_dec) as the chips report them."""
        return {
            "ocf": np.ones(self.n_axes, dtype=np.bool_),
            "cof": self._cof.copy(),
            "lin": self._lin.copy(),
            "mag_inc": self._mag_inc.copy(),
            "mag_dec": self._mag_dec.copy(),
        }

    def _words(self, counts: NDArray[np.int64]) -> NDArray[np.uint16]:
        words: NDArray[np.uint16] = _ANGLE_WORD[counts] ^ self._status_word
        if self._any_parity:
            flip = self._rng.random(self.n_axes) < self._parity_p
            words = words ^ flip.astype(np.uint16)
        return words

    def as5040_words(self) -> NDArray[np.uint16]:
        """Raw 16-bit AS5040 words now (status bits, even parity, parity faults)."""
        return self._words(self.as5040_counts())

    def loop_reading(self, noise: FloatArray) -> tuple[NDArray[np.uint16], NDArray[np.int64]]:
        """The AS5040 words and motor counts a board's own loop reads at a physics tick
        (``hil_mock.firmware``'s POSITION mode): the same quantisation and status bits as a
        SYNC's sample, with ``noise`` (one standard normal per axis) from the caller's
        generator so that the SYNC samples' random stream stays what it was; no parity
        fault draws (a word with a bad field reads invalid from its status bits alone)."""
        raw = self._enc_offset + self._z * self._enc_gain + self._sigma_counts * noise
        counts = np.floor(raw).astype(np.int64) & 0x3FF
        words: NDArray[np.uint16] = _ANGLE_WORD[counts] ^ self._status_word
        return words, self.motor_counts()

    def sample(self) -> Sample:
        """Everything a board samples on SYNC, at the current simulated time."""
        n = self.n_axes
        if self._sampler is not None and self._all_lsb and not (self._any_cof or
                                                                self._any_parity):
            self._rng.standard_normal(out=self._noise)
            self._sampler(*self._sample_args)
            return self._compiled_sample()
        noise = self._rng.standard_normal(2 * n)
        words = self._words(self.as5040_counts(noise[:n]))
        current = self._adc(self._i + self._inoise * noise[n:])
        return Sample(words, self.motor_counts(), current)

    def sample_packed(self, pack: tuple[Any, ...]) -> Sample | None:
        """``sample()`` and, in the same compiled call, the feedback packing of its readings
        (``pack``: the packer's trailing arguments, ``FeedbackBlock.readout_arguments``).
        None, with nothing sampled (no noise drawn), where the compiled read-out does not
        serve this SYNC (no compiler, a magnet or parity fault, an unquantised axis): then
        ``sample()`` is the way."""
        if self._readout is None or not self._all_lsb or self._any_cof or self._any_parity:
            return None
        self._rng.standard_normal(out=self._noise)
        self._readout(*self._sample_args, *pack)
        return self._compiled_sample()

    def _compiled_sample(self) -> Sample:
        return Sample(self._out_words.copy(), self._out_counts.copy(),
                      self._out_current.copy(), self._status_valid, float(self._out_peak[0]))

    # ------------------------------------------------------------------ faults
    def _axes(self, axes: Axes) -> NDArray[np.intp]:
        if axes is None:
            return np.arange(self.n_axes)
        idx = np.atleast_1d(np.asarray(axes, dtype=np.intp))
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_axes):
            raise IndexError(f"axis out of range 0..{self.n_axes - 1}: {axes!r}")
        return idx

    def _log(self, kind: str, idx: NDArray[np.intp], **detail: float) -> None:
        event = FaultEvent(self.t, kind, tuple(int(a) for a in idx), dict(detail))
        self.fault_log.append(event)
        if self.on_fault is not None:
            self.on_fault(event)

    def magnet_loss(self, axes: Axes = None, lost: bool = True) -> None:
        """Encoder magnet gone (field ~0: COF, LIN, MagINC+MagDEC set, garbage angles)."""
        idx = self._axes(axes)
        self._field[idx] = 0.0 if lost else self.params.field_mT[idx]
        self._refresh_status()
        self._log("magnet_loss" if lost else "magnet_restored", idx)

    def set_field_strength(self, axes: Axes, field_mT: float) -> None:
        """Magnet field seen by the AS5040 [mT] (a loose or misplaced magnet)."""
        idx = self._axes(axes)
        self._field[idx] = field_mT
        self._refresh_status()
        self._log("field_strength", idx, field_mT=field_mT)

    def parity_errors(self, axes: Axes = None, probability: float = 1.0) -> None:
        """Flip the parity bit of each AS5040 word with ``probability`` (0 ends it)."""
        idx = self._axes(axes)
        self._parity_p[idx] = probability
        self._any_parity = bool(self._parity_p.any())
        self._log("parity_errors", idx, probability=probability)

    def stuck_motor(self, axes: Axes = None, stuck: bool = True) -> None:
        """Motor shaft seized (or freed): it stops dead; the current still flows."""
        idx = self._axes(axes)
        self._free[idx] = 0.0 if stuck else 1.0
        if stuck:
            self._vu[idx] = 0.0
        self._log("stuck_motor" if stuck else "motor_freed", idx)

    def cable_slip(self, axes: Axes, delta_rad: float) -> None:
        """Cable slips on the drum by ``delta_rad`` of joint angle: an offset jump.

        Afterwards the joint sits ``delta_rad`` lower (for a positive slip) relative to
        the motor; the stretch changes at once and the loop settles to the new offset.
        """
        idx = self._axes(axes)
        d = delta_rad * self._rj[idx]
        self._slip[idx] += d  # the drum keeps its angle ...
        self._u[idx] -= d  # ... while the cable on it moves back
        self._log("cable_slip", idx, delta_rad=delta_rad)

    def clear_faults(self, axes: Axes = None) -> None:
        """End magnet loss, field changes, parity errors and stuck motors (slips stay)."""
        idx = self._axes(axes)
        self._field[idx] = self.params.field_mT[idx]
        self._parity_p[idx] = 0.0
        self._any_parity = bool(self._parity_p.any())
        self._free[idx] = 1.0
        self._refresh_status()
        self._log("clear", idx)
