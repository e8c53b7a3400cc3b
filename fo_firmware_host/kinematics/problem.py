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

Constraint vector of every mode: ``[loops (=0); the mode's equations (=0);
domain (>= DOMAIN_MARGIN)]``; the domain rows (one per node 2..N, only for
surfaces with a domain: sphere, cylinder) keep every surface point inside the
real surface with a margin (docs/kinematics.md, "Rendered").

Instant start: :meth:`Problem.load` loads the natively compiled solvers of all
four modes from the cache (:mod:`.compiled`), building them on first use; the
expressions are only built when something has to be compiled (or when no
compiler is available).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from . import compiled
from .geometry import DEFAULT_GEOMETRY, Geometry
from .kkt import KKT
from .mesh import Mesh
from .surfaces import DOMAIN_MARGIN, Surface
from .symbolic import kinematics_jobs, link_transforms, loop_residuals_24, node_frames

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
    dom: Any  # (N-1,) domain margins 1 - rho^2 s (empty for surfaces defined everywhere)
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
    d, a2, ortho, dom = [], [], [], []
    for T in frames[1:]:
        R, pc = T[:3, :3], T[:3, 3]
        ps = pc + 0.5 * geom.h * R[:, 2]
        xw, yw = cpsi * ps[0] - spsi * ps[1], spsi * ps[0] + cpsi * ps[1]
        z, fx, fy = surface.symbolic(xw, yw, sp)
        d.append(z - ps[2])
        if surface.family_domain:
            dom.append(surface.symbolic_domain(xw, yw, sp))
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
        dom=cse(ca.vertcat(*dom)) if dom else sym(0, 1),
        f_smooth=cse(OBJ_SCALE * (w_o * fo + kp * fp)),
        f_pos0=cse(OBJ_SCALE * w_o * fo),
        f_ori0=cse(OBJ_SCALE * kp * fp),
    )


def mode_parts(ex: Expressions, mode: str) -> tuple[Any, Any]:
    """(objective, constraints) of one mode: loops, the mode's equations, domain rows."""
    if mode == "smooth":
        return ex.f_smooth, ca.vertcat(ex.loops, ex.dom)
    if mode == "pos0":
        return ex.f_pos0, ca.vertcat(ex.loops, 1e3 * ex.d, ex.dom)
    if mode == "ori0":
        return ex.f_ori0, ca.vertcat(ex.loops, ex.ortho, ex.dom)
    if mode == "both0":
        return 0 * ex.f_smooth, ca.vertcat(ex.loops, 1e3 * ex.d, ex.ortho, ex.dom)
    raise ValueError(f"unknown mode {mode!r}")


def n_mode_equations(mode: str, n_free_nodes: int) -> int:
    """Equations a mode adds after the loops (d = 0: one per node; a = 0: two per node)."""
    return {"smooth": 0, "pos0": 1, "ori0": 2, "both0": 3}[mode] * n_free_nodes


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


#: Families whose compiled problem can be cached across processes (FunctionSurface
#: families are named after a Python object and cannot).
CACHED_FAMILIES = ("quadric",)


