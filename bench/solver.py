"""Benchmark of the kinematics and the IK solver (issue 16 targets), each beside its figure.

Usage: ``python bench/solver.py [--json] [--quick] [--cold-cache]``. Measures, with
an in-run baseline for each:

- Table 3 quality and cold-solve times against the paper and scipy SLSQP on the
  same problem and pipeline;
- a fresh process solving a 9-node shape (``fo solve shape``), wall, with the
  compiled cache and Python's bytecode cache, as installed (baseline: the same with
  ``FO_NO_JIT=1``, casadi's VM; and once without the bytecode cache); with
  ``--cold-cache`` also the first build into an empty cache directory;
- the warm re-solve after 1 % changes of A (baseline: IPOPT warm-started from the
  previous point), forward kinematics from a warm start (baseline: from a cold start);
- the differential-kinematics step: its rate and its error against a full re-solve
  over sweeps of paraboloids, spheres and cylinders (baseline: the warm re-solve);
- wall times (``perf_counter``) and, for the fast paths, CPU times (``process_time``:
  what the code costs when the machine is shared and the process is preempted);
- unless ``--quick``, Table 4 under the "physically there" rule, with the binding limit
  of every entry, beside the paper and the figures before the rule.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench._report import emit, parser, verdict  # noqa: E402
from fo_firmware_host.kinematics import paper  # noqa: E402
from fo_firmware_host.kinematics.fk import FKError, forward  # noqa: E402
from fo_firmware_host.kinematics.ik import EPS_POLISH, _ipopt, dk_step, resolve, solve  # noqa: E402
from fo_firmware_host.kinematics.mesh import FO9  # noqa: E402
from fo_firmware_host.kinematics.problem import pack, parameters, problem_for  # noqa: E402
from fo_firmware_host.kinematics.surfaces import Cylinder, Paraboloid, Sphere, Surface  # noqa: E402

#: Table 4 under the paper's error rule only (main before issue 16, docs/kinematics.md).
TABLE4_BEFORE = {("sphere", "bowl"): 6.23, ("sphere", "dome"): 8.01,
                 ("cylinder", "bowl"): 69.8, ("cylinder", "dome"): 27.5}
FRESH_CMD = ["-m", "tools.cli", "solve", "shape", "--paraboloid", "4", "2", "--ko", "0.1", "--json"]


def _ms(values: list[float]) -> float:
    return 1e3 * statistics.median(values)


def _child_env(env_extra: dict[str, str], bytecode: bool = True) -> dict[str, str]:
    """The environment of a fresh process: this tree first on the path; with ``bytecode``
    Python may write and use its bytecode cache (__pycache__), like an installed package
    (pip compiles at install), whatever PYTHONDONTWRITEBYTECODE says here."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), **env_extra}
    if bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _fresh_wall(env_extra: dict[str, str], runs: int = 3,
                bytecode: bool = True) -> tuple[float, float, float]:
    """Median wall time of a fresh ``fo solve shape`` process, its CPU time (user + system)
    and its reported time_s (after one untimed run that caches the bytecode)."""
    env = _child_env(env_extra, bytecode)
    subprocess.run([sys.executable, *FRESH_CMD], cwd=ROOT, env=env, check=True,
                   capture_output=True, timeout=1800)
    walls, cpus, solves = [], [], []
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        out = subprocess.run([sys.executable, *FRESH_CMD], cwd=ROOT, env=env, check=True,
                             capture_output=True, text=True, timeout=1800)
        walls.append(time.perf_counter() - t)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
        solves.append(float(json.loads(out.stdout)["time_s"]))
    return statistics.median(walls), statistics.median(cpus), statistics.median(solves)


