"""Optional parts of the install: a missing extra is one line naming the module and the extra."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import pytest

from fo_firmware_host.errors import MissingExtra
from fo_firmware_host.extras import requires_extra
from tools import cli

SPEC = Path(__file__).resolve().parents[2] / "fo_firmware_host" / "data" / "demo_shapes.toml"


def test_missing_module_names_the_extra() -> None:
    with pytest.raises(MissingExtra) as exc, requires_extra("plot"):
        import fo_no_such_module  # noqa: F401
    assert exc.value.module == "fo_no_such_module"
    assert str(exc.value) == ("fo_no_such_module is not installed: this needs the [plot] extra "
                              "(pip install 'formable-object[plot]')")


def test_plots_without_matplotlib(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # what an install without [plot] sees
    monkeypatch.delitem(sys.modules, "fo_firmware_host.render_plot", raising=False)
    render_plot = importlib.import_module("fo_firmware_host.render_plot")  # imports lazily
    with pytest.raises(MissingExtra, match=r"^matplotlib is not installed.*\[plot\]"):
        render_plot.plot_solution(None, None, tmp_path / "x.png")  # type: ignore[arg-type]
    assert not (tmp_path / "x.png").exists()


def test_cluster_without_dask_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    rc = cli.main(["solve", "table", str(SPEC), "-o", str(tmp_path / "t.fot"), "--no-progress",
                   "--scheduler", "tcp://127.0.0.1:1"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err
    assert err.startswith("fo solve: error: distributed is not installed") and "[cluster]" in err
    assert not (tmp_path / "t.fot").exists()
