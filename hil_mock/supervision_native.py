"""The boards' supervision of a SYNC's readings compiled: every board's
``BoardFirmware._supervise`` in one call of the C twin in ``hil_mock/supervise.c``.

How it works
------------
The C (a CPython extension, ``_fo_supervise``, built and cached by
:mod:`hil_mock.plant_native`'s helper: gcc, a hash of the source, the flags and the
interpreter's ABI, written atomically) reads each board's supervision state where the
Python reference keeps it, the lists and flags in the board's instance dict, and the
module's readings
straight from their numpy arrays, and writes back what ``_supervise`` writes; the fault
events it finds come back as ``(kind, axis, detail)`` for the board to raise
(``BoardFirmware.raise_found``: latching, lifecycle and heartbeat stay in Python). One
call for the six boards of a SYNC costs a few thousand instructions where the Python loop
costs ~100 k (``docs/emulator.md``, "Measured"). It declines (False, nothing touched)
where a board's state is not of the kinds the Python code makes or a reading is not
finite; then the module runs the reference. ``FO_NO_JIT=1``, no gcc, no Python headers
or a failed build: :func:`supervisor` gives None and the module supervises in Python
(``tests/hil_mock/test_module.py`` runs both through the same faults).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import lru_cache, partial
from pathlib import Path
from types import ModuleType
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from hil_mock import firmware, plant_native
from protocol.schema import AxisMode, BoardState

SOURCE = Path(__file__).with_name("supervise.c").read_text()

#: what a call returns: False (declined: run the Python reference), None (every board
#: answered the SYNC and none raised anything) or per board None (it does not answer SYNC)
#: or the ``(kind, axis, detail)`` of the events it raises (kind: an index of
#: ``firmware.SUPERVISED_FAULTS``)
Found = Literal[False] | None | list[list[tuple[int, int, int]] | None]


@lru_cache(maxsize=1)
def load() -> ModuleType | None:
    """The compiled extension (built on first use), or None (see top)."""
    path = plant_native.built("supervise", SOURCE, plant_native.EXT_CFLAGS)
    return None if path is None else plant_native.extension_module("_fo_supervise", path)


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
