"""Host statics against the emulator's own mechanism model (independent code)."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.compliance.statics import NodeStatics, actuated_columns, node_statics
from fo_firmware_host.kinematics import fk, ik
from fo_firmware_host.kinematics.geometry import flat_pose
from fo_firmware_host.kinematics.mesh import FO9
from fo_firmware_host.kinematics.surfaces import Sphere
from fo_firmware_host.kinematics.symbolic import kinematics_functions
from hil_mock.mechanism import Mechanism, Pose
from tests.compliance.conftest import DOME_RHO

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


@pytest.mark.parametrize("rho", [DOME_RHO, 10.0])
def test_press_torques_agree_with_the_emulator_on_every_node(
        rho: float, dome: tuple[np.ndarray, NodeStatics]) -> None:
    """tau = J^T F of a normal press, host against emulator, on the soft dome and a
    bowl: both let the closed loops share the load (the emulator's passive joints follow
    the loops). Within 10 % on every node, corners included; equal to round-off off
    the loops' indeterminate internal preload (the over-actuated combination, where
    the two least-norm choices differ)."""
    if rho == DOME_RHO:
        rigid, st = dome
    else:
        rigid = ik.solve(Sphere(rho), ko=0.1).actuated
        st = node_statics(fk.forward(rigid).q)
    pose = emulator_pose(rigid)
    for node in range(1, 9):
        force = -st.normals[node]
        ours = st.torques(node, force)
        theirs = pose.point_jacobian(node, TOP).T @ force
        assert np.linalg.norm(ours - theirs) <= 0.1 * np.linalg.norm(theirs), node
        assert np.linalg.norm(st.feasible @ (ours - theirs)) <= 1e-3 * np.linalg.norm(
            theirs), node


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


def test_every_motion_is_feasible_where_the_passive_joints_have_full_rank() -> None:
    """Off the symmetric dome R_p can have full rank (here its weakest mode is at 3e-4 of
    the strongest): nothing is over-actuated and the projector is the identity."""
    rng = np.random.default_rng(1)
    q0 = flat_pose(12)
    q0[0] += 0.15 * np.sign(rng.standard_normal(12))
    q0[1] += 0.1 * rng.standard_normal(12)
    st = node_statics(fk.close(q0))
    assert np.allclose(st.feasible, np.eye(24), atol=1e-9)


def test_press_capacity_is_where_the_first_bearing_reaches_its_limit(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """At the capacity the limiting axis's torque is at its limit and none is past its
    own (per-axis limits, as the tension envelope gives them); 10 % more overloads it."""
    _, st = dome
    n_axes = st.torques(1, -st.normals[1]).shape[0]
    limit = np.random.default_rng(4).uniform(0.05, 0.2, n_axes)  # N m per axis
    for node in range(1, 9):
        cap, axis = st.press_capacity(node, limit)
        assert 0.0 < cap < np.inf, node
        load = np.abs(st.torques(node, -cap * st.normals[node])) / limit
        assert load[axis] == pytest.approx(1.0), node
        assert load.max() <= 1.0 + 1e-9, node
        over = np.abs(st.torques(node, -1.1 * cap * st.normals[node])) / limit
        assert over[axis] > 1.0, node
