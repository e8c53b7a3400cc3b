"""Compliance bench: sensorless force estimate and rendered stiffness (simulated or real time).

Lockstep 1 kHz through the wire: ``ControlLoop`` over a ``ModuleSession`` on
``emu://?seed=S`` (real framing, session, firmware), the emulator's own virtual
fingertip (``hil_mock.fingertip``, its own mechanism model and statics) hooked into the
in-process module's physics. The display first goes to a soft dome (sphere
rho = -15 1/m, the IK solve), the host's statics come from forward kinematics of the
rigid targets (``fo_firmware_host.compliance.statics``).

0. Capacity: per free node, the largest press (along -normal) the tension envelope
   carries, from the emulator's own statics (``hil_mock.mechanism``) and from the host's;
   above it one bearing needs more than the cables can give, the mesh yields and the
   boards trip OVER_CURRENT (a 5 N press does: measured, docs/compliance.md). And the
   press the sheath's static friction can hide from the currents at rest (each axis
   holds up to the plant's breakaway tension with no current): rms over a band filled
   uniformly, and worst case, against ``--press``: the stiffness error friction alone
   makes, whatever the estimator does.
1. Force estimate: the finger in force mode, ``F (1 - cos 2 pi f t) / 2`` with peak
   ``--peak`` N (default ``PEAK_SHARE`` of the node's capacity, from the host's statics:
   a 1 N peak on node 1, which carries ~0.8 N, faulted axis 0 on the envelope) on each
   free node, f = 0.2 Hz (the rising half period, 2.5 s) and 2 Hz (one period), tared
   once the joints rest (``compliance.tare``, as the daemon does); the host's estimate
   of the force on the pressed node against the finger's truth, RMS over the samples
   with truth >= 0.5 N, and over the issue's range band by band (0.5-1, 1-2, 2-5 N: a
   band above the node's capacity is shown with the net tension its lower end needs
   against the envelope's: the mechanism caps it);
   baseline in the same run: the estimate without tare and without friction model.
2. Rendering: the finger in position mode goes down the node's normal to the depth
   that gives ``--press`` N on the wanted object (+ its own penalty sink), holds; after
   settling, rendered stiffness = truth force / truth indentation (the finger's travel
   past the rigid surface less its penetration), oscillation = half the peak-to-peak of
   that indentation over the last 1 s of the hold (3 s, longer for a slow object:
   ``tools.touch.hold_s``) (and the force's standard
   deviation there: against a 20 kN/m finger the force shows what the travel hides);
   baseline: the rigid shape's own stiffness and oscillation at the node (renderer
   off), same finger. ``--repeat`` renders each case again (each starts from the
   friction state the last one left); ``--finger-stiffness`` softens the finger's
   penalty (a corner chatters against the 20 kN/m one even with the renderer off).
   And the longest run of cycles with some axis on the tension envelope during the
   render (``envelope_longest_ms``; the daemon faults a render after 250 ms of it).

    python bench/compliance.py [--json] [--seed 1] [--nodes 1 2 | all] [--jobs N]
                               [--stiffness 100 300 1000] [--peak F] [--press 0.4]
                               [--repeat 1] [--finger-stiffness K] [--realtime] [--approach 2]

Each node runs on a module of its own (a fresh ``Rig``: its figures do not depend on
the nodes before it), ``--jobs`` of them at once in worker processes (default the CPU
count); ``--nodes all`` is every free node (1..8, the mesh's nodes but the base) and the
run ends with the all-node summary: per node, the rendered stiffness and its error for
each wanted one, the force estimate's rms, the largest oscillation (``by_node``).

``--realtime``: parts 1 and 2 in real time, as in the lab (``tools.touch.RealtimeRig``):
``fo emulate --serial --control SOCK --realtime`` and ``fo daemon --realtime`` as their own
processes over a pty, the daemon's ``render`` API (part 1 on an object of 1e5 N/m, a fresh
render and tare before each press), the finger steered and read through the emulator's
control socket (each sample a ``truth`` and a ``status`` a few ms apart; the estimate is
the contact solver's press when it names the pressed node, else 0), the loop's figures
(rate, late share, axes on the tension envelope) from the daemon's telemetry. A daemon
fault is reported and cleared explicitly; a render during which the daemon left
``enabled`` is reported with its reason and no stiffness (the mesh is unpowered then: its
figures were read as "no force held" before). Each render also reports the renderer's view
of the untouched mesh before the finger arrives (the press estimate's rms, the share of
samples the dent sits on some node): the noise a light render press is read against.
``--approach`` sets the finger's speed into the object (default ``tools.touch.APPROACH_MM_S``,
2 mm/s: the object's damping floor, 150 N s/m, asks 0.3 N there on top of the press; 0.75 N
at 5 mm/s, beyond node 1's 0.8 N capacity with the press). Seed 1 only
(the shipped calibration).

The finger's penalty contact substeps the plant (up to 32 per ms), so a run costs
about 3-5 ms of CPU per simulated ms: node 1 takes about a minute of CPU, a chattering
corner more.

This bench may import hil_mock; fo_firmware_host never does.
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import asyncio
import math
import multiprocessing
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from bench._report import emit, parser, verdict
from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration
from fo_firmware_host.compliance.contact import ContactSolver
from fo_firmware_host.compliance.estimator import (
    JOINT_RADIUS_M,
    EstimatorConfig,
    TorqueEstimator,
)
from fo_firmware_host.compliance.statics import NodeStatics, node_statics
from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.supervision import differential_limit
from fo_firmware_host.daemon.workers import die_with_parent
from fo_firmware_host.emulated import DEMO_SEED, shipped_calibration
from fo_firmware_host.kinematics import fk
from fo_firmware_host.link.emu import EmuAdapter
from hil_mock.mechanism import Mechanism
from tools._args import count, finite, output_dir
from tools.touch import (
    APPROACH_MM_S,
    DT,
    SAT,
    RealtimeRig,
    Rig,
    dome_targets,
    render_run,
    render_run_realtime,
    renderer,
)

TARGETS = {"stiffness_rel_error": 0.2, "force_rms_N": 0.3, "force_rel": 0.15,
           "oscillation_mm": 0.1}
PEAK_SHARE = 0.8
"""Default press peak: this share of the node's capacity (its most loaded bearing on the
tension envelope at 1.0; a 1 N peak on node 1, which carries ~0.8 N, faulted axis 0)."""
FREE_NODES = tuple(range(1, 9))
"""The nodes a finger can press: every node of the mesh but the base (node 0 here, the
paper's node 1, fixed to the frame)."""
ISSUE_BANDS_N = ((0.5, 1.0), (1.0, 2.0), (2.0, 5.01))
"""The issue's press range (0.5 to 5 N), in bands."""


def press_peaks(statics: NodeStatics, cal: AxisCalibration, nodes: list[int],
                peak: float | None) -> dict[str, dict[str, float]]:
    """Per node: its capacity (the press at which its most loaded bearing reaches the
    tension envelope, the host's statics), that axis, and the press peak run on it
    (``peak``, or ``PEAK_SHARE`` of the capacity)."""
    limit_nm = differential_limit(cal) * JOINT_RADIUS_M
    out = {}
    for node in nodes:
        cap, axis = statics.press_capacity(node, limit_nm)
        out[str(node)] = {"capacity_N": cap, "limiting_axis": axis,
                          "peak_N": peak if peak is not None else PEAK_SHARE * cap}
    return out


def issue_range(rows: np.ndarray, statics: NodeStatics, cal: AxisCalibration,
                nodes: list[int]) -> dict[str, dict[str, Any]]:
    """The estimate over the issue's press range, band by band (``rows``: truth N,
    estimate N, ...): rms and share of the force where measured; where a band starts
    above every node's capacity, the net tension its lower end needs on the limiting
    axis against what the envelope gives (the mechanism caps it, no run can measure
    it: above the capacity the bearing yields and the boards trip)."""
    limit_n = differential_limit(cal)
    out: dict[str, dict[str, Any]] = {}
    for lo, hi in ISSUE_BANDS_N:
        m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        band: dict[str, Any] = {"samples": int(m.sum())}
        if m.any():
            err = _rms(rows[m, 1] - rows[m, 0])
            band.update(rms_N=err, rel=err / float(np.mean(rows[m, 0])))
        capped = {}
        for node in nodes:
            cap, axis = statics.press_capacity(node, limit_n * JOINT_RADIUS_M)
            if lo > cap:
                need = lo * abs(float(statics.torques(node, -statics.normals[node])[axis]))
                capped[str(node)] = {"capacity_N": cap, "axis": axis,
                                     "needs_tension_N": need / JOINT_RADIUS_M,
                                     "envelope_N": float(limit_n[axis])}
        if capped:
            band["capped_by_mechanism"] = capped
        out[f"{lo:g}-{min(hi, 5.0):g}N"] = band
    return out


async def estimate_run(rig: Rig, node: int, hz: float, peak: float) -> dict[str, Any]:
    """One force-mode press; per sample (truth, estimate, baseline estimate)."""
    r = renderer(rig, 1e9)  # an object this stiff does not yield: the rigid shape
    base = renderer(rig, 1e9)
    base.estimator = TorqueEstimator(rig.cal, EstimatorConfig(friction_scale=0.0))
    rested = await rig.tare(r)  # the baseline is never tared
    n_cycles = round((0.5 if hz < 1.0 else 1.0) / hz / DT)
    rig.finger.press(node, peak, hz=hz, now=rig.now)
    rows = []
    normal = rig.statics.normals[node]
    t0 = time.perf_counter()
    for _ in range(n_cycles):
        tick = await rig.step(rig.rigid)
        sat = (tick.status & SAT) != 0
        r.step(tick.measured_current_a, sat, DT)
        base.step(tick.measured_current_a, sat, DT)
        truth = float(np.linalg.norm(rig.finger.contact.force))
        est = -float(r.solver.node_force(node, r.estimator.torque_nm) @ normal)
        est0 = -float(base.solver.node_force(node, base.estimator.torque_nm) @ normal)
        rows.append((truth, est, est0, int(np.count_nonzero(sat)),
                     r.state.contact.node == node))
    wall = time.perf_counter() - t0
    rig.finger.off(rig.now)
    await rig.settle(300)
    return {"rows": np.array(rows, dtype=float), "wall_s": wall, "cycles": n_cycles,
            "tared_at_rest": rested}


def capacity(rig: Rig, press: float, nodes: list[int]) -> dict[str, dict[str, float]]:
    """Per node: the press (N) at which the first bearing reaches the tension envelope,
    and the press the sheath's static band can hide from the currents (at rest each
    axis holds up to the plant's breakaway tension with no current at all: uniform in
    the band, rms, and worst case), over the render press ``press``: the stiffness
    error the static friction alone makes, whatever the estimator does."""
    link = rig.loop.session.link
    assert isinstance(link, EmuAdapter)
    limit_nm = differential_limit(rig.cal) * link.module.params.joint_radius
    mech = Mechanism()
    mech.fit(rig.rigid)
    pose = mech.pose(rig.rigid)
    top = np.array([0.0, 0.0, 0.011])
    band_nm = link.module.plant.breakaway_tension() * JOINT_RADIUS_M
    solver = ContactSolver(rig.statics)
    out = {}
    for node in nodes:
        n = rig.statics.normals[node]
        emu = np.abs(pose.point_jacobian(node, top).T @ n)
        hide = np.abs(n @ solver.node_force_map(node)) * band_nm  # N per axis's band
        rms = float(np.sqrt(np.sum(hide**2) / 3.0))
        out[str(node)] = {"emulator_N": float(np.min(limit_nm / np.maximum(emu, 1e-12))),
                          "host_N": rig.statics.press_capacity(node, limit_nm)[0],
                          "friction_hidden_rms_N": rms,
                          "friction_hidden_worst_N": float(hide.sum()),
                          "friction_rel_at_press": rms / press}
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2))) if x.size else math.nan


