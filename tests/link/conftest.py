"""Fixtures of the link tests: an emulated module in lockstep, a session on it."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import pytest

from fo_firmware_host.link.emu import EmuAdapter, open_emu
from fo_firmware_host.session import ModuleSession, make_command
from hil_mock.module import ModuleConfig, MotorModule
from protocol.link_url import EmuLink, parse_link


async def emu_session(url: str = "emu://", *, module: MotorModule | None = None,
                      connect: bool = True, require_all: bool = True,
                      **options: Any) -> ModuleSession:
    """A session on a lockstep emulated module (``module`` to prepare one first)."""
    spec = parse_link(url)
    assert isinstance(spec, EmuLink)
    link = await open_emu(spec, module=module)
    session = ModuleSession(link, **options)
    if connect:
        await session.connect(1.0, require_all=require_all)
    return session


def adapter(session: ModuleSession) -> EmuAdapter:
    """The emulator link under a session."""
    assert isinstance(session.link, EmuAdapter)
    return session.link


def module(config: ModuleConfig | None = None) -> MotorModule:
    """A fresh emulated module."""
    return MotorModule(config or ModuleConfig())


def hold(session: ModuleSession, amps: float = 0.05) -> list[Any]:
    """A small constant current on every axis of every usable board."""
    return [make_command(n, [amps] * (session.boards[n].axis_count or 4))
            for n in session.nodes()]


@pytest.fixture
async def session() -> AsyncIterator[ModuleSession]:
    s = await emu_session(boards=range(1, 7))
    yield s
    await s.close()


async def relax_watchdog(session: ModuleSession, ms: int = 1000) -> None:
    """Real-time tests on a shared machine: a long watchdog, so a host stall cannot fault."""
    for node in session.nodes():
        await session.write_param(node, "watchdog_timeout_ms", ms)
