"""Forward kinematics: the 24 actuated angles (what the encoders read) -> the FO's real shape.

The passive joints (rod roll tau and length l of every link) follow from the
loop closure: 6 equations per loop (:func:`.transforms.loop_residuals_24`),
24 for 24 unknowns on the 9-node mesh. We solve them by Newton's method with
exact casadi Jacobians, warm-started from the last solution (the daemon calls
this every cycle with a pose close to the previous one). Where the closure is
singular (near the flat pose, rank 20; optimal IK poses with rods on a limit)
the step is the minimum-norm one, and it keeps joints on a limit they would
just overshoot by moving along the free directions (docs/kinematics.md). A
pose that does not close, or closes only outside the joint limits, raises
:class:`FKError`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.errors import HostError

from .geometry import (
    DEFAULT_GEOMETRY,
    LENGTH,
    TAU,
    Geometry,
    active_limits,
    limit_violation,
    limits,
)
from .mesh import FO9, Mesh
from .symbolic import kinematics_functions
from .transforms import node_normals, surface_points

FloatArray = NDArray[np.float64]

TOL_M = 1e-12  # loop closure reached (max |residual|, m and rad)
LIMIT_TOL = 1e-9  # joint-limit slack accepted (rad, m)
SLIDE_MAX = 1e-5  # a singular step carrying joints this far past a limit keeps them on it
CHORD_BELOW = 1e-9  # residual below which a singular closure's pseudo-inverse is reused


class FKError(HostError):
    """The actuated angles admit no closed pose within the joint limits."""


@dataclass(frozen=True)
class FKResult:
    """A closed pose: joints, node frames, surface points and normals (base frame)."""

    q: FloatArray  # (4, n_links): alpha, beta, tau, l
    frames: FloatArray  # (n_nodes, 4, 4)
    nodes: FloatArray  # (n_nodes, 3) surface points ps (eq. 8), m
    normals: FloatArray  # (n_nodes, 3) node z axes r_i
    loop_residual_m: float  # max |entry| of the 48 loop equations
    iterations: int
    time_s: float

    @property
    def alpha(self) -> FloatArray:
        return self.q[0]

    @property
    def beta(self) -> FloatArray:
        return self.q[1]

    @property
    def tau(self) -> FloatArray:
        return self.q[2]

    @property
    def l(self) -> FloatArray:  # noqa: E743
        return self.q[3]

    @property
    def actuated(self) -> FloatArray:
        """The actuated angles in axis order (alpha, beta of link 0, then link 1, ...)."""
        return actuated_of(self.q)


def actuated_of(q: FloatArray) -> FloatArray:
    """Axis-ordered actuated angles of a joint array ``(4, n)``: axis 2k alpha, 2k+1 beta."""
    out = np.empty(2 * q.shape[1])
    out[0::2], out[1::2] = q[0], q[1]
    return out


def pose_of(q: FloatArray, mesh: Mesh = FO9, geom: Geometry = DEFAULT_GEOMETRY) -> FKResult:
    """Frames, surface points and normals of a joint array (no solving; residual reported)."""
    return _pose(kinematics_functions(mesh, geom), np.array(q, dtype=float), geom, 0, 0.0)


def _pose(fns: dict[str, Any], q: FloatArray, geom: Geometry, iterations: int,
          time_s: float) -> FKResult:
    """The FKResult of the joint array ``q`` (kept, not copied)."""
    flat = q.reshape(-1)
    frames = fns["frames"](flat).reshape(-1, 4, 4)
    res = float(np.abs(fns["res48"](flat)).max())
    return FKResult(q, frames, surface_points(frames, geom), node_normals(frames), res,
                    iterations, time_s)


def _passive_start(warm: FKResult | FloatArray | None, n: int, geom: Geometry) -> FloatArray:
    if warm is None:
        return np.concatenate([np.zeros(n), np.full(n, geom.l_mid)])
    arr = warm.q if isinstance(warm, FKResult) else np.asarray(warm, float)
    if arr.shape == (4, n):
        return np.concatenate([arr[TAU], arr[LENGTH]])
    if arr.shape == (2 * n,):
        return arr.astype(float).copy()
    raise ValueError(
        f"warm start must be an FKResult, a (4, {n}) joint array or {2 * n} passive values"
    )


def _pinv(J: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Pseudo-inverse of a (nearly) singular square Jacobian, singular values below 1e-9 of
    the largest cut (what least squares with rcond = 1e-9 solves with), and the basis of
    the directions cut (its null space, one column each)."""
    U, sv, Vt = np.linalg.svd(J)
    keep = sv > 1e-9 * sv[0]
    return (Vt[keep].T / sv[keep]) @ U[:, keep].T, Vt[~keep].T


