"""The supervisor: pure (ticks built by hand) and against the lockstep emulated module.

A latched warning bit (SEQUENCE, COMMAND_INVALID, ...: protocol.schema.WARNING_FAULTS)
never faults the daemon; each stopping fault (STOPPING_FAULTS) does.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.control.loop import LoopTick
from fo_firmware_host.daemon.config import ControlSettings
from fo_firmware_host.daemon.state import FaultFlag, State
from fo_firmware_host.daemon.supervisor import Supervisor
from protocol.schema import STOPPING_FAULTS, WARNING_FAULTS, FaultBit
from tests.daemon.service_harness import ok, running, sim_sleep, wait_until

N = 24
NO_FAULT = np.zeros(N, bool)


@dataclass
class Board:
    faults: frozenset[FaultBit] = field(default_factory=frozenset)
    online: bool = True
    node: int = 3

    def label(self) -> str:
        return f"board {self.node} (test)"


def tick(*, late: bool = False, board_faults: dict[int, frozenset[FaultBit]] | None = None,
         missing: frozenset[int] = frozenset(), status: int = 0, divider: int = 1) -> LoopTick:
    z = np.zeros(N)
    return LoopTick(0.0, 1, z, z, z, z, np.full(N, status, np.uint8), np.ones(N, bool), missing,
                    board_faults or {}, late, np.zeros(N, np.int64), None, np.full(N, np.nan),
                    divider=divider)


def supervisor(late_fault_cycles: int = 10) -> Supervisor:
    return Supervisor(ControlSettings(late_fault_cycles=late_fault_cycles), max_invalid=5,
                      max_saturated_s=0.2)


def observe(sup: Supervisor, t: LoopTick, *, faulted: frozenset[int] = frozenset(),
            boards: dict[int, Board] | None = None, encoder: np.ndarray = NO_FAULT,
            enabled: bool = True, latched: bool = False, loop_fault: str | None = None
            ) -> tuple[FaultFlag, str] | None:
    fault = sup.observe(t, faulted_boards=faulted, boards=boards or {}, encoder_faulted=encoder,
                        enabled=enabled, latched=latched, loop_fault=loop_fault)
    return None if fault is None else (fault.flag, fault.reason)


def test_warning_bits_do_not_fault() -> None:
    sup = supervisor()
    assert observe(sup, tick(board_faults={3: frozenset(WARNING_FAULTS)})) is None


@pytest.mark.parametrize("bit", sorted(STOPPING_FAULTS))
def test_each_stopping_bit_faults(bit: FaultBit) -> None:
    got = observe(supervisor(), tick(board_faults={3: frozenset({bit, FaultBit.SEQUENCE})}),
                  boards={3: Board()})
    assert got == (FaultFlag.BOARD_FAULT, f"board 3 (test): fault {bit.name}")


def test_faulted_board_silent_or_rebooted() -> None:
    sup = supervisor()
    got = observe(sup, tick(missing=frozenset({2})), faulted=frozenset({2}),
                  boards={2: Board(node=2)})
    assert got is not None and got[0] is FaultFlag.BOARD_SILENT and "board 2" in got[1]
    got = observe(sup, tick(), faulted=frozenset({2}),
                  boards={2: Board(frozenset({FaultBit.COMMAND_INVALID}), node=2)})
    assert got == (FaultFlag.BOARD_FAULT, "board 2 (test): rebooted or not operational")


def test_axis_faults_only_while_enabled() -> None:
    sup = supervisor()
    enc = NO_FAULT.copy()
    enc[7] = True
    assert observe(sup, tick(), encoder=enc, enabled=False) is None
    assert observe(sup, tick(), encoder=enc) == (
        FaultFlag.ENCODER_INVALID, "axis 7: 5 invalid AS5040 samples in a row")
    sat = tick(status=int(AxisStatus.SATURATED_LONG))
    assert observe(sup, sat)[0] is FaultFlag.OVER_TENSION  # type: ignore[index]


def test_overrun_counts_a_run_of_late_cycles_at_a_lowered_rate() -> None:
    sup = supervisor(late_fault_cycles=3)
    for _ in range(10):  # full rate: the loop's pacing halves the rate first
        assert observe(sup, tick(late=True)) is None
    half = {"late": True, "divider": 2}
    assert observe(sup, tick(**half)) is None
    assert observe(sup, tick(**half)) is None
    assert observe(sup, tick(divider=2)) is None  # the run is broken
    assert observe(sup, tick(**half)) is None
    assert observe(sup, tick(**half)) is None
    assert observe(sup, tick(**half)) == (FaultFlag.OVERRUN,
                                          "loop overrun: 3 late cycles in a row")
    assert observe(sup, tick(**half), latched=True) is None  # the first reason stays
    assert sup.late_run == 4


def test_the_loops_own_fault_is_a_daemon_fault() -> None:
    """A seized motor (or lateness the loop's pacing cannot absorb) stops the loop; the
    daemon reports it, naming the axis, even when idle, and not once latched."""
    reason = "axis 7 (board 2 axis 3): motor stuck: it does not follow its command"
    sup = supervisor()
    assert observe(sup, tick(), loop_fault=reason, enabled=False) == (FaultFlag.LOOP_FAULT,
                                                                      reason)
    assert observe(sup, tick(), loop_fault=reason, latched=True) is None


async def _latch(daemon: object, bit: FaultBit, node: int = 3) -> None:
    module = daemon.session.link.module  # type: ignore[attr-defined]
    module.board(node)._raise(bit, module.t, axis=1)


async def test_latched_warnings_do_not_fault_the_daemon(tmp_path: Path) -> None:
    async with running(tmp_path) as (daemon, c):
        await ok(c, op="enable")
        await sim_sleep(daemon, 0.05)
        for bit in (FaultBit.SEQUENCE, FaultBit.COMMAND_INVALID):
            await _latch(daemon, bit)
        await wait_until(lambda: daemon.session.boards[3].faults, what="bits seen")  # type: ignore[union-attr]
        assert {FaultBit.SEQUENCE, FaultBit.COMMAND_INVALID} <= daemon.session.boards[3].faults  # type: ignore[union-attr]
        await sim_sleep(daemon, 0.3)
        assert daemon.sm.state is State.ENABLED, daemon.sm.reason


@pytest.mark.parametrize("bit", sorted(STOPPING_FAULTS))
async def test_each_stopping_fault_faults_the_daemon(tmp_path: Path, bit: FaultBit) -> None:
    async with running(tmp_path) as (daemon, c):
        await ok(c, op="enable")
        await sim_sleep(daemon, 0.05)
        await _latch(daemon, bit)
        await wait_until(lambda: daemon.sm.state is State.FAULT, what=f"fault on {bit.name}")
        assert daemon.faults & FaultFlag.BOARD_FAULT and bit.name in daemon.sm.reason
        assert "board 3" in daemon.sm.reason
