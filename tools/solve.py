"""`fo solve`: the offline inverse kinematics (one shape, or the paper's tables).

Sub-subcommands, each a small function registered in :func:`register`:

- ``fo solve shape --paraboloid A B | --sphere RHO | --cylinder RHO [--ko K] [--kp K] [--json]
  [--plot FILE.png]``
- ``fo solve paper [--json] [--skip-table4] [--plot FILE.png]``
- ``fo solve table ...``: :func:`tools.solve_table.add_table_parser` (when present).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any

import numpy as np

from fo_firmware_host import strict_json
from fo_firmware_host.kinematics.solution import IKSolution
from fo_firmware_host.kinematics.surfaces import Cylinder, Paraboloid, Sphere, Surface
from protocol.errors import FOError
from tools._args import MAX_CURVATURE, MAX_WEIGHT, finite


class SolveError(FOError):
    """A solve request that cannot be served."""


def surface_from_args(args: argparse.Namespace) -> Surface:
    """The surface named by --paraboloid / --sphere / --cylinder."""
    if args.paraboloid is not None:
        return Paraboloid(float(args.paraboloid[0]), float(args.paraboloid[1]))
    if args.sphere is not None:
        return Sphere(float(args.sphere))
    if args.cylinder is not None:
        return Cylinder(float(args.cylinder))
    raise SolveError("name a surface: --paraboloid A B, --sphere RHO or --cylinder RHO")


def world_nodes(sol: IKSolution) -> np.ndarray:
    """Node surface points in the surface's frame (base frame turned by the yaw), m."""
    c, s = np.cos(sol.yaw), np.sin(sol.yaw)
    return np.asarray(sol.nodes @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T)


def _finite(x: float) -> float | None:
    """``x``, or None where strict JSON has no number (NaN, infinity)."""
    return x if math.isfinite(x) else None


def solution_json(sol: IKSolution, surface: Surface | None = None) -> dict[str, Any]:
    """The JSON object of one solution (lists in link order; radians and metres)."""
    from fo_firmware_host.kinematics.paper import rendered, why_not

    out: dict[str, Any] = {}
    if surface is not None:
        out["surface"] = surface.describe()
    out.update(
        rendered=rendered(sol),
        not_rendered_because=why_not(sol),
        in_domain=sol.in_domain,
        domain_margin=_finite(sol.domain_margin),
        min_clearance_mm=_finite(sol.min_clearance_mm),
        closest_bodies=sol.clearance_between,
        binding=list(sol.binding),
        F=sol.F,
        Fp=sol.Fp,
        Fo=sol.Fo,
        dm_mm=sol.dm_mm,
        am_deg=sol.am_deg,
        yaw_deg=float(np.degrees(sol.yaw)),
        time_s=sol.time_s,
        loop_residual_m=sol.loop_residual_m,
        ko=sol.ko,
        kp=sol.kp,
        converged=sol.converged,
        status=sol.status,
        piece=sol.mode,
        active_limits=list(sol.active_limits),
        alpha=sol.alpha.tolist(),
        beta=sol.beta.tolist(),
        tau=sol.tau.tolist(),
        l=sol.l.tolist(),
        actuated=sol.actuated.tolist(),
        nodes=world_nodes(sol).tolist(),
        nodes_base=sol.nodes.tolist(),
        d_m=sol.d.tolist(),
        a_rad=sol.a.tolist(),
    )
    return out


