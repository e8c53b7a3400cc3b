"""`fo emulate`: serve the emulated motor module (hil_mock) on a pty or a python-can bus.

    fo emulate --serial [--json]               a pseudo-terminal; prints its path
    fo emulate --can virtual/fo [--fd]         a python-can bus (interface/channel)
    fo emulate ... --control PATH              steer it while it runs (hil_mock.control)
    fo emulate ... --scenario FILE             timed control lines (TOML [[step]] t, command)
    fo emulate ... --realtime [--cpus 1]       SCHED_FIFO, memory locked, GC out of the tick
    fo emulate-ctl PATH CMD...                 one control request: drop=0.01, reset=3,
                                               clear, truth, log 5, help
    fo emulate --slcan [--fd]                  an SLCAN adapter on a pty (can://slcan/dev/pts/N)

Serves until SIGTERM or SIGINT. With ``--json`` the first line on stdout is
one JSON object: ``{"link": "serial:///dev/pts/N", "boards": 6, "axes": 4,
"seed": 0, "serials": [...], "control": PATH|null, "realtime": {...}}``. Each
real-time part the system refuses is one warning line on stderr; serving goes
on; without ``--json`` a second line says what ``--realtime`` got (``real-time
set-up: granted: scheduler fifo:20, ...``). Under a granted real-time policy
each SYNC's frames are written at a fixed instant after it
(``hil_mock.server.RealTimeDriver``, ``hold``); ``--stats`` reports how late they
went out (``sync_write_late``) and the stalls of its own process that moved its
clock on (``stalls``, ``stalled_ms``), its wake-ups and how often it set its timer
(``wakeups``, ``timer_sets``: held and steady, a periodic timer is set only when the
schedule changes). Heavy imports happen inside the command so that
every other `fo` command stays quick to start.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from fo_firmware_host import strict_json
from protocol.errors import FOError
from protocol.link_url import MAX_SYNC_HZ
from protocol.schema import CLASSIC_SYNC_HZ
from tools._args import MAX_AXES, MAX_SECONDS, count, finite, input_file, output_file

if TYPE_CHECKING:
    from protocol.link_url import CanLink


class EmulateError(FOError):
    """`fo emulate` was given options it cannot serve."""


def _run(args: argparse.Namespace) -> int:
    from hil_mock.bus import LinkKind
    from hil_mock.faults import FaultInjector
    from hil_mock.module import ModuleConfig, MotorModule, serial_numbers
    from hil_mock.server import run_server
    from hil_mock.truth import write_truth_json

    link: str | CanLink
    if args.can or args.slcan:
        kind = LinkKind.FD if args.fd else LinkKind.CLASSIC
        if kind is LinkKind.CLASSIC and args.axes != 4:
            raise EmulateError("classic CAN boards have 4 axes (use --fd for other counts)")
        link = "slcan" if args.slcan else _can_link(args)
    else:
        kind = LinkKind.SERIAL
        link = "serial"
    if args.sync_hz is None:  # classic CAN cannot carry 1 kHz (docs/link.md, "Bus budget")
        args.sync_hz = CLASSIC_SYNC_HZ if kind is LinkKind.CLASSIC else 1000.0
    config = ModuleConfig(boards=args.boards, axes=args.axes, seed=args.seed,
                          sync_hz=args.sync_hz, link=kind, bitrate=args.bitrate,
                          data_bitrate=args.data_bitrate, plant_file=args.plant)
    try:
        module = MotorModule(config)
    except ValueError as exc:
        raise EmulateError(str(exc)) from None
    injector = FaultInjector(module, args.faults) if args.faults else None
    control = scenario = None
    if args.control or args.scenario:
        from hil_mock.control import Control
        from hil_mock.scenario import load_scenario, schedule

        control = Control(module, injector or FaultInjector(module))
        injector = control.injector
        control.record_finger = bool(args.truth)
        if args.scenario:
            scenario = load_scenario(args.scenario, set(control.commands))
            schedule(scenario, control)
        from hil_mock.fingertip import warm_up

        warm_up()  # before the real-time set-up: a first finger command must not stall SYNC
    if args.truth:
        write_truth_json(args.truth, module.params)
    grant, guard = _realtime(args)

    def ready(url: str) -> None:
        if args.json:
            info: dict[str, Any] = {"link": url, "boards": args.boards, "axes": args.axes,
                                    "seed": args.seed,
                                    "serials": serial_numbers(args.seed, args.boards),
                                    "sync_hz": args.sync_hz, "pid": _pid(),
                                    "control": args.control,
                                    "realtime": grant.as_dict() if grant else None}
            print(strict_json.dumps(info), flush=True)
        else:
            print(f"emulating {args.boards} boards x {args.axes} axes on {url}", flush=True)
            if grant is not None:
                print(f"real-time set-up: {grant_text(grant.as_dict())}", flush=True)

    # a SYNC's frames at a fixed instant (a tick thread sleeping to it): under a real-time
    # policy, or the user tuning (its short GIL switch interval lets the thread in when it
    # wakes; without --realtime the event loop's timer made the jitter p50 ~0.7-1 ms)
    hold = grant is not None and (grant.scheduler is not None
                                  or grant.switch_interval_s is not None)
    driver = run_server(module, link, injector=injector, on_ready=ready, clock=args.clock,
                        duration=args.duration, idle=guard.idle if guard else None, hold=hold,
                        spin_s=None if args.spin_us is None else args.spin_us * 1e-6,
                        control_path=args.control, control=control)
    for failed in scenario.failures if scenario is not None else ():
        print(f"fo emulate: warning: scenario step t={failed['t']:g} {failed['command']!r}: "
              f"{failed['error']}", file=sys.stderr, flush=True)
    finger = control.used_finger if control is not None else None
    if args.truth and finger is not None:  # again, with the fingertip's track
        write_truth_json(args.truth, module.params, finger=finger.track_json())
    if args.stats:
        figures = {"syncs": module.stats.syncs, "bus_load": module.bus_load(),
                   "faults": dict(injector.counts) if injector else {},
                   "sync_write_late": driver.sync_lateness(), "sync_hold": driver.held,
                   "stalls": driver.stalls, "stalled_ms": driver.stalled_s * 1e3,
                   "wakeups": driver.wakeups, "timer_sets": driver.timer_sets}
        print(strict_json.dumps({"stats": figures}), file=sys.stderr, flush=True)
    return 0


def _realtime(args: argparse.Namespace) -> tuple[Any, Any]:
    """Apply ``--realtime`` & co. after start-up: (grant or None, armed GcGuard or None)."""
    from fo_firmware_host import realtime

    request = realtime.request_from_args(args)
    if request.empty:
        return None, None
    guard = realtime.GcGuard() if request.freeze_gc else None
    grant = realtime.apply_realtime(request, gc_guard=guard)
    for line in grant.refused:
        print(f"fo emulate: warning: {line}", file=sys.stderr, flush=True)
    return grant, guard


def grant_text(grant: dict[str, Any] | None) -> str:
    """One line for a ``RealtimeGrant.as_dict()``: what was granted, then each refusal."""
    if grant is None:
        return "none reported"
    got = [f"scheduler {grant['scheduler']}" if grant["scheduler"] else None,
           f"CPUs {grant['cpus']}" if grant["cpus"] else None,
           f"{grant['helpers']} helper processes on CPUs {grant['helper_cpus']}"
           if grant.get("helper_cpus") else None,
           "memory locked" if grant["memory_locked"] else None,
           "GC out of the loop" if grant["gc_frozen"] else None,
           f"kernel tty workers {grant['kernel_workers']}" if grant.get("kernel_workers")
           else None,
           f"fair-scheduler slice {grant['fair_slice_s'] * 1e6:.0f} us"
           if grant.get("fair_slice_s") else None,
           f"GIL switch interval {grant['switch_interval_s'] * 1e6:.0f} us"
           if grant.get("switch_interval_s") else None,
           f"CPU wake-up latency {grant['cpu_latency_us']} us"
           if grant.get("cpu_latency_us") is not None else None]
    text = "granted: " + (", ".join(g for g in got if g) or "nothing")
    return text + "".join(f"; refused: {r}" for r in grant["refused"])


def _can_link(args: argparse.Namespace) -> CanLink:
    from protocol.link_url import CanLink

    interface, slash, channel = args.can.partition("/")
    if not slash or not interface or not channel:
        raise EmulateError(f"--can {args.can!r}: expected INTERFACE/CHANNEL (virtual/fo)")
    if interface == "virtual":
        print("fo emulate: note: python-can's virtual bus exists only inside this process; "
              "to reach the module from another process use --slcan", file=sys.stderr)
    return CanLink(interface, channel, args.bitrate, args.fd, args.data_bitrate)


def _pid() -> int:
    import os

    return os.getpid()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo emulate`."""
    p = subparsers.add_parser("emulate", help="serve the emulated motor module (hil_mock)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--serial", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--slcan", action="store_true",
                       help="serve the CAN bus as an SLCAN adapter on a new pseudo-terminal")
    where.add_argument("--can", metavar="IFACE/CHANNEL",
                       help="serve on a python-can bus, e.g. virtual/fo")
    p.add_argument("--json", action="store_true", help="print the link as one JSON line")
    p.add_argument("--plant", type=input_file, metavar="FILE",
                   help="plant file (TOML) over the defaults")
    p.add_argument("--seed", type=count(0, 2**63 - 1), default=0,
                   help="seed of the module (default 0)")
    p.add_argument("--boards", type=count(1, 127), default=6,
                   help="motor-driver boards (default 6)")
    p.add_argument("--axes", type=count(1, MAX_AXES), default=4, help="axes per board (default 4)")
    p.add_argument("--faults", metavar="SPEC", help="fault spec or .toml/.json file")
    p.add_argument("--sync-hz", type=finite(1, MAX_SYNC_HZ, or_zero=True), default=None,
                   help="SYNC rate the module emits (0: the host sends SYNC; default 1000, "
                        f"{CLASSIC_SYNC_HZ:.4g} on classic CAN)")
    p.add_argument("--bitrate", type=count(10_000, 1_000_000), default=1_000_000,
                   help="CAN (nominal) bit rate")
    p.add_argument("--data-bitrate", type=count(1_000_000, 12_000_000), default=5_000_000,
                   help="CAN FD data bit rate")
    p.add_argument("--fd", action="store_true", help="CAN FD (full layout) instead of classic")
    p.add_argument("--truth", type=output_file, metavar="FILE",
                   help="write the plant ground truth JSON at start")
    p.add_argument("--clock", choices=("timerfd", "asyncio"), default="timerfd",
                   help=argparse.SUPPRESS)  # asyncio: the benchmark's baseline
    p.add_argument("--spin-us", type=finite(0, 1000), default=None,
                   help=argparse.SUPPRESS)  # the held write's spun tail (bench/emulator.py)
    p.add_argument("--duration", type=finite(0, MAX_SECONDS, lo_open=True), default=None,
                   help="stop after SECONDS")
    p.add_argument("--stats", action="store_true", help="print counters on stderr at exit")
    p.add_argument("--control", metavar="PATH",
                   help="listen for control requests on this Unix socket (fo emulate-ctl)")
    p.add_argument("--scenario", type=input_file, metavar="FILE",
                   help="run timed control lines from a TOML file ([[step]] t, command)")
    from fo_firmware_host import realtime

    realtime.add_arguments(p)
    p.set_defaults(func=_run)
