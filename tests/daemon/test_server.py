"""The API server over a real Unix socket (and the loopback TCP listener), fake handler."""

from __future__ import annotations

import asyncio
import os
import socket
import stat
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pytest

from fo_firmware_host.daemon.config import ApiSettings, TcpListener
from fo_firmware_host.daemon.server import ApiServer, ApiServerError
from tests.daemon.conftest import LIMITS, WAIT_S, FakeHandler, LineClient

TOKEN = "0123456789abcdef-token"


async def wait_until(cond: Callable[[], bool], what: str) -> None:
    for _ in range(500):
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


async def test_socket_mode_requests_and_errors(handler: FakeHandler,
                                               settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS) as server:
        st = os.stat(settings.socket)
        assert stat.S_ISSOCK(st.st_mode)
        assert stat.S_IMODE(st.st_mode) == 0o660
        c = await LineClient.unix(settings.socket)
        status = await c.call({"op": "status", "id": 1})
        assert status["ok"] and status["id"] == 1
        assert status["result"]["state"] == "idle"
        assert status["result"]["api"]["clients"] == 1
        # malformed line: an error, the connection stays usable
        await c.send_raw(b"{not json\n")
        err = await c.reply()
        assert err == {"id": None, "ok": False, "error": {"code": "malformed",
                                                          "message": err["error"]["message"]}}
        await c.send_raw(b"\n   \n")  # blank lines are ignored
        nan = await c.call({"op": "goto-shape", "id": 2, "angles": [0.0] * 23 + [0.5]})
        assert nan["error"]["code"] == "outside-limits" and nan["id"] == 2
        await c.send_raw(b'{"op": "set-gains", "id": 3, "kp": NaN}\n')
        assert (await c.reply())["error"]["code"] == "not-finite"
        # handler refusals: ApiError keeps its code, FOError -> bad-state, else internal
        r = await c.call({"op": "load-table", "id": 4, "table": "missing.fot"})
        assert r["error"]["code"] == "not-found" and r["id"] == 4
        r = await c.call({"op": "load-table", "id": 5, "table": "boom.fot"})
        assert r["error"]["code"] == "internal" and "disk on fire" in r["error"]["message"]
        assert (await c.call({"op": "enable", "id": 6}))["ok"]
        r = await c.call({"op": "enable", "id": 7})
        assert r["error"]["code"] == "bad-state" and "not allowed" in r["error"]["message"]
        # nothing invalid reached the handler
        ops = [type(req).__name__ for _, req in handler.requests]
        assert ops == ["Status", "LoadTable", "LoadTable", "Enable", "Enable"]
        await c.close()
        await wait_until(lambda: handler.gone == [1], "client_gone")
        assert server.clients == {}
    assert not settings.socket.exists()


async def test_overlong_line_closes_the_connection(handler: FakeHandler,
                                                   settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS):
        c = await LineClient.unix(settings.socket)
        await c.send_raw(b"x" * 70_000 + b"\n")
        err = await c.reply()
        assert err["error"]["code"] == "malformed"
        assert await c.read() is None  # closed
        await c.close()


async def test_motion_ownership_and_takeover(handler: FakeHandler,
                                             settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS) as server:
        a = await LineClient.unix(settings.socket)
        b = await LineClient.unix(settings.socket)
        assert (await a.call({"op": "goto-shape", "id": 1, "shape": "bowl"}))["ok"]
        assert server.ownership.owner == 1
        r = await b.call({"op": "goto-shape", "id": 1, "shape": "dome"})
        assert r["error"]["code"] == "busy"
        r = await b.call({"op": "stream-shapes", "id": 2, "shape": "dome"})
        assert r["error"]["code"] == "busy"
        r = await b.call({"op": "set-gains", "id": 3, "kp": 10})
        assert r["error"]["code"] == "busy"
        assert (await b.call({"op": "status", "id": 4}))["ok"]  # status is never owned
        assert (await a.call({"op": "goto-shape", "id": 2, "shape": "saddle"}))["ok"]
        r = await b.call({"op": "stream-shapes", "id": 5, "shape": "dome", "takeover": True})
        assert r["ok"] and server.ownership.owner == 2
        event = await a.read()
        assert event == {"event": "motion-taken-over", "by": 2}
        r = await a.call({"op": "goto-shape", "id": 3, "shape": "bowl"})
        assert r["error"]["code"] == "busy"
        # anyone may stop the display
        assert (await a.call({"op": "disable", "id": 4}))["ok"]
        # motion over: a may claim without takeover
        assert (await a.call({"op": "goto-shape", "id": 5, "shape": "bowl"}))["ok"]
        assert server.ownership.owner == 1
        await a.close()
        await wait_until(lambda: server.ownership.owner is None, "owner released")
        assert (await b.call({"op": "goto-shape", "id": 6, "shape": "bowl"}))["ok"]
        await b.close()
    assert sorted(handler.gone) == [1, 2]


