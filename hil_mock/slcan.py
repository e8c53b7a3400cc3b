"""An SLCAN (LAWICEL ASCII) USB-CAN adapter in front of the emulated bus, served on a pty.

The protocol CANable- and USBtin-class adapters speak (docs/link.md, "SLCAN
adapters"): the host writes ``\\r``-terminated ASCII commands to a serial port,
the adapter answers ``\\r`` (OK) or ``\\a`` (BELL, error) and writes every frame
it sees on the bus as one line.

How it works. :class:`SlcanAdapter` is the pure core (no I/O, no clock):
``feed(data)`` takes bytes from the host and returns ``(reply, frames)``,
the bytes to answer and the records to put on the bus; ``to_host(record, t)``
turns a frame the adapter saw on the bus into its ASCII line (nothing while
the channel is closed or set to another bit rate than the bus). The adapter
is a two-state machine, closed (set-up commands allowed) and open (frames
flow), like the LAWICEL CANUSB:

=========  ===========================  ======================================
command    closed                       open
=========  ===========================  ======================================
``Sn``     bit rate n (0..8: 10k..1M)   BELL
``sxxyy``  SJA1000 BTR0/BTR1, 8 MHz     BELL
``Yn``     data bit rate (1,2,4,5,8 M)  BELL
``O``/``L``  open (``L``: listen only)  BELL
``C``      OK                           close
``t/T``    BELL                         send a standard/extended frame: ``z``/``Z``
``r/R``    BELL                         remote frame: ``z``/``Z``
``d/D/b/B``  BELL                       CAN FD frame (``b``/``B``: bit-rate switch)
``V v N``  versions, serial number      (either state)
``F``      status flags, then cleared   (either state)
``Zn``     time stamps off/on (ms)      (either state)
=========  ===========================  ======================================

Extended and remote frames are acknowledged but not put on the emulated bus
(the module speaks 11-bit data frames only); they are counted. With a bit rate
other than the bus's the adapter sees only bit errors: it forwards nothing
either way and raises the bus-error and error-passive flags (``F``), as a
real controller on a mismatched bus does.

:class:`UsbPipe` models one direction of USB full-speed bulk transfer (a FIFO
at ``protocol.bus_timing.USB_FULL_SPEED_BYTES_S``): an ASCII line takes its
bytes' time on top of the CAN frame's. :func:`serve_slcan` is the thin pty
edge, beside ``hil_mock.server.serve_serial``: a client opens
``can://slcan/dev/pts/N`` with python-can's own ``slcan`` interface.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from hil_mock.bus import LinkKind
from hil_mock.module import MotorModule
from hil_mock.server import RealTimeDriver, SerialEdge, _wait, open_pty
from protocol import bus_timing
from protocol.ids import Record
from protocol.link_url import CanLink

OK, BELL = b"\r", b"\a"

#: LAWICEL ``Sn`` codes.
BITRATES = {0: 10_000, 1: 20_000, 2: 50_000, 3: 100_000, 4: 125_000, 5: 250_000,
            6: 500_000, 7: 750_000, 8: 1_000_000}
#: CANable 2.0 ``Yn`` data bit rates (python-can sends Y2 and Y5).
DATA_BITRATES = {1: 1_000_000, 2: 2_000_000, 4: 4_000_000, 5: 5_000_000, 8: 8_000_000}
#: the 16 CAN FD DLC codes -> data length.
FD_DLC_LENGTHS = bus_timing.FD_LENGTHS
#: the longest line a host can send ('B', 8 id digits, DLC, 64 bytes in hex).
MAX_LINE = 1 + 8 + 1 + 128

# status flags (``F``), LAWICEL bit numbers
FLAG_RX_FIFO_FULL = 0x01
FLAG_ERROR_WARNING = 0x04
FLAG_DATA_OVERRUN = 0x08
FLAG_ERROR_PASSIVE = 0x20
FLAG_BUS_ERROR = 0x80

_HEX = frozenset("0123456789abcdefABCDEF")


def btr_bitrate(btr0: int, btr1: int, clock: float = 8e6) -> int:
    """The bit rate of an SJA1000 BTR0/BTR1 pair (the ``s`` command).

    ``clock`` is the time-quantum clock before the prescaler: 8 MHz, the
    SJA1000's 16 MHz crystal halved, as python-can's ``BitTiming`` counts it.
    """
    brp = (btr0 & 0x3F) + 1
    tseg1 = (btr1 & 0x0F) + 1
    tseg2 = ((btr1 >> 4) & 0x07) + 1
    return round(clock / (brp * (1 + tseg1 + tseg2)))


def frame_line(record: Record, *, timestamp_ms: int | None = None) -> bytes:
    """The ASCII line of a standard data frame: ``t`` up to 8 bytes, else ``b`` (FD, BRS).

    An FD frame is padded with zeros to the next legal CAN FD length, as a
    controller pads it on the wire.
    """
    data = record.data
    if len(data) <= 8:
        head = f"t{record.can_id:03X}{len(data)}"
    else:
        length = bus_timing.fd_length(len(data))
        data = data + bytes(length - len(data))
        head = f"b{record.can_id:03X}{FD_DLC_LENGTHS.index(length):X}"
    tail = "" if timestamp_ms is None else f"{timestamp_ms % 60_000:04X}"
    return (head + data.hex().upper() + tail).encode() + OK


@dataclass(frozen=True)
class HostFrame:
    """A frame the host asked the adapter to send."""

    can_id: int
    data: bytes
    extended: bool = False
    remote: bool = False
    fd: bool = False


def parse_frame(line: str) -> HostFrame | None:
    """A ``t T r R d D b B`` transmit line as a frame, or None if it is malformed."""
    kind = line[:1]
    if kind not in ("t", "T", "r", "R", "d", "D", "b", "B"):
        return None
    extended = kind.isupper()
    id_digits = 8 if extended else 3
    head = line[1:1 + id_digits + 1]
    if len(head) != id_digits + 1 or not set(head) <= _HEX:
        return None
    can_id = int(head[:id_digits], 16)
    if can_id > (0x1FFFFFFF if extended else 0x7FF):
        return None
    code = int(head[id_digits], 16)
    fd = kind in ("d", "D", "b", "B")
    if fd:
        length = FD_DLC_LENGTHS[code]
    elif code > 8:
        return None
    else:
        length = code
    payload = line[2 + id_digits:]
    if kind in ("r", "R"):
        return HostFrame(can_id, bytes(length), extended, remote=True) if not payload else None
    if len(payload) != 2 * length or not set(payload) <= _HEX:
        return None
    return HostFrame(can_id, bytes.fromhex(payload), extended, fd=fd)


@dataclass
class SlcanStats:
    """What the adapter counted."""

    commands: int = 0
    errors: int = 0  # commands answered with BELL
    frames_to_bus: int = 0
    frames_to_host: int = 0
    not_forwarded: int = 0  # bus frames not sent on: channel closed or wrong bit rate
    foreign: int = 0  # extended or remote frames, acknowledged, not put on the bus
    unheard: int = 0  # frames the host sent while the bit rate was wrong
    overruns: int = 0  # lines dropped because the host did not read


class SlcanAdapter:
    """The pure adapter: host bytes in, replies and bus frames out; bus frames in, lines out."""

    def __init__(self, *, bus_bitrate: int = 1_000_000, bus_data_bitrate: int | None = None,
                 serial: str = "FO01", version: str = "1013", sw_version: str = "0100") -> None:
        self.bus_bitrate = bus_bitrate
        self.bus_data_bitrate = bus_data_bitrate  # None: a classic bus
        self.serial = serial
        self.version = version
        self.sw_version = sw_version
        self.bitrate: int | None = None
        self.data_bitrate = 5_000_000  # a CANable 2.0's default
        self.is_open = False
        self.listen_only = False
        self.timestamps = False
        self.flags = 0
        self.stats = SlcanStats()
        self._line = bytearray()
        self._overlong = False

    @property
    def on_bus(self) -> bool:
        """Open and set to the bus's bit rates: frames pass."""
        if not self.is_open or self.bitrate != self.bus_bitrate:
            return False
        return self.bus_data_bitrate is None or self.data_bitrate == self.bus_data_bitrate

    def feed(self, data: bytes) -> tuple[bytes, list[Record]]:
        """Bytes from the host -> (reply bytes, records to put on the bus)."""
        replies: list[bytes] = []
        frames: list[Record] = []
        for byte in data:
            if byte == 0x0D:
                if self._overlong:
                    self._overlong = False
                    self.stats.errors += 1
                    replies.append(BELL)
                else:
                    replies.append(self._command(self._line.decode("ascii", "replace"), frames))
                self._line.clear()
            elif byte == 0x0A:
                continue  # "\r\n" from a terminal
            elif len(self._line) >= MAX_LINE:
                self._overlong = True
                self._line.clear()
            elif not self._overlong:
                self._line.append(byte)
        return b"".join(replies), frames

    def to_host(self, record: Record, t: float) -> bytes:
        """The line for a frame seen on the bus at ``t`` (b"" when it does not pass)."""
        if not self.on_bus:
            self.stats.not_forwarded += 1
            return b""
        self.stats.frames_to_host += 1
        return frame_line(record, timestamp_ms=int(t * 1000) if self.timestamps else None)

    def overrun(self) -> None:
        """The host did not read: a line was dropped (data-overrun flag)."""
        self.stats.overruns += 1
        self.flags |= FLAG_DATA_OVERRUN | FLAG_RX_FIFO_FULL

    def _error(self) -> bytes:
        self.stats.errors += 1
        return BELL

    def _command(self, line: str, frames: list[Record]) -> bytes:
        self.stats.commands += 1
        cmd, arg = line[:1], line[1:]
        if cmd == "":
            return OK
        if cmd in "tTrRdDbB":
            return self._transmit(line, frames)
        if cmd == "V" and not arg:
            return f"V{self.version}".encode() + OK
        if cmd == "v" and not arg:
            return f"v{self.sw_version}".encode() + OK
        if cmd == "N" and not arg:
            return f"N{self.serial}".encode() + OK
        if cmd == "F" and not arg:
            flags, self.flags = self.flags, 0
            if self.is_open and not self.on_bus:
                self.flags = FLAG_BUS_ERROR | FLAG_ERROR_PASSIVE | FLAG_ERROR_WARNING
                flags |= self.flags
            return f"F{flags:02X}".encode() + OK
        if cmd == "Z" and arg in ("0", "1"):
            self.timestamps = arg == "1"
            return OK
        if cmd == "C" and not arg:
            self.is_open = self.listen_only = False
            return OK
        if self.is_open:  # the rest are set-up commands, refused while open
            return self._error()
        if cmd == "S" and len(arg) == 1 and arg.isdigit() and int(arg) in BITRATES:
            self.bitrate = BITRATES[int(arg)]
            return OK
        if cmd == "s" and len(arg) == 4 and set(arg) <= _HEX:
            self.bitrate = btr_bitrate(int(arg[:2], 16), int(arg[2:], 16))
            return OK
        if cmd == "Y" and len(arg) == 1 and arg.isdigit() and int(arg) in DATA_BITRATES:
            self.data_bitrate = DATA_BITRATES[int(arg)]
            return OK
        if cmd in ("O", "L") and not arg and self.bitrate is not None:
            self.is_open, self.listen_only = True, cmd == "L"
            return OK
        return self._error()

    def _transmit(self, line: str, frames: list[Record]) -> bytes:
        frame = parse_frame(line)
        if frame is None or not self.is_open or self.listen_only:
            return self._error()
        if frame.fd and self.bus_data_bitrate is None:
            return self._error()  # a classic bus: an FD frame would only draw error frames
        ack = b"Z\r" if frame.extended else b"z\r"
        if not self.on_bus:
            self.stats.unheard += 1  # never acknowledged on the bus
            self.flags |= FLAG_BUS_ERROR | FLAG_ERROR_PASSIVE
            return ack
        if frame.extended or frame.remote:
            self.stats.foreign += 1
            return ack
        self.stats.frames_to_bus += 1
        frames.append(Record(frame.can_id, frame.data))
        return ack