def table3(out: dict[str, Any]) -> None:
    rows: list[dict[str, Any]] = []
    ours_t, scipy_t = [], []
    worse, max_res, all_ok = 0, 0.0, True
    for ko in paper.TABLE3_KO:
        for A, B in paper.TABLE3_CASES:
            sol = solve(Paraboloid(A, B), ko)
            base = solve(Paraboloid(A, B), ko, backend="slsqp")
            ref = paper.PAPER_TABLE3[(ko, A, B)]
            ours_t.append(sol.time_s)
            scipy_t.append(base.time_s)
            max_res = max(max_res, sol.loop_residual_m)
            all_ok &= sol.converged
            worse += int(ko > 0 and ref["F"] < sol.F)
            rows.append({"ko": ko, "A": A, "B": B, "F": sol.F, "F_paper": ref["F"],
                         "F_scipy_slsqp": base.F, "t_s": sol.time_s,
                         "t_scipy_slsqp_s": base.time_s, "t_paper_s": ref["t_s"],
                         "piece": sol.mode, "binding": list(sol.binding)})
    out["table3"] = rows
    out["table3_cases_F_above_paper_ko_pos"] = worse
    out["table3_cases_F_above_paper_ko_pos_target"] = 0
    out["table3_all_converged"] = bool(all_ok)
    out["max_loop_residual_m"] = max_res
    out["max_loop_residual_m_target"] = 1e-9
    out["cold_solve_median_s"] = statistics.median(ours_t)
    out["cold_solve_median_s_target"] = 1.0
    out["cold_solve_median_scipy_slsqp_s"] = statistics.median(scipy_t)
    out["cold_solve_speedup_vs_slsqp"] = statistics.median(scipy_t) / statistics.median(ours_t)
    out["cold_solve_speedup_vs_paper_median"] = (
        statistics.median(float(r["t_paper_s"]) for r in rows) / statistics.median(ours_t))


def fresh_start(out: dict[str, Any], cold_cache: bool) -> None:
    if cold_cache:
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            env = {**os.environ, "PYTHONPATH": str(ROOT), "FO_CACHE_DIR": tmp}
            subprocess.run([sys.executable, *FRESH_CMD], cwd=ROOT, env=env, check=True,
                           capture_output=True, timeout=3600)
            out["first_run_build_wall_s"] = time.perf_counter() - t
    wall, cpu, solve_s = _fresh_wall({})
    out["fresh_process_wall_s"] = wall
    out["fresh_process_wall_s_target"] = 0.5
    out["fresh_process_cpu_s"] = cpu
    out["fresh_process_cpu_s_target"] = 0.5
    out["fresh_process_solve_time_s"] = solve_s
    out["fresh_process_wall_no_bytecode_cache_s"] = _fresh_wall({}, 1, bytecode=False)[0]
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import tools.cli"], cwd=ROOT, check=True,
                   env=_child_env({}))
    out["fresh_process_cli_import_wall_s"] = time.perf_counter() - t
    wall_vm, _, _ = _fresh_wall({"FO_NO_JIT": "1"}, runs=1)
    out["fresh_process_wall_uncompiled_s"] = wall_vm
    out["fresh_process_speedup_vs_uncompiled"] = wall_vm / wall


def warm(out: dict[str, Any]) -> None:
    """Warm re-solves after 1 % steps of A from the ko = 0.01 / 0.1 Table 3 solutions."""
    t_newton, c_newton, t_checked, t_ipopt, newton, gaps = [], [], [], [], 0, []
    for ko in (0.01, 0.1):
        for A, B in paper.TABLE3_CASES:
            prev = solve(Paraboloid(A, B), ko)
            for k in range(1, 6):
                surf = Paraboloid(A * (1 + 0.01 * k), B)
                c = time.process_time()
                sol = resolve(prev, surf, check_bodies=False)
                c_newton.append(time.process_time() - c)
                t_newton.append(sol.time_s)
                newton += sol.status == "warm Newton"
                t_checked.append(resolve(prev, surf).time_s)
                prob = problem_for(FO9, surf)
                x0 = pack(np.stack([prev.alpha, prev.beta, prev.tau, prev.l]), prev.yaw)
                mode = prev.mode if not (prev.mode == "pos0" and ko == 0) else "pos0"
                t = time.perf_counter()
                _ipopt(prob, mode, x0, parameters(surf, ko, 1.0, *EPS_POLISH))
                t_ipopt.append(time.perf_counter() - t)
                if k == 5:
                    cold = solve(surf, ko)
                    gaps.append((sol.F - cold.F) / cold.F)
                prev = sol
    out["warm_resolve_median_ms"] = _ms(t_newton)
    out["warm_resolve_median_ms_target"] = 1.0
    out["warm_resolve_cpu_median_ms"] = _ms(c_newton)
    out["warm_resolve_cpu_median_ms_target"] = 1.0
    out["warm_resolve_p90_ms"] = 1e3 * float(np.percentile(t_newton, 90))
    out["warm_resolve_with_body_check_median_ms"] = _ms(t_checked)
    out["warm_resolve_newton_fraction"] = newton / len(t_newton)
    out["warm_ipopt_from_previous_median_ms"] = _ms(t_ipopt)
    out["warm_resolve_speedup_vs_warm_ipopt"] = _ms(t_ipopt) / _ms(t_newton)
    out["warm_vs_cold_F_rel_gap_max"] = max(gaps)


