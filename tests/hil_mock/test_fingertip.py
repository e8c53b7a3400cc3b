"""The virtual fingertip: penalty contact, force profiles, how a press moves the emulated
joints, the `finger` command, scenario files, reproducibility, and all of it through the
control socket of a separate `fo emulate` process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil_mock.control import Control, ControlClient, ControlError
from hil_mock.fingertip import RADIUS, STIFFNESS, Fingertip, Press
from hil_mock.mechanism import GRID, NODE_HEIGHT, NODE_WIDTH, ROD_MID
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.scenario import load_scenario, schedule
from tests.hil_mock._emulate import emulate

ROOT = Path(__file__).resolve().parents[2]
SPACING = ROD_MID + 6e-3
TOP_Z = 0.5 * NODE_HEIGHT


def node_top(node: int) -> np.ndarray:
    """Flat-pose surface point of ``node`` (m)."""
    return np.array([*(GRID[node] * SPACING), TOP_Z])


def vec(x: float, y: float, z: float) -> np.ndarray:
    return np.array([x, y, z])


def held_module() -> tuple[MotorModule, Control]:
    """A module whose motors are seized: each joint is held by its cable loop alone."""
    module = MotorModule(ModuleConfig(seed=3))
    module.plant.stuck_motor()
    return module, Control(module)


# ------------------------------------------------------------ contact and profiles


def test_no_force_when_apart_and_force_grows_with_indentation() -> None:
    module, _ = held_module()
    finger = Fingertip(module.plant)
    above = node_top(1) + vec(0.0, 0.0, RADIUS)
    assert finger.touch(above + vec(0, 0, 1e-3)).node is None
    assert finger.touch(above + vec(0, 0, 1e-3)).force.tolist() == [0.0, 0.0, 0.0]
    between = (node_top(1) + node_top(2)) / 2 + vec(0.0, 0.0, 0.5e-3)  # over the gap
    assert finger.touch(between).node is None
    forces = []
    for depth in (0.1e-3, 0.2e-3, 0.4e-3):
        contact = finger.touch(above - vec(0.0, 0.0, depth))
        assert contact.node == 1 and contact.indentation == pytest.approx(depth)
        assert contact.force == pytest.approx([0.0, 0.0, -STIFFNESS * depth], abs=1e-9)
        forces.append(-contact.force[2])
    assert forces[0] < forces[1] < forces[2]
    # over the edge of the top face the force leans outwards, away from the face
    edge = node_top(1) + vec(0.5 * NODE_WIDTH + 0.6 * RADIUS, 0.0, 0.6 * RADIUS)
    contact = finger.touch(edge)
    assert contact.node == 1 and contact.force[0] < 0.0 and contact.force[2] < 0.0


def test_force_profiles() -> None:
    ramp = Press(node=3, force=2.0, hz=0.0, ramp=0.5, t0=1.0)
    assert [ramp.magnitude(t) for t in (0.5, 1.25, 1.5, 9.0)] == pytest.approx(
        [0.0, 1.0, 2.0, 2.0])
    sine = Press(node=3, force=2.0, hz=2.0, ramp=0.0, t0=1.0)
    assert [sine.magnitude(t) for t in (1.0, 1.125, 1.25, 1.5)] == pytest.approx(
        [0.0, 1.0, 2.0, 0.0], abs=1e-12)


# ------------------------------------------------------------ the plant responds


@pytest.mark.parametrize(("node", "axes"), [(1, (0, 1)), (2, (0, 1, 8, 9, 2, 3, 12, 13)),
                                            (7, (6, 7))])
def test_a_pressed_node_deflects_its_joints_downwards(node: int, axes: tuple[int, ...]
                                                      ) -> None:
    """Positive alpha/beta bend a link down (docs/kinematics.md): a press on an edge node
    bends its own link down and no other joint moves (at the flat pose no loop shares an
    edge node's normal load); a press on a corner bends the links of its two paths down,
    and the loops share it with the other links too."""
    module, control = held_module()
    assert control.handle(f"finger press node={node} force=3 ramp=0.1")["ok"]
    module.advance(0.6)
    angle = module.plant.joint_angle
    others = [a for a in range(24) if a not in axes]
    assert all(angle[a] > np.radians(0.5) for a in axes[::2])  # the alphas: bent down
    if len(axes) == 2:
        assert np.abs(angle[others]).max() == 0.0
    finger = control.handle("truth")["finger"]
    assert finger["mode"] == "press" and finger["node"] == node
    assert finger["force_norm_N"] == pytest.approx(3.0)
    assert finger["force_N"][2] < -2.9  # pressing in, along the (still nearly z) normal
    assert finger["pos_mm"][2] < (TOP_Z + RADIUS) * 1e3  # the node went down with it
    assert control.handle("finger off")["ok"]
    assert control.handle("truth")["finger"]["force_norm_N"] == 0.0


def test_move_mode_force_follows_the_penalty_contact() -> None:
    module, control = held_module()
    x, y, z = (node_top(4) + vec(0.0, 0.0, RADIUS + 5e-3)) * 1e3
    assert control.handle(f"finger move x={x} y={y} z={z} speed=1000")["ok"]
    module.advance(0.1)
    assert control.handle("truth")["finger"]["node"] is None
    assert control.handle(f"finger move x={x} y={y} z={z - 7} speed=20")["ok"]  # 2 mm in
    module.advance(0.8)
    finger = control.handle("truth")["finger"]
    assert finger["mode"] == "move" and finger["node"] == 4
    assert finger["pos_mm"] == pytest.approx([x, y, z - 7])
    assert finger["force_norm_N"] > 0.5  # the joints yield, the contact still pushes
    # at rest the damper is idle: force = stiffness x indentation
    assert finger["force_norm_N"] == pytest.approx(
        STIFFNESS * finger["indentation_mm"] * 1e-3, rel=0.02)
    assert module.plant.joint_angle[[14, 16]].min() > 0.0  # links 3 -> 4, 5 -> 4 bent down


async def test_the_host_loop_holds_a_light_press_and_pulls_against_it() -> None:
    """The host's own control loop (emu://, lockstep) holding the flat pose: a 0.5 N
    press on node 1 deflects link 0 by a fraction of a degree, and the motor of its
    alpha axis pulls back up (negative current) while the rest stay as they were."""
    from fo_firmware_host.control.controller import AxisController
    from fo_firmware_host.control.loop import ControlLoop
    from fo_firmware_host.emulated import base_calibration
    from fo_firmware_host.session import ModuleSession

    session = await ModuleSession.open("emu://?seed=1", boards=range(1, 7))
    try:
        module = session.link.module  # type: ignore[attr-defined]
        loop = ControlLoop(session, AxisController(base_calibration(module.params)))
        await loop.start()
        control = Control(module)
        flat = np.zeros(24)

        async def mean_current(ticks: int) -> np.ndarray:
            total = np.zeros(24)
            for _ in range(ticks):
                await loop.tick(flat)
                total += module.plant.current
            return total / ticks

        before = await mean_current(300)
        assert control.handle("finger press node=1 force=0.5 ramp=0.2")["ok"]
        for _ in range(900):
            await loop.tick(flat)
        after = await mean_current(300)
        assert loop.fault is None
        assert 0.0 < module.plant.joint_angle[0] < np.radians(0.5)
        assert after[0] < before[0] - 0.05  # pulling the link back up (~0.14 A needed)
        assert control.handle("truth")["finger"]["force_norm_N"] == pytest.approx(0.5)
    finally:
        await session.close()


# ------------------------------------------------------------ commands and scenarios


@pytest.mark.parametrize(("line", "error"), [
    ("finger", "expected off | press"),
    ("finger press node=0 force=1", "node=0: the free nodes are 1..8"),
    ("finger press node=9 force=1", "free nodes are 1..8"),
    ("finger press node=1.5 force=1", "node=1.5: the free nodes"),
    ("finger press node=2", "missing force="),
    ("finger press node=2 force=30", "force=30 outside 0..20 N"),
    ("finger press node=2 force=1 hz=-1", "hz=-1 is negative"),
    ("finger press node=2 force=inf", "force=inf is not finite"),
    ("finger move x=1 y=2", "missing z="),
    ("finger move x=1 y=2 z=3 speed=0", "finger move: speed=0 must be > 0"),
    ("finger move x=1 y=2 z=a", "z='a' is not a number"),
    ("finger off now=1", "unknown item 'now=1'"),
])
def test_bad_finger_commands_are_one_line(line: str, error: str) -> None:
    _, control = held_module()
    answer = control.handle(line)
    assert answer["ok"] is False and error in answer["error"] and "\n" not in answer["error"]
    assert control.used_finger is None or control.used_finger.mode is None  # nothing done


def test_a_module_other_than_the_mesh_refuses_the_finger() -> None:
    control = Control(MotorModule(ModuleConfig(boards=3)))
    answer = control.handle("finger press node=1 force=1")
    assert answer == {"ok": False, "error": "the fingertip needs the 9-node mesh's 24 axes, "
                                            "the plant has 12"}


SCENARIO = """
[[step]]
t = 0.1
command = "finger press node=5 force=1.5 ramp=0.1"

[[step]]
t = 0.4
command = "finger move x=0 y=0 z=60 speed=100"

[[step]]
t = 0.45
command = "magnet_loss=3"
"""


def test_scenario_runs_its_steps_at_their_times(tmp_path: Path) -> None:
    path = tmp_path / "press.toml"
    path.write_text(SCENARIO)
    module, control = held_module()
    scenario = load_scenario(path, set(control.commands))
    assert [s.t for s in scenario.steps] == [0.1, 0.4, 0.45]
    schedule(scenario, control)
    module.advance(0.09)
    assert control.handle("truth")["finger"]["mode"] == "off"
    module.advance(0.3)
    finger = control.handle("truth")["finger"]
    assert finger["mode"] == "press" and finger["node"] == 5
    assert finger["force_norm_N"] == pytest.approx(1.5)
    module.advance(0.5)
    assert control.handle("truth")["finger"]["mode"] == "move"
    assert control.handle("truth")["faults"].get("magnet_loss") == 1
    assert scenario.failures == []


@pytest.mark.parametrize(("text", "error"), [
    ("[[step]]\nt = 1\n", "step 1: needs exactly t and command, has t"),
    ('[[step]]\nt = -1\ncommand = "clear"\n', "step 1: t = -1 is not a time >= 0 s"),
    ('[[step]]\nt = 1\ncommand = "clear"\n[[step]]\nt = 2\ncommand = "jump"\n',
     "step 2 (t=2): unknown command 'jump'"),
    ('[[step]]\nt = 1\ncommand = "finger press node=3"\n', "(t=1): finger press: missing"),
    ('[[step]]\nt = 1\ncommand = "drop=2"\n', "probability 2 outside 0..1"),
    ('[[steps]]\nt = 1\n', "unknown key 'steps'"),
    ("t = [", "not TOML"),
])
def test_bad_scenario_files_are_one_line_naming_file_and_step(tmp_path: Path, text: str,
                                                               error: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    _, control = held_module()
    with pytest.raises(ControlError) as caught:
        load_scenario(path, set(control.commands))
    message = str(caught.value)
    assert message.startswith(f"scenario {path}") and error in message and "\n" not in message


_TRACE = """
import hashlib, json, sys
from hil_mock.control import Control
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
module = MotorModule(ModuleConfig(seed=int(sys.argv[1])))
host = ScriptedHost(module, [0.01 * a for a in range(24)])
step = Lockstep(module)
step.run_until(0.03)
host.start()
control = Control(module)
control.record_finger = True
module.at(0.1, lambda m: control.handle("finger press node=2 force=2 hz=3"))
module.at(0.3, lambda m: control.handle("finger move x=30 y=30 z=16 speed=50"))
digest = hashlib.sha256()
for t, record in step.step(0.5):
    digest.update(repr((t, record.can_id, record.data)).encode())
digest.update(module.plant.joint_angle.tobytes())
digest.update(json.dumps(control.finger.track_json()).encode())
print(digest.hexdigest())
"""


def test_lockstep_with_the_finger_is_bit_for_bit_reproducible() -> None:
    def run(seed: int, hash_seed: str) -> str:
        env = {**os.environ, "PYTHONHASHSEED": hash_seed, "PYTHONPATH": str(ROOT)}
        done = subprocess.run([sys.executable, "-c", _TRACE, str(seed)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return done.stdout.strip()

    first, again, other = run(7, "1"), run(7, "2"), run(8, "1")
    assert len(first) == 64 and first == again and other != first


# ------------------------------------------------------------ another process


def _truth_until(client: ControlClient, ready, timeout: float = 60.0) -> dict:
    end = time.monotonic() + timeout
    while True:
        truth = client.request("truth")
        if ready(truth) or time.monotonic() > end:
            return truth
        time.sleep(0.05)


def test_finger_through_the_socket_of_fo_emulate(tmp_path: Path) -> None:
    sock, truth_file, scenario = tmp_path / "emu.sock", tmp_path / "truth.json", \
        tmp_path / "press.toml"
    scenario.write_text('[[step]]\nt = 0.1\ncommand = "finger press node=6 force=1"\n')
    with emulate("--control", str(sock), "--scenario", str(scenario), "--truth",
                 str(truth_file)), ControlClient(sock, timeout=30.0) as client:
        pressed = _truth_until(client, lambda t: t["finger"]["mode"] == "press")
        assert pressed["finger"]["node"] == 6  # the scenario's step ran
        answer = client.request("finger move x=0 y=0 z=60 speed=200")
        assert answer["ok"] and answer["finger"]["mode"] == "move"
        moved = _truth_until(client, lambda t: t["finger"]["pos_mm"][2] > 59.9)
        assert moved["finger"]["pos_mm"] == pytest.approx([0.0, 0.0, 60.0], abs=1e-6)
        bad = client.request("finger press node=3 force=-1")
        assert bad["ok"] is False and "outside 0..20 N" in bad["error"]
    doc = json.loads(truth_file.read_text())  # written again at exit, with the track
    track = doc["finger"]
    assert track["columns"][:2] == ["t", "mode"] and len(doc["axes"]) == 24
    modes = {row[1] for row in track["rows"]}
    assert {1, 2} <= modes
    assert any(row[1] == 1 and row[8] == 6 for row in track["rows"])


def test_fo_emulate_bad_scenario_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[[step]]\nt = 1\ncommand = "finger press node=12 force=1"\n')
    done = subprocess.run([sys.executable, "-m", "tools.cli", "emulate", "--serial",
                           "--scenario", str(path), "--duration", "1"], cwd=ROOT,
                          capture_output=True, text=True, timeout=90)
    assert done.returncode != 0 and done.stderr.count("\n") == 1
    assert f"scenario {path}: step 1 (t=1): finger press: node=12" in done.stderr


def test_fo_emulate_warns_of_a_scenario_step_that_failed(tmp_path: Path) -> None:
    path = tmp_path / "late.toml"
    path.write_text('[[step]]\nt = 0.1\ncommand = "reset=9"\n')  # only the module knows
    done = subprocess.run([sys.executable, "-m", "tools.cli", "emulate", "--serial",
                           "--scenario", str(path), "--duration", "0.5"], cwd=ROOT,
                          capture_output=True, text=True, timeout=90)
    assert done.returncode == 0
    assert done.stderr == ("fo emulate: warning: scenario step t=0.1 'reset=9': fault spec "
                           "item 'reset=9': no board 9 (module has 1..6)\n")


def test_a_command_turning_the_finger_on_fits_in_slices_and_the_tick_does_not_refit(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # the fit when the finger comes on (5-30 ms) ran inside one physics tick and held
    # a real-time emulator's SYNC back that long; the socket now runs it slice by slice
    import hil_mock.mechanism as mech

    module, control = held_module()
    tilt = np.random.default_rng(5).normal(0.0, 0.05, 24)  # off the flat pose's closure
    module.plant.set_state(joint_angle=tilt, drum_angle_at_joint=tilt)
    steps = []
    real_step = mech._closure_step
    monkeypatch.setattr(mech, "_closure_step", lambda *a: steps.append(1) or real_step(*a))
    slices = list(control.prepare("finger press node=1 force=0.5"))
    assert len(slices) >= 2 and len(steps) >= 2  # one closure step per slice, or so
    assert len(steps) <= len(slices) + 2
    assert list(control.prepare("finger off")) == []
    assert list(control.prepare("finger press node=99 force=1")) == []  # handle's to refuse
    assert control.handle("finger press node=1 force=0.5")["ok"]
    steps.clear()
    module.advance(module.t + 5e-3)
    assert steps == []  # the tick that turned it on did not fit again
    assert control.finger.contact.node == 1
    assert list(control.prepare("finger move x=0 y=0 z=60")) == []  # on already: no fit