async def test_telemetry_subscription_and_drop_counting(handler: FakeHandler,
                                                        settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS) as server:
        c = await LineClient.unix(settings.socket)
        builds = 0

        def build() -> dict[str, object]:
            nonlocal builds
            builds += 1
            return {"state": "enabled", "cycle": builds, "x": float("nan")}

        assert server.publish(0.0, build) == 0 and builds == 0  # no subscriber: not built
        r = await c.call({"op": "subscribe", "id": 1, "rate_hz": 100})
        assert r["result"] == {"subscribed": True, "rate_hz": 100.0}
        # 1 kHz publishing, 100 Hz subscriber: every 10th cycle is sent
        sent = sum(server.publish(i * 0.001, build) for i in range(100))
        assert sent == 10 and builds == 10
        events = [await c.read() for _ in range(10)]
        assert [e["seq"] for e in events if e] == list(range(1, 11))
        assert all(e and e["event"] == "telemetry" and e["dropped"] == 0 for e in events)
        assert events[0] and events[0]["data"]["x"] is None  # NaN -> null
        # a client that does not read: its queue (16) fills, the rest is dropped and counted
        for i in range(100, 200):
            server.publish(i * 0.01, build)
        assert server.telemetry_dropped > 0
        dropped = server.telemetry_dropped
        got: list[dict[str, object]] = []
        while len(got) < 16:
            msg = await c.read()
            assert msg is not None
            got.append(msg)
        server.publish(10.0, build)
        last = await c.read()
        assert last and last["dropped"] == dropped
        assert last["seq"] == 10 + 100 + 1  # seq counts offered events, gaps show drops
        r = await c.call({"op": "unsubscribe", "id": 2})
        assert r["result"]["was_subscribed"] is True
        assert server.publish(20.0, build) == 0
        await c.close()


async def test_stream_rate_limit(handler: FakeHandler, settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS, stream_hz=1.0):
        c = await LineClient.unix(settings.socket)
        for i in range(10):
            await c.send({"op": "stream-shapes", "id": i, "shape": "a"})
        replies = [await c.reply() for _ in range(10)]
        codes = [r["error"]["code"] if not r["ok"] else "ok" for r in replies]
        assert codes.count("ok") >= 1
        assert "rate-limited" in codes
        await c.close()


async def test_stale_socket_replaced_live_socket_and_plain_file_refused(
    handler: FakeHandler, settings: ApiSettings
) -> None:
    settings.socket.parent.mkdir(parents=True)
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(settings.socket))
    stale.close()  # leaves the file, nobody listening
    async with ApiServer(handler, settings, LIMITS):
        c = await LineClient.unix(settings.socket)
        assert (await c.call({"op": "status"}))["ok"]
        await c.close()
        with pytest.raises(ApiServerError, match="another daemon is listening"):
            await ApiServer(FakeHandler(), settings, LIMITS).start()
    plain = settings.socket.with_name("plain")
    plain.write_text("keep me")
    with pytest.raises(ApiServerError, match="not a socket"):
        await ApiServer(handler, replace(settings, socket=plain), LIMITS).start()
    assert plain.read_text() == "keep me"


