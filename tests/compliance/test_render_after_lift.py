"""Render, press, lift, render again (lockstep): the second render starts untouched."""

from __future__ import annotations

import pytest

from fo_firmware_host.emulated import DEMO_SEED
from tools.touch import Rig, render_run

pytestmark = pytest.mark.timeout(300)


async def test_a_render_after_a_lifted_press_sees_no_press_before_the_finger_touches(
        ) -> None:
    """A 300 N/m render pressed 1.3 mm deep, the finger lifted (``off``), the next render
    tared and the finger brought back from where it waits: it must not come on inside
    the node the first object gave back (it did: a kick of tens of N that the next
    render read as a 0.5 N press and dented, the real-time bench's 'phantom dent')."""
    rig = await Rig.open(DEMO_SEED)
    try:
        first = await render_run(rig, 1, 300.0, 0.4)
        assert first["indent_mm"] > 1.0, first  # a dent, given back after the lift
        second = await render_run(rig, 1, 1000.0, 0.4)
    finally:
        await rig.close()
    assert second["travel_force_max_N"] == 0.0, second  # nothing touched on the way
    assert second["untouched_dent_share"] == 0.0, second
    assert second["untouched_press_rms_N"] < 0.15, second
    assert abs(second["rendered_N_per_m"] / 1000.0 - 1.0) < 0.3, second
