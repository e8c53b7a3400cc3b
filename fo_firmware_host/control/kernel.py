"""The law's common path compiled: one C twin of ``AxisController.update``, bit for bit.

How it works
------------
:data:`SOURCE` computes, per axis in one loop over the 24, what the numpy modules compute
on the common path (every sample valid, every axis enabled and started, unit velocity
weight, no rate limit, fusion or pre-load, the interval within ``full_rate_dt``, the
breakaway ramp's averages started; faulted and seized axes are handled): the count
lookup, the motor angle, friction and inertia feed-forward, classic CAN's stall push and
breakaway ramp (its averages, start and release, and the averaged angle it hands the PID
at rest: ``ql``), the gap take-up, the PID with back-calculation and its integrator
zone, the envelope and its saturation timers, the seized-motor judgement, the status
bits and the current. The same operations in the same order in IEEE double precision,
``-ffp-contract=off`` (no fused multiply-add), no fast-math, and ``min``/``max`` written
as numpy's ``minimum``/``maximum`` choose (NaN propagates, equal operands give the
second), so both give the same bits (``tests/control/test_kernel.py`` runs them side by
side).

The two smooth signs stay numpy's ``tanh`` between the kernel's parts (``fo_law_0`` the
friction sign's argument, ``fo_law_a`` to that sign's use and the take-up's argument,
``fo_law_b`` the rest): numpy's SIMD ``tanh`` and glibc's differ in the last bit for
~28 % of inputs (and differ again with the CPU's vector width), and with numpy's there is
one law, not two that drift apart in a closed loop (docs/control.md, "Cost of the law").

Arguments: one table of pointers (:data:`SLOTS`, ``void **``; the sizes, flags and dt
in two of its buffers) built once, rebuilt only when the controller replaced one of the
arrays it shares with the kernel (the numpy path, a late tick's included; a gain change;
a reset: :data:`WATCHED`, and :data:`BREAKAWAY` with the ramp; a new interval updates the
PID's factors in place); a rebind looks up only the addresses of arrays it has not bound
before (``ndarray.ctypes.data`` takes microseconds). Per tick the inputs are copied into
the kernel's buffers (one ``fo_firmware_host.fastcopy`` call where it loads, else slice
assignments) and the outputs copied out (a caller may keep them), two calls of that one
argument (``fastcopy``'s ``call``, else ctypes), which keep the GIL.

The library is built on first use into the host's cache (``fo_firmware_host.native``);
FO_NO_JIT=1, no gcc or a failed build: :func:`load` is None and the numpy path runs.
"""

from __future__ import annotations

import ctypes
import operator
from operator import is_not
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host import fastcopy, native
from fo_firmware_host.control.breakaway import BreakawayConfig

if TYPE_CHECKING:
    from fo_firmware_host.control.controller import AxisController

FloatArray = NDArray[np.float64]

CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")

# the controller's arrays the kernel shares (reads, or writes in place: WRITTEN), by path
SHARED = (
    "_rad_of_count", "cal.motor_zero_counts", "cal.motor_counts_per_rad",
    "_friction._c_mean", "_friction._c_half_diff", "_friction._b_pos", "_friction._b_neg",
    "_inertia_ff", "_core", "backlash.half", "backlash.full", "_lo", "_hi",
    "pid.gains.kp", "pid.gains.kd", "pid.gains.i_deadband", "pid._ki_dt", "pid._a",
    "pid._a_rate", "pid._b", "pid.integral", "pid.vel_f", "pid.y_prev", "pid.output",
    "pid.saturated", "pid._e", "supervisor._neg_limit", "supervisor.limit",
    "supervisor._on_bound", "supervisor.saturated_s", "supervisor.saturated",
    "supervisor.saturated_long", "gate.faulted", "stuck.stuck", "_amp_per_n",
    "stuck._command_f", "stuck._motor_ref", "stuck._lo", "stuck._hi", "stuck.suspect_s",
    "cal.coulomb_pos_n", "cal.coulomb_neg_n", "pid.gains.i_zone", "pid.gains.i_zone_speed",
)
#: the breakaway ramp's state (``control.breakaway``, classic CAN), all written in place;
#: slots ``ba_<name>``, bound only where the controller has the ramp
BREAKAWAY = ("push", "e_avg", "e_slow", "active", "hold", "_best", "_quiet")
BREAKAWAY_BOOL = frozenset({"active", "hold"})
WRITTEN = frozenset({
    "_core", "pid.integral", "pid.vel_f", "pid.y_prev", "pid.output", "pid.saturated",
    "pid._e", "supervisor.saturated_s", "supervisor.saturated", "supervisor.saturated_long",
    "stuck.stuck", "stuck._command_f", "stuck._motor_ref", "stuck._lo", "stuck._hi",
    "stuck.suspect_s",
})
# the kernel's own buffers: inputs, the tanh halves, outputs, broadcast parameters
OWN = ("counts", "motor", "r", "v", "acc", "s1", "x2", "s2", "q", "qm", "ff", "tension",
       "current", "status", "k_gap", "u_smooth", "consts", "iconsts", "ql", "v_smooth")
