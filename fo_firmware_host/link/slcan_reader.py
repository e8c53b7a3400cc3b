"""python-can's own slcan bus with a buffered reader (docs/link.md, "SLCAN adapters").

python-can 4.6.1's ``slcanBus._read`` takes its serial port one byte per call
(a select and a read per byte): about 2,000 frames/s on an idle machine here
and a fifth of that under load, below what a 1 Mbit/s bus carries (python-can
issue #2027; the fix, PR #2028, is merged upstream but not yet released).
:class:`BufferedSlcanBus` replaces only ``_read``: it takes every byte
waiting in one call and hands out one line at a time. Commands, parsing and
sending stay python-can's. Lines already read wait in the buffer, where the
port's fd no longer shows them, so :meth:`has_buffered_line` lets the link's
Notifier drain them.
"""

from __future__ import annotations

import time

from can.exceptions import error_check
from can.interfaces.slcan import slcanBus


class BufferedSlcanBus(slcanBus):
    """``slcanBus`` reading every waiting byte at once."""

    def _line_end(self) -> int:
        buffer = self._buffer
        ends = [i for i in (buffer.find(b"\r"), buffer.find(b"\a")) if i >= 0]
        return min(ends) if ends else -1

    def has_buffered_line(self) -> bool:
        """A whole line is waiting in the buffer (the fd will not signal it)."""
        return self._line_end() >= 0

    def _read(self, timeout: float | None) -> str | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        port = self.serialPortOrig
        with error_check("Could not read from serial device"):
            while True:
                end = self._line_end()
                if end >= 0:
                    line = self._buffer[:end + 1].decode("ascii", "replace")
                    del self._buffer[:end + 1]
                    return line
                waiting = port.in_waiting
                if waiting == 0 and timeout == 0:
                    return None
                chunk = port.read(waiting or 1)  # nothing waiting: block up to the port timeout
                if chunk:
                    self._buffer += chunk
                elif deadline is not None and time.monotonic() >= deadline:
                    return None
