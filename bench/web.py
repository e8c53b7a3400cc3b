"""Web bench: what the web server and 100 WebSocket subscribers cost the 1 kHz loop; stream latency.

Setup: ``fo emulate --serial --json`` in its own process (real time, SYNC at
1 kHz over a pty), the daemon in this process. The client processes (this
script with ``--clients``) are started before the daemon locks its memory
and wait on stdin: per phase one of them connects, says ``ready``, and on
``go`` streams ``stream-shapes`` targets (JSON-RPC notifications) at 100 Hz
for ``--seconds``, stamping each with CLOCK_MONOTONIC (shared by both
processes). Target i carries i in its first joint angle. Phases, in order:

1. ``socket, no web server``: targets over the Unix socket, no web server (the baseline);
2. ``socket, web idle``: the same with the web server listening, no page;
3. ``socket, page open``: the same with one client doing what the page does
   (subscribed at 20 Hz, ``view`` every 200 ms, over the WebSocket);
4. ``ws, 0 subscribers``: targets over the WebSocket;
5. ``ws, N subscribers``: the same with ``--subscribers`` WebSocket clients
   subscribed at ``--sub-hz``.

Figures per phase: **latency** client target -> the first commands on the
wire computed for it (the loop's ``session.cycle`` sends the commands
computed at the previous tick, so a target is on the wire at the first send
after the tick that used it), p50/p99 in ms, target p99 <= 20 ms (two 100 Hz
periods); **loop compute** per tick (p50/p99, us) and **late cycles**
(fraction), target <= 1 %; events the subscribers received vs expected;
targets refused; the slack work's cost on the loop's thread (the fan-out's
first turn, the event's build, a ``view``). The must-hold comparison is
phase 5 against phase 4 (late fraction <= 1 %, compute p99 <= 2x) and phase 2
against phase 1 (the web server's own cost), all in the same run.

    python bench/web.py [--json] [--seconds 5] [--subscribers 100] [--sub-hz 20] [--realtime]
                        [--link emu://]

The machine may be shared: the figures say how loaded it was (``loadavg``).
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass, replace
from typing import IO, Any

import numpy as np

from bench._report import emit, parser, verdict
from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.config import WebSettings
from fo_firmware_host.daemon.server import ClientInfo
from fo_firmware_host.daemon.service import SHAPE_HZ, Daemon
from fo_firmware_host.daemon.state import State
from fo_firmware_host.daemon.web import WebServer
from fo_firmware_host.emulated import daemon_config, start_emulator, stop_process
from fo_firmware_host.realtime import RealtimeRequest
from protocol.errors import FOError

CLIENT = ClientInfo(1, "bench", "bench")
STREAM_HZ = 100.0
BASE = 0.1
STEP = 1e-4
TARGET_LATENCY_P99_MS = 20.0
TARGET_LATE = 0.01
TARGET_COMPUTE_RATIO = 2.0


# ---------------------------------------------------------------------------- clients process


@dataclass(frozen=True)
class Phase:
    """One measurement: how targets are streamed and who else is connected."""

    name: str
    transport: str
    """"unix" or "ws": how the targets travel."""
    subscribers: int = 0
    page: bool = False
    """One more client doing what the live page does (subscribe 20 Hz, view at 5 Hz)."""
    web: bool = True
    """The web server listens during this phase."""


PAGE_HZ = 20.0
PAGE_VIEW_S = 0.2


async def _clients(cmd: dict[str, Any]) -> None:
    """One phase's clients (``cmd`` from stdin): ready, wait for go, stream, print the figures."""
    import aiohttp

    ws_url, sock, seconds = cmd["ws_url"], cmd["socket"], cmd["seconds"]
    n_subs, sub_hz = cmd["subscribers"], cmd["sub_hz"]
    loop = asyncio.get_running_loop()
    # aiohttp's connector allows 100 connections by default: subscribers + others need more
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=0)) as session:
        counts = [0] * n_subs
        tasks = []

        async def subscriber(i: int, ws: aiohttp.ClientWebSocketResponse) -> None:
            async for msg in ws:
                if msg.type is aiohttp.WSMsgType.TEXT and '"telemetry"' in msg.data:
                    counts[i] += 1

        for i in range(n_subs):  # one by one, as clients come: no burst of 100 handshakes
            ws = await session.ws_connect(ws_url)
            await ws.send_str(json.dumps(api.rpc_request("subscribe", {"rate_hz": sub_hz}, 1)))
            tasks.append(asyncio.create_task(subscriber(i, ws)))
            await asyncio.sleep(0.01)
        views = 0
        if cmd["page"]:
            page = await session.ws_connect(ws_url)
            await page.send_str(json.dumps(api.rpc_request("subscribe", {"rate_hz": PAGE_HZ}, 1)))

            async def page_reader() -> None:
                nonlocal views
                async for msg in page:
                    if msg.type is aiohttp.WSMsgType.TEXT and '"predicted"' in msg.data:
                        views += 1

            async def page_poll() -> None:
                for k in range(10**6):
                    await page.send_str(json.dumps(api.rpc_request("view", None, k + 2)))
                    await asyncio.sleep(PAGE_VIEW_S)

            tasks += [asyncio.create_task(page_reader()), asyncio.create_task(page_poll())]
        refused: list[str] = []
        if cmd["transport"] == "ws":
            ws = await session.ws_connect(ws_url)

            async def send(text: str) -> None:
                await ws.send_str(text)

            async def replies() -> None:
                async for msg in ws:
                    if msg.type is aiohttp.WSMsgType.TEXT and '"error"' in msg.data:
                        refused.append(msg.data[:200])
        else:
            reader, writer = await asyncio.open_unix_connection(sock, limit=api.MAX_LINE + 2)

            async def send(text: str) -> None:
                writer.write(text.encode() + b"\n")
                await writer.drain()

            async def replies() -> None:
                while line := await reader.readline():
                    if b'"error"' in line:
                        refused.append(line[:200].decode())

        tasks.append(asyncio.create_task(replies()))
        await asyncio.sleep(0.5)  # subscriptions in force
        print("ready", flush=True)
        await loop.run_in_executor(None, sys.stdin.readline)  # go
        c0, v0 = sum(counts), views
        sent: list[float] = []
        n = int(seconds * STREAM_HZ)
        t0 = time.monotonic()
        for i in range(n):
            q = [0.0] * 24
            q[0] = BASE + STEP * i
            sent.append(time.monotonic())
            await send(json.dumps(api.rpc_request("stream-shapes", {"angles": q})))
            await asyncio.sleep(max(0.0, t0 + (i + 1) / STREAM_HZ - time.monotonic()))
        wall = time.monotonic() - t0
        events, n_views = sum(counts) - c0, views - v0
        await asyncio.sleep(0.3)  # the last targets' refusals
        res = {"sent_t": sent, "refused": refused, "events": events,
               "events_expected": int(n_subs * sub_hz * wall), "views": n_views,
               "views_expected": int(wall / PAGE_VIEW_S) if cmd["page"] else 0, "wall_s": wall}
        print(json.dumps(res), flush=True)
        # the figures are out; closing 100 sockets politely can stall: leave without teardown
        os._exit(0)


