"""The safety supervisor: one loop tick in, the fault it means (if any) out (pure).

How it works: :meth:`Supervisor.observe` looks at what one
:class:`~fo_firmware_host.control.loop.LoopTick` brought, in this order, and
returns the first :class:`Fault` it finds:

1. a board the loop faulted: a latched *stopping* fault bit
   (:data:`protocol.schema.STOPPING_FAULTS`) -> BOARD_FAULT; silent, offline
   or missing -> BOARD_SILENT; otherwise rebooted / not operational ->
   BOARD_FAULT;
2. any board with a stopping fault bit latched -> BOARD_FAULT (warning bits,
   :data:`protocol.schema.WARNING_FAULTS` such as SEQUENCE or
   COMMAND_INVALID, never fault the daemon: the boards run through them);
3. only while enabled: an axis whose encoder the controller faulted
   (ENCODER_INVALID), a tension command on the envelope too long
   (OVER_TENSION), ``late_fault_cycles`` late cycles in a row (OVERRUN).

Nothing is returned while a fault is latched (the first reason stays); the
late-cycle run is counted regardless. No clock, no I/O: the service acts
on the fault (motors off, state FAULT). See docs/daemon.md ("Safety").
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.controller import AxisStatus
from fo_firmware_host.control.loop import LoopTick
from fo_firmware_host.daemon.config import ControlSettings
from fo_firmware_host.daemon.state import FaultFlag
from protocol.schema import STOPPING_FAULTS, FaultBit

_SAT_LONG = np.uint8(int(AxisStatus.SATURATED_LONG))


class BoardHealth(Protocol):
    """What the supervisor reads of a board (the session's ``BoardView``)."""

    @property
    def faults(self) -> frozenset[FaultBit]: ...

    @property
    def online(self) -> bool: ...

    def label(self) -> str: ...


@dataclass(frozen=True)
class Fault:
    """A fault to latch: its flag and the one-line reason."""

    flag: FaultFlag
    reason: str


def stopping_bits(bits: frozenset[FaultBit]) -> list[str]:
    """Names of the stopping fault bits among ``bits``, sorted."""
    return sorted(b.name for b in bits if b in STOPPING_FAULTS)


class Supervisor:
    """Maps loop ticks to faults (see the module docstring for the order)."""

    def __init__(self, control: ControlSettings, *, max_invalid: int,
                 max_saturated_s: float) -> None:
        self.control = control
        self.max_invalid = max_invalid
        self.max_saturated_s = max_saturated_s
        self.late_run = 0
        """Late cycles in a row (reset by :meth:`reset`)."""

    def reset(self) -> None:
        """Forget the late-cycle run (a new loop, or enable)."""
        self.late_run = 0

    def observe(self, tick: LoopTick, *, faulted_boards: frozenset[int] | set[int],
                boards: Mapping[int, BoardHealth], encoder_faulted: NDArray[np.bool_],
                enabled: bool, latched: bool, loop_fault: str | None = None) -> Fault | None:
        """The fault ``tick`` means, or None; ``loop_fault``: why the loop itself went safe
        (``ControlLoop.fault``: a seized motor, an overrun its pacing could not absorb)."""
        # at full rate lateness is the loop's pacing to absorb (it halves the rate first,
        # and faults itself when it cannot: ``loop_fault``); a run of late ticks at a
        # lowered rate is the daemon's overrun (docs/control.md, "Pacing")
        self.late_run = self.late_run + 1 if tick.late and tick.divider > 1 else 0
        if latched:
            return None
        if faulted_boards:
            return self._faulted_board(min(faulted_boards), tick, boards)
        if loop_fault is not None:
            return Fault(FaultFlag.LOOP_FAULT, loop_fault)
        for node, bits in tick.board_faults.items():
            stopping = stopping_bits(bits)
            if stopping:
                return Fault(FaultFlag.BOARD_FAULT,
                             f"{_label(boards, node)}: fault {', '.join(stopping)}")
        if not enabled:
            return None
        # np.count_nonzero: ~0.5 us on 24 values, ndarray.any() ~2.5 us (every cycle)
        if np.count_nonzero(encoder_faulted):
            axis = int(np.flatnonzero(encoder_faulted)[0])
            return Fault(FaultFlag.ENCODER_INVALID,
                         f"axis {axis}: {self.max_invalid} invalid AS5040 samples in a row")
        sat = tick.status & _SAT_LONG
        if np.count_nonzero(sat):
            axis = int(np.flatnonzero(sat)[0])
            return Fault(FaultFlag.OVER_TENSION,
                         f"axis {axis}: tension command on the limit for more than "
                         f"{self.max_saturated_s:g} s")
        if self.late_run >= self.control.late_fault_cycles:
            return Fault(FaultFlag.OVERRUN, f"loop overrun: {self.late_run} late cycles in a row")
        return None

    def _faulted_board(self, node: int, tick: LoopTick, boards: Mapping[int, BoardHealth]
                       ) -> Fault:
        view = boards.get(node)
        label = _label(boards, node)
        stopping = stopping_bits(view.faults) if view is not None else []
        if stopping:
            return Fault(FaultFlag.BOARD_FAULT, f"{label}: fault {', '.join(stopping)}")
        if view is None or not view.online or node in tick.missing_boards:
            return Fault(FaultFlag.BOARD_SILENT,
                         f"{label}: no feedback for {self.control.silent_board_cycles} cycles "
                         "(silent or offline)")
        return Fault(FaultFlag.BOARD_FAULT, f"{label}: rebooted or not operational")


def _label(boards: Mapping[int, BoardHealth], node: int) -> str:
    view = boards.get(node)
    return view.label() if view is not None else f"board {node}"


__all__ = ["BoardHealth", "Fault", "Supervisor", "stopping_bits"]
