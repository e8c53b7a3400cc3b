"""The ``emu://`` link: the emulated motor module, built inside the host's process.

Boundary exception: this is the one host module that imports ``hil_mock``
(lazily, inside :func:`open_emu`), because ``emu://`` means "the emulated
module in this process". Nothing else in ``fo_firmware_host`` may.

How it works. Two clocks:

* **lockstep** (default): the module's simulated time moves only while the
  host waits. ``recv(deadline)`` advances the module to its next event (SYNC,
  frame delivery, scheduled action) until a frame reaches the host or the
  deadline is reached; ``now()`` is simulated time. Host computation takes
  no simulated time, so tests are fast and deterministic.
* **real time** (``realtime=1``): ``hil_mock.server.RealTimeDriver`` (a
  timerfd) advances the module against CLOCK_MONOTONIC; ``now()`` is module
  time (the event loop's clock minus the start offset).

Link kind from the URL: ``fd=1`` is CAN FD, ``bitrate=N`` alone classic CAN
at N bit/s, neither the serial bridge. On the serial kind every record is
really framed (``protocol.framing``) both ways and deframed on the other
side, so ``byte_filter`` (fault injection at the byte level: corrupt, drop)
exercises the same deframer as a real port. ``faults=SPEC`` installs a
``hil_mock.faults.FaultInjector`` (on the serial kind with its byte edge, so
corruption flips bits of the real frames this adapter deframes).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from fo_firmware_host.errors import LinkLost
from fo_firmware_host.link.base import Link, Received
from protocol import framing
from protocol.errors import LinkURLError
from protocol.ids import Record
from protocol.link_url import EmuLink
from protocol.schema import CLASSIC_SYNC_HZ

if TYPE_CHECKING:
    from hil_mock.faults import FaultInjector
    from hil_mock.module import MotorModule

#: byte-level fault hook on the serial kind: (frame bytes, hil_mock.bus.Direction) -> bytes.
ByteFilter = Callable[[bytes, Any], bytes]


class EmuAdapter(Link):
    """A link to an in-process :class:`hil_mock.module.MotorModule`."""

    def __init__(self, module: MotorModule, *, realtime: bool = False,
                 byte_filter: ByteFilter | None = None, url: str = "emu://") -> None:
        super().__init__()
        from hil_mock.bus import Direction, LinkKind

        self._up, self._down = Direction.TO_HOST, Direction.TO_MODULE
        self.module = module
        self.injector: FaultInjector | None = None
        self.url = url
        self.realtime = realtime
        self.lockstep = not realtime
        self.classic = module.config.link is LinkKind.CLASSIC
        self._framed = module.config.link is LinkKind.SERIAL
        self.byte_filter = byte_filter
        self._host_rx = framing.Deframer()
        self._module_rx = framing.Deframer()
        self.stats.deframer.append(self._host_rx.stats)
        #: the module side's deframer counters (host -> module direction).
        self.module_framing = self._module_rx.stats
        self._seq_up = 0
        self._seq_down = 0
        self._closed = False
        self._driver: Any = None
        if realtime:
            from hil_mock.server import RealTimeDriver

            self._driver = RealTimeDriver(module, self._deliver_now)
            self._driver.start(asyncio.get_running_loop())

    # ------------------------------------------------------------ clock
    def now(self) -> float:
        if self._driver is not None:
            return float(self._driver.now())
        return self.module.t

    # ------------------------------------------------------------ module -> host
    def _deliver(self, frames: list[tuple[float, Record]]) -> None:
        inbox = self.inbox
        for when, record in frames:
            if not self._framed:
                inbox.put(when, record)
                continue
            data = framing.encode_frame(record, self._seq_up)
            self._seq_up = (self._seq_up + 1) & 0xFF
            if self.byte_filter is not None:
                data = self.byte_filter(data, self._up)
            self.stats.bytes_rx += len(data)
            for rec in self._host_rx.feed(data):
                inbox.put(when, rec)

    def _deliver_now(self, frames: list[tuple[float, Record]]) -> None:
        now = self.now()  # real time: stamp frames with when the host could first see them
        self._deliver([(now, record) for _, record in frames])

    def _step_to(self, t: float) -> None:
        self._deliver(self.module.advance(t))

    async def recv(self, deadline: float) -> Received | None:
        if self._closed:
            raise LinkLost(f"{self.url}: link closed")
        if self._driver is not None:
            loop = asyncio.get_running_loop()
            return await self.inbox.get(deadline - self.now() + loop.time())
        inbox, module = self.inbox, self.module
        while True:
            item = inbox.pop()
            if item is not None:
                return item
            wake = module.next_wakeup()
            if wake > deadline:
                if deadline > module.t:
                    self._step_to(deadline)
                return inbox.pop()
            self._step_to(max(wake, module.t))

    # ------------------------------------------------------------ host -> module
    async def _send(self, records: Sequence[Record]) -> None:
        if self._closed:
            raise LinkLost(f"{self.url}: link closed")
        now = self.now()
        module = self.module
        arrived: list[Record] = []
        for record in records:
            self.stats.frames_tx += 1
            if not self._framed:
                arrived.append(record)
                continue
            data = framing.encode_frame(record, self._seq_down)
            self._seq_down = (self._seq_down + 1) & 0xFF
            self.stats.bytes_tx += len(data)
            if self.byte_filter is not None:
                data = self.byte_filter(data, self._down)
            arrived += self._module_rx.feed(data)
        if self._driver is not None:
            self._driver.receive(arrived)
        else:
            for rec in arrived:
                module.receive(rec, now)

    async def close(self) -> None:
        self._closed = True
        if self._driver is not None:
            self._driver.stop()
            self._driver = None


def module_config(spec: EmuLink) -> Any:
    """The ``hil_mock.module.ModuleConfig`` an ``emu://`` URL describes."""
    from hil_mock.bus import LinkKind
    from hil_mock.module import ModuleConfig

    opts = dict(spec.options)
    try:
        fd = opts.get("fd", "0").lower() in ("1", "true", "yes")
        bitrate = float(opts["bitrate"]) if "bitrate" in opts else None
    except ValueError as exc:
        raise LinkURLError(f"link {spec.url()!r}: {exc}") from None
    named = opts.get("link")
    if named is not None:
        if named not in ("serial", "classic", "fd"):
            raise LinkURLError(f"link {spec.url()!r}: link={named!r} is not serial, classic or fd")
        kind = LinkKind(named)
    else:  # older URLs: fd=1 means CAN FD, a bitrate alone classic CAN
        kind = LinkKind.FD if fd else LinkKind.CLASSIC if bitrate else LinkKind.SERIAL
    # classic CAN cannot carry 1 kHz for 24 axes (docs/link.md, "Bus budget")
    default_hz = CLASSIC_SYNC_HZ if kind is LinkKind.CLASSIC else 1000.0
    try:
        sync_hz = float(opts["sync_hz"]) if "sync_hz" in opts else default_hz
    except ValueError as exc:
        raise LinkURLError(f"link {spec.url()!r}: {exc}") from None
    if sync_hz < 0:
        raise LinkURLError(f"link {spec.url()!r}: sync_hz must be >= 0")
    return ModuleConfig(boards=spec.boards, axes=spec.axes, seed=spec.seed, sync_hz=sync_hz,
                        link=kind, bitrate=bitrate or 1e6, plant_file=opts.get("plant"))


async def open_emu(spec: EmuLink, *, module: MotorModule | None = None,
                   byte_filter: ByteFilter | None = None,
                   realtime: bool | None = None) -> EmuAdapter:
    """Build the emulated module an ``emu://`` URL describes (or use ``module``) and link it."""
    from hil_mock.module import MotorModule

    if module is None:
        module = MotorModule(module_config(spec))
    if realtime is None:
        realtime = spec.options.get("realtime", "0").lower() in ("1", "true", "yes")
    adapter = EmuAdapter(module, realtime=realtime, byte_filter=byte_filter, url=spec.url())
    faults = spec.options.get("faults")
    if faults:
        from hil_mock.faults import FaultInjector

        adapter.injector = injector = FaultInjector(module, faults)
        if adapter._framed and byte_filter is None:
            adapter.byte_filter = injector.attach_byte_edge()
    return adapter