def _client_main() -> None:
    # the parent going away (stdin closed) ends this process whatever it waits for
    cmd = json.loads(sys.stdin.readline() or "null")
    if cmd is None:
        os._exit(1)
    asyncio.run(_clients(cmd))


class ClientProcess:
    """A ``--clients`` process started before the daemon (no fork from a memory-locked loop)."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--clients"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, text=True,
            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)})

    def _line(self, stream: IO[str] | None) -> str:
        assert stream is not None
        return stream.readline()

    async def say(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    async def hear(self, timeout: float) -> str:
        line = await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(
            None, self._line, self.proc.stdout), timeout)
        if not line:
            raise RuntimeError(f"the clients process ended (exit {self.proc.wait()})")
        return line

    def close(self) -> None:
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        stop_process(self.proc)


# ---------------------------------------------------------------------------- daemon side


class SlackTimer:
    """Wall time the daemon's loop spends on the fan-out's first turn (``publish``: build,
    encode, the first FANOUT_CHUNK writes; of it, building the event's data) and on ``view``."""

    def __init__(self, daemon: Daemon) -> None:
        assert daemon.server is not None
        server = daemon.server
        self.publish_s: list[float] = []
        self.build_s: list[float] = []
        self.view_s: list[float] = []
        publish, handle = server.publish, daemon.handle

        def timed_publish(now: float, build: Any) -> int:
            def timed_build() -> Any:
                t1 = time.perf_counter()
                data = build()
                self.build_s.append(time.perf_counter() - t1)
                return data

            t0 = time.perf_counter()
            n = publish(now, timed_build)
            if n:
                self.publish_s.append(time.perf_counter() - t0)
            return n

        async def timed_handle(client: ClientInfo, request: Any) -> Any:
            t0 = time.perf_counter()
            result = await handle(client, request)  # view does not wait: all of it is work
            if isinstance(request, api.View):
                self.view_s.append(time.perf_counter() - t0)
            return result

        server.publish = timed_publish  # type: ignore[method-assign]
        daemon.handle = timed_handle  # type: ignore[method-assign]

    def take(self) -> dict[str, Any]:
        out = {"publish": _percentiles_ms(self.publish_s), "build": _percentiles_ms(self.build_s),
               "view": _percentiles_ms(self.view_s)}
        for samples in (self.publish_s, self.build_s, self.view_s):
            samples.clear()
        return out


class WireClock:
    """Wraps the session's ``send_commands``: when the commands computed for target i left."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        assert daemon.loop is not None
        self.loop = daemon.loop
        self.wire_t: dict[int, float] = {}
        assert daemon.session is not None
        session = daemon.session
        original = session.send_commands

        async def send_commands(*args: Any, **kwargs: Any) -> Any:
            # the loop sends what it computed this tick, for the target in force now
            i = self._marker()
            out = await original(*args, **kwargs)
            if i is not None and i not in self.wire_t:
                self.wire_t[i] = time.monotonic()
            return out

        session.send_commands = send_commands  # type: ignore[method-assign]

    def _marker(self) -> int | None:
        target = self.daemon.motion.player.motion.target
        if target is None or self.daemon.motion.player.motion.kind != "stream":
            return None
        i = round((float(target.angles[0]) - BASE) / STEP)
        return i if i >= 0 else None


def _percentiles_ms(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    a = np.asarray(values) * 1e3
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


async def _enabled(daemon: Daemon) -> None:
    """Enabled again if a fault (e.g. a board watchdog on a loaded machine) latched."""
    deadline = time.monotonic() + 60
    while daemon.sm.state is not State.ENABLED:
        if time.monotonic() > deadline:
            raise RuntimeError(f"cannot enable: {daemon.sm.state.value} ({daemon.sm.reason})")
        with contextlib.suppress(FOError):
            if daemon.sm.latched:
                await daemon.handle(CLIENT, api.ClearFault())
            elif daemon.sm.state is State.IDLE:
                await daemon.handle(CLIENT, api.Enable())
        await asyncio.sleep(0.2)


async def _phase(daemon: Daemon, clock: WireClock, slack: SlackTimer, client: ClientProcess,
                 phase: Phase, sub_hz: float, seconds: float) -> dict[str, Any]:
    ws_url = f"ws://127.0.0.1:{daemon.web.port}/ws" if daemon.web is not None else ""
    await client.say(json.dumps({
        "ws_url": ws_url, "socket": str(daemon.cfg.api.socket), "seconds": seconds,
        "transport": phase.transport, "subscribers": phase.subscribers, "sub_hz": sub_hz,
        "page": phase.page}))
    if (await client.hear(60 + phase.subscribers)).strip() != "ready":
        raise RuntimeError("the clients process did not get ready")
    await _enabled(daemon)  # connecting may have cost a fault on a loaded machine
    state0 = daemon.sm.state.value
    loop = clock.loop  # the first loop's counters even if the link dropped meanwhile
    clock.wire_t.clear()
    c0, late0 = loop.stats.cycles, loop.stats.late
    slack.take()
    await client.say("go")
    res = json.loads(await client.hear(seconds + 60))
    cycles, late = loop.stats.cycles - c0, loop.stats.late - late0
    lat = [clock.wire_t[i] - t for i, t in enumerate(res["sent_t"]) if i in clock.wire_t]
    compute = loop.stats.compute.summary(max(1, cycles))
    work = slack.take()
    return {
        "phase": phase.name,
        "transport": phase.transport,
        "web_server": daemon.web is not None,
        "page": phase.page,
        "subscribers": phase.subscribers,
        "targets_sent": len(res["sent_t"]),
        "targets_on_wire": len(lat),
        "refused": len(res["refused"]),
        "refusals": res["refused"][:3],
        "latency": _percentiles_ms(lat),
        "cycles": cycles,
        "late": late,
        "late_fraction": late / cycles if cycles else None,
        "compute_p50_us": compute.get("p50_us"),
        "compute_p99_us": compute.get("p99_us"),
        "events": res["events"],
        "events_expected": res["events_expected"],
        "views": res["views"],
        "views_expected": res["views_expected"],
        "fanout_ms": work["publish"],
        "event_build_ms": work["build"],
        "view_ms": work["view"],
        "state_before": state0,
        "state_after": daemon.sm.state.value,
        "reason_after": daemon.sm.reason,
    }


async def _bench(link: str, tmp: Path, phases: list[Phase], clients: list[ClientProcess],
                 seconds: float, sub_hz: float, realtime: bool) -> list[dict[str, Any]]:
    cfg = daemon_config(tmp, link)
    # late cycles are counted, not faulted on: a loaded machine must not end the measurement
    cfg = replace(cfg, web=None, control=replace(cfg.control, late_fault_cycles=10_000))
    daemon = Daemon(cfg, shape_hz=SHAPE_HZ, online_correction=False,
                    realtime=RealtimeRequest.full() if realtime else RealtimeRequest())
    task = asyncio.create_task(daemon.run())
    try:
        await asyncio.wait_for(daemon.ready.wait(), 60)
        deadline = time.monotonic() + 60
        while daemon.sm.state is not State.IDLE or daemon.loop is None:
            if task.done():
                task.result()
            if time.monotonic() > deadline:
                raise RuntimeError(f"not idle: {daemon.sm.state.value} ({daemon.sm.reason})")
            await asyncio.sleep(0.05)
        await _enabled(daemon)
        clock, slack = WireClock(daemon), SlackTimer(daemon)
        out = []
        for phase, client in zip(phases, clients, strict=True):
            if phase.web and daemon.web is None:  # the same daemon, now with its web server
                assert daemon.server is not None
                daemon.web = WebServer(daemon.server, WebSettings(port=0, client_queue=256))
                await daemon.web.start()
            out.append(await _phase(daemon, clock, slack, client, phase, sub_hz, seconds))
        return out
    finally:
        daemon.request_stop()
        await asyncio.wait_for(task, 60)


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="streaming time per phase")
    p.add_argument("--subscribers", type=int, default=100)
    p.add_argument("--sub-hz", type=float, default=20.0, help="each subscriber's rate")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--link", metavar="URL", default="",
                   help="instead of the real-time emulator over a pty, e.g. emu:// (lockstep, "
                        "in process: as fast as the loop runs)")
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, memory lock and GC set-up for the daemon and the emulator")
    p.add_argument("--clients", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.clients:
        _client_main()
        return 1  # not reached: the clients exit
    phases = [
        Phase("socket, no web server", "unix", web=False),
        Phase("socket, web idle", "unix"),
        Phase("socket, page open", "unix", page=True),
        Phase("ws, 0 subscribers", "ws"),
        Phase(f"ws, {args.subscribers} subscribers", "ws", subscribers=args.subscribers),
    ]
    load0 = os.getloadavg()
    clients = [ClientProcess() for _ in phases]  # before anything locks memory or runs FIFO
    try:
        with tempfile.TemporaryDirectory(prefix="fo-web-") as tmpdir:
            tmp = Path(tmpdir)
            if args.link:
                res = asyncio.run(_bench(args.link, tmp, phases, clients, args.seconds,
                                         args.sub_hz, args.realtime))
            else:
                emu, info = start_emulator(args.seed, tmp / "truth.json", tmp / "emulate.log")
                if args.realtime:  # the emulator blocks on a timerfd between SYNCs
                    with contextlib.suppress(OSError):
                        os.sched_setscheduler(emu.pid, os.SCHED_FIFO, os.sched_param(20))
                try:
                    res = asyncio.run(_bench(info["link"], tmp, phases, clients, args.seconds,
                                             args.sub_hz, args.realtime))
                finally:
                    stop_process(emu)
    finally:
        for c in clients:
            c.close()
    by = {ph["phase"]: ph for ph in res}
    no_web, idle = by[phases[0].name], by[phases[1].name]
    ws0, subs = by[phases[3].name], by[phases[4].name]

    def ratio(a: dict[str, Any], b: dict[str, Any]) -> float | None:
        x, y = a["compute_p99_us"], b["compute_p99_us"]
        return x / y if x and y else None

    sub_ratio, web_ratio = ratio(subs, ws0), ratio(idle, no_web)
    ok_lat = all((ph["latency"]["p99_ms"] or 1e9) <= TARGET_LATENCY_P99_MS for ph in res)
    ok_late = subs["late_fraction"] is not None and subs["late_fraction"] <= TARGET_LATE
    ok_ratio = sub_ratio is not None and sub_ratio <= TARGET_COMPUTE_RATIO
    figures = {
        "phases": res,
        "compute_p99_ratio_subscribed_to_0": sub_ratio,
        "compute_p99_ratio_web_idle_to_no_web": web_ratio,
        "late_fraction_subscribed_minus_0": (
            subs["late_fraction"] - ws0["late_fraction"]
            if subs["late_fraction"] is not None and ws0["late_fraction"] is not None else None),
        "late_fraction_web_idle_minus_no_web": (
            idle["late_fraction"] - no_web["late_fraction"]
            if idle["late_fraction"] is not None and no_web["late_fraction"] is not None
            else None),
        "target_latency_p99_ms": TARGET_LATENCY_P99_MS,
        "target_late_fraction": TARGET_LATE,
        "target_compute_p99_ratio": TARGET_COMPUTE_RATIO,
        "met": ok_lat and ok_late and ok_ratio,
        "loadavg": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
    }

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    rows = []
    for ph in res:
        lat = ph["latency"]
        fan, view = ph["fanout_ms"], ph["view_ms"]
        extra = (f"; events {ph['events']}/{ph['events_expected']}, fan-out per event "
                 f"{ms(fan['p50_ms'])} / {ms(fan['p99_ms'])} ms" if ph["subscribers"] else
                 f"; views {ph['views']}/{ph['views_expected']}, view {ms(view['p50_ms'])} / "
                 f"{ms(view['p99_ms'])} ms, fan-out {ms(fan['p50_ms'])} / {ms(fan['p99_ms'])} ms"
                 if ph["page"] else "")
        rows.append((
            ph["phase"],
            f"latency {ms(lat['p50_ms'])} / {ms(lat['p99_ms'])} ms; compute "
            f"{ph['compute_p50_us']} / {ph['compute_p99_us']} us; late {ph['late']}/"
            f"{ph['cycles']}; on wire {ph['targets_on_wire']}/{ph['targets_sent']}"
            f" ({ph['refused']} refused){extra}",
            f"p99 <= {TARGET_LATENCY_P99_MS:g} ms, late <= {TARGET_LATE:.0%}",
            verdict((lat["p99_ms"] or 1e9) <= TARGET_LATENCY_P99_MS
                    and (ph["late_fraction"] or 0) <= TARGET_LATE)))
    rows.append(("compute p99: subscribed / ws 0", "-" if sub_ratio is None
                 else f"{sub_ratio:.2f}", f"<= {TARGET_COMPUTE_RATIO:g}", verdict(ok_ratio)))
    rows.append(("compute p99: web idle / no web", "-" if web_ratio is None
                 else f"{web_ratio:.2f}", "", ""))
    rows.append(("load average", f"{load0[0]:.2f} (1 min)", "", ""))
    emit("web: stream latency and loop cost with the web server and subscribers", figures, rows,
         as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
