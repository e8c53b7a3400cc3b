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
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fo_firmware_host.daemon.config import DaemonConfig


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


def _run(args: argparse.Namespace) -> int:
    from fo_firmware_host.daemon.service import run_daemon

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")
    from fo_firmware_host.realtime import request_from_args

    cfg = _config(args)
    realtime = request_from_args(args)
    return run_daemon(cfg, shape_hz=args.shape_hz, online_correction=not args.no_correction,
                      realtime=None if realtime.empty else realtime)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo daemon`."""
    from fo_firmware_host.realtime import add_arguments

    p = subparsers.add_parser("daemon", help="drive the motor module and serve the local API")
    p.add_argument("--config", metavar="FILE", help="daemon TOML config (default: built-in)")
    p.add_argument("--link", metavar="URL", help="link URL over the config's (e.g. emu://)")
    p.add_argument("--socket", metavar="PATH", help="API socket over the config's")
    p.add_argument("--tables", metavar="DIR", help="table directory over the config's")
    p.add_argument("--table", metavar="FILE.fot", help="table to load at start")
    p.add_argument("--calibration", metavar="FILE", help="calibration file over the config's")
    p.add_argument("--telemetry", metavar="DIR", help="telemetry directory over the config's")
    p.add_argument("--no-telemetry", action="store_true", help="record no telemetry")
    p.add_argument("--web", metavar="HOST:PORT", type=_listen,
                   help="serve the live page and the WebSocket API there (over [web] listen; "
                        "a non-loopback HOST needs the config's [web] token)")
    p.add_argument("--shape-hz", type=float, default=25.0,
                   help="live-shape (forward kinematics) rate, Hz; 0 disables (default 25)")
    p.add_argument("--no-correction", action="store_true",
                   help="no online warm re-solve of interpolated surface targets")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_arguments(p)
    p.set_defaults(func=_run)
