"""Physics, sensors, faults, plant file and ground truth of the emulated plant."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from hil_mock.plant import FaultEvent, Plant
from hil_mock.plant_params import PlantParams, load_plant
from hil_mock.truth import Truth, truth_json, write_truth_json
from protocol.errors import FileFormatError

DT = 1e-3
CPR = 1024 / (2 * math.pi)
LOSSLESS = dict(
    friction_frac=0.0,
    stiction_ratio=1.0,
    cable_damping=0.0,
    sheath_viscous=0.0,
    joint_damping=0.0,
    motor_viscous=0.0,
    gear_friction=0.0,
    backlash=0.0,
)


def nominal(n_axes: int = 4) -> PlantParams:
    return load_plant(None, seed=None, n_axes=n_axes)


def decode(words: np.ndarray) -> dict[str, np.ndarray]:
    """Independent AS5040 decoder (docs/protocol.md)."""
    w = words.astype(np.int64)
    parity = np.array([bin(int(x)).count("1") % 2 for x in w])
    return {
        "counts": (w >> 6) & 0x3FF,
        "ocf": (w >> 5) & 1,
        "cof": (w >> 4) & 1,
        "lin": (w >> 3) & 1,
        "inc": (w >> 2) & 1,
        "dec": (w >> 1) & 1,
        "parity_ok": parity == 0,
    }


def valid(d: dict[str, np.ndarray]) -> np.ndarray:
    out: np.ndarray = (
        d["parity_ok"] & (d["ocf"] == 1) & (d["cof"] == 0) & ~((d["inc"] == 1) & (d["dec"] == 1))
    )
    return out


def joint_from_counts(counts: np.ndarray, params: PlantParams) -> np.ndarray:
    """Joint angle from AS5040 counts with the true offset and direction (a perfect calibration)."""
    d = np.mod(counts + 0.5 - params.enc_offset + 512.0, 1024.0) - 512.0
    out: np.ndarray = d * params.enc_direction / CPR
    return out


class DrumServo:
    """Test-side PD position servo of the motor drum on the motor encoder (joint-angle units)."""

    def __init__(self, plant: Plant, kp: float = 40.0, kd: float = 0.3) -> None:
        p = plant.params
        self.scale = 2 * math.pi / p.motor_cpr * (p.capstan_radius / p.gear_ratio) / p.joint_radius
        self.base = plant.drum_angle_at_joint.copy()
        self.kp, self.kd = kp, kd
        self.vel = np.zeros(plant.n_axes)
        self.prev: np.ndarray | None = None

    def __call__(self, counts: np.ndarray, ref: np.ndarray) -> np.ndarray:
        drum = self.base + counts * self.scale
        if self.prev is not None:  # filtered velocity, 50 Hz
            self.vel += 0.27 * ((drum - self.prev) / DT - self.vel)
        self.prev = drum
        out: np.ndarray = self.kp * (ref - drum) - self.kd * self.vel
        return out


# ---------------------------------------------------------------- backlash, friction


def test_triangle_sweep_shows_configured_backlash() -> None:
    backlash_deg = np.array([0.5, 1.5, 3.0, 4.0])
    params = load_plant(None, seed=11, n_axes=4)
    params = params.with_values(None, initial_angle=0.0)
    for a, b in enumerate(backlash_deg):
        params = params.with_values([a], backlash=math.radians(b))
    plant = Plant(params, seed=2)
    servo = DrumServo(plant)
    amp, period = math.radians(12.0), 6.0
    n = int(period / DT)
    q, m, t_net = [], [], []
    for k in range(2 * n):
        ph = (k * DT / period) % 1.0
        tri = 4 * ph if ph < 0.25 else (2 - 4 * ph if ph < 0.75 else 4 * ph - 4)
        s = plant.sample()
        q.append(joint_from_counts(s.as5040_word.astype(np.int64) >> 6, params))
        m.append(plant.drum_angle_at_joint.copy())
        t_net.append(plant.net_tension())
        plant.step(servo(s.motor_counts, np.full(4, amp * tri)), DT)
    qa, ma, ta = (np.array(v)[n:] for v in (q, m, t_net))
    # second period: rising through 0 around ph 0 and 1, falling around ph 0.5
    up = np.r_[0 : int(0.15 * n), int(0.85 * n) : n]
    dn = np.r_[int(0.35 * n) : int(0.65 * n)]
    width = np.mean(ma[up] - qa[up], axis=0) - np.mean(ma[dn] - qa[dn], axis=0)
    windup = (ta[up].mean(0) - ta[dn].mean(0)) / (2 * params.cable_stiffness) / params.joint_radius
    measured = np.degrees(width - windup)
    assert np.all(ta[up].mean(0) > 0.5) and np.all(ta[dn].mean(0) < -0.5)  # it really slid
    np.testing.assert_allclose(measured, backlash_deg, rtol=0.10)
    # the raw hysteresis is wider than the backlash by the friction windup
    assert np.all(np.degrees(width) > backlash_deg + 0.3)


def _ramp_until_breakaway(
    plant: Plant, rate_A_per_s: float, t_max: float, load_n: np.ndarray | None = None
) -> np.ndarray:
    """Ramp the current slowly from holding ``load_n`` (resisting, N) until the joint moves."""
    p = plant.params
    i0 = np.zeros(plant.n_axes)
    if load_n is not None:
        # start at rest with the cable already carrying the load
        stiff, t0 = p.cable_stiffness, p.pretension
        xe = np.where(load_n < 2 * t0, load_n / (2 * stiff), (load_n - t0) / stiff)
        drum = (0.5 * p.backlash * p.joint_radius + xe) / p.joint_radius
        i0 = load_n * p.capstan_radius / (p.kt * p.gear_ratio)
        plant.set_state(joint_angle=0.0, drum_angle_at_joint=drum, current=i0)
        plant.set_external_torque(-load_n * p.joint_radius)
    q0 = plant.joint_angle.copy()
    at_break = np.full(plant.n_axes, np.nan)
    for k in range(int(t_max / DT)):
        before = plant.net_tension()  # the tension that started the motion
        plant.step(i0 + rate_A_per_s * k * DT, DT)
        moved = (plant.joint_angle != q0) & np.isnan(at_break)
        at_break[moved] = before[moved]
        if not np.isnan(at_break).any():
            break
    return at_break


def test_breakaway_tension_matches_capstan_friction() -> None:
    fr = np.array([0.10, 0.20, 0.30, 0.40])
    params = nominal(4).with_values(None, friction_frac=0.0, backlash=math.radians(1.0))
    for a, f in enumerate(fr):
        params = params.with_values([a], friction_frac=f)
    s_static = -np.log1p(-fr) * params.stiction_ratio
    expected = 2 * params.pretension * np.tanh(s_static)
    plant = Plant(params)
    q0 = plant.joint_angle.copy()
    got = _ramp_until_breakaway(plant, 0.05, 8.0)
    np.testing.assert_allclose(got, expected, rtol=0.03)
    np.testing.assert_allclose(
        got, [e["breakaway_tension_N"] for e in truth_json(params)["axes"]], rtol=0.03
    )
    assert np.all(plant.joint_angle > q0)


def test_friction_follows_pretension_and_load() -> None:
    """Capstan law in a pull-pull loop: while both cables are taut the breakaway tension
    against a load L is (L + 2 T0 sinh s)/cosh s (set by the pretension); once the slack
    side goes slack it is L e^s, so the friction then grows with the load."""
    params = nominal(4).with_values(None, friction_frac=0.3, backlash=math.radians(1.0))
    params = params.with_values([3], pretension=1.5)
    load_n = np.array([0.0, 1.0, 8.0, 0.0])  # N at the joint pulley, resisting
    plant = Plant(params)
    got = _ramp_until_breakaway(plant, 0.05, 6.0, load_n)
    s = -math.log1p(-0.3) * params.stiction_ratio
    taut = (load_n + 2 * params.pretension * np.sinh(s)) / np.cosh(s)
    expected = np.where(params.pretension - taut / 2 > 0, taut, load_n * np.exp(s))
    assert expected[2] == pytest.approx(8.0 * np.exp(s[2]))  # axis 2 is in the slack regime
    np.testing.assert_allclose(got, expected, rtol=0.03)
    friction = got - load_n
    assert friction[2] > 1.5 * friction[0]  # grows with the load once one side is slack
    assert friction[3] == pytest.approx(0.5 * friction[0], rel=0.03)  # scales with pretension


def test_sticks_exactly_at_rest_below_breakaway() -> None:
    params = nominal(2)
    plant = Plant(params)
    brk = plant.breakaway_tension()
    plant.step(0.0, DT)
    tension_per_A = params.kt * params.gear_ratio / params.capstan_radius
    # hold 80 % of the breakaway tension (plus the gearbox friction), and a small finger torque
    plant.set_external_torque([0.0, 0.3 * brk[1] * params.joint_radius[1]])
    for _ in range(300):
        plant.step(0.8 * brk / tension_per_A, DT)
    q = plant.joint_angle.copy()
    for _ in range(5000):
        plant.step(0.8 * brk / tension_per_A, DT)
    assert np.array_equal(plant.joint_angle, q)
    assert np.array_equal(plant.joint_velocity, np.zeros(2))


def test_stick_slip_under_a_slow_drive() -> None:
    params = nominal(1).with_values(None, stiction_ratio=1.25)
    plant = Plant(params)
    moving = []
    for k in range(4000):
        ref = math.radians(2.0) * k * DT
        err = ref - plant.drum_angle_at_joint[0]
        plant.step(
            60.0 * err
            - 0.3
            * plant.motor_velocity[0]
            * (params.capstan_radius[0] / params.gear_ratio[0] / params.joint_radius[0]),
            DT,
        )
        moving.append(plant.joint_velocity[0] != 0.0)
    mv = np.array(moving[1500:])
    starts = np.count_nonzero(mv[1:] & ~mv[:-1])
    assert starts >= 5  # repeated slips ...
    assert 0.05 < mv.mean() < 0.6  # ... separated by sticking


def test_hard_stops_hold_the_joint_limits() -> None:
    params = nominal(2)
    plant = Plant(params)
    for _ in range(1500):
        plant.step([1.0, -1.0], DT)
    lim = params.joint_limit
    q = plant.joint_angle
    assert q[0] > lim[0] - 1e-3 and q[1] < -lim[1] + 1e-3
    assert np.all(np.abs(q) < lim + math.radians(0.5))  # stiff: < 0.5 deg penetration at 1 A


# ---------------------------------------------------------------- energy, integrator


def test_lossless_linear_loop_conserves_discrete_energy() -> None:
    params = nominal(3).with_values(None, **LOSSLESS)
    plant = Plant(params)
    # opposite momenta: the loop rings in place (no drift towards a stop)
    vz = np.array([0.2, -0.3, 0.4]) * params.joint_radius
    g = params.capstan_radius / params.gear_ratio
    vu = -(params.joint_inertia / params.joint_radius**2) * vz / (params.rotor_inertia / g**2)
    plant.set_state(joint_velocity=vz / params.joint_radius, motor_velocity=vu / g)
    plant.step(0.0, DT)
    e0 = plant.discrete_energy()
    for _ in range(3000):
        plant.step(0.0, DT)
        np.testing.assert_allclose(plant.discrete_energy(), e0, rtol=1e-9)
    assert np.all(np.abs(plant.joint_angle) < params.joint_limit)  # never touched a stop


@pytest.mark.parametrize(("seed", "stiffness_gain"), [(None, 1.0), (1, 1.0), (7, 1.0), (3, 100.0)])
def test_passive_plant_loses_energy(seed: int | None, stiffness_gain: float) -> None:
    params = load_plant(None, seed=seed, n_axes=24)
    params = params.with_values(None, cable_stiffness=12500.0 * stiffness_gain)
    plant = Plant(params)
    rng = np.random.default_rng(5)
    plant.set_state(
        joint_angle=rng.uniform(-0.3, 0.3, 24),
        joint_velocity=rng.uniform(-20, 20, 24),
        drum_angle_at_joint=rng.uniform(-0.3, 0.3, 24),  # slack cables, stops, dead zones
        motor_velocity=rng.uniform(-300, 300, 24),
    )
    e0 = plant.energy()
    energies = []
    for _ in range(2000):
        plant.step(0.0, DT)  # no input
        energies.append(plant.energy())
    e = np.array(energies)
    assert np.all(np.isfinite(e))
    window_max = e.reshape(100, 20, 24).max(axis=1)  # 20 ms windows > cable period
    assert np.all(window_max[1:] <= window_max[:-1] * (1 + 1e-6) + 1e-15)
    assert np.all(e.max(axis=0) <= e0 * 1.01)
    assert np.all(e[-1] < 0.01 * e0)


# ---------------------------------------------------------------- sensors


def test_as5040_counts_quantised_offset_and_signed() -> None:
    params = nominal(4).with_values(None, enc_noise=0.0)
    params = params.with_values([0], enc_offset=3.0, enc_direction=1.0)
    params = params.with_values([1], enc_offset=1020.0, enc_direction=-1.0)
    params = params.with_values([2], enc_offset=511.7, enc_direction=-1.0)
    params = params.with_values([3], enc_offset=0.0, enc_direction=1.0)
    plant = Plant(params)
    for q in np.radians([-20.0, -3.3, 0.0, 0.2, 7.0, 24.0]):
        plant.set_state(joint_angle=np.full(4, q))
        d = decode(plant.as5040_words())
        expected = np.mod(np.floor(params.enc_offset + params.enc_direction * q * CPR), 1024)
        np.testing.assert_array_equal(d["counts"], expected)
        assert np.all(valid(d))
        assert np.all(d["lin"] == 0) and np.all(d["inc"] == 0) and np.all(d["dec"] == 0)
    # quantised to 1024 counts/turn: 0.5 count moves nothing, 1.0 count moves one count
    plant.set_state(joint_angle=np.full(4, (0.25 - 3.0) / CPR))
    c0 = decode(plant.as5040_words())["counts"][0]
    plant.set_state(joint_angle=np.full(4, (0.74 - 3.0) / CPR))
    assert decode(plant.as5040_words())["counts"][0] == c0 == 0
    plant.set_state(joint_angle=np.full(4, (1.25 - 3.0) / CPR))
    assert decode(plant.as5040_words())["counts"][0] == 1


def test_as5040_transition_noise_is_012_deg_rms() -> None:
    params = nominal(24)
    plant = Plant(params, seed=4)
    rng = np.random.default_rng(1)
    plant.set_state(joint_angle=rng.uniform(-0.4, 0.4, 24))
    truth = params.enc_offset + params.enc_direction * plant.joint_angle * CPR
    err = []
    for _ in range(800):
        c = decode(plant.as5040_words())["counts"]
        err.append(np.mod(c + 0.5 - truth + 512, 1024) - 512)
    e = np.array(err).ravel()
    # transition noise plus the quantisation (1/12 count^2)
    expected = math.sqrt((0.12 / 360 * 1024) ** 2 + 1 / 12)
    assert abs(e.std() - expected) < 0.05 * expected
    assert abs(e.mean()) < 0.03


def test_word_matches_protocol_codec_when_present() -> None:
    as5040 = pytest.importorskip("protocol.as5040")
    plant = Plant(load_plant(None, seed=3, n_axes=24), seed=1)
    plant.set_field_strength([1], 80.0)
    plant.magnet_loss([2])
    counts = plant.as5040_counts()
    st = plant.as5040_status()
    words = plant._words(counts)
    for a in range(24):
        ref = as5040.encode(
            int(counts[a]),
            ocf=bool(st["ocf"][a]),
            cof=bool(st["cof"][a]),
            lin=bool(st["lin"][a]),
            mag_inc=bool(st["mag_inc"][a]),
            mag_dec=bool(st["mag_dec"][a]),
        )
        assert int(words[a]) == ref


def test_motor_encoder_and_measured_current() -> None:
    params = nominal(2)
    plant = Plant(params, seed=3)
    for _ in range(300):
        plant.step([0.3, -0.2], DT)
    s = plant.sample()
    turns = plant.motor_angle / (2 * math.pi)
    np.testing.assert_array_equal(s.motor_counts, np.floor(turns * params.motor_cpr))
    assert s.motor_counts[0] > 0 > s.motor_counts[1]
    cur = np.array([plant.sample().current_A for _ in range(2000)])
    lsb = params.current_lsb[0]
    np.testing.assert_allclose(cur / lsb, np.round(cur / lsb), atol=1e-9)  # ADC quantised
    np.testing.assert_allclose(cur.mean(0), plant.current, atol=5e-4)
    np.testing.assert_allclose(cur.std(0), params.current_noise, rtol=0.1)
    plant.zero_motor_counter([0])
    assert plant.motor_counts()[0] == 0


def test_current_limit_and_back_emf() -> None:
    params = nominal(1).with_values(None, joint_limit=3.0, backlash=0.0)
    plant = Plant(params)
    plant.step(5.0, DT)
    assert plant.current[0] <= params.current_limit[0] + 1e-12
    # spinning fast, the 12 V supply cannot push the full current against the back-EMF
    for _ in range(20):
        plant.set_state(motor_velocity=[1000.0], current=[plant.current[0]])
        plant.step(1.0, 1e-4)
    headroom = (params.supply_v - params.kt * 1000.0) / params.resistance
    assert plant.current[0] == pytest.approx(headroom[0], abs=0.01)
    assert headroom[0] < 0.5


# ---------------------------------------------------------------- faults


def test_magnet_loss_sets_status_and_garbles_angles() -> None:
    params = nominal(4)
    plant = Plant(params, seed=9)
    seen: list[FaultEvent] = []
    truth = Truth(plant)
    truth.on_fault(seen.append)
    plant.magnet_loss([1, 3])
    words = np.array([plant.as5040_words() for _ in range(200)])
    d = decode(words.ravel())
    ok = valid(d).reshape(200, 4)
    assert ok[:, [0, 2]].all() and not ok[:, [1, 3]].any()
    lost = words[:, 1].astype(np.int64)
    assert np.all((lost >> 4) & 1) and np.all((lost >> 3) & 1)  # COF, LIN
    assert np.all((lost >> 2) & 1) and np.all((lost >> 1) & 1)  # MagINC + MagDEC
    assert len(np.unique(lost >> 6)) > 100  # garbage angles
    assert len(np.unique(words[:, 0] >> 6)) <= 3  # the healthy axis reads its angle
    plant.clear_faults()
    assert valid(decode(plant.as5040_words())).all()
    assert [e.kind for e in seen] == ["magnet_loss", "clear"]
    assert truth.fault_log()[0].axes == (1, 3)


def test_weak_and_strong_field_status_bits() -> None:
    plant = Plant(nominal(3))
    plant.set_field_strength([0], 35.0)  # weak, still usable
    plant.set_field_strength([1], 90.0)  # strong, still usable
    plant.set_field_strength([2], 150.0)  # out of range
    d = decode(plant.as5040_words())
    assert list(d["dec"]) == [1, 0, 1] and list(d["inc"]) == [0, 1, 1]
    assert list(valid(d)) == [True, True, False]


def test_parity_errors() -> None:
    plant = Plant(nominal(4), seed=2)
    plant.parity_errors([2], probability=1.0)
    plant.parity_errors([3], probability=0.5)
    words = np.array([plant.as5040_words() for _ in range(400)])
    ok = decode(words.ravel())["parity_ok"].reshape(400, 4)
    assert ok[:, :2].all() and not ok[:, 2].any()
    assert 0.4 < 1.0 - ok[:, 3].mean() < 0.6
    plant.parity_errors([2, 3], probability=0.0)
    assert decode(plant.as5040_words())["parity_ok"].all()


def test_stuck_motor() -> None:
    params = nominal(2)
    plant = Plant(params, seed=2)
    plant.stuck_motor([0])
    c0 = plant.motor_counts().copy()
    for _ in range(500):
        plant.step(0.5, DT)
    c1 = plant.motor_counts()
    assert c1[0] == c0[0] and c1[1] > c0[1] + 100
    assert plant.joint_angle[0] == 0.0 and plant.joint_angle[1] > 0.1
    cur = np.mean([plant.measured_current()[0] for _ in range(50)])
    assert abs(cur - 0.5) < 0.01  # the current still flows into the seized motor
    plant.stuck_motor([0], stuck=False)
    for _ in range(300):
        plant.step(0.5, DT)
    assert plant.motor_counts()[0] > c0[0] + 100


def test_cable_slip_is_an_offset_jump() -> None:
    params = nominal(2)
    plant = Plant(params, seed=2)
    servo = DrumServo(plant)
    ref = np.radians([5.0, 5.0])

    def settle() -> np.ndarray:
        for _ in range(1500):
            plant.step(servo(plant.motor_counts(), ref), DT)
        out: np.ndarray = plant.drum_angle_at_joint - plant.joint_angle
        return out

    before = settle()
    plant.cable_slip([0], math.radians(8.0))
    after = settle()
    band = params.backlash + 4 * plant.breakaway_tension() / (
        2 * params.cable_stiffness * params.joint_radius
    )
    assert abs((after[0] - before[0]) - math.radians(8.0)) < band[0]
    assert abs(after[1] - before[1]) < 1e-9
    assert plant.fault_log[-1].kind == "cable_slip"
    assert plant.fault_log[-1].detail == {"delta_rad": math.radians(8.0)}


# ---------------------------------------------------------------- determinism


def _run(seed: int) -> np.ndarray:
    plant = Plant(load_plant(None, seed=seed, n_axes=24), seed=seed)
    out = []
    for k in range(500):
        s = plant.sample()
        out.append(np.concatenate([s.as5040_word, s.motor_counts, s.current_A]))
        plant.step(0.3 * math.sin(k * 0.01) * np.ones(24), DT)
    return np.array(out)


def test_same_seed_same_run() -> None:
    a, b, c = _run(5), _run(5), _run(6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    p1, p2 = load_plant(None, seed=5), load_plant(None, seed=5)
    assert all(np.array_equal(getattr(p1, f), getattr(p2, f)) for f in p1.__dataclass_fields__)


# ---------------------------------------------------------------- plant file, truth


def test_seeded_spread_covers_the_required_ranges() -> None:
    p = load_plant(None, seed=123, n_axes=400)
    bl = np.degrees(p.backlash)
    assert 0.5 <= bl.min() < 0.7 and 3.8 < bl.max() <= 4.0
    assert 0.10 <= p.friction_frac.min() < 0.12 and 0.38 < p.friction_frac.max() <= 0.40
    assert p.enc_offset.min() < 20 and p.enc_offset.max() > 1000 and p.enc_offset.max() < 1024
    assert set(p.enc_direction) == {-1.0, 1.0}
    nom = load_plant(None, seed=None, n_axes=3)
    assert np.all(nom.enc_direction == 1.0) and np.all(np.degrees(nom.backlash) == 2.0)


def test_plant_file_layers_and_fixes_an_axis(tmp_path: Path) -> None:
    f = tmp_path / "plant.toml"
    f.write_text(
        "version = 1\n[defaults]\npretension_N = 4.0\n[spread]\nbacklash_deg = false\n"
        "[axis.5]\nbacklash_deg = 2.5\nenc_direction = -1\nenc_zero_offset_counts = 17\n"
    )
    p = load_plant(f, seed=3, n_axes=8)
    assert np.allclose(
        np.degrees(p.backlash), 2.0 * (np.arange(8) != 5) + 2.5 * (np.arange(8) == 5)
    )
    assert p.enc_direction[5] == -1 and p.enc_offset[5] == 17
    q = load_plant(None, seed=3, n_axes=8)
    assert np.array_equal(np.delete(p.enc_offset, 5), np.delete(q.enc_offset, 5))  # same draws
    assert p.pretension.mean() > q.pretension.mean()


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("version = 2\n", "version"),
        ("version = 1\n[defaults]\nbacklash_dg = 1.0\n", "backlash_dg"),
        ("version = 1\n[defaults]\nbacklash_deg = -1.0\n", "defaults.backlash_deg"),
        ('version = 1\n[defaults]\nfriction_frac = "lots"\n', "defaults.friction_frac"),
        ("version = 1\n[axis.30]\nbacklash_deg = 1.0\n", "axis.30"),
        ("version = 1\n[axis.x]\nbacklash_deg = 1.0\n", "axis.x"),
        ("version = 1\n[axis.2]\nenc_direction = 0\n", "axis.2.enc_direction"),
        ("version = 1\n[axis.2]\nenc_zero_offset_counts = 1024\n", "enc_zero_offset_counts"),
        ("version = 1\n[spread]\nbacklash_deg = [3.0, 1.0]\n", "spread.backlash_deg"),
        ("version = 1\n[spread]\nfriction_frac = {rel = 2}\n", "spread.friction_frac"),
        ("version = 1\n[extra]\n", "extra"),
        ("version = 1\n[defaults\n", "not valid TOML"),
    ],
)
def test_bad_plant_file_is_refused_in_one_line(tmp_path: Path, text: str, needle: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(FileFormatError) as info:
        load_plant(f, seed=0, n_axes=24)
    msg = str(info.value)
    assert "\n" not in msg and str(f) in msg and needle in msg


def test_missing_plant_file(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot read"):
        load_plant(tmp_path / "nope.toml")


def test_truth_json_roundtrip(tmp_path: Path) -> None:
    params = load_plant(None, seed=8, n_axes=24)
    out = tmp_path / "truth.json"
    write_truth_json(out, params)
    doc = json.loads(out.read_text())
    assert doc["version"] == 1 and doc["n_axes"] == 24 and len(doc["axes"]) == 24
    ax = doc["axes"][7]
    assert ax["zero_offset_counts"] == pytest.approx(params.enc_offset[7])
    assert ax["direction"] == params.enc_direction[7]
    assert ax["backlash_deg"] == pytest.approx(math.degrees(params.backlash[7]))
    assert ax["friction_frac"] == pytest.approx(params.friction_frac[7])
    assert ax["params"]["cable_stiffness_N_per_m"] == pytest.approx(params.cable_stiffness[7])
    plant = Plant(params)
    truth = Truth(plant)
    assert truth.to_json() == doc
    np.testing.assert_array_equal(truth.offsets_counts(), params.enc_offset)
    np.testing.assert_array_equal(truth.directions(), params.enc_direction.astype(int))
    np.testing.assert_array_equal(truth.joint_angles(), plant.joint_angle)


# ---------------------------------------------------------------- compiled kernel


@pytest.mark.parametrize("variant", ["spread", "stiff_weak_supply"])
def test_compiled_kernel_steps_bit_for_bit_like_numpy(variant: str) -> None:
    """The compiled substep loop and SYNC read-outs (hil_mock.plant_native) and the numpy
    ones give the same bits through rest, stick-slip, hard stops, the supply clamp,
    substeps, a seized motor, a slip, an external torque, a set state and a magnet loss
    (read out by numpy meanwhile: the random streams stay in step)."""
    from hil_mock import plant_native

    if plant_native.load() is None:
        pytest.skip("no compiled plant kernel here (no gcc, or FO_NO_JIT=1)")
    params = load_plant(None, seed=3, n_axes=24)
    if variant == "stiff_weak_supply":  # several substeps per ms; back-EMF clamps the drive
        params = dataclasses.replace(params, cable_stiffness=params.cable_stiffness * 6.0,
                                     supply_v=params.supply_v * 0.15)
    native, plain = Plant(params, seed=1), Plant(params, seed=1, native=False)
    assert native._kernel is not None and plain._kernel is None and plain._sampler is None
    rng = np.random.default_rng(4)
    for k in range(3000):
        if k == 400:
            for p in (native, plain):
                p.stuck_motor([2, 9])
        if k == 600:
            for p in (native, plain):
                p.magnet_loss([11])
        if k == 900:
            for p in (native, plain):
                p.cable_slip([5], 0.05)
                p.set_external_torque(rng.uniform(-0.02, 0.02, 24) if p is native else
                                      native._fext * native._rj)
        if k == 1500:
            for p in (native, plain):
                p.clear_faults()
                p.set_state(joint_velocity=np.linspace(-3.0, 3.0, 24))
        amps = (0.0 if k < 100 else 0.05 * math.sin(k * 0.003) if k < 1000
                else 1.5 * math.copysign(1.0, math.sin(k * 0.01)) + rng.normal(0, 0.1, 24))
        for p in (native, plain):
            p.step(np.broadcast_to(amps, 24).copy(), DT)
        assert native._state.tobytes() == plain._state.tobytes(), f"step {k}"
        if k % 3 == 0:
            a, b = native.sample(), plain.sample()
            for field in ("as5040_word", "motor_counts", "current_A"):
                assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), (k, field)
    assert np.any(np.abs(native.joint_angle) >= params.joint_limit * 0.999)  # stops were hit


@pytest.mark.parametrize("native", [True, False])
def test_weak_supply_limits_the_current_at_standstill(native: bool) -> None:
    """A supply that cannot drive the current limit into the winding (V/R below it) caps
    the current at V/R even with the shaft at rest (seized, no back-EMF)."""
    params = nominal()
    params = dataclasses.replace(params, supply_v=0.5 * params.resistance * params.current_limit)
    plant = Plant(params, native=native)
    plant.stuck_motor()
    for _ in range(200):
        plant.step(params.current_limit, DT)
    assert np.allclose(plant.current, params.supply_v / params.resistance, rtol=1e-6)


def test_the_extension_and_the_ctypes_library_give_the_same_module(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The plant's C built as an extension (the usual way) and as a library called through
    ctypes (its fallback) are the same functions: a module on each, a host changing its
    setpoints, every frame to the host and the final state alike; the extension refuses
    arguments of the wrong count or type in one line."""
    from hil_mock import plant_native
    from hil_mock.module import ModuleConfig, MotorModule
    from hil_mock.server import Lockstep, ScriptedHost

    real = plant_native.load
    ext, lib = real(), real(extension=False)
    if ext is None or lib is None or ext.arguments is not plant_native.extension_arguments:
        pytest.skip("no compiled plant extension and library here")

    def run() -> tuple[list[tuple[float, bytes]], bytes]:
        module = MotorModule(ModuleConfig(seed=2))
        host = ScriptedHost(module, 0.1)
        host.start()
        step = Lockstep(module)
        frames = [(t, r.data) for t, r in step.step(0.2)]
        host.set_setpoints([0.06 * (a % 7 - 3) for a in range(24)])
        frames += [(t, r.data) for t, r in step.step(0.2)]
        return frames, module.plant._state.tobytes()

    with_ext = run()
    monkeypatch.setattr(plant_native, "load", lambda extension=True: lib)
    assert MotorModule(ModuleConfig()).plant._arguments is plant_native.ctypes_arguments
    assert run() == with_ext and len(with_ext[0]) > 2000
    with pytest.raises(TypeError, match="7 arguments given, 8 taken"):
        ext.step(1, 1, 1e-3, 0, 0, 0, 0)
    with pytest.raises(TypeError, match="argument 2: float expected"):
        ext.step(1, 1, 1, 0, 0, 0, 0, 0)


