"""`fo params`: read, write and save the boards' parameters (protocol.schema PARAMETERS).

    fo params list serial:///dev/ttyACM0               every parameter of every board
    fo params get LINK current_limit_a --board 3 --axis 1
    fo params set LINK watchdog_timeout_ms 200 --board 3
    fo params set LINK current_limit_a 1.2 --save      ... and persist it on the board
    fo params save LINK --board 3                      persist what is in force now

Values are typed (integer, boolean, float) with the schema's unit and range.
A value is parsed and range-checked here before anything is sent; an unknown
name, a bad value or a board's refusal (its ParamError: READ_ONLY,
WRONG_STATE, ...) is one line naming the board and axis. Without ``--board``
every board on the link is addressed, without ``--axis`` every axis of a
per-axis parameter. ``save`` writes ``store_parameters`` = 1: the board keeps
the writable values now in force across reset and power-on (refused while
OPERATIONAL). Each `fo` command connects anew, and connecting re-announces
boards heard only by heartbeat (an NMT reset, see docs/link.md): a value set
without ``--save`` lasts until the next connect, so ``set --save`` writes and
saves in one session. ``--json`` prints one strict-JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
from dataclasses import dataclass
from typing import Any

from fo_firmware_host import strict_json
from protocol.codec import param_to_raw
from protocol.errors import LocalProtocolError
from protocol.schema import PARAMETERS, PARAMETERS_BY_NAME, Parameter, ParamType
from tools._args import count, finite, link_url

_TRUE = {"1": 1.0, "true": 1.0, "yes": 1.0, "on": 1.0,
         "0": 0.0, "false": 0.0, "no": 0.0, "off": 0.0}


def parameter(name: str) -> Parameter:
    """The schema entry named ``name``; LocalProtocolError listing the known names."""
    param = PARAMETERS_BY_NAME.get(name)
    if param is None:
        known = ", ".join(p.name for p in PARAMETERS)
        raise LocalProtocolError(f"unknown parameter {name!r} (known: {known})")
    return param


def parse_value(param: Parameter, text: str) -> float:
    """``text`` as a value of ``param``, range-checked; LocalProtocolError naming both."""
    what = f"parameter {param.name}: {text!r}"
    if param.type is ParamType.BOOL:
        if text.lower() not in _TRUE:
            raise LocalProtocolError(f"{what} is not a boolean (0/1, true/false)")
        return _TRUE[text.lower()]
    try:
        value = float(int(text, 0)) if param.type is ParamType.UINT else float(text)
    except ValueError:
        kind = "an integer" if param.type is ParamType.UINT else "a number"
        raise LocalProtocolError(f"{what} is not {kind}") from None
    try:
        param_to_raw(param, value)
    except LocalProtocolError:
        raise LocalProtocolError(f"{what} outside {_range(param)}") from None
    return value


def _range(param: Parameter) -> str:
    unit = f" {param.unit}" if param.unit else ""
    return f"{param.minimum:.10g}..{param.maximum:.10g}{unit}"


def typed(param: Parameter, value: float) -> int | float | bool:
    """A value as the schema types it (f32 values rounded to the digits they carry)."""
    if param.type is ParamType.BOOL:
        return bool(value)
    if param.type is ParamType.UINT:
        return int(value)
    return float(f"{value:.7g}")


@dataclass(frozen=True)
class Reading:
    """One parameter of one board: its value (one per axis for per-axis parameters)."""

    node: int
    param: Parameter
    axes: tuple[int, ...] | None  # None: a per-board parameter
    values: tuple[float, ...]

    def to_json(self) -> dict[str, Any]:
        p = self.param
        value: Any = ([typed(p, v) for v in self.values] if self.axes is not None
                      else typed(p, self.values[0]))
        return {"board": self.node, "name": p.name, "value": value,
                "axes": list(self.axes) if self.axes is not None else None,
                "type": p.type.value, "unit": p.unit, "minimum": p.minimum,
                "maximum": p.maximum, "writable": p.writable, "doc": p.doc}

    def line(self) -> str:
        p = self.param
        shown = " ".join(str(typed(p, v)) for v in self.values)
        if self.axes is not None:
            shown = f"axes {','.join(map(str, self.axes))}: {shown}"
        access = "rw" if p.writable else "ro"
        return (f"board {self.node}  {p.name:<20} {shown} {p.unit}".rstrip()
                + f"  [{_range(p)}] {access}")


def _boards(session: Any, board: int | None) -> list[int]:
    nodes: list[int] = session.nodes()
    if board is None:
        return nodes
    if board not in nodes:
        raise LocalProtocolError(f"board {board} is not on this link (boards: "
                                 f"{', '.join(map(str, nodes)) or 'none'})")
    return [board]


def _axes(session: Any, node: int, param: Parameter, axis: int | None) -> tuple[int, ...] | None:
    if not param.per_axis:
        return None
    count = session.boards[node].axis_count or 0
    if axis is None:
        return tuple(range(count))
    if not 0 <= axis < count:
        raise LocalProtocolError(f"board {node}: axis {axis} outside 0..{count - 1}")
    return (axis,)


async def run(session: Any, args: argparse.Namespace) -> list[Reading]:
    """Do what ``args`` asks on an open session; the readings after it, in board order."""
    action = args.action
    params = [parameter(args.name)] if action in ("get", "set") else (
        [PARAMETERS_BY_NAME["store_parameters"]] if action == "save" else list(PARAMETERS))
    value = parse_value(params[0], args.value) if action == "set" else 1.0
    wait = args.timeout  # for each reply (the session sends a lost request again)
    out: list[Reading] = []
    for node in _boards(session, args.board):
        for param in params:
            axes = _axes(session, node, param, args.axis)
            values = []
            for ax in axes if axes is not None else (None,):
                if action in ("set", "save"):
                    values.append(await session.write_param(node, param, value, ax,
                                                            timeout=wait))
                else:
                    values.append(await session.read_param(node, param, ax, timeout=wait))
            out.append(Reading(node, param, axes, tuple(values)))
        if action == "set" and args.save:
            await session.write_param(node, "store_parameters", 1.0, timeout=wait)
    return out


async def _main(args: argparse.Namespace) -> list[Reading]:
    from fo_firmware_host.session import ModuleSession

    if args.action in ("get", "set"):
        param = parameter(args.name)  # refused before the link is opened
        if args.action == "set":
            parse_value(param, args.value)
    session = await ModuleSession.open(args.link, connect_timeout=args.timeout,
                                       require_all=False)
    try:
        return await run(session, args)
    finally:
        await session.close()


def _command(args: argparse.Namespace) -> int:
    readings = asyncio.run(_main(args))
    if args.json:
        print(strict_json.dumps({"link": args.link, "action": args.action,
                                 "parameters": [r.to_json() for r in readings]}))
    else:
        for r in readings:
            print(r.line() if args.action != "save"
                  else f"board {r.node}: parameters saved (kept across reset and power-on)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fo params`` (list, get, set, save) to the `fo` parser."""
    p = subparsers.add_parser("params", help="read, write and save board parameters",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for action, help_text in (("list", "every parameter"), ("get", "one parameter"),
                              ("set", "write one parameter (range-checked first)"),
                              ("save", "persist the values in force on the board")):
        a = actions.add_parser(action, help=help_text)
        a.add_argument("link", type=link_url, metavar="LINK",
                       help="module link URL (serial:///dev/ttyACM0, can://..., emu://)")
        if action in ("get", "set"):
            a.add_argument("name", metavar="NAME", help="parameter name (fo params list)")
        if action == "set":
            a.add_argument("value", metavar="VALUE", help="new value, in the parameter's unit")
            a.add_argument("--save", action="store_true",
                           help="then persist the values in force on the board (as save)")
        a.add_argument("--board", type=count(1, 127), metavar="N",
                       help="only board N (default: all)")
        if action != "save":
            a.add_argument("--axis", type=count(0, 63), metavar="A",
                           help="only axis A of a per-axis parameter (default: all)")
        a.add_argument("--timeout", type=finite(0, 3600, lo_open=True), default=2.0,
                       metavar="S",
                       help="seconds to wait for the boards at connect, and for each"
                            " reply (default 2)")
        a.add_argument("--json", action="store_true", help="one strict-JSON object")
        a.set_defaults(func=_command, axis=None, save=False)
