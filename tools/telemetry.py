"""`fo telemetry`: what the daemon recorded, without writing code.

    fo telemetry /var/lib/fo/telemetry                 summary of the latest run
    fo telemetry DIR --run all --json                  every run, one strict-JSON object
    fo telemetry DIR --plot run.png --axes 0-3         angles, setpoints, tensions, errors
    fo telemetry DIR --export run.parquet              flat columns: pandas, polars, DuckDB
    fo telemetry DIR --export run.csv                  the same, no extra needed

The summary gives the time span, records, drops (the writer's count and the
cycle gaps in the rows), late and faulted cycles, the cycles per state, and
per axis the tracking error (measured - setpoint, rad), tension (N) and
measured current (A) over the cycles the axis was driven. ``--plot`` needs the
``plot`` extra, ``--export *.parquet`` the ``parquet`` extra (pyarrow).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from fo_firmware_host import strict_json
from tools._args import input_dir, output_file


def _axes(text: str) -> list[int]:
    from tools.calibrate import parse_axes

    return parse_axes(text)


def _dropped(directory: Path, run: str | None) -> int | None:
    """The writer's drop count from the run summary files (None: no summary written)."""
    from fo_firmware_host.daemon.telemetry import runs

    names = runs(directory) if run is None else [run]
    counts = []
    for name in names:
        path = directory / f"{name}.json"
        try:
            counts.append(int(json.loads(path.read_text())["dropped"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None
    return sum(counts) if counts else None


def _print(summary: dict[str, Any]) -> None:
    span = summary["span_s"]
    print(f"{summary['records']} records over {span:.3f} s; dropped: writer "
          f"{summary['dropped_by_writer'] if summary['dropped_by_writer'] is not None else '?'}"
          f", cycle gaps {summary['cycle_gaps']}; late {summary['late_cycles']}, "
          f"faulted {summary['fault_cycles']}")
    if summary["states"]:
        print("cycles per state: " + ", ".join(f"{k} {v}" for k, v in summary["states"].items()))
    print(f"{'axis':>4} {'driven':>7} {'err rms mrad':>12} {'err max mrad':>12} "
          f"{'tension mean N':>14} {'tension max N':>13} {'current rms A':>13}")

    def fmt(value: float | None, scale: float = 1.0) -> str:
        return "-" if value is None else f"{value * scale:.3f}"

    for a in summary["axes"]:
        e, tn, cur = a["error_rad"], a["tension_n"], a["measured_current_a"]
        print(f"{a['axis']:>4} {a['driven_cycles']:>7} {fmt(e['rms'], 1e3):>12} "
              f"{fmt(e['max_abs'], 1e3):>12} {fmt(tn['mean']):>14} {fmt(tn['max']):>13} "
              f"{fmt(cur['rms']):>13}")


def _command(args: argparse.Namespace) -> int:
    from fo_firmware_host import telemetry_report as report
    from fo_firmware_host.daemon.telemetry import load_telemetry, runs
    from protocol.errors import FileFormatError

    directory = Path(args.directory)
    if not directory.is_dir():
        raise FileFormatError(directory, "no such telemetry directory")
    names = runs(directory)
    if args.run == "latest":
        run: str | None = names[-1] if names else ""
    elif args.run == "all":
        run = None
    elif args.run in names:
        run = args.run
    else:
        raise FileFormatError(directory, f"no run {args.run!r} (runs: "
                                         f"{', '.join(names) or 'none'})")
    records = load_telemetry(directory, run)
    if args.axes is not None and max(args.axes) >= records["angle"].shape[1]:
        raise FileFormatError(directory, f"--axes: the records have axes "
                                         f"0..{records['angle'].shape[1] - 1}")
    summary = {"directory": str(directory), "run": run,
               **report.summarize(records, dropped=_dropped(directory, run) if run != "" else 0)}
    if args.axes is not None:
        summary["axes"] = [summary["axes"][k] for k in args.axes]
    outputs = {}
    if args.export:
        outputs["export"] = str(report.export(records, args.export))
    if args.plot:
        outputs["plot"] = str(report.plot(records, args.plot, args.axes))
    if args.json:
        print(strict_json.dumps({**summary, **outputs}))
    else:
        _print(summary)
        for what, path in outputs.items():
            print(f"{what}: {path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fo telemetry`` to the `fo` parser."""
    p = subparsers.add_parser("telemetry", help="summarize, plot or export recorded telemetry",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("directory", type=input_dir, metavar="DIR",
                   help="the daemon's telemetry directory")
    p.add_argument("--run", default="latest",
                   help="run name, 'latest' (default) or 'all' (one layout)")
    p.add_argument("--axes", type=_axes, metavar="LIST",
                   help="axes to show and plot, e.g. 0-3,7 (default: all)")
    p.add_argument("--plot", type=output_file, metavar="OUT.png",
                   help="write a picture (plot extra)")
    p.add_argument("--export", type=output_file, metavar="OUT",
                   help="write flat columns: .parquet or .csv")
    p.add_argument("--json", action="store_true", help="the summary as one strict-JSON object")
    p.set_defaults(func=_command)
