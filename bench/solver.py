"""Benchmark of the kinematics and the IK solver against the targets of issue 6.

Usage: ``python bench/solver.py [--json] [--quick] [--no-compile]``. Measures:
Table 3 quality and cold-solve times (and scipy SLSQP on the same problem in the
same run), the warm re-solve after 1 % changes of A, forward kinematics from a
warm start, the 25-node design-1 (s = 2) cold solve and (unless --quick) Table 4.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fo_firmware_host import strict_json
from fo_firmware_host.kinematics import paper
from fo_firmware_host.kinematics.fk import forward
from fo_firmware_host.kinematics.ik import resolve, solve
from fo_firmware_host.kinematics.mesh import FO9, design1
from fo_firmware_host.kinematics.problem import problem_for
from fo_firmware_host.kinematics.surfaces import Paraboloid


def bench(quick: bool, compile_native: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    t = time.perf_counter()
    prob = problem_for(FO9, Paraboloid(4, 2))
    if compile_native:
        prob.precompile(("smooth", "pos0", "ori0", "both0"))
    solve(Paraboloid(4.0, 2.0), 0.1)  # warm up: build the solvers once
    out["setup_s"] = time.perf_counter() - t

    # Table 3: ours (IPOPT) and scipy SLSQP on the same problem and pipeline
    rows: list[dict[str, Any]] = []
    ours_t: list[float] = []
    scipy_t: list[float] = []
    worse, quality_ok = 0, True
    max_res, max_lim = 0.0, 0.0
    for ko in paper.TABLE3_KO:
        for A, B in paper.TABLE3_CASES:
            sol = solve(Paraboloid(A, B), ko)
            ref = paper.PAPER_TABLE3[(ko, A, B)]
            base = solve(Paraboloid(A, B), ko, backend="slsqp")
            ours_t.append(sol.time_s)
            scipy_t.append(base.time_s)
            max_res = max(max_res, sol.loop_residual_m)
            quality_ok &= sol.converged
            if ko > 0 and ref["F"] < sol.F:
                worse += 1
            rows.append(
                {
                    "ko": ko,
                    "A": A,
                    "B": B,
                    "F": sol.F,
                    "F_paper": ref["F"],
                    "F_scipy": base.F,
                    "t_s": sol.time_s,
                    "t_scipy_s": base.time_s,
                    "t_paper_s": ref["t_s"],
                    "piece": sol.mode,
                }
            )
    out["table3"] = rows
    out["table3_cases_F_above_paper_ko_pos"] = worse
    out["table3_cases_F_above_paper_ko_pos_target"] = 0
    out["table3_all_converged"] = bool(quality_ok)
    out["max_loop_residual_m"] = max_res
    out["max_loop_residual_m_target"] = 1e-9
    out["max_limit_violation"] = max_lim
    out["cold_solve_median_s"] = statistics.median(ours_t)
    out["cold_solve_median_s_target"] = 1.0
    out["cold_solve_median_scipy_slsqp_s"] = statistics.median(scipy_t)
    out["cold_solve_speedup_vs_slsqp"] = (
        out["cold_solve_median_scipy_slsqp_s"] / out["cold_solve_median_s"]
    )
    out["cold_solve_speedup_vs_paper_median"] = (
        statistics.median(float(r["t_paper_s"]) for r in rows) / out["cold_solve_median_s"]
    )

    # warm re-solve: 1 % steps of A from each ko = 0.01 / 0.1 Table 3 solution
    warm_t, gaps, newton = [], [], 0
    for ko in (0.01, 0.1):
        for A, B in paper.TABLE3_CASES:
            prev = solve(Paraboloid(A, B), ko)
            for k in range(1, 6):
                surf = Paraboloid(A * (1 + 0.01 * k), B)
                sol = resolve(prev, surf)
                warm_t.append(sol.time_s)
                newton += sol.status == "warm Newton"
                if k == 5:
                    cold = solve(surf, ko)
                    gaps.append((sol.F - cold.F) / cold.F)
                prev = sol
    out["warm_resolve_median_ms"] = 1e3 * statistics.median(warm_t)
    out["warm_resolve_median_ms_target"] = 2.0
    out["warm_resolve_p90_ms"] = 1e3 * float(np.percentile(warm_t, 90))
    out["warm_resolve_newton_fraction"] = newton / len(warm_t)
    out["warm_vs_cold_F_rel_gap_max"] = max(gaps)

    # forward kinematics from a warm start along a trajectory of closed poses (A: 4 -> 4.4)
    poses = [solve(Paraboloid(4.0, 2.0), 0.1)]
    for k in range(1, 100):
        poses.append(resolve(poses[-1], Paraboloid(4.0 * (1 + 0.001 * k), 2.0)))
    prev_fk = forward(
        poses[0].actuated, warm=np.stack([poses[0].alpha, poses[0].beta, poses[0].tau, poses[0].l])
    )
    fk_t, fk_err = [], 0.0
    for pose in poses[1:]:
        t = time.perf_counter()
        prev_fk = forward(pose.actuated, warm=prev_fk)
        fk_t.append(time.perf_counter() - t)
        fk_err = max(fk_err, float(np.max(np.abs(prev_fk.nodes - pose.nodes))))
    out["fk_vs_ik_nodes_max_m"] = fk_err
    out["fk_warm_median_ms"] = 1e3 * statistics.median(fk_t)
    out["fk_warm_median_ms_target"] = 1.0

    # 25-node design-1 mesh
    m2 = design1(2)
    t = time.perf_counter()
    solve(Paraboloid(4.0, 2.0), 0.1, mesh=m2, yaw_starts_deg=(0.0,))  # build
    build = time.perf_counter() - t
    sol25 = solve(Paraboloid(4.0, 2.0), 0.1, mesh=m2)
    out["design1_s2_build_s"] = build
    out["design1_s2_cold_solve_s"] = sol25.time_s
    out["design1_s2_cold_solve_s_target"] = 10.0
    out["design1_s2_F"] = sol25.F
    out["design1_s2_loop_residual_m"] = sol25.loop_residual_m

    if not quick:
        curves = paper.table4()
        out["table4"] = [
            {
                "kind": c.kind,
                "side": c.side,
                "paper_name": paper.PAPER_NAME[c.side],
                "rho_max_per_m": c.rho_max,
                "paper_rho_max_per_m": paper.PAPER_TABLE4[(c.kind, c.side)],
                "time_s": c.time_s,
            }
            for c in curves
        ]
        out["table4_entries_below_paper"] = sum(
            c.rho_max < paper.PAPER_TABLE4[(c.kind, c.side)] for c in curves
        )
        out["table4_entries_below_paper_target"] = 0
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="skip Table 4 (minutes)")
    ap.add_argument(
        "--no-compile", action="store_true", help="do not build native casadi functions"
    )
    args = ap.parse_args()
    out = bench(args.quick, not args.no_compile)
    if args.json:
        print(strict_json.dumps(out))
        return 0
    print(
        f"{'ko':>5} {'A':>3} {'B':>3} {'F':>10} {'F paper':>9} {'F slsqp':>10} {'t[s]':>6}"
        f" {'slsqp[s]':>8} {'paper[s]':>8} piece"
    )
    for r in out["table3"]:
        print(
            f"{r['ko']:>5g} {r['A']:>3g} {r['B']:>3g} {r['F']:>10.4g} {r['F_paper']:>9.3g}"
            f" {r['F_scipy']:>10.4g}"
            f" {r['t_s']:>6.2f} {r['t_scipy_s']:>8.2f} {r['t_paper_s']:>8.0f} {r['piece']}"
        )
    print()
    for key, val in out.items():
        if key in ("table3", "table4") or key.endswith("_target"):
            continue
        target = out.get(f"{key}_target")
        print(f"{key:<42} {val:>12.4g}" + (f"   target {target:g}" if target is not None else ""))
    for c in out.get("table4", []):
        print(
            f"table4 {c['kind']:>8} {c['side']} ({c['paper_name']}): {c['rho_max_per_m']:.2f} 1/m,"
            f" paper {c['paper_rho_max_per_m']:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
