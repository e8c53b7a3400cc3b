"""`fo solve table`: parallel solving over local processes and over Dask."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
from _fo_table_fakes import BOOM_A, fake_solve

from fo_firmware_host.table_spec import ShapeSpec
from fo_firmware_host.tables import read_table
from tools.solve_table import TableSolveError, add_table_parser, run_table, solve_shapes

SPEC = f"""
version = 1
[defaults]
ko = 0.05
[[paraboloid]]
AB = [[4, 2], [4, -2], [{BOOM_A}, 0]]
[[sphere]]
rho = [-3, -1, 1, 3]
[[shape]]
name = "bowl"
kind = "cylinder"
rho = 10
"""


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="fo")
    sub = parser.add_subparsers(dest="command")
    solve = sub.add_parser("solve").add_subparsers(dest="solve_command")
    add_table_parser(solve)
    return parser.parse_args(["solve", "table", *argv])


def _check_table(path: Path, n: int = 8) -> None:
    t = read_table(path)
    assert len(t) == n
    for e in t:  # each entry holds its own shape's solution, whatever order workers finished
        first = e.shape.params[0][1]
        if first == BOOM_A:
            assert not e.ok
            assert e.solution.status == "error: RuntimeError: fake solver refuses this shape"
            assert np.isnan(e.solution.alpha).all()
        else:
            assert e.ok and e.solution.yaw == first and e.shape.ko + first == e.solution.F
    assert t["bowl"].shape.kind == "cylinder"


def test_two_processes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    out = tmp_path / "out.fot"
    args = _parse([str(spec), "-o", str(out), "--workers", "2", "--json"])
    assert args.func is run_table
    code = run_table(args, solver=fake_solve)
    assert code == 1  # one shape failed to solve
    summary = json.loads(capsys.readouterr().out)
    assert summary["shapes"] == 8 and summary["errors"] == 1 and summary["converged"] == 7
    assert summary["workers"] == 2 and summary["scheduler"] is None
    assert summary["bytes"] == out.stat().st_size
    _check_table(out)


def test_in_process_and_human_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC.replace(f"[{BOOM_A}, 0]", "[8, 2]"))
    out = tmp_path / "one.fot"
    assert run_table(_parse([str(spec), "-o", str(out), "--workers", "1"]), solver=fake_solve) == 0
    text = capsys.readouterr().out
    assert "8/8 converged, 0 errors" in text and "bowl" in text
    assert len(read_table(out)) == 8


def test_dask_local_cluster(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    distributed = pytest.importorskip("distributed")
    spec = tmp_path / "s.toml"
    spec.write_text(SPEC)
    out = tmp_path / "dask.fot"
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://")
        args = _parse([str(spec), "-o", str(out), "--scheduler", cluster.scheduler_address,
                       "--json", "--no-progress"])
        assert run_table(args, solver=fake_solve) == 1
    summary = json.loads(capsys.readouterr().out)
    assert summary["scheduler"].startswith("tcp://") and summary["workers"] is None
    _check_table(out)


def test_scheduler_refusals() -> None:
    shapes = [ShapeSpec.make("sphere", 0.05, rho=1.0)]
    with pytest.raises(TableSolveError, match="expected tcp://HOST:PORT"):
        solve_shapes(shapes, scheduler="localhost:8786", solver=fake_solve)
    with pytest.raises(TableSolveError, match="cannot reach Dask scheduler"):
        solve_shapes(shapes, scheduler="tcp://127.0.0.1:9", solver=fake_solve,
                     connect_timeout_s=1.0)
    with pytest.raises(TableSolveError, match="--workers must be >= 1"):
        solve_shapes(shapes, workers=0, solver=fake_solve)


def test_spec_error_is_one_line(tmp_path: Path) -> None:
    from protocol.errors import FileFormatError

    spec = tmp_path / "bad.toml"
    spec.write_text("version = 1\n[[sphere]]\nrho = 1\n")
    with pytest.raises(FileFormatError, match=r"bad.toml: sphere\[0\]: no ko given"):
        run_table(_parse([str(spec), "-o", str(tmp_path / "x.fot")]), solver=fake_solve)
    assert not (tmp_path / "x.fot").exists()
