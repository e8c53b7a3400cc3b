"""Mesh generation for the FO designs of the paper's section 2.1.2.

A mesh is nodes on an integer grid, links directed from the inner node to the
outer one, and one independent loop per bounded face of the planar graph.

Design 1 (step s): the (2s+1) x (2s+1) grid. Ring k (Chebyshev radius k) of
the full grid would hold 8k-4 unit squares; design 1 keeps the 4 diagonal
corner squares and, on each side, joins the squares pairwise into radial
1 x 2 rectangles by leaving out every other radial link (the "mural"
structure: rectangles in horizontal and vertical direction, squares on the
diagonals). That gives N = 4s^2+4s+1 nodes and j = 6s^2+6s links, eq. 2.

Design 2 (step s): recursive. Step k adds a ring of 8 nodes at grid radius k
(4 edge nodes on the axes, 4 corners), 4 radial links from the previous
ring's edge nodes (the base node for k = 1) and 8 links from each new edge
node to its neighbouring corners: N = 8s+1, j = 12s. The grid coordinates of
design 2 are only a drawing (ring k sits at radius k node spacings); its
resolution falls with every ring, as the paper says.

Numbering: node 0 is the base; then ring by ring, each ring counter-clockwise
from the +x axis, so for s = 1 nodes 0..8 are docs/kinematics.md's nodes 1..9. Links
are sorted by (inner node, outer node), which for s = 1 is docs/kinematics.md's order;
axis 2k is link k's alpha and 2k+1 its beta.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass
from functools import cache

import numpy as np
from numpy.typing import NDArray

IntArray = NDArray[np.int64]

#: A loop step: (link index, +1 when walked along the link's direction, -1 against).
Step = tuple[int, int]


@dataclass(frozen=True, eq=False)
class Mesh:
    """Nodes, directed links, independent loops and spanning tree of one FO design.

    Compared and hashed by identity (the generators cache their meshes).
    """

    name: str
    design: int
    step: int
    grid: IntArray  # (N, 2) integer grid coordinates (design 2: drawing only)
    links: IntArray  # (j, 2) node indices (inner, outer), 0-based
    loops: tuple[tuple[Step, ...], ...]  # one per independent loop
    tree: tuple[tuple[Step, ...], ...]  # path of steps from the base to each node

    @property
    def n_nodes(self) -> int:
        """N: nodes, the base included (the paper's N = n + 1)."""
        return int(self.grid.shape[0])

    @property
    def n_links(self) -> int:
        """j: links (each one 4-DoF joint of the Grubler-Kutzbach count)."""
        return int(self.links.shape[0])

    @property
    def n_axes(self) -> int:
        """a: actuated axes, two per link."""
        return 2 * self.n_links

    @property
    def mobility(self) -> int:
        """M of eq. 1 with f_i = 4: 6 (N - 1 - j) + 4 j."""
        return 6 * (self.n_nodes - 1 - self.n_links) + 4 * self.n_links

    @property
    def psi(self) -> NDArray[np.float64]:
        """Direction of each link in its inner node frame (rad; Rz(psi) turns x onto it)."""
        delta = self.grid[self.links[:, 1]] - self.grid[self.links[:, 0]]
        return np.arctan2(delta[:, 1], delta[:, 0]).astype(np.float64)

    @property
    def span(self) -> NDArray[np.float64]:
        """Nominal link length in grid units (1 for every design-1 link)."""
        delta = self.grid[self.links[:, 1]] - self.grid[self.links[:, 0]]
        return np.hypot(delta[:, 0], delta[:, 1]).astype(np.float64)

    def loop_nodes(self, k: int) -> tuple[int, ...]:
        """Node sequence of loop k, 0-based, starting and ending at its first node."""
        out: list[int] = []
        for link, sign in self.loops[k]:
            a, b = self.links[link]
            out.append(int(a if sign > 0 else b))
        out.append(out[0])
        return tuple(out)


def paper_counts(design: int, s: int) -> dict[str, int]:
    """N(s), j(s), M(s), a(s) from the paper's eq. 2-3."""
    if design == 1:
        n_nodes, n_links, mob, act = (
            4 * s * s + 4 * s + 1,
            6 * s * s + 6 * s,
            12 * s * s + 12 * s,
            12 * s * s + 12 * s,
        )
    elif design == 2:
        n_nodes, n_links, mob, act = 8 * s + 1, 12 * s, 24 * s, 24 * s
    else:
        raise ValueError(f"design must be 1 or 2, not {design}")
    return {"N": n_nodes, "j": n_links, "M": mob, "a": act}


def counts(mesh: Mesh) -> dict[str, int]:
    """N, j, M, a counted on the generated mesh (M by eq. 1 with f_i = 4)."""
    return {"N": mesh.n_nodes, "j": mesh.n_links, "M": mesh.mobility, "a": mesh.n_axes}


def _ring_order(k: int) -> list[tuple[int, int]]:
    """Grid points of Chebyshev ring k, counter-clockwise from (k, 0)."""
    pts = [(k, y) for y in range(0, k)]
    pts += [(x, k) for x in range(k, -k, -1)]
    pts += [(-k, y) for y in range(k, -k, -1)]
    pts += [(x, -k) for x in range(-k, k)]
    pts += [(k, y) for y in range(-k, 0)]
    return pts


def _rank(p: tuple[int, int]) -> tuple[int, int]:
    """Inner-to-outer order of grid points: ring first, then distance from the nearest axis."""
    return (max(abs(p[0]), abs(p[1])), min(abs(p[0]), abs(p[1])))


def _design1_edges(s: int) -> set[frozenset[tuple[int, int]]]:
    """Unit grid edges of design 1, step s (see the module docstring)."""
    edges: set[frozenset[tuple[int, int]]] = set()
    rng = range(-s, s + 1)
    for x in rng:
        for y in rng:
            for dx, dy in ((1, 0), (0, 1)):
                q = (x + dx, y + dy)
                if max(abs(q[0]), abs(q[1])) <= s:
                    edges.add(frozenset({(x, y), q}))
    for e in list(edges):
        a, b = sorted(e, key=_rank)
        ra, rb = _rank(a)[0], _rank(b)[0]
        if ra == rb:
            continue  # tangential link
        # radial link from ring ra to ring rb = ra + 1 at tangential offset t: every
        # other one along a side is left out, never one bounding a corner square
        t = a[1] if a[1] == b[1] else a[0]
        if abs(t) < ra and (t + rb) % 2 == 0:
            edges.discard(e)
    return edges


def _design2_edges(s: int) -> set[frozenset[tuple[int, int]]]:
    """Links of design 2, step s, as grid-point pairs."""
    edges: set[frozenset[tuple[int, int]]] = set()
    axes = ((1, 0), (0, 1), (-1, 0), (0, -1))
    for k in range(1, s + 1):
        for ux, uy in axes:
            edge = (k * ux, k * uy)
            edges.add(frozenset({((k - 1) * ux, (k - 1) * uy), edge}))
            for sign in (1, -1):
                corner = (k * ux - sign * k * uy, k * uy + sign * k * ux)
                edges.add(frozenset({edge, corner}))
    return edges


def _faces(
    points: list[tuple[int, int]], edges: set[frozenset[tuple[int, int]]]
) -> list[list[tuple[int, int]]]:
    """Bounded faces of a planar straight-line graph as counter-clockwise point cycles."""
    pts = np.array(points, dtype=float)
    index = {p: i for i, p in enumerate(points)}
    nbrs: dict[int, list[int]] = {i: [] for i in range(len(points))}
    for e in edges:
        a, b = (index[p] for p in e)
        nbrs[a].append(b)
        nbrs[b].append(a)
    for i, ns in nbrs.items():
        ns.sort(key=lambda j: np.arctan2(*(pts[j] - pts[i])[::-1]))
    seen: set[tuple[int, int]] = set()
    faces: list[list[tuple[int, int]]] = []
    for a in nbrs:
        for b in nbrs[a]:
            if (a, b) in seen:
                continue
            cycle, (u, v) = [], (a, b)
            while (u, v) not in seen:
                seen.add((u, v))
                cycle.append(u)
                ns = nbrs[v]
                w = ns[(ns.index(u) - 1) % len(ns)]  # next edge clockwise from (v, u): left face
                u, v = v, w
            xy = pts[cycle]
            area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
            if area > 0:  # the outer face runs clockwise
                faces.append([points[i] for i in cycle])
    return faces


def _build(name: str, design: int, s: int, edges: set[frozenset[tuple[int, int]]]) -> Mesh:
    used = set().union(*edges)
    points = [(0, 0)] + [p for k in range(1, s + 1) for p in _ring_order(k) if p in used]
    index = {p: i for i, p in enumerate(points)}
    pairs = sorted(tuple(index[p] for p in sorted(e, key=_rank)) for e in edges)
    links = np.array(pairs, dtype=np.int64)
    link_of = {(int(a), int(b)): k for k, (a, b) in enumerate(links)}

    keyed: list[tuple[tuple[int, float], tuple[Step, ...]]] = []
    for face in _faces(points, edges):
        nodes = [index[p] for p in face]
        start = nodes.index(min(nodes))
        nodes = nodes[start:] + nodes[:start]
        nxt, prv = points[nodes[1]], points[nodes[-1]]
        # the paper's loops (eq. 4-7, docs/kinematics.md) leave the first node along x when they can
        if points[nodes[0]][1] != nxt[1] and points[nodes[0]][1] == prv[1]:
            nodes = [nodes[0], *nodes[:0:-1]]
        cyc = [*nodes, nodes[0]]
        steps = []
        for a, b in itertools.pairwise(cyc):
            steps.append((link_of[(a, b)], 1) if (a, b) in link_of else (link_of[(b, a)], -1))
        centre = np.mean(np.array(face, dtype=float), axis=0)
        ring = int(np.ceil(np.max(np.abs(centre))))
        angle = float(np.arctan2(centre[1], centre[0]) % (2 * np.pi))
        keyed.append(((ring, angle), tuple(steps)))
    # loops ring by ring, counter-clockwise from +x: for s = 1 that is L1..L4 of eq. 4-7
    loops = [lp for _, lp in sorted(keyed, key=lambda kv: kv[0])]

    tree: list[tuple[Step, ...] | None] = [None] * len(points)
    tree[0] = ()
    queue = deque([0])
    while queue:
        i = queue.popleft()
        for k, (a, b) in enumerate(links):
            for u, v, sign in ((a, b, 1), (b, a, -1)):
                if u == i and tree[v] is None:
                    tree[v] = (*tree[i], (k, sign))  # type: ignore[misc]
                    queue.append(int(v))
    assert all(t is not None for t in tree), "mesh is not connected"
    return Mesh(name, design, s, np.array(points, dtype=np.int64), links, tuple(loops), tuple(tree))  # type: ignore[arg-type]


@cache
def design1(s: int = 1) -> Mesh:
    """Design 1 (changing kinematics, constant resolution), extension step s >= 1."""
    if s < 1:
        raise ValueError("step s must be >= 1")
    return _build(f"design1_s{s}", 1, s, _design1_edges(s))


@cache
def design2(s: int = 1) -> Mesh:
    """Design 2 (recursive kinematics, falling resolution), extension step s >= 1."""
    if s < 1:
        raise ValueError("step s must be >= 1")
    return _build(f"design2_s{s}", 2, s, _design2_edges(s))


#: The 9-node FO of the paper (design 1 = design 2 at s = 1).
FO9 = design1(1)