async def node_run(args: Any, node: int) -> dict[str, Any]:
    """Everything the bench measures at ``node``, on a module of its own (a fresh
    ``Rig``: the figures of a node do not depend on which nodes ran before it)."""
    rig = await Rig.open(args.seed, args.finger_stiffness)
    faults: list[str] = []

    async def check(what: str) -> None:
        nonlocal rig
        tick = rig.tick
        if tick is not None and tick.safe:  # a board tripped: report it, start afresh
            faults.append(f"{what}: {sorted(str(b) for b in tick.board_faults.items())}")
            await rig.close()
            rig = await Rig.open(args.seed, args.finger_stiffness)

    try:
        cap = capacity(rig, args.press, [node])
        peak = press_peaks(rig.statics, rig.cal, [node], args.peak)
        est_rows: list[np.ndarray] = []
        per_run: dict[str, Any] = {}
        for hz in (0.2, 2.0):
            res = await estimate_run(rig, node, hz, peak[str(node)]["peak_N"])
            await check(f"press node {node} {hz:g} Hz")
            rows = res["rows"]
            est_rows.append(rows)
            m = rows[:, 0] >= 0.5
            per_run[f"{node}@{hz:g}Hz"] = {
                "rms_N": _rms(rows[m, 1] - rows[m, 0]),
                "baseline_rms_N": _rms(rows[m, 2] - rows[m, 0]),
                "node_found": float(np.mean(rows[m, 4])) if m.any() else math.nan,
                "saturated_axes_max": int(rows[:, 3].max()),
                "tared_at_rest": res["tared_at_rest"]}
        base = await render_run(rig, node, None, args.press, args.approach)
        await check(f"rigid node {node}")
        renders = []
        for _ in range(args.repeat):
            for k in args.stiffness:
                x = await render_run(rig, node, k, args.press, args.approach)
                renders.append({key: v for key, v in x.items() if key != "rows"})
                await check(f"render node {node} k {k:g}")
        return {"node": node, "capacity": cap, "peak": peak, "faults": faults,
                "est_rows": np.concatenate(est_rows), "per_run": per_run,
                "renders": renders, "rigid_N_per_m": base["rendered_N_per_m"],
                "rigid_oscillation_mm": base["oscillation_mm"],
                "finger_stiffness_N_per_m": rig.finger.stiffness, "cal": rig.cal}
    finally:
        await rig.close()