SLOTS = tuple(s.replace(".", "_") for s in SHARED) + OWN + tuple(f"ba_{b}" for b in BREAKAWAY)
_BOOL_SLOTS = frozenset({"pid.saturated", "supervisor.saturated", "supervisor.saturated_long",
                         "gate.faulted", "stuck.stuck"})
# One object per place that replaces shared arrays (the rest is updated in place): the
# numpy path's PID (integral and its state), envelope (saturated and its timers) and
# composition (_core) and seized-motor judgement (_lo and the detector's state), a gain
# change (gains, integral), the first interval after one (_a and its factors; a later
# interval updates them in place), the delay schedule (backlash.params). Checked every
# tick, ~1 us.
WATCHED = ("pid.integral", "pid.gains", "pid._a", "supervisor.saturated", "_core",
           "stuck._lo", "backlash.params")
# and, with the breakaway ramp, its arrays (the numpy path and a reset replace them)
_UNBOUND = object()  # what the watched were before the first bind (nothing is it)

F_FRICTION, F_INERTIA, F_MOTOR, F_D_ON_MOTOR, F_BACKLASH, F_JUDGE = 1, 2, 4, 8, 16, 32
F_STALL, F_BREAKAWAY = 64, 128
#: ``consts``: the envelope's time limit, dt, then the seized-motor judgement's factor of
#: the command filter, its interval and its thresholds (``StuckConfig``); the stall
#: push's scale in force and its band (``friction.stall_compensation``); the breakaway
#: ramp's factors for dt and its parameters (``BreakawayConfig``)
CONSTS = ("max_saturated_s", "dt", "judge_a", "judge_dt", "motion_rad", "min_error_rad",
          "min_swing_n", "confirm_s", "stall_scale", "stall_e_lo", "stall_width",
          "stall_v_rest", "ba_k_avg", "ba_k_slow", "ba_keep", "ba_e_on", "ba_e_start",
          "ba_rate", "ba_start", "ba_cap", "ba_progress", "ba_t_quiet", "ba_v_move",
          "ba_t_lead", "ba_v_rest")
_C_DT, _C_JUDGE_A, _C_JUDGE_DT = (CONSTS.index(c) for c in ("dt", "judge_a", "judge_dt"))
_C_STALL_SCALE, _C_BA_K_AVG = CONSTS.index("stall_scale"), CONSTS.index("ba_k_avg")
_PER_TICK = (_C_DT, _C_JUDGE_A, _C_JUDGE_DT, _C_STALL_SCALE, _C_BA_K_AVG, _C_BA_K_AVG + 1,
             _C_BA_K_AVG + 2)