async def test_mode_0600_and_no_tcp_unless_configured(handler: FakeHandler,
                                                      settings: ApiSettings) -> None:
    async with ApiServer(handler, replace(settings, mode=0o600), LIMITS) as server:
        assert stat.S_IMODE(os.stat(settings.socket).st_mode) == 0o600
        assert server.tcp_port is None and len(server._servers) == 1


async def test_tcp_listener_needs_the_token(handler: FakeHandler, settings: ApiSettings) -> None:
    cfg = replace(settings, tcp=TcpListener("127.0.0.1", 0, TOKEN))
    async with ApiServer(handler, cfg, LIMITS) as server:
        assert server.tcp_port
        c = await LineClient.tcp(server.tcp_port)
        r = await c.call({"op": "status", "id": 1})
        assert r["error"]["code"] == "unauthorized"
        assert (await c.call({"op": "auth", "id": 2, "token": TOKEN}))["ok"]
        assert (await c.call({"op": "status", "id": 3}))["ok"]
        await c.close()
        bad = await LineClient.tcp(server.tcp_port)
        r = await bad.call({"op": "auth", "id": 1, "token": "guess"})
        assert r["error"]["code"] == "unauthorized"
        assert await bad.read() is None
        await bad.close()
        # the Unix socket needs no token
        u = await LineClient.unix(settings.socket)
        assert (await u.call({"op": "status"}))["ok"]
        assert (await u.call({"op": "auth", "token": "anything"}))["ok"]
        await u.close()
    assert [type(req).__name__ for _, req in handler.requests] == ["Status", "Status"]


async def test_close_with_clients_connected_is_bounded(handler: FakeHandler,
                                                       settings: ApiSettings) -> None:
    server = ApiServer(handler, settings, LIMITS)
    await server.start()
    clients = [await LineClient.unix(settings.socket) for _ in range(3)]
    for c in clients:
        assert (await c.call({"op": "subscribe", "rate_hz": 50}))["ok"]
    await asyncio.wait_for(server.close(), WAIT_S * 2)
    for c in clients:
        while (msg := await c.read()) is not None:
            assert "event" in msg
        await c.close()
    assert sorted(handler.gone) == [1, 2, 3]
    assert not Path(settings.socket).exists()


async def test_socket_directory_refused_unless_private(tmp_path: Path,
                                                       handler: FakeHandler) -> None:
    made = tmp_path / "new" / "fo"
    async with ApiServer(handler, ApiSettings(socket=made / "fo.sock"), LIMITS):
        assert stat.S_IMODE(made.stat().st_mode) == 0o700  # created closed to others
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    with pytest.raises(ApiServerError, match="writable by others"):
        await ApiServer(handler, ApiSettings(socket=open_dir / "fo.sock"), LIMITS).start()
    if os.geteuid() == 0:  # only root can hand a directory to another user
        foreign = tmp_path / "foreign"
        foreign.mkdir(mode=0o700)
        os.chown(foreign, 12345, -1)
        with pytest.raises(ApiServerError, match="owned by uid 12345"):
            await ApiServer(handler, ApiSettings(socket=foreign / "fo.sock"), LIMITS).start()
    assert not (open_dir / "fo.sock").exists()


async def test_estop_gets_through_at_the_client_limit(handler: FakeHandler,
                                                      settings: ApiSettings) -> None:
    from fo_firmware_host.daemon.server import MAX_CLIENTS

    async with ApiServer(handler, settings, LIMITS) as server:
        idle = [await LineClient.unix(settings.socket) for _ in range(MAX_CLIENTS)]
        try:
            await wait_until(lambda: len(server.clients) == MAX_CLIENTS, "the limit reached")
            late = await LineClient.unix(settings.socket)
            r = await late.call({"op": "status", "id": 1})  # not served beyond the limit
            assert r["error"]["code"] == "overloaded" and "only estop" in r["error"]["message"]
            await late.close()
            stop = await LineClient.unix(settings.socket)
            r = await stop.call({"op": "estop", "id": 2})
            assert r["ok"] and r["id"] == 2
            await stop.close()
            assert [type(req).__name__ for _, req in handler.requests] == ["Estop"]
        finally:
            for c in idle:
                await c.close()