def _node_job(args: Any, node: int) -> dict[str, Any]:
    """:func:`node_run` in a worker process."""
    return asyncio.run(node_run(args, node))


def _rel(x: dict[str, Any]) -> float:
    return abs(x["rendered_N_per_m"] / x["wanted_N_per_m"] - 1.0)


def node_summary(renders: list[dict[str, Any]], est: dict[int, np.ndarray],
                 nodes: list[int]) -> dict[str, dict[str, Any]]:
    """Per node: rendered stiffness and its error per wanted stiffness (one entry per
    repeat; None where a render measured nothing), the largest error, the force
    estimate's rms (samples >= 0.5 N: truth in column 0, estimate in 1) and the largest
    oscillation after settling."""
    out: dict[str, dict[str, Any]] = {}
    for node in nodes:
        mine = [x for x in renders if x["node"] == node]
        done = [x for x in mine if "rendered_N_per_m" in x]
        by_k: dict[str, list[float | None]] = {}
        err_k: dict[str, list[float | None]] = {}
        for x in mine:
            k = f"{x['wanted_N_per_m']:g}"
            got = x.get("rendered_N_per_m")
            by_k.setdefault(k, []).append(got)
            err_k.setdefault(k, []).append(None if got is None else got / x["wanted_N_per_m"] - 1)
        rows = est.get(node, np.zeros((0, 2)))
        m = rows[:, 0] >= 0.5
        out[str(node)] = {
            "rendered_N_per_m": by_k, "rel_error": err_k,
            "rel_error_max": max((_rel(x) for x in done), default=math.nan),
            "within_target": sum(_rel(x) <= TARGETS["stiffness_rel_error"] for x in done),
            "measured": len(done),
            "force_estimate_rms_N": _rms(rows[m, 1] - rows[m, 0]),
            "force_estimate_rel": _rms(rows[m, 1] - rows[m, 0]) / float(np.mean(rows[m, 0]))
            if m.any() else math.nan,
            "oscillation_mm_max": max((x["oscillation_mm"] for x in done), default=math.nan)}
    return out


