"""Host statics against the emulator's own mechanism model (independent code)."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.compliance.statics import NodeStatics
from hil_mock.mechanism import Mechanism

TOP = np.array([0.0, 0.0, 0.011])  # a node's surface point in its frame (h/2)


def test_points_and_normals_agree_with_the_emulator(dome: tuple[np.ndarray, NodeStatics]
                                                    ) -> None:
    rigid, st = dome
    pose = Mechanism().pose(rigid, iterations=20)
    assert np.abs(pose.surface - st.points).max() < 0.5e-3
    assert np.abs(pose.normals - st.normals).max() < 0.02


def test_press_torques_agree_with_the_emulator(dome: tuple[np.ndarray, NodeStatics]) -> None:
    """tau = J^T F on every free node; the two models differ only in how they move the
    mesh's one unactuated passive mode (pseudo-inverse vs damped fit): within 20 %."""
    rigid, st = dome
    pose = Mechanism().pose(rigid, iterations=20)
    for node in range(1, 9):
        force = -st.normals[node]
        ours = st.torques(node, force)
        theirs = pose.point_jacobian(node, TOP).T @ force
        assert np.linalg.norm(ours - theirs) <= 0.2 * np.linalg.norm(theirs), node


def test_feasible_motions_keep_the_loops_closed(dome: tuple[np.ndarray, NodeStatics]) -> None:
    """A projected actuated step moves the emulator's nodes as J predicts (first order)."""
    rigid, st = dome
    rng = np.random.default_rng(3)
    step = st.feasible @ rng.standard_normal(24) * 2e-4
    before = Mechanism().pose(rigid, iterations=20).surface
    after = Mechanism().pose(rigid + step, iterations=20)
    moved = (after.surface - before).reshape(-1)
    predicted = st.jacobian @ step
    assert np.linalg.norm(moved - predicted) <= 0.25 * np.linalg.norm(predicted)
