"""Pictures: Fig. 7 (nodes over the surface) and the curvature sweeps (Figs. 8-11)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from _fo_table_fakes import flat_solution, perturbed_solution

from fo_firmware_host.kinematics.solution import IKSolution
from fo_firmware_host.kinematics.surfaces import Paraboloid
from fo_firmware_host.render_plot import (
    max_rendered,
    node_frames_world,
    plot_solution,
    plot_sweep,
    plot_table,
    rendered,
)
from fo_firmware_host.table_spec import ShapeSpec
from fo_firmware_host.tables import failed_solution, make_table

PNG = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_frames_put_node_tops_on_the_solution_points() -> None:
    sol = dataclasses.replace(flat_solution(), yaw=0.3)
    frames = node_frames_world(sol)
    tops = frames[:, :3, 3] + frames[:, :3, 2] * 0.011
    c, s = np.cos(0.3), np.sin(0.3)
    want = sol.nodes @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    np.testing.assert_allclose(tops, want, atol=1e-12)


def test_plot_solution_png(tmp_path: Path) -> None:
    out = plot_solution(perturbed_solution(0), Paraboloid(4.0, 4.0), tmp_path / "a" / "fig7.png")
    w, h = _png_size(out)
    assert w > 1000 and h > 500
    # a failed solve still draws (the surface and a note), it does not crash
    plot_solution(failed_solution(0.1, 1.0, "x"), Paraboloid(4.0, 2.0), tmp_path / "f.png")


def _sweep_point(rho: float, dm_mm: float) -> tuple[float, IKSolution]:
    sol = flat_solution()
    d = np.zeros(8)
    d[0] = dm_mm * 1e-3
    return rho, dataclasses.replace(sol, d=d)


def test_max_rendered_is_contiguous_from_flat() -> None:
    pts = [_sweep_point(r, dm) for r, dm in
           [(-3, 2.0), (-2, 0.5), (-1, 0.1), (0, 0), (1, 0.2), (2, 1.5), (3, 0.5)]]
    assert max_rendered(pts, +1) == 1  # 3 is under the limit again, but 2 is not
    assert max_rendered(pts, -1) == 2
    assert not rendered(dataclasses.replace(pts[3][1], converged=False))
    assert not rendered(dataclasses.replace(pts[3][1], min_clearance_mm=-0.2))  # collision
    assert not rendered(dataclasses.replace(pts[3][1], domain_margin=0.0))  # on the edge


def test_plot_sweep_and_table(tmp_path: Path) -> None:
    pts = [_sweep_point(r, abs(r) / 2) for r in (-4, -2, 0, 2, 4)]
    out = plot_sweep({"sphere": pts, "cylinder": pts}, tmp_path / "sweep.png")
    w, h = _png_size(out)
    assert w > 1500 and h > 900
    with pytest.raises(ValueError):
        plot_sweep({}, tmp_path / "none.png")
    table = make_table([(ShapeSpec.make("cylinder", 0.05, rho=float(r)), s) for r, s in pts])
    assert _png_size(plot_table(table, tmp_path / "t.png"))[1] < h  # one row only