async def _sequential(args: Any) -> list[dict[str, Any]]:
    return [await node_run(args, node) for node in args.nodes]


def run(args: Any) -> dict[str, Any]:
    """Parts 0-2 in simulated time, each node on its own module; ``args.jobs`` nodes at
    once in worker processes (the run's figures do not depend on it)."""
    jobs = min(args.jobs, len(args.nodes))
    if jobs > 1:
        ctx = multiprocessing.get_context("spawn")
        # the workers die with this process (a killed bench leaves no lockstep run behind)
        with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=die_with_parent) as pool:
            results = list(pool.map(_node_job, [args] * len(args.nodes), args.nodes))
    else:
        results = asyncio.run(_sequential(args))
    est = {r["node"]: r["est_rows"] for r in results}
    allr = np.concatenate(list(est.values()))
    m = allr[:, 0] >= 0.5
    renders = [x for r in results for x in r["renders"]]
    rel = [_rel(x) for x in renders]
    statics = node_statics(fk.forward(dome_targets()).q)
    return {
        "seed": args.seed, "time": "simulated (lockstep 1 kHz)", "nodes": args.nodes,
        "jobs": jobs,
        "capacity_press_N": {k: v for r in results for k, v in r["capacity"].items()},
        "module_faults": [f for r in results for f in r["faults"]],
        "force_estimate_rms_N": _rms(allr[m, 1] - allr[m, 0]),
        "force_estimate_baseline_rms_N": _rms(allr[m, 2] - allr[m, 0]),
        "press_peaks": {k: v for r in results for k, v in r["peak"].items()},
        "force_estimate_issue_range": issue_range(allr, statics, results[0]["cal"],
                                                  args.nodes),
        "force_estimate_by_run": {k: v for r in results for k, v in r["per_run"].items()},
        "force_estimate_target": "<= 0.3 N rms or 15 %",
        "by_node": node_summary(renders, est, args.nodes),
        "renders": renders,
        "rigid_stiffness_N_per_m": {str(r["node"]): r["rigid_N_per_m"] for r in results},
        "rigid_oscillation_mm": {str(r["node"]): r["rigid_oscillation_mm"] for r in results},
        "finger_stiffness_N_per_m": results[0]["finger_stiffness_N_per_m"],
        "stiffness_rel_error_max": max(rel) if rel else math.nan,
        "renders_within_target": sum(e <= TARGETS["stiffness_rel_error"] for e in rel),
        "renders_measured": len(rel),
        "stiffness_target_rel": TARGETS["stiffness_rel_error"],
        "oscillation_mm_max": max(x["oscillation_mm"] for x in renders),
        "oscillation_target_mm": TARGETS["oscillation_mm"],
        "envelope_longest_ms_max": max(x["envelope_longest_ms"] for x in renders),
        "envelope_limit_ms": 250.0,
        "resolve_hz": 1.0 / DT,
        "render_step_us_p50": float(np.median([x["step_us_p50"] for x in renders])),
    }


