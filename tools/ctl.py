"""`fo ctl`: talk to a running `fo daemon` over its local API.

    fo ctl status | enable | disable | estop | clear-fault
    fo ctl load-table FILE.fot
    fo ctl goto-shape (SHAPE | --entry N | --angles A,B,... | --surface KIND:K=V,...)
                      [--duration S] [--takeover]
    fo ctl play SHAPE... [--dwell S] [--duration S] [--loop] [--takeover]   runs on after exit
    fo ctl stream-shapes [FILE|-] [--rate HZ] [--takeover]   each line: a shape or 24 angles
    fo ctl render (SHAPE | --angles A,B,... | --surface KIND:K=V,...) --stiffness N/M
                  [--damping NS/M] [--takeover]        the shape yields under the hand
    fo ctl set-gains [--kp X] [--ki X] [--kd X] [--axes 0,1,...] [--takeover]
    fo ctl subscribe [--rate HZ] [--count N]                  telemetry events as JSON lines
    fo ctl watch [--rate HZ]                                   live terminal view

Common options: ``--socket PATH`` (default: ``$FO_SOCKET``, else the
daemon's default path), ``--tcp HOST:PORT --token-file FILE`` for the
loopback listener, ``--json`` (print the reply's JSON), ``--timeout S``.
An error reply prints one line (or the error JSON with ``--json``) and exits 2.
Heavy imports (rich, the client) happen inside the commands.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fo_firmware_host import strict_json
from tools._args import count, finite, input_file, input_stream

if TYPE_CHECKING:
    from fo_firmware_host.daemon.client import ApiClient


def _floats(text: str) -> list[float]:
    return [finite()(x) for x in text.replace(",", " ").split()]


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of integers: {text!r}") from None


def _surface(text: str) -> dict[str, Any]:
    """``sphere:rho=3`` or ``paraboloid:A=4,B=2`` -> the API's surface object."""
    kind, _, rest = text.partition(":")
    out: dict[str, Any] = {"kind": kind}
    for part in filter(None, rest.split(",")):
        key, eq, value = part.partition("=")
        if not eq:
            raise argparse.ArgumentTypeError(f"expected KEY=VALUE in {text!r}")
        out[key.strip()] = finite()(value)
    return out


def _gain(text: str) -> float | list[float]:
    values = _floats(text)
    return values[0] if len(values) == 1 else values