def print_solution(sol: IKSolution, surface: Surface) -> None:
    """Readable report of one solution."""
    print(f"{surface.describe()}   ko={sol.ko:g} kp={sol.kp:g}")
    print(
        f"  F={sol.F:.4g}  Fp={sol.Fp:.3g} m  Fo={sol.Fo:.4g} rad"
        f"  dm={sol.dm_mm:.3g} mm  am={sol.am_deg:.3g} deg"
    )
    print(
        f"  yaw={np.degrees(sol.yaw):.2f} deg  time={sol.time_s:.3f} s"
        f"  loop residual={sol.loop_residual_m:.1e} m"
    )
    print(f"  status: {sol.status} (piece {sol.mode}){'' if sol.converged else '  NOT CONVERGED'}")
    print(f"  active limits: {', '.join(sol.active_limits) or 'none'}")
    print(
        f"  domain margin {sol.domain_margin:.3g} ({'in' if sol.in_domain else 'OUTSIDE'} the"
        f" domain), least clearance {sol.min_clearance_mm:.2f} mm ({sol.clearance_between})"
    )
    from fo_firmware_host.kinematics.paper import why_not

    print(f"  rendered: {why_not(sol) or 'yes'}  (binding: {', '.join(sol.binding) or 'none'})")
    print("  link   alpha[deg]  beta[deg]  tau[deg]   l[mm]")
    for k in range(sol.alpha.size):
        print(
            f"  {k:4d} {np.degrees(sol.alpha[k]):11.3f} {np.degrees(sol.beta[k]):10.3f}"
            f" {np.degrees(sol.tau[k]):9.3f} {sol.l[k] * 1e3:8.3f}"
        )


def cmd_shape(args: argparse.Namespace) -> int:
    """fo solve shape: ``time_s`` is the solve alone, ``wall_s`` the command (load included)."""
    t0 = time.perf_counter()
    from fo_firmware_host.kinematics.ik import solve

    surface = surface_from_args(args)
    sol = solve(surface, args.ko, args.kp)
    if args.plot:
        from fo_firmware_host.render_plot import plot_solution

        plot_solution(sol, surface, args.plot)
    if args.json:
        out = solution_json(sol, surface)
        out["wall_s"] = time.perf_counter() - t0
        print(strict_json.dumps(out))
    else:
        print_solution(sol, surface)
        print(f"  wall {time.perf_counter() - t0:.3f} s (solve {sol.time_s:.3f} s)")
    return 0 if sol.converged else 1


