"""The module as a whole in lockstep: bus timing and load, SYNC on each link."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from hil_mock import boards_native
from hil_mock.bus import LinkKind
from hil_mock.firmware import SteadyCommands
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
from protocol import codec
from protocol.codec import param_to_raw
from protocol.ids import Record
from protocol.schema import (
    BOARD_AXIS,
    CLASSIC_SYNC_HZ,
    PARAMETERS,
    PARAMETERS_BY_NAME,
    FaultBit,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    FeedbackMotor,
    Heartbeat,
    Message,
    Nmt,
    NmtCommand,
    ParamRead,
    ParamWrite,
    Sync,
)


def cycle(link: LinkKind, *, sync_hz: float = 1000.0, seconds: float = 0.3
          ) -> tuple[MotorModule, list[tuple[float, Message]]]:
    module = MotorModule(ModuleConfig(link=link, sync_hz=sync_hz))
    host = ScriptedHost(module, 0.1)
    step = Lockstep(module)
    step.run_until(0.03)
    host.start()
    out = [(t, codec.decode(r)) for t, r in step.step(seconds)]
    return module, out


def test_classic_can_at_1khz_with_6_boards_saturates() -> None:
    module, out = cycle(LinkKind.CLASSIC)
    load = module.bus_load()["can"]
    angles = [m for _, m in out if isinstance(m, FeedbackAngles)]
    syncs = [m for _, m in out if isinstance(m, Sync)]
    assert load > 0.9  # ~100 % busy since the boards started answering
    assert len(angles) < 0.5 * 6 * len(syncs)  # falls behind: most answers never make it
    assert module.bus.overflows() > 0 or module.bus.backlog() > 20
    assert not [m for _, m in out if isinstance(m, Heartbeat)]  # lowest priority starves


def test_classic_can_at_its_sync_rate_keeps_up() -> None:
    module, out = cycle(LinkKind.CLASSIC, sync_hz=CLASSIC_SYNC_HZ)
    syncs = [m for _, m in out if isinstance(m, Sync)]
    angles = [m for _, m in out if isinstance(m, FeedbackAngles)]
    motor = [m for _, m in out if isinstance(m, FeedbackMotor)]
    assert len(angles) >= 6 * (len(syncs) - 1) and len(motor) >= 6 * (len(syncs) - 1)
    # docs/link.md, "Bus budget": 87 % at worst-case stuffing once the boards answer
    assert 0.6 < module.bus_load()["can"] < 0.95
    assert module.bus.overflows() == 0


def test_serial_at_1khz_keeps_up_with_room() -> None:
    module, out = cycle(LinkKind.SERIAL)
    load = module.bus_load()
    syncs = [(t, m) for t, m in out if isinstance(m, Sync)]
    feedback = [(t, m) for t, m in out if isinstance(m, Feedback)]
    assert load["to_host"] < 0.3 and load["to_module"] < 0.3
    assert len(feedback) >= 6 * (len(syncs) - 1)
    assert module.bus.overflows() == 0
    # every answer of a cycle lands well inside the cycle (simulated time)
    sync_at = {m.counter: t for t, m in syncs}
    lags = [t - sync_at[m.sync] for t, m in feedback if m.sync in sync_at]
    assert max(lags) < 0.0005


def test_the_boards_heartbeats_fall_on_different_syncs() -> None:
    """Six boards booted and started together beat every 100 ms each, each on a SYNC of its
    own (offset by 7 ms a node), not all six on one SYNC: no SYNC carries two."""
    _, out = cycle(LinkKind.SERIAL, seconds=0.5)
    last_sync = 0
    beats: dict[int, list[int]] = {}
    for _, m in out:
        if isinstance(m, Sync):
            last_sync += 1
        elif isinstance(m, Heartbeat) and m.state is m.state.OPERATIONAL:
            beats.setdefault(m.node, []).append(last_sync)
    assert sorted(beats) == [1, 2, 3, 4, 5, 6]
    periodic = {node: syncs[1:] for node, syncs in beats.items()}  # after the start's beat
    on_sync = [k for syncs in periodic.values() for k in syncs]
    assert len(on_sync) == len(set(on_sync)) >= 18
    for syncs in periodic.values():
        assert [b - a for a, b in itertools.pairwise(syncs)] == [100] * (len(syncs) - 1)
    first = periodic[1][0]
    assert [(periodic[n][0] - first) % 100 for n in range(1, 7)] == [0, 7, 14, 21, 28, 35]


def test_sync_period_is_exact_in_simulated_time() -> None:
    _, out = cycle(LinkKind.SERIAL, seconds=0.1)
    times = [t for t, m in out if isinstance(m, Sync)]
    periods = [b - a for a, b in itertools.pairwise(times)]
    assert all(p == pytest.approx(0.001, abs=1e-9) for p in periods)


def test_host_sends_sync_when_sync_hz_is_zero() -> None:
    module = MotorModule(ModuleConfig(boards=2, sync_hz=0))
    step = Lockstep(module)
    step.run_until(0.03)
    assert not [m for _, m in step.messages(0.01) if isinstance(m, Sync | Feedback)]
    step.send(Sync(node=0, counter=9))
    fb = [m for _, m in step.messages(0.001) if isinstance(m, Feedback)]
    assert sorted((m.node, m.sync) for m in fb) == [(1, 9), (2, 9)]


def test_commands_move_the_plant() -> None:
    module = MotorModule(ModuleConfig(boards=1))
    host = ScriptedHost(module, 0.5)
    step = Lockstep(module)
    step.run_until(0.03)
    before = module.plant.motor_angle.copy()
    host.start()
    step.step(0.1)
    assert (module.plant.motor_angle - before > 0.1).all()
    host.answering = False  # the host goes quiet: watchdog, motors off
    step.step(0.1)
    assert all(b.fault_word for b in module.boards)
    assert module.boards[0].currents_out().tolist() == [0.0] * 4


_TRACE = """
import hashlib, sys
from hil_mock import boards_native
from hil_mock.bus import LinkKind
from hil_mock.firmware import SteadyCommands
from hil_mock.faults import FaultInjector
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
link = LinkKind(sys.argv[1])
module = MotorModule(ModuleConfig(seed=int(sys.argv[2]), link=link,
                                  sync_hz=1000.0 if link is LinkKind.SERIAL else 400.0))
