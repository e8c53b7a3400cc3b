"""The `fo` command: one entry point, one module per subcommand.

How it works: :data:`COMMANDS` names every subcommand, the module that
implements it and its one-line help. Only the module of the subcommand being
run is imported (``fo --help`` imports none), so start-up does not pay for
numpy, cantools or casadi a command does not use; the others appear in the
parser as stubs carrying their help line. A module's ``register(subparsers)``
adds its full parser, which sets ``func`` (a callable taking the parsed
namespace and returning an exit code). Errors derived from
:class:`protocol.errors.FOError` are shown as one line on stderr (exit code 2),
never as a traceback; so is a missing command (``fo`` alone prints the help).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from protocol.errors import FOError
from tools._args import OneLineParser

COMMANDS: dict[str, tuple[str, str]] = {
    "calibrate": ("tools.calibrate",
                  "calibrate a motor module (zero, direction, backlash, friction)"),
    "ctl": ("tools.ctl", "talk to a running fo daemon (local API)"),
    "daemon": ("tools.daemon", "drive the motor module and serve the local API"),
    "dbc": ("tools.dbc", "export the wire schema as a DBC file"),
    "demo": ("tools.demo", "run the whole system on the emulated module"),
    "emulate": ("tools.emulate", "serve the emulated motor module (hil_mock)"),
    "emulate-ctl": ("tools.emulate_ctl", "steer a running `fo emulate --control PATH`"),
    "monitor": ("tools.monitor", "watch, record or replay a link's traffic"),
    "params": ("tools.params", "read, write and save board parameters"),
    "protocol": ("tools.protocol_ref", "show the wire schema or write its docs page"),
    "solve": ("tools.solve", "offline inverse kinematics: shapes, the paper's tables"),
    "telemetry": ("tools.telemetry", "summarize, plot or export recorded telemetry"),
}
"""subcommand -> (module defining ``register(subparsers)``, help line shown by ``fo --help``)."""


class _Version(argparse.Action):
    """``--version``: the installed distribution's version, looked up only when asked."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="print the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        from importlib import metadata

        try:
            version = metadata.version("formable-object")
        except metadata.PackageNotFoundError:
            version = "unknown (not installed)"
        print(f"fo {version}")
        parser.exit()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The `fo` parser; with ``only``, just that subcommand's module is imported and registered."""
    parser = OneLineParser(
        prog="fo", description="Formable Object host stack: emulator, daemon and tools."
    )
    parser.add_argument("--version", action=_Version)
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        if only is None or name == only:
            importlib.import_module(module).register(subparsers)
        else:
            subparsers.add_parser(name, help=help_text)
    return parser


def _command_of(argv: Sequence[str]) -> str:
    """The subcommand named in ``argv`` (its first word that is not an option); "" if none."""
    word = next((a for a in argv if not a.startswith("-")), None)
    return word if word in COMMANDS else ""


def main(argv: Sequence[str] | None = None) -> int:
    """Run `fo` with ``argv``; return the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(_command_of(argv))
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0), or an option refused in one line (2)
        return int(exc.code or 0)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(func(args) or 0)
    except FOError as exc:
        print(f"fo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file or device the checks could not foresee (disk full, EIO)
        print(f"fo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fo {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
