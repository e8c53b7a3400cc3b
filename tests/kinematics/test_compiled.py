"""The compiled cache: where it lives, what it returns, staleness and two builders at once."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from fo_firmware_host.kinematics import compiled

pytestmark = pytest.mark.skipif(not compiled.available(), reason="no C compiler (or FO_NO_JIT=1)")

ROOT = Path(__file__).resolve().parents[2]


def _tiny() -> ca.Function:
    x = ca.SX.sym("x", 3)
    return ca.Function("fo_test_tiny", [x], [ca.vertcat(ca.sin(x[0]) * x[1], ca.sumsqr(x)),
                                             ca.jacobian(ca.sin(x[0]) * x[1] + x[2], x)])


def test_cache_dir_honours_overrides(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("FO_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compiled.cache_dir() == tmp_path / "xdg" / "formable-object" / "casadi"
    monkeypatch.setenv("FO_CACHE_DIR", str(tmp_path / "fo"))
    assert compiled.cache_dir() == tmp_path / "fo"


def test_build_once_then_load_native(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("FO_CACHE_DIR", str(tmp_path))
    fn = _tiny()
    path = compiled.library_path("tiny", compiled.key("tiny", 1))
    job = [(path, compiled.write_functions([fn]))]
    assert compiled.build(job, what="a test") > 0
    err = capsys.readouterr().err
    assert "building" in err and "built in" in err
    assert compiled.build(job) == 0.0  # cached: nothing built, nothing said
    assert capsys.readouterr().err == ""
    native = compiled.NativeFunction(path, "fo_test_tiny")
    x = np.array([0.3, -1.2, 2.0])
    out = native(x)
    want0, want1 = (np.array(v) for v in fn(x))
    np.testing.assert_allclose(out[0], want0.ravel(), rtol=1e-14)
    np.testing.assert_allclose(native.dense(1), want1, rtol=1e-14)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left


def test_key_changes_with_what_the_code_depends_on() -> None:
    base = compiled.key("ik", {"e": 3e-3}, "quadric")
    assert compiled.key("ik", {"e": 3e-3}, "quadric") == base
    assert compiled.key("ik", {"e": 3.1e-3}, "quadric") != base  # other geometry: rebuilt
    assert compiled.key("ik", {"e": 3e-3}, "paraboloid") != base


def test_failed_compile_names_gcc_error(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FO_CACHE_DIR", str(tmp_path))
    path = compiled.library_path("broken", "0")
    with pytest.raises(RuntimeError, match="gcc failed"):
        compiled.build([(path, lambda p: p.write_text("this is not C"))])
    assert not path.exists() and not list(tmp_path.iterdir())


_BUILDER = """
import sys
import casadi as ca
from fo_firmware_host.kinematics import compiled
x = ca.SX.sym("x", 40)
e = x
for _ in range(30):
    e = ca.sin(e) * ca.cos(e[::-1]) + e
fn = ca.Function("fo_test_race", [x], [ca.jacobian(ca.sumsqr(e), x)])
path = compiled.library_path("race", compiled.key("race"))
compiled.build([(path, compiled.write_functions([fn]))])
native = compiled.NativeFunction(path, "fo_test_race")
print(float(native([0.1] * 40)[0].sum()))
"""


def test_two_processes_building_at_once(tmp_path: Path) -> None:
    env = {"FO_CACHE_DIR": str(tmp_path), "PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    procs = [subprocess.Popen([sys.executable, "-c", _BUILDER], env=env, cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    outs = [p.communicate(timeout=100) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    assert outs[0][0] == outs[1][0]  # both load a complete library and compute the same
    assert [p.suffix for p in tmp_path.iterdir()] == [".so"]  # one library, no temporaries
