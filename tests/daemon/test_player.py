"""The shape player and the table index (pure: time is an argument)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.daemon.api import ApiError, RequestLimits, SurfaceTarget
from fo_firmware_host.daemon.player import ShapeIndex, ShapePlayer, Target
from fo_firmware_host.emulated import data_dir
from fo_firmware_host.tables import Table, TableEntry, failed_solution, read_table

LIM = np.full(24, 0.436)
VMAX, AMAX = 2.0, 20.0


@pytest.fixture(scope="module")
def table() -> Table:
    return read_table(data_dir() / "demo_shapes.fot")


def run(player: ShapePlayer, t0: float, t1: float, dt: float = 0.001
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ts = np.arange(t0, t1, dt)
    samples = [player.sample(t) for t in ts]
    return tuple(np.array([s[i] for s in samples]) for i in range(3))  # type: ignore[return-value]


def test_goto_all_axes_arrive_together_within_limits(table: Table) -> None:
    index = ShapeIndex(table, RequestLimits.symmetric(0.436))
    player = ShapePlayer(VMAX, AMAX, LIM)
    player.reset(np.zeros(24), 0.0)
    target = index.by_name("trough")
    r = player.goto(target, 0.0)
    p, v, a = run(player, 0.0, r["duration_s"] + 0.05)
    assert np.max(np.abs(v)) <= VMAX + 1e-6 and np.max(np.abs(a)) <= AMAX + 1e-6
    np.testing.assert_allclose(p[-1], target.angles, atol=1e-9)
    moving = np.abs(v) > 1e-9
    ends = [np.flatnonzero(moving[:, k]).max() for k in range(24) if moving[:, k].any()]
    assert max(ends) - min(ends) <= 2  # every moving axis stops within 2 ms of the others
    assert not player.active(r["duration_s"] + 0.01)


def test_longer_duration_is_honoured_slower(table: Table) -> None:
    index = ShapeIndex(table, RequestLimits.symmetric(0.436))
    player = ShapePlayer(VMAX, AMAX, LIM)
    player.reset(np.zeros(24), 0.0)
    r = player.goto(index.by_name("bowl"), 0.0, duration=2.0)
    assert r["duration_s"] == pytest.approx(2.0)
    assert player.active(1.9) and not player.active(2.01)
    _, v, a = run(player, 0.0, 2.05)
    assert np.max(np.abs(v)) < VMAX and np.max(np.abs(a)) < AMAX
    short = player.goto(index.by_name("dome"), 3.0, duration=0.001)
    assert short["stretched_from_s"] == 0.001 and short["duration_s"] > 0.01


def test_play_sequence_and_loop(table: Table) -> None:
    index = ShapeIndex(table, RequestLimits.symmetric(0.436))
    player = ShapePlayer(VMAX, AMAX, LIM)
    player.reset(np.zeros(24), 0.0)
    targets = [index.by_name("bowl"), index.by_name("flat")]
    player.play(targets, 0.0, dwell_s=0.1, duration=None, loop=False)
    seen: list[str] = []
    for t in np.arange(0.0, 3.0, 0.001):
        player.sample(t)
        label = player.motion.target.label if player.motion.target is not None else None
        if label is not None and (not seen or seen[-1] != label):
            seen.append(label)
    assert seen == ["bowl", "flat"] and player.motion.kind == "hold"
    player.play(targets, 3.0, dwell_s=0.05, duration=None, loop=True)
    run(player, 3.0, 6.0)
    assert player.motion.kind == "play" and player.active(6.0)


def test_stream_ends_and_holds(table: Table) -> None:
    index = ShapeIndex(table, RequestLimits.symmetric(0.436))
    player = ShapePlayer(VMAX, AMAX, LIM, stream_idle_s=0.2)
    player.reset(np.zeros(24), 0.0)
    for k, rho in enumerate((1.5, 2.0, 2.5, 3.0)):
        player.stream(index.by_surface(SurfaceTarget("sphere", (("rho", rho),))), 0.01 * k)
    assert player.active(0.1)
    p, _, _ = run(player, 0.0, 1.0)
    assert not player.active(1.0) and player.motion.kind == "hold"
    np.testing.assert_allclose(p[-1], p[-100])  # holding


def test_surface_interpolation(table: Table) -> None:
    index = ShapeIndex(table, RequestLimits.symmetric(0.436))
    a = index.by_surface(SurfaceTarget("sphere", (("rho", 1.5),)))
    b = index.by_surface(SurfaceTarget("sphere", (("rho", 3.0),)))
    assert a.solution is not None and a.note == "grid entry"
    mid = index.by_surface(SurfaceTarget("sphere", (("rho", 2.25),)))
    np.testing.assert_allclose(mid.angles, 0.5 * (a.angles + b.angles))
    assert mid.solution is None and mid.seed is not None and "interpolated" in mid.note
    with pytest.raises(ApiError, match="outside the table's grid"):
        index.by_surface(SurfaceTarget("sphere", (("rho", 5.0),)))
    with pytest.raises(ApiError, match="no playable cylinder"):
        ShapeIndex(Table(tuple(e for e in table if e.shape.kind != "cylinder"), table.geometry),
                   RequestLimits.symmetric(0.436)).by_surface(
            SurfaceTarget("cylinder", (("rho", 1.0),)))


def test_index_refuses_unconverged_and_out_of_limit_entries(table: Table) -> None:
    bad = TableEntry(dataclasses.replace(table[0].shape, name="broken"),
                     failed_solution(0.1, 1.0, "boom"))
    big = table["trough"]
    sol = dataclasses.replace(big.solution, alpha=big.solution.alpha * 0 + 0.43)
    wide = TableEntry(dataclasses.replace(big.shape, name="wide"), sol)
    t = Table((*table.entries, bad, wide), table.geometry)
    index = ShapeIndex(t, RequestLimits.symmetric(0.40), "t.fot")
    reasons = {r.name: r.reason for r in index.refused}
    assert "did not converge" in reasons["broken"] and "outside the joint limits" in reasons["wide"]
    with pytest.raises(ApiError) as exc:
        index.by_name("broken")
    assert exc.value.code.value == "bad-state"
    with pytest.raises(ApiError) as exc:
        index.by_name("nope")
    assert exc.value.code.value == "not-found"


def test_stop_comes_to_rest_within_the_acceleration_limit(table: Table) -> None:
    index = ShapeIndex(table, RequestLimits.symmetric(0.436))
    player = ShapePlayer(VMAX, AMAX, LIM)
    player.reset(np.zeros(24), 0.0)
    player.goto(index.by_name("trough"), 0.0)
    run(player, 0.0, 0.05)
    player.stop(0.05)
    _p, v, a = run(player, 0.05, 0.5)
    assert np.max(np.abs(a)) <= AMAX + 1e-6 and np.all(v[-1] == 0)
    assert not player.moving(0.5)
    _ = Target(np.zeros(24), "x")


def test_the_motion_setpoint_clamps_and_never_passes_a_non_finite_value(tmp_path: Path) -> None:
    """``MotionControl.setpoint``, the player's safety line: a sample past the joint limit is
    clamped; a non-finite position becomes the held angle and a non-finite velocity or
    acceleration 0, axis by axis (one check covers the three rows)."""
    from fo_firmware_host.daemon.motion import MotionControl
    from fo_firmware_host.emulated import daemon_config

    m = MotionControl(daemon_config(tmp_path, "emu://"), LIM)
    m.player.reset(np.zeros(24), 0.0)
    hold = np.linspace(-0.1, 0.1, 24)
    m.player.trap.target[0] = 10.0  # past the limit (the trapezoid clamps its own targets)
    m.player.trap.target[3] = np.nan
    p, v, a = m.setpoint(1.0, hold)
    assert p[0] == pytest.approx(float(m.joint_limit[0])) and p[3] == hold[3]
    assert np.all(np.isfinite(p)) and not v.any() and not a.any()
    assert np.array_equal(p[4:], np.zeros(20))

    m.player.reset(np.zeros(24), 1.0)  # a sound start (a NaN there spreads to every axis)
    m.player.goto(Target(np.full(24, 0.3), "x"), 1.0)
    p, v, a = m.setpoint(1.05, hold)  # inside the move: all finite, nothing replaced
    assert np.all(np.isfinite(p)) and v[0] > 0 and np.all(np.abs(p) <= m.joint_limit)
    m.player.motion.scale = float("nan")  # every row non-finite
    p, v, a = m.setpoint(1.05, hold)
    assert np.array_equal(p, hold) and not v.any() and not a.any()
