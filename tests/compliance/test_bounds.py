"""The bounds docs/compliance.md rests on (round 9), from ``bench/compliance_bounds``."""

from __future__ import annotations

import numpy as np
import pytest

from bench.compliance_bounds import detection_um, dither_run, static_bounds
from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration
from fo_firmware_host.compliance.statics import NodeStatics
from fo_firmware_host.emulated import DEMO_SEED, shipped_calibration
from hil_mock.plant import Plant
from hil_mock.plant_params import load_plant


def test_a_dither_slides_the_sheath_only_where_a_hand_feels_it() -> None:
    """Node 1's axis 0 (the lowest sheath friction) under the render press's tension: at
    250 Hz even 0.9 A (of the 1 A limit) leaves the joint stuck, the swing filtered out
    by the motor's reflected mass; at 50 Hz 0.05 A slides it, with a joint vibration that
    puts the node (33 um per mrad) above the 2.5 um detection threshold there."""
    params = load_plant(None, DEMO_SEED)
    bias = 5.57 * 0.4  # N of tension per N of press on axis 0, times the 0.4 N press
    fast = dither_run(params, 0, bias, 250.0, 0.9)
    assert fast["sliding_share"] == 0.0 and fast["tension_half_pp_N"] < 0.6, fast
    slow = dither_run(params, 0, bias, 50.0, 0.05)
    assert slow["sliding_share"] > 0.5, slow
    assert slow["joint_half_pp_rad"] * 0.033 * 1e6 > detection_um(50.0), slow
    assert detection_um(250.0) == 0.1 and detection_um(20.0) == detection_um(40.0)


def test_hidden_press_over_capacity_does_not_depend_on_the_pretension(
        dome: tuple[np.ndarray, NodeStatics]) -> None:
    """The capstan band and the envelope both scale with the pretension (less the floor):
    doubling the pretension and the floor keeps every node's hidden / capacity."""
    statics = dome[1]
    cal = to_axis_calibration(read_calibration(shipped_calibration(DEMO_SEED)))
    breakaway = Plant(load_plant(None, DEMO_SEED), seed=DEMO_SEED).breakaway_tension()
    nodes = list(range(1, 9))
    base = static_bounds(statics, cal, breakaway, nodes)
    cal.pretension_n[:] *= 2.0
    cal.tension_floor_n[:] *= 2.0
    cal.tension_max_n[:] = 4.0 * cal.pretension_n  # the upper side stays out of the way
    doubled = static_bounds(statics, cal, 2.0 * breakaway, nodes)
    for node in map(str, nodes):
        assert doubled[node]["hidden_over_capacity"] == pytest.approx(
            base[node]["hidden_over_capacity"], rel=1e-12), node
        assert doubled[node]["capacity_N"] > 1.9 * base[node]["capacity_N"], node
    assert base["1"]["hidden_N"] / 0.4 > 0.2  # even node 1's band exceeds 20 % of the press