def fk(out: dict[str, Any]) -> None:
    """FK from a warm start (the previous cycle's result) along a trajectory of closed poses
    (A: 4 -> 4.4 in 0.1 % steps, ko = 0.01)."""
    poses = [solve(Paraboloid(4.0, 2.0), 0.01)]
    for k in range(1, 100):
        poses.append(resolve(poses[-1], Paraboloid(4.0 * (1 + 0.001 * k), 2.0),
                             check_bodies=False))
    prev = forward(poses[0].actuated,
                   warm=np.stack([poses[0].alpha, poses[0].beta, poses[0].tau, poses[0].l]))
    times, cpu, cold_times, err = [], [], [], 0.0
    for k, pose in enumerate(poses[1:]):
        t, c = time.perf_counter(), time.process_time()
        prev = forward(pose.actuated, warm=prev)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        err = max(err, float(np.max(np.abs(prev.nodes - pose.nodes))))
        if k % 10 == 0:
            t = time.perf_counter()
            with contextlib.suppress(FKError):  # a cold start may find no pose: time counts
                forward(pose.actuated)
            cold_times.append(time.perf_counter() - t)
    out["fk_warm_median_ms"] = _ms(times)
    out["fk_warm_median_ms_target"] = 0.5
    out["fk_warm_cpu_median_ms"] = _ms(cpu)
    out["fk_warm_cpu_median_ms_target"] = 0.5
    out["fk_vs_ik_nodes_max_m"] = err
    out["fk_cold_median_ms"] = _ms(cold_times)
    out["fk_warm_speedup_vs_cold"] = _ms(cold_times) / _ms(times)


def _sweeps() -> list[tuple[str, list[Surface], float]]:
    """(name, surfaces in small steps, ko): 1 % steps of each family's parameter."""
    return [
        ("paraboloid A 4->4.8", [Paraboloid(4.0 * (1 + 0.01 * k), 2.0) for k in range(21)], 0.1),
        ("paraboloid B -2->-2.4", [Paraboloid(4.0, -2.0 * (1 + 0.01 * k)) for k in range(21)],
         0.01),
        ("sphere rho 2->2.4", [Sphere(2.0 * (1 + 0.01 * k)) for k in range(21)], 0.05),
        ("cylinder rho -10->-12", [Cylinder(-10.0 * (1 + 0.01 * k)) for k in range(21)], 0.05),
    ]


def dk(out: dict[str, Any]) -> None:
    """DK steps along sweeps, each compared with a full warm re-solve at the same surface."""
    step_t, step_cpu, resolve_t = [], [], []
    node_err, node_err_unique, f_rel, closure, fails = 0.0, 0.0, 0.0, 0.0, 0
    per_sweep = []
    for name, surfaces, ko in _sweeps():
        state = solve(surfaces[0], ko)
        exact = state
        s_node, s_f = 0.0, 0.0
        for surf in surfaces[1:]:
            t, c = time.perf_counter(), time.process_time()
            state = dk_step(state, surf)
            step_t.append(time.perf_counter() - t)
            step_cpu.append(time.process_time() - c)
            exact = resolve(exact, surf, check_bodies=False)
            resolve_t.append(exact.time_s)
            fails += int(not state.converged)
            s_node = max(s_node, float(np.max(np.linalg.norm(state.nodes - exact.nodes, axis=1))))
            s_f = max(s_f, abs(state.F - exact.F))
            closure = max(closure, state.loop_residual_m)
        node_err, f_rel = max(node_err, s_node), max(f_rel, s_f)
        if state.mode != "both0":  # both0 (d = a = 0) has a manifold of optima: nodes differ
            node_err_unique = max(node_err_unique, s_node)
        per_sweep.append({"sweep": name, "ko": ko, "piece": state.mode,
                          "node_err_max_mm": 1e3 * s_node, "F_abs_err_max": s_f})
    rate = 1.0 / statistics.median(step_t)
    out["dk_sweeps"] = per_sweep
    out["dk_step_median_ms"] = _ms(step_t)
    out["dk_step_rate_hz"] = rate
    out["dk_step_rate_hz_target"] = 1000.0
    out["dk_step_cpu_rate_hz"] = 1.0 / statistics.median(step_cpu)
    out["dk_step_cpu_rate_hz_target"] = 1000.0
    out["dk_step_p99_ms"] = 1e3 * float(np.percentile(step_t, 99))
    out["dk_vs_resolve_node_err_max_mm"] = 1e3 * node_err
    out["dk_vs_resolve_node_err_max_mm_unique_optima"] = 1e3 * node_err_unique
    out["dk_vs_resolve_F_abs_err_max"] = f_rel  # (F of eq. 13; both0: F = 0 on a manifold)
    out["dk_loop_residual_max_m"] = closure
    out["dk_loop_residual_max_m_target"] = 1e-9
    out["dk_steps_not_converged"] = fails
    out["dk_speedup_vs_warm_resolve"] = _ms(resolve_t) / _ms(step_t)


