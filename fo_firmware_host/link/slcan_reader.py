"""python-can's own slcan bus, reading and writing in bulk (docs/link.md, "SLCAN adapters").

python-can 4.6.1's ``slcanBus._read`` takes its serial port one byte per call
(a select and a read per byte): about 2,000 frames/s on an idle machine here
and a fifth of that under load, below what a 1 Mbit/s bus carries (python-can
issue #2027; the fix, PR #2028, is merged upstream but not yet released).
:class:`BufferedSlcanBus` overrides two methods. ``_read`` takes every byte
waiting in one call and hands out one line at a time (what python-can's own
``recv`` and set-up replies use). ``_write`` gathers lines inside ``with bus.batch():``
so that a cycle's frames go out in one write and one drain (python-can writes and
drains each frame: system calls that a loaded machine can each preempt).

The link's receive path (``link.can_link``) does not go through ``recv``: per frame,
python-can's parse, its ``Message``, the Notifier's call and the listener's ``Record``
took ~0.4 ms of a 3 ms cycle's CPU for the cycle's 14 frames in the daemon (issue 14).
:meth:`BufferedSlcanBus.read_lines` takes every whole line the port holds in one
read and :func:`records_of` parses them into records at once: the same line formats
as python-can's ``_recv_internal`` (``t``, and ``d`` / ``b`` for CAN FD; extended and
remote frames counted, not passed on; replies and other lines skipped).
"""

from __future__ import annotations

import contextlib
import re
import time
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus
from can.util import CAN_FD_DLC

from protocol.ids import Record

#: one reply or frame line: up to "\r" (OK, or the end of a frame) or BELL (an error).
_LINE = re.compile(rb"[^\r\a]*[\r\a]")
#: the first character of a frame python-can passes on but the link does not take:
#: extended (``T``, CANdapter's ``x``, FD ``D`` / ``B``) and remote (``r``, ``R``)
_OTHER_FRAMES = frozenset("TxDBrR")


def records_of(lines: Iterable[str]) -> tuple[list[Record], int, int]:
    """The standard data frames of SLCAN ``lines`` as records (python-can's line formats),
    the count of extended or remote frames among them, and of frame lines that do not
    parse; other lines (replies, status) are skipped."""
    records: list[Record] = []
    other = bad = 0
    for line in lines:
        kind = line[:1]
        try:
            if kind == "t":
                n = int(line[4])
            elif kind in ("d", "b"):
                n = CAN_FD_DLC[int(line[4], 16)]
            else:
                other += kind in _OTHER_FRAMES
                continue
            records.append(Record(int(line[1:4], 16), bytes.fromhex(line[5:5 + 2 * n])))
        except (ValueError, IndexError):
            bad += 1
    return records, other, bad


class BufferedSlcanBus(slcanBus):
    """``slcanBus`` reading every waiting byte at once, writing a batch at once."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._lines: deque[str] = deque()  # whole lines read, not yet handed out
        self._tx: list[bytes] | None = None  # lines gathered by batch()
        super().__init__(*args, **kwargs)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Send the frames of the block in one write (CanOperationError if it fails)."""
        self._tx = []
        try:
            yield
        finally:
            data, self._tx = b"".join(self._tx), None
        if data:
            with error_check("Could not write to serial device"):
                self.serialPortOrig.write(data)
                self.serialPortOrig.flush()

    def _write(self, string: str) -> None:
        if self._tx is None:
            super()._write(string)
        else:
            self._tx.append(string.encode() + self.LINE_TERMINATOR)

    def _split(self) -> None:
        buffer, end = self._buffer, 0
        for match in _LINE.finditer(buffer):
            self._lines.append(match.group().decode("ascii", "replace"))
            end = match.end()
        del buffer[:end]

    def read_lines(self) -> list[str]:
        """Every whole line waiting: those read already, then every byte the port holds
        (at least one byte is read: call it when the port's fd is readable; a port that
        reports readiness but gives nothing is gone, ``CanOperationError``)."""
        port = self.serialPortOrig
        with error_check("Could not read from serial device"):
            chunk = port.read(port.in_waiting or 1)
        if chunk:
            self._buffer += chunk
            self._split()
        lines = list(self._lines)
        self._lines.clear()
        return lines

    def _read(self, timeout: float | None) -> str | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        port = self.serialPortOrig
        with error_check("Could not read from serial device"):
            while not self._lines:
                waiting = port.in_waiting
                if waiting == 0 and timeout == 0:
                    return None
                chunk = port.read(waiting or 1)  # nothing waiting: block up to the port timeout
                if chunk:
                    self._buffer += chunk
                    self._split()
                elif deadline is not None and time.monotonic() >= deadline:
                    return None
            return self._lines.popleft()