SOURCE = (
    "/* The control law's common path: see fo_firmware_host/control/kernel.py. */\n"
    "#include <stdint.h>\n"
    "enum { " + ", ".join(f"S_{s}" for s in SLOTS) + " };\n"
    + "".join(f"#define {n} {v}\n" for n, v in (
        ("F_FRICTION", F_FRICTION), ("F_INERTIA", F_INERTIA), ("F_MOTOR", F_MOTOR),
        ("F_D_ON_MOTOR", F_D_ON_MOTOR), ("F_BACKLASH", F_BACKLASH), ("F_JUDGE", F_JUDGE),
        ("F_STALL", F_STALL), ("F_BREAKAWAY", F_BREAKAWAY)))
    + "enum { " + ", ".join(f"C_{c}" for c in CONSTS) + " };\n"
    + r"""
/* numpy's maximum/minimum: NaN propagates, equal operands (signed zeros) give b */
#define MAX(a, b) (((a) > (b) || (a) != (a)) ? (a) : (b))
#define MIN(a, b) (((a) < (b) || (a) != (a)) ? (a) : (b))
/* numpy's sign: 0 for either zero, NaN propagates */
#define SIGN(x) ((x) > 0.0 ? 1.0 : (x) < 0.0 ? -1.0 : (x) == 0.0 ? 0.0 : (x))
#define D(slot) ((double *)p[S_##slot])
#define B(slot) ((uint8_t *)p[S_##slot])
/* iconsts: n, flags; consts: CONSTS */

/* The angles of counts alone (the safe state's, no law): out = the calibration's table
   at each count, as law_a's first line and AxisController.angle_of look them up. */
int64_t fo_angles(const int64_t *n, const int64_t *counts, const double *table, double *out)
{
    for (long i = 0; i < n[0]; i++)
        out[i] = table[i * 1024 + (counts[i] & 1023)];
    return 0;
}

/* The friction sign's argument s1 = v / v_smooth (numpy's tanh of it follows; a division
   gives numpy's bits): one call where numpy's divide took ~3.8 k instructions. */
int64_t fo_law_0(void **p)
{
    const long n = ((const int64_t *)p[S_iconsts])[0];
    const double *v = D(v), *vs = D(v_smooth);
    double *s1 = D(s1);
    for (long i = 0; i < n; i++)
        s1[i] = v[i] / vs[i];
    return 0;
}

/* Up to the smooth signs: angle, motor angle, feed-forward (s1 = tanh(v / v_smooth)
   given; classic CAN: the stall push and the breakaway ramp, which also gives the loop's
   angle ql), the take-up's argument x2 = (core + ff) / u_smooth. */
int64_t fo_law_a(void **p)
{
    const long n = ((const int64_t *)p[S_iconsts])[0], flags = ((const int64_t *)p[S_iconsts])[1];
    const int64_t *counts = (const int64_t *)p[S_counts];
    const double *table = D(_rad_of_count), *v = D(v), *s1 = D(s1), *acc = D(acc), *r = D(r);
    const double *k = D(consts), *c_pos = D(cal_coulomb_pos_n), *c_neg = D(cal_coulomb_neg_n);
    double *q = D(q), *qm = D(qm), *ff = D(ff), *x2 = D(x2), *ql = D(ql);
    const double *us = D(u_smooth);
    for (long i = 0; i < n; i++) {
        q[i] = table[i * 1024 + (counts[i] & 1023)];
        if (flags & F_MOTOR)
            qm[i] = (D(motor)[i] - D(cal_motor_zero_counts)[i]) / D(cal_motor_counts_per_rad)[i];
        double f = 0.0;
        if (flags & F_FRICTION) {
            double s = s1[i];
            double fc = D(_friction__c_mean)[i] + s * D(_friction__c_half_diff)[i];
            double b = v[i] > 0.0 ? D(_friction__b_pos)[i] : D(_friction__b_neg)[i];
            f = fc * s + b * v[i];
        }
        if (flags & F_INERTIA)
            f = f + D(_inertia_ff)[i] * acc[i];
        double err = r[i] - q[i];
        if (flags & F_STALL) {  /* friction.stall_compensation */
            double fc = err > 0.0 ? c_pos[i] : c_neg[i];
            double ramp = MIN(MAX((__builtin_fabs(err) - k[C_stall_e_lo]) / k[C_stall_width],
                                  0.0), 1.0);
            double rest = MAX(0.0, 1.0 - __builtin_fabs(v[i]) / k[C_stall_v_rest]);
            double push = MAX(0.0, k[C_stall_scale] * fc * ramp
                                   - __builtin_fabs(D(pid_gains_kp)[i] * err));
            f = f + SIGN(err) * push * rest;
        }
        ql[i] = q[i];
        if (flags & F_BREAKAWAY) {  /* breakaway.BreakawayRamp.update, then loop_angle */
            double *e_avg = D(ba_e_avg), *e_slow = D(ba_e_slow), *best = D(ba__best);
            uint8_t *active = B(ba_active), *hold = B(ba_hold);
            double ea = e_avg[i] + k[C_ba_k_avg] * (err - e_avg[i]);
            e_avg[i] = ea;
            e_slow[i] = e_slow[i] + k[C_ba_k_slow] * (err - e_slow[i]);
            double ae = __builtin_fabs(err), aea = __builtin_fabs(ea), sgn = SIGN(ea);
            double vel = D(pid_vel_f)[i], towards = err * sgn, closing = vel * sgn;
            int rest = __builtin_fabs(v[i]) < k[C_ba_v_rest];
            int sliding = closing > k[C_ba_v_move];
            double slow = __builtin_fabs(e_slow[i]);
            int shrt = active[i] ? aea > k[C_ba_e_on]
                                 : aea > k[C_ba_e_start] && slow > k[C_ba_e_start];
            int need = shrt && towards > k[C_ba_e_on] && rest
                       && !(sliding && towards - k[C_ba_t_lead] * closing < k[C_ba_e_on]);
            active[i] = need;
            hold[i] = rest && !need && aea < k[C_ba_e_start];
            int progress = ae < best[i] - k[C_ba_progress];
            best[i] = need && !progress ? best[i] : ae;
            double quiet = progress || !need ? 0.0 : D(ba__quiet)[i] + k[C_dt];
            D(ba__quiet)[i] = quiet;
            double push = D(ba_push)[i];
            if (!need) {
                push = push * k[C_ba_keep];
            } else if (quiet >= k[C_ba_t_quiet] && __builtin_fabs(vel) < k[C_ba_v_move]) {
                double fc = sgn > 0.0 ? c_pos[i] : c_neg[i], core = D(_core)[i];
                if ((push + core) * sgn < k[C_ba_start] * fc)  /* fresh: top the loop up */
                    push = sgn * MAX(k[C_ba_start] * fc - core * sgn, 0.0);
                else
                    push = sgn * MIN(__builtin_fabs(push) + k[C_ba_rate] * fc * k[C_dt],
                                     k[C_ba_cap] * fc);
            }
            D(ba_push)[i] = push;
            f = f + push;
            if (hold[i])
                ql[i] = r[i] - ea;
        }
        ff[i] = f;
        if (flags & F_BACKLASH)
            x2[i] = (D(_core)[i] + f) / us[i];
    }
    return 0;
}

/* The rest (s2 = tanh(x2) given): gap take-up, PID, fault hold, envelope, timers,
   status, current. Returns how many axes are on the envelope. */
int64_t fo_law_b(void **p)
{
    const long n = ((const int64_t *)p[S_iconsts])[0], flags = ((const int64_t *)p[S_iconsts])[1];
    const double *k = D(consts);
    const double dt = k[C_dt];
    const double *r = D(r), *v = D(v), *q = D(q), *qm = D(qm), *ff = D(ff), *s2 = D(s2);
    const double *ql = D(ql);
    const double *lo = D(_lo), *hi = D(_hi);
    const uint8_t *faulted = B(gate_faulted);
    double *integral = D(pid_integral), *vel_f = D(pid_vel_f), *y_prev = D(pid_y_prev);
    double *sat_s = D(supervisor_saturated_s);
    int64_t n_sat = 0;
    for (long i = 0; i < n; i++) {
        double bl = 0.0;
        if (flags & F_BACKLASH) {
            double sigma = s2[i];
            double toward = (qm[i] - q[i]) * __builtin_copysign(1.0, sigma);
            double gap = MIN(MAX(D(backlash_half)[i] - toward, 0.0), D(backlash_full)[i]);
            bl = D(k_gap)[i] * sigma * gap;
        }
        int held = faulted[i] | B(stuck_stuck)[i];
        double y = (flags & F_D_ON_MOTOR) ? qm[i] : ql[i];
        double vf = held ? vel_f[i]
                         : D(pid__a)[i] * vel_f[i] + D(pid__a_rate)[i] * (y - y_prev[i]);
        vel_f[i] = vf;
        y_prev[i] = y;
        double e = r[i] - ql[i];
        double pd = D(pid_gains_kp)[i] * e + D(pid_gains_kd)[i] * (v[i] - vf);
        pd = pd + (ff[i] + bl);
        double u_star = pd + integral[i];
        double u = MIN(MAX(u_star, lo[i]), hi[i]);
        double ae = __builtin_fabs(e);
        double grow = ae > D(pid_gains_i_deadband)[i] ? 1.0 : 0.0;
        if (ae > D(pid_gains_i_zone)[i]
                && __builtin_copysign(vf, e) > D(pid_gains_i_zone_speed)[i])
            grow = 0.0;  /* far out and closing fast: the integrator waits */
        double di = held ? 0.0 : D(pid__ki_dt)[i] * e * grow;
        double in = integral[i] + di + D(pid__b)[i] * (u - u_star);
        integral[i] = MIN(MAX(in, lo[i]), hi[i]);
        B(pid_saturated)[i] = u != u_star;
        D(pid_output)[i] = u;
        D(pid__e)[i] = e;
        double c = held ? 0.0 : u;
        c = MIN(MAX(c, D(supervisor__neg_limit)[i]), D(supervisor_limit)[i]);
        int sat = __builtin_fabs(c) >= D(supervisor__on_bound)[i];
        double t = sat ? sat_s[i] + dt : 0.0;
        int sat_long = t > k[C_max_saturated_s];
        sat_s[i] = t;
        B(supervisor_saturated)[i] = sat;
        B(supervisor_saturated_long)[i] = sat_long;
        n_sat += sat;
        D(tension)[i] = c;
        D(current)[i] = c * D(_amp_per_n)[i];
        D(_core)[i] = c - bl - ff[i];
        if (flags & F_JUDGE) {  /* the seized-motor detector (supervision.StuckDetector) */
            double *cf = D(stuck__command_f), *ref = D(stuck__motor_ref);
            double *jlo = D(stuck__lo), *jhi = D(stuck__hi), *sus = D(stuck_suspect_s);
            double cmd = cf[i] + k[C_judge_a] * (c - cf[i]);
            cf[i] = cmd;
            int moved = __builtin_fabs(qm[i] - ref[i]) > k[C_motion_rad] || held;
            if (moved)
                ref[i] = qm[i];
            jlo[i] = moved ? cmd : MIN(jlo[i], cmd);
            jhi[i] = moved ? cmd : MAX(jhi[i], cmd);
            int suspect = !moved && __builtin_fabs(r[i] - q[i]) > k[C_min_error_rad]
                          && jhi[i] - jlo[i] >= k[C_min_swing_n];
            sus[i] = suspect ? sus[i] + k[C_judge_dt] : 0.0;
            B(stuck_stuck)[i] |= sus[i] >= k[C_confirm_s];
        }
        B(status)[i] = (held ? 2 : 0) + (sat ? 4 : 0) + (sat_long ? 8 : 0)
                       + (B(stuck_stuck)[i] ? 64 : 0);
    }
    return n_sat;
}

/* trajectory.SyncTrapezoid.sample inside a move: p = the move's constants (p0, v0, vp,
   t1, tc, t3, a1, a3, a1 / 2, a3 / 2, t1 + tc) and the output block (pos, vel, acc). */
void fo_trap_sample(void **p, long n, double tau)
{
    const double *p0 = p[0], *v0 = p[1], *vp = p[2], *t1 = p[3], *tc = p[4], *t3 = p[5];
    const double *a1 = p[6], *a3 = p[7], *h1 = p[8], *h3 = p[9], *t12 = p[10];
    double *pos = p[11], *vel = pos + n, *acc = pos + 2 * n;
    for (long i = 0; i < n; i++) {
        double tau1 = MIN(tau, t1[i]);
        double past1 = tau - t1[i];
        double tau2 = MIN(MAX(past1, 0.0), tc[i]);
        double tau3 = MIN(MAX(past1 - tc[i], 0.0), t3[i]);
        double x = p0[i] + v0[i] * tau1;
        x = x + h1[i] * (tau1 * tau1);
        x = x + vp[i] * tau2;
        x = x + vp[i] * tau3;
        pos[i] = x + h3[i] * (tau3 * tau3);
        int first = tau < t1[i];
        vel[i] = first ? v0[i] + a1[i] * tau1 : vp[i] + a3[i] * tau3;
        acc[i] = first ? a1[i] : (tau < t12[i] ? 0.0 : (tau3 < t3[i] ? a3[i] : 0.0));
    }
}
""")


