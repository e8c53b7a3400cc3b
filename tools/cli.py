"""The `fo` command: one entry point, one module per subcommand.

How it works: every module in the `tools` package that defines
``register(subparsers)`` adds its subcommand(s); the parser it registers sets
``func`` (a callable taking the parsed namespace and returning an exit code).
Errors derived from :class:`protocol.errors.FOError` are shown as one line on
stderr (exit code 2), never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from collections.abc import Sequence

import tools
from protocol.errors import FOError
from tools._args import OneLineParser


def build_parser() -> argparse.ArgumentParser:
    """The full `fo` parser with every subcommand module registered."""
    parser = OneLineParser(
        prog="fo", description="Formable Object host stack: emulator, daemon and tools."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(tools.__path__), key=lambda m: m.name):
        if info.name.startswith("_") or info.name == "cli":
            continue
        module = importlib.import_module(f"tools.{info.name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run `fo` with ``argv``; return the process exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help (0), or an option refused in one line (2)
        return int(exc.code or 0)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 1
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
