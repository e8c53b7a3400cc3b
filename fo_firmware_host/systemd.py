"""Running under systemd: sd_notify (READY, STOPPING, the watchdog ping) and journald levels.

How it works: :class:`Notifier` sends sd_notify(3) datagrams to the AF_UNIX
socket named by ``$NOTIFY_SOCKET`` (``@name`` is the abstract namespace). With
no such variable (not started by a ``Type=notify`` unit) every call is a
no-op. ``$WATCHDOG_USEC`` (``WatchdogSec=`` in the unit) turns on
:meth:`Notifier.watchdog`: callable every cycle, it sends ``WATCHDOG=1`` at
most every half watchdog period, so a control loop that stops cycling stops
the pings and systemd restarts the service. :class:`JournalFormatter` puts
the ``<N>`` syslog priority in front of each log line when stderr is the
journal (``$JOURNAL_STREAM`` names stderr's device and inode), so
``journalctl -p warning`` finds the warnings. See docs/technician.md.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
from collections.abc import Callable, Mapping
from typing import TextIO

log = logging.getLogger("fo.systemd")

#: syslog priority of each logging level (sd-daemon(3): <3> error, <4> warning, ...).
PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6,
            logging.DEBUG: 7}


class Notifier:
    """sd_notify over ``$NOTIFY_SOCKET``; does nothing when systemd did not ask for it."""

    def __init__(self, environ: Mapping[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address = "\0" + path[1:] if path.startswith("@") else path
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        watched = usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid()))
        #: seconds between watchdog pings (half the unit's WatchdogSec), None: no watchdog.
        self.ping_interval: float | None = int(usec) / 2e6 if watched else None
        self._clock = clock
        self._last_ping = -float("inf")
        self._ready = False
        self._sock: socket.socket | None = None
        self._failed = False
        #: notifications lost because the socket's queue was full.
        self.busy = 0

    @property
    def enabled(self) -> bool:
        """Started by systemd with a notify socket."""
        return bool(self.address)

    def send(self, state: str) -> bool:
        """Send one notification (``KEY=value`` lines); False if not sent."""
        if not self.address or self._failed:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(state.encode(), self.address)
        except BlockingIOError:  # systemd is behind reading: this one is lost, not the rest
            self.busy += 1
            return False
        except OSError as exc:
            self._failed = True  # once: a broken socket must not cost every cycle
            log.warning("sd_notify to %r failed, notifications off: %s", self.address, exc)
            return False
        return True

    def ready(self, status: str = "") -> None:
        """``READY=1`` (once): start-up is over, the service serves."""
        if not self._ready:
            self._ready = True
            self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> None:
        """``STOPPING=1``: shutting down (ramp, motors off, flush)."""
        self.send("STOPPING=1")

    def watchdog(self) -> None:
        """``WATCHDOG=1`` when half the watchdog period has passed since the last ping
        (after :meth:`ready`: systemd arms the watchdog once start-up is over)."""
        if self.ping_interval is None or not self._ready:
            return
        now = self._clock()
        if now - self._last_ping >= self.ping_interval:
            self._last_ping = now
            self.send("WATCHDOG=1")

    def close(self) -> None:
        """Close the datagram socket."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def stderr_is_journal(stream: TextIO | None = None,
                      environ: Mapping[str, str] | None = None) -> bool:
    """``$JOURNAL_STREAM`` (``device:inode``) names this stream: journald reads it."""
    env = os.environ if environ is None else environ
    dev, _, ino = env.get("JOURNAL_STREAM", "").partition(":")
    if not (dev.isdigit() and ino.isdigit()):
        return False
    try:
        st = os.fstat((stream or sys.stderr).fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (int(dev), int(ino))


class JournalFormatter(logging.Formatter):
    """Log lines prefixed with their syslog priority, ``<3>`` for errors and so on."""

    def format(self, record: logging.LogRecord) -> str:
        level = PRIORITY.get(record.levelno)
        if level is None:
            level = 3 if record.levelno > logging.WARNING else 6
        return f"<{level}>" + super().format(record)
