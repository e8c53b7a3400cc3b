"""The .fot table file: round trip, corruption, version and geometry refusal, lookup."""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from _fo_table_fakes import flat_solution, perturbed_solution

from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY, Geometry
from fo_firmware_host.table_spec import ShapeSpec
from fo_firmware_host.tables import (
    FORMAT_VERSION,
    LINKS,
    MAGIC,
    Table,
    current_geometry,
    encode_table,
    failed_solution,
    make_table,
    read_table,
    schema,
    write_table,
)
from protocol.errors import FileFormatError

ARRAYS = ("alpha", "beta", "tau", "l", "nodes", "normals", "d", "a")
SCALARS = ("yaw", "F", "Fp", "Fo", "ko", "kp", "loop_residual_m", "time_s", "iterations",
           "converged", "status", "active_limits", "mode")


def _table(n: int = 6) -> Table:
    shapes = [ShapeSpec.make("paraboloid", 0.1, A=4.0, B=float(b)) for b in range(n - 3)]
    shapes += [ShapeSpec.make("sphere", 0.05, rho=3.25),
               ShapeSpec.make("cylinder", 0.05, rho=-16.5),
               ShapeSpec.make("sphere", 0.05, 0.5, name="bowl", rho=1.0 / 3.0)]
    results = [(s, perturbed_solution(i, s.ko, s.kp)) for i, s in enumerate(shapes)]
    results[1] = (shapes[1], failed_solution(shapes[1].ko, shapes[1].kp, "boom"))
    return make_table(results, meta={"spec": "test.toml"})


def _assert_same(a: Table, b: Table) -> None:
    assert a.names() == b.names()
    assert dict(a.geometry) == dict(b.geometry)
    for ea, eb in zip(a, b, strict=True):
        assert ea.shape == eb.shape
        for k in ARRAYS:
            x, y = getattr(ea.solution, k), getattr(eb.solution, k)
            assert x.dtype == y.dtype == np.float64
            np.testing.assert_array_equal(x, y)  # bit for bit (NaN == NaN here)
        for k in SCALARS:
            x, y = getattr(ea.solution, k), getattr(eb.solution, k)
            assert x == y or (x != x and y != y), k
        la, lb = ea.solution.lam_g, eb.solution.lam_g
        assert (la is None) == (lb is None)
        if la is not None:
            np.testing.assert_array_equal(la, lb)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    t = _table()
    path = write_table(tmp_path / "t.fot", t)
    back = read_table(path)
    _assert_same(t, back)
    assert back.version == FORMAT_VERSION
    assert back.meta["spec"] == "test.toml" and back.meta["created"]
    assert back.schema["axes"][:3] == ["1->2.alpha", "1->2.beta", "1->4.alpha"]
    np.testing.assert_array_equal(back.actuated()[2], t.entries[2].solution.actuated)
    # a second write of what was read gives the same bytes (created is kept)
    assert encode_table(back) == path.read_bytes()
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left no temp file


def test_schema_matches_design_link_order() -> None:
    assert schema()["links"] == [f"{i}->{j}" for i, j in LINKS]
    assert len(schema()["axes"]) == 24


def test_lookup_by_name_and_grid() -> None:
    t = _table()
    assert t["bowl"].shape.kind == "sphere"
    assert t.get("nope") is None
    with pytest.raises(KeyError):
        t["nope"]
    e = t.find("paraboloid", A=4, B=2, ko=0.1)
    assert e.name == "paraboloid_A4_B2_ko0.1_kp1"
    assert t.find("sphere", rho=1 / 3).name == "bowl"
    assert len(t.select("paraboloid")) == 3
    assert len(t.select(ko=0.05)) == 3
    with pytest.raises(KeyError, match="2 sphere entries"):
        t.find("sphere", ko=0.05)
    assert not t[1].ok and t[1].solution.status == "error: boom"


def test_duplicate_names_refused() -> None:
    s = ShapeSpec.make("sphere", 0.05, rho=1.0)
    with pytest.raises(ValueError, match="duplicate"):
        make_table([(s, flat_solution()), (s, flat_solution())])


