"""`fo solve shape` in a fresh process: strict JSON with the physical verdict, and a picture."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _strict(text: str) -> dict[str, object]:
    def refuse(name: str) -> None:
        raise ValueError(f"not strict JSON: {name}")

    out: dict[str, object] = json.loads(text, parse_constant=refuse)
    return out


def test_shape_json_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "cyl.png"
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "solve", "shape", "--cylinder", "69.8", "--ko",
         "0.05", "--json", "--plot", str(png)],
        cwd=ROOT, capture_output=True, text=True, timeout=110,
    )
    assert proc.returncode == 0, proc.stderr
    out = _strict(proc.stdout)
    # the shape: inside the domain now, held there by the margin, not rendered
    assert out["in_domain"] is True and out["rendered"] is False
    assert "domain" in out["binding"] and "joint limit" in out["binding"]  # type: ignore[operator]
    assert isinstance(out["min_clearance_mm"], float) and out["min_clearance_mm"] > 0.5
    assert 0 < out["time_s"] < out["wall_s"]  # type: ignore[operator]
    assert png.read_bytes()[:4] == b"\x89PNG"