def _hold_limits(p: FloatArray, step: FloatArray, null: FloatArray, lo: FloatArray,
                 hi: FloatArray) -> FloatArray:
    """``step`` of the passive joints ``p``, plus the move along the free directions
    ``null`` that puts back onto their limit the joints it would carry past it by at most
    :data:`SLIDE_MAX` (the loops stay closed to first order)."""
    new = p + step
    over = np.clip(new, lo, hi) - new
    bad = over != 0.0
    if not bad.any() or not null.size or np.abs(over).max() > SLIDE_MAX:
        return step
    return step + null @ np.linalg.lstsq(null[bad], over[bad], rcond=None)[0]


@lru_cache(maxsize=8)
def joint_scale(n_links: int) -> FloatArray:
    """Column scale of closure Jacobians over the joints (alpha, beta, tau, l): rods weighted
    in cm, so that a step spreads over angles and rods alike."""
    return np.concatenate([np.ones(3 * n_links), np.full(n_links, 1e-2)])


def _passive_scale(n: int) -> FloatArray:
    """The same over the passive joints [tau; l]."""
    return joint_scale(n)[2 * n :]


def _lu_step(J: FloatArray, r: FloatArray, err: float) -> FloatArray | None:
    """The Newton step -J^-1 r by LU, or None where J is (nearly) singular: a failed LU or a
    step far beyond the residual."""
    try:
        step = np.asarray(np.linalg.solve(J, -r), dtype=np.float64)
    except np.linalg.LinAlgError:
        return None
    return step if np.abs(step).max() <= 1e6 * err else None


def _newton(
    fns: dict[str, Any], q: FloatArray, n: int, geom: Geometry, max_iter: int
) -> tuple[FloatArray, float, int]:
    """Newton on the passive rows of q (in place on a copy); returns q, max residual, iterations.

    The step is by LU; where the closure is (nearly) singular (optimal IK poses often are:
    e.g. rods on a limit with an in-plane stretch left unobserved), recognised by a failed
    LU or a step far beyond the residual, it is the minimum-norm step instead, for the rest
    of the call. Its pseudo-inverse is reused while the residual is below
    :data:`CHORD_BELOW` (a chord step: the Jacobian hardly moves over the last steps), and
    derived anew where such a step does not descend.

    **Singular poses on a limit.** Optimal IK poses have rods on l_min and a singular
    closure: the actuated angles leave a direction of the passive joints free, and a
    minimum-norm step from such a pose drifts along it just past the limit. The step then
    moves along the free directions as well, to keep those joints on their limit
    (:func:`_hold_limits`); without it the warm start is refused and a cold start finds
    another closed pose, millimetres away.
    """
    q = q.copy()
    fun = fns["passive24"]
    scale = _passive_scale(n)
    lo, hi = limits(geom, n)
    p_lo, p_hi = lo[2:].reshape(-1), hi[2:].reshape(-1)
    r, J = fun(q)
    r = r.ravel()
    err = float(np.abs(r).max())
    it = 0
    singular = False
    pinv: FloatArray | None = None
    null = np.zeros((2 * n, 0))  # free directions of the passive joints (scaled)
    fresh = False  # whether pinv is of the current point's Jacobian
    while err > TOL_M and it < max_iter:
        it += 1
        step = None if singular else _lu_step(J * scale, r, err)
        if step is None:
            singular = True
            if pinv is None or err > CHORD_BELOW:
                (pinv, null), fresh = _pinv(J * scale), True
            step = -(pinv @ r)
        step = step * scale
        if singular:
            step = _hold_limits(q[2 * n :], step, null * scale[:, None], p_lo, p_hi)
        t = 1.0
        norm0 = math.sqrt(r @ r)
        while True:  # backtracking on the residual norm
            trial = q.copy()
            trial[2 * n :] += t * step
            r_new, J_new = fun(trial)
            r_new = r_new.ravel()
            if math.sqrt(r_new @ r_new) < norm0:
                break
            t *= 0.5
            if t < 1e-3:
                break
        if t < 1e-3:  # no descent: give up from this start (after a stale chord: derive again)
            if not singular or fresh:
                return q, err, it
            pinv = None
            continue
        q, r, J, fresh = trial, r_new, J_new, False
        err = float(np.abs(r).max())
    return q, err, it


