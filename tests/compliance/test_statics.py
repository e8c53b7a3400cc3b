"""Host statics against the emulator's own mechanism model (independent code)."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.compliance.statics import NodeStatics, actuated_columns
from fo_firmware_host.kinematics import fk
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.symbolic import kinematics_functions
from hil_mock.mechanism import Mechanism, Pose

TOP = np.array([0.0, 0.0, 0.011])  # a node's surface point in its frame (h/2)


def emulator_pose(actuated: np.ndarray) -> Pose:
    """The emulator's own pose of the mesh at ``actuated`` (rods fitted there)."""
    mech = Mechanism()
    mech.fit(actuated)
    return mech.pose(actuated)


def test_points_and_normals_agree_with_the_emulator(dome: tuple[np.ndarray, NodeStatics]
                                                    ) -> None:
    rigid, st = dome
    pose = emulator_pose(rigid)
    assert np.abs(pose.surface - st.points).max() < 0.5e-3
    assert np.abs(pose.normals - st.normals).max() < 0.02


def test_edge_press_torques_agree_with_the_emulator(dome: tuple[np.ndarray, NodeStatics]
                                                    ) -> None:
    """tau = J^T F on the edge nodes within 20 % (the emulator loads an edge node's own
    link only, passive joints held; the host's J lets the loops carry their share).
    Corners differ by design (docs/compliance.md): the emulator halves the load over
    two paths, the loop closure does not."""
    rigid, st = dome
    pose = emulator_pose(rigid)
    for node in (1, 3, 5, 7):
        force = -st.normals[node]
        ours = st.torques(node, force)
        theirs = pose.point_jacobian(node, TOP).T @ force
        assert np.linalg.norm(ours - theirs) <= 0.2 * np.linalg.norm(theirs), node


def test_feasible_motions_keep_the_loops_closed(dome: tuple[np.ndarray, NodeStatics]) -> None:
    """A projected actuated step, with the passive motion it implies, keeps the loops
    closed to first order; an unprojected one cannot (the mesh is over-actuated by one)."""
    rigid, st = dome
    closure = kinematics_functions(FO9)["jac24"](fk.forward(rigid).q.reshape(-1))
    act, pas = actuated_columns(12), np.arange(24, 48)
    rng = np.random.default_rng(3)
    raw = rng.standard_normal(24)
    gap = {}
    for name, step in (("feasible", st.feasible @ raw), ("raw", raw)):
        passive = -np.linalg.pinv(closure[:, pas], rcond=1e-9) @ (closure[:, act] @ step)
        gap[name] = np.linalg.norm(closure[:, act] @ step + closure[:, pas] @ passive)
    assert gap["feasible"] < 1e-9
    assert gap["raw"] > 1e-3
