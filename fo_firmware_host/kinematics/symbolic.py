"""The kinematics of :mod:`.transforms` as casadi expressions (for exact derivatives).

Works on casadi SX or MX symbols alike. ``q`` is a casadi column of length
``4 * n_links`` laid out as ``[alpha; beta; tau; l]`` (each a block of
``n_links``), i.e. ``q_numpy.reshape(-1)``.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from . import compiled
from .geometry import DEFAULT_GEOMETRY, Geometry
from .mesh import Mesh


def _rz(c: float, s: float) -> Any:
    return ca.DM([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def link_transform(alpha: Any, beta: Any, tau: Any, length: Any, psi: float, geom: Geometry) -> Any:
    """iTj of one link (4 x 4 casadi expression)."""
    ca_, sa = ca.cos(alpha), ca.sin(alpha)
    cb, sb = ca.cos(beta), ca.sin(beta)
    ct, st = ca.cos(tau), ca.sin(tau)
    ry_a = ca.vertcat(
        ca.horzcat(ca_, 0, sa, 0),
        ca.horzcat(0, 1, 0, 0),
        ca.horzcat(-sa, 0, ca_, 0),
        ca.horzcat(0, 0, 0, 1),
    )
    rx_t = ca.vertcat(
        ca.horzcat(1, 0, 0, 0),
        ca.horzcat(0, ct, -st, 0),
        ca.horzcat(0, st, ct, 0),
        ca.horzcat(0, 0, 0, 1),
    )
    ry_b = ca.vertcat(
        ca.horzcat(cb, 0, sb, 0),
        ca.horzcat(0, 1, 0, 0),
        ca.horzcat(-sb, 0, cb, 0),
        ca.horzcat(0, 0, 0, 1),
    )
    t_l = ca.vertcat(
        ca.horzcat(1, 0, 0, length),
        ca.horzcat(0, 1, 0, 0),
        ca.horzcat(0, 0, 1, 0),
        ca.horzcat(0, 0, 0, 1),
    )
    t_in = ca.DM([[1, 0, 0, geom.e], [0, 1, 0, 0], [0, 0, 1, geom.zb], [0, 0, 0, 1]])
    t_out = ca.DM([[1, 0, 0, geom.e], [0, 1, 0, 0], [0, 0, 1, -geom.zb], [0, 0, 0, 1]])
    c, s = float(np.round(np.cos(psi), 15)), float(np.round(np.sin(psi), 15))
    mid = ca.mtimes([t_in, ry_a, rx_t, t_l, ry_b, t_out])
    return ca.mtimes([_rz(c, s), mid, _rz(c, -s)])


def inverse(T: Any) -> Any:
    """Inverse of a homogeneous transform."""
    Rt = T[:3, :3].T
    return ca.vertcat(ca.horzcat(Rt, -ca.mtimes(Rt, T[:3, 3])), ca.DM([[0, 0, 0, 1]]))


def link_transforms(q: Any, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> list[Any]:
    """iTj of every link."""
    n = mesh.n_links
    psi = mesh.psi
    return [
        link_transform(q[k], q[n + k], q[2 * n + k], q[3 * n + k], float(psi[k]), geom)
        for k in range(n)
    ]


def _chain(T: list[Any], Ti: list[Any], steps: tuple[tuple[int, int], ...]) -> Any:
    P = ca.DM.eye(4)
    for link, sign in steps:
        P = ca.mtimes(P, T[link] if sign > 0 else Ti[link])
    return P


def loop_products(
    q: Any, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY, T: list[Any] | None = None
) -> list[Any]:
    """Product of link transforms around every loop (``T``: precomputed link transforms)."""
    T = link_transforms(q, mesh, geom) if T is None else T
    Ti = [inverse(t) for t in T]
    return [_chain(T, Ti, loop) for loop in mesh.loops]


def loop_residuals_24(
    q: Any,
    mesh: Mesh,
    geom: Geometry = DEFAULT_GEOMETRY,
    pos_scale: float = 1.0,
    T: list[Any] | None = None,
) -> Any:
    """6 per loop: ``pos_scale`` times the position of P, then vee((R - R^T) / 2)."""
    out = []
    for P in loop_products(q, mesh, geom, T):
        R = P[:3, :3]
        out += [
            pos_scale * P[:3, 3],
            0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]),
        ]
    return ca.vertcat(*out)


def loop_residuals_48(q: Any, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> Any:
    """The paper's 12 entries per loop (first 3 rows of P - I), row-major as in numpy."""
    out = []
    for P in loop_products(q, mesh, geom):
        D = P[:3, :] - ca.DM.eye(4)[:3, :]
        out += [D[r, c] for r in range(3) for c in range(4)]
    return ca.vertcat(*out)