def _bounded_closure(
    fns: dict[str, Any], q: FloatArray, n: int, geom: Geometry
) -> FloatArray | None:
    """Cold fallback: bounded least squares on the passive joints (scipy TRF), then Newton."""
    from fo_firmware_host.extras import requires_extra

    with requires_extra("scipy"):
        from scipy.optimize import least_squares

    lo, hi = geom.bounds(n)
    x = q.copy()
    x[2 * n :] = np.concatenate([np.zeros(n), np.full(n, geom.l_mid)])
    cols = slice(2 * n, 4 * n)

    def fun(p: FloatArray) -> FloatArray:
        x[cols] = p
        return np.asarray(fns["res24"](x)).ravel()

    def jac(p: FloatArray) -> FloatArray:
        x[cols] = p
        return np.asarray(fns["passive24"](x)[1])

    bounds = (np.concatenate([lo[2], lo[3]]), np.concatenate([hi[2], hi[3]]))
    res = least_squares(
        fun, x[cols], jac=jac, bounds=bounds, method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15
    )
    x[cols] = res.x
    sol, err, _ = _newton(fns, x, n, geom, 10)
    cand = sol.reshape(4, n)
    return cand if err <= 1e-9 and limit_violation(cand, geom) <= LIMIT_TOL else None


def forward(
    actuated24: FloatArray,
    warm: FKResult | FloatArray | None = None,
    mesh: Mesh = FO9,
    geom: Geometry = DEFAULT_GEOMETRY,
    max_iter: int = 30,
) -> FKResult:
    """Solve the passive joints for the actuated angles (axis order) and return the pose.

    ``warm`` is the previous result (or passive values ``[tau; l]`` or a joint
    array); without it the solve starts from tau = 0, l = mid-range. Raises
    :class:`FKError` when the loops do not close or close only outside the limits.
    """
    t0 = time.perf_counter()
    n = mesh.n_links
    act = np.asarray(actuated24, dtype=float).reshape(-1)
    if act.shape != (2 * n,):
        raise FKError(f"forward kinematics needs {2 * n} actuated angles, got {act.size}")
    fns = kinematics_functions(mesh, geom)
    q = np.empty(4 * n)
    q[:n], q[n : 2 * n] = act[0::2], act[1::2]

    def starts() -> Iterator[FloatArray]:
        if warm is not None:
            yield _passive_start(warm, n, geom)
        for frac in (0.5, 0.2, 0.8, 0.05, 0.95):  # cold: tau = 0, the rods at a few lengths
            yield np.concatenate(
                [np.zeros(n), np.full(n, geom.l_min + frac * (geom.l_max - geom.l_min))])

    iters = 0
    qsol: FloatArray | None = None
    closed_outside: FloatArray | None = None
    err_min = np.inf
    for p0 in starts():
        q[2 * n :] = p0
        sol, err, it = _newton(fns, q, n, geom, max_iter)
        iters += it
        err_min = min(err_min, err)
        if err > 1e-9:
            continue
        cand = sol.reshape(4, n)
        if limit_violation(cand, geom) <= LIMIT_TOL:
            qsol = cand
            break
        closed_outside = cand if closed_outside is None else closed_outside
    if qsol is None:
        qsol = _bounded_closure(fns, q, n, geom)
    if qsol is None:
        if closed_outside is None:
            raise FKError(
                f"no closed pose for these actuated angles"
                f" (loop residual {err_min:.2e} after {iters} iterations)"
            )
        over = limit_violation(closed_outside, geom)
        names = ", ".join(active_limits(closed_outside, geom, tol=0.0)) or "a joint limit"
        raise FKError(f"the only closed pose found violates {names} by {over:.3g}")
    return _pose(fns, qsol, geom, iters, time.perf_counter() - t0)


def close(
    q: FloatArray, mesh: Mesh = FO9, geom: Geometry = DEFAULT_GEOMETRY, max_iter: int = 50
) -> FloatArray:
    """Project a joint array onto the loop closure by minimum-norm Gauss-Newton over all joints.

    Lengths are weighted in centimetres so that the step spreads over angles and
    rods alike. Raises :class:`FKError` if the loops do not close.
    """
    fns = kinematics_functions(mesh, geom)
    n = mesh.n_links
    scale = joint_scale(n)
    x = np.asarray(q, float).reshape(-1).copy()
    err = np.inf
    for _ in range(max_iter):
        r = np.array(fns["res24"](x)).ravel()
        err = float(np.max(np.abs(r)))
        if err <= TOL_M:
            break
        J = np.array(fns["jac24"](x)) * scale
        x -= scale * np.linalg.lstsq(J, r, rcond=1e-10)[0]
    if err > 1e-9:
        raise FKError(f"could not close the loops (residual {err:.2e})")
    return x.reshape(4, n)
