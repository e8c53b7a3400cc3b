"""The optimisation problem of eq. 13 in casadi, compiled once per mesh and surface family.

Decision vector ``x = [alpha; beta; tau; l / L_UNIT; psi]`` (lengths in cm so
that every entry is O(1); psi the free base yaw). Parameters ``p = [surface
params; ko; kp; eps_p; eps_o]``. Four *modes* share the expressions:

- ``smooth``: min ko Fo/(pi/2) + kp Fp, with the norms smoothed as
  sqrt(|v|^2 + eps^2) - eps, subject to loop closure (24 equations);
- ``pos0``:  d = 0 as 8 equality constraints, min the orientation term;
- ``ori0``:  every node normal along the surface normal (2 equations per node:
  the surface normal has no x or y component in the node frame), min the
  position term;
- ``both0``: d = 0 and a = 0, feasibility only.

The modes ``pos0`` / ``ori0`` are where the exact optimum of the non-smooth
problem lives when Fp or Fo vanish there; on them the remaining norm is
smooth. Loop positions are constrained in mm and d in mm (scaling only).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from . import compiled
from .geometry import DEFAULT_GEOMETRY, Geometry
from .mesh import Mesh
from .surfaces import Surface
from .symbolic import link_transforms, loop_residuals_24, node_frames

FloatArray = NDArray[np.float64]

L_UNIT = 1e-2  # decision variable unit of the rod lengths, m
OBJ_SCALE = 100.0  # the solver sees 100 F (F is O(0.01))
MODES = ("smooth", "pos0", "ori0", "both0")
_SERIES = 1e-4  # below this tan^2(a) the squared angle comes from its series


def angle_sq(s: Any, c: Any) -> Any:
    """atan2(sqrt(s), c)^2, smooth at s = 0 (exact series there), for c > 0."""
    u2 = s / (c**2 + 1e-300)
    series = u2 * (1.0 - u2 * (2.0 / 3.0 - u2 * 23.0 / 45.0))
    exact = ca.atan2(ca.sqrt(ca.fmax(s, 1e-24)), c) ** 2
    return ca.if_else(u2 < _SERIES, series, exact)


@dataclass
class Expressions:
    """The symbolic pieces of one problem (SX or MX)."""

    x: Any
    p: Any
    loops: Any  # 6 per loop, positions in mm
    d: Any  # (N-1,) position errors, m
    a2: Any  # (N-1,) squared orientation errors, rad^2
    ortho: Any  # 2 (N-1): surface normal's x, y in the node frames
    f_smooth: Any
    f_pos0: Any
    f_ori0: Any


def build_expressions(
    mesh: Mesh, surface: Surface, geom: Geometry, sym: Any = ca.SX
) -> Expressions:
    """Every expression of the problem for ``mesh`` and the family of ``surface``."""
    n = mesh.n_links
    n_par = len(surface.params())
    x = sym.sym("x", 4 * n + 1)
    p = sym.sym("p", n_par + 4)
    sp, ko, kp, eps_p, eps_o = p[:n_par], p[n_par], p[n_par + 1], p[n_par + 2], p[n_par + 3]
    q = ca.vertcat(x[: 3 * n], L_UNIT * x[3 * n : 4 * n])
    psi = x[4 * n]
    cpsi, spsi = ca.cos(psi), ca.sin(psi)
    links = link_transforms(q, mesh, geom)
    loops = loop_residuals_24(q, mesh, geom, pos_scale=1e3, T=links)
    frames = node_frames(q, mesh, geom, T=links)
    d, a2, ortho = [], [], []
    for T in frames[1:]:
        R, pc = T[:3, :3], T[:3, 3]
        ps = pc + 0.5 * geom.h * R[:, 2]
        xw, yw = cpsi * ps[0] - spsi * ps[1], spsi * ps[0] + cpsi * ps[1]
        z, fx, fy = surface.symbolic(xw, yw, sp)
        d.append(z - ps[2])
        nx_w, ny_w = -fx, -fy
        inv = 1.0 / ca.sqrt(fx**2 + fy**2 + 1.0)
        nb = ca.vertcat(cpsi * nx_w + spsi * ny_w, -spsi * nx_w + cpsi * ny_w, 1.0) * inv
        cx, cy, cz = ca.dot(nb, R[:, 0]), ca.dot(nb, R[:, 1]), ca.dot(nb, R[:, 2])
        a2.append(angle_sq(cx**2 + cy**2, cz))
        ortho += [cx, cy]
    dv, a2v = ca.vertcat(*d), ca.vertcat(*a2)
    fp = ca.sqrt(ca.sumsqr(dv) + eps_p**2) - eps_p
    fo = ca.sqrt(ca.sum1(a2v) + eps_o**2) - eps_o
    w_o = ko / (np.pi / 2)
    cse = ca.cse if sym is ca.SX else (lambda e: e)
    return Expressions(
        x=x,
        p=p,
        loops=cse(loops),
        d=cse(dv),
        a2=cse(a2v),
        ortho=cse(ca.vertcat(*ortho)),
        f_smooth=cse(OBJ_SCALE * (w_o * fo + kp * fp)),
        f_pos0=cse(OBJ_SCALE * w_o * fo),
        f_ori0=cse(OBJ_SCALE * kp * fp),
    )


def mode_parts(ex: Expressions, mode: str) -> tuple[Any, Any]:
    """(objective, equality constraints) of one mode."""
    if mode == "smooth":
        return ex.f_smooth, ex.loops
    if mode == "pos0":
        return ex.f_pos0, ca.vertcat(ex.loops, 1e3 * ex.d)
    if mode == "ori0":
        return ex.f_ori0, ca.vertcat(ex.loops, ex.ortho)
    if mode == "both0":
        return 0 * ex.f_smooth, ca.vertcat(ex.loops, 1e3 * ex.d, ex.ortho)
    raise ValueError(f"unknown mode {mode!r}")


IPOPT_OPTIONS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "print_time": False,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-10,
    "ipopt.constr_viol_tol": 1e-9,
    "ipopt.acceptable_tol": 1e-7,
    "ipopt.max_iter": 150,
    "ipopt.mu_strategy": "adaptive",
}


@dataclass
class Problem:
    """Compiled solvers and evaluation functions of one (mesh, surface family, geometry)."""

    mesh: Mesh
    geom: Geometry
    family: str
    symbolic_kind: str
    exprs: Expressions
    lbx: FloatArray
    ubx: FloatArray
    _solvers: dict[str, Any] = field(default_factory=dict)
    _kkt: dict[str, Any] = field(default_factory=dict)

    @property
    def n_x(self) -> int:
        return 4 * self.mesh.n_links + 1

    def _nlpsol(self, mode: str, build: bool) -> Any:
        f, g = mode_parts(self.exprs, mode)
        nlp = {"x": self.exprs.x, "p": self.exprs.p, "f": f, "g": g}
        opts = dict(IPOPT_OPTIONS)
        if self.symbolic_kind == "MX":
            opts["ipopt.hessian_approximation"] = "limited-memory"
            return ca.nlpsol(f"ik_{mode}", "ipopt", nlp, opts)
        name = f"fo_ik_{self.mesh.name}_{self.family}_{mode}".replace(":", "_")
        solver = ca.nlpsol(name, "ipopt", nlp, opts)
        lib = compiled.nlp_library(solver, build)
        return ca.nlpsol(name, "ipopt", lib, opts) if lib else solver

    def solver(self, mode: str) -> Any:
        """The IPOPT solver of one mode (built on first use; native functions if cached)."""
        if mode not in self._solvers:
            self._solvers[mode] = self._nlpsol(mode, build=False)
        return self._solvers[mode]

    def kkt_functions(self, mode: str) -> Any:
        """casadi function (x, p, lam) -> (grad f, g, jac g, hess L) for KKT Newton steps."""
        if mode not in self._kkt:
            f, g = mode_parts(self.exprs, mode)
            x, p = self.exprs.x, self.exprs.p
            lam = type(x).sym("lam", g.shape[0])
            lag = f + ca.dot(lam, g)
            grad = ca.gradient(f, x)
            hess = ca.hessian(lag, x)[0]
            name = f"fo_kkt_{self.mesh.name}_{self.family}_{mode}".replace(":", "_")
            self._kkt[mode] = ca.Function(name, [x, p, lam], [grad, g, ca.jacobian(g, x), hess])
        return self._kkt[mode]

    def first_order(self, mode: str) -> Any:
        """casadi function (x, p) -> (f, grad f, g, jac g) of one mode (for scipy baselines)."""
        key = f"first:{mode}"
        if key not in self._kkt:
            f, g = mode_parts(self.exprs, mode)
            x, p = self.exprs.x, self.exprs.p
            self._kkt[key] = ca.Function(
                f"fo_first_{mode}", [x, p], [f, ca.gradient(f, x), g, ca.jacobian(g, x)]
            )
        return self._kkt[key]

    def kkt(self, mode: str) -> Any:
        """The KKT function of one mode, natively compiled when a compiled twin is cached."""
        key = f"native:{mode}"
        if key not in self._kkt:
            self._kkt[key] = compiled.load(self.kkt_functions(mode))
        return self._kkt[key]

    def precompile(self, modes: tuple[str, ...] = MODES) -> None:
        """Compile the KKT and NLP functions of ``modes`` (slow, once per machine)."""
        for mode in modes:
            self._kkt[f"native:{mode}"] = compiled.precompile(self.kkt_functions(mode))
            if self.symbolic_kind == "SX":
                self._solvers[mode] = self._nlpsol(mode, build=True)

    def n_g(self, mode: str) -> int:
        return int(mode_parts(self.exprs, mode)[1].shape[0])


def _bounds(mesh: Mesh, geom: Geometry) -> tuple[FloatArray, FloatArray]:
    lo, hi = geom.bounds(mesh.n_links)
    lo[3] /= L_UNIT
    hi[3] /= L_UNIT
    return np.append(lo.reshape(-1), -np.inf), np.append(hi.reshape(-1), np.inf)


@lru_cache(maxsize=32)
def _problem(mesh: Mesh, family: str, surface: Surface, geom: Geometry) -> Problem:
    lbx, ubx = _bounds(mesh, geom)
    try:
        ex = build_expressions(mesh, surface, geom, ca.SX)
        kind = "SX"
    except TypeError:
        ex = build_expressions(mesh, surface, geom, ca.MX)
        kind = "MX"
    return Problem(mesh, geom, family, kind, ex, lbx, ubx)


_FAMILY_REP: dict[str, Surface] = {}


def problem_for(mesh: Mesh, surface: Surface, geom: Geometry = DEFAULT_GEOMETRY) -> Problem:
    """The cached problem of the surface's family (its parameters go in at solve time)."""
    rep = _FAMILY_REP.setdefault(surface.family, surface)
    return _problem(mesh, surface.family, rep, geom)


def pack(q: FloatArray, psi: float) -> FloatArray:
    """Decision vector of a joint array (4, n) and a yaw."""
    x = np.asarray(q, float).copy()
    x[3] /= L_UNIT
    return np.append(x.reshape(-1), psi)


def unpack(x: FloatArray, n_links: int) -> tuple[FloatArray, float]:
    """(joint array (4, n), yaw) of a decision vector."""
    q = np.asarray(x[:-1], float).reshape(4, n_links).copy()
    q[3] *= L_UNIT
    return q, float(x[-1])


def parameters(surface: Surface, ko: float, kp: float, eps_p: float, eps_o: float) -> FloatArray:
    """Parameter vector p of a solve."""
    return np.concatenate([surface.params(), [ko, kp, eps_p, eps_o]])
