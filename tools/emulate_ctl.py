"""`fo emulate-ctl PATH CMD...`: steer a running `fo emulate --control PATH` (docs/emulator.md).

Sends one request line (a fault spec, ``clear``, ``truth``, ``params``, ``log N``, ``help``)
and prints the emulator's answer.
"""

from __future__ import annotations

import argparse
import sys

from fo_firmware_host import strict_json
from tools._args import finite


def _ctl(args: argparse.Namespace) -> int:
    from hil_mock.control import ControlClient

    with ControlClient(args.path, timeout=args.timeout) as client:
        answer = client.request(" ".join(args.request))
    if args.json or not answer.get("ok"):
        print(strict_json.dumps(answer), file=sys.stdout if answer.get("ok") else sys.stderr)
    else:
        body = {k: v for k, v in answer.items() if k != "ok"}
        print(strict_json.dumps(body, indent=1) if body else "ok")
    return 0 if answer.get("ok") else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo emulate-ctl`."""
    c = subparsers.add_parser("emulate-ctl",
                              help="steer a running `fo emulate --control PATH`")
    c.add_argument("path", metavar="PATH", help="the emulator's control socket")
    c.add_argument("request", nargs="+", metavar="CMD",
                   help="a request: a fault spec (drop=0.01, reset=3, magnet_loss=5, "
                        "silence=2), clear, truth, params, log [N], help")
    c.add_argument("--json", action="store_true", help="print the answer as one JSON line")
    c.add_argument("--timeout", type=finite(0, 3600, lo_open=True), default=5.0,
                   help="seconds to wait (default 5)")
    c.set_defaults(func=_ctl)
