"""The WebSocket API at /ws: the socket's replies, codes and ownership; slow clients dropped."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from fo_firmware_host.daemon.config import ApiSettings, WebSettings, parse_config
from fo_firmware_host.daemon.server import (
    FANOUT_CHUNK,
    SEND_BUFFER_LIMIT,
    ApiServer,
    ApiServerError,
)
from protocol.errors import FileFormatError
from tests.daemon.conftest import LIMITS, WAIT_S, FakeHandler, LineClient, rpc

aiohttp = pytest.importorskip("aiohttp", reason="the web extra (aiohttp) is not installed")
from fo_firmware_host.daemon.web import WebServer  # noqa: E402

TOKEN = "0123456789abcdef-web"


class WsClient:
    """An aiohttp WebSocket client with bounded waits."""

    def __init__(self, session: aiohttp.ClientSession, ws: aiohttp.ClientWebSocketResponse
                 ) -> None:
        self.session, self.ws = session, ws
        self.events: list[dict[str, Any]] = []

    @classmethod
    async def connect(cls, url: str) -> WsClient:
        session = aiohttp.ClientSession()
        try:
            ws = await asyncio.wait_for(session.ws_connect(url), WAIT_S)
        except BaseException:
            await session.close()
            raise
        return cls(session, ws)

    async def send_raw(self, text: str) -> None:
        await self.ws.send_str(text)

    async def read(self) -> dict[str, Any] | None:
        msg = await asyncio.wait_for(self.ws.receive(), WAIT_S)
        if msg.type is not aiohttp.WSMsgType.TEXT:
            return None
        obj: dict[str, Any] = json.loads(msg.data)
        return obj

    async def reply(self) -> dict[str, Any]:
        while True:
            msg = await self.read()
            assert msg is not None, "connection closed before a reply"
            if "id" not in msg:
                self.events.append(msg)
                continue
            return msg

    async def call(self, obj: dict[str, Any]) -> dict[str, Any]:
        await self.send_raw(json.dumps(obj))
        return await self.reply()

    async def close(self) -> None:
        await self.ws.close()
        await self.session.close()


@pytest.fixture
async def servers(handler: FakeHandler, settings: ApiSettings
                  ) -> AsyncIterator[tuple[ApiServer, WebServer]]:
    async with ApiServer(handler, settings, LIMITS) as api_server, \
            WebServer(api_server, WebSettings(port=0, client_queue=4)) as web:
        yield api_server, web


def ws_url(web: WebServer, query: str = "") -> str:
    return f"ws://127.0.0.1:{web.port}/ws{query}"


BAD = [
    "{not json",
    '{"jsonrpc": "2.0", "method": "status", "method": "estop", "id": 1}',
    '{"jsonrpc": "2.0", "method": "set-gains", "id": 2, "params": {"kp": NaN}}',
    json.dumps({"method": "status", "id": 3}),
    json.dumps(rpc("fly", id=4)),
    json.dumps(rpc("goto-shape", {"angles": [0.0] * 23 + [0.5]}, id=5)),
    json.dumps(rpc("goto-shape", {"shape": "a", "entry": 1}, id=6)),
    json.dumps(rpc("play", {"shapes": []}, id=7)),
    json.dumps(rpc("subscribe", {"rate_hz": 101}, id=8)),
    json.dumps(rpc("load-table", {"table": "missing.fot"}, id=9)),
    json.dumps(rpc("load-table", {"table": "boom.fot"}, id=10)),
]


async def test_bad_requests_get_the_sockets_coded_errors(
    servers: tuple[ApiServer, WebServer], settings: ApiSettings
) -> None:
    _, web = servers
    sock = await LineClient.unix(settings.socket)
    ws = await WsClient.connect(ws_url(web))
    try:
        for text in BAD:
            await sock.send_raw(text.encode() + b"\n")
            on_socket = await sock.reply()
            await ws.send_raw(text)
            on_ws = await ws.reply()
            assert "error" in on_ws, text
            assert on_ws == on_socket, text  # id, JSON-RPC code, our code and message
        await ws.send_raw("x" * 10)  # after all that the connection still serves
        assert (await ws.reply())["error"]["data"]["code"] == "malformed"
        assert (await ws.call(rpc("status", id=11)))["result"]["state"] == "idle"
    finally:
        await ws.close()
        await sock.close()


async def test_binary_and_oversized_frames(servers: tuple[ApiServer, WebServer]) -> None:
    _, web = servers
    ws = await WsClient.connect(ws_url(web))
    try:
        await ws.ws.send_bytes(b'{"jsonrpc": "2.0"}')
        assert (await ws.reply())["error"]["data"]["code"] == "malformed"
        await ws.send_raw("x" * 70_000)  # over MAX_LINE: closed (1009, message too big)
        assert await ws.read() is None
        assert ws.ws.close_code == 1009
    finally:
        await ws.close()


async def test_motion_ownership_is_shared_with_the_socket(
    servers: tuple[ApiServer, WebServer], settings: ApiSettings, handler: FakeHandler
) -> None:
    api_server, web = servers
    sock = await LineClient.unix(settings.socket)
    ws = await WsClient.connect(ws_url(web))
    try:
        assert "result" in await sock.call(rpc("goto-shape", {"shape": "bowl"}, id=1))
        r = await ws.call(rpc("stream-shapes", {"shape": "dome"}, id=1))
        assert r["error"]["data"]["code"] == "busy"
        r = await ws.call(rpc("stream-shapes", {"shape": "dome", "takeover": True}, id=2))
        assert "result" in r
        owner = api_server.ownership.owner
        assert owner is not None and api_server.clients[owner].info.transport == "ws"
        event = await sock.read()
        assert event == {"jsonrpc": "2.0", "method": "motion-taken-over",
                         "params": {"by": owner}}
        assert "result" in await ws.call(rpc("estop", id=3))  # never owned
        status = await ws.call(rpc("status", id=4))
        assert status["result"]["api"]["clients"] == 2
    finally:
        await ws.close()
        await sock.close()
    await asyncio.wait_for(_until(lambda: api_server.ownership.owner is None), WAIT_S)


async def _until(cond: Any) -> None:
    while not cond():
        await asyncio.sleep(0.01)


async def test_subscription_at_a_chosen_rate(servers: tuple[ApiServer, WebServer]) -> None:
    api_server, web = servers
    ws = await WsClient.connect(ws_url(web))
    try:
        r = await ws.call(rpc("subscribe", {"rate_hz": 50}, id=1))
        assert r["result"] == {"subscribed": True, "rate_hz": 50.0}
        sent = 0
        for i in range(200):  # 1 kHz loop for 0.2 s: 10 events at 50 Hz
            sent += api_server.publish(i * 0.001, lambda: {"state": "idle"})
            await asyncio.sleep(0.001)  # the loop's slack between cycles: the sender runs
        assert sent == 10
        events = [await ws.read() for _ in range(10)]
        assert [e["params"]["seq"] for e in events if e and e["method"] == "telemetry"] == list(
            range(1, 11))
        # the fan-out frames events itself: every length encoding reaches the client intact
        for i, n in enumerate((100, 1_000, 70_000)):
            assert api_server.publish(1.0 + i, lambda n=n: {"blob": "x" * n}) == 1
            event = await ws.read()
            assert event and event["params"]["seq"] == 11 + i
            assert event["params"]["data"]["blob"] == "x" * n
    finally:
        await ws.close()


async def test_one_event_per_rate_tick_for_every_subscriber_after_the_cycle(
    servers: tuple[ApiServer, WebServer], settings: ApiSettings
) -> None:
    """The loop's per-cycle call does nothing per subscriber; the event is built once and the
    same bytes reach socket and WebSocket subscribers alike, after the loop's turn."""
    api_server, web = servers
    n = FANOUT_CHUNK + 8  # more than one turn's writes
    socks = [await LineClient.unix(settings.socket) for _ in range(n // 2)]
    wss = [await WsClient.connect(ws_url(web)) for _ in range(n - n // 2)]
    builds = 0

    def build() -> dict[str, object]:
        nonlocal builds
        builds += 1
        return {"state": "enabled", "cycle": builds}

    try:
        for c in [*socks, *wss]:
            assert "result" in await c.call(rpc("subscribe", {"rate_hz": 20}, id=1))
        assert api_server.subscribers == n
        assert api_server.publish_soon(0.0, build)  # due: scheduled, not done in the cycle
        assert builds == 0
        for i in range(1, 50):  # the next 49 cycles of a 1 kHz loop: not due, nothing done
            assert not api_server.publish_soon(i * 0.001, build)
        await asyncio.sleep(0.05)
        assert builds == 1
        texts = [await asyncio.wait_for(s.reader.readline(), WAIT_S) for s in socks]
        frames = [await asyncio.wait_for(w.ws.receive(), WAIT_S) for w in wss]
        assert len(set(texts)) == 1 and {f.data.encode() + b"\n" for f in frames} == set(texts)
        assert json.loads(texts[0])["params"] == {"seq": 1, "data": {"state": "enabled",
                                                                     "cycle": 1}}
        assert api_server.publish_soon(0.05, build)  # the next tick of the 20 Hz grid
    finally:
        for c in [*socks, *wss]:
            await c.close()


async def test_a_client_that_stops_reading_is_dropped(
    servers: tuple[ApiServer, WebServer]
) -> None:
    api_server, web = servers
    slow = await WsClient.connect(ws_url(web))
    fast = await WsClient.connect(ws_url(web))
    try:
        for c in (slow, fast):
            assert "result" in await c.call(rpc("subscribe", {"rate_hz": 100}, id=1))
        assert len(api_server.clients) == 2
        big = {"blob": "x" * 20_000}

        async def drain() -> None:
            while (await fast.ws.receive()).type is aiohttp.WSMsgType.TEXT:
                pass

        reader = asyncio.create_task(drain())
        # the slow client never reads: the socket buffers fill, then its queue (4), then it goes
        for i in range(3000):
            api_server.publish(i * 0.01, lambda: big)
            for c in api_server.clients.values():  # bounded while it lasts
                assert c.transport is not None
                assert c.transport.get_write_buffer_size() <= SEND_BUFFER_LIMIT + 25_000
            await asyncio.sleep(0.001)
            if len(api_server.clients) < 2:
                break
        reader.cancel()
        assert len(api_server.clients) == 1, "the slow client was buffered, not dropped"
        assert api_server.telemetry_dropped > 0
        assert "result" in await fast.call(rpc("status", id=2))  # the other one is fine
    finally:
        await slow.close()
        await fast.close()


async def test_token_when_not_loopback_and_over_the_query(
    handler: FakeHandler, settings: ApiSettings
) -> None:
    with pytest.raises(ApiServerError, match="needs a token"):
        WebServer(ApiServer(handler, settings, LIMITS), WebSettings(host="0.0.0.0", port=0))
    async with ApiServer(handler, settings, LIMITS) as api_server, \
            WebServer(api_server, WebSettings(port=0, token=TOKEN)) as web:
        c = await WsClient.connect(ws_url(web))
        r = await c.call(rpc("status", id=1))
        assert r["error"]["data"]["code"] == "unauthorized"
        assert "result" in await c.call(rpc("auth", {"token": TOKEN}, id=2))
        assert "result" in await c.call(rpc("status", id=3))
        await c.close()
        c = await WsClient.connect(ws_url(web, f"?token={TOKEN}"))
        assert "result" in await c.call(rpc("status", id=1))
        await c.close()
        c = await WsClient.connect(ws_url(web, "?token=wrong-wrong-wrong"))
        r = await c.call(rpc("auth", {"token": "wrong-wrong-wrong"}, id=1))
        assert r["error"]["data"]["code"] == "unauthorized"
        assert await c.read() is None  # a wrong token closes the connection
        await c.close()


def test_web_config() -> None:
    cfg = parse_config({"web": {"listen": "[::1]:9000"}}, "d.toml", Path("/tmp"))
    assert cfg.web == WebSettings(host="::1", port=9000)
    assert parse_config({}, "d.toml").web is None  # off by default
    with pytest.raises(FileFormatError, match=r"d.toml: web.listen: .*not a loopback"):
        parse_config({"web": {"listen": "0.0.0.0:8080"}}, "d.toml")
    with pytest.raises(FileFormatError, match=r"web.listen: 'nohost' is not HOST:PORT"):
        parse_config({"web": {"listen": "nohost"}}, "d.toml")
    cfg = parse_config({"web": {"listen": "0.0.0.0:8080", "token": TOKEN}}, "d.toml")
    assert cfg.web is not None and not cfg.web.loopback and TOKEN not in repr(cfg)


async def test_streaming_targets_at_100_hz_to_the_daemon(tmp_path: Path) -> None:
    """A WebSocket client streams 100 targets at 100 Hz (notifications) to a real daemon."""
    import numpy as np

    from fo_firmware_host.daemon.state import State
    from tests.daemon.service_harness import ok, running

    async with running(tmp_path, web=WebSettings(port=0)) as (daemon, c):
        assert daemon.web is not None and daemon.web.port
        assert (await ok(c, "enable"))["state"] == "enabled"
        ws = await WsClient.connect(ws_url(daemon.web))
        try:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            sent = []
            for i in range(100):
                q = [0.05 * np.sin(2 * np.pi * i / 100 + axis) for axis in range(24)]
                sent.append(q)
                await ws.send_raw(json.dumps({"jsonrpc": "2.0", "method": "stream-shapes",
                                              "params": {"angles": q}}))
                await asyncio.sleep(max(0.0, t0 + (i + 1) * 0.01 - loop.time()))
            # a request with an id after them: every notification before it was served
            status = await ws.call(rpc("status", id=1))
            assert "result" in status and status["result"]["state"] == "enabled"
            assert ws.events == [], ws.events  # no refusal (rate-limited, busy...) came back
            target = daemon.motion.player.motion.target
            assert target is not None
            np.testing.assert_allclose(target.angles, sent[-1])
            assert daemon.sm.state is State.ENABLED
        finally:
            await ws.close()


async def test_view_has_the_surface_and_both_poses(tmp_path: Path) -> None:
    import numpy as np

    from tests.daemon.service_harness import ok, running, sim_sleep, wait_until

    async with running(tmp_path, shape_hz=25.0) as (daemon, c):
        empty = await ok(c, "view")
        assert empty["target"] is None and empty["surface"] is None and "bowl" in empty["shapes"]
        await ok(c, "enable")
        await ok(c, "goto-shape", shape="bowl", duration_s=0.3)
        await sim_sleep(daemon, 0.6)
        await wait_until(lambda: daemon.live.report is not None and daemon.live.report.ok,
                         what="a live-shape measurement")
        v = await ok(c, "view")
        assert v["target"] == "bowl" and v["motion"] == "hold"
        predicted, measured = np.asarray(v["predicted"]), np.asarray(v["measured"])
        assert predicted.shape == measured.shape == (9, 3)
        assert np.abs(predicted - measured).max() < 0.005  # settled: within 5 mm
        z = np.asarray(v["surface"]["z"])
        assert z.shape == (len(v["surface"]["y"]), len(v["surface"]["x"]))
        assert np.ptp(z) > 1e-3  # a bowl, not a plane