def load() -> ctypes.CDLL | None:
    """The compiled law (built into the host's cache on first use), or None. Its calls keep
    the GIL (``native.holding_gil``): a release in each of a tick's three calls let another
    thread (the telemetry writer thread of then, say) take the GIL and hold it up to the
    switch interval (5 ms) before the loop got it back."""
    built = native.load_source("fo_law", SOURCE, CFLAGS, "the control law's kernel")
    return None if built is None else native.holding_gil(built)


class LawKernel:
    """The compiled common path bound to one :class:`AxisController`."""

    def __init__(self, ctrl: AxisController, lib: ctypes.CDLL) -> None:
        self.ctrl = ctrl
        n = self.n = ctrl.cal.zero_offset_counts.shape[0]
        self._0, self._a, self._b = lib.fo_law_0, lib.fo_law_a, lib.fo_law_b
        self._0.restype = self._a.restype = None  # no argtypes: the one argument is a
        self._b.restype = ctypes.c_int64  # ctypes array already
        self.buf: dict[str, NDArray[Any]] = {
            name: np.zeros(max(n, len(CONSTS)) if name == "consts" else n,
                           dtype=np.int64 if name in ("counts", "iconsts") else
                           np.uint8 if name == "status" else np.float64) for name in OWN}
        self.buf["iconsts"][0] = n
        self._iconsts, self._consts = self.buf["iconsts"], self.buf["consts"]
        b = self.buf  # per tick: attributes, not dictionary look-ups
        self._counts, self._motor, self._r, self._v, self._acc = (
            b["counts"], b["motor"], b["r"], b["v"], b["acc"])
        self._s1, self._x2, self._s2, self._q = b["s1"], b["x2"], b["s2"], b["q"]
        self._outputs = (b["current"], b["tension"], b["status"])
        self._breakaway = ctrl.breakaway
        self._watched = operator.attrgetter(*WATCHED, *(
            () if ctrl.breakaway is None else (f"breakaway.{b}" for b in BREAKAWAY)))
        #: the watched objects at the last bind (none yet: stand-ins that nothing is);
        #: compared by identity each tick (``map(is_not)``: ~2.7 k instructions less than
        #: their ids' tuple)
        self._bound: tuple[object, ...] = (_UNBOUND,) * (len(WATCHED) + (
            0 if ctrl.breakaway is None else len(BREAKAWAY)))
        self._kept: tuple[object, ...] = ()
        self._table = (ctypes.c_void_p * len(SLOTS))()
        self._fast = fastcopy.load()
        """The inputs' copies and the two calls without ctypes (None: slices, ctypes)"""
        if self._fast is not None:
            self._calls = (fastcopy.address(self._0), fastcopy.address(self._a),
                           fastcopy.address(self._b),
                           fastcopy.address(self._table))
            # counts, motor, setpoint, velocity, acceleration (an unused one: its own buffer)
            self._inputs = fastcopy.spec(1, *((self.buf[name], 0) for name in (
                "counts", "motor", "r", "v", "acc")))
        self._unset = np.zeros(n)  # stands in for an array not there yet (never used)
        # the safe state's angles (angles): the table (made once with the controller),
        # the counts into the law's input buffer, the call's addresses
        self._table_of = ctrl._rad_of_count
        self._angle = np.zeros(n)
        if self._fast is not None and self._table_of.flags.c_contiguous:
            self._counts_in = fastcopy.spec(1, (self._counts, 0))
            self._angle_call = (fastcopy.address(lib.fo_angles), *(
                a.ctypes.data for a in (self._iconsts, self._counts, self._table_of,
                                        self._angle)))
        else:
            self._counts_in = b""
        self._own_ptrs: list[ctypes.c_void_p | int | None] = [
            self.buf[name].ctypes.data for name in OWN]
        self._ptrs: dict[int, tuple[NDArray[Any], int]] = {}
        """The bound arrays' addresses by identity: ``ndarray.ctypes.data`` takes
        microseconds, and a rebind after a numpy tick replaced a few arrays looks up
        only those."""
        # per shared array: how to reach its owner, its name there, whether the kernel
        # writes it, the dtype and shape it must have
        self._slots = [(operator.attrgetter(owner) if owner else None, attr, path,
                        path in WRITTEN,
                        np.dtype(np.bool_ if path in _BOOL_SLOTS else np.float64),
                        (n * 1024,) if path == "_rad_of_count" else (n,))
                       for path in SHARED for owner, _, attr in [path.rpartition(".")]]
        self.ticks = 0
        """Ticks computed here (the others took the numpy path)."""
        cfg = ctrl.config
        self.static_flags = (F_FRICTION if cfg.friction_scale != 0.0 else 0) | (
            F_BACKLASH if ctrl._backlash_on else 0)

    def angles(self, counts: NDArray[np.integer]) -> FloatArray | None:
        """``AxisController.angle_of`` of int64 ``counts`` (the table's values, a new
        array) in two calls; None where those do not run (no ``fastcopy``, another input:
        the caller's numpy)."""
        fast = self._fast
        if (fast is None or not self._counts_in or self.ctrl._rad_of_count is not self._table_of
                or not fast.put(self._counts_in, 0, counts)):
            return None
        fast.call(*self._angle_call)
        copied: tuple[FloatArray] = fast.copies(self._angle)
        return copied[0]

    def _bind(self) -> None:
        """Point the table at the controller's arrays (after any of them was replaced)."""
        ctrl, seen, arrays = self.ctrl, set(), []
        for owner_of, attr, path, written, want, shape in self._slots:
            owner = ctrl if owner_of is None else owner_of(ctrl)
            value = getattr(owner, attr)
            if value is None:  # the detector's references before its first judgement
                arrays.append(self._unset)
                continue
            arr = np.asarray(value)
            if written and (id(arr) in seen or not arr.flags.writeable
                            or not arr.flags.c_contiguous):
                arr = arr.copy()  # never two written slots on one array (an alias)
                setattr(owner, attr, arr)
            seen.add(id(arr))
            arr = np.ascontiguousarray(arr)
            if arr.dtype != want or arr.shape != shape:
                raise ValueError(f"control kernel: {path} is {arr.dtype} {arr.shape}")
            arrays.append(arr)
        bp = ctrl.backlash.params
        self.buf["k_gap"][:] = bp.k_gap_n_per_rad
        self.buf["u_smooth"][:] = bp.u_smooth_n
        self.buf["v_smooth"][:] = ctrl._friction.v_smooth  # (made with the controller)
        sc = ctrl.stuck.config
        cfg = ctrl.config
        e_lo, e_hi = cfg.stall_band_rad
        bc = cfg.breakaway or BreakawayConfig()
        fixed = [i for i in range(len(CONSTS)) if i not in _PER_TICK]
        self.buf["consts"][fixed] = (
            ctrl.supervisor.max_saturated_s, sc.motion_rad, sc.min_error_rad, sc.min_swing_n,
            sc.confirm_s, e_lo, e_hi - e_lo, cfg.stall_v_rest, bc.e_on, bc.e_start, bc.rate,
            bc.start, bc.cap, bc.progress, bc.t_quiet, bc.v_move, bc.t_lead, bc.v_rest)
        ramp = self._breakaway_arrays(seen)
        known, ptrs = self._ptrs, {}
        for arr in (*arrays, *ramp):
            hit = known.get(id(arr))
            ptrs[id(arr)] = hit if hit is not None and hit[0] is arr else (arr, arr.ctypes.data)
        self._ptrs = ptrs
        table: list[ctypes.c_void_p | int | None] = [ptrs[id(a)][1] for a in arrays]
        self._table[:] = table + self._own_ptrs + [ptrs[id(a)][1] for a in ramp]
        watched = self._watched(ctrl)
        self._kept = (arrays, ramp)
        self._bound = watched

    def _breakaway_arrays(self, seen: set[int]) -> list[NDArray[Any]]:
        """The breakaway ramp's arrays for its slots, each its own writable buffer (the
        numpy path may leave two names on one array); stand-ins without the ramp."""
        ramp = self._breakaway
        if ramp is None:
            return [self._unset] * len(BREAKAWAY)
        arrays = []
        for name in BREAKAWAY:
            arr = getattr(ramp, name)
            want = np.bool_ if name in BREAKAWAY_BOOL else np.float64
            if np.shape(arr) != (self.n,):  # the C loop indexes it up to n
                raise ValueError(f"control kernel: breakaway.{name} is {np.shape(arr)}")
            if (id(arr) in seen or arr.dtype != want
                    or not arr.flags.writeable or not arr.flags.c_contiguous):
                arr = np.ascontiguousarray(arr, dtype=want).copy()
                setattr(ramp, name, arr)
            seen.add(id(arr))
            arrays.append(arr)
        return arrays

    def update(self, counts: NDArray[np.integer], motor: NDArray[np.integer] | FloatArray | None,
               setpoint_rad: FloatArray, setpoint_vel: FloatArray, acc: FloatArray | None,
               dt: float) -> tuple[FloatArray, FloatArray, NDArray[np.uint8], FloatArray]:
        """One tick of the common path: (current, tension, status, angle), fresh arrays.
        The caller has checked that the tick is on it (``AxisController``); ``motor`` is
        None where the law does not use the motor encoder."""
        ctrl = self.ctrl
        pid, cfg, stuck = ctrl.pid, ctrl.config, ctrl.stuck
        pid.interval(dt)
        if any(map(is_not, self._watched(ctrl), self._bound)):
            self._bind()
        flags = self.static_flags
        consts = self._consts
        if ctrl._stall_scale != 0.0:  # classic CAN: the stall push (scaled by the delay)
            flags |= F_STALL
            consts[_C_STALL_SCALE] = ctrl._stall_scale
        if self._breakaway is not None:
            flags |= F_BREAKAWAY
            consts[_C_BA_K_AVG:_C_BA_K_AVG + 3] = self._breakaway.interval(dt)
        # the inputs into the kernel's buffers: one copy call, else slice assignments
        # (np.copyto's dispatch costs more than the copy of 24 values)
        if motor is not None:
            flags |= F_MOTOR | (F_D_ON_MOTOR if cfg.d_on_motor else 0)
        if acc is not None and cfg.inertia_scale != 0.0:
            flags |= F_INERTIA
        v = self._v
        fast = self._fast
        if fast is None or not fast.put(
                self._inputs, 0, counts, self._motor if motor is None else motor,
                setpoint_rad, setpoint_vel, acc if flags & F_INERTIA else self._acc):
            self._counts[:] = counts
            if motor is not None:
                self._motor[:] = motor
            self._r[:] = setpoint_rad
            v[:] = setpoint_vel
            if acc is not None and flags & F_INERTIA:
                self._acc[:] = acc
        if flags & F_FRICTION:  # s1 = tanh(v / v_smooth): the division in C, numpy's tanh
            if fast is not None:
                fast.call(self._calls[0], self._calls[3])
            else:
                self._0(self._table)
            np.tanh(self._s1, out=self._s1)
        first_judgement = False
        if motor is not None and cfg.stuck is not None and stuck.due(dt):
            if stuck.referenced:
                flags |= F_JUDGE
                self._consts[_C_JUDGE_DT], self._consts[_C_JUDGE_A] = stuck.take_interval()
            else:  # the first judged sample only sets the references: numpy's
                first_judgement = True
        self._iconsts[1] = flags
        consts[_C_DT] = dt
        if fast is not None:
            _, law_a, law_b, table = self._calls
            fast.call(law_a, table)
            if flags & F_BACKLASH:
                np.tanh(self._x2, out=self._s2)
            ctrl.supervisor._timing = fast.call(law_b, table) > 0
        else:
            self._a(self._table)
            if flags & F_BACKLASH:
                np.tanh(self._x2, out=self._s2)
            ctrl.supervisor._timing = self._b(self._table) > 0
        current, tension, status = self._outputs
        if first_judgement:
            stuck.judge(self.buf["qm"], tension, self._r - self._q,  # the joint error, as numpy
                        ~(ctrl.gate.faulted | stuck.stuck))
        pid._rdot = setpoint_vel
        self.ticks += 1
        # the outputs and the angle as new arrays (a caller may keep them)
        q = self._q
        copied = None if fast is None else fast.copies(current, tension, status, q)
        if copied is not None:
            current, tension, status, q = copied
        else:
            current, tension, status, q = current.copy(), tension.copy(), status.copy(), q.copy()
        return current, tension, status, ctrl.gate.take_all(q)
