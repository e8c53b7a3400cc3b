"""`fo daemon`: the service that drives the motor module and serves the local API.

    fo daemon --config /etc/fo/daemon.toml            the configured link
    fo daemon --config daemon.toml --link emu://       the emulated module, in process
    fo daemon --link serial:///dev/pts/5 --socket /tmp/fo/daemon.sock --tables DIR --table T.fot
    fo daemon --config daemon.toml --realtime --cpus 1  SCHED_FIFO, memory locked, GC out of
                                                       the cycle (over the config's [realtime])
    fo daemon --link emu:// --web 127.0.0.1:8080       plus the live page and the WebSocket API

Logs go to stderr (journald-friendly). SIGTERM stops cleanly (ramp down,
motors off, telemetry flushed, exit 0); SIGHUP reloads the table; SIGUSR1 is
an e-stop. Heavy imports happen inside the command.
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tools._args import finite, input_dir, input_file, link_url, output_dir, socket_path

if TYPE_CHECKING:
    from fo_firmware_host.daemon.config import DaemonConfig
    from fo_firmware_host.realtime import RealtimeRequest


def _listen(text: str) -> str:
    from fo_firmware_host.daemon.config import parse_listen

    try:
        parse_listen(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _config(args: argparse.Namespace) -> DaemonConfig:
    from fo_firmware_host.daemon.config import (
        DaemonConfig,
        TelemetrySettings,
        WebSettings,
        load_config,
        parse_listen,
    )

    cfg = load_config(args.config) if args.config else DaemonConfig()
    if args.link:
        cfg = cfg.with_link(args.link)
    if args.socket:
        cfg = replace(cfg, api=replace(cfg.api, socket=Path(args.socket).resolve()))
    if args.tables:
        cfg = replace(cfg, tables=Path(args.tables).resolve())
    if args.table:
        cfg = replace(cfg, table=args.table)
    if args.calibration:
        cfg = replace(cfg, calibration=Path(args.calibration).resolve())
    if args.telemetry:
        cfg = replace(cfg, telemetry=replace(cfg.telemetry, directory=Path(args.telemetry)))
    if args.no_telemetry:
        cfg = replace(cfg, telemetry=TelemetrySettings(enabled=False))
    if args.web:
        host, port = parse_listen(args.web)
        web = replace(cfg.web or WebSettings(), host=host, port=port)
        if (why := web.check()) is not None:
            raise SystemExit(f"fo daemon --web {args.web}: {why}")
        cfg = replace(cfg, web=web)
    return cfg


def setup_logging(verbose: bool) -> None:
    """Log lines on stderr; with the journald priority prefix when stderr is the journal."""
    from fo_firmware_host.systemd import JournalFormatter, stderr_is_journal

    handler = logging.StreamHandler(sys.stderr)
    form = "%(levelname)s %(name)s: %(message)s"
    handler.setFormatter(JournalFormatter(form) if stderr_is_journal() else
                         logging.Formatter(form))
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, handlers=[handler])


def realtime_request(args: argparse.Namespace, cfg: DaemonConfig) -> RealtimeRequest | None:
    """The real-time set-up the flags ask for, which replaces the config's ``[realtime]`` but
    for its GC guard and its CPU wake-up latency; None without a real-time flag: the
    config's ``[realtime]`` holds (its defaults: the GC guard and the user tuning). The user
    tuning being the flags' default too, a config's ``policy = "fifo"`` used to be replaced
    by it: ``fo demo``'s daemon ran under normal scheduling (issue 14). ``--rt-priority``,
    ``--no-rt-kernel-workers`` and ``--cpu-latency-us`` alone adjust the section (they used
    to be ignored)."""
    from fo_firmware_host.realtime import request_from_args

    if not (args.realtime or args.rt_policy or args.cpus is not None or not args.user_tuning):
        adjust: dict[str, Any] = {}  # the flags that adjust the section rather than replace it
        if args.rt_priority is not None:
            adjust["priority"] = args.rt_priority
        if not args.rt_kernel_workers:
            adjust["kernel_workers"] = None
        if args.cpu_latency_us is not None:
            adjust["cpu_latency_us"] = args.cpu_latency_us
        return replace(cfg.realtime.request(), **adjust) if adjust else None
    realtime = request_from_args(args)
    latency = cfg.realtime.cpu_latency_us if args.cpu_latency_us is None else args.cpu_latency_us
    return replace(realtime, freeze_gc=realtime.freeze_gc or cfg.realtime.gc,
                   cpu_latency_us=latency)


def _run(args: argparse.Namespace) -> int:
    from fo_firmware_host.daemon.service import run_daemon

    setup_logging(args.verbose)
    cfg = _config(args)
    return run_daemon(cfg, shape_hz=args.shape_hz, online_correction=not args.no_correction,
                      realtime=realtime_request(args, cfg))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo daemon`."""
    from fo_firmware_host.realtime import add_arguments

    p = subparsers.add_parser("daemon", help="drive the motor module and serve the local API")
    p.add_argument("--config", type=input_file, metavar="FILE",
                   help="daemon TOML config (default: built-in)")
    p.add_argument("--link", type=link_url, metavar="URL", help="link URL over the config's (e.g. emu://)")
    p.add_argument("--socket", type=socket_path, metavar="PATH",
                   help="API socket over the config's")
    p.add_argument("--tables", type=input_dir, metavar="DIR",
                   help="table directory over the config's")
    p.add_argument("--table", metavar="FILE.fot", help="table to load at start")
    p.add_argument("--calibration", type=input_file, metavar="FILE",
                   help="calibration file over the config's")
    p.add_argument("--telemetry", type=output_dir, metavar="DIR",
                   help="telemetry directory over the config's")
    p.add_argument("--no-telemetry", action="store_true", help="record no telemetry")
    p.add_argument("--web", metavar="HOST:PORT", type=_listen,
                   help="serve the live page and the WebSocket API there (over [web] listen; "
                        "a non-loopback HOST needs the config's [web] token)")
    p.add_argument("--shape-hz", type=finite(0.1, 1000, or_zero=True), default=25.0,
                   help="live-shape (forward kinematics) rate, Hz; 0 disables (default 25)")
    p.add_argument("--no-correction", action="store_true",
                   help="no online warm re-solve of interpolated surface targets")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_arguments(p)
    p.set_defaults(func=_run)