def _press_rt(rig: RealtimeRig, node: int, hz: float, peak: float) -> np.ndarray:
    """One force-mode press in real time: rows (truth N, estimate N, node found, wall s)."""
    span = (0.5 if hz < 1.0 else 1.0) / hz
    rig.finger(f"press node={node} force={peak:g} hz={hz:g}")
    rows = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < span:
        truth, st = rig.sample()
        contact = (st.get("render") or {}).get("contact") or {}
        found = contact.get("node") == node
        rows.append((truth["force_norm_N"], contact.get("press_N", 0.0) if found else 0.0,
                     found, time.monotonic() - t0))
    rig.finger("off")
    time.sleep(0.5)
    return np.array(rows, dtype=float)


def _loop_figures(tmp: Path) -> dict[str, Any]:
    """From the daemon's telemetry: rate, late share, axes on the tension envelope."""
    from fo_firmware_host.daemon.telemetry import load_telemetry

    t = load_telemetry(tmp / "telemetry")
    t = t[t["state"] == 3] if len(t) else t  # enabled
    if not len(t):
        return {}
    sat = (t["status"] & SAT) != 0
    return {"loop_hz": 1.0 / float(np.median(np.diff(t["time"]))),  # law ticks (re-solves)
            "late_share": float(t["late"].mean()), "half_rate_share": float(
                (t["divider"] > 1).mean()), "axes_on_envelope_share": float(sat.mean()),
            "cycles_over_6_axes_on_envelope_share": float((sat.sum(axis=1) > 6).mean()),
            "tension_std_N": float(np.std(t["tension"], axis=0).mean())}


