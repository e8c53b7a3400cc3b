"""Web bench: targets streamed over the WebSocket at 100 Hz, with 0 and 100 subscribers.

Setup: ``fo emulate --serial --json`` in its own process (real time, SYNC at
1 kHz over a pty), the daemon in this process with the web server on a free
loopback port, enabled. A second process (this script with ``--clients``)
opens ``--subscribers`` WebSocket clients subscribed at ``--sub-hz`` and one
streaming client that sends ``stream-shapes`` targets (JSON-RPC notifications)
at 100 Hz for ``--seconds``, stamping each with CLOCK_MONOTONIC (shared by both
processes). Target i carries i in its first joint angle.

Figures per phase (0 subscribers, then ``--subscribers``):

- **latency** client target -> the first commands on the wire computed for it
  (the loop's ``session.cycle`` sends the commands computed at the previous
  tick, so a target is on the wire at the first send after the tick that
  used it): p50/p99 in ms; target p99 <= 20 ms (two 100 Hz periods);
- loop compute per tick (p50/p99, us) and late cycles (fraction); target: the
  100-subscriber phase's late fraction <= 1 % and its compute p99 <= 2x the
  0-subscriber phase's (the baseline, measured in the same run);
- events the subscribers received vs expected, targets refused.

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
from dataclasses import replace
from typing import Any

import numpy as np

from bench._report import emit, parser, verdict
from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.config import WebSettings
from fo_firmware_host.daemon.server import ClientInfo
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.daemon.state import State
from fo_firmware_host.daemon.workers import die_with_parent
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


async def _clients(url: str, subscribers: int, sub_hz: float, seconds: float) -> None:
    """The clients process: prints its figures as one JSON line and exits."""
    import aiohttp

    # aiohttp's connector allows 100 connections by default: subscribers + streamer need more
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=0)) as session:
        subs = list(await asyncio.gather(*(session.ws_connect(url) for _ in range(subscribers))))
        counts = [0] * subscribers
        for ws in subs:
            await ws.send_str(json.dumps(api.rpc_request("subscribe", {"rate_hz": sub_hz}, 1)))

        async def read(i: int, ws: aiohttp.ClientWebSocketResponse) -> None:
            async for msg in ws:
                if msg.type is aiohttp.WSMsgType.TEXT and '"telemetry"' in msg.data:
                    counts[i] += 1

        tasks = [asyncio.create_task(read(i, ws)) for i, ws in enumerate(subs)]
        print(f"clients: {subscribers} subscribed", file=sys.stderr, flush=True)
        streamer = await session.ws_connect(url)
        refused: list[str] = []

        async def replies() -> None:
            async for msg in streamer:
                if msg.type is aiohttp.WSMsgType.TEXT and '"error"' in msg.data:
                    refused.append(msg.data[:200])

        tasks.append(asyncio.create_task(replies()))
        await asyncio.sleep(0.5)  # subscriptions in force
        c0 = sum(counts)
        sent: list[float] = []
        n = int(seconds * STREAM_HZ)
        t0 = time.monotonic()
        for i in range(n):
            q = [0.0] * 24
            q[0] = BASE + STEP * i
            sent.append(time.monotonic())
            await streamer.send_str(json.dumps(api.rpc_request("stream-shapes", {"angles": q})))
            await asyncio.sleep(max(0.0, t0 + (i + 1) / STREAM_HZ - time.monotonic()))
        wall = time.monotonic() - t0
        print(f"clients: {n} targets sent in {wall:.1f} s", file=sys.stderr, flush=True)
        await asyncio.sleep(0.3)
        got = sum(counts) - c0
        res = {"sent_t": sent, "refused": refused, "events": got,
               "events_expected": int(subscribers * sub_hz * wall), "wall_s": wall}
        print(json.dumps(res), flush=True)
        # the figures are out; closing 100 sockets politely can stall: leave without teardown
        del tasks
        os._exit(0)


# ---------------------------------------------------------------------------- daemon side


class WireClock:
    """Wraps the session's ``cycle``: when the commands computed for target i left."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        assert daemon.loop is not None
        self.loop = daemon.loop
        self.wire_t: dict[int, float] = {}
        self._in_force: int | None = None
        assert daemon.session is not None
        session = daemon.session
        original = session.cycle

        async def cycle(commands: Any = ()) -> Any:
            now = time.monotonic()
            # the commands sent now were computed at the previous tick, for what was in force then
            if self._in_force is not None and self._in_force not in self.wire_t:
                self.wire_t[self._in_force] = now
            self._in_force = self._marker()
            return await original(commands)

        session.cycle = cycle  # type: ignore[method-assign]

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


