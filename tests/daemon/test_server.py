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
from fo_firmware_host.daemon.server import SEND_BUFFER_LIMIT, ApiServer, ApiServerError
from tests.daemon.conftest import LIMITS, WAIT_S, FakeHandler, LineClient, rpc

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
        status = await c.call(rpc("status", {}, id=1))
        assert "result" in status and status["id"] == 1
        assert status["result"]["state"] == "idle"
        assert status["result"]["api"]["clients"] == 1
        # malformed line: an error, the connection stays usable
        await c.send_raw(b"{not json\n")
        err = await c.reply()
        assert err == {"jsonrpc": "2.0", "id": None,
                       "error": {"code": -32700, "message": err["error"]["message"],
                                 "data": {"code": "malformed"}}}
        await c.send_raw(b"\n   \n")  # blank lines are ignored
        nan = await c.call(rpc("goto-shape", {"angles": [0.0] * 23 + [0.5]}, id=2))
        assert nan["error"]["data"]["code"] == "outside-limits" and nan["id"] == 2
        await c.send_raw(b'{"jsonrpc": "2.0", "method": "set-gains", "id": 3, '
                         b'"params": {"kp": NaN}}\n')
        assert (await c.reply())["error"]["data"]["code"] == "not-finite"
        # handler refusals: ApiError keeps its code, FOError -> bad-state, else internal
        r = await c.call(rpc("load-table", {"table": "missing.fot"}, id=4))
        assert r["error"]["data"]["code"] == "not-found" and r["id"] == 4
        r = await c.call(rpc("load-table", {"table": "boom.fot"}, id=5))
        assert r["error"]["data"]["code"] == "internal" and "disk on fire" in r["error"]["message"]
        assert "result" in (await c.call(rpc("enable", {}, id=6)))
        r = await c.call(rpc("enable", {}, id=7))
        assert r["error"]["data"]["code"] == "bad-state" and "not allowed" in r["error"]["message"]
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
        assert err["error"]["data"]["code"] == "malformed"
        assert await c.read() is None  # closed
        await c.close()


async def test_motion_ownership_and_takeover(handler: FakeHandler,
                                             settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS) as server:
        a = await LineClient.unix(settings.socket)
        b = await LineClient.unix(settings.socket)
        assert "result" in (await a.call(rpc("goto-shape", {"shape": "bowl"}, id=1)))
        assert server.ownership.owner == 1
        r = await b.call(rpc("goto-shape", {"shape": "dome"}, id=1))
        assert r["error"]["data"]["code"] == "busy"
        r = await b.call(rpc("stream-shapes", {"shape": "dome"}, id=2))
        assert r["error"]["data"]["code"] == "busy"
        r = await b.call(rpc("set-gains", {"kp": 10}, id=3))
        assert r["error"]["data"]["code"] == "busy"
        assert "result" in (await b.call(rpc("status", {}, id=4)))  # status is never owned
        assert "result" in (await a.call(rpc("goto-shape", {"shape": "saddle"}, id=2)))
        r = await b.call(rpc("stream-shapes", {"shape": "dome", "takeover": True}, id=5))
        assert "result" in r and server.ownership.owner == 2
        event = await a.read()
        assert event == {"jsonrpc": "2.0", "method": "motion-taken-over", "params": {"by": 2}}
        r = await a.call(rpc("goto-shape", {"shape": "bowl"}, id=3))
        assert r["error"]["data"]["code"] == "busy"
        # anyone may stop the display
        assert "result" in (await a.call(rpc("disable", {}, id=4)))
        # motion over: a may claim without takeover
        assert "result" in (await a.call(rpc("goto-shape", {"shape": "bowl"}, id=5)))
        assert server.ownership.owner == 1
        await a.close()
        await wait_until(lambda: server.ownership.owner is None, "owner released")
        assert "result" in (await b.call(rpc("goto-shape", {"shape": "bowl"}, id=6)))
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
        r = await c.call(rpc("subscribe", {"rate_hz": 100}, id=1))
        assert r["result"] == {"subscribed": True, "rate_hz": 100.0}
        # 1 kHz publishing, 100 Hz subscriber: every 10th cycle is sent
        sent = sum(server.publish(i * 0.001, build) for i in range(100))
        assert sent == 10 and builds == 10
        events = [await c.read() for _ in range(10)]
        assert all(e and e["method"] == "telemetry" and "id" not in e for e in events)
        params = [e["params"] for e in events if e]
        assert [p["seq"] for p in params] == list(range(1, 11))
        assert params[0]["data"]["x"] is None  # NaN -> null
        # a client that does not read: once its transport holds SEND_BUFFER_LIMIT bytes the
        # events are dropped and counted, never queued without bound
        blob = {"blob": "x" * 20_000}
        for i in range(100, 200):
            server.publish(i * 0.01, lambda: blob)
        dropped = server.telemetry_dropped
        assert dropped > 0
        assert server.clients[1].transport.get_write_buffer_size() <= SEND_BUFFER_LIMIT + 30_000
        seqs: list[int] = []
        while len(seqs) < 100 - dropped:
            msg = await c.read()
            assert msg is not None and msg["method"] == "telemetry"
            seqs.append(msg["params"]["seq"])
        assert seqs == list(range(11, 11 + len(seqs)))  # in order; then the gap
        server.publish(10.0, build)
        last = await c.read()
        assert last and last["params"]["seq"] == 10 + 100 + 1  # the rate's count: gaps show drops
        assert last["params"]["seq"] - seqs[-1] - 1 == dropped
        r = await c.call(rpc("unsubscribe", {}, id=2))
        assert r["result"]["was_subscribed"] is True
        assert server.publish(20.0, build) == 0
        await c.close()


