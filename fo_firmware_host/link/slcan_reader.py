"""python-can's own slcan bus, reading and writing in bulk (docs/link.md, "SLCAN adapters").

python-can 4.6.1's ``slcanBus._read`` takes its serial port one byte per call
(a select and a read per byte): about 2,000 frames/s on an idle machine here
and a fifth of that under load, below what a 1 Mbit/s bus carries (python-can
issue #2027; the fix, PR #2028, is merged upstream but not yet released).
:class:`BufferedSlcanBus` overrides two methods. ``_read`` takes every byte
waiting in one call and hands out one line at a time; lines already read wait
in a queue, where the port's fd no longer shows them, so
:meth:`has_buffered_line` lets the link's Notifier drain them. ``_write``
gathers lines inside ``with bus.batch():`` so that a cycle's frames go out in
one write and one drain (python-can writes and drains each frame: system calls
that a loaded machine can each preempt). Commands, parsing and the line
formats stay python-can's.
"""

from __future__ import annotations

import contextlib
import re
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus

#: one reply or frame line: up to "\r" (OK, or the end of a frame) or BELL (an error).
_LINE = re.compile(rb"[^\r\a]*[\r\a]")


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

    def has_buffered_line(self) -> bool:
        """A whole line is waiting (the port's fd will not signal it)."""
        return bool(self._lines)

    def _split(self) -> None:
        buffer, end = self._buffer, 0
        for match in _LINE.finditer(buffer):
            self._lines.append(match.group().decode("ascii", "replace"))
            end = match.end()
        del buffer[:end]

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
