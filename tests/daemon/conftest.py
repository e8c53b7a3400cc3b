"""Shared fixtures: a fake daemon handler and a small asyncio line client."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ApiError, ErrorCode
from fo_firmware_host.daemon.config import ApiSettings
from fo_firmware_host.daemon.server import ClientInfo
from fo_firmware_host.daemon.state import Event, State, TransitionRefused

WAIT_S = 5.0


class FakeHandler:
    """Records requests; goto/play/stream start a motion, disable ends it."""

    def __init__(self) -> None:
        self.requests: list[tuple[int, api.Request]] = []
        self.gone: list[int] = []
        self.active = False
        self.state = State.IDLE

    async def handle(self, client: ClientInfo, request: api.AnyRequest) -> Mapping[str, Any]:
        self.requests.append((client.id, request))
        if isinstance(request, api.Status):
            return {"state": self.state.value, "reason": "test"}
        if isinstance(request, api.Enable):
            if self.state is not State.IDLE:
                raise TransitionRefused(self.state, Event.ENABLE)
            self.state = State.ENABLED
            return {"state": "enabled"}
        if isinstance(request, api.Disable):
            self.active = False
            return {"state": "idle"}
        if isinstance(request, api.LoadTable):
            if request.table == "missing.fot":
                raise ApiError(ErrorCode.NOT_FOUND, "no table missing.fot", request.id)
            if request.table == "boom.fot":
                raise RuntimeError("disk on fire")
            return {"table": request.table, "entries": 3}
        if isinstance(request, (api.GotoShape, api.Play, api.StreamShapes)):
            self.active = True
            return {"duration_s": 1.0}
        return {}

    def motion_active(self) -> bool:
        return self.active

    def client_gone(self, client: ClientInfo) -> None:
        self.gone.append(client.id)


def rpc(method: Any, params: dict[str, Any] | None = None, id: Any = None) -> dict[str, Any]:
    """A JSON-RPC 2.0 request that wants a reply (``"id": null`` unless given)."""
    return {"jsonrpc": "2.0", "method": method, "params": params or {}, "id": id}


class LineClient:
    """An asyncio JSON-lines client with bounded waits."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.events: list[dict[str, Any]] = []

    @classmethod
    async def unix(cls, path: Path) -> LineClient:
        r, w = await asyncio.wait_for(asyncio.open_unix_connection(str(path)), WAIT_S)
        return cls(r, w)

    @classmethod
    async def tcp(cls, port: int) -> LineClient:
        r, w = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), WAIT_S)
        return cls(r, w)

    async def send_raw(self, data: bytes) -> None:
        self.writer.write(data)
        await self.writer.drain()

    async def send(self, obj: dict[str, Any]) -> None:
        await self.send_raw(json.dumps(obj).encode() + b"\n")

    async def read(self) -> dict[str, Any] | None:
        line = await asyncio.wait_for(self.reader.readline(), WAIT_S)
        return json.loads(line) if line else None

    async def reply(self) -> dict[str, Any]:
        while True:
            msg = await self.read()
            assert msg is not None, "connection closed before a reply"
            if "id" not in msg:  # a notification (event)
                self.events.append(msg)
                continue
            return msg

    async def call(self, obj: dict[str, Any]) -> dict[str, Any]:
        await self.send(obj)
        return await self.reply()

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(ConnectionError, TimeoutError):
            await asyncio.wait_for(self.writer.wait_closed(), WAIT_S)


@pytest.fixture
def handler() -> FakeHandler:
    return FakeHandler()


@pytest.fixture
def settings(tmp_path: Path) -> ApiSettings:
    return ApiSettings(socket=tmp_path / "run" / "fo.sock", client_queue=16)


LIMITS = api.RequestLimits.symmetric(0.436)
