"""The daemon's render request on the lockstep emulated module with the emulator's finger."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.compliance.statics import NodeStatics
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.link.emu import EmuAdapter
from hil_mock.fingertip import Fingertip
from tests.daemon.service_harness import error, ok, running, sim_sleep, wait_until

pytestmark = pytest.mark.timeout(180)


def finger_of(daemon: Daemon) -> Fingertip:
    """The emulator's virtual fingertip, hooked into the in-process module's physics."""
    assert daemon.session is not None and isinstance(daemon.session.link, EmuAdapter)
    return Fingertip.attach(daemon.session.link.module)


async def test_render_yields_under_a_press_and_ends_with_the_next_motion(
        tmp_path: Path, dome: tuple[np.ndarray, NodeStatics]) -> None:
    async with running(tmp_path) as (daemon, c):
        assert await error(c, "render", shape="dome", stiffness_n_per_m=300) == "bad-state"
        await ok(c, op="enable")
        r = await ok(c, "render", angles=dome[0].tolist(), stiffness_n_per_m=300.0)
        assert r["render"]["stiffness_n_per_m"] == 300.0
        # the tare waits for the joints to rest (~1 s of simulated time): a generous wall
        # bound, the lockstep daemon runs slower than real time on a loaded machine
        await wait_until(lambda: (daemon.render.as_dict() or {}).get("phase") == "rendering",
                         timeout=90.0, what="the render to start")
        finger = finger_of(daemon)
        rigid = daemon.render.renderer.rigid.copy() if daemon.render.renderer else None
        assert rigid is not None
        finger.press(1, 0.5, ramp=0.2, now=daemon.now)
        await sim_sleep(daemon, 1.0, timeout=90.0)
        st = (await ok(c, "status"))["render"]
        assert st["tared_at_rest"], st  # the bias taken once the tensions stopped drifting
        assert st["node"] == 1 and st["press_N"] > 0.25, st
        assert st["indent_mm"] > 0.5, st  # 0.5 N on 300 N/m would be 1.7 mm
        assert daemon.last_tick is not None
        assert np.abs(daemon.last_tick.setpoint_rad - rigid).max() > 1e-3  # yielded
        # the estimate is in the telemetry, each cycle: the newest record against the
        # render's state now (no await between: the same cycle; the status reply above is
        # some cycles older, and the estimate moves ~0.2 N from cycle to cycle)
        now = daemon.render.as_dict()
        rec = daemon.recorder.last_record()
        assert now is not None and rec is not None and rec["contact_node"] == 1, rec
        assert rec["press"] == pytest.approx(now["press_N"], abs=1e-3)
        assert rec["indent"] > 0.5e-3 and np.isfinite(rec["contact_force"]).all()
        finger.off(daemon.now)
        await ok(c, "goto-shape", shape="flat")
        assert daemon.render.as_dict() is None or not daemon.render.active
        await sim_sleep(daemon, 0.05)
        assert not daemon.render.active
        rec = daemon.recorder.last_record()
        assert rec is not None and rec["contact_node"] == 0 and np.isnan(rec["press"])