def _tcp(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", count(1, 65535)(port)


def _client(args: argparse.Namespace) -> ApiClient:
    from fo_firmware_host.daemon.client import ApiClient

    token = None
    if args.token_file is not None:
        token = Path(args.token_file).read_text().strip()
    return ApiClient(args.socket, tcp=args.tcp, token=token, timeout=args.timeout).connect()


def _print_result(args: argparse.Namespace, op: str, result: dict[str, Any]) -> None:
    if args.json:
        print(strict_json.dumps({"ok": True, "op": op, "result": result}))
        return
    if op == "status":
        _print_status(result)
        return
    if not result:
        print(f"{op}: ok")
        return
    print(f"{op}: ok")
    for key, value in result.items():
        shown = strict_json.dumps(value) if isinstance(value, (dict, list)) else value
        print(f"  {key}: {shown}")


def _print_status(result: dict[str, Any]) -> None:
    state = result.get("state", "?")
    reason = result.get("reason", "")
    print(f"state: {state}" + (f" ({reason})" if reason else ""))
    for key, value in result.items():
        if key in ("state", "reason"):
            continue
        if isinstance(value, dict):
            inner = ", ".join(f"{k}={v}" for k, v in value.items())
            print(f"{key}: {inner}")
        else:
            print(f"{key}: {value}")


def _one(args: argparse.Namespace, op: str, **fields: Any) -> int:
    from fo_firmware_host.daemon.api import ApiError

    with _client(args) as client:
        try:
            result = client.request(op, **fields)
        except ApiError as exc:
            if args.json:
                error = {"code": exc.code.value, "message": exc.message}
                print(strict_json.dumps({"ok": False, "op": op, "error": error}))
                return 2
            raise
    _print_result(args, op, result)
    return 0


def _simple(op: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        return _one(args, op)

    return run


def _load_table(args: argparse.Namespace) -> int:
    return _one(args, "load-table", table=args.table)


def _goto(args: argparse.Namespace) -> int:
    return _one(args, "goto-shape", shape=args.shape, entry=args.entry, angles=args.angles,
                surface=args.surface, duration_s=args.duration, takeover=args.takeover or None)


def _render(args: argparse.Namespace) -> int:
    return _one(args, "render", shape=args.shape, angles=args.angles, surface=args.surface,
                stiffness_n_per_m=args.stiffness, damping_n_s_per_m=args.damping,
                takeover=args.takeover or None)


def _play(args: argparse.Namespace) -> int:
    return _one(args, "play", shapes=args.shapes, dwell_s=args.dwell, duration_s=args.duration,
                loop=args.loop or None, takeover=args.takeover or None)


def _set_gains(args: argparse.Namespace) -> int:
    return _one(args, "set-gains", kp=args.kp, ki=args.ki, kd=args.kd, axes=args.axes,
                takeover=args.takeover or None)


def stream_targets(lines: Iterable[str]) -> Iterator[dict[str, Any]]:
    """stream-shapes fields from text lines: a shape name, or numbers (joint angles, rad)."""
    for raw in lines:
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            yield {"angles": _floats(line)}
        except argparse.ArgumentTypeError:
            yield {"shape": line}


def _stream(args: argparse.Namespace) -> int:
    from fo_firmware_host.daemon.api import ApiError

    source = sys.stdin if args.file in (None, "-") else open(args.file)  # noqa: SIM115
    period = 1.0 / args.rate
    sent = errors = 0
    with _client(args) as client:
        next_t = time.monotonic()
        takeover = args.takeover or None
        for fields in stream_targets(source):
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            next_t = max(next_t + period, time.monotonic())
            try:
                client.request("stream-shapes", takeover=takeover, **fields)
                sent += 1
                takeover = None
            except ApiError as exc:
                errors += 1
                print(f"fo ctl stream-shapes: {exc}", file=sys.stderr)
                if exc.code.value in ("busy", "bad-state"):
                    break
    if source is not sys.stdin:
        source.close()
    if args.json:
        print(strict_json.dumps({"ok": errors == 0, "op": "stream-shapes", "sent": sent,
                                 "errors": errors}))
    else:
        print(f"stream-shapes: {sent} sent, {errors} refused")
    return 0 if errors == 0 else 2


def _subscribe(args: argparse.Namespace) -> int:
    with _client(args) as client:
        client.request("subscribe", rate_hz=args.rate)
        try:
            for n, event in enumerate(client.events(timeout=args.timeout), 1):
                print(strict_json.dumps(event), flush=True)
                if args.count and n >= args.count:
                    break
        except BrokenPipeError:  # `fo ctl subscribe | head`: the reader has had enough
            # stdout is gone: point it at /dev/null so the interpreter's final flush is quiet
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0


# ---------------------------------------------------------------------------- watch


def _deg(x: Any) -> str:
    return "-" if x is None else f"{float(x) * 57.29577951308232:+7.2f}"


def _num(x: Any, fmt: str) -> str:
    return "-" if x is None else format(float(x), fmt)


STATUS_BITS = {1: "frozen", 2: "FAULT", 4: "sat", 8: "SAT-LONG"}


def render_watch(data: dict[str, Any] | None, *, where: str = "", stale_s: float = 0.0) -> Any:
    """The `fo ctl watch` view of one telemetry event's ``data`` (a rich renderable)."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    if data is None:
        return Text(f"waiting for telemetry from {where} ...", style="yellow")
    state = str(data.get("state", "?"))
    style = {"enabled": "bold green", "idle": "cyan", "fault": "bold red",
             "estop": "bold red reverse"}.get(state, "yellow")
    head = Text()
    head.append(f"{state.upper()}", style=style)
    if data.get("reason"):
        head.append(f"  {data['reason']}")
    head.append("\n")
    loop = [
        ("cycle", data.get("cycle")),
        ("loop", f"{_num(data.get('loop_hz'), '.1f')} Hz"),
        ("late cycles", data.get("late_cycles")),
        ("link errors", data.get("link_errors")),
        ("latency", f"{_num(data.get('latency_us'), '.0f')} us"),
        ("telemetry dropped", data.get("telemetry_dropped")),
    ]
    words = data.get("board_faults") or []
    faults = [
        ("faults", ",".join(data.get("fault_names") or []) or f"{int(data.get('faults') or 0):#x}"),
        ("board faults", " ".join(f"{i}:{w:#x}" for i, w in enumerate(words) if w) or "-"),
        ("missing boards", f"{int(data.get('missing_boards') or 0):#x}"),
    ]
    for line in (loop, faults):
        head.append("   ".join(f"{k}: {v if v is not None else '-'}" for k, v in line) + "\n")
    if stale_s > 2.0:
        head.append(f"no telemetry for {stale_s:.0f} s\n", style="bold yellow")
    axes = data.get("axes") or {}
    table = Table(box=None, pad_edge=False, header_style="bold")
    for title in ("axis", "setpoint deg", "angle deg", "error deg", "tension N", "current A"):
        table.add_column(title, justify="right")
    table.add_column("encoder")
    table.add_column("status")
    n = len(axes.get("angle") or [])
    for i in range(n):
        def col(name: str, i: int = i) -> Any:
            values = axes.get(name) or []
            return values[i] if i < len(values) else None

        status = int(col("status") or 0)
        flags = ",".join(v for k, v in STATUS_BITS.items() if status & k) or "ok"
        verdict = str(col("verdict") or "-")
        err = col("error")
        err_style = "red" if err is not None and abs(float(err)) > 0.0175 else ""
        table.add_row(
            str(i), _deg(col("setpoint")), _deg(col("angle")),
            Text(_deg(err), style=err_style), _num(col("tension"), "+6.2f"),
            _num(col("current"), "+6.3f"),
            Text(verdict, style="" if verdict == "ok" else "red"),
            Text(flags, style="" if flags == "ok" else "red"),
        )
    return Group(head, table)


def _watch(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    from fo_firmware_host.daemon.client import ClientError

    console = Console()
    n = 0
    with _client(args) as client:
        client.request("subscribe", rate_hz=args.rate)
        data: dict[str, Any] | None = None
        last = time.monotonic()
        try:
            with Live(render_watch(None, where=client.where), console=console,
                      refresh_per_second=max(1.0, min(args.rate, 20.0)), transient=False) as live:
                while True:
                    for event in client.events(timeout=0.5):
                        if event.get("method") == "telemetry":
                            data = (event.get("params") or {}).get("data")
                            last = time.monotonic()
                            n += 1
                            break
                    live.update(render_watch(data, where=client.where,
                                             stale_s=time.monotonic() - last))
                    if args.count and n >= args.count:
                        break
        except KeyboardInterrupt:
            pass
        except ClientError as exc:
            console.print(f"[red]{exc}[/red]")
            return 2
    return 0


# ---------------------------------------------------------------------------- parser


def _add_common(p: argparse.ArgumentParser, *, suppress: bool) -> None:
    """The connection/output options, accepted before or after the request name."""

    def default(value: Any) -> Any:
        return argparse.SUPPRESS if suppress else value

    p.add_argument("--socket", type=Path, default=default(None),
                   help="the daemon's Unix socket (default: $FO_SOCKET or the default path)")
    p.add_argument("--tcp", type=_tcp, default=default(None), metavar="HOST:PORT",
                   help="use the loopback TCP listener instead of the socket")
    p.add_argument("--token-file", type=input_file, default=default(None),
                   help="file holding the TCP listener's token")
    p.add_argument("--json", action="store_true", default=default(False),
                   help="print the reply as one JSON object")
    p.add_argument("--timeout", type=finite(0, 86_400, lo_open=True), default=default(5.0),
                   help="reply timeout, s")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo ctl` and its sub-subcommands."""
    parser = subparsers.add_parser("ctl", help="talk to a running fo daemon (local API)",
                                   description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_common(parser, suppress=False)
    sub = parser.add_subparsers(dest="ctl_command", metavar="REQUEST", required=True)

    def add(name: str, func: Callable[[argparse.Namespace], int], help_text: str,
            aliases: tuple[str, ...] = ()) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help_text, aliases=list(aliases))
        _add_common(p, suppress=True)
        p.set_defaults(func=func)
        return p

    add("status", _simple("status"), "state, reason, module and loop figures")
    add("enable", _simple("enable"), "idle -> enabled (hold the current pose)")
    add("disable", _simple("disable"), "enabled -> idle (motors off)")
    add("estop", _simple("estop"), "motors off now; latched until clear-fault")
    add("clear-fault", _simple("clear-fault"), "fault/estop -> checking -> idle")
    p = add("load-table", _load_table, "load a .fot table from the table directory")
    p.add_argument("table", help="file name inside the daemon's table directory")

    p = add("goto-shape", _goto, "move to a shape, table entry, joint angles or surface",
            aliases=("goto",))
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("shape", nargs="?", default=None, help="shape name in the loaded table")
    target.add_argument("--entry", type=count(0), default=None, help="table entry index")
    target.add_argument("--angles", type=_floats, default=None,
                        help="24 joint angles, rad, comma or space separated")
    target.add_argument("--surface", type=_surface, default=None,
                        help="KIND:K=V,... e.g. sphere:rho=3 or paraboloid:A=4,B=2")
    p.add_argument("--duration", type=finite(0), default=None, help="move duration, s")
    p.add_argument("--takeover", action="store_true", default=False,
                   help="take the motion over from another client")

    p = add("render", _render, "go to a shape and render it compliant (stiffness, damping)")
    target = p.add_mutually_exclusive_group(required=True)
    target.add_argument("shape", nargs="?", default=None, help="shape name in the loaded table")
    target.add_argument("--angles", type=_floats, default=None,
                        help="24 joint angles, rad, comma or space separated")
    target.add_argument("--surface", type=_surface, default=None,
                        help="KIND:K=V,... e.g. sphere:rho=-15")
    p.add_argument("--stiffness", type=finite(0, 1e5, lo_open=True), required=True,
                   help="object stiffness, N/m (docs/compliance.md: 100..1000)")
    p.add_argument("--damping", type=finite(0, 1e4), default=None,
                   help="object damping, N s/m (raised to the stability floor)")
    p.add_argument("--takeover", action="store_true", default=False)

    p = add("play", _play, "play shapes in order (the play outlives this command)")
    p.add_argument("shapes", nargs="+")
    p.add_argument("--dwell", type=finite(0), default=None, help="time at each shape, s")
    p.add_argument("--duration", type=finite(0), default=None, help="each move's duration, s")
    p.add_argument("--loop", action="store_true", default=False,
                   help="loop until another motion, disable or estop")
    p.add_argument("--takeover", action="store_true", default=False)

    p = add("stream-shapes", _stream, "stream targets from a file or stdin",
            aliases=("stream",))
    p.add_argument("file", nargs="?", type=input_stream, default=None,
                   help="file of targets (default: stdin)")
    p.add_argument("--rate", type=finite(0, lo_open=True), default=50.0,
                   help="targets per second (<= 100)")
    p.add_argument("--takeover", action="store_true", default=False)

    p = add("set-gains", _set_gains, "change PID gains (one value, or 24)")
    p.add_argument("--kp", type=_gain, default=None)
    p.add_argument("--ki", type=_gain, default=None)
    p.add_argument("--kd", type=_gain, default=None)
    p.add_argument("--axes", type=_ints, default=None, help="only these axes")
    p.add_argument("--takeover", action="store_true", default=False)

    p = add("subscribe", _subscribe, "print telemetry events as JSON lines")
    p.add_argument("--rate", type=finite(0, lo_open=True), default=10.0,
                   help="events per second (<= 100)")
    p.add_argument("--count", type=count(0), default=0, help="stop after N events (0: never)")

    p = add("watch", _watch, "live view: per-axis setpoint, angle, error, tension, faults")
    p.add_argument("--rate", type=finite(0, lo_open=True), default=10.0,
                   help="refresh rate, Hz (<= 100)")
    p.add_argument("--count", type=count(0), default=0, help="stop after N events (0: never)")



__all__ = ["register", "render_watch", "stream_targets"]