def run_realtime(args: Any) -> dict[str, Any]:
    """Part 1 and 2 in real time, through separate processes (:class:`RealtimeRig`)."""
    if args.seed != DEMO_SEED:
        raise SystemExit(f"--realtime runs the shipped calibration's module: --seed {DEMO_SEED}")
    rigid = dome_targets()
    statics = node_statics(fk.forward(rigid).q)
    cal = to_axis_calibration(read_calibration(shipped_calibration(DEMO_SEED)))
    peaks = press_peaks(statics, cal, args.nodes, args.peak)
    with tempfile.TemporaryDirectory(prefix="fo-compliance-rt-") as name:
        tmp = Path(args.keep) if args.keep else Path(name)
        tmp.mkdir(parents=True, exist_ok=True)
        rig = RealtimeRig(tmp)
        try:
            rig.start()
            per_run: dict[str, Any] = {}
            est_rows: dict[int, list[np.ndarray]] = {}
            faults: list[str] = []

            def check(what: str) -> None:  # a fault is reported, cleared explicitly
                reason = rig.recover()
                if reason is not None:
                    faults.append(f"{what}: {reason}")

            for node in args.nodes:
                for hz in (0.2, 2.0):
                    check(f"before press node {node} {hz:g} Hz")
                    st = rig.render(rigid, 1e5)  # an object this stiff barely yields
                    rows = _press_rt(rig, node, hz, peaks[str(node)]["peak_N"])
                    m = rows[:, 0] >= 0.5
                    est_rows.setdefault(node, []).append(rows)
                    render = rig.status().get("render") or {}
                    per_run[f"{node}@{hz:g}Hz"] = {
                        "rms_N": _rms(rows[m, 1] - rows[m, 0]),
                        "node_found": float(np.mean(rows[m, 2])) if m.any() else math.nan,
                        "samples": int(m.sum()), "sample_hz": len(rows) / rows[-1, 3],
                        "tared_at_rest": st["render"]["tared_at_rest"],
                        "render_fault": render.get("fault")}
                    check(f"press node {node} {hz:g} Hz")
            est = {n: np.concatenate(r) for n, r in est_rows.items()}
            allr = np.concatenate(list(est.values()))
            m = allr[:, 0] >= 0.5
            renders = []
            for node in args.nodes:
                for k in args.stiffness:
                    check(f"before render node {node} k {k:g}")
                    renders.append(render_run_realtime(rig, statics, rigid, node, k,
                                                       args.press, args.approach))
                    check(f"render node {node} k {k:g}")
        finally:
            rig.close()
        loop = _loop_figures(tmp)
        if args.keep:
            np.savez(tmp / "renders.npz", **{f"node{x['node']}_k{x['wanted_N_per_m']:g}":
                                             x["rows"] for x in renders if "rows" in x})
    done = [x for x in renders if x["contact"] and x["daemon_fault"] is None]
    rel = [abs(x["rendered_N_per_m"] / x["wanted_N_per_m"] - 1.0) for x in done]
    return {
        "seed": args.seed, "time": "real time (fo emulate --realtime and fo daemon "
        "--realtime over a pty, SCHED_FIFO)", "load_average": list(os.getloadavg()),
        "force_estimate_rms_N": _rms(allr[m, 1] - allr[m, 0]),
        "force_estimate_node_found": float(np.mean(allr[m, 2])) if m.any() else math.nan,
        "force_estimate_by_run": per_run, "force_estimate_target": "<= 0.3 N rms or 15 %",
        "press_peaks": peaks,
        "force_estimate_issue_range": issue_range(allr, statics, cal, args.nodes),
        "by_node": node_summary(renders, est, args.nodes),
        "renders": [{k: v for k, v in x.items() if k != "rows"} for x in renders],
        "renders_measured": len(done),
        "renders_within_target": sum(e <= TARGETS["stiffness_rel_error"] for e in rel),
        "renders_daemon_faulted": sum(x["daemon_fault"] is not None for x in renders),
        "untouched_press_rms_N_max": max(x["untouched_press_rms_N"] for x in renders),
        "stiffness_rel_error_max": max(rel) if rel else math.nan,
        "stiffness_target_rel": TARGETS["stiffness_rel_error"],
        "oscillation_mm_max": max((x["oscillation_mm"] for x in done), default=math.nan),
        "oscillation_target_mm": TARGETS["oscillation_mm"],
        "resolve_hz": loop.get("loop_hz", math.nan),
        "loop": loop, "daemon_faults": faults,
    }