def _fmt(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1e-3 or abs(x) >= 1e3 else f"{x:.4f}".rstrip("0").rstrip(".")


def cmd_paper(args: argparse.Namespace) -> int:
    """fo solve paper: Table 3 and Table 4 beside the paper's numbers."""
    from fo_firmware_host.kinematics import paper

    rows: list[dict[str, Any]] = []
    for ko, A, B, sol in paper.table3():
        ref = paper.PAPER_TABLE3[(ko, A, B)]
        rows.append(
            {
                "ko": ko,
                "A": A,
                "B": B,
                "ours": paper.summary(sol),
                "paper": ref,
                "loop_residual_m": sol.loop_residual_m,
                "converged": sol.converged,
                "piece": sol.mode,
                "binding": list(sol.binding),
                "min_clearance_mm": _finite(sol.min_clearance_mm),
            }
        )
    curves = [] if args.skip_table4 else paper.table4()
    if args.plot:
        _plot_paper(curves, args.plot)
    if args.json:
        out = {
            "table3": rows,
            "table4": [
                {
                    "kind": c.kind,
                    "side": c.side,
                    "paper_name": paper.PAPER_NAME[c.side],
                    "rho_max_per_m": c.rho_max,
                    "paper_rho_max_per_m": paper.PAPER_TABLE4[(c.kind, c.side)],
                    "dm_mm": c.solution.dm_mm,
                    "am_deg": c.solution.am_deg,
                    "min_clearance_mm": _finite(c.solution.min_clearance_mm),
                    "domain_margin": _finite(c.solution.domain_margin),
                    "binding": c.binding,
                    "solves": c.solves,
                    "time_s": c.time_s,
                }
                for c in curves
            ],
        }
        print(strict_json.dumps(out))
        return 0
    print("Table 3 (ours | paper)")
    print(
        f"{'ko':>5} {'A':>3} {'B':>3} | {'F':>19} | {'Fp':>19} | {'Fo':>19} | {'dm[mm]':>19}"
        f" | {'am[deg]':>15} | {'t[s]':>12} | yaw"
    )
    for r in rows:
        o, p = r["ours"], r["paper"]
        cells = [f"{_fmt(o[k]):>9} {_fmt(p[k]):>9}" for k in ("F", "Fp", "Fo", "dm_mm")]
        print(
            f"{r['ko']:>5g} {r['A']:>3g} {r['B']:>3g} | "
            + " | ".join(cells)
            + f" | {o['am_deg']:>7.2f} {p['am_deg']:>7.3g} | {o['t_s']:>5.2f} {p['t_s']:>6.0f}"
            + f" | {o['yaw_deg']:6.1f}"
        )
    if curves:
        print(
            "\nTable 4: largest rendered curvature rho_max [1/m] (ko=0.05; |d| < 1 mm, a < 10 deg,"
            " in the domain, bodies clear)"
        )
        print(
            f"{'shape':>9} {'ours':>6} ({'paper name':>10}) {'paper':>7} {'ratio':>6}"
            f" {'time[s]':>8}  binding limit past rho_max"
        )
        for c in curves:
            ref_rho = paper.PAPER_TABLE4[(c.kind, c.side)]
            print(
                f"{c.kind:>9} {c.side:>4} {c.rho_max:7.2f} ({paper.PAPER_NAME[c.side]:>10})"
                f" {ref_rho:7.2f} {c.rho_max / ref_rho:6.2f} {c.time_s:8.1f}  {c.binding}"
            )
        print("bowl = centre of curvature above (rho > 0) = the paper's 'concave'; dome = 'convex'")
    return 0


def _plot_paper(curves: list[Any], path: str) -> None:
    """Figs. 8-11 from the Table 4 sweeps, or Fig. 7 (A = B = 4, ko = 0.1) without them."""
    from fo_firmware_host import render_plot

    if curves:
        sweeps: dict[str, list[Any]] = {}
        for c in curves:
            sweeps.setdefault(c.kind, []).extend(c.points)
        render_plot.plot_sweep(sweeps, path)
        return
    from fo_firmware_host.kinematics.ik import solve

    surface = Paraboloid(4.0, 4.0)
    render_plot.plot_solution(solve(surface, 0.1), surface, path,
                              title="paper Fig. 7(c): A = B = 4, ko = 0.1")


def register_shape(sub: Any) -> None:
    p = sub.add_parser("shape", help="solve one shape")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument(
        "--paraboloid",
        nargs=2,
        type=finite(-MAX_CURVATURE, MAX_CURVATURE),
        metavar=("A", "B"),
        help="z = A x^2 + B y^2 + h/2 (1/m)",
    )
    group.add_argument(
        "--sphere", type=finite(-MAX_CURVATURE, MAX_CURVATURE), metavar="RHO",
        help="exact sphere, curvature 1/m (> 0 bowl)"
    )
    group.add_argument(
        "--cylinder", type=finite(-MAX_CURVATURE, MAX_CURVATURE), metavar="RHO",
        help="exact cylinder about y, curvature 1/m"
    )
    p.add_argument("--ko", type=finite(0, MAX_WEIGHT), default=0.01,
                   help="orientation weight (default 0.01)")
    p.add_argument("--kp", type=finite(0, MAX_WEIGHT, lo_open=True), default=1.0,
                   help="position weight (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="draw the solved FO over the surface")
    p.set_defaults(func=cmd_shape)


def register_paper(sub: Any) -> None:
    p = sub.add_parser("paper", help="rerun the paper's Tables 3 and 4")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--skip-table4", action="store_true", help="only Table 3 (Table 4 takes a few minutes)"
    )
    p.add_argument(
        "--plot", metavar="FILE.png",
        help="draw Figs. 8-11 from the Table 4 sweeps (Fig. 7 with --skip-table4)",
    )
    p.set_defaults(func=cmd_paper)


def register(subparsers: Any) -> None:
    """Add `fo solve` and its sub-subcommands."""
    parser = subparsers.add_parser(
        "solve", help="offline inverse kinematics: shapes, the paper's tables"
    )
    sub = parser.add_subparsers(dest="solve_command", metavar="SUBCOMMAND")
    register_shape(sub)
    register_paper(sub)
    try:
        from tools.solve_table import add_table_parser
    except ImportError:
        pass
    else:
        add_table_parser(sub)

    def _help(_args: argparse.Namespace) -> int:
        parser.print_help(sys.stderr)
        return 1

    parser.set_defaults(func=_help)