@dataclass(eq=False)
class Problem:
    """Solvers and KKT functions of one (mesh, surface family, geometry).

    :meth:`load` (called by the solvers) loads them from the compiled cache, building it on
    first use; ``build_s`` is how long that took in this process (0 when cached).
    """

    mesh: Mesh
    geom: Geometry
    family: str
    rep: Surface  # a member of the family (its parameters go in at solve time)
    lbx: FloatArray
    ubx: FloatArray
    span: FloatArray  # ubx - lbx, 1 where unbounded (the scale of "on a bound")
    build_s: float = 0.0
    _exprs: Expressions | None = None
    _solvers: dict[str, Any] = field(default_factory=dict)
    _kkt: dict[str, KKT] = field(default_factory=dict)
    _first: dict[str, Any] = field(default_factory=dict)
    _g_bounds: dict[str, tuple[FloatArray, FloatArray]] = field(default_factory=dict)

    @property
    def n_x(self) -> int:
        return 4 * self.mesh.n_links + 1

    @property
    def n_loop(self) -> int:
        return 6 * len(self.mesh.loops)

    @property
    def n_dom(self) -> int:
        """Domain rows (one per node 2..N for families with a domain)."""
        return self.mesh.n_nodes - 1 if self.rep.family_domain else 0

    def n_g(self, mode: str) -> int:
        return self.n_loop + n_mode_equations(mode, self.mesh.n_nodes - 1) + self.n_dom

    def g_bounds(self, mode: str) -> tuple[FloatArray, FloatArray]:
        """(lbg, ubg), read-only: equalities at 0, domain rows >= DOMAIN_MARGIN."""
        if mode not in self._g_bounds:
            n_eq = self.n_g(mode) - self.n_dom
            lbg = np.concatenate([np.zeros(n_eq), np.full(self.n_dom, DOMAIN_MARGIN)])
            ubg = np.concatenate([np.zeros(n_eq), np.full(self.n_dom, np.inf)])
            lbg.flags.writeable = ubg.flags.writeable = False
            self._g_bounds[mode] = (lbg, ubg)
        return self._g_bounds[mode]

    @property
    def exprs(self) -> Expressions:
        """The symbolic problem (built on first use: only needed to compile or without gcc)."""
        if self._exprs is None:
            try:
                self._exprs = build_expressions(self.mesh, self.rep, self.geom, ca.SX)
            except TypeError:
                self._exprs = build_expressions(self.mesh, self.rep, self.geom, ca.MX)
        return self._exprs

    @property
    def cacheable(self) -> bool:
        return self.family in CACHED_FAMILIES and compiled.available(self.mesh.n_nodes)

    def library(self, mode: str) -> Path:
        """Cache path of the compiled NLP functions of ``mode``."""
        digest = compiled.key("ik", _mesh_key(self.mesh), self.family, mode,
                              self.geom.as_dict(), IPOPT_OPTIONS)
        return compiled.library_path(f"fo_ik_{self.mesh.name}_{self.family}_{mode}", digest)

    def _casadi_solver(self, mode: str) -> Any:
        f, g = mode_parts(self.exprs, mode)
        nlp = {"x": self.exprs.x, "p": self.exprs.p, "f": f, "g": g}
        opts = dict(IPOPT_OPTIONS)
        if isinstance(self.exprs.x, ca.MX):
            opts["ipopt.hessian_approximation"] = "limited-memory"
        return ca.nlpsol(f"ik_{mode}", "ipopt", nlp, opts)

    def load(self) -> float:
        """Load every mode's solver and KKT function (building the cache on first use).

        Returns the build time in seconds (0 when everything was cached or loaded).
        """
        if self._solvers:
            return 0.0
        if self.cacheable:
            def writer(mode: str) -> compiled.Writer:
                return lambda path: compiled.write_nlp(self._casadi_solver(mode))(path)

            jobs = [(self.library(m), writer(m)) for m in MODES]
            jobs += kinematics_jobs(self.mesh, self.geom)
            what = f"{self.mesh.name} / {self.family}"
            try:
                self.build_s = compiled.build(jobs, what=what)
            except RuntimeError as exc:  # no working compiler: casadi's VM below
                print(f"fo: {exc}; solving uncompiled", file=sys.stderr)
            else:
                for m in MODES:
                    lib = self.library(m)
                    self._solvers[m] = ca.nlpsol(f"ik_{m}", "ipopt", str(lib), IPOPT_OPTIONS)
                    self._kkt[m] = KKT(lib)
                return self.build_s
        for m in MODES:
            self._solvers[m] = self._casadi_solver(m)
            self._kkt[m] = KKT(None, self.kkt_function(m))
        return self.build_s

    def solver(self, mode: str) -> Any:
        """The IPOPT solver of one mode."""
        self.load()
        return self._solvers[mode]

    def kkt(self, mode: str) -> KKT:
        """The KKT function of one mode (native when the compiled cache is in use)."""
        self.load()
        return self._kkt[mode]

    def kkt_function(self, mode: str) -> Any:
        """casadi function (x, p, lam) -> (grad f, g, jac g, hess L) (the uncompiled fallback)."""
        f, g = mode_parts(self.exprs, mode)
        x, p = self.exprs.x, self.exprs.p
        lam = type(x).sym("lam", g.shape[0])
        lag = f + ca.dot(lam, g)
        hess = ca.hessian(lag, x)[0]
        return ca.Function(f"fo_kkt_{mode}", [x, p, lam], [ca.gradient(f, x), g,
                                                           ca.jacobian(g, x), hess])

    def first_order(self, mode: str) -> Any:
        """casadi function (x, p) -> (f, grad f, g, jac g) of one mode (for scipy baselines)."""
        if mode not in self._first:
            f, g = mode_parts(self.exprs, mode)
            x, p = self.exprs.x, self.exprs.p
            self._first[mode] = ca.Function(
                f"fo_first_{mode}", [x, p], [f, ca.gradient(f, x), g, ca.jacobian(g, x)]
            )
        return self._first[mode]


def _mesh_key(mesh: Mesh) -> tuple[Any, ...]:
    return (mesh.name, mesh.links.tolist(), mesh.loops, mesh.tree)


def _bounds(mesh: Mesh, geom: Geometry) -> tuple[FloatArray, FloatArray]:
    lo, hi = geom.bounds(mesh.n_links)
    lo[3] /= L_UNIT
    hi[3] /= L_UNIT
    return np.append(lo.reshape(-1), -np.inf), np.append(hi.reshape(-1), np.inf)


@lru_cache(maxsize=32)
def _problem(mesh: Mesh, family: str, surface: Surface, geom: Geometry) -> Problem:
    lbx, ubx = _bounds(mesh, geom)
    span = np.where(np.isfinite(ubx - lbx), ubx - lbx, 1.0)
    return Problem(mesh, geom, family, surface, lbx, ubx, span)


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
