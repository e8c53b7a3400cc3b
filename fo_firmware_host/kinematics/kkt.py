"""The KKT functions of one mode of the IK problem as dense numpy arrays (the warm paths' core).

How it works
------------
(x, p) -> gradient of f, constraints g and their Jacobian; (x, p, lam) -> the
Hessian of the Lagrangian f + lam . g. Native: the NLP library's own functions
(``nlp_grad_f``, ``nlp_jac_g``, ``nlp_hess_l``, the code IPOPT runs) called
through ctypes with preallocated buffers; the sparse outputs are scattered into
dense arrays by index arrays computed once (the Hessian comes as its upper
triangle and is written to both triangles in one scatter each). Without a
compiler, one casadi function (VM) gives the same four outputs.

Not part of the generated code (the cache key does not depend on this module).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import compiled

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _scatter(pattern: tuple[int, int, IntArray, IntArray]) -> tuple[int, int, IntArray, IntArray]:
    """(nrow, ncol, flat index of each nonzero, flat index of its transpose) of a pattern."""
    nrow, ncol, colind, row = pattern
    col = np.repeat(np.arange(ncol), np.diff(colind))
    return nrow, ncol, row * ncol + col, col * nrow + row


class KKT:
    """(x, p, lam) -> (grad f, g, jac g, Hessian of the Lagrangian) of one mode, dense numpy.

    Native (ctypes on the cached NLP library) or casadi's virtual machine as the fallback.
    Every call returns fresh arrays (the caller may keep them).
    """

    def __init__(self, library: Path | None, casadi_fn: Any = None) -> None:
        self.native = library is not None
        self._fn = casadi_fn
        if library is not None:
            fns = compiled.load_functions(library, ("nlp_grad_f", "nlp_jac_g", "nlp_hess_l"))
            self._gf, self._jg, self._hl = fns["nlp_grad_f"], fns["nlp_jac_g"], fns["nlp_hess_l"]
            self._j_shape = self._jg.out_patterns[1][:2]
            _, _, self._j_flat, _ = _scatter(self._jg.out_patterns[1])
            n, _, self._h_up, self._h_lo = _scatter(self._hl.out_patterns[0])
            self._n = n

    def __call__(
        self, x: FloatArray, p: FloatArray, lam: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        grad, g, J = self.first(x, p)
        return grad, g, J, self.hessian(x, p, lam)

    def first(self, x: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(grad f, g, jac g) alone (what a convergence test needs)."""
        if not self.native:
            grad, g, J, _ = (np.asarray(v) for v in self._fn(x, p, np.zeros(self._fn.size1_in(2))))
            return grad.ravel(), g.ravel(), J
        grad = self._gf(x, p)[1].copy()
        g_out, j_out = self._jg(x, p)
        J = np.zeros(self._j_shape)
        J.flat[self._j_flat] = j_out
        return grad, g_out.copy(), J

    def hessian(self, x: FloatArray, p: FloatArray, lam: FloatArray) -> FloatArray:
        """Hessian of the Lagrangian f + lam . g."""
        if not self.native:
            return np.asarray(self._fn(x, p, lam)[3])
        v = self._hl(x, p, 1.0, lam)[0]
        H = np.zeros((self._n, self._n))
        H.flat[self._h_up] = v
        H.flat[self._h_lo] = v
        return H