def table4(out: dict[str, Any]) -> None:
    curves = paper.table4()
    out["table4"] = [
        {"kind": c.kind, "side": c.side, "paper_name": paper.PAPER_NAME[c.side],
         "rho_max_per_m": c.rho_max, "paper_rho_max_per_m": paper.PAPER_TABLE4[(c.kind, c.side)],
         "before_rule_rho_max_per_m": TABLE4_BEFORE[(c.kind, c.side)], "binding": c.binding,
         "min_clearance_mm": c.solution.min_clearance_mm,
         "domain_margin": c.solution.domain_margin, "time_s": c.time_s}
        for c in curves
    ]
    out["table4_entries_below_paper"] = sum(
        c.rho_max < paper.PAPER_TABLE4[(c.kind, c.side)] for c in curves)
    out["table4_entries_below_paper_target"] = 0


def _strict(v: Any) -> Any:
    """Strict JSON: NaN and infinities become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _strict(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_strict(x) for x in v]
    return v


def _rows(out: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    rows = []
    for key, val in out.items():
        if key.endswith("_target") or isinstance(val, list):
            continue
        target = out.get(f"{key}_target")
        if target is None:
            rows.append((key, f"{val:.4g}" if isinstance(val, float) else str(val), "", ""))
            continue
        lower_is_better = not key.endswith("_hz")
        ok = val <= target if lower_is_better else val >= target
        rows.append((key, f"{val:.4g}", f"{'<=' if lower_is_better else '>='} {target:g}",
                     verdict(bool(ok))))
    for r in out.get("table3", []):
        rows.append((f"table3 ko={r['ko']:g} A={r['A']:g} B={r['B']:g}",
                     f"F {r['F']:.4g} ({r['t_s']:.2f} s)",
                     f"paper {r['F_paper']:.3g} ({r['t_paper_s']:g} s)",
                     f"slsqp {r['F_scipy_slsqp']:.4g} ({r['t_scipy_slsqp_s']:.2f} s)"))
    for r in out.get("dk_sweeps", []):
        rows.append((f"dk sweep {r['sweep']} (ko {r['ko']:g}, {r['piece']})",
                     f"node {r['node_err_max_mm']:.3g} mm", f"|dF| {r['F_abs_err_max']:.2g}", ""))
    for c in out.get("table4", []):
        rows.append((f"table4 {c['kind']} {c['side']} ({c['paper_name']})",
                     f"{c['rho_max_per_m']:.2f} 1/m",
                     f"paper {c['paper_rho_max_per_m']:.2f};"
                     f" before {c['before_rule_rho_max_per_m']:g}",
                     c["binding"]))
    return rows


def main() -> int:
    ap = parser(__doc__ or "")
    ap.add_argument("--quick", action="store_true", help="skip Table 4 (minutes)")
    ap.add_argument("--cold-cache", action="store_true",
                    help="also time the first build into an empty cache (minutes)")
    args = ap.parse_args()
    out: dict[str, Any] = {}
    t = time.perf_counter()
    out["load_s"] = problem_for(FO9, Paraboloid(4.0, 2.0)).load() or time.perf_counter() - t
    out["load_uptime_loadavg_1min"] = os.getloadavg()[0]
    fresh_start(out, args.cold_cache)
    table3(out)
    warm(out)
    fk(out)
    dk(out)
    if not args.quick:
        table4(out)
    out["end_uptime_loadavg_1min"] = os.getloadavg()[0]
    emit("fo solve: IK solver and kinematics (issue 16)", _strict(out), _rows(out),
         as_json=args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
