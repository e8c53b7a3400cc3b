"""`fo solve table SPEC -o OUT.fot`: solve a spec file's shapes into a lookup table.

The shapes are independent, so they are solved in parallel: over local
processes by default (``concurrent.futures.ProcessPoolExecutor``, one task per
shape so the progress bar moves shape by shape), or on a Dask distributed
cluster with ``--scheduler tcp://HOST:PORT`` (its workers need this package
installed). A shape the solver raises on is kept in the table with status
``error: ...`` and NaN values, reported, and makes the exit code 1.

This module registers nothing by itself: `tools/solve.py` calls
:func:`add_table_parser` on its ``solve`` sub-subparsers.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fo_firmware_host import strict_json
from fo_firmware_host.extras import requires_extra
from protocol.errors import FOError
from tools._args import count, input_file, output_file

# What only running a table needs is imported where it runs: building the `fo solve`
# parser (every `fo solve shape`) imports this module, a fresh process should not pay for
# process pools and table files.
if TYPE_CHECKING:
    from fo_firmware_host.kinematics.solution import IKSolution
    from fo_firmware_host.table_spec import ShapeSpec
    from fo_firmware_host.tables import Table

Solver = Callable[["ShapeSpec"], "IKSolution"]
_SCHEMES = ("tcp://", "tls://", "inproc://", "ucx://", "ws://", "wss://")


class TableSolveError(FOError):
    """The table could not be solved (cluster unreachable, worker pool died)."""


def solve_shape(spec: ShapeSpec) -> IKSolution:
    """Solve one shape with `fo_firmware_host.kinematics.ik.solve` (the default solver)."""
    from fo_firmware_host.kinematics.ik import solve

    return solve(spec.surface(), spec.ko, spec.kp)


def _safe_solve(solver: Solver, spec: ShapeSpec) -> IKSolution:
    """Run ``solver`` on ``spec``; an exception becomes a failed solution, not a lost task."""
    from fo_firmware_host.tables import failed_solution

    t0 = time.perf_counter()
    try:
        return solver(spec)
    except Exception as exc:  # a bad shape must not sink the whole table
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0][:200]
        return failed_solution(spec.ko, spec.kp, reason, time.perf_counter() - t0)


def default_workers() -> int:
    """CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def solve_shapes(shapes: Sequence[ShapeSpec], *, workers: int | None = None,
                 scheduler: str | None = None, solver: Solver = solve_shape,
                 on_done: Callable[[int, IKSolution], None] | None = None,
                 connect_timeout_s: float = 10.0) -> list[IKSolution]:
    """Solve every shape; results in input order. ``on_done(i, sol)`` fires as each finishes.

    With ``scheduler`` the work goes to that Dask cluster, else to ``workers``
    local processes (1: in this process, no pool).
    """
    results: list[IKSolution | None] = [None] * len(shapes)

    def done(i: int, sol: IKSolution) -> None:
        results[i] = sol
        if on_done is not None:
            on_done(i, sol)

    if scheduler is not None:
        _solve_dask(shapes, scheduler, solver, done, connect_timeout_s)
    else:
        n = workers if workers is not None else default_workers()
        if n < 1:
            raise TableSolveError(f"--workers must be >= 1, got {n}")
        if n == 1 or len(shapes) <= 1:
            for i, s in enumerate(shapes):
                done(i, _safe_solve(solver, s))
        else:
            _solve_pool(shapes, min(n, len(shapes)), solver, done)
    return [r for r in results if r is not None]


def _solve_pool(shapes: Sequence[ShapeSpec], n: int, solver: Solver,
                done: Callable[[int, IKSolution], None]) -> None:
    # forkserver: workers start from a clean process, not a fork of one that
    # may hold threads (the progress bar, a Dask client) mid-lock.
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    try:
        with ProcessPoolExecutor(max_workers=n, mp_context=ctx) as pool:
            futures = {pool.submit(_safe_solve, solver, s): i for i, s in enumerate(shapes)}
            for fut in as_completed(futures):
                done(futures[fut], fut.result())
    except BrokenProcessPool as exc:
        raise TableSolveError(f"a solver process died ({exc})") from exc