class UsbPipe:
    """One direction of USB full-speed bulk transfer: a FIFO of bytes at a fixed rate."""

    def __init__(self, bytes_s: float = bus_timing.USB_FULL_SPEED_BYTES_S) -> None:
        self.bytes_s = bytes_s
        self.free_at = 0.0

    def push(self, t: float, n: int) -> float:
        """``n`` bytes handed over at ``t``: when the last of them has arrived."""
        start = t if t > self.free_at else self.free_at
        self.free_at = start + n / self.bytes_s
        return self.free_at


class SlcanEdge(SerialEdge):
    """A pty master <-> an :class:`SlcanAdapter` <-> a module on a real-time driver.

    The pty plumbing (reader, bounded write queue) is the serial edge's; what
    crosses it is ASCII lines instead of COBS frames, each released once its
    USB transfer has ended.
    """

    #: bytes of lines waiting for a host that does not read before lines are dropped.
    PENDING_LIMIT = 16 * 1024

    def __init__(self, master_fd: int, module: MotorModule, *, clock: str = "timerfd",
                 serial: str = "FO01", idle: Callable[[], None] | None = None) -> None:
        cfg = module.config
        fd_bus = cfg.link is LinkKind.FD
        self.module = module
        self.adapter = SlcanAdapter(bus_bitrate=int(cfg.bitrate), serial=serial,
                                    bus_data_bitrate=int(cfg.data_bitrate) if fd_bus else None)
        self.up = UsbPipe()  # adapter -> host
        self.down = UsbPipe()  # host -> adapter
        self._lines: deque[tuple[float, bytes]] = deque()  # (end of USB transfer, line)
        self._timer: asyncio.TimerHandle | None = None
        super().__init__(master_fd,
                         lambda send: RealTimeDriver(module, send, clock=clock, idle=idle))

    def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
        super().stop()

    def _on_readable(self) -> None:
        data = self._read()
        if not data:
            return
        was_open = self.adapter.is_open
        reply, frames = self.adapter.feed(data)
        if was_open and not self.adapter.is_open:  # closed: lines in flight are gone
            self._lines.clear()
            self._pending.clear()
        arrived = self.down.push(self.driver.now(), len(data))  # the bytes cross USB first
        if frames:
            self.driver.pump()  # the module at now, so a frame can be queued at ``arrived``
            for record in frames:
                self.module.receive(record, arrived)
            self.driver.pump()
        if reply:
            self._lines.append((self.up.push(arrived, len(reply)), reply))
            self._release()

    def send(self, frames: list[tuple[float, Record]]) -> None:
        """The frames the adapter saw on the bus, as lines to the host."""
        adapter, up, lines = self.adapter, self.up, self._lines
        for t, record in frames:
            line = adapter.to_host(record, t)
            if line:
                lines.append((up.push(t, len(line)), line))
        self._release()

    def _on_timer(self) -> None:
        self._timer = None
        self._release()

    def _release(self) -> None:
        """Write the lines whose USB transfer has ended; wake for the next one."""
        now = self.driver.now()
        lines = self._lines
        out = []
        while lines and lines[0][0] <= now:
            out.append(lines.popleft()[1])
        if out:
            dropped = self.dropped_bytes
            self._queue(b"".join(out))
            if self.dropped_bytes != dropped:
                self.adapter.overrun()
        if lines and self._timer is None and self._loop is not None:
            self._timer = self._loop.call_at(self._loop.time() + lines[0][0] - now,
                                             self._on_timer)