async def test_stream_rate_limit(handler: FakeHandler, settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS, stream_hz=1.0):
        c = await LineClient.unix(settings.socket)
        for i in range(10):
            await c.send(rpc("stream-shapes", {"shape": "a"}, id=i))
        replies = [await c.reply() for _ in range(10)]
        codes = [r["error"]["data"]["code"] if "error" in r else "ok" for r in replies]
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
        assert "result" in (await c.call(rpc("status")))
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
        r = await c.call(rpc("status", {}, id=1))
        assert r["error"]["data"]["code"] == "unauthorized"
        assert "result" in (await c.call(rpc("auth", {"token": TOKEN}, id=2)))
        assert "result" in (await c.call(rpc("status", {}, id=3)))
        await c.close()
        bad = await LineClient.tcp(server.tcp_port)
        r = await bad.call(rpc("auth", {"token": "guess"}, id=1))
        assert r["error"]["data"]["code"] == "unauthorized"
        assert await bad.read() is None
        await bad.close()
        # the Unix socket needs no token
        u = await LineClient.unix(settings.socket)
        assert "result" in (await u.call(rpc("status")))
        assert "result" in (await u.call(rpc("auth", {"token": "anything"})))
        await u.close()
    assert [type(req).__name__ for _, req in handler.requests] == ["Status", "Status"]


async def test_close_with_clients_connected_is_bounded(handler: FakeHandler,
                                                       settings: ApiSettings) -> None:
    server = ApiServer(handler, settings, LIMITS)
    await server.start()
    clients = [await LineClient.unix(settings.socket) for _ in range(3)]
    for c in clients:
        assert "result" in (await c.call(rpc("subscribe", {"rate_hz": 50})))
    await asyncio.wait_for(server.close(), WAIT_S * 2)
    for c in clients:
        while (msg := await c.read()) is not None:
            assert msg["method"] == "telemetry"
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
            r = await late.call(rpc("status", {}, id=1))  # not served beyond the limit
            assert r["error"]["data"]["code"] == "overloaded"
            assert "only estop" in r["error"]["message"]
            await late.close()
            stop = await LineClient.unix(settings.socket)
            r = await stop.call(rpc("estop", {}, id=2))
            assert "result" in r and r["id"] == 2
            await stop.close()
            assert [type(req).__name__ for _, req in handler.requests] == ["Estop"]
        finally:
            for c in idle:
                await c.close()


async def test_notifications_get_no_reply_but_errors_are_reported(
    handler: FakeHandler, settings: ApiSettings
) -> None:
    async with ApiServer(handler, settings, LIMITS):
        c = await LineClient.unix(settings.socket)
        await c.send({"jsonrpc": "2.0", "method": "status"})  # a notification: served, silent
        await c.send({"jsonrpc": "2.0", "method": "goto-shape", "params": {"shape": 3}})
        r = await c.reply()  # the refusal of the second (its id was absent: null)
        assert r["id"] is None and r["error"]["data"]["code"] == "bad-type"
        assert (await c.call(rpc("status", {}, id=9)))["id"] == 9  # nothing else came between
        assert [type(req).__name__ for _, req in handler.requests] == ["Status", "Status"]
        await c.close()


async def test_subscribers_at_one_rate_share_one_event(handler: FakeHandler,
                                                       settings: ApiSettings) -> None:
    async with ApiServer(handler, settings, LIMITS) as server:
        a, b = await LineClient.unix(settings.socket), await LineClient.unix(settings.socket)
        builds = 0

        def build() -> dict[str, object]:
            nonlocal builds
            builds += 1
            return {"state": "idle"}

        assert "result" in await a.call(rpc("subscribe", {"rate_hz": 100}, id=1))
        server.publish(0.0033, build)  # a's first event, off the 10 ms grid
        assert "result" in await b.call(rpc("subscribe", {"rate_hz": 100}, id=1))
        builds = 0
        sent = sum(server.publish(0.0034 + i * 0.001, build) for i in range(100))
        # b joins the rate's 10 ms grid: one build, the same bytes, for both
        assert sent == 10 + 10 and builds == 10
        first = [await c.read() for c in (a, b) for _ in range(2)]
        assert [e["params"]["seq"] for e in first if e] == [1, 2, 2, 3]
        assert first[1] == first[2]
        await a.close()
        await b.close()
