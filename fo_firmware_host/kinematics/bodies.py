"""Node bodies and rods as solids: the clearance check of a pose (pure numpy).

How it works
------------
Every node is the paper's box, w x w x h (18 x 18 x 22 mm), centred on its
centre point pc and aligned with its frame (the top face holds the surface
point ps). Every rod is a cylinder of radius :data:`ROD_RADIUS` between its two
bearing points (``Rz(psi_u) (e, 0, zb)`` in node i, ``Rz(psi_u) (-e, 0, zb)`` in
node j). The rods sit in their own two nodes by design (the bearings are
inside the bodies), so a rod is checked against the other nodes only.

Distances are exact. Two boxes (or a segment and a box) first go through the
separating-axis test (15 axes for two boxes: 3 + 3 face normals and 9 edge
cross products; 6 for a segment); when no axis separates them they overlap
and the signed distance is minus the smallest overlap along the axes (the
penetration depth). When they are apart, the distance between two convex
polytopes is attained at a vertex of one against the other or between two
edges, so it is the least of the vertex-box distances (a clamp in the box's
frame) and the edge-edge segment distances. A pose is clear when every
distance is at least :data:`CLEARANCE` (docs/kinematics.md, "Rendered").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from .geometry import DEFAULT_GEOMETRY, Geometry
from .mesh import Mesh

FloatArray = NDArray[np.float64]

CLEARANCE = 0.5e-3  # least gap required between two bodies (node-node, node-rod), m
ROD_RADIUS = 2.0e-3  # radius of a telescopic rod (the paper gives none; a 4 mm tube), m

_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.sum(_SIGNS[a] != _SIGNS[b]) == 1])  # the 12 box edges


@dataclass(frozen=True)
class Clearance:
    """The least signed distance between bodies of a pose (negative: they interpenetrate)."""

    min_m: float
    between: str  # e.g. "nodes 2-3" or "rod 1-2 / node 4" (1-based, as docs/kinematics.md)
    clear: bool  # min_m >= CLEARANCE

    @property
    def min_mm(self) -> float:
        return self.min_m * 1e3


@lru_cache(maxsize=8)
def _pairs(mesh: Mesh) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(node pairs (P, 2), rod index and node index of each rod-node pair)."""
    n = mesh.n_nodes
    nodes = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.int64)
    rods, others = [], []
    for k, (i, j) in enumerate(mesh.links):
        for m in range(n):
            if m not in (i, j):
                rods.append(k)
                others.append(m)
    return nodes, np.array(rods, dtype=np.int64), np.array(others, dtype=np.int64)


