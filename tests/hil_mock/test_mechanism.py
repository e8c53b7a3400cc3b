"""The emulator's own mechanism model: the flat pose, agreement with the host's
kinematics at closed poses, and its statics checked by virtual work."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.kinematics import fk
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY, flat_pose
from fo_firmware_host.kinematics.mesh import FO9
from hil_mock import mechanism as mech
from hil_mock.mechanism import Mechanism

TOP = np.array([0.0, 0.0, 0.5 * mech.NODE_HEIGHT])


def closed_pose(kind: str) -> np.ndarray:
    """A closed joint array from the host's closure (the two sides share no code)."""
    q0 = flat_pose(12)
    if kind == "dome":
        q0[0] += 0.2
        q0[1] += 0.2
    else:
        rng = np.random.default_rng(1)
        q0[0] += 0.15 * np.sign(rng.standard_normal(12))
        q0[1] += 0.1 * rng.standard_normal(12)
    return fk.close(q0)


def test_shared_constants_and_numbering_match_the_host() -> None:
    g = DEFAULT_GEOMETRY
    ours = (mech.BEARING_OFFSET, mech.BEARING_HEIGHT, mech.NODE_HEIGHT, mech.NODE_WIDTH)
    assert ours == (g.e, g.zb, g.h, g.w)
    assert abs(mech.ROD_MID - g.l_mid) < 1e-15
    assert [tuple(link) for link in FO9.links.tolist()] == list(mech.LINKS)
    assert np.array_equal(FO9.grid, mech.GRID)
    # the statics' load path is the host's spanning tree too
    assert [path[-1][0] if path else None for path in FO9.tree] == list(mech.TREE_LINK)


def test_flat_pose_is_the_grid() -> None:
    pose = Mechanism().pose(np.zeros(24))
    spacing = mech.ROD_MID + 2 * mech.BEARING_OFFSET
    expected = np.column_stack([mech.GRID * spacing, np.full(9, 0.5 * mech.NODE_HEIGHT)])
    assert np.allclose(pose.surface, expected, atol=1e-12)
    assert np.allclose(pose.normals, [0.0, 0.0, 1.0], atol=1e-12)
    assert pose.residual == 0.0


@pytest.mark.parametrize("kind", ["dome", "mixed"])
def test_closed_poses_agree_with_the_host_kinematics(kind: str) -> None:
    q = closed_pose(kind)
    host = fk.pose_of(q)
    mechanism = Mechanism()
    assert mechanism.fit(fk.actuated_of(q), 30) < 1e-12
    pose = mechanism.pose(fk.actuated_of(q))
    assert pose.residual < 1e-12
    assert np.abs(pose.surface - host.nodes).max() < 1e-6
    assert np.abs(pose.normals - host.normals).max() < 1e-9


def test_the_fitted_rods_are_held_so_the_pose_is_a_function_of_the_angles() -> None:
    """Under a press the plant's angles stop closing; the frames then follow the angles
    with the rods as fitted, the same on every call (no creep)."""
    act = fk.actuated_of(closed_pose("dome"))
    mechanism = Mechanism()
    mechanism.fit(act)
    bent = act.copy()
    bent[0] += 0.05  # link 0 bent down alone, as a press on node 1 does
    first = mechanism.pose(bent)
    for _ in range(5):
        again = mechanism.pose(bent)
    assert np.array_equal(first.centre, again.centre)
    assert np.array_equal(first.d_centre, again.d_centre)
    _, centre = mech.statics_frames(mech.joint_array(bent, mechanism.passive))
    assert np.allclose(first.centre, centre, rtol=0.0, atol=1e-15)
    assert first.residual > 1e-3  # these angles do not close
    assert first.surface[1, 2] < mechanism.pose(act).surface[1, 2] - 1e-3  # node 1 went down


def test_flat_pose_jacobian_is_the_lever_arms() -> None:
    pose = Mechanism().pose(np.zeros(24))
    jac = pose.point_jacobian(1, TOP)  # node +x on link 0: axis 0 alpha, axis 1 beta
    e, h, rod = mech.BEARING_OFFSET, mech.NODE_HEIGHT, mech.ROD_MID
    assert jac[:, 0] == pytest.approx([h / 2, 0.0, -(rod + e)], abs=1e-9)
    assert jac[:, 1] == pytest.approx([h / 2, 0.0, -e], abs=1e-9)
    # out of the plane only link 0 carries node 1 (in the plane the loops' rods slide)
    assert np.abs(jac[2, 2:]).max() < 1e-12
    # pressing down (F along -z) bends the link down: positive alpha and beta torques
    tau = pose.torques(1, TOP, np.array([0.0, 0.0, -1.0]))
    assert tau[0] == pytest.approx(rod + e) and tau[1] == pytest.approx(e)
    assert np.abs(tau[2:]).max() < 1e-12


@pytest.mark.parametrize("node", [1, 2, 4, 8])
def test_torques_are_virtual_work_along_the_loops(node: int) -> None:
    """tau = J^T F equals the derivative of the work F . p(q) (central differences of the
    statics frames) along an axis angle with the passive joints following it as the
    loops make them (``passive_follow``); at a closed dome, at a point off the node
    centre."""
    q = closed_pose("dome")
    mechanism = Mechanism()
    mechanism.fit(fk.actuated_of(q), 30)
    pose = mechanism.pose(fk.actuated_of(q))
    point = np.array([0.004, -0.006, 0.5 * mech.NODE_HEIGHT])
    force = np.array([0.7, -1.1, -2.3])
    tau = pose.torques(node, point, force)
    h = 1e-6
    work = []
    for axis in range(24):
        sides = []
        for sign in (1.0, -1.0):
            act = pose.actuated.copy()
            act[axis] += sign * h
            qs = mech.joint_array(act, pose.passive + sign * h * mechanism.passive_follow[:, axis])
            rot, centre = mech.statics_frames(qs)
            sides.append(force @ (centre[node] + rot[node] @ point))
        work.append((sides[0] - sides[1]) / (2 * h))
    assert np.allclose(tau, work, rtol=1e-6, atol=1e-9)


def test_a_fit_of_angles_that_do_not_close_stops_where_the_residual_stops_falling(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A loaded mesh's angles have no closure over the rods alone: the fit stops once the
    residual stops falling (a real-time emulator runs it inside one SYNC period), a refit
    from the last fit too."""
    act = fk.actuated_of(closed_pose("dome"))
    rng = np.random.default_rng(0)
    steps = []
    real_step = mech._closure_step

    def counted(*args: object) -> tuple[np.ndarray, ...]:
        steps.append(1)
        return real_step(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(mech, "_closure_step", counted)
    mechanism = Mechanism()
    loaded = act + rng.normal(0.0, 0.002, act.shape)  # a few counts off a closed pose
    mechanism.fit(loaded)
    assert len(steps) <= 12  # before: 27 (20 on the rods, then the minimum-norm fit)
    steps.clear()
    mechanism.fit(loaded + rng.normal(0.0, 0.0005, act.shape))
    assert len(steps) <= 12