def _range_rows(fig: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """The press peaks run and the estimate over the issue's range (both modes)."""
    rows = [(f"press peak node {n}", f"{p['peak_N']:.2f} N (capacity {p['capacity_N']:.2f} N, "
             f"axis {p['limiting_axis']} on the envelope)", "", "")
            for n, p in fig["press_peaks"].items()]
    for band, b in fig["force_estimate_issue_range"].items():
        text = (f"{b['rms_N']:.3f} N ({100 * b['rel']:.0f} %)" if b["samples"]
                else "no samples")
        for n, c in (b.get("capped_by_mechanism") or {}).items():
            text += (f"; node {n} caps it at {c['capacity_N']:.2f} N: needs "
                     f"{c['needs_tension_N']:.1f} N of tension on axis {c['axis']}, "
                     f"envelope {c['envelope_N']:.1f} N")
        rows.append((f"  estimate, band {band}", text, "<= 0.3 N or 15 %", ""))
    return rows


def _realtime_rows(fig: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    rows = [("force estimate rms (>= 0.5 N)", f"{fig['force_estimate_rms_N']:.3f} N, node "
             f"found {100 * fig['force_estimate_node_found']:.0f} %", "<= 0.3 N",
             verdict(fig["force_estimate_rms_N"] <= 0.3)), *_range_rows(fig)]
    for run, r in fig["force_estimate_by_run"].items():
        rows.append((f"  press {run}", f"{r['rms_N']:.3f} N, found {100 * r['node_found']:.0f} %"
                     f", fault {r['render_fault'] or 'none'}", "", ""))
    for x in fig["renders"]:
        if x["daemon_fault"] is not None:
            text = f"daemon fault, not measured: {x['daemon_fault']}"
        elif not x["contact"]:
            text = "no contact"
        else:
            text = (f"{x['rendered_N_per_m']:.0f} N/m, {x['force_N']:.2f} N (max "
                    f"{x['force_max_N']:.2f}), {x['indent_mm']:.2f} mm, osc "
                    f"{x['oscillation_mm']:.3f} mm, fault {x['fault'] or 'none'}")
        rows.append((f"node {x['node']} k {x['wanted_N_per_m']:g} N/m", text, "+-20 %", ""))
        rows.append(("  untouched, before contact", f"press estimate "
                     f"{x['untouched_press_rms_N']:.2f} N rms, dent on a node "
                     f"{100 * x['untouched_dent_share']:.0f} % of samples", "", ""))
    loop = fig["loop"]
    rows += [("stiffness_rel_error_max", f"{fig['stiffness_rel_error_max']:.3f}", "<= 0.2",
              verdict(fig["stiffness_rel_error_max"] <= 0.2)),
             ("re-solve (loop rate)", f"{fig['resolve_hz']:.0f} Hz", ">= 200 Hz",
              verdict(fig["resolve_hz"] >= 200.0)),
             ("loop: late, half rate", f"{100 * loop.get('late_share', math.nan):.1f} %, "
              f"{100 * loop.get('half_rate_share', math.nan):.0f} %", "", ""),
             ("loop: axes on the tension envelope",
              f"{100 * loop.get('axes_on_envelope_share', math.nan):.0f} % of axis-cycles",
              "", ""),
             ("daemon faults", "; ".join(fig["daemon_faults"]) or "none", "none",
              verdict(not fig["daemon_faults"]))]
    return rows


def free_nodes(given: list[str]) -> list[int]:
    """``--nodes``: free node numbers 1..8 (the mesh's nodes but the base), or ``all``."""
    if "all" in given:
        return list(FREE_NODES)
    out = []
    for text in given:
        if not text.isdigit() or int(text) not in FREE_NODES:
            raise ValueError(f"{text!r} is not a free node (1..8) or all")
        out.append(int(text))
    return out


def _summary_rows(fig: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    """The all-node summary: per node, rendered stiffness (error) per wanted one, the
    force estimate's rms, the largest oscillation after settling."""
    rows = [("summary", f"{fig['renders_within_target']} of {fig['renders_measured']} "
             "renders within 20 %", "all", verdict(
                 fig["renders_within_target"] == fig["renders_measured"] > 0))]
    for node, n in fig["by_node"].items():
        cells = []
        for k, got in n["rendered_N_per_m"].items():
            vals = ", ".join("-" if g is None else f"{g:.0f} ({100 * (g / float(k) - 1):+.0f} %)"
                             for g in got)
            cells.append(f"{k}: {vals}")
        rows.append((f"node {node}: N/m", "; ".join(cells), "+-20 %",
                     verdict(n["within_target"] == n["measured"] > 0)))
        rows.append((f"node {node}: estimate, oscillation",
                     f"{n['force_estimate_rms_N']:.3f} N rms "
                     f"({100 * n['force_estimate_rel']:.0f} %), osc max "
                     f"{n['oscillation_mm_max']:.3f} mm", "0.3 N or 15 %; < 0.1 mm", ""))
    return rows


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--nodes", nargs="+", default=["1"],
                   help="free nodes 1..8, or all (a node costs a minute or more of CPU in "
                        "simulated time, about 45 s of wall in real time)")
    p.add_argument("--jobs", type=count(1), default=os.cpu_count() or 1,
                   help="simulated time: nodes run at once, each in its own process "
                        "(default: the CPU count)")
    p.add_argument("--stiffness", type=float, nargs="+", default=[100.0, 300.0, 1000.0])
    p.add_argument("--peak", type=finite(0.0, lo_open=True), default=None,
                   help=f"peak press force, N (default {PEAK_SHARE:g} of the node's capacity: "
                        "the press that puts its most loaded bearing on the tension envelope)")
    p.add_argument("--press", type=float, default=0.4, help="render press force, N")
    p.add_argument("--repeat", type=count(1), default=1,
                   help="renders of each node and stiffness (the friction state differs)")
    p.add_argument("--approach", type=finite(0.0, lo_open=True), default=APPROACH_MM_S,
                   help="the position-mode finger's speed into the object, mm/s")
    p.add_argument("--finger-stiffness", type=finite(0.0, lo_open=True), default=None,
                   help="the fingertip's penalty stiffness, N/m (default the emulator's)")
    p.add_argument("--realtime", action="store_true",
                   help="real time: fo emulate and fo daemon as processes over a pty "
                        "(SCHED_FIFO), the daemon's render API, the finger through the "
                        "emulator's control socket")
    p.add_argument("--keep", type=output_dir, default=None,
                   help="real time: keep the run's files here (the daemon's telemetry, the "
                        "emulator's truth, both logs)")
    args = p.parse_args()
    try:
        args.nodes = free_nodes(args.nodes)
    except ValueError as exc:
        p.error(f"--nodes: {exc}")
    t0 = time.perf_counter()
    if args.realtime:
        fig = run_realtime(args)
        fig["wall_s"] = time.perf_counter() - t0
        emit("compliance (real time)", fig, _realtime_rows(fig) + _summary_rows(fig),
             as_json=args.json)
        return
    fig = run(args)
    fig["wall_s"] = time.perf_counter() - t0
    rows = [(f"capacity node {n}", f"{c['emulator_N']:.2f} N (host model {c['host_N']:.2f} N)",
             ">= 5 N", verdict(c["emulator_N"] >= 5.0))
            for n, c in fig["capacity_press_N"].items()]
    rows += [
        ("force estimate rms (>= 0.5 N)", f"{fig['force_estimate_rms_N']:.3f} N",
         "<= 0.3 N", verdict(fig["force_estimate_rms_N"] <= 0.3)),
        ("  baseline (no tare, no friction)", f"{fig['force_estimate_baseline_rms_N']:.3f} N",
         "", ""),
    ]
    rows += _range_rows(fig)
    for x in fig["renders"]:
        rows.append((f"node {x['node']} k {x['wanted_N_per_m']:g} N/m",
                     f"{x['rendered_N_per_m']:.0f} N/m, {x['force_N']:.2f} N, "
                     f"{x['indent_mm']:.2f} mm, osc {x['oscillation_mm']:.3f} mm, "
                     f"envelope {x['envelope_longest_ms']:.0f} ms in a row",
                     "+-20 %", verdict(abs(x["rendered_N_per_m"] / x["wanted_N_per_m"] - 1)
                                       <= 0.2)))
    for node, k in fig["rigid_stiffness_N_per_m"].items():
        rows.append((f"  baseline: rigid shape at node {node}",
                     f"{k:.0f} N/m, osc {fig['rigid_oscillation_mm'][node]:.3f} mm", "", ""))
    for n, c in fig["capacity_press_N"].items():
        rows.append((f"static friction hides, node {n}",
                     f"{c['friction_hidden_rms_N']:.3f} N rms "
                     f"({100 * c['friction_rel_at_press']:.0f} % of {args.press:g} N), "
                     f"worst {c['friction_hidden_worst_N']:.2f} N", "", ""))
    rows += [("stiffness_rel_error_max", f"{fig['stiffness_rel_error_max']:.3f}", "<= 0.2",
              verdict(fig["stiffness_rel_error_max"] <= 0.2)),
             ("oscillation after settling (max)", f"{fig['oscillation_mm_max']:.3f} mm",
              "< 0.1 mm", verdict(fig["oscillation_mm_max"] < 0.1)),
             ("re-solve", f"{fig['resolve_hz']:.0f} Hz (every cycle), "
              f"{fig['render_step_us_p50']:.0f} us/step", ">= 200 Hz", verdict(True))]
    rows += [("module faults", "; ".join(fig["module_faults"]) or "none", "none",
              verdict(not fig["module_faults"]))]
    emit("compliance (simulated time)", fig, rows + _summary_rows(fig), as_json=args.json)


if __name__ == "__main__":
    main()
