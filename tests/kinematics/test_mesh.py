"""Mesh generation: the Grubler-Kutzbach counts of eq. 1-3 and docs/kinematics.md's conventions."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics.mesh import FO9, Mesh, counts, design1, design2, paper_counts


@pytest.mark.parametrize(("design", "s"), [(1, 1), (1, 2), (1, 3), (2, 1), (2, 2)])
def test_counts_match_paper(design: int, s: int) -> None:
    mesh = (design1 if design == 1 else design2)(s)
    got = counts(mesh)
    assert got == paper_counts(design, s)
    assert got["M"] == got["a"]  # statically determined
    assert len(mesh.loops) == mesh.n_links - mesh.n_nodes + 1  # independent loops


def test_fo9_numbering_matches_design() -> None:
    # docs/kinematics.md, 1-based: 1 -> 2,4,6,8; 2 -> 3,9; 4 -> 3,5; 6 -> 5,7; 8 -> 7,9
    expected = [
        (1, 2),
        (1, 4),
        (1, 6),
        (1, 8),
        (2, 3),
        (2, 9),
        (4, 3),
        (4, 5),
        (6, 5),
        (6, 7),
        (8, 7),
        (8, 9),
    ]
    assert [tuple(int(v) + 1 for v in link) for link in FO9.links] == expected
    grid = [tuple(int(v) for v in p) for p in FO9.grid]
    assert grid == [(0, 0), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)]
    loops = [[n + 1 for n in FO9.loop_nodes(k)] for k in range(4)]
    assert loops == [[1, 2, 3, 4, 1], [1, 6, 5, 4, 1], [1, 6, 7, 8, 1], [1, 2, 9, 8, 1]]


@pytest.mark.parametrize(
    "mesh", [design1(1), design1(2), design1(3), design2(2)], ids=lambda m: m.name
)
def test_loops_are_closed_walks_and_links_point_outwards(mesh: Mesh) -> None:
    for k, loop in enumerate(mesh.loops):
        nodes = mesh.loop_nodes(k)
        assert nodes[0] == nodes[-1]
        for (link, sign), a, b in zip(loop, nodes[:-1], nodes[1:], strict=True):
            i, j = mesh.links[link]
            assert (a, b) == ((i, j) if sign > 0 else (j, i))
    ring = np.max(np.abs(mesh.grid), axis=1)
    inner, outer = mesh.links[:, 0], mesh.links[:, 1]
    assert np.all(ring[inner] <= ring[outer])
    assert all(len(path) >= 1 for path in mesh.tree[1:])


def test_design1_mural_structure() -> None:
    # s = 2: 4 inner squares, 4 diagonal squares, 4 radial 1 x 2 rectangles
    sizes = sorted(len(loop) for loop in design1(2).loops)
    assert sizes == [4] * 8 + [6] * 4
