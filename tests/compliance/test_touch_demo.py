"""`fo demo --touch`: the emulator's finger on a compliant dome, end to end (simulated time)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from fo_firmware_host.emulated import fo_command

pytestmark = pytest.mark.timeout(300)


def test_touch_demo_renders_a_soft_dome(tmp_path: Path) -> None:
    out = subprocess.run(fo_command("demo", "--touch", "--lockstep", "--stiffness", "300",
                                    "--json", "--out", str(tmp_path)),
                         capture_output=True, text=True, timeout=280, check=False)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["wanted_N_per_m"] == 300.0 and not summary["fault"]
    # it yields like a soft object, not like the rigid mesh (~1700 N/m at this node)
    assert 100.0 < summary["rendered_N_per_m"] < 900.0, summary
    assert summary["indent_mm"] > 0.5
    assert summary["png"] is None or Path(summary["png"]).stat().st_size > 0
