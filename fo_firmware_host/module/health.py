"""The verdict on each board after a cycle: one rule for the loop, calibration and the daemon.

    verdict = board_health(result, session.boards.get(n), n, stale=arrays.stale[i],
                           max_stale=3)
    if verdict.stops: ...                   # stopping, silent or rebooted: stop the motion

How it works. In order of precedence: a board that restarted since the last
cycle is **rebooted**; one offline, not identified, or without feedback for
more than ``max_stale`` cycles in a row is **silent**; one in the FAULT state
or with a stopping fault bit latched (``protocol.schema.STOPPING_FAULTS``) is
**stopping**; one with only warning bits latched (``WARNING_FAULTS``:
ENCODER_INVALID, COMMAND_INVALID, SEQUENCE: the board runs on) is
**warning**; else **ok**. A board missing a few cycles (up to ``max_stale``)
is still ok or warning, with ``stale`` saying for how long (docs/link.md).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from fo_firmware_host.module.values import BoardView, CycleResult
from protocol.schema import STOPPING_FAULTS, WARNING_FAULTS, BoardState, FaultBit


class Health(enum.Enum):
    """What a board's state means for motion."""

    OK = "ok"
    WARNING = "warning"
    STOPPING = "stopping"
    SILENT = "silent"
    REBOOTED = "rebooted"


#: verdicts that stop motion
STOPS = frozenset({Health.STOPPING, Health.SILENT, Health.REBOOTED})


@dataclass(frozen=True, slots=True)
class BoardHealth:
    """One board's verdict, its latched bits and why (``reason`` names the bits or cause)."""

    node: int
    health: Health
    bits: frozenset[FaultBit]
    stale: int
    reason: str

    @property
    def stops(self) -> bool:
        """Motion must stop (stopping, silent or rebooted)."""
        return self.health in STOPS

    @property
    def warnings(self) -> frozenset[FaultBit]:
        """The warning bits latched."""
        return self.bits & WARNING_FAULTS


def _names(bits: frozenset[FaultBit]) -> str:
    return ", ".join(sorted(b.name for b in bits))


def board_health(result: CycleResult, view: BoardView | None, node: int, *, stale: int = 0,
                 max_stale: int = 3) -> BoardHealth:
    """The verdict on board ``node`` after ``result`` (``view``: the core's, None if unknown;
    ``stale``: cycles in a row without its feedback)."""
    bits = result.faults.get(node, frozenset())
    stopping = bits & STOPPING_FAULTS
    if node in result.rebooted:
        return BoardHealth(node, Health.REBOOTED, bits, stale, "rebooted")
    if node in result.offline or view is None or not view.usable:
        return BoardHealth(node, Health.SILENT, bits, stale, "went offline")
    if stale > max_stale:
        return BoardHealth(node, Health.SILENT, bits, stale,
                           f"no feedback for {stale} SYNCs in a row")
    if stopping:
        return BoardHealth(node, Health.STOPPING, bits, stale, "latched " + _names(stopping))
    if view.state is BoardState.FAULT:
        return BoardHealth(node, Health.STOPPING, bits, stale,
                           f"in FAULT ({_names(bits) or 'no bits'})")
    if bits:
        return BoardHealth(node, Health.WARNING, bits, stale, "warning " + _names(bits))
    return BoardHealth(node, Health.OK, bits, stale, "ok")


__all__ = ["STOPS", "BoardHealth", "Health", "board_health"]