@pytest.mark.parametrize("path", ["extension", "library", "numpy"])
def test_every_plant_path_takes_a_time_step_of_a_float_subclass(
        path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A time step given as a numpy float (a float subclass, as ``ctypes`` and numpy take
    it) steps the plant as the same Python float does, on each of the plant's paths: the
    extension's arguments are made Python floats and ints, not refused at the call."""
    from hil_mock import plant_native

    compiled = {"extension": plant_native.load(), "library": plant_native.load(extension=False),
                "numpy": None}[path]
    wanted = {"extension": plant_native.extension_arguments,
              "library": plant_native.ctypes_arguments, "numpy": None}[path]
    if path != "numpy" and (compiled is None or compiled.arguments is not wanted):
        pytest.skip(f"no compiled plant {path} here")
    monkeypatch.setattr(plant_native, "load", lambda extension=True: compiled)
    states = []
    for dt in (DT, np.float64(DT)):
        plant = Plant(nominal(), seed=1, native=compiled is not None)
        for k in range(50):
            plant.step(0.3 * math.sin(0.2 * k), dt)
        states.append(plant._state.tobytes())
    assert states[0] == states[1]


@pytest.mark.parametrize("field_mT", [60.0, 20.0, 150.0])
def test_compiled_read_out_summaries_agree_with_the_words(field_mT: float) -> None:
    """The compiled read-out's ``words_valid`` and ``peak_current_A`` (what the module's quiet
    SYNC relies on) say what the words and currents say: in range, and with one axis's
    field weak or strong enough that its words are invalid without COF."""
    from hil_mock import plant_native
    from protocol.as5040 import valid_of

    if plant_native.load() is None:
        pytest.skip("no compiled plant kernel here (no gcc, or FO_NO_JIT=1)")
    plant = Plant(load_plant(None, seed=2, n_axes=24), seed=2)
    plant.set_field_strength([7], field_mT)
    amps = np.linspace(-0.9, 0.4, 24)
    for _ in range(50):
        plant.step(amps, DT)
        s = plant.sample()
        assert s.words_valid is not None and s.peak_current_A is not None
        assert s.words_valid == bool(valid_of(s.as5040_word).all())
        assert s.peak_current_A == float(np.abs(s.current_A).max())
    assert s.words_valid is (field_mT == 60.0)
    assert Plant(load_plant(None, seed=2, n_axes=24), native=False).sample().words_valid is None


def test_read_out_and_packing_in_one_call_match_them_apart() -> None:
    """``Plant.sample_packed`` (the compiled read-out and feedback packing in one call, the
    module's SYNC) gives the readings of numpy's ``sample`` and the bytes of numpy's
    ``FeedbackBlock.pack``, SYNC counter after counter; under a magnet or parity fault it
    declines (None) without drawing noise, so the random streams stay in step."""
    from hil_mock import plant_native
    from hil_mock.firmware import FeedbackBlock

    if plant_native.load() is None:
        pytest.skip("no compiled plant kernel here (no gcc, or FO_NO_JIT=1)")
    params = load_plant(None, seed=5, n_axes=24)
    fused, plain = Plant(params, seed=4), Plant(params, seed=4, native=False)
    block, plain_block = FeedbackBlock(6, 4), FeedbackBlock(6, 4, native=False)
    declined = 0
    for k in range(600):
        if k == 200:
            for p in (fused, plain):
                p.magnet_loss([3])
        if k == 260:
            for p in (fused, plain):
                p.clear_faults()
                p.parity_errors([20], 0.5)
        if k == 320:
            for p in (fused, plain):
                p.clear_faults()
        amps = 2.5 * math.sin(k * 0.02) + np.linspace(-0.3, 0.3, 24)
        for p in (fused, plain):
            p.step(amps, DT)
        counter = k & 0xFF
        tail = block.readout_arguments(counter)
        assert tail is not None
        a = fused.sample_packed(tail)
        if a is None:
            declined += 1
            a = fused.sample()
            packed = block.pack(counter, a.as5040_word, a.motor_counts, a.current_A)
        else:
            packed = block.packed()
        b = plain.sample()
        for field in ("as5040_word", "motor_counts", "current_A"):
            assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), (k, field)
        assert packed == plain_block.pack(counter, b.as5040_word, b.motor_counts,
                                          b.current_A), k
    assert declined == 120  # the magnet loss and the parity errors, and nothing else
    assert Plant(params, native=False).sample_packed(tail) is None
