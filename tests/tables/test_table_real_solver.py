"""`fo solve table` end to end with the real IK solver over 2 processes (2 quick shapes)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from fo_firmware_host.kinematics.transforms import rot
from fo_firmware_host.render_plot import node_frames_world
from fo_firmware_host.tables import read_table
from tools.solve_table import add_table_parser, run_table

SPEC = """
version = 1
[[paraboloid]]
AB = [[4.0, 4.0]]
ko = 0.1
[[shape]]
name = "bowl"
kind = "sphere"
rho = 3.0
ko = 0.05
"""


def test_real_solver_two_processes_and_picture(tmp_path: Path) -> None:
    spec = tmp_path / "two.toml"
    spec.write_text(SPEC)
    out, png = tmp_path / "two.fot", tmp_path / "two.png"
    parser = argparse.ArgumentParser(prog="fo")
    solve = parser.add_subparsers(dest="command").add_parser("solve").add_subparsers()
    add_table_parser(solve)
    args = parser.parse_args(["solve", "table", str(spec), "-o", str(out), "--workers", "2",
                              "--json", "--plot", str(png)])
    assert run_table(args) == 0
    table = read_table(out)
    assert table.names() == ["paraboloid_A4_B4_ko0.1_kp1", "bowl"]
    for e in table:
        s = e.solution
        assert s.converged and s.loop_residual_m <= 1e-9
        assert 0 < s.F < 0.05 and s.ko == e.shape.ko
        # the stored errors are the wanted surface at Rz(yaw) p minus the node height,
        # and the picture's FK frames put each node top on the stored point
        world = s.nodes @ rot(2, s.yaw)[:3, :3].T
        d = e.shape.surface().height(world[1:, 0], world[1:, 1]) - world[1:, 2]
        np.testing.assert_allclose(d, s.d, atol=1e-12)
        frames = node_frames_world(s)
        np.testing.assert_allclose(frames[:, :3, 3] + 0.011 * frames[:, :3, 2], world, atol=1e-9)
    assert png.read_bytes()[:4] == b"\x89PNG"
