"""The CAN link through python-can (any interface: socketcan, pcan, kvaser, slcan, virtual).

How it works: a ``can.Notifier`` bound to the event loop (``loop=``) feeds a
listener that queues each frame, with its arrival time, in the link's
bounded inbox (on an fd-capable bus the loop watches the fd; otherwise the
Notifier's thread hands frames over with ``call_soon_threadsafe``). An SLCAN
adapter's port is read by the event loop itself, every whole line of one read
parsed and queued at once (``slcan_reader``: no python-can ``Message`` per frame;
a port without a descriptor, such as pyserial's ``loop://``: the Notifier's thread).
Frames longer than 8 bytes go out as CAN FD (padded to a valid FD length).

python-can's loop mode can lose reader errors: an exception in its fd
callback is only logged by the loop, and a dying reader thread leaves the
listener waiting forever. So the Notifier here routes fd-callback errors to
the listeners' ``on_error`` too, the listener fails the inbox, and every
receive also checks the Notifier's ``exception`` slot and thread: a dead
reader always surfaces as :class:`~fo_firmware_host.errors.LinkLost`.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Sequence
from typing import Any

from fo_firmware_host.errors import LinkLost, LinkTimeout
from fo_firmware_host.link.base import Link, Received
from protocol import bus_timing
from protocol.ids import Record
from protocol.link_url import CanLink


def _notifier_class() -> Any:
    import can

    class GuardedNotifier(can.Notifier):
        """A Notifier whose fd-reader errors reach the listeners instead of the loop's log."""

        def _on_message_available(self, bus: Any) -> None:
            if self._stopped:
                return
            try:
                super()._on_message_available(bus)
            except Exception as exc:  # route to on_error, never swallow
                self.exception = exc
                self._on_error(exc)

    return GuardedNotifier


def serial_channel(channel: str) -> str:
    """The serial port of a serial-backed interface's URL channel (docs/link.md, SLCAN).

    ``can://slcan/dev/ttyACM0`` names ``/dev/ttyACM0``: a channel that holds a
    ``/`` is a path from the root; ``COM8`` and pyserial URLs (``socket://...``)
    pass unchanged.
    """
    if "/" in channel and "://" not in channel and not channel.startswith("/"):
        return "/" + channel
    return channel


class _Listener:
    """Queues frames in the adapter's inbox; an error fails the inbox."""

    def __init__(self, adapter: CanAdapter, loop: asyncio.AbstractEventLoop) -> None:
        self._adapter = adapter
        self._loop = loop

    def __call__(self, msg: Any) -> None:
        self.on_message_received(msg)

    def on_message_received(self, msg: Any) -> None:
        adapter = self._adapter
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            adapter.error_frames += 1
            return
        data = bytes(msg.data)
        adapter.stats.bytes_rx += len(data)
        adapter.inbox.put(self._loop.time(), Record(msg.arbitration_id, data))

    def on_error(self, exc: Exception) -> None:
        self._adapter.inbox.fail(exc)

    def stop(self) -> None:
        """Listener protocol (nothing to release)."""


