"""Fault spec grammar and the observable effect of each fault kind (lockstep, simulated time)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from hil_mock.bus import Direction, LinkKind
from hil_mock.faults import FaultInjector, FaultSpecError, parse_spec
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
from protocol import as5040
from protocol.framing import Deframer, encode_frame
from protocol.ids import Record
from protocol.schema import (
    BOARD_AXIS,
    PARAMETERS_BY_NAME,
    BoardState,
    BootUp,
    FaultBit,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    Heartbeat,
    Message,
    ParamWrite,
)

START = 0.03  # boards have booted


def run(spec: str | None, *, until: float = 0.3, link: LinkKind = LinkKind.SERIAL,
        amps: float = 0.0, boards: int = 4, seed: int = 3
        ) -> tuple[MotorModule, FaultInjector | None, list[tuple[float, Message]]]:
    """A started module with ``spec`` injected at START, run to ``until``."""
    module = MotorModule(ModuleConfig(boards=boards, seed=seed, link=link))
    host = ScriptedHost(module, amps)
    step = Lockstep(module)
    out = step.messages(START)
    host.start()
    injector = FaultInjector(module, spec) if spec else None
    out += step.messages(until - START)
    return module, injector, out


def of(messages: list[tuple[float, Message]], kind: type[Message], node: int | None = None,
       after: float = 0.0, before: float = float("inf")) -> list[tuple[float, Message]]:
    return [(t, m) for t, m in messages if isinstance(m, kind) and after <= t < before
            and (node is None or m.node == node)]


# ------------------------------------------------------------ grammar

GOOD = ("drop=0.01,corrupt=0.01,delay=0.002@0.05,duplicate=0.001,reset=3@2.0,brownout=2@1.5,"
        "silence=4@3.0-4.0,magnet_loss=5@1.0,parity=7@0.5,stuck=3@0.5,slip=2:0.05@1.0")


def test_the_example_spec_parses() -> None:
    faults = parse_spec(GOOD)
    assert [f.kind for f in faults] == ["drop", "corrupt", "delay", "duplicate", "reset",
                                        "brownout", "silence", "magnet_loss", "parity",
                                        "stuck", "slip"]
    delay = faults[2]
    assert (delay.value, delay.start, delay.probability) == (0.002, 0.05, 1.0)
    assert faults[5].end == pytest.approx(1.505)  # default brown-out outage
    assert (faults[6].start, faults[6].end, faults[6].targets) == (3.0, 4.0, (4,))
    assert (faults[10].targets, faults[10].value) == ((2,), 0.05)
    assert parse_spec("drop.up=0.5@1-2")[0].direction is Direction.TO_HOST
    assert parse_spec("parity=0-3:0.25@1")[0].targets == (0, 1, 2, 3)
    assert parse_spec("reset=all@1")[0].targets == ()


@pytest.mark.parametrize(("spec", "names"), [
    ("drop=2", "'drop=2'"),
    ("drop", "'drop'"),
    ("explode=1", "unknown fault 'explode'"),
    ("reset=3", "needs a time"),
    ("silence=4@3.0", "needs a time window"),
    ("slip=2@1.0", "AXIS:RADIANS"),
    ("magnet_loss=x@1", "'x' is not a axis"),
    ("delay=-1", "negative"),
    ("stuck=1@2-1", "ends before it starts"),
    ("reset.up=1@1", "only link faults"),
    ("drop=0.1,corrupt=0.1@zz", "'corrupt=0.1@zz'"),
])
def test_bad_specs_name_the_bad_item(spec: str, names: str) -> None:
    with pytest.raises(FaultSpecError) as info:
        parse_spec(spec)
    message = str(info.value)
    assert names in message
    assert "\n" not in message


def test_targets_are_checked_against_the_module() -> None:
    module = MotorModule(ModuleConfig(boards=2))
    with pytest.raises(FaultSpecError, match="no board 5"):
        FaultInjector(module, "reset=5@1")
    with pytest.raises(FaultSpecError, match="no axis 8"):
        FaultInjector(module, "stuck=8@1")


def test_spec_files_toml_and_json(tmp_path: Path) -> None:
    toml = tmp_path / "faults.toml"
    toml.write_text('drop = 0.01\nreset = ["3@2.0", "4@2.5"]\nslip = "2:0.05@1.0"\n')
    assert [f.kind for f in parse_spec(str(toml))] == ["drop", "reset", "reset", "slip"]
    js = tmp_path / "faults.json"
    js.write_text(json.dumps({"corrupt": 0.5, "silence": "1@0-1"}))
    assert [f.kind for f in parse_spec(str(js))] == ["corrupt", "silence"]
    bad = tmp_path / "bad.toml"
    bad.write_text('reset = "3"\n')
    with pytest.raises(FaultSpecError, match=r"bad\.toml.*needs a time"):
        parse_spec(str(bad))
    with pytest.raises(FaultSpecError, match=r"missing\.toml"):
        parse_spec(str(tmp_path / "missing.toml"))


# ------------------------------------------------------------ link faults


def test_no_faults_every_feedback_arrives() -> None:
    _, _, out = run(None)
    fb = of(out, Feedback, after=START + 0.002)
    assert len(fb) >= 4 * 260


def test_drop_loses_frames_and_logs_them() -> None:
    module, inj, out = run("drop.up=0.2")
    assert inj is not None
    fb = of(out, Feedback, after=START + 0.002)
    assert 0.7 * 4 * 268 < len(fb) < 0.9 * 4 * 268
    assert inj.counts["drop"] == module.stats.dropped > 0
    assert all(r.kind == "drop" for r in inj.log)


def test_drop_window_ends() -> None:
    _, _, out = run("drop=1@0.05-0.1")
    assert of(out, Feedback, after=START + 0.051, before=START + 0.1) == []
    assert len(of(out, Feedback, after=START + 0.11)) > 100


def test_corrupt_on_serial_is_caught_by_the_crc() -> None:
    _, inj, out = run("corrupt.up=0.1")
    assert inj is not None
    corrupt = [r for r in inj.log if r.kind == "corrupt"]
    assert corrupt and all(r.detail["caught"] == 1.0 for r in corrupt)
    fb = of(out, Feedback, after=START + 0.002)
    assert len(fb) < 0.95 * 4 * 268


def test_corrupt_byte_hook_flips_real_bytes() -> None:
    module = MotorModule(ModuleConfig(boards=1))
    inj = FaultInjector(module, "corrupt=1")
    hook = inj.attach_byte_edge()
    record = Record(0x181, bytes(range(10)))
    wire = b"".join(encode_frame(record, k) for k in range(20))
    deframer = Deframer()
    assert deframer.feed(hook(wire, Direction.TO_HOST)) != [record] * 20
    bad = sum(deframer.stats[k] for k in ("crc_errors", "cobs_errors", "truncated",
                                          "bad_length", "bad_version"))
    assert bad > 0 and inj.counts["corrupt"] == 20
    # with the byte edge attached the link filter leaves corruption to the hook
    assert module.link_filter is not None
    assert module.link_filter(record, 0.0, Direction.TO_HOST) == [(0.0, record)]


def test_corrupt_on_can_is_a_bus_error() -> None:
    module, inj, _out = run("corrupt=0.05", link=LinkKind.CLASSIC, until=0.15)
    assert inj is not None
    assert module.stats.bus_errors == inj.counts["corrupt"] > 0


def test_duplicate_sends_frames_twice() -> None:
    _, _, out = run("duplicate.up=1", until=0.1)
    fb = of(out, Feedback, node=1, after=START + 0.002)
    syncs = [m.sync for _, m in fb]  # type: ignore[attr-defined]
    assert len(syncs) > 100 and all(syncs.count(s) == 2 for s in set(syncs) - {syncs[-1]})


def test_delay_holds_frames() -> None:
    _, _, base = run(None, until=0.1)
    _, _, late = run("delay.up=0.002@0.01", until=0.1)
    first = {m.sync: t for t, m in of(base, Feedback, node=2, after=START + 0.02)}  # type: ignore[attr-defined]
    second = {m.sync: t for t, m in of(late, Feedback, node=2, after=START + 0.02)}  # type: ignore[attr-defined]
    common = set(first) & set(second)
    assert len(common) > 30
    shifts = [second[s] - first[s] for s in common]
    assert all(s == pytest.approx(0.002, abs=1e-4) for s in shifts)


def test_sync_skip_loses_beats_and_the_counter_moves_on() -> None:
    _, inj, out = run("sync_skip=0.2", until=0.2)
    assert inj is not None and inj.counts["sync_skip"] > 10
    syncs = [m.sync for _, m in of(out, Feedback, node=1, after=START + 0.002)]  # type: ignore[attr-defined]
    gaps = [(b - a) & 0xFF for a, b in itertools.pairwise(syncs)]
    assert set(gaps) <= set(range(1, 8)) and gaps.count(2) > 5  # a lost beat: a gap of 2
    assert sum(g - 1 for g in gaps) == pytest.approx(inj.counts["sync_skip"], abs=2)


def test_stall_holds_frames_to_the_host_in_order() -> None:
    _, inj, out = run("stall=0.001-0.003:0.1", until=0.2)
    assert inj is not None and inj.counts["stall"] > 5
    fb = of(out, Feedback, node=1, after=START + 0.002)
    times = [t for t, _ in fb]
    syncs = [m.sync for _, m in fb]  # type: ignore[attr-defined]
    assert times == sorted(times) and len(set(syncs)) == len(syncs)  # in order, none lost
    held = [b - a for a, b in itertools.pairwise(times) if b - a > 0.0015]
    assert held and max(held) <= 0.0031 + 0.001  # a stall of at most 3 ms
    with pytest.raises(FaultSpecError, match="stall"):
        parse_spec("stall=0.003-0.001:0.1")


# ------------------------------------------------------------ board faults


def test_reset_reboots_one_board() -> None:
    module, inj, out = run("reset=3@0.1")
    boots = of(out, BootUp, after=START + 0.01)
    assert [m.node for _, m in boots] == [3]
    assert boots[0][0] == pytest.approx(START + 0.1 + 0.02, abs=0.002)
    assert module.board(3).state is BoardState.PRE_OPERATIONAL
    assert module.board(1).state is BoardState.OPERATIONAL
    assert inj is not None and [r.kind for r in inj.log] == ["reset"]


def test_brownout_silences_then_latches_brown_out() -> None:
    module, _, out = run("brownout=2@0.1-0.15")
    window = [m for t, m in out if START + 0.101 < t < START + 0.15 and m.node == 2]
    assert window == []
    events = of(out, FaultEvent, node=2)
    assert [e.bit for _, e in events] == [FaultBit.BROWN_OUT]  # type: ignore[attr-defined]
    assert module.board(2).state is BoardState.FAULT
    beats = of(out, Heartbeat, node=2, after=START + 0.15)
    assert beats and beats[-1][1].fault_word & 1 << FaultBit.BROWN_OUT  # type: ignore[attr-defined]


def test_silence_mutes_a_board_that_keeps_listening() -> None:
    module, _, out = run("silence=4@0.1-0.2")
    assert of(out, Feedback, node=4, after=START + 0.1005, before=START + 0.2) == []
    assert len(of(out, Feedback, node=4, after=START + 0.2)) > 50
    assert len(of(out, Feedback, node=3, after=START + 0.1005, before=START + 0.2)) > 90
    assert module.board(4).state is BoardState.OPERATIONAL  # commands still fed it


# ------------------------------------------------------------ plant faults


def _words(out: list[tuple[float, Message]], axis: int, after: float, before: float = 9.9
           ) -> list[int]:
    node, slot = axis // 4 + 1, axis % 4
    return [m.words[slot] for _, m in of(out, Feedback, node=node, after=after,  # type: ignore[attr-defined]
                                         before=before)]


def test_magnet_loss_gives_invalid_words_and_a_warning() -> None:
    module, _, out = run("magnet_loss=5@0.1")
    before = [as5040.decode(w) for w in _words(out, 5, START + 0.01, START + 0.1)]
    after = [as5040.decode(w) for w in _words(out, 5, START + 0.102)]
    assert all(s.valid for s in before)
    assert after and not any(s.valid for s in after)
    assert all(s.valid for s in map(as5040.decode, _words(out, 4, START + 0.102)))
    events = of(out, FaultEvent, node=2)
    assert [(e.bit, e.axis) for _, e in events] == [(FaultBit.ENCODER_INVALID, 1)]  # type: ignore[attr-defined]
    assert module.plant.fault_log[0].kind == "magnet_loss"


def test_parity_errors_fail_the_parity_check() -> None:
    _, _, out = run("parity=7@0.1-0.2")
    during = [as5040.decode(w) for w in _words(out, 7, START + 0.102, START + 0.2)]
    later = [as5040.decode(w) for w in _words(out, 7, START + 0.202)]
    assert during and all(not s.parity_ok for s in during)
    assert later and all(s.valid for s in later)


def test_stuck_motor_freezes_counts_and_latches_motor_stuck() -> None:
    module = MotorModule(ModuleConfig(boards=1, seed=3))
    host = ScriptedHost(module, 0.95)  # above 80 % of the limit set below
    step = Lockstep(module)
    step.run_until(START)
    stuck_ms = PARAMETERS_BY_NAME["stuck_timeout_ms"].index
    limit = PARAMETERS_BY_NAME["current_limit_a"].index
    step.send(ParamWrite(node=1, index=stuck_ms, axis=2, value=30),
              ParamWrite(node=1, index=limit, axis=2, value=0x3F800000))  # 1.0 A
    host.start()
    FaultInjector(module, "stuck=2@0")
    out = step.messages(0.2)
    counts = [m.motor_counts for _, m in of(out, Feedback)]  # type: ignore[attr-defined]
    assert len({c[2] for c in counts}) == 1  # axis 2 never turns
    assert len({c[0] for c in counts}) > 10  # the others do
    events = [e for _, e in of(out, FaultEvent)]
    assert (FaultBit.MOTOR_STUCK, 2) in [(e.bit, e.axis) for e in events]  # type: ignore[attr-defined]
    assert module.board(1).state is BoardState.FAULT


def _ramp(spec: str | None) -> tuple[MotorModule, list[tuple[float, Message]]]:
    """One board at the default 1 A limit; the host ramps axis 2 from 0.05 A to 0.2 A over
    0.3 s (the current range the host really commands) and holds; stuck timeout 0.2 s."""
    module = MotorModule(ModuleConfig(boards=1, seed=3))
    host = ScriptedHost(module, 0.05)
    step = Lockstep(module)
    out = step.messages(START)
    stuck_ms = PARAMETERS_BY_NAME["stuck_timeout_ms"].index
    step.send(ParamWrite(node=1, index=stuck_ms, axis=2, value=200))
    host.start()
    if spec:
        FaultInjector(module, spec)
    for k in range(60):
        amps = 0.05 + 0.15 * min(k / 30, 1.0)
        host.set_setpoints([0.05, 0.05, amps, 0.05])
        out += step.messages(0.01)
    return module, out


def test_stuck_motor_is_detected_in_the_hosts_current_range() -> None:
    module, out = _ramp("stuck=2@0")
    events = [(e.bit, e.axis) for _, e in of(out, FaultEvent)]  # type: ignore[attr-defined]
    assert events == [(FaultBit.MOTOR_STUCK, 2)]  # far below 80 % of the 1 A limit
    assert module.board(1).state is BoardState.FAULT


def test_a_free_motor_ramping_or_holding_is_not_stuck() -> None:
    module, out = _ramp(None)
    assert of(out, FaultEvent) == []
    assert module.board(1).state is BoardState.OPERATIONAL


def test_slip_shifts_the_joint_against_the_motor() -> None:
    _, _base_inj, base = run(None, until=0.4)
    _, inj, slipped = run("slip=2:0.1@0.1", until=0.4)
    assert inj is not None and inj.log[0].kind == "slip"
    end = START + 0.35
    a = [as5040.decode(w).counts for w in _words(base, 2, end)]
    b = [as5040.decode(w).counts for w in _words(slipped, 2, end)]
    shift = (sum(b) / len(b) - sum(a) / len(a)) % 1024
    shift = min(shift, 1024 - shift)
    assert shift > 3  # 0.1 rad is 16 counts; the loop settles part of it


# ------------------------------------------------------------ reproducibility


def _trace(seed: int) -> list[tuple[float, int, bytes]]:
    module = MotorModule(ModuleConfig(boards=3, seed=seed))
    host = ScriptedHost(module, 0.3)
    step = Lockstep(module)
    step.run_until(START)
    host.start()
    FaultInjector(module, "drop=0.05,corrupt=0.05,duplicate=0.02,delay=0.001:0.1,parity=3:0.5@0")
    return [(t, r.can_id, r.data) for t, r in step.step(0.15)]


def test_lockstep_runs_are_reproducible_for_a_seed() -> None:
    first, again, other = _trace(11), _trace(11), _trace(12)
    assert first == again
    assert first != other


def test_inject_while_running_counts_from_now() -> None:
    module = MotorModule(ModuleConfig(boards=2))
    step = Lockstep(module)
    step.run_until(0.5)
    inj = FaultInjector(module)
    inj.inject("reset=1@0.1")
    out = step.messages(0.2)
    boots = of(out, BootUp)
    assert [m.node for _, m in boots] == [1]
    assert boots[0][0] == pytest.approx(0.62, abs=0.002)
    assert inj.log[0].t == pytest.approx(0.6)


def test_parameter_write_through_the_link_takes_effect() -> None:
    module = MotorModule(ModuleConfig(boards=1))
    step = Lockstep(module)
    step.run_until(START)
    idx = PARAMETERS_BY_NAME["heartbeat_period_ms"].index
    step.send(ParamWrite(node=1, index=idx, axis=BOARD_AXIS, value=20))
    out = step.messages(0.3)
    # the beat already scheduled comes first, then one every 20 ms
    assert 7 <= len(of(out, Heartbeat, after=START + 0.15)) <= 9  # 150 ms / 20 ms
    assert not of(out, FeedbackAngles)  # serial boards use the full layout


async def test_serial_drops_show_as_sequence_gaps_at_the_host() -> None:
    """``emu://`` serial in lockstep: every frame the injector drops towards the host was
    numbered first, so the host's link counts exactly that many sequence gaps."""
    from fo_firmware_host.link.emu import open_emu
    from protocol.link_url import EmuLink, parse_link

    spec = parse_link("emu://?boards=2&seed=3&faults=drop.up=0.05")
    assert isinstance(spec, EmuLink)
    link = await open_emu(spec)
    injector = link.injector
    assert injector is not None
    got = 0
    while link.now() < 0.3:
        if await link.recv(link.now() + 0.01) is not None:
            got += 1
    await link.close()
    drops = injector.counts["drop"]
    assert got > 500 and drops > 10
    assert link.stats.seq_gaps == drops  # seen as gaps, not as silently missing frames
    assert link.stats.crc_errors == 0
