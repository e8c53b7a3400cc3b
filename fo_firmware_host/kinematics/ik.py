"""Inverse kinematics of eq. 13: a wanted surface -> joint values (cold solve and warm re-solve).

How it works
------------
The problem is min F = ko Fo/(pi/2) + kp Fp/1m over the 48 joints and the base
yaw psi, subject to the loop closure (24 independent equations) and the 96
joint limits (:mod:`.problem` holds the casadi expressions; IPOPT solves them
with exact Hessians). Three things make it hard, and each has its answer:

1. *Non-smooth norms.* Fp = |d| and Fo = |a| have kinks exactly where optima
   like to sit (Fp = 0 is typical for small ko). We smooth each norm as
   sqrt(|v|^2 + eps^2) - eps and continue eps down (two stages), then
   *polish*: the exact optimum lies in one of the smooth pieces ``smooth``
   (both norms > 0), ``pos0`` (d = 0 as constraints), ``ori0`` (a = 0) or
   ``both0``; each piece is a smooth problem, solved from the continuation
   result, and the best point by the true F wins.
2. *The singular flat pose* (constraint Jacobian rank 20 of 24). No start sits
   there: every start bends each link by half the change of the surface slope
   along it (α = β), then is projected onto the loop closure.
3. *Yaw branches.* Minima branch on the base yaw; we start at psi = 0, 45 and
   90 degrees and keep the best.

The result is projected onto the closure once more (Newton, free joints
only), clipped into the limits, and evaluated independently in numpy: F, the
48 loop equations, the limits. ``ko = 0`` has a whole manifold of optima
(d = 0 leaves 16 DoF); we return the lexicographic one: among the poses with
d = 0, the one of least Fo.

Warm re-solve (:func:`resolve`) keeps the previous solution's piece and its
active limits and runs Newton on the KKT equations of that smooth piece from
the previous point and multipliers (a few ~0.2 ms iterations). It checks the
result (limits, multiplier signs, and for a kink piece the subgradient
condition |lambda| <= weight that keeps the kink optimal) and falls back to an
IPOPT solve from the previous point when any check fails.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.errors import HostError
from protocol.errors import FOError

from . import bodies
from .fk import joint_scale
from .geometry import DEFAULT_GEOMETRY, Geometry, active_limits, flat_pose, limit_violation
from .mesh import FO9, Mesh
from .problem import KKT, OBJ_SCALE, Problem, pack, parameters, problem_for, unpack
from .solution import IKSolution
from .surfaces import DOMAIN_MARGIN, Surface
from .symbolic import kinematics_functions
from .transforms import node_frames, node_normals, rot, surface_points

FloatArray = NDArray[np.float64]

YAW_STARTS_DEG: tuple[float, ...] = (0.0, 45.0, 90.0)
EPS_STAGES: tuple[tuple[float, float], ...] = ((1e-4, 1e-3),)  # continuation stages (m, rad)
EPS_POLISH = (1e-12, 1e-10)
KINK_P = 2e-5  # Fp below this (m) after continuation: try the d = 0 piece
KINK_O = 2e-4  # Fo below this (rad): try the a = 0 piece
CLOSURE_TOL = 1e-12
STALE_HESSIAN_BELOW = 1e-4  # warm Newton: after a step shorter than this, keep the Hessian


class IKError(HostError):
    """The inverse kinematics found no closed pose within the limits."""


@dataclass(frozen=True)
class Evaluation:
    """True (unsmoothed) figures of one pose, computed in numpy."""

    q: FloatArray
    yaw: float
    frames: FloatArray  # (N, 4, 4) node frames, base frame
    nodes: FloatArray
    normals: FloatArray
    d: FloatArray
    a: FloatArray
    Fp: float
    Fo: float
    F: float
    loop_residual_m: float
    limit_violation: float
    domain: FloatArray  # (N-1,) 1 - rho^2 s per node (inf: the surface has no domain)

    @property
    def domain_margin(self) -> float:
        return float(np.min(self.domain)) if self.domain.size else float("inf")


def evaluate(
    q: FloatArray, yaw: float, surface: Surface, ko: float, kp: float, mesh: Mesh, geom: Geometry
) -> Evaluation:
    """Errors of eq. 9-13 for the joint array ``q`` and base yaw ``yaw``."""
    fns = kinematics_functions(mesh, geom)
    flat = q.reshape(-1)
    frames = fns["frames"](flat).reshape(mesh.n_nodes, 4, 4)
    ps, normals = surface_points(frames, geom), node_normals(frames)
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = c * ps[1:, 0] - s * ps[1:, 1], s * ps[1:, 0] + c * ps[1:, 1]  # Rz(yaw) p
    d = surface.height(x, y) - ps[1:, 2]
    fx, fy = surface.gradient(x, y)
    r0, r1, r2 = c * normals[1:, 0] - s * normals[1:, 1], s * normals[1:, 0] + c * normals[1:, 1], \
        normals[1:, 2]
    # angle between r and the normal (-fx, -fy, 1): atan2(|r x n|, r . n), unnormalised n
    cx, cy, cz = -fy * r2 - r1, r0 + fx * r2, -r0 * fy + r1 * fx
    a = np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), r2 - fx * r0 - fy * r1)
    fp, fo = math.sqrt(d @ d), math.sqrt(a @ a)
    res = float(np.abs(fns["res48"](flat)).max())
    dom = np.asarray(surface.domain(x, y), dtype=float)
    return Evaluation(
        q, yaw, frames, ps, normals, d, a, fp, fo, ko * fo / (np.pi / 2) + kp * fp, res,
        limit_violation(q, geom), dom,
    )


def check(
    sol: IKSolution, surface: Surface, mesh: Mesh = FO9, geom: Geometry = DEFAULT_GEOMETRY
) -> IKSolution:
    """``sol`` with its physical checks filled in: domain margin and body clearance (numpy
    reference kinematics: any geometry, nothing to compile)."""
    q = np.stack([sol.alpha, sol.beta, sol.tau, sol.l])
    frames = node_frames(q, mesh, geom)
    pw = surface_points(frames, geom)[1:] @ rot(2, sol.yaw)[:3, :3].T
    dom = np.asarray(surface.domain(pw[:, 0], pw[:, 1]), dtype=float)
    c = bodies.clearance(frames, mesh, geom)
    return replace(sol, domain_margin=float(np.min(dom)), min_clearance_mm=c.min_mm,
                   clearance_between=c.between)


def initial_guess(surface: Surface, yaw: float, mesh: Mesh, geom: Geometry) -> FloatArray:
    """A closed start away from the flat pose: each link bends by the surface's slope change."""
    q = flat_pose(mesh.n_links, geom)
    pts = mesh.grid.astype(float) * geom.spacing
    c, s = np.cos(yaw), np.sin(yaw)
    world = pts @ np.array([[c, -s], [s, c]]).T
    fx, fy = surface.gradient(world[:, 0], world[:, 1])
    grad_base = np.stack([c * fx + s * fy, -s * fx + c * fy], axis=1)  # gradient in base axes
    i, j = mesh.links[:, 0], mesh.links[:, 1]
    u = np.stack([np.cos(mesh.psi), np.sin(mesh.psi)], axis=1)
    theta_i = -np.arctan(np.sum(grad_base[i] * u, axis=1))
    theta_j = -np.arctan(np.sum(grad_base[j] * u, axis=1))
    bend = np.nan_to_num(0.5 * (theta_j - theta_i))
    q[0] = q[1] = np.clip(bend, -0.9 * geom.alpha_max, 0.9 * geom.alpha_max)
    try:
        from .fk import close

        q = close(q, mesh, geom)
    except FOError:
        pass
    lo, hi = geom.bounds(mesh.n_links)
    return np.clip(q, lo, hi)