class CanAdapter(Link):
    """A python-can bus carrying one record per frame."""

    def __init__(self, spec: CanLink) -> None:
        super().__init__()
        self.spec = spec
        self.url = spec.url()
        self.classic = not spec.fd
        self.error_frames = 0
        self._bus: Any = None
        self._notifier: Any = None
        self._reader: tuple[asyncio.AbstractEventLoop, int] | None = None  # slcan: loop, fd
        # a serial adapter's write can stall for a scheduling hiccup: allow it more than 5 ms
        self._send_timeout = 0.1 if spec.interface == "slcan" else 0.005

    async def open(self) -> CanAdapter:
        """Open the bus and start the Notifier (LinkLost if the interface refuses)."""
        import can

        spec = self.spec
        kwargs: dict[str, Any] = {"interface": spec.interface, "channel": spec.channel}
        if spec.interface != "virtual":
            kwargs["bitrate"] = spec.bitrate
            if spec.fd:
                kwargs.update(fd=True, data_bitrate=spec.data_bitrate)
        if spec.interface == "slcan":
            kwargs.update(channel=serial_channel(spec.channel), sleep_after_open=0.0)
        try:
            if spec.interface == "slcan":
                from fo_firmware_host.link.slcan_reader import BufferedSlcanBus

                del kwargs["interface"]
                self._bus = BufferedSlcanBus(**kwargs)
                if spec.fd:  # python-can sets only the nominal rate: send the data rate (Yn)
                    self._bus.set_bitrate(spec.bitrate, spec.data_bitrate)
            else:
                self._bus = can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            bus, self._bus = self._bus, None
            if bus is not None:  # opened, then refused a setting
                with contextlib.suppress(can.CanError, OSError):
                    bus.shutdown()
            raise LinkLost(f"{self.url}: cannot open the bus: {exc}") from None
        loop = asyncio.get_running_loop()
        fd = -1
        if spec.interface == "slcan":
            try:  # a pyserial URL without a descriptor (loop://): python-can's reader thread
                fd = self._bus.fileno()
            except (NotImplementedError, can.CanError):
                fd = -1
        if fd >= 0:
            loop.add_reader(fd, self._on_lines)
            self._reader = (loop, fd)
            self.inbox.loop = loop
        else:
            self._notifier = _notifier_class()(self._bus, [_Listener(self, loop)], timeout=0.05,
                                                loop=loop)
        return self

    def _on_lines(self) -> None:
        """The SLCAN port is readable: its whole lines, parsed, into the inbox at once (a
        read that fails stops the reader and fails the inbox: LinkLost)."""
        import can

        from fo_firmware_host.link.slcan_reader import records_of

        try:
            lines = self._bus.read_lines()
        except (can.CanError, OSError) as exc:
            self._stop_reader()
            self.inbox.fail(exc)
            return
        records, other, bad = records_of(lines)
        self.error_frames += other
        self.stats.decode_errors += bad
        if records:
            assert self._reader is not None
            self.stats.bytes_rx += sum(len(r.data) for r in records)
            self.inbox.put_many(self._reader[0].time(), records)

    def _stop_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader[0].remove_reader(reader[1])

    def _check_reader(self) -> None:
        if self._bus is None:
            raise LinkLost(f"{self.url}: bus not open")
        notifier = self._notifier
        if notifier is None:  # slcan: its reader fails the inbox itself
            return
        if notifier.exception is not None and self.inbox.fault is None:
            self.inbox.fail(notifier.exception)
        for reader in notifier._readers:
            if hasattr(reader, "is_alive") and not reader.is_alive() and not notifier._stopped:
                self.inbox.fail(RuntimeError("python-can reader thread died"))

    async def recv(self, deadline: float) -> Received | None:
        self._check_reader()
        return await self.inbox.get(deadline)

    async def _send(self, records: Sequence[Record]) -> None:
        import can

        self._check_reader()
        if self.inbox.fault is not None and not len(self.inbox):
            raise LinkLost(f"{self.url}: link lost: {self.inbox.fault}")
        bus = self._bus
        batch = getattr(bus, "batch", contextlib.nullcontext)  # one write per call (slcan)
        try:
            with batch():
                for record in records:
                    data = record.data
                    fd = len(data) > 8
                    if fd:
                        data = data + bytes(bus_timing.fd_length(len(data)) - len(data))
                    msg = can.Message(arbitration_id=record.can_id, data=data,
                                      is_extended_id=False, is_fd=fd, bitrate_switch=fd)
                    bus.send(msg, timeout=self._send_timeout)
                    self.stats.frames_tx += 1
                    self.stats.bytes_tx += len(data)
        except can.CanOperationError as exc:
            self.stats.tx_errors += 1
            raise LinkTimeout(f"{self.url}: send failed: {exc}") from None
        except can.CanError as exc:
            self.stats.tx_errors += 1
            raise LinkLost(f"{self.url}: send failed: {exc}") from None

    async def close(self) -> None:
        self._stop_reader()
        notifier, self._notifier = self._notifier, None
        if notifier is not None:
            notifier.stop(timeout=0.5)
        bus, self._bus = self._bus, None
        if bus is not None:
            import can

            with contextlib.suppress(can.CanError, OSError):  # an adapter already unplugged
                bus.shutdown()