def rod_segments(frames: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """(n_links, 2, 3) bearing points of every rod in the frame of ``frames``."""
    i, j = mesh.links[:, 0], mesh.links[:, 1]
    u = np.stack([np.cos(mesh.psi), np.sin(mesh.psi), np.zeros(mesh.n_links)], axis=1)
    zb = np.array([0.0, 0.0, geom.zb])
    a = np.einsum("kab,kb->ka", frames[i, :3, :3], geom.e * u + zb) + frames[i, :3, 3]
    b = np.einsum("kab,kb->ka", frames[j, :3, :3], -geom.e * u + zb) + frames[j, :3, 3]
    return np.stack([a, b], axis=1)


def _corners(c: FloatArray, R: FloatArray, half: FloatArray) -> FloatArray:
    """(..., 8, 3) corners of boxes with centres c (..., 3) and axes R (..., 3, 3)."""
    return c[..., None, :] + np.einsum("...ab,kb->...ka", R, _SIGNS * half)


def _point_box(p: FloatArray, c: FloatArray, R: FloatArray, half: FloatArray) -> FloatArray:
    """Distance of points p (..., K, 3) from boxes (..., 3), (..., 3, 3); 0 inside."""
    local = np.einsum("...ba,...kb->...ka", R, p - c[..., None, :])
    return np.asarray(np.linalg.norm(np.maximum(np.abs(local) - half, 0.0), axis=-1))


def segment_distance(p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray) -> FloatArray:
    """Distance between segments p1-q1 and p2-q2 (arrays (..., 3); non-degenerate segments)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e = np.sum(d1 * d1, -1), np.sum(d2 * d2, -1)
    b, c, f = np.sum(d1 * d2, -1), np.sum(d1 * r, -1), np.sum(d2 * r, -1)
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > 1e-12 * a * e, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0.0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1.0,
                     np.clip((b - c) / a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    gap = p1 + s[..., None] * d1 - p2 - t[..., None] * d2
    return np.asarray(np.linalg.norm(gap, axis=-1))


def _sat_gap(axes: FloatArray, delta: FloatArray, ra: FloatArray, rb: FloatArray) -> FloatArray:
    """Largest normalised gap along candidate ``axes`` (..., K, 3) (degenerate axes ignored)."""
    norm = np.linalg.norm(axes, axis=-1)
    ok = norm > 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        gap = (np.abs(np.sum(axes * delta[..., None, :], -1)) - ra - rb) / norm
    return np.asarray(np.max(np.where(ok, gap, -np.inf), axis=-1))


def _box_box_sat(cA: FloatArray, RA: FloatArray, cB: FloatArray, RB: FloatArray,
                 half: FloatArray) -> FloatArray:
    """Largest separating-axis gap of pairs of equal boxes (a lower bound of the distance)."""
    axA, axB = np.swapaxes(RA, -1, -2), np.swapaxes(RB, -1, -2)  # rows = box axes
    cross = np.cross(axA[..., :, None, :], axB[..., None, :, :]).reshape(*axA.shape[:-2], 9, 3)
    axes = np.concatenate([axA, axB, cross], axis=-2)  # (..., 15, 3)
    ra = np.sum(np.abs(np.einsum("...ka,...ia->...ki", axes, axA)) * half, -1)
    rb = np.sum(np.abs(np.einsum("...ka,...ia->...ki", axes, axB)) * half, -1)
    return _sat_gap(axes, cB - cA, ra, rb)


def _box_box_apart(cA: FloatArray, RA: FloatArray, cB: FloatArray, RB: FloatArray,
                   half: FloatArray) -> FloatArray:
    """Distance of boxes known to be apart: vertex-box and edge-edge distances."""
    kA, kB = _corners(cA, RA, half), _corners(cB, RB, half)
    vert = np.minimum(np.min(_point_box(kA, cB, RB, half), -1),
                      np.min(_point_box(kB, cA, RA, half), -1))
    eA, eB = kA[..., _EDGES, :], kB[..., _EDGES, :]  # (..., 12, 2, 3)
    edge = segment_distance(eA[..., :, None, 0, :], eA[..., :, None, 1, :],
                            eB[..., None, :, 0, :], eB[..., None, :, 1, :])
    return np.asarray(np.minimum(vert, np.min(edge.reshape(*edge.shape[:-2], -1), -1)))


def box_box(cA: FloatArray, RA: FloatArray, cB: FloatArray, RB: FloatArray,
            half: FloatArray) -> FloatArray:
    """Signed distance between pairs of equal boxes (negative: penetration depth)."""
    sat = _box_box_sat(cA, RA, cB, RB, half)
    return np.asarray(np.where(sat > 0.0, _box_box_apart(cA, RA, cB, RB, half), sat))


def _segment_box_sat(p: FloatArray, q: FloatArray, c: FloatArray, R: FloatArray,
                     half: FloatArray) -> FloatArray:
    ax = np.swapaxes(R, -1, -2)
    d = q - p
    axes = np.concatenate([ax, np.cross(d[..., None, :], ax)], axis=-2)  # (..., 6, 3)
    rs = np.abs(np.sum(axes * (0.5 * d)[..., None, :], -1))
    rb = np.sum(np.abs(np.einsum("...ka,...ia->...ki", axes, ax)) * half, -1)
    return _sat_gap(axes, c - 0.5 * (p + q), rs, rb)


def _segment_box_apart(p: FloatArray, q: FloatArray, c: FloatArray, R: FloatArray,
                       half: FloatArray) -> FloatArray:
    ends = _point_box(np.stack([p, q], axis=-2), c, R, half)
    k = _corners(c, R, half)[..., _EDGES, :]
    edge = segment_distance(p[..., None, :], q[..., None, :], k[..., 0, :], k[..., 1, :])
    return np.asarray(np.minimum(np.min(ends, -1), np.min(edge, -1)))


def segment_box(p: FloatArray, q: FloatArray, c: FloatArray, R: FloatArray,
                half: FloatArray) -> FloatArray:
    """Signed distance between segments p-q and boxes (negative: the segment enters the box)."""
    sat = _segment_box_sat(p, q, c, R, half)
    return np.asarray(np.where(sat > 0.0, _segment_box_apart(p, q, c, R, half), sat))


def clearance(frames: FloatArray, mesh: Mesh, geom: Geometry = DEFAULT_GEOMETRY) -> Clearance:
    """The least distance between any two node bodies, or a rod and a node it does not carry.

    The separating-axis gaps (lower bounds) of all pairs come first; exact
    distances are computed only for the pairs whose bound could still be the least.
    """
    half = np.array([geom.w / 2, geom.w / 2, geom.h / 2])
    c, R = frames[:, :3, 3], frames[:, :3, :3]
    nodes, rods, others = _pairs(mesh)
    a, b = nodes[:, 0], nodes[:, 1]
    seg = rod_segments(frames, mesh, geom)
    p, q = seg[rods, 0], seg[rods, 1]
    bound = np.concatenate([_box_box_sat(c[a], R[a], c[b], R[b], half),
                            _segment_box_sat(p, q, c[others], R[others], half) - ROD_RADIUS])
    n_nn = len(nodes)
    best, arg = np.inf, -1
    for k in np.argsort(bound):
        if bound[k] >= best:
            break
        if k < n_nn:
            apart = bound[k] > 0.0
            d = float(_box_box_apart(c[a[k]], R[a[k]], c[b[k]], R[b[k]], half)) if apart \
                else float(bound[k])
        else:
            m = k - n_nn
            apart = bound[k] + ROD_RADIUS > 0.0
            d = float(_segment_box_apart(p[m], q[m], c[others[m]], R[others[m]], half)) \
                - ROD_RADIUS if apart else float(bound[k])
        if d < best:
            best, arg = d, int(k)
    if arg < n_nn:
        where = f"nodes {a[arg] + 1}-{b[arg] + 1}"
    else:
        m = arg - n_nn
        i, j = mesh.links[rods[m]]
        where = f"rod {i + 1}-{j + 1} / node {others[m] + 1}"
    return Clearance(best, where, best >= CLEARANCE)
