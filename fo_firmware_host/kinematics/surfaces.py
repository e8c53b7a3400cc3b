"""Wanted surfaces z = f(x, y) in the base frame, with gradient and unit normal.

Each surface evaluates in numpy (``height``, ``gradient``, ``normal``) and, for
the solvers, symbolically in casadi (``symbolic``), with its numbers passed
as parameters so one compiled problem serves a whole family (``family``,
``params``). Units: metres; curvatures A, B, rho in 1/m.

- :class:`Paraboloid`: z = A x^2 + B y^2 + h/2 (the paper's section 4).
- :class:`Sphere`, :class:`Cylinder`: the exact sphere / cylinder of signed
  curvature rho touching node 1's top, z = h/2 + rho s / (1 + sqrt(1 - rho^2 s))
  with s = x^2 + y^2 or s = x^2. rho > 0 is a bowl (centre of curvature
  above), rho < 0 a dome. Outside its domain (rho^2 s > 1) the surface does
  not exist: numpy gives NaN; the symbolic form is continued (the root is
  clamped) only so that an optimiser can step back.
- :class:`FunctionSurface`: any f with its gradient, as Python callables.

The paraboloid, sphere and cylinder share one symbolic family, ``quadric``:
z = z0 + A x^2 + B y^2 + rho s / (1 + sqrt(1 - rho^2 s)), s = cx x^2 + cy y^2,
parameters ``[A, B, rho, cx, cy, z0]``; so one compiled problem (built once per
machine, :mod:`.compiled`) serves every shape of the paper. Its domain rows
1 - rho^2 s are identically 1 for a paraboloid.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .geometry import DEFAULT_GEOMETRY

FloatArray = NDArray[np.float64]
Z0 = 0.5 * DEFAULT_GEOMETRY.h  # node 1's top surface sits at h/2
_CLAMP = 1e-6  # smallest root argument of the symbolic sphere / cylinder
#: A node's surface point counts as inside a sphere's / cylinder's domain when the root
#: argument 1 - rho^2 s (= cos^2 of the surface's tilt there) is at least this: tilt <= 84.3
#: deg, 10^4 times the clamp above, so the clamp is never active at a solution
#: (docs/kinematics.md, "Rendered").
DOMAIN_MARGIN = 0.01


class Surface(ABC):
    """A surface z = f(x, y)."""

    #: name of the symbolic family (surfaces of one family share a compiled problem)
    family: str = "surface"

    @abstractmethod
    def params(self) -> FloatArray:
        """The numbers of this surface within its family."""

    @abstractmethod
    def height(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """f(x, y), m."""

    @abstractmethod
    def gradient(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(df/dx, df/dy)."""

    @abstractmethod
    def symbolic(self, x: Any, y: Any, p: Any) -> tuple[Any, Any, Any]:
        """casadi (f, df/dx, df/dy) at symbolic x, y with family parameters p."""

    def with_params(self, p: FloatArray) -> Surface:
        """The member of this family with parameters ``p``."""
        raise NotImplementedError(f"{type(self).__name__} has no parameters")

    #: whether the surface exists only on part of the plane (then :meth:`domain` matters)
    has_domain: bool = False
    #: whether the family's symbolic form has domain rows (:meth:`symbolic_domain`)
    family_domain: bool = False

    def domain(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """How far inside the domain (x, y) lies: >= DOMAIN_MARGIN counts as inside; inf if the
        surface is defined everywhere."""
        return np.full(np.broadcast(np.asarray(x), np.asarray(y)).shape, np.inf)

    def symbolic_domain(self, x: Any, y: Any, p: Any) -> Any:
        """casadi form of :meth:`domain` (for families with ``family_domain``)."""
        raise NotImplementedError(f"{type(self).__name__} is defined everywhere")

    def normal(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """Unit normal (-fx, -fy, 1) / norm, shape ``x.shape + (3,)``."""
        fx, fy = self.gradient(np.asarray(x, float), np.asarray(y, float))
        n = np.stack([-fx, -fy, np.ones_like(fx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def describe(self) -> str:
        """One short human-readable line."""
        return repr(self)


class _QuadricFamily(Surface):
    """The shared symbolic family of :class:`Paraboloid`, :class:`Sphere` and :class:`Cylinder`."""

    family = "quadric"
    family_domain = True

    def symbolic(self, x: Any, y: Any, p: Any) -> tuple[Any, Any, Any]:
        A, B, rho, cx, cy, z0 = (p[k] for k in range(6))
        s = cx * x**2 + cy * y**2
        root = ca.sqrt(ca.fmax(1.0 - rho**2 * s, _CLAMP))
        k = rho / root
        z = z0 + A * x**2 + B * y**2 + rho * s / (1.0 + root)
        return z, 2 * A * x + k * cx * x, 2 * B * y + k * cy * y

    def symbolic_domain(self, x: Any, y: Any, p: Any) -> Any:
        return 1.0 - p[2] ** 2 * (p[3] * x**2 + p[4] * y**2)


@dataclass(frozen=True)
class Paraboloid(_QuadricFamily):
    """z = A x^2 + B y^2 + z0 (A, B in 1/m; positive values bend the surface up)."""

    A: float
    B: float
    z0: float = Z0

    def params(self) -> FloatArray:
        return np.array([self.A, self.B, 0.0, 0.0, 0.0, self.z0])

    def with_params(self, p: FloatArray) -> Paraboloid:
        return Paraboloid(float(p[0]), float(p[1]), float(p[5]))

    def height(self, x: FloatArray, y: FloatArray) -> FloatArray:
        return np.asarray(self.A * x**2 + self.B * y**2 + self.z0)

    def gradient(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        return np.asarray(2 * self.A * x), np.asarray(2 * self.B * y)

    def describe(self) -> str:
        return f"paraboloid A={self.A:g} B={self.B:g} 1/m"


@dataclass(frozen=True)
class _Quadric(_QuadricFamily):
    """Exact sphere or cylinder of signed curvature rho (1/m) through (0, 0, z0)."""

    rho: float
    z0: float = Z0
    _cyl: bool = field(default=False, init=False, repr=False)
    has_domain = True

    def params(self) -> FloatArray:
        return np.array([0.0, 0.0, self.rho, 1.0, 0.0 if self._cyl else 1.0, self.z0])

    def with_params(self, p: FloatArray) -> _Quadric:
        return type(self)(float(p[2]), float(p[5]))

    def _s(self, x: Any, y: Any) -> Any:
        return x**2 if self._cyl else x**2 + y**2

    def domain(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """The root argument 1 - rho^2 s (cos^2 of the surface's tilt; < 0 outside)."""
        return np.asarray(1.0 - self.rho**2 * self._s(np.asarray(x, float), np.asarray(y, float)))

    def height(self, x: FloatArray, y: FloatArray) -> FloatArray:
        s = self._s(np.asarray(x, float), np.asarray(y, float))
        with np.errstate(invalid="ignore"):
            root = np.sqrt(1.0 - self.rho**2 * s)
        return np.asarray(self.z0 + self.rho * s / (1.0 + root))

    def gradient(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        x, y = np.asarray(x, float), np.asarray(y, float)
        with np.errstate(invalid="ignore", divide="ignore"):
            k = self.rho / np.sqrt(1.0 - self.rho**2 * self._s(x, y))
        return k * x, (np.zeros_like(y) if self._cyl else k * y) + 0.0 * k

    def describe(self) -> str:
        kind = "cylinder" if self._cyl else "sphere"
        shape = "bowl" if self.rho > 0 else "dome" if self.rho < 0 else "flat"
        return f"{kind} rho={self.rho:g} 1/m ({shape})"


@dataclass(frozen=True)
class Sphere(_Quadric):
    """Exact sphere z = z0 + rho s / (1 + sqrt(1 - rho^2 s)), s = x^2 + y^2."""


@dataclass(frozen=True)
class Cylinder(_Quadric):
    """Exact cylinder about the y axis: as :class:`Sphere` with s = x^2."""

    _cyl: bool = field(default=True, init=False, repr=False)


@dataclass(frozen=True, eq=False)
class FunctionSurface(Surface):
    """Any z = f(x, y) given as numpy callables ``f(x, y)`` and ``grad(x, y) -> (fx, fy)``.

    The solvers first try to trace ``f`` and ``grad`` with casadi symbols (works
    for plain arithmetic and casadi functions); otherwise they wrap the
    callables as casadi callbacks with finite-difference second derivatives.
    """

    f: Callable[[Any, Any], Any]
    grad: Callable[[Any, Any], tuple[Any, Any]]
    name: str = "function"

    @property
    def family(self) -> str:  # type: ignore[override]
        return f"function:{id(self)}"

    def params(self) -> FloatArray:
        return np.zeros(0)

    def height(self, x: FloatArray, y: FloatArray) -> FloatArray:
        return np.asarray(self.f(np.asarray(x, float), np.asarray(y, float)), dtype=float)

    def gradient(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        fx, fy = self.grad(np.asarray(x, float), np.asarray(y, float))
        return np.asarray(fx, float) + 0.0 * x, np.asarray(fy, float) + 0.0 * y

    def symbolic(self, x: Any, y: Any, p: Any) -> tuple[Any, Any, Any]:
        """Trace f and grad with casadi symbols; with MX symbols fall back to a callback."""
        kind = type(x)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                z = self.f(x, y)
                fx, fy = self.grad(x, y)
            return kind(z), kind(fx), kind(fy)
        except Exception as exc:
            if kind is not ca.MX:
                raise TypeError(f"{self.name}: not traceable with casadi symbols") from exc
        out = _callbacks(self)(ca.vertcat(x, y))
        return out[0], out[1], out[2]

    def describe(self) -> str:
        return f"function surface {self.name}"


class _SurfaceCallback(ca.Callback):
    """casadi callback evaluating (f, fx, fy) of a :class:`FunctionSurface` in numpy."""

    def __init__(self, surface: FunctionSurface) -> None:
        ca.Callback.__init__(self)
        self.surface = surface
        self.construct(f"surface_{id(surface)}", {"enable_fd": True, "fd_method": "central"})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> Any:
        return ca.Sparsity.dense(2, 1)

    def get_sparsity_out(self, i: int) -> Any:
        return ca.Sparsity.dense(3, 1)

    def eval(self, arg: Any) -> Any:
        x, y = float(arg[0][0]), float(arg[0][1])
        z = float(self.surface.height(np.array(x), np.array(y)))
        fx, fy = self.surface.gradient(np.array(x), np.array(y))
        return [ca.DM([z, float(fx), float(fy)])]


_CALLBACKS: dict[int, _SurfaceCallback] = {}


def _callbacks(surface: FunctionSurface) -> _SurfaceCallback:
    cb = _CALLBACKS.get(id(surface))
    if cb is None:
        cb = _CALLBACKS[id(surface)] = _SurfaceCallback(surface)
    return cb
