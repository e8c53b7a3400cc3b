"""Host link layer: adapters for serial, CAN and the emulated module, opened by URL.

    link = await open_link("serial:///dev/ttyACM0")      # or can://virtual/fo, emu://
    await link.send([record]); item = await link.recv(link.now() + 0.01)

``Link`` (``link.base``) is the small abstract interface; ``serial_link``,
``can_link`` and ``emu`` are the thin async adapters over ``protocol``.
"""

from __future__ import annotations

from typing import Any

from fo_firmware_host.link.base import Histogram, Inbox, Link, LinkStats, Received
from protocol.link_url import CanLink, EmuLink, LinkSpec, SerialLink, parse_link


async def open_link(url_or_spec: str | LinkSpec, **emu_options: Any) -> Link:
    """Open the link a URL (or parsed spec) names; ``emu_options`` go to ``open_emu``."""
    spec = parse_link(url_or_spec) if isinstance(url_or_spec, str) else url_or_spec
    if isinstance(spec, SerialLink):
        from fo_firmware_host.link.serial_link import SerialAdapter

        return await SerialAdapter(spec).open()
    if isinstance(spec, CanLink):
        from fo_firmware_host.link.can_link import CanAdapter

        return await CanAdapter(spec).open()
    if isinstance(spec, EmuLink):
        from fo_firmware_host.link.emu import open_emu

        return await open_emu(spec, **emu_options)
    raise TypeError(f"not a link spec: {spec!r}")


__all__ = ["Histogram", "Inbox", "Link", "LinkStats", "Received", "open_link"]