def _solve_dask(shapes: Sequence[ShapeSpec], scheduler: str, solver: Solver,
                done: Callable[[int, IKSolution], None], timeout_s: float) -> None:
    if not scheduler.startswith(_SCHEMES):
        raise TableSolveError(f"--scheduler {scheduler!r}: expected tcp://HOST:PORT")
    with requires_extra("cluster"):
        from distributed import Client
        from distributed import as_completed as dask_completed
    try:
        client = Client(scheduler, timeout=f"{timeout_s}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise TableSolveError(f"cannot reach Dask scheduler {scheduler}: {exc}") from exc
    try:
        futures = client.map(_safe_solve, [solver] * len(shapes), list(shapes), pure=False,
                             key=[f"fo-solve-{i}-{s.name}" for i, s in enumerate(shapes)])
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in dask_completed(futures, loop=client.loop):
            done(index[fut.key], fut.result())
    finally:
        client.close()


# --------------------------------------------------------------------------- command


def add_table_parser(solve_subparsers: Any) -> argparse.ArgumentParser:
    """Register `table` on the `fo solve` sub-subparsers; returns the new parser."""
    p = solve_subparsers.add_parser(
        "table", help="solve a spec file's shapes into a .fot lookup table",
        description="Solve every shape of a TOML spec file (see fo_firmware_host.table_spec) "
                    "and write a .fot lookup table.")
    p.add_argument("spec", type=input_file, help="TOML spec file (shapes, parameters, weights)")
    p.add_argument("-o", "--output", type=output_file, required=True, metavar="OUT.fot",
                   help="table file to write (atomically)")
    p.add_argument("--workers", type=count(1, 1024), default=None, metavar="N",
                   help="local solver processes (default: the CPUs available)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="solve on this Dask distributed cluster instead of local processes")
    p.add_argument("--plot", type=output_file, default=None, metavar="FILE.png",
                   help="also draw the table's curvature sweeps (or its first shape)")
    p.add_argument("--json", action="store_true", help="print one JSON summary object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run_table)
    return p


def run_table(args: argparse.Namespace, solver: Solver = solve_shape) -> int:
    """Run `fo solve table` for parsed ``args``; exit code 0, or 1 if a shape failed."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from fo_firmware_host.table_spec import load_spec
    from fo_firmware_host.tables import make_table, write_table

    spec = load_spec(args.spec)
    shapes = spec.shapes
    if solver is solve_shape and shapes:  # build the compiled cache once, not in every worker
        from fo_firmware_host.kinematics.mesh import FO9
        from fo_firmware_host.kinematics.problem import problem_for

        problem_for(FO9, shapes[0].surface()).load()
    err = Console(stderr=True)
    progress = Progress(TextColumn("solving"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), TimeRemainingColumn(),
                        TextColumn("{task.description}"),
                        console=err, disable=args.no_progress or not err.is_terminal)
    t0 = time.perf_counter()
    with progress:
        task = progress.add_task("", total=len(shapes))

        def tick(i: int, sol: IKSolution) -> None:
            progress.update(task, advance=1, description=shapes[i].name)

        solutions = solve_shapes(shapes, workers=args.workers, scheduler=args.scheduler,
                                 solver=solver, on_done=tick)
    wall = time.perf_counter() - t0
    table = make_table(list(zip(shapes, solutions, strict=True)),
                       meta={"spec": str(args.spec), "description": spec.description})
    out = write_table(args.output, table)
    if args.plot is not None:
        from fo_firmware_host.render_plot import plot_table

        plot_table(table, args.plot)
    summary = summarize(table, wall, args, out)
    if args.json:
        print(strict_json.dumps(summary, indent=2))
    else:
        _print_human(table, summary)
    return 1 if summary["errors"] else 0


def summarize(table: Table, wall_s: float, args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """The `--json` summary of a solved table."""
    import statistics

    sols = [e.solution for e in table]
    times = [s.time_s for s in sols]
    finite = [s for s in sols if np.isfinite(s.F)]
    workers = None if args.scheduler else (args.workers or default_workers())
    return {
        "spec": str(args.spec),
        "output": str(out),
        "bytes": out.stat().st_size,
        "shapes": len(sols),
        "converged": sum(bool(s.converged) for s in sols),
        "errors": sum(s.status.startswith("error") for s in sols),
        "not_converged": [e.name for e in table if not e.ok],
        "workers": workers,
        "scheduler": args.scheduler,
        "wall_s": wall_s,
        "solve_s_total": float(sum(times)),
        "solve_s_median": float(statistics.median(times)) if times else 0.0,
        "solve_s_max": float(max(times)) if times else 0.0,
        "parallel_speedup": float(sum(times) / wall_s) if wall_s > 0 else 0.0,
        "F_max": max((float(s.F) for s in finite), default=None),
        "dm_mm_max": max((s.dm_mm for s in finite), default=None),
        "am_deg_max": max((s.am_deg for s in finite), default=None),
        "loop_residual_m_max": max((float(s.loop_residual_m) for s in finite), default=None),
        "plot": str(args.plot) if args.plot else None,
    }


def _print_human(table: Table, summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table as RichTable

    con = Console(file=sys.stdout)
    if not con.is_terminal:
        con = Console(file=sys.stdout, width=140)
    rt = RichTable(title=f"{summary['output']}: {summary['shapes']} shapes", box=None)
    for col in ("shape", "status", "F", "Fp", "Fo", "dm [mm]", "am [deg]", "yaw [deg]",
                "residual [m]", "t [s]"):
        left = col in ("shape", "status")
        rt.add_column(col, justify="left" if left else "right", overflow="fold")
    for e in table:
        s = e.solution
        rt.add_row(e.name, s.status, f"{s.F:.4g}", f"{s.Fp:.3g}", f"{s.Fo:.4g}",
                   f"{s.dm_mm:.3g}", f"{s.am_deg:.3g}", f"{np.degrees(s.yaw):.1f}",
                   f"{s.loop_residual_m:.1e}", f"{s.time_s:.2f}")
    con.print(rt)
    where = summary["scheduler"] or f"{summary['workers']} local process(es)"
    con.print(f"{summary['converged']}/{summary['shapes']} converged, {summary['errors']} errors; "
              f"wall {summary['wall_s']:.2f} s on {where} "
              f"(solver time {summary['solve_s_total']:.2f} s, "
              f"x{summary['parallel_speedup']:.2f}); {summary['bytes']} bytes")
