"""A running Daemon on the lockstep emulated module, for the service tests (bounded waits)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

from fo_firmware_host.daemon.config import DaemonConfig
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.emulated import daemon_config
from tests.daemon.conftest import LineClient, rpc

SEED = 1
WAIT_S = 20.0


async def wait_until(pred: Callable[[], Any], timeout: float = WAIT_S, what: str = "") -> Any:
    """Poll ``pred`` (wall clock bounded) while the daemon's task runs."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what or pred}")


async def sim_sleep(daemon: Daemon, seconds: float, timeout: float = WAIT_S) -> None:
    """Wait ``seconds`` of the daemon's (simulated) clock."""
    t0 = daemon.now
    await wait_until(lambda: daemon.now >= t0 + seconds, timeout, f"{seconds} s of loop time")


@contextlib.asynccontextmanager
async def running(tmp: Path, *, link: str = f"emu://?seed={SEED}", shape_hz: float = 0.0,
                  online_correction: bool = False, cfg: DaemonConfig | None = None,
                  **changes: Any) -> AsyncIterator[tuple[Daemon, LineClient]]:
    """A Daemon in idle and a connected API client; stopped (bounded) on exit."""
    config = cfg or daemon_config(tmp, link, **changes)
    daemon = Daemon(config, shape_hz=shape_hz, online_correction=online_correction)
    task = asyncio.create_task(daemon.run())
    client: LineClient | None = None
    try:
        await asyncio.wait_for(daemon.ready.wait(), WAIT_S)
        await wait_until(lambda: daemon.sm.state.value != "connecting" or task.done(),
                         what="connected")
        if task.done():
            task.result()
        client = await LineClient.unix(config.api.socket)
        yield daemon, client
    finally:
        if client is not None:
            await client.close()
        daemon.request_stop()
        await asyncio.wait_for(task, WAIT_S)


async def ok(client: LineClient, op: str, **params: Any) -> dict[str, Any]:
    reply = await client.call(rpc(op, params))
    assert "result" in reply, reply
    return reply["result"]


async def error(client: LineClient, op: str, **params: Any) -> str:
    reply = await client.call(rpc(op, params))
    assert "error" in reply, reply
    return str(reply["error"]["data"]["code"])
