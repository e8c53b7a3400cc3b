"""`fo protocol`: the wire reference: message table, and the generated docs page."""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.table import Table

from fo_firmware_host import strict_json
from fo_firmware_host.files import atomic_write
from protocol import codec, reference, schema
from tools._args import output_file


def _run(args: argparse.Namespace) -> int:
    if args.docs:
        atomic_write(Path(args.docs), reference.render().encode())
        print(f"wrote {args.docs}")
        return 0
    if args.json:
        print(strict_json.dumps({"fingerprint": codec.FINGERPRINT, **codec.describe()}))
        return 0
    table = Table(title=f"FO wire schema, fingerprint 0x{codec.FINGERPRINT:08X}")
    for column in ("fn", "message", "direction", "layout", "fields"):
        table.add_column(column)
    for cls in schema.MESSAGES:
        fields = ", ".join(
            f"{n}{'[]' if w.per_axis else ''}:{w.kind}" for n, w in schema.wire_fields(cls)
        )
        table.add_row(
            str(cls.FUNCTION), cls.__name__, cls.DIRECTION.value, cls.LAYOUT.value, fields
        )
    Console().print(table)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo protocol`."""
    parser = subparsers.add_parser("protocol", help="show the wire schema or write its docs page")
    parser.add_argument("--docs", type=output_file, metavar="FILE",
                        help="write the Markdown reference page to FILE")
    parser.add_argument("--json", action="store_true", help="print the schema as JSON")
    parser.set_defaults(func=_run)