def _refused(path: Path, match: str) -> FileFormatError:
    with pytest.raises(FileFormatError, match=match) as info:
        read_table(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "\n" not in msg
    return info.value


def test_flipped_byte_anywhere_refused(tmp_path: Path) -> None:
    good = encode_table(_table())
    path = tmp_path / "bad.fot"
    rng = np.random.default_rng(1)
    # the data section, the JSON header, the CRC itself, and the length field
    spots = [*rng.integers(24, len(good), 20), len(good) - 1, 17]
    for pos in spots:
        data = bytearray(good)
        data[pos] ^= 0x10
        path.write_bytes(bytes(data))
        _refused(path, "corrupt|truncated")


def test_truncated_refused(tmp_path: Path) -> None:
    good = encode_table(_table())
    path = tmp_path / "short.fot"
    for n in (len(good) - 1, len(good) // 2, 30, 10, 0):
        path.write_bytes(good[:n])
        _refused(path, "truncated" if n >= 8 else "truncated|magic")


def test_not_a_table_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.fot"
    path.write_text("[shapes]\nthis is a spec, not a table\n")
    _refused(path, "bad magic")
    _refused(tmp_path / "missing.fot", "cannot read")


def _rewrite(data: bytes, version: int | None = None, header: bytes | None = None) -> bytes:
    """Re-encode with a new version and/or JSON header and a valid CRC (a foreign file)."""
    magic, ver, flags, hlen, _total = struct.unpack_from("<8sHHIQ", data)
    old_header = data[24:24 + hlen]
    rest = data[24 + hlen:-4]
    new_header = old_header if header is None else header + b" " * ((-len(header)) % 8)
    body = struct.pack("<8sHHIQ", magic, ver if version is None else version, flags,
                       len(new_header), 24 + len(new_header) + len(rest) + 4) + new_header + rest
    return body + struct.pack("<I", zlib.crc32(body))


def test_version_mismatch_refused(tmp_path: Path) -> None:
    good = encode_table(_table())
    path = tmp_path / "v2.fot"
    path.write_bytes(_rewrite(good, version=FORMAT_VERSION + 1))
    _refused(path, f"version {FORMAT_VERSION + 1} is newer")
    path.write_bytes(_rewrite(good, version=0))
    _refused(path, "version 0 is older")


def test_geometry_mismatch_refused(tmp_path: Path) -> None:
    other = dataclasses.replace(DEFAULT_GEOMETRY, e=4e-3, l_max=40e-3)
    t = make_table([(ShapeSpec.make("sphere", 0.05, rho=1.0), flat_solution())],
                   geometry=other.as_dict())
    path = write_table(tmp_path / "g.fot", t)
    err = _refused(path, "another geometry")
    assert "e=0.004, here 0.003" in str(err) and "l_max" in str(err)
    # the table itself is fine: with its own geometry, or unchecked, it reads
    assert read_table(path, geometry=other.as_dict()).geometry["e"] == 4e-3
    assert len(read_table(path, check_geometry=False)) == 1
    assert current_geometry() == Geometry().as_dict()


def test_axis_order_mismatch_refused(tmp_path: Path) -> None:
    good = encode_table(_table())
    hlen = struct.unpack_from("<I", good, 12)[0]
    header = good[24:24 + hlen].rstrip()
    swapped = header.replace(b'"1->2.alpha","1->2.beta"', b'"1->2.beta","1->2.alpha"', 1)
    assert swapped != header
    path = tmp_path / "axes.fot"
    path.write_bytes(_rewrite(good, header=swapped))
    _refused(path, "another axis order")


def test_malformed_header_refused(tmp_path: Path) -> None:
    good = encode_table(_table())
    hlen = struct.unpack_from("<I", good, 12)[0]
    header = good[24:24 + hlen].rstrip()
    path = tmp_path / "h.fot"
    path.write_bytes(_rewrite(good, header=header.replace(b'"count":6', b'"count":7')))
    _refused(path, "malformed table header")
    path.write_bytes(_rewrite(good, header=b"{not json"))
    _refused(path, "malformed table header")
    assert MAGIC.startswith(b"\x89FOT")
