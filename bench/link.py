"""Sustained 24-axis cycle rate over the real links, against the emulated module in real time.

For each link the emulator's SYNC rate is raised step by step; at each rate
the host runs ``ModuleSession.cycle()`` for ``--seconds`` (commands answer
every feedback at once). A rate is *sustained* when at least 99 % of the
module's SYNCs gave a complete cycle (every board's feedback in time, no
SYNC skipped). Links:

* serial: ``fo emulate --serial`` in its own process (timerfd clock) on a
  pty; ratio to the USB full-speed budget row;
* classic CAN 1 Mbit/s and CAN FD 1/5 Mbit/s: the emulator on a python-can
  ``virtual`` bus, which only works inside one process, so it runs in a
  thread of the bench process (sharing the GIL with the host: a handicap a
  real bus does not have); ratios to the budget rows of
  ``protocol.reference.budget_rows()``;
* slcan: classic CAN 1 Mbit/s behind an SLCAN adapter, ``fo emulate --slcan``
  in its own process on a pty, reached through python-can's own ``slcan``
  interface (the ASCII lines cross the pty at USB full-speed cost); ratio to
  the classic limit, host latency p50/p99 at its highest sustained step (else
  its lowest step that ran).

* monitor: ``fo monitor LINK --json`` in its own process on ``fo emulate --serial``
  (1 kHz, another process; issue 12.7): messages decoded and printed per second,
  their share of what the module sent, and the drops (CRC, sequence gaps,
  undecodable records, inbox overflows).

Host latency (last feedback -> commands sent) p50/p99 is taken at the serial
1 kHz step (target p99 < 300 us). Targets: >= 1 kHz over serial, >= 80 % of
the classic-CAN limit (virtual bus and slcan; the limit is the classic layout's
19 frames a cycle, docs/link.md "Bus budget").

    python bench/link.py [--json] [--seconds S] [--quick]
                         [--only serial,classic,fd,slcan,monitor]
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np

from bench._report import emit, parser, verdict
from fo_firmware_host.errors import HostError
from fo_firmware_host.session import ModuleSession, make_command
from protocol.link_url import CanLink
from protocol.reference import budget_rows

TARGET_SERIAL_HZ = 1000.0
TARGET_CLASSIC_RATIO = 0.8
TARGET_P99_US = 300.0
SUSTAINED = 0.99


async def measure(url: str, rate: float, seconds: float) -> dict[str, Any]:
    """Run cycles for ``seconds`` at the module's SYNC ``rate``; figures of the run."""
    s = await ModuleSession.open(url, boards=range(1, 7), sync_hz=rate, connect_timeout=2.0)
    try:
        await s.start()
        cmds = [make_command(n, [0.05] * 4) for n in s.nodes()]
        await s.cycle()
        for _ in range(int(rate * 0.2)):  # settle
            await s.cycle(cmds)
        stats = s.stats
        base_missing = stats.missing_feedback
        lat_count = stats.feedback_to_command.count
        await s.cycle(cmds)
        base_skipped = stats.sync_missed
        complete = cycles = 0
        loop = asyncio.get_running_loop()
        t_end = loop.time() + seconds
        while loop.time() < t_end:
            last = await s.cycle(cmds)
            cycles += 1
            complete += last.complete and not last.skipped
        syncs = max(cycles + stats.sync_missed - base_skipped, 1)
        samples = stats.feedback_to_command.samples()
        fresh = samples[-min(len(samples), stats.feedback_to_command.count - lat_count):]
        p50, p99 = (np.percentile(fresh, [50, 99]) * 1e6) if len(fresh) else (None, None)
        return {"rate_hz": rate, "cycles": cycles, "syncs": syncs,
                "complete_share": complete / syncs,
                "missing": stats.missing_feedback - base_missing,
                "skipped": stats.sync_missed - base_skipped,
                "achieved_hz": complete / seconds,
                "latency_p50_us": None if p50 is None else round(float(p50), 1),
                "latency_p99_us": None if p99 is None else round(float(p99), 1)}
    finally:
        await s.close()