def node_frames(
    q: Any, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY, T: list[Any] | None = None
) -> list[Any]:
    """Pose of every node in the base frame along the spanning tree (each from its parent)."""
    T = link_transforms(q, mesh, geom) if T is None else T
    Ti = [inverse(t) for t in T]
    by_path: dict[tuple[tuple[int, int], ...], Any] = {(): ca.DM.eye(4)}
    for path in sorted(mesh.tree, key=len)[1:]:  # a node's parent path is one step shorter
        link, sign = path[-1]
        by_path[path] = ca.mtimes(by_path[path[:-1]], T[link] if sign > 0 else Ti[link])
    return [by_path[path] for path in mesh.tree]


_KIN_NAMES = ("res24", "jac24", "passive24", "res48", "frames")


def _kinematics_casadi(mesh: Mesh, geom: Geometry) -> dict[str, Any]:
    q = ca.SX.sym("q", 4 * mesh.n_links)
    r24 = loop_residuals_24(q, mesh, geom)
    frames = ca.vertcat(*node_frames(q, mesh, geom))
    outs = {
        "res24": [r24],
        "jac24": [ca.jacobian(r24, q)],
        "passive24": [r24, ca.jacobian(r24, q[2 * mesh.n_links :])],
        "res48": [loop_residuals_48(q, mesh, geom)],
        "frames": [frames],
    }
    return {k: ca.Function(f"fo_kin_{k}", [q], v) for k, v in outs.items()}


def _kinematics_library(mesh: Mesh, geom: Geometry) -> Path:
    digest = compiled.key("kin", mesh.name, mesh.links.tolist(), mesh.loops, mesh.tree,
                          geom.as_dict())
    return compiled.library_path(f"fo_kin_{mesh.name}", digest)


def kinematics_jobs(mesh: Mesh, geom: Geometry) -> list[tuple[Path, compiled.Writer]]:
    """The compile job of the kinematics library (for a batch build with the solvers)."""
    if not compiled.available(mesh.n_nodes):
        return []

    def write(path: Path) -> None:
        compiled.write_functions(list(_kinematics_casadi(mesh, geom).values()))(path)

    return [(_kinematics_library(mesh, geom), write)]


class _Dense:
    """A kinematics function returning dense numpy arrays (one, or a tuple for several)."""

    def __init__(self, native: compiled.NativeFunction | None, fn: Any) -> None:
        self._native, self._fn = native, fn

    def __call__(self, q: Any) -> Any:
        if self._native is None:
            out = self._fn(q)
            return tuple(np.asarray(v) for v in out) if isinstance(out, tuple) else np.asarray(out)
        self._native(q)
        outs = [self._native.dense(i).copy() for i in range(len(self._native.outputs))]
        return outs[0] if len(outs) == 1 else tuple(outs)


@lru_cache(maxsize=16)
def kinematics_functions(mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> dict[str, Any]:
    """Functions of q returning numpy arrays: res24, jac24, passive24 (res24 and the passive
    Jacobian), res48 and frames (4N x 4 stack); native from the compiled cache (built on
    first use), casadi's VM without a compiler."""
    jobs = kinematics_jobs(mesh, geom)
    path: Path | None = None
    if jobs:
        try:
            compiled.build(jobs, what=f"{mesh.name} kinematics")
            path = jobs[0][0]
        except RuntimeError:
            path = None
    if path is not None:
        return {k: _Dense(compiled.NativeFunction(path, f"fo_kin_{k}"), None) for k in _KIN_NAMES}
    return {k: _Dense(None, f) for k, f in _kinematics_casadi(mesh, geom).items()}