def slcan_url(path: str, module: MotorModule) -> str:
    """The link URL a host opens to reach the adapter on ``path`` (``/dev/pts/N``)."""
    cfg = module.config
    fd = cfg.link is LinkKind.FD
    return CanLink("slcan", path.lstrip("/"), int(cfg.bitrate), fd, int(cfg.data_bitrate)).url()


async def serve_slcan(module: MotorModule, *, stop: asyncio.Event,
                      on_ready: Callable[[str], None] | None = None, clock: str = "timerfd",
                      duration: float | None = None,
                      pty: tuple[int, int, str] | None = None,
                      idle: Callable[[], None] | None = None,
                      on_driver: Callable[[RealTimeDriver], None] | None = None) -> SlcanEdge:
    """Serve ``module``'s CAN bus as an SLCAN adapter on a new pty until ``stop`` is set;
    ``on_driver`` gets the driver once it runs."""
    if module.config.link is LinkKind.SERIAL:  # a caller's mistake: fo emulate never does it
        raise ValueError("an SLCAN adapter needs a CAN module (link classic or fd)")
    master, slave, path = pty or open_pty()
    edge = SlcanEdge(master, module, clock=clock, serial=f"{module.config.seed % 0x10000:04X}",
                     idle=idle)
    edge.start(asyncio.get_running_loop())
    try:
        if on_driver is not None:
            on_driver(edge.driver)
        if on_ready is not None:
            on_ready(slcan_url(path, module))
        await _wait(stop, duration, lambda: None)
    finally:
        edge.stop()
        if pty is None:
            with contextlib.suppress(OSError):
                os.close(master)
            with contextlib.suppress(OSError):
                os.close(slave)
    return edge
