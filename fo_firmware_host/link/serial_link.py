"""The serial link (USB CDC to the motor-module bridge, or a pty) through pyserial.

How it works: pyserial opens and configures the port (raw, non-blocking);
the event loop watches its file descriptor (``loop.add_reader``) and the
callback reads whatever is waiting, feeds the deframer (``link/cframing.py``: the
compiled twin of :class:`~protocol.framing.Deframer`, or that pure one) and queues
the records with their arrival time (a run of like frames, one read's Feedback of
every board, as one ``FrameRun``: ``recv_item`` hands it to the module core whole). Nothing
blocks: writes go straight to the descriptor, a partial write parks the
rest behind ``loop.add_writer``. A read error or end of file (the port
vanished, the pty's other side closed) fails the inbox, which turns into
:class:`~fo_firmware_host.errors.LinkLost` at the next receive; ``reopen()``
polls the device path until it is back.

The steady wait (``recv_item`` with nothing queued, issue 12.3): while the event
loop has nothing else to do before the deadline (no callback ready, no timer due
sooner), the wait is a ``select`` on the port and on the loop's own selector, then
the read callback's work inline: no read callback, future, timer or loop turn per
SYNC (a prototype, ``bench/thread_loop.py``, measured this and a loop thread).
Anything for the event loop (a socket, a signal, a thread's ``call_soon_threadsafe``:
its selector turns readable; a timer: the select ends when it is due; a callback made
ready) ends the blocking part and the rest of the wait is the usual await, so the
event loop runs exactly what it ran before, at the same moments. The port is one of
the selector's descriptors: when both are readable and the port's data was waiting
already (the select came back at once), the selector is asked whether it holds anything
else (a host behind its data finds the port readable at every wait, and would otherwise
never give the loop a turn: API, signals, e-stop, the port's writes). After a blocked
wait the question is left to the next wait, which finds the other event still ready.
Event loops other than asyncio's selector loop (no ``_selector``, ``_ready``,
``_scheduled``), and a port or selector descriptor past ``select``'s limit (1024),
always await.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import select
import selectors
from collections.abc import Sequence
from typing import Any, Literal, NoReturn

from fo_firmware_host.errors import LinkLost, LinkTimeout
from fo_firmware_host.link.base import Item, Link
from fo_firmware_host.link.cframing import (
    CDeframer,
    SteadyReceiver,
    command_framer,
    make_deframer,
    steady_receiver,
)
from fo_firmware_host.module.values import CommandSeqs, TickCommands
from protocol import framing
from protocol.ids import Record
from protocol.link_url import SerialLink

#: bytes we let pile up unwritten before calling the port stalled.
TX_LIMIT = 256 * 1024
#: a write's errno that means "not now" (the rest waits for the port), not a lost port
_RETRY = frozenset({errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR})


#: ``select`` refuses a descriptor at or past this (glibc's FD_SETSIZE): ValueError
_SELECT_LIMIT = 1024
#: a ``select`` back sooner than this found the port's data waiting at once (a blocked
#: wait takes a wake-up, tens of microseconds at least)
_WAITING_S = 50e-6


def _loop_parts(loop: asyncio.AbstractEventLoop, fd: int) -> tuple[Any, int, Any, Any] | None:
    """The selector, its descriptor, the ready callbacks and the timer heap of an asyncio
    selector loop, for a wait on ``fd`` (None for any other loop, or a descriptor past
    ``select``'s limit: the steady wait then always awaits)."""
    selector = getattr(loop, "_selector", None)
    ready, scheduled = getattr(loop, "_ready", None), getattr(loop, "_scheduled", None)
    if selector is None or ready is None or scheduled is None:
        return None
    try:
        selector_fd = selector.fileno()
    except (AttributeError, OSError, ValueError):
        return None
    if max(fd, selector_fd) >= _SELECT_LIMIT:
        return None
    return selector, selector_fd, ready, scheduled


def _other_events(selector: selectors.BaseSelector, fd: int) -> bool:
    """Whether the loop's selector has an event other than ``fd`` readable (the port is
    one of its descriptors, so its own input makes the selector readable too)."""
    return any(key.fd != fd or mask & selectors.EVENT_WRITE
               for key, mask in selector.select(0))


def _next_timer(scheduled: list[asyncio.TimerHandle]) -> float:
    """When the next live timer of the loop's heap is due (a cancelled one stays in the
    heap until the loop pops it: an await's own deadline timer, cancelled when the data
    came, would end the next blocking waits early)."""
    top = scheduled[0]
    if not top.cancelled():
        return top.when()
    return min((h.when() for h in scheduled if not h.cancelled()), default=float("inf"))


class SerialAdapter(Link):
    """A serial port carrying COBS + CRC framed records."""

    def __init__(self, spec: SerialLink) -> None:
        super().__init__()
        self.spec = spec
        self.url = spec.url()
        self._port: object | None = None
        self._fd = -1
        self._deframer = make_deframer(joined=True)  # the bridge may be mid-frame
        self.stats.deframer.append(self._deframer.stats)
        self._seq = 0
        self._framer = command_framer()
        self._pending = bytearray()
        self._loop: asyncio.AbstractEventLoop | None = None
        #: the steady wait blocks in ``select`` while the event loop is idle (module
        #: docstring); False: every wait awaits the inbox
        self.blocking_wait = True
        self._loop_parts: tuple[Any, int, Any, Any] | None = None

    # ------------------------------------------------------------ open / close
    def _open(self) -> None:
        import serial

        try:
            port = serial.Serial(self.spec.path, self.spec.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkLost(f"{self.url}: cannot open {self.spec.path}: {exc}") from None
        self._port = port
        self._fd = port.fileno()
        os.set_blocking(self._fd, False)
        self._loop = self.inbox.loop = asyncio.get_running_loop()
        self._loop.add_reader(self._fd, self._on_readable)
        self._loop_parts = _loop_parts(self._loop, self._fd)

    def _release(self) -> None:
        if self._fd >= 0 and self._loop is not None:
            self._loop.remove_reader(self._fd)
            self._loop.remove_writer(self._fd)
        self._fd = -1
        self._loop_parts = None
        self._pending.clear()
        port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(OSError):
                port.close()  # type: ignore[attr-defined]

    async def open(self) -> SerialAdapter:
        """Open the port (LinkLost if it cannot be opened)."""
        self._open()
        return self

    async def reopen(self, timeout: float) -> None:
        """Close, then retry opening the same path every 20 ms until ``timeout`` s passed."""
        self._release()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            try:
                self._open()
                break
            except LinkLost:
                if loop.time() >= deadline:
                    raise
                await asyncio.sleep(0.02)
        # a fresh stream, joined wherever the bridge is: partial frame and seq forgotten
        self._deframer = make_deframer(joined=True)
        self.stats.deframer.append(self._deframer.stats)
        self.inbox.clear_fault()
        self.stats.reconnects += 1

    async def close(self) -> None:
        self._release()

    # ------------------------------------------------------------ reading
    def _lost(self, why: BaseException) -> None:
        self._release()
        self.inbox.fail(why)

    def _read(self) -> bytes | None:
        """What the port holds (None: nothing, or the port is gone: the inbox failed)."""
        try:
            data = os.read(self._fd, 65536)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError as exc:
            self._lost(exc)
            return None
        if not data:
            self._lost(EOFError(f"{self.spec.path}: end of file (port closed)"))
            return None
        self.stats.bytes_rx += len(data)
        return data

    def _on_readable(self) -> None:
        data = self._read()
        if data is not None:
            assert self._loop is not None
            self.inbox.put_many(self._loop.time(), self._deframer.feed_runs(data))

    def now(self) -> float:
        """The event loop's clock: the port's own loop once open (on Python 3.11
        ``asyncio.get_running_loop()`` is a ``getpid`` system call, ~6 a cycle)."""
        loop = self._loop
        return loop.time() if loop is not None else super().now()

    async def recv_item(self, deadline: float) -> Item | None:
        item = self.inbox.pop_item()
        if item is not None:
            return item
        if self.blocking_wait and self._loop_parts is not None:
            got = self._steady_wait(deadline)
            if got is not False:
                return got
        return await self.inbox.get_item(deadline)

    def _steady_wait(self, deadline: float) -> Item | Literal[False] | None:
        """The wait in ``select`` while the event loop is idle (module docstring): an item,
        None at ``deadline``, or False when the event loop has work (the caller awaits)."""
        inbox = self.inbox
        while True:
            ready = self._wait_port(deadline)
            if ready is not True:
                return ready
            self._on_readable()  # the reader's work, here (a loss fails the inbox)
            item = inbox.pop_item()  # LinkLost if that read found the port gone
            if item is not None:
                return item

    def _wait_port(self, deadline: float) -> Literal[True, False] | None:
        """One blocking wait of the steady wait: True when the port is readable (and the
        event loop has nothing else), None at ``deadline``, False when the event loop
        has work."""
        assert self._loop_parts is not None and self._loop is not None
        selector, selector_fd, ready, scheduled = self._loop_parts
        fd, clock = self._fd, self._loop.time
        fds = (fd, selector_fd)
        while True:
            if ready:
                return False
            until = min(deadline, _next_timer(scheduled)) if scheduled else deadline
            now = clock()
            timeout = until - now
            if timeout <= 0:
                return None if until >= deadline else False
            readable = select.select(fds, (), (), timeout)[0]
            if fd in readable:
                # the port's data was waiting already (a host behind its data finds it so
                # at every wait): the selector is asked whether it holds anything else (only
                # then: its select costs ~50 us a cycle in the soak when asked every time)
                # (False: the loop's turn, for the port's data and the rest)
                return not (selector_fd in readable and clock() - now < _WAITING_S
                            and _other_events(selector, fd))
            if readable:
                return False

    def steady_receiver(self, nodes: tuple[int, ...], n_axes: int) -> SteadyReceiver | None:
        """The compiled steady read (``cframing.SteadyReceiver``), None without the
        compiled deframer."""
        if not isinstance(self._deframer, CDeframer):
            return None
        return steady_receiver(nodes, n_axes)

    def recv_steady(self, deadline: float, receiver: SteadyReceiver) -> tuple[float, int] | None:
        """The steady wait's read taken by ``receiver`` in one C call (``Link.recv_steady``;
        its frames are not counted in ``stats.frames_rx`` yet: the caller counts them, or
        queues their records); a read it does not take goes to the deframer and the inbox,
        as the reader's."""
        inbox = self.inbox
        deframer = self._deframer
        if (not self.blocking_wait or self._loop_parts is None or self.tap is not None
                or len(inbox) or inbox.fault is not None or not isinstance(deframer, CDeframer)
                or self._wait_port(deadline) is not True):
            return None
        data = self._read()
        if data is None:
            return None
        assert self._loop is not None
        t = self._loop.time()
        counter = receiver.take(deframer, data)
        if counter < 0:
            inbox.put_many(t, deframer.feed_runs(data))
            return None
        return t, counter

    def recv_item_nowait(self) -> Item | None:
        return self.inbox.pop_item()

    # ------------------------------------------------------------ writing
    async def _send(self, records: Sequence[Record]) -> None:
        if self._fd < 0:
            fault = self.inbox.fault
            raise LinkLost(f"{self.url}: port not open" + (f" ({fault})" if fault else ""))
        data, self._seq = framing.encode_frames(records, self._seq)
        self._put(data, len(records))

    def send_commands(self, commands: TickCommands, seqs: CommandSeqs) -> bool:
        """One tick of Commands framed and written in one C call
        (``cframing.CommandFramer.send``), the bytes :meth:`send` writes for their records;
        behind a partial write, framed in C and queued. False without the compiled framer,
        with a tap set (it observes records), with the port closed, or for values the
        record path must judge."""
        framer = self._framer
        if framer is None or self.tap is not None or self._fd < 0:
            return False
        boards = len(commands)
        if self._pending:
            data = framer.frame(commands, seqs, self._seq)
            if data is None:
                return False
            self._seq = (self._seq + boards) & 0xFF
            self._put(data, boards)
            return True
        sent = framer.send(commands, seqs, self._seq, self._fd)
        if sent is None:
            return False
        self._seq = (self._seq + boards) & 0xFF
        framed, written = sent
        stats = self.stats
        stats.frames_tx += boards
        stats.bytes_tx += framed
        if written < 0:
            if -written not in _RETRY:
                self._write_failed(OSError(-written, os.strerror(-written)))
            written = 0
        if written < framed:
            self._park(framer.unsent(written, framed))
        return True

    def _put(self, data: bytes, frames: int) -> None:
        """Write ``data`` (``frames`` frames), or queue it behind a partial write."""
        self.stats.frames_tx += frames
        self.stats.bytes_tx += len(data)
        if self._pending:
            self._pending += data
            if len(self._pending) > TX_LIMIT:
                self.stats.tx_errors += 1
                raise LinkTimeout(f"{self.url}: output stalled ({len(self._pending)} bytes unsent)")
            return
        self._write(data)

    def _write(self, data: bytes) -> None:
        try:
            n = os.write(self._fd, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError as exc:
            self._write_failed(exc)
        if n < len(data):
            self._park(data[n:])

    def _write_failed(self, exc: OSError) -> NoReturn:
        self.stats.tx_errors += 1
        self._lost(exc)
        raise LinkLost(f"{self.url}: write failed: {exc}") from None

    def _park(self, rest: bytes) -> None:
        """The rest of a partial write, written when the port takes more."""
        self._pending += rest
        assert self._loop is not None
        self._loop.add_writer(self._fd, self._on_writable)

    def _on_writable(self) -> None:
        data = bytes(self._pending)
        self._pending.clear()
        assert self._loop is not None
        self._loop.remove_writer(self._fd)
        with contextlib.suppress(LinkLost):
            self._write(data)
