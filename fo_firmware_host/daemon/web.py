"""The web server: the live page and the WebSocket API at ``/ws`` (aiohttp, on the daemon's loop).

How it works: one aiohttp application on the daemon's own asyncio loop. A
WebSocket connection is one more API client of the same
:class:`~fo_firmware_host.daemon.server.ApiServer`: each text frame is one
JSON-RPC message handed to :meth:`ApiServer.serve_message`, so requests,
replies, error codes, motion ownership, rate limits and subscriptions are
exactly those of the Unix socket (docs/daemon.md). What differs is the
transport only:

- a frame is a message (no newlines); a binary frame gets ``malformed``; a
  frame over :data:`~fo_firmware_host.daemon.api.MAX_LINE` bytes closes the
  connection (WebSocket close code 1009);
- a client that stops reading is dropped, not waited for: when its bounded
  reply queue (``[web] client_queue``) is full, or its transport holds more
  than :data:`~fo_firmware_host.daemon.server.SEND_BUFFER_LIMIT` unsent bytes
  when a telemetry event is due, the connection is aborted;
- telemetry events are written to the transport as ready-made text frames
  (:func:`ws_text_frame`, built once per event for every WebSocket
  subscriber; the server's fan-out, :mod:`.server`), beside aiohttp's own
  writes: each is one whole-frame ``transport.write``, so they never interleave;
- authentication: on a loopback listener without a token every client is
  trusted like a Unix-socket client; with a token, the client gives it as
  ``/ws?token=...`` or sends ``auth`` first (like the TCP listener).

``GET /`` serves the page (``static/index.html``) and ``/static/...`` its
files, all inside the package: nothing is fetched from elsewhere.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import struct
from pathlib import Path
from typing import Final

from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.api import ErrorCode
from fo_firmware_host.daemon.config import WebSettings
from fo_firmware_host.daemon.server import CLOSE_TIMEOUT_S, ApiServer, ApiServerError, Connection
from fo_firmware_host.extras import requires_extra

with requires_extra("web"):
    from aiohttp import WSMsgType, web

log = logging.getLogger("fo.daemon.web")

STATIC_DIR: Final = Path(__file__).with_name("static")
MAX_WEB_CLIENTS: Final = 256
"""WebSocket clients served at once (beyond: the reserved e-stop slots, as on the socket)."""


def ws_text_frame(payload: bytes) -> bytes:
    """One unmasked, final WebSocket text frame (RFC 6455 section 5.2: server to client)."""
    n = len(payload)
    if n < 126:
        header = struct.pack("!BB", 0x81, n)
    elif n < 1 << 16:
        header = struct.pack("!BBH", 0x81, 126, n)
    else:
        header = struct.pack("!BBQ", 0x81, 127, n)
    return header + payload


class _Frames:
    """A WebSocket's transport as the fan-out writes to it: closed once aiohttp closes the
    WebSocket (no data frame may follow the close frame)."""

    def __init__(self, ws: web.WebSocketResponse, transport: asyncio.Transport) -> None:
        self.ws, self.transport = ws, transport

    def write(self, data: bytes) -> None:
        self.transport.write(data)

    def is_closing(self) -> bool:
        return self.ws.closed or self.transport.is_closing()

    def get_write_buffer_size(self) -> int:
        return self.transport.get_write_buffer_size()


class WebServer:
    """The HTTP listener: the page, its static files and ``/ws`` for :class:`ApiServer`."""

    def __init__(self, api_server: ApiServer, settings: WebSettings,
                 static_dir: Path = STATIC_DIR) -> None:
        if (why := settings.check()) is not None:
            raise ApiServerError(f"web: {why}")
        self.api = api_server
        self.settings = settings
        self.static_dir = static_dir
        self.port: int | None = None
        """The port actually bound (port 0 picks one)."""
        self._runner: web.AppRunner | None = None
        self._sockets: dict[int, web.WebSocketResponse] = {}
        if settings.token:
            api_server.tokens["ws"] = settings.token

    @property
    def url(self) -> str:
        host = f"[{self.settings.host}]" if ":" in self.settings.host else self.settings.host
        return f"http://{host}:{self.port}/"

    async def start(self) -> None:
        """Bind the listener and serve."""
        app = web.Application()
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/", self._index)
        if self.static_dir.is_dir():
            app.router.add_static("/static/", self.static_dir, follow_symlinks=False)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(runner, self.settings.host, self.settings.port)
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            raise ApiServerError(f"web {self.settings.host}:{self.settings.port}: "
                                 f"{exc.strerror or exc}") from None
        self._runner = runner
        self.port = runner.addresses[0][1] if runner.addresses else self.settings.port
        log.info("web page and WebSocket API on %s%s", self.url,
                 "" if self.settings.loopback else " (token required)")

    async def close(self) -> None:
        """Close every WebSocket (1001 going away), then the listener."""
        for ws in list(self._sockets.values()):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(code=1001, message=b"daemon stopping"),
                                       CLOSE_TIMEOUT_S)
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def __aenter__(self) -> WebServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ handlers

    async def _index(self, request: web.Request) -> web.StreamResponse:
        page = self.static_dir / "index.html"
        if not page.is_file():
            raise web.HTTPNotFound(text="this install has no web page; the API is at /ws\n")
        return web.FileResponse(page, headers={"Cache-Control": "no-cache"})

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        ws = web.WebSocketResponse(max_msg_size=api.MAX_LINE, compress=False)
        await ws.prepare(request)
        transport = request.transport
        token = self.settings.token
        given = request.query.get("token", "")
        authed = not token or hmac.compare_digest(given.encode(), token.encode())

        def drop() -> None:
            if transport is not None:
                transport.abort()

        client = self.api.new_client("ws", str(request.remote), authed=authed,
                                     queue_len=self.settings.client_queue,
                                     events=None if transport is None else _Frames(ws, transport),
                                     frame=ws_text_frame, drop_when_full=drop)
        task = asyncio.current_task()
        if task is not None:
            self.api.track(task)
        if self.api.full(("ws",), MAX_WEB_CLIENTS):
            reply = await self.api.estop_slot(client, lambda: self._next_text(ws))
            with contextlib.suppress(ConnectionError, RuntimeError):
                await ws.send_str(api.encode_text(reply))
            await ws.close()
            return ws
        self._sockets[client.info.id] = ws
        self.api.attach(client)
        sender = asyncio.create_task(self._send(client, ws))
        try:
            async for msg in ws:
                if msg.type is WSMsgType.TEXT:
                    if not await self.api.serve_message(client, msg.data):
                        break
                elif msg.type is WSMsgType.BINARY:
                    await client.put(api.encode_text(api.error_reply(
                        None, ErrorCode.MALFORMED, "binary frame: send JSON as text")))
                else:
                    break
        except (ConnectionError, asyncio.CancelledError):
            pass
        finally:
            self._sockets.pop(client.info.id, None)
            self.api.detach(client)
            try:
                await asyncio.wait_for(sender, CLOSE_TIMEOUT_S)
            except (TimeoutError, asyncio.CancelledError, ConnectionError):
                sender.cancel()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(ws.close(), CLOSE_TIMEOUT_S)
        return ws

    @staticmethod
    async def _next_text(ws: web.WebSocketResponse) -> str:
        msg = await ws.receive()
        return msg.data if msg.type is WSMsgType.TEXT else ""

    @staticmethod
    async def _send(client: Connection, ws: web.WebSocketResponse) -> None:
        while True:
            message = await client.queue.get()
            if message is None:
                return
            try:
                await ws.send_str(message)
            except (ConnectionError, RuntimeError):
                return


__all__ = ["MAX_WEB_CLIENTS", "STATIC_DIR", "WebServer", "ws_text_frame"]