def _ipopt(
    prob: Problem, mode: str, x0: FloatArray, p: FloatArray, lam_g: FloatArray | None = None
) -> dict[str, Any]:
    solver = prob.solver(mode)
    n_g = prob.n_g(mode)
    lbg, ubg = prob.g_bounds(mode)
    args: dict[str, Any] = {
        "x0": x0,
        "p": p,
        "lbx": prob.lbx,
        "ubx": prob.ubx,
        "lbg": lbg,
        "ubg": ubg,
    }
    if lam_g is not None and lam_g.size == n_g:
        args["lam_g0"] = lam_g
    out = solver(**args)
    stats = solver.stats()
    return {
        "x": np.array(out["x"]).ravel(),
        "lam_g": np.array(out["lam_g"]).ravel(),
        "lam_x": np.array(out["lam_x"]).ravel(),
        "ok": bool(stats["success"]) or stats["return_status"] == "Solved_To_Acceptable_Level",
        "status": str(stats["return_status"]),
        "iters": int(stats["iter_count"]),
    }


def _slsqp(
    prob: Problem, mode: str, x0: FloatArray, p: FloatArray, lam_g: FloatArray | None = None
) -> dict[str, Any]:
    """The baseline backend: scipy SLSQP on the same problem, exact casadi first derivatives."""
    from fo_firmware_host.extras import requires_extra

    with requires_extra("scipy"):
        from scipy.optimize import minimize

    fn = prob.first_order(mode)
    cache: dict[bytes, list[Any]] = {}

    def ev(x: FloatArray) -> list[Any]:
        k = x.tobytes()
        if k not in cache:
            cache.clear()
            cache[k] = [np.asarray(v) for v in fn(x, p)]
        return cache[k]

    bounds = [
        (lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
        for lo, hi in zip(prob.lbx, prob.ubx, strict=True)
    ]
    n_eq = prob.n_g(mode) - prob.n_dom
    cons = [
        {"type": "eq", "fun": lambda x: ev(x)[2].ravel()[:n_eq], "jac": lambda x: ev(x)[3][:n_eq]},
        {"type": "ineq", "fun": lambda x: ev(x)[2].ravel()[n_eq:] - DOMAIN_MARGIN,
         "jac": lambda x: ev(x)[3][n_eq:]},
    ][: 2 if prob.n_dom else 1]
    res = minimize(
        lambda x: float(ev(x)[0].item()),
        x0,
        jac=lambda x: ev(x)[1].ravel(),
        method="SLSQP",
        bounds=bounds,
        constraints=cons,
        options={"maxiter": 500, "ftol": 1e-12},
    )
    n_g = prob.n_g(mode)
    return {
        "x": np.asarray(res.x),
        "lam_g": np.zeros(n_g),
        "lam_x": np.zeros(prob.n_x),
        "ok": bool(res.success),
        "status": f"SLSQP: {res.message}",
        "iters": int(res.nit),
    }


_BACKENDS = {"ipopt": _ipopt, "slsqp": _slsqp}


def _finish_closure(q: FloatArray, mesh: Mesh, geom: Geometry) -> FloatArray:
    """Newton projection of q onto the closure over the joints not at a limit, then clip."""
    fns = kinematics_functions(mesh, geom)
    lo, hi = geom.bounds(mesh.n_links)
    x = np.clip(q, lo, hi).reshape(-1).copy()
    span = (hi - lo).reshape(-1)
    free = ((x - lo.reshape(-1)) > 1e-9 * span) & ((hi.reshape(-1) - x) > 1e-9 * span)
    scale = joint_scale(mesh.n_links)[free]
    for _ in range(6):
        r = np.array(fns["res24"](x)).ravel()
        if np.max(np.abs(r)) <= CLOSURE_TOL:
            break
        J = np.array(fns["jac24"](x))[:, free] * scale
        x[free] -= scale * np.linalg.lstsq(J, r, rcond=1e-12)[0]
    return np.clip(x.reshape(q.shape), lo, hi)


@dataclass
class _Candidate:
    ev: Evaluation
    mode: str
    x: FloatArray
    lam_g: FloatArray
    lam_x: FloatArray
    iters: int
    status: str

    _clearance: bodies.Clearance | None = None

    def feasible(self) -> bool:
        return bool(
            self.ev.loop_residual_m <= 1e-9
            and self.ev.limit_violation <= 1e-9
            and self.ev.domain_margin >= DOMAIN_MARGIN * (1.0 - 1e-6)
            and np.isfinite(self.ev.F)
        )

    def clearance(self, mesh: Mesh, geom: Geometry) -> bodies.Clearance:
        if self._clearance is None:
            self._clearance = bodies.clearance(self.ev.frames, mesh, geom)
        return self._clearance


def _candidate(
    prob: Problem, out: dict[str, Any], mode: str, surface: Surface, ko: float, kp: float
) -> _Candidate:
    mesh, geom = prob.mesh, prob.geom
    q, yaw = unpack(out["x"], mesh.n_links)
    q = _finish_closure(q, mesh, geom)
    ev = evaluate(q, yaw, surface, ko, kp, mesh, geom)
    return _Candidate(ev, mode, out["x"], out["lam_g"], out["lam_x"], out["iters"], out["status"])


LEX_TOL_M = 1e-9  # ko = 0: positions this close count as exact, then least Fo wins


def _best(
    cands: list[_Candidate], ko: float, bodies_of: tuple[Mesh, Geometry] | None = None
) -> _Candidate:
    """The best feasible candidate by F; with ``bodies_of`` a collision-free one first."""
    ok = [c for c in cands if c.feasible()]
    pool = ok or cands
    if bodies_of is not None and ok:
        clear = [c for c in ok if c.clearance(*bodies_of).clear]
        pool = clear or ok

    def key(c: _Candidate) -> tuple[float, float]:
        f = c.ev.F if np.isfinite(c.ev.F) else np.inf
        if ko == 0.0:  # lexicographic: exact positions first, then the least orientation error
            return (0.0, c.ev.Fo) if c.ev.Fp <= LEX_TOL_M else (1.0, f)
        return (f, c.ev.loop_residual_m)

    return min(pool, key=key)


def _polish(
    prob: Problem, start: _Candidate, surface: Surface, ko: float, kp: float, backend: str = "ipopt"
) -> list[_Candidate]:
    """Solve the smooth pieces of the exact problem from a continuation result.

    The kink pieces (d = 0, a = 0) are always tried: their optimum is feasible
    for the exact problem, and the best point by the true F wins. The plain
    piece is only polished where both norms are clearly off their kinks (it
    wanders otherwise).
    """
    ev = start.ev
    eps_p, eps_o = EPS_STAGES[-1]
    modes = ["pos0"]
    if ko > 0.0:
        modes.append("ori0")
    if ev.Fp > 10 * eps_p and (ev.Fo > 10 * eps_o or ko == 0.0):
        modes.append("smooth")
    if ev.Fp < KINK_P and ev.Fo < KINK_O:
        modes.append("both0")
    out = []
    for mode in modes:
        # ko = 0: the lexicographic optimum (least Fo among the d = 0 poses)
        ko_obj = 1.0 if (mode == "pos0" and ko == 0.0) else ko
        p = parameters(surface, ko_obj, kp, *EPS_POLISH)
        res = _BACKENDS[backend](prob, mode, start.x, p)
        out.append(_candidate(prob, res, mode, surface, ko, kp))
    return out


def _solution(
    best: _Candidate,
    ko: float,
    kp: float,
    t0: float,
    iters: int,
    geom: Geometry,
    mesh: Mesh | None = None,
    status: str = "{}",
) -> IKSolution:
    """The solution of a candidate; with ``mesh`` its bodies are checked for clearance.
    ``status`` is a format string around the candidate's own status."""
    ev = best.ev
    ok = best.feasible()
    c = best.clearance(mesh, geom) if mesh is not None else None
    own = best.status if ok else f"infeasible ({best.status}; loop {ev.loop_residual_m:.1e} m)"
    return IKSolution(
        alpha=ev.q[0].copy(),
        beta=ev.q[1].copy(),
        tau=ev.q[2].copy(),
        l=ev.q[3].copy(),
        yaw=float(np.arctan2(np.sin(ev.yaw), np.cos(ev.yaw))),
        nodes=ev.nodes,
        normals=ev.normals,
        d=ev.d,
        a=ev.a,
        F=ev.F,
        Fp=ev.Fp,
        Fo=ev.Fo,
        ko=float(ko),
        kp=float(kp),
        loop_residual_m=ev.loop_residual_m,
        converged=bool(ok),
        status=status.format(own),
        time_s=time.perf_counter() - t0,
        iterations=iters,
        active_limits=active_limits(ev.q, geom),
        mode=best.mode,
        lam_g=best.lam_g,
        domain_margin=ev.domain_margin,
        min_clearance_mm=c.min_mm if c is not None else float("nan"),
        clearance_between=c.between if c is not None else "",
    )


def solve(
    surface: Surface,
    ko: float,
    kp: float = 1.0,
    *,
    mesh: Mesh = FO9,
    geom: Geometry = DEFAULT_GEOMETRY,
    yaw_starts_deg: tuple[float, ...] = YAW_STARTS_DEG,
    backend: str = "ipopt",
) -> IKSolution:
    """Cold solve of eq. 13 for ``surface`` (multi-start over yaw, continuation, polish).

    ``backend`` "ipopt" (casadi, exact Hessians) or "slsqp" (scipy, the measured baseline).
    Among the feasible candidates a collision-free one wins over a colliding one.
    ``time_s`` of the result is the solve alone (loading or building the compiled
    problem is not counted: see :meth:`.problem.Problem.load`).
    """
    if ko < 0 or kp < 0 or (ko == 0 and kp == 0):
        raise IKError(f"weights must be >= 0 and not both zero (ko={ko}, kp={kp})")
    prob = problem_for(mesh, surface, geom)
    prob.load()
    t0 = time.perf_counter()
    iters = 0
    branches: list[_Candidate] = []
    for yaw_deg in yaw_starts_deg:
        yaw = float(np.radians(yaw_deg))
        x = pack(initial_guess(surface, yaw, mesh, geom), yaw)
        res: dict[str, Any] = {}
        for eps_p, eps_o in EPS_STAGES:
            res = _BACKENDS[backend](prob, "smooth", x, parameters(surface, ko, kp, eps_p, eps_o))
            iters += res["iters"]
            x = res["x"]
        branches.append(_candidate(prob, res, "smooth", surface, ko, kp))
    # polish the distinct branches within 50 % of the best one
    ranked = sorted(branches, key=lambda c: c.ev.F if np.isfinite(c.ev.F) else np.inf)
    f_best = ranked[0].ev.F
    cands = list(branches)
    done: list[float] = []
    for c in ranked:
        if not 1.5 * f_best + 1e-12 >= c.ev.F or any(
            abs(c.ev.F - f) <= 1e-6 * f + 1e-12 for f in done
        ):
            continue
        done.append(c.ev.F)
        polished = _polish(prob, c, surface, ko, kp, backend)
        iters += sum(p.iters for p in polished)
        cands += polished
    best = _best(cands, ko, (mesh, geom))
    return _solution(best, ko, kp, t0, iters, geom, mesh)


@dataclass
class _Piece:
    """The Newton system of one smooth piece at fixed active set: which variables sit on a
    bound, which constraint rows hold as equalities, and their targets."""

    prob: Problem
    mode: str
    p: FloatArray
    at_lo: NDArray[np.bool_]
    at_hi: NDArray[np.bool_]
    rows: NDArray[np.bool_]  # equalities, plus the domain rows that are active
    target: FloatArray  # right-hand side of each row (0, or DOMAIN_MARGIN)
    n_eq: int  # rows before the domain rows (inequalities)

    @property
    def fixed(self) -> NDArray[np.bool_]:
        return self.at_lo | self.at_hi

    def hold(self, x: FloatArray) -> FloatArray:
        """``x`` with the fixed variables put on their bounds."""
        return np.where(self.at_lo, self.prob.lbx, np.where(self.at_hi, self.prob.ubx, x))


def _piece(
    prob: Problem, mode: str, p: FloatArray, x: FloatArray, lam: FloatArray
) -> _Piece:
    """The active set a previous point (x, lam) implies: variables on a bound are held, domain
    rows with a (negative, lower-bound) multiplier are active."""
    at_lo = (x - prob.lbx) <= 1e-6 * prob.span
    at_hi = (prob.ubx - x) <= 1e-6 * prob.span
    lbg, _ = prob.g_bounds(mode)
    n_eq = lbg.size - prob.n_dom
    rows = np.ones(lbg.size, dtype=bool)
    rows[n_eq:] = lam[n_eq:] < -1e-9
    return _Piece(prob, mode, p, at_lo, at_hi, rows, lbg, n_eq)


def _solve_kkt(K: FloatArray, rhs: FloatArray) -> FloatArray:
    """The solution of the KKT system ``K sol = rhs`` (LU); where K is singular, the
    least-squares one. An unknown whose row and column of K are zero (a variable the
    problem does not depend on, e.g. the yaw of a sphere) is left out and gets 0: the
    minimum-norm answer for it, without the 10x dearer least squares on the whole system."""
    try:
        return np.asarray(np.linalg.solve(K, rhs), dtype=np.float64)
    except np.linalg.LinAlgError:
        pass
    live = K.any(axis=0) | K.any(axis=1)
    sol = np.zeros_like(rhs)
    if not live.all():
        try:
            sol[live] = np.linalg.solve(K[np.ix_(live, live)], rhs[live])
            return sol
        except np.linalg.LinAlgError:
            pass
    sol[live] = np.linalg.lstsq(K[np.ix_(live, live)], rhs[live], rcond=1e-12)[0]
    return sol


def _min_norm_step(J: FloatArray, r: FloatArray) -> FloatArray:
    """The minimum-norm solution of ``J step = r`` (J wide): J^T (J J^T)^-1 r, by least squares
    where the rows are dependent."""
    try:
        step = J.T @ np.linalg.solve(J @ J.T, r)
    except np.linalg.LinAlgError:  # dependent rows (e.g. the closure near the flat pose)
        step = np.linalg.lstsq(J, r, rcond=1e-12)[0]
    return np.asarray(step, dtype=np.float64)


def _newton(
    kkt: KKT, piece: _Piece, x: FloatArray, lam: FloatArray, max_iter: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, int, bool]:
    """Newton on the KKT equations of ``piece``: returns x, lam, grad f, jac g (of the last
    evaluation), iterations and whether it converged.

    A step shorter than 1e-8 ends the iteration without another evaluation: Newton
    converges quadratically, the residual after it is far below the tolerances. The
    Hessian is evaluated only where a step is taken, and not again after a step shorter
    than :data:`STALE_HESSIAN_BELOW` (the last step of a warm re-solve, ~1e-10): the
    Hessian has moved by that much, the next step's error is of the order of their
    product, as small as Newton's own. The gradient and the Jacobian are always fresh.
    """
    idx = np.flatnonzero(~piece.fixed)
    n_f, n_x = idx.size, piece.fixed.size
    h_free = (idx[:, None] * n_x + idx).ravel()  # flat indices of the free block of H
    active_ineq = piece.rows & (np.arange(piece.rows.size) >= piece.n_eq)
    ridx = np.flatnonzero(piece.rows)
    j_rows = (ridx[:, None] * n_x + idx).ravel()  # ... and of J's active rows, free columns
    x, lam = piece.hold(x), np.where(piece.rows, lam, 0.0)
    grad = J = np.zeros(0)
    H: FloatArray = np.zeros((n_f, n_f))
    last_step = np.inf
    for it in range(1, max_iter + 1):
        grad, g, J = kkt.first(x, piece.p)
        if active_ineq.any():  # an inequality row clearly off its bound holds no multiplier
            ridx = np.flatnonzero(piece.rows & ~(active_ineq & (g - piece.target > 1e-6)))
            j_rows = (ridx[:, None] * n_x + idx).ravel()
        m = ridx.size
        Ja = J.take(j_rows).reshape(m, n_f)
        ga = g[ridx] - piece.target[ridx]
        grad_f = grad[idx]
        if np.abs(ga).max() < 1e-10 and np.abs(grad_f + lam[ridx] @ Ja).max() < 1e-9:
            return x, lam, grad, J, it - 1, True
        if piece.mode == "both0":  # no objective: the nearest point of the equations'
            # solution manifold (minimum-norm Gauss-Newton; its rows are often dependent, and
            # more than the variables), multipliers 0
            step = -np.linalg.lstsq(Ja, ga, rcond=1e-12)[0]
            lam = np.zeros_like(lam)
        else:
            if last_step >= STALE_HESSIAN_BELOW:
                H = kkt.hessian(x, piece.p, lam).take(h_free).reshape(n_f, n_f)
            K = np.zeros((n_f + m, n_f + m))
            K[:n_f, :n_f] = H
            K[:n_f, n_f:] = Ja.T
            K[n_f:, :n_f] = Ja
            sol = _solve_kkt(K, -np.concatenate((grad_f, ga)))
            step = sol[:n_f]
            lam = np.zeros_like(lam)
            lam[ridx] = sol[n_f:]
        x = x.copy()
        x[idx] += step
        last_step = float(np.abs(step).max())
        if last_step < 1e-8:
            return x, lam, grad, J, it, True
    return x, lam, grad, J, max_iter, False


def _kink_ok(prob: Problem, mode: str, lam: FloatArray, ko: float, kp: float) -> bool:
    """Subgradient check: the kink piece stays optimal while |lambda| <= the norm's weight."""
    n_loop = prob.n_loop
    n_nodes = prob.mesh.n_nodes - 1
    ok = True
    if mode in ("pos0", "both0"):
        lam_d = lam[n_loop : n_loop + n_nodes] * 1e3  # constraint is 1e3 d
        ok &= (mode == "pos0" and ko == 0) or bool(
            np.linalg.norm(lam_d) <= OBJ_SCALE * kp * (1 + 1e-6)
        )
    if mode in ("ori0", "both0"):
        start = n_loop + (n_nodes if mode == "both0" else 0)
        lam_o = lam[start : start + 2 * n_nodes]
        ok &= bool(np.linalg.norm(lam_o) <= OBJ_SCALE * ko / (np.pi / 2) * (1 + 1e-6))
    return ok


def _warm_start(
    previous: IKSolution, surface: Surface, mesh: Mesh, geom: Geometry
) -> tuple[Problem, str, FloatArray, FloatArray, FloatArray | None]:
    """(problem, mode, x0, p, multipliers or None) of a warm start from ``previous``."""
    prob = problem_for(mesh, surface, geom)
    prob.load()
    mode = previous.mode or "smooth"
    q_prev = np.stack([previous.alpha, previous.beta, previous.tau, previous.l])
    x0 = pack(q_prev, previous.yaw)
    ko_obj = 1.0 if (mode == "pos0" and previous.ko == 0.0) else previous.ko
    p = parameters(surface, ko_obj, previous.kp, *EPS_POLISH)
    lam = previous.lam_g
    lam0 = lam if lam is not None and lam.size == prob.n_g(mode) else None
    return prob, mode, x0, p, lam0


def resolve(
    previous: IKSolution,
    surface: Surface,
    *,
    mesh: Mesh = FO9,
    geom: Geometry = DEFAULT_GEOMETRY,
    check_bodies: bool = True,
) -> IKSolution:
    """Warm re-solve for a slightly changed ``surface`` from ``previous``.

    Newton on the previous piece's KKT equations with primal active-set rounds
    (variables leaving their bounds are fixed, those whose bound multiplier has the
    wrong sign released; likewise the domain rows; each round from the last one's point),
    then the subgradient check of a
    kink piece; IPOPT from the previous point when any check fails. ``check_bodies``
    adds the clearance check of the result (~1-2 ms).
    """
    prob, mode, x0, p, lam0 = _warm_start(previous, surface, mesh, geom)
    t0 = time.perf_counter()
    ko, kp = previous.ko, previous.kp
    body_mesh = mesh if check_bodies else None
    if lam0 is not None:
        kkt = prob.kkt(mode)
        piece = _piece(prob, mode, p, x0, lam0)
        n_eq = piece.rows.size - prob.n_dom
        total = 0
        start, lam_start = x0, lam0
        for _ in range(4):  # active-set rounds, each from the last one's point
            x, lam, grad, J, it, conv = _newton(kkt, piece, start, lam_start, 8)
            total += it
            if not conv:
                break
            lam_x = -(grad + J.T @ lam)  # bound multipliers (IPOPT sign: > 0 at an upper bound)
            below, above = x < prob.lbx - 1e-12, x > prob.ubx + 1e-12
            wrong_lo, wrong_hi = piece.at_lo & (lam_x > 1e-9), piece.at_hi & (lam_x < -1e-9)
            q, yaw = unpack(x, mesh.n_links)
            ev = evaluate(q, yaw, surface, ko, kp, mesh, geom)
            dom_rows = piece.rows[n_eq:]
            enter = ~dom_rows & (ev.domain < DOMAIN_MARGIN * (1 - 1e-9))
            leave = dom_rows & (lam[n_eq:] > 1e-12)
            if below.any() or above.any() or wrong_lo.any() or wrong_hi.any() or enter.any() \
                    or leave.any():
                piece.at_lo = (piece.at_lo | below) & ~wrong_lo
                piece.at_hi = (piece.at_hi | above) & ~wrong_hi
                piece.rows[n_eq:] = (dom_rows | enter) & ~leave
                start, lam_start = x, lam
                continue
            if not _kink_ok(prob, mode, lam, ko, kp):
                break
            cand = _Candidate(ev, mode, x, lam, lam_x, total, "Solve_Succeeded")
            if ev.loop_residual_m > 1e-9:  # (rare) finish the closure like a cold solve
                cand = _candidate(prob, {"x": x, "lam_g": lam, "lam_x": lam_x, "iters": total,
                                         "status": "Solve_Succeeded"}, mode, surface, ko, kp)
            if cand.feasible():
                return _solution(cand, ko, kp, t0, total, geom, body_mesh, "warm Newton")
            break
    # fallback: IPOPT from the previous point, in the previous piece and the smooth one
    cands = []
    for m in dict.fromkeys([mode, "smooth"]):
        ko_m = 1.0 if (m == "pos0" and ko == 0.0) else ko
        res = _ipopt(prob, m, x0, parameters(surface, ko_m, kp, *EPS_POLISH))
        cands.append(_candidate(prob, res, m, surface, ko, kp))
    best = _best(cands, ko, (mesh, geom) if check_bodies else None)
    return _solution(best, ko, kp, t0, sum(c.iters for c in cands), geom, body_mesh,
                     "warm IPOPT ({})")


def _multipliers(kkt: KKT, piece: _Piece, x: FloatArray) -> FloatArray:
    """Least-squares constraint multipliers at ``x`` (stationarity on the free variables)."""
    lam = np.zeros(piece.rows.size)
    grad, _, J = kkt.first(x, piece.p)
    free = ~piece.fixed
    lam[piece.rows] = -np.linalg.lstsq(J[piece.rows][:, free].T, grad[free], rcond=None)[0]
    return lam


def _project_closure(q: FloatArray, fixed: NDArray[np.bool_], mesh: Mesh, geom: Geometry,
                     iters: int = 2) -> FloatArray:
    """Minimum-norm Gauss-Newton steps back onto the loop closure over the free joints."""
    fns = kinematics_functions(mesh, geom)
    x = q.reshape(-1).copy()
    free = np.flatnonzero(~fixed[:-1])
    scale = joint_scale(mesh.n_links)[free]
    for _ in range(iters):
        r = fns["res24"](x).ravel()
        if np.abs(r).max() <= CLOSURE_TOL:
            break
        J = fns["jac24"](x).take(free, axis=1) * scale
        x[free] -= scale * _min_norm_step(J, r)
    return x.reshape(q.shape)



def dk_step(
    previous: IKSolution,
    surface: Surface,
    *,
    mesh: Mesh = FO9,
    geom: Geometry = DEFAULT_GEOMETRY,
) -> IKSolution:
    """One differential-kinematics step: the joints for a slightly changed ``surface``.

    Pure and of fixed cost (for a loop calling it at hundreds of Hz): one Newton step
    of the previous piece's KKT equations at the new surface parameters (the first-order
    update of the optimum: its Jacobian is the sensitivity of the optimality conditions),
    the joints clipped into their limits, then two minimum-norm Gauss-Newton steps back
    onto the loop closure. The result carries the predicted errors d, a, F of the new
    pose, its multipliers for the next step, ``converged`` = closed and inside the
    limits and the domain, status "dk step". No clearance check, no fallback: call
    :func:`resolve` when the surface moved far or ``converged`` is False.
    """
    prob, mode, x0, p, lam0 = _warm_start(previous, surface, mesh, geom)
    t0 = time.perf_counter()
    kkt = prob.kkt(mode)
    lbg, _ = prob.g_bounds(mode)
    if lam0 is None:
        lam0 = _multipliers(kkt, _piece(prob, mode, p, x0, np.zeros(lbg.size)), x0)
    piece = _piece(prob, mode, p, x0, lam0)
    x, lam, _, _, it, _ = _newton(kkt, piece, x0, lam0, 1)
    x = np.clip(x, prob.lbx, prob.ubx)
    fixed = ((x - prob.lbx) <= 1e-9 * prob.span) | ((prob.ubx - x) <= 1e-9 * prob.span)
    q, yaw = unpack(x, mesh.n_links)
    q = _project_closure(q, fixed, mesh, geom)
    x = pack(q, yaw)
    ev = evaluate(q, yaw, surface, previous.ko, previous.kp, mesh, geom)
    cand = _Candidate(ev, mode, x, lam, np.zeros(prob.n_x), it, "dk step")
    return _solution(cand, previous.ko, previous.kp, t0, it, geom, status="dk step")
