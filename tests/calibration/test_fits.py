"""Every fit on traces from the real emulated plant, against its ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fo_firmware_host.calibration import fits
from fo_firmware_host.calibration.config import ProcedureConfig
from fo_firmware_host.calibration.laws import Push, Sweep
from fo_firmware_host.calibration.record import Trace
from hil_mock.plant import Plant
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json
from tests.calibration._truth import errors
from tests.calibration.plant_io import PlantIO

CFG = ProcedureConfig()
ALL = list(range(24))


def plant_io(seed: int) -> PlantIO:
    return PlantIO(Plant(load_plant(None, seed, 24), seed=seed), seed=seed)


def test_encoder_check_flags_magnet_and_parity() -> None:
    io = PlantIO.seeded(1)
    io.plant.magnet_loss(3)
    io.plant.parity_errors(5, 0.2)
    checks = fits.fit_encoder_check(io.run([], None, 200).words)
    assert isinstance(checks[3].error, fits.MagnetMissing)
    assert isinstance(checks[5].error, fits.EncoderFault)
    assert "parity" in checks[5].reason
    good = [c for c in checks if c.axis not in (3, 5)]
    assert all(c.passed for c in good), [c.reason for c in good if not c.passed]
    assert all(c.noise_counts < 1.0 for c in good)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_zero_from_jig_within_one_count_including_the_wrap(seed: int) -> None:
    io = plant_io(seed)
    params = io.plant.params.with_values([0], enc_offset=0.2).with_values([1], enc_offset=1023.8)
    io = PlantIO(Plant(params, seed=seed), seed=seed)
    zeros = fits.fit_zero_jig(io.run([], None, 200).words)
    for a, z in enumerate(zeros):
        assert isinstance(z, fits.ZeroFit)
        err = float(fits.wrap_counts(z.offset_counts - params.enc_offset[a]))
        assert abs(err) <= 1.0, (a, z.offset_counts, params.enc_offset[a])


def _pushes(io: PlantIO, until: str) -> tuple[Trace, Trace]:
    seconds = 2.0 * CFG.stop_angle_rad / CFG.push_speed_rad_s + 1.5
    out = []
    for sign in (1.0, -1.0):
        law = Push(24, sign, CFG, io.dt, until).bind(ALL)
        out.append(io.run(ALL, law, round((seconds if until == "stall" else 1.0) / io.dt)))
    return out[0], out[1]


@pytest.fixture(scope="module", params=[1, 2])
def swept(request: pytest.FixtureRequest) -> dict[str, object]:
    """All 24 axes driven together (the plant's axes are independent): direction,
    stops and sweeps, axis 6 with its magnet lost and axis 9 with a stuck motor."""
    seed = request.param
    io = PlantIO.seeded(seed)
    io.plant.magnet_loss(6)
    io.plant.stuck_motor(9)
    d_pos, d_neg = _pushes(io, "moved")
    s_pos, s_neg = _pushes(io, "stall")
    p = io.plant.params
    dirs = [fits.fit_direction(d_pos, d_neg, a) for a in ALL]
    zeros = [
        fits.fit_zero_stops(
            s_pos,
            s_neg,
            a,
            CFG.stop_angle_rad,
            newton_per_amp=CFG.newton_per_amp,
            nominal_counts_per_rad=CFG.nominal_counts_per_rad,
            probe_low_n=CFG.probe_force_n[0],
            stop_compliance_rad_per_n=CFG.stop_compliance_rad_per_n,
        )
        for a in ALL
    ]
    ok = [a for a in ALL if a not in (6, 9)]
    ok_zeros = [z for a, z in enumerate(zeros) if a in ok and isinstance(z, fits.ZeroFit)]
    assert len(ok_zeros) == len(ok), zeros
    law = Sweep(
        CFG,
        io.dt,
        ok,
        [p.enc_offset[a] for a in ok],
        [int(p.enc_direction[a]) for a in ok],
        [1] * len(ok),
        [z.slide_force_n for z in ok_zeros],
        [z.stiffness_n_per_rad for z in ok_zeros],
    )
    sweep = io.run(ok, law, round(law.max_seconds / io.dt) + 2000)
    return {
        "seed": seed,
        "truth": truth_json(p)["axes"],
        "dirs": dirs,
        "zeros": zeros,
        "sweep": sweep,
        "dpos": d_pos,
        "dneg": d_neg,
    }


def test_direction_right_and_faults_named(swept: dict) -> None:
    truth, dirs = swept["truth"], swept["dirs"]
    assert isinstance(dirs[6], fits.MagnetMissing)
    assert isinstance(dirs[9], fits.NoMotion)
    for a, d in enumerate(dirs):
        if a in (6, 9):
            continue
        assert isinstance(d, fits.DirectionFit), d
        assert d.direction == truth[a]["direction"]
        assert d.motor_sign == 1


def test_swapped_encoders_detected(swept: dict) -> None:
    """Axis 2 driven alone, but its joint's encoder is wired to column 3."""

    def swapped(t: Trace) -> Trace:
        words = np.repeat(t.words[:1], t.n_samples, axis=0)  # every other axis at rest
        words[:, 3] = t.words[:, 2]  # the driven joint's encoder reads on column 3
        command = np.zeros_like(t.command_a)
        command[:, 2] = t.command_a[:, 2]
        return Trace(t.t, words, t.motor_counts, t.current_a, command)

    res = fits.fit_direction(swapped(swept["dpos"]), swapped(swept["dneg"]), 2)
    assert isinstance(res, fits.SwappedEncoder), res
    assert res.moved_axis == 3


def test_zero_from_stops_within_one_count(swept: dict) -> None:
    truth, zeros = swept["truth"], swept["zeros"]
    assert isinstance(zeros[6], fits.MagnetMissing)
    assert isinstance(zeros[9], fits.NoMotion | fits.StopNotFound)
    for a, z in enumerate(zeros):
        if a in (6, 9):
            continue
        assert isinstance(z, fits.ZeroFit), z
        assert abs(fits.wrap_counts(z.offset_counts - truth[a]["zero_offset_counts"])) <= 1.0
        assert z.direction == truth[a]["direction"]


def test_stiffness_probe_within_three_percent(swept: dict) -> None:
    """The probe on the stops gives the loop stiffness the windup needs (truth: 2 k r_j,
    in N of *measured* force, i.e. scaled by the nominal over the true N/A)."""
    truth, zeros = swept["truth"], swept["zeros"]
    for a, z in enumerate(zeros):
        if a in (6, 9):
            continue
        assert isinstance(z, fits.ZeroFit), z
        k_true = (
            truth[a]["joint_stiffness_Nm_per_rad"]
            / truth[a]["params"]["joint_radius_mm"]
            * 1e3
            * CFG.newton_per_amp
            / truth[a]["tension_per_A_N"]
        )
        assert abs(z.stiffness_n_per_rad / k_true - 1.0) <= 0.03, (a, z.stiffness_n_per_rad, k_true)
        assert z.slide_force_n > 0.5 * truth[a]["sliding_tension_N"], (a, z.slide_force_n)


def test_cable_backlash_and_coulomb_within_targets(swept: dict) -> None:
    truth, zeros, sweep = swept["truth"], swept["zeros"], swept["sweep"]
    worst = {"backlash_rel": 0.0, "coulomb_rel": 0.0}
    for a in ALL:
        if a in (6, 9):
            continue
        z = zeros[a]
        assert isinstance(z, fits.ZeroFit)
        c = fits.fit_cable(
            sweep,
            a,
            truth[a]["zero_offset_counts"],
            truth[a]["direction"],
            1,
            CFG.newton_per_amp,
            CFG.nominal_counts_per_rad,
            z.stiffness_n_per_rad,
            drive_friction_n=z.gear_friction_n,
        )
        assert isinstance(c, fits.CableFit), c
        e = errors(
            truth[a],
            z.offset_counts,
            z.direction,
            c.backlash_rad,
            0.5 * (c.coulomb_pos_n + c.coulomb_neg_n),
        )
        for k in worst:
            worst[k] = max(worst[k], abs(e[k]))
        assert abs(e["backlash_rel"]) <= 0.15, (a, c.backlash_rad, truth[a]["backlash_deg"])
        assert abs(e["coulomb_rel"]) <= 0.20, (a, c.coulomb_pos_n, truth[a]["sliding_tension_N"])
    print(
        f"seed {swept['seed']}: worst backlash {worst['backlash_rel']:+.1%}, "
        f"Coulomb {worst['coulomb_rel']:+.1%}"
    )


def test_cable_without_motion_is_no_motion() -> None:
    io = PlantIO.seeded(4)
    trace = io.run([], None, 500)
    res = fits.fit_cable(trace, 0, 512.0, 1, 1, 19.0, 3716.0)
    assert isinstance(res, fits.NoMotion | fits.NotEnoughData)


def test_circular_mean_across_the_wrap() -> None:
    mean, std = fits.circular_mean_std(np.array([1022, 1023, 0, 1, 1023, 0]))
    assert math.isclose(float(fits.wrap_counts(mean - 1023.5)), 0.0, abs_tol=0.05)
    assert std < 1.5
