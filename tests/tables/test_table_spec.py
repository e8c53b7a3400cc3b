"""The TOML spec file of `fo solve table`: expansion and clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from fo_firmware_host.table_spec import ShapeSpec, load_spec, parse_spec, shipped_spec
from protocol.errors import FileFormatError


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "spec.toml"
    p.write_text(text)
    return p


def test_grid_pairs_ranges_and_named(tmp_path: Path) -> None:
    spec = load_spec(_write(tmp_path, """
version = 1
description = "demo"
[defaults]
ko = [0.01, 0.1]
[[paraboloid]]
A = [4, 8]
B = [2, -2]
[[paraboloid]]
AB = [[4, 4]]
ko = 0.05
kp = 2
[[cylinder]]
rho = { start = 0.0, stop = 10.0, num = 3 }
ko = 0.05
[[shape]]
name = "bowl"
kind = "sphere"
rho = 3.0
"""))
    names = [s.name for s in spec.shapes]
    assert spec.description == "demo"
    assert len(names) == 4 * 2 + 1 + 3 + 2
    assert names[:3] == ["paraboloid_A4_B2_ko0.01_kp1", "paraboloid_A4_B2_ko0.1_kp1",
                         "paraboloid_A4_B-2_ko0.01_kp1"]
    assert "paraboloid_A4_B4_ko0.05_kp2" in names
    assert [s.param_dict["rho"] for s in spec.shapes if s.kind == "cylinder"] == [0.0, 5.0, 10.0]
    # a named shape with two weights gets one entry per weight
    assert names[-2:] == ["bowl_ko0.01_kp1", "bowl_ko0.1_kp1"]
    assert spec.shapes[-1] == ShapeSpec.make("sphere", 0.1, 1.0, "bowl_ko0.1_kp1", rho=3.0)


def test_shipped_paper_spec_parses() -> None:
    spec = load_spec(shipped_spec("paper_shapes"))
    table3 = [s for s in spec.shapes if s.kind == "paraboloid" and s.name.startswith("parab")]
    pairs = {(s.param_dict["A"], s.param_dict["B"], s.ko) for s in table3}
    want = {(a, b, ko) for a, b in [(4, 2), (4, -2), (4, 4), (8, 2)] for ko in (0.01, 0.1)}
    assert want <= pairs
    named = {s.name for s in spec.shapes}
    assert {"flat", "bowl", "dome", "saddle"} <= named
    sweep = load_spec(shipped_spec("curvature_sweep")).shapes
    assert {s.kind for s in sweep} == {"sphere", "cylinder"} and len(sweep) == 34
    with pytest.raises(FileNotFoundError):
        shipped_spec("nope")


@pytest.mark.parametrize(("text", "match"), [
    ("", "version: missing"),
    ("version = 2\n[[sphere]]\nrho=1\nko=0", "version: unsupported spec version 2"),
    ("version = 1", "lists no shapes"),
    ("version = 1\n[[sphere]]\nrho = 1", r"sphere\[0\]: no ko given"),
    ("version = 1\n[[sphere]]\nrho = 'big'\nko = 0.1", r"sphere\[0\].rho: expected a number"),
    ("version = 1\n[[sphere]]\nrho = []\nko = 0.1", r"sphere\[0\].rho: empty list"),
    ("version = 1\n[[sphere]]\nrho = [1, true]\nko = 0.1",
     r"sphere\[0\].rho\[1\]: expected a number"),
    ("version = 1\n[[sphere]]\nrho = 1\nko = -0.1", r"sphere\[0\].ko: weights must be >= 0"),
    ("version = 1\n[[sphere]]\nrho = 1\nradius = 2\nko = 0", r"sphere\[0\].radius: unknown key"),
    ("version = 1\n[[sphere]]\nko = 0", r"sphere\[0\]: missing rho"),
    ("version = 1\n[[paraboloid]]\nA = 1\nko = 0", r"paraboloid\[0\]: missing B"),
    ("version = 1\n[[paraboloid]]\nAB = [[1, 2, 3]]\nko = 0", r"paraboloid\[0\].AB\[0\]: expected"),
    ("version = 1\n[[paraboloid]]\nAB = [[1, 2]]\nA = 1\nko = 0", "either AB or A and B"),
    ("version = 1\n[[cylinder]]\nrho = {start = 0, stop = 1}\nko = 0", "range needs exactly"),
    ("version = 1\n[[cylinder]]\nrho = {start = 0, stop = 1, num = 0}\nko = 0",
     r"cylinder\[0\].rho.num: expected an integer"),
    ("version = 1\n[defaults]\nkq = 1", "defaults.kq: unknown key"),
    ("version = 1\n[sphere]\nrho = 1", r"sphere: expected an array of tables"),
    ("version = 1\nspheres = 3", "spheres: unknown key"),
    ("version = 1\n[[shape]]\nkind = 'sphere'\nrho = 1\nko = 0", r"shape\[0\].name: expected"),
    ("version = 1\n[[shape]]\nname = 'x'\nkind = 'torus'\nko = 0",
     r"shape\[0\].kind: expected one of"),
    ("version = 1\n[[shape]]\nname = 'x'\nkind = 'sphere'\nrho = [1, 2]\nko = 0",
     r"shape\[0\].rho: expected a number"),
    ("version = 1\n[[sphere]]\nrho = [1, 1]\nko = 0", "appears twice"),
    ("version = 1\n[[sphere]\n", "invalid TOML"),
])
def test_spec_errors_name_file_and_key(tmp_path: Path, text: str, match: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(FileFormatError, match=match) as info:
        load_spec(path)
    assert str(info.value).startswith(f"{path}: ") and "\n" not in str(info.value)


def test_unreadable_spec(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot read"):
        load_spec(tmp_path / "nope.toml")
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe")
    with pytest.raises(FileFormatError, match="not UTF-8"):
        load_spec(tmp_path / "bin.toml")


def test_parse_spec_without_file() -> None:
    spec = parse_spec({"version": 1, "sphere": [{"rho": 2, "ko": 0}]})
    assert spec.shapes[0].name == "sphere_rho2_ko0_kp1"
    with pytest.raises(ValueError):
        ShapeSpec.make("sphere", 0.0, A=1.0)
