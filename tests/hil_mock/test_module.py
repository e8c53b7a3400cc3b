"""The module as a whole in lockstep: bus timing and load, SYNC on each link."""

from __future__ import annotations

import itertools

import pytest

from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
from protocol import codec
from protocol.schema import Feedback, FeedbackAngles, Heartbeat, Message, Sync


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


def test_classic_can_at_400hz_keeps_up() -> None:
    module, out = cycle(LinkKind.CLASSIC, sync_hz=400.0)
    syncs = [m for _, m in out if isinstance(m, Sync)]
    angles = [m for _, m in out if isinstance(m, FeedbackAngles)]
    assert len(angles) >= 6 * (len(syncs) - 1)
    assert 0.5 < module.bus_load()["can"] < 0.85  # the design table's ~70 % at 400 Hz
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