def serial_server(rate: float, link: str = "--serial") -> tuple[subprocess.Popen[str], str]:
    """``fo emulate --serial`` (or ``link``: ``--slcan``) in its own process; (process, URL)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", link, "--json",
         "--sync-hz", str(rate)],
        stdout=subprocess.PIPE, text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.stdout is not None
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise RuntimeError(f"fo emulate {link} did not start")
    return proc, json.loads(line)["link"]


async def run_serial(rate: float, seconds: float, link: str = "--serial") -> dict[str, Any]:
    proc, url = serial_server(rate, link)
    try:
        return await measure(url, rate, seconds)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:  # a loaded machine: do not let one step end the run
            print(f"  fo emulate {link} did not stop in 10 s: killed", file=sys.stderr)
            proc.kill()
            proc.wait(5)


async def run_can(rate: float, seconds: float, *, fd: bool, channel: str) -> dict[str, Any]:
    from hil_mock.bus import LinkKind
    from hil_mock.module import ModuleConfig
    from hil_mock.server import EmulatorThread

    kind = LinkKind.FD if fd else LinkKind.CLASSIC
    cfg = ModuleConfig(sync_hz=rate, link=kind)
    with EmulatorThread(cfg, CanLink("virtual", channel, fd=fd)) as emu:
        return await measure(emu.url, rate, seconds)


async def sweep(name: str, rates: list[float], run: Any) -> tuple[float, list[dict[str, Any]]]:
    """The highest sustained rate among ``rates`` (every step runs: load can spoil one)."""
    best, runs = 0.0, []
    for rate in rates:
        try:
            fig = await run(rate)
        except HostError as exc:
            fig = {"rate_hz": rate, "error": str(exc), "complete_share": 0.0}
        runs.append(fig)
        print(f"  {name} {rate:7.0f} Hz: complete {fig['complete_share'] * 100:5.1f} %"
              f"  p99 {fig.get('latency_p99_us')} us", file=sys.stderr)
        if fig["complete_share"] >= SUSTAINED:
            best = max(best, rate)
    return best, runs


def run_monitor(seconds: float, rate: float = 1000.0) -> dict[str, Any]:
    """``fo monitor`` (its own process, every message printed as JSON) on ``fo emulate
    --serial`` (another): messages decoded per second against what the module sent."""
    proc, url = serial_server(rate)
    try:
        with tempfile.TemporaryFile("w+") as out:
            subprocess.run([sys.executable, "-m", "tools.cli", "monitor", url, "--json",
                            "--duration", str(seconds)], stdout=out, check=True,
                           cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                           timeout=seconds + 60)
            out.seek(0)
            last = out.readlines()[-1]
    finally:
        proc.terminate()
        proc.wait(10)
    summary = json.loads(last)["summary"]
    link = summary["link"]
    # at rate Hz the module sends a SYNC and 6 Feedback records per cycle, plus heartbeats
    # (the first read also drains what the pty held before the monitor opened it)
    return {"rate_hz": rate, "seconds": summary["seconds"], "decoded_per_s": summary["per_s"],
            "module_sends_per_s": rate * 7 + 60,
            "dropped": {k: link.get(k, 0) for k in ("crc_errors", "seq_gaps", "decode_errors",
                                                   "rx_overflows")}}


async def main_async(seconds: float, quick: bool, only: set[str]) -> dict[str, Any]:
    rows = budget_rows()
    classic_limit, fd_limit, serial_limit = rows[1][3], rows[2][3], rows[3][3]
    fractions = [0.5, 0.8, 0.9, 0.95] if quick else [0.5, 0.7, 0.8, 0.85, 0.9, 0.95]
    serial_rates = [500.0, 1000.0, 1500.0] if quick else [500.0, 1000.0, 1500.0, 2000.0,
                                                          2500.0, 3000.0]

    async def sweep_if(name: str, rates: list[float], run: Any
                       ) -> tuple[float, list[dict[str, Any]]]:
        return await sweep(name, rates, run) if name in only else (0.0, [])

    serial_best, serial_runs = await sweep_if("serial", serial_rates,
                                              lambda r: run_serial(r, seconds))
    counter = iter(range(1000))
    classic_best, classic_runs = await sweep_if(
        "classic", [round(f * classic_limit) for f in fractions],
        lambda r: run_can(r, seconds, fd=False, channel=f"bench-c{next(counter)}"))
    fd_best, fd_runs = await sweep_if(
        "fd", [round(f * fd_limit) for f in fractions],
        lambda r: run_can(r, seconds, fd=True, channel=f"bench-f{next(counter)}"))
    slcan_fractions = [0.3, 0.5, 0.8] if quick else [0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    slcan_best, slcan_runs = await sweep_if(
        "slcan", [round(f * classic_limit) for f in slcan_fractions],
        lambda r: run_serial(r, seconds, "--slcan"))
    at_best = next((r for r in slcan_runs if r.get("rate_hz") == slcan_best),  # else the first
                   next((r for r in slcan_runs if "error" not in r), None))   # step that ran
    monitor = run_monitor(max(seconds, 2.0)) if "monitor" in only else None
    at_1k = next((r for r in serial_runs if r["rate_hz"] == 1000.0 and "error" not in r), None)
    p50 = at_1k["latency_p50_us"] if at_1k else None
    p99 = at_1k["latency_p99_us"] if at_1k else None
    return {
        "serial_sustained_hz": serial_best,
        "serial_sustained_hz_target": TARGET_SERIAL_HZ,
        "serial_limit_hz": round(serial_limit),
        "serial_ratio_to_limit": round(serial_best / serial_limit, 3),
        "classic_sustained_hz": classic_best,
        "classic_limit_hz": round(classic_limit),
        "classic_ratio_to_limit": round(classic_best / classic_limit, 3),
        "classic_ratio_to_limit_target": TARGET_CLASSIC_RATIO,
        "fd_sustained_hz": fd_best,
        "fd_limit_hz": round(fd_limit),
        "fd_ratio_to_limit": round(fd_best / fd_limit, 3),
        "slcan_sustained_hz": slcan_best,
        "slcan_ratio_to_limit": round(slcan_best / classic_limit, 3),
        "slcan_ratio_to_limit_target": TARGET_CLASSIC_RATIO,
        "slcan_ratio_to_virtual_classic": (round(slcan_best / classic_best, 3)
                                           if classic_best else None),
        "slcan_latency_p50_us": at_best["latency_p50_us"] if at_best else None,
        "slcan_latency_p99_us": at_best["latency_p99_us"] if at_best else None,
        "latency_p50_us": p50,
        "latency_p99_us": p99,
        "latency_p99_us_target": TARGET_P99_US,
        "monitor_serial_1khz": monitor,
        "seconds_per_step": seconds,
        "runs": {"serial": serial_runs, "classic": classic_runs, "fd": fd_runs,
                 "slcan": slcan_runs},
    }


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--seconds", type=float, default=2.0, help="measured seconds per rate step")
    p.add_argument("--quick", action="store_true", help="fewer rate steps")
    p.add_argument("--only", default="serial,classic,fd,slcan,monitor",
                   help="links to run, comma-separated (default: all)")
    args = p.parse_args()
    fig = asyncio.run(main_async(args.seconds, args.quick, set(args.only.split(","))))
    p99 = fig["latency_p99_us"]
    rows = [
        ("serial (pty) sustained cycle rate", f"{fig['serial_sustained_hz']:.0f} Hz",
         ">= 1000 Hz", verdict(fig["serial_sustained_hz"] >= TARGET_SERIAL_HZ)),
        ("  ratio to USB full-speed limit", f"{fig['serial_ratio_to_limit']:.2f}"
         f" of {fig['serial_limit_hz']} Hz", "", ""),
        ("classic CAN 1 Mbit/s sustained", f"{fig['classic_sustained_hz']:.0f} Hz", "", ""),
        ("  ratio to classic limit", f"{fig['classic_ratio_to_limit']:.2f}"
         f" of {fig['classic_limit_hz']} Hz", ">= 0.80",
         verdict(fig["classic_ratio_to_limit"] >= TARGET_CLASSIC_RATIO)),
        ("CAN FD 1/5 Mbit/s sustained", f"{fig['fd_sustained_hz']:.0f} Hz", "", ""),
        ("classic CAN over slcan (pty, other process)", f"{fig['slcan_sustained_hz']:.0f} Hz",
         "", ""),
        ("  ratio to classic limit", f"{fig['slcan_ratio_to_limit']:.2f}"
         f" of {fig['classic_limit_hz']} Hz", ">= 0.80",
         verdict(fig["slcan_ratio_to_limit"] >= TARGET_CLASSIC_RATIO)),
        ("  host latency p50 / p99 (slcan, best step)",
         f"{fig['slcan_latency_p50_us']} / {fig['slcan_latency_p99_us']} us", "", ""),
        ("  ratio to FD limit", f"{fig['fd_ratio_to_limit']:.2f} of {fig['fd_limit_hz']} Hz",
         "", ""),
        ("host latency feedback->command p50 (serial 1 kHz)", f"{fig['latency_p50_us']} us",
         "", ""),
        ("host latency feedback->command p99 (serial 1 kHz)", f"{p99} us", "< 300 us",
         verdict(p99 is not None and p99 < TARGET_P99_US)),
    ]
    mon = fig["monitor_serial_1khz"]
    if mon is not None:
        rows.append(("fo monitor on fo emulate --serial 1 kHz: decoded",
                     f"{mon['decoded_per_s']:.0f} msg/s (module sends "
                     f"{mon['module_sends_per_s']:.0f})",
                     "", ""))
        rows.append(("  dropped (crc, seq gaps, undecodable, overflow)",
                     " / ".join(str(v) for v in mon["dropped"].values()), "0",
                     verdict(not any(mon["dropped"].values()))))
    emit("link: 24-axis cycles against the emulated module, real time", fig, rows,
         as_json=args.json)


if __name__ == "__main__":
    main()