host = ScriptedHost(module, [0.01 * a for a in range(24)])
step = Lockstep(module)
step.run_until(0.03)
host.start()
FaultInjector(module, "drop=0.02,corrupt=0.02,duplicate=0.01,delay=0.001:0.05,"
                      "parity=3:0.5@0.05,reset=2@0.1,magnet_loss=5@0.15,stuck=7@0.1")
digest = hashlib.sha256()
for t, record in step.step(0.4):
    digest.update(repr((t, record.can_id, record.data)).encode())
for state in (module.plant.joint_angle, module.plant.motor_angle, module.plant.current):
    digest.update(state.tobytes())
print(digest.hexdigest())
"""


@pytest.mark.parametrize("link", ["serial", "fd"])
def test_lockstep_is_bit_for_bit_reproducible_across_processes(link: str) -> None:
    """Two runs of 6 boards x 4 axes with faults, in two processes with different hash
    seeds: every frame, time stamp and the plant's final state agree exactly."""
    root = Path(__file__).resolve().parents[2]

    def run(seed: int, hash_seed: str) -> str:
        env = {**os.environ, "PYTHONHASHSEED": hash_seed, "PYTHONPATH": str(root)}
        done = subprocess.run([sys.executable, "-c", _TRACE, link, str(seed)], cwd=root,
                              env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        return done.stdout.strip()

    first, again, other = run(7, "1"), run(7, "2"), run(8, "1")
    assert len(first) == 64 and first == again
    assert other != first


#: the paths ``_fast_path_run`` takes: every fast path and the compiled boards' paths
#: (supervision, steady commands), the fast paths in Python, the general path alone
PATHS = ("compiled", "python", "general")


def _fast_path_run(link: LinkKind, path: str, monkeypatch: pytest.MonkeyPatch
                   ) -> tuple[list[tuple[float, int, bytes]], bytes, dict[str, int]]:
    """A run through steady stretches and changes: constant setpoints until the motors stall
    at their joint limits (quiet SYNCs), new setpoints (axis 5's motor seized before, so its
    swing latches MOTOR_STUCK a second later), a magnet lost for 30 ms (axis 9), an axis's
    current limit set to 0 (axis 14: its noise is over-current) and one set just above its
    setpoint (axis 21), a parameter read, a duplicate command, a silent host (watchdog
    fault), a clear and a restart. ``path``: one of ``PATHS``. Returns the frames, the final
    state and how often each fast path was taken."""
    module = MotorModule(ModuleConfig(seed=3, link=link))
    taken = {"quiet": 0, "batches": 0, "compiled": 0, "compiled_events": 0, "idle_ticks": 0}

    def counting(name: str, run: Callable[..., object]) -> Callable[..., object]:
        def counted(*args: object) -> object:
            result = run(*args)
            if name == "compiled":
                taken["compiled"] += result is not False
                taken["compiled_events"] += isinstance(result, list)
            else:
                taken[name] += bool(result)
            return result
        return counted

    if path != "general":
        steady = module._steady_commands if path == "compiled" else \
            SteadyCommands(module.boards, module._currents).take
        monkeypatch.setattr(module, "_quiet", counting("quiet", module._quiet))
        monkeypatch.setattr(module, "_steady_commands", counting("batches", steady))
    else:
        monkeypatch.setattr(module, "_quiet", lambda sample: False)
        monkeypatch.setattr(module, "_steady_commands", lambda frames: False)
        for board in module.boards:
            monkeypatch.setattr(board, "take_command", lambda data, now: False)
    if path == "compiled":
        assert module._supervise is not None and module._timers_due is not None
        monkeypatch.setattr(module, "_supervise", counting("compiled", module._supervise))
        timers = module._timers_due

        def timers_due(now: float) -> bool:
            due = timers(now)
            taken["idle_ticks"] += not due
            return due

        monkeypatch.setattr(module, "_timers_due", timers_due)
    else:
        monkeypatch.setattr(module, "_supervise", None)
        monkeypatch.setattr(module, "_timers_due", None)
        monkeypatch.setattr(module, "_quiet_limit", module._boards_quiet_limit)
    module.at(0.6, lambda m: m.plant.stuck_motor(5))
    module.at(1.0, lambda m: m.plant.magnet_loss(9))
    module.at(1.03, lambda m: m.plant.magnet_loss(9, lost=False))
    limit = PARAMETERS_BY_NAME["current_limit_a"]
    host = ScriptedHost(module, 0.3)
    step = Lockstep(module)
    frames = list(step.run_until(0.03))
    host.start()
    frames += step.step(0.8)
    host.set_setpoints([0.02 * a - 0.25 for a in range(24)])
    frames += step.step(0.4)
    step.send(ParamWrite(node=4, index=limit.index, axis=2, value=param_to_raw(limit, 0.0)),
              ParamWrite(node=6, index=limit.index, axis=1, value=param_to_raw(limit, 0.18)))
    frames += step.step(0.9)
    step.send(ParamRead(node=2, index=PARAMETERS[0].index, axis=BOARD_AXIS))
    step.send(host._cache[host._seq][0])  # board 1 gets its next command twice
    frames += step.step(0.2)
    host.answering = False
    frames += step.step(0.1)
    step.send(Nmt(node=0, command=NmtCommand.CLEAR_FAULT, target=0))
    host.answering = True
    host.start()
    frames += step.step(0.5)
    state = b"".join(a.tobytes() for a in (module.plant.joint_angle, module.plant.motor_angle,
                                           module.plant.current))
    state += repr([(b.state, b.fault_word, b.setpoints, b.modes, b._last_motor, b._swing_lo,
                    b._swing_hi, b._stuck_since, b._over_current, b._invalid_run,
                    b._invalid_any, b._supervising, b._cmd_seq, b._last_command_at,
                    b.drive.tolist())
                   for b in module.boards]).encode()
    return [(t, r.can_id, r.data) for t, r in frames], state, taken


@pytest.mark.parametrize("link", [LinkKind.SERIAL, LinkKind.FD])
def test_fast_paths_give_what_the_general_path_gives(link: LinkKind,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The quiet SYNC (all boards at once), the boards' command fast paths and the compiled
    supervision and steady commands of all boards change nothing: every frame, time and the
    final state are those of the general path, through stuck motors, a lost magnet,
    over-current, currents near a limit, the watchdog and restarts."""
    compiled = boards_native.load() is not None  # else (FO_NO_JIT=1, no gcc) Python only
    runs = {path: _fast_path_run(link, path, monkeypatch)
            for path in (PATHS if compiled else PATHS[1:])}
    frames, state, taken = runs["compiled" if compiled else "python"]
    assert runs["python"][2]["quiet"] > 300  # the quiet SYNC taken in most steady stretches
    if compiled:
        assert taken["quiet"] > 300
        assert taken["compiled"] > 1000  # the compiled supervision took every other SYNC ...
        assert taken["compiled_events"] > 3  # ... the faults' too
        assert taken["idle_ticks"] > 2000  # most physics ticks: no board's timer acts
    if link is LinkKind.SERIAL:  # a cycle's six commands taken at once (the lazy delivery)
        assert taken["batches"] > 1000
    decoded = [codec.decode(Record(i, d)) for _, i, d in frames if i >> 7 == FaultEvent.FUNCTION]
    faults = {(e.bit, e.axis) for e in decoded if isinstance(e, FaultEvent)}
    assert {(FaultBit.MOTOR_STUCK, 1), (FaultBit.ENCODER_INVALID, 1),
            (FaultBit.OVER_CURRENT, 2), (FaultBit.WATCHDOG, BOARD_AXIS)} <= faults, faults
    for path in runs:
        assert runs[path][0] == frames, path
        assert runs[path][1] == state, path
