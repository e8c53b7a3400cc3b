"""The daemon on a calibration file written by `fo calibrate all` (not made from the truth).

`fo calibrate all --yes --parallel 4` runs as its own process on the lockstep emulated module
(``emu://?seed=1``, simulated time); the daemon then drives another instance of the
same seed on the file it wrote and must track a table entry as it does on the
truth-made file.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.emulated import daemon_config, data_dir, fo_command
from fo_firmware_host.tables import read_table
from hil_mock.truth import Truth
from tests.daemon.service_harness import ok, running, sim_sleep, wait_until

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(900)


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("calibrate") / "calibration.json"
    cmd = fo_command("calibrate", "all", "--yes", "--parallel", "4", "--link", "emu://?seed=1",
                     "-o", str(out))
    run = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=800, check=False)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    return out


async def test_daemon_tracks_on_a_measured_calibration(measured: Path, tmp_path: Path) -> None:
    cfg = daemon_config(tmp_path, calibration=measured)
    async with running(tmp_path, cfg=cfg, shape_hz=25.0) as (daemon, c):
        st = await ok(c, op="status")
        assert st["state"] == "idle" and st["calibration"] == str(measured)
        await ok(c, op="enable")
        r = await ok(c, op="goto-shape", shape="bowl")
        await sim_sleep(daemon, r["duration_s"] + 0.5)
        want = np.asarray(read_table(data_dir() / "demo_shapes.fot")["bowl"].solution.actuated)
        tick = daemon.last_tick
        assert tick is not None and daemon.sm.state.value == "enabled", daemon.sm.reason
        assert np.max(np.abs(tick.measured_rad - want)) < np.radians(1.5)
        plant = daemon.session.link.module.plant  # type: ignore[union-attr]
        true_angles = Truth(plant).joint_angles()  # where the joints really are
        assert np.max(np.abs(true_angles - want)) < np.radians(1.5)
        await wait_until(lambda: daemon.live.report is not None and daemon.live.report.ok
                         and daemon.live.report.target == "bowl", what="a live shape")
        report = daemon.live.report
        assert report is not None and report.node_err_mm is not None
        assert report.node_err_mm < 2.0
