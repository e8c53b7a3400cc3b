"""Body clearance: exact distances between node boxes and rods, and the flat pose's gaps."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics import bodies
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY as G
from fo_firmware_host.kinematics.geometry import flat_pose
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.transforms import node_frames, rot

HALF = np.array([G.w / 2, G.w / 2, G.h / 2])


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.diag(r))


def _hull_distance(A: np.ndarray, B: np.ndarray) -> float:
    """Independent reference: the least distance between the convex hulls of two point sets
    (a small QP over convex weights, SLSQP)."""
    from scipy.optimize import minimize

    na = len(A)
    cons = [{"type": "eq", "fun": lambda w: np.array([w[:na].sum() - 1, w[na:].sum() - 1])}]
    res = minimize(lambda w: 1e6 * np.sum((w[:na] @ A - w[na:] @ B) ** 2),
                   np.concatenate([np.full(na, 1 / na), np.full(len(B), 1 / len(B))]),
                   bounds=[(0, 1)] * (na + len(B)), constraints=cons, method="SLSQP",
                   options={"ftol": 1e-15, "maxiter": 500})
    return float(np.sqrt(res.fun / 1e6))


def test_box_and_segment_distances_match_a_qp() -> None:
    pytest.importorskip("scipy")
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(30):
        RA, RB = _rotation(rng), _rotation(rng)
        cA, cB = np.zeros(3), rng.normal(size=3) * 0.025
        d = float(bodies.box_box(cA, RA, cB, RB, HALF))
        p, q = rng.normal(size=3) * 0.02, rng.normal(size=3) * 0.02
        ds = float(bodies.segment_box(p, q, cB, RB, HALF))
        cornersA = cA + (bodies._SIGNS * HALF) @ RA.T
        cornersB = cB + (bodies._SIGNS * HALF) @ RB.T
        if d > 0:
            assert d == pytest.approx(_hull_distance(cornersA, cornersB), abs=1e-7)
            checked += 1
        else:
            assert _hull_distance(cornersA, cornersB) < 1e-6  # they do overlap
        if ds > 0:
            assert ds == pytest.approx(_hull_distance(np.stack([p, q]), cornersB), abs=1e-7)
    assert checked >= 10


def test_flat_pose_gaps() -> None:
    frames = node_frames(flat_pose(12), FO9)
    c = bodies.clearance(frames, FO9)
    assert c.min_m == pytest.approx(G.spacing - G.w)  # neighbours: 35.5 - 18 mm
    assert c.between == "nodes 1-2" and c.clear


def test_two_overlapping_nodes_are_found() -> None:
    frames = node_frames(flat_pose(12), FO9)
    # node 3 tilted 90 deg about y and pushed into node 2's body
    frames[2] = frames[1] @ rot(1, np.pi / 2) @ np.array(
        [[1, 0, 0, -0.004], [0, 1, 0, 0], [0, 0, 1, 0.016], [0, 0, 0, 1.0]])
    c = bodies.clearance(frames, FO9)
    assert c.min_m < 0 and not c.clear
    f2, f3 = frames[1], frames[2]
    assert bodies.box_box(f2[:3, 3], f2[:3, :3], f3[:3, 3], f3[:3, :3], HALF) < -0.001


def test_rod_through_another_node_is_found() -> None:
    frames = node_frames(flat_pose(12), FO9)
    # node 5 put over rod 1-2, its bottom 1 mm below the rod's top (radius 2 mm)
    frames[4] = np.eye(4)
    frames[4][:3, 3] = [G.spacing / 2, 0.0, G.h / 2 + bodies.ROD_RADIUS - 0.001]
    c = bodies.clearance(frames, FO9)
    assert not c.clear and c.min_m <= -0.001 + 1e-12
    rod = bodies.rod_segments(frames, FO9)[0]  # link 0 is 1 -> 2
    d = bodies.segment_box(rod[0], rod[1], frames[4][:3, 3], frames[4][:3, :3], HALF)
    assert d - bodies.ROD_RADIUS == pytest.approx(-0.001, abs=1e-12)
