"""The session over a python-can virtual bus served by the emulator (classic CAN and CAN FD)."""

from __future__ import annotations

import itertools

import pytest

from fo_firmware_host.errors import LinkLost, LinkTimeout
from fo_firmware_host.link import open_link
from fo_firmware_host.link.can_link import CanAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig
from hil_mock.server import EmulatorThread
from protocol.link_url import CanLink
from tests.link.conftest import hold, relax_watchdog

pytest.importorskip("can")
_channels = itertools.count()


def channel() -> str:
    return f"fo-test-{next(_channels)}"


@pytest.mark.parametrize("kind", [LinkKind.CLASSIC, LinkKind.FD])
async def test_session_over_a_virtual_bus(kind: LinkKind) -> None:
    fd = kind is LinkKind.FD
    with EmulatorThread(ModuleConfig(sync_hz=200, link=kind),
                        CanLink("virtual", channel(), fd=fd)) as emu:
        s = await ModuleSession.open(emu.url, boards=range(1, 7))
        try:
            assert s.classic is not fd
            await relax_watchdog(s)
            await s.start()
            await s.cycle()
            complete = slow = 0
            for _ in range(100):
                result = await s.cycle(hold(s))
                complete += result.complete
                slow += result.feedback.get(1) is not None and \
                    result.feedback[1].currents is not None
            assert complete >= 50
            assert slow >= (50 if fd else 4)
            assert not any(result.faults.values())
        finally:
            await s.close()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
async def test_dead_can_reader_is_a_link_fault() -> None:
    """python-can's Notifier can lose a reader error: here it must surface as LinkLost."""
    link = await open_link(f"can://virtual/{channel()}")
    assert isinstance(link, CanAdapter)
    link._bus.shutdown()  # the reader thread's next recv raises
    with pytest.raises(LinkLost):
        for _ in range(50):
            await link.recv(link.now() + 0.05)
    await link.close()


async def test_silent_bus_times_out() -> None:
    link = await open_link(f"can://virtual/{channel()}")
    s = ModuleSession(link, boards=[1])
    try:
        boards = await s.connect(0.2, require_all=False)
        assert boards[1].online is False
        with pytest.raises(LinkTimeout, match="no SYNC"):
            s.host_sync = False
            await s.next_feedback()
    finally:
        await s.close()
