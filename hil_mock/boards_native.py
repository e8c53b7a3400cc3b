"""The boards' hot paths compiled, each a C twin (``hil_mock/boards.c``) of the Python it
replaces: every board's supervision of the SYNC's readings (``BoardFirmware._supervise``,
:func:`supervisor`), a cycle's steady commands (``firmware.SteadyCommands.take``,
:func:`steady_commands`), whether any board's timers (``BoardFirmware.tick``) have
anything to do at a physics tick (:func:`timers`) and the quiet SYNC's test of every board
(``BoardFirmware.quiet_limit``, :func:`quiet_limit`), each one call for all boards.

How it works
------------
The C (a CPython extension, ``_fo_boards``, built and cached by
:mod:`hil_mock.plant_native`'s helper: gcc, a hash of the source, the flags and the
interpreter's ABI, written atomically) reads each board's state where the Python keeps
it, the lists and values in the board's instance dict (``vars(board)``, taken once), and
the module's arrays (readings, drive) through the buffer protocol; it writes back what the
Python writes, as the objects the Python stores. Supervision: the fault events it finds
come back as ``(kind, axis, detail)`` for the board to raise (``BoardFirmware.raise_found``:
latching, lifecycle and heartbeat stay in Python). Each declines (False, nothing touched)
where a board's state is not of the kinds the Python code makes, a reading is not finite,
or (commands) a record is not its board's steady command; then the Python runs. For the
six boards of a SYNC the supervision costs ~25 k instructions where the boards' Python
costs ~110 k, the commands ~15 k against ~80 k (``docs/emulator.md``, "Measured").
``FO_NO_JIT=1``, no gcc, no Python headers or a failed build: both give None and the
module runs the Python (``tests/hil_mock/test_boards_native.py``, ``test_module.py`` and
``test_firmware.py`` run both side by side, faults included).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache, partial
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from hil_mock import firmware, plant_native
from protocol import codec
from protocol.ids import Record
from protocol.schema import AxisMode, BoardState, Command

SOURCE = Path(__file__).with_name("boards.c").read_text()

#: what a call returns: False (declined: run the Python reference), None (every board
#: answered the SYNC and none raised anything) or per board None (it does not answer SYNC)
#: or the ``(kind, axis, detail)`` of the events it raises (kind: an index of
#: ``firmware.SUPERVISED_FAULTS``)
Found = Literal[False] | None | list[list[tuple[int, int, int]] | None]


@lru_cache(maxsize=1)
def load() -> ModuleType | None:
    """The compiled extension (built on first use), or None (see top)."""
    path = plant_native.built("boards", SOURCE, plant_native.EXT_CFLAGS)
    return None if path is None else plant_native.extension_module("_fo_boards", path)


#: ``supervise(words, counts, currents, now) -> Found``: every board's ``_supervise`` of the
#: SYNC's readings (all boards', board after board) at ``now``
Supervisor = Callable[[NDArray[np.uint16], NDArray[np.int64], NDArray[np.float64], float], Found]


def supervisor(boards: Sequence[firmware.BoardFirmware]) -> Supervisor | None:
    """The compiled supervision of ``boards`` (all of one axis count), or None where it
    cannot be had. It reads and writes each board's instance dict (``vars``)."""
    extension = load()
    if extension is None:
        return None
    assert len({board.n_axes for board in boards}) == 1
    setup = (firmware.VALID_WORDS.tobytes(), BoardState.OPERATIONAL, BoardState.BOOTING,
             BoardState.STOPPED, firmware.ENCODER_INVALID_SAMPLES, firmware.OVER_CURRENT_SAMPLES,
             int(AxisMode.CURRENT), firmware.OVER_CURRENT_MARGIN, firmware.STUCK_SHARE,
             firmware.STUCK_SWING_A)
    run: Supervisor = partial(extension.supervise, tuple(vars(board) for board in boards), setup)
    return run


def timers(boards: Sequence[firmware.BoardFirmware]) -> Callable[[float], bool] | None:
    """``due(now)``: whether some board's ``tick(now)`` would do anything (False: every one
    would return nothing and change nothing; True also where a board's state is not of the
    kinds the Python makes), compiled; None where it cannot be had. It reads each board's
    instance dict (``vars``)."""
    extension = load()
    if extension is None:
        return None
    due: Callable[[float], bool] = partial(extension.timers_due,
                                           tuple(vars(board) for board in boards),
                                           (BoardState.OPERATIONAL, BoardState.BOOTING))
    return due


def quiet_limit(boards: Sequence[firmware.BoardFirmware]) -> Callable[[], float] | None:
    """``limit()``: the smallest ``quiet_limit()`` of ``boards`` (-1.0 where one is -1, and
    where a board's state is not of the kinds the Python makes), compiled; None where it
    cannot be had or a board has the classic layout (never quiet). It reads each board's
    instance dict (``vars``)."""
    extension = load()
    if extension is None or any(board.identity.classic for board in boards):
        return None
    limit: Callable[[], float] = partial(extension.quiet_limit,
                                         tuple(vars(board) for board in boards),
                                         BoardState.OPERATIONAL)
    return limit


#: ``take(frames) -> bool``: ``firmware.SteadyCommands.take`` of a medium's delivery
SteadyTake = Callable[[list[tuple[float, Record, Any]]], bool]


def steady_commands(boards: Sequence[firmware.BoardFirmware], drive: NDArray[np.float64]
                    ) -> SteadyTake | None:
    """The compiled ``SteadyCommands(boards, drive).take``, or None where it cannot be had.
    It reads and writes each board's instance dict (``vars``) and writes ``drive``."""
    extension = load()
    if extension is None:
        return None
    firmware.SteadyCommands(list(boards), drive)  # its checks of the boards and the drive
    n = boards[0].n_axes
    layout = codec.LAYOUTS[Command]
    fields = dict(layout.axes_fields)
    assert layout.head.format == "<BB" and (fields["modes"].kind, fields["setpoints"].kind) \
        == ("u8", "i16"), "Command changed: boards.c's take reads seq, axis count, modes, i16s"
    current = int(AxisMode.CURRENT)
    setup = (BoardState.OPERATIONAL, bytes([current] * n), layout.size(n), n,
             float(fields["setpoints"].scale), current)
    ids = tuple(Command.FUNCTION << 7 | board.node for board in boards)
    run: SteadyTake = partial(extension.take, tuple(vars(board) for board in boards), setup,
                              ids, drive)
    return run