async def _phase(daemon: Daemon, clock: WireClock, url: str, subscribers: int, sub_hz: float,
                 seconds: float) -> dict[str, Any]:
    await _enabled(daemon)
    state0 = daemon.sm.state.value
    loop = clock.loop  # the first loop's counters even if the link dropped meanwhile
    clock.wire_t.clear()
    cmd = [sys.executable, str(Path(__file__).resolve()), "--clients", url,
           "--subscribers", str(subscribers), "--sub-hz", f"{sub_hz:g}", "--seconds",
           f"{seconds:g}"]
    proc = await asyncio.create_subprocess_exec(
        *cmd, stdout=subprocess.PIPE, preexec_fn=die_with_parent,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)})
    await asyncio.sleep(0.4)  # connections and subscriptions set up
    c0, late0 = loop.stats.cycles, loop.stats.late
    out, _ = await asyncio.wait_for(proc.communicate(), seconds + 120)
    cycles, late = loop.stats.cycles - c0, loop.stats.late - late0
    if proc.returncode != 0:
        raise RuntimeError(f"the clients process failed (exit {proc.returncode})")
    res = json.loads(out)
    lat = [clock.wire_t[i] - t for i, t in enumerate(res["sent_t"]) if i in clock.wire_t]
    compute = loop.stats.compute.summary(max(1, cycles))
    return {
        "subscribers": subscribers,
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
        "state_before": state0,
        "state_after": daemon.sm.state.value,
        "reason_after": daemon.sm.reason,
    }


async def _bench(link: str, tmp: Path, seconds: float, subscribers: int, sub_hz: float,
                 realtime: bool) -> dict[str, Any]:
    cfg = daemon_config(tmp, link)
    # late cycles are counted, not faulted on: a loaded machine must not end the measurement
    cfg = replace(cfg, web=WebSettings(port=0, client_queue=256),
                  control=replace(cfg.control, late_fault_cycles=10_000))
    daemon = Daemon(cfg, shape_hz=0.0, online_correction=False,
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
        assert daemon.web is not None
        url = f"ws://127.0.0.1:{daemon.web.port}/ws"
        clock = WireClock(daemon)
        base = await _phase(daemon, clock, url, 0, sub_hz, seconds)
        loaded = await _phase(daemon, clock, url, subscribers, sub_hz, seconds)
        return {"baseline": base, "subscribed": loaded}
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
    p.add_argument("--clients", metavar="URL", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.clients:
        asyncio.run(_clients(args.clients, args.subscribers, args.sub_hz, args.seconds))
        return 1  # not reached: _clients exits
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="fo-web-") as tmpdir:
        tmp = Path(tmpdir)
        if args.link:
            res = asyncio.run(_bench(args.link, tmp, args.seconds, args.subscribers,
                                     args.sub_hz, args.realtime))
        else:
            emu, info = start_emulator(args.seed, tmp / "truth.json", tmp / "emulate.log")
            if args.realtime:  # the emulator blocks on a timerfd between SYNCs
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(emu.pid, os.SCHED_FIFO, os.sched_param(20))
            try:
                res = asyncio.run(_bench(info["link"], tmp, args.seconds,
                                         args.subscribers, args.sub_hz, args.realtime))
            finally:
                stop_process(emu)
    b, s = res["baseline"], res["subscribed"]
    lat99 = s["latency"]["p99_ms"]
    ratio = (s["compute_p99_us"] / b["compute_p99_us"]
             if s["compute_p99_us"] and b["compute_p99_us"] else None)
    ok_lat = lat99 is not None and lat99 <= TARGET_LATENCY_P99_MS
    ok_late = s["late_fraction"] is not None and s["late_fraction"] <= TARGET_LATE
    ok_ratio = ratio is not None and ratio <= TARGET_COMPUTE_RATIO
    figures = {
        **res,
        "compute_p99_ratio_subscribed_to_baseline": ratio,
        "target_latency_p99_ms": TARGET_LATENCY_P99_MS,
        "target_late_fraction": TARGET_LATE,
        "target_compute_p99_ratio": TARGET_COMPUTE_RATIO,
        "met": ok_lat and ok_late and ok_ratio,
        "loadavg": [round(x, 2) for x in load0],
        "loadavg_end": [round(x, 2) for x in os.getloadavg()],
    }

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f} ms"

    rows = []
    for name, ph in (("0 subscribers", b), (f"{s['subscribers']} subscribers", s)):
        rows += [
            (f"{name}: latency p50 / p99", f"{ms(ph['latency']['p50_ms'])} / "
             f"{ms(ph['latency']['p99_ms'])}", f"p99 <= {TARGET_LATENCY_P99_MS:g} ms",
             verdict((ph["latency"]["p99_ms"] or 1e9) <= TARGET_LATENCY_P99_MS)),
            (f"{name}: targets on the wire / sent",
             f"{ph['targets_on_wire']} / {ph['targets_sent']} ({ph['refused']} refused)", "", ""),
            (f"{name}: loop compute p50 / p99", f"{ph['compute_p50_us']} / "
             f"{ph['compute_p99_us']} us", "", ""),
            (f"{name}: late cycles", f"{ph['late']} / {ph['cycles']}",
             f"<= {TARGET_LATE:.0%}", verdict((ph["late_fraction"] or 0) <= TARGET_LATE)),
            (f"{name}: events received / expected", f"{ph['events']} / {ph['events_expected']}",
             "", ""),
        ]
    rows.append(("compute p99 ratio (subscribed / 0)", "-" if ratio is None else f"{ratio:.2f}",
                 f"<= {TARGET_COMPUTE_RATIO:g}", verdict(ok_ratio)))
    rows.append(("load average", f"{load0[0]:.2f} (1 min)", "", ""))
    emit("web: stream latency and loop cost with subscribers", figures, rows, as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
