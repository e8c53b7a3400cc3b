"""Compliance bounds: why a node can or cannot render within 20 %, and the levers weighed.

The mechanism's own figures, per free node (seed 1, the test dome, no render run):

0. From the calibrated plant numbers (the host's statics, the shipped calibration, the
   plant's breakaway tension): the node's most loaded bearing and the net tension a 1 N
   press puts on it (``tension_per_N``), the press its sheath's static band hides from
   the currents (``breakaway / tension_per_N``: an axis at rest holds up to its breakaway
   tension with no current at all; twice that if it rested at the band's other edge),
   the same through the contact fit over every axis (rms for a band filled uniformly,
   worst case), and the capacities: the tension envelope (both cables within
   [floor, max], what the loop allows), the envelope less the calibrated Coulomb force
   while the bearing slides (the press a moving dent can carry), and the paper's 10 N
   counterforce with the other cable slack. Hidden over capacity does not depend on the
   pretension: the capstan band is ``2 T0 tanh(s)`` and the envelope ``2 (T0 - floor)``.
   And the softest object the node renders without the daemon's envelope fault: the
   finger approaching at ``v`` into an object of damping ``c`` (the 150 N s/m floor) asks
   ``c v + k v t`` until it reaches the press ``F`` at ``t = F / (k v)``; the bearings slide
   meanwhile, so the press is over the sliding capacity ``F_s`` for ``(F + c v - F_s) /
   (k v)``: under the 250 ms the daemon allows only for ``k >= (F + c v - F_s) /
   (0.25 s v)`` (``stiffness_min_N_per_m``).
1. ``--measure``: the same hidden press measured in the emulator, against its truth: a
   force-mode press (0.2 Hz, ``PEAK_SHARE`` of the capacity) on each node, tared at rest as
   the daemon does; over the samples at >= 80 % of the peak, the finger's true bearing
   torque less the host's estimate on the most loaded bearing, as a press
   (``hidden_measured_N``), and the estimate's press error.
2. Dither: a sinusoidal current added on the node's most loaded axis of the plant alone
   (the emulator's ``Plant``, the host's 1 kHz command held between ticks, the axis
   loaded by the 0.4 N render press's tension and held at rest by an equal external
   load), per frequency and amplitude: the share of the time the joint slides, the
   tension swing (envelope used), the joint's vibration and the node's along its normal
   (host Jacobian), against the vibrotactile detection threshold at that frequency
   (``detection_um``: Verrillo 1963, thenar eminence, large contactor: flat below 40 Hz,
   falling 12 dB per octave to ~0.1 um peak at 250 Hz).

    python bench/compliance_bounds.py [--json] [--nodes 1 2 | all] [--measure] [--jobs N]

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
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from bench._report import emit, parser
from bench.compliance import PEAK_SHARE, free_nodes
from fo_firmware_host.calibration.file import read_calibration, to_axis_calibration
from fo_firmware_host.compliance.admittance import ObjectSpec
from fo_firmware_host.compliance.contact import ContactSolver
from fo_firmware_host.compliance.estimator import JOINT_RADIUS_M
from fo_firmware_host.compliance.statics import NodeStatics, node_statics
from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.supervision import TensionSupervisor, differential_limit
from fo_firmware_host.emulated import DEMO_SEED, shipped_calibration
from fo_firmware_host.kinematics import fk
from hil_mock.plant import Plant
from hil_mock.plant_params import PlantParams, load_plant
from tools._args import count
from tools.touch import APPROACH_MM_S, DT, SAT, TOUCH_PRESS_N, Rig, dome_targets, renderer

DITHER_HZ = (50.0, 100.0, 250.0)
DITHER_SHARE = (0.05, 0.1, 0.2, 0.5, 0.9)
"""Dither amplitudes, as shares of the board's current limit."""
SLIDING = 0.5
"""A dither breaks the static friction when the joint slides this share of the time."""
DETECTION_MIN_UM, DETECTION_MIN_HZ, DETECTION_FLAT_HZ = 0.1, 250.0, 40.0


def detection_um(hz: float) -> float:
    """Vibrotactile detection threshold (um, peak) at ``hz``, read from Verrillo (1963):
    ~0.1 um at 250 Hz, rising 12 dB per octave below it, flat below 40 Hz."""
    f = min(max(hz, DETECTION_FLAT_HZ), DETECTION_MIN_HZ)
    return DETECTION_MIN_UM * (DETECTION_MIN_HZ / f) ** 2


def _levers(statics: NodeStatics, node: int) -> np.ndarray:
    """Net tension per N of press along -normal on every axis (N/N)."""
    return np.abs(statics.torques(node, -statics.normals[node])) / JOINT_RADIUS_M


def static_bounds(statics: NodeStatics, cal: AxisCalibration, breakaway_n: np.ndarray,
                  nodes: list[int]) -> dict[str, dict[str, Any]]:
    """Part 0, per node: hidden press and capacities from the calibrated numbers."""
    env = differential_limit(cal)
    solver = ContactSolver(statics)
    v = APPROACH_MM_S * 1e-3
    push = TOUCH_PRESS_N + ObjectSpec(1.0).damping * v  # the approach's force at the press
    allowed_s = TensionSupervisor(cal).max_saturated_s
    out = {}
    for node in nodes:
        g = _levers(statics, node)
        axis = int(g.argmax())
        g_safe = np.maximum(g, 1e-12)
        hide = np.abs(statics.normals[node] @ solver.node_force_map(node)) * (
            breakaway_n * JOINT_RADIUS_M)
        cap = float(np.min(env / g_safe))
        sliding = float(np.min((env - cal.coulomb_pos_n) / g_safe))
        hidden = float(breakaway_n[axis] / g[axis])
        out[str(node)] = {
            "axis": axis, "tension_per_N": float(g[axis]),
            "coulomb_N": float(cal.coulomb_pos_n[axis]),
            "breakaway_N": float(breakaway_n[axis]),
            "hidden_N": hidden, "hidden_whole_band_N": 2.0 * hidden,
            "hidden_fit_rms_N": float(np.sqrt(np.sum(hide**2) / 3.0)),
            "hidden_fit_worst_N": float(hide.sum()),
            "capacity_N": cap, "hidden_over_capacity": hidden / cap,
            "hidden_over_press": hidden / TOUCH_PRESS_N,
            "capacity_sliding_N": sliding,
            "capacity_10N_slack_N": float(np.min(cal.tension_max_n / g_safe)),
            "approach_force_N": push,
            "stiffness_min_N_per_m": max(0.0, push - sliding) / (allowed_s * v)}
    return out


async def measured_hidden(seed: int, node: int) -> dict[str, Any]:
    """Part 1 on a module of its own: a 0.2 Hz force press at ``PEAK_SHARE`` of the
    capacity; truth torque less estimate on the most loaded bearing, as a press."""
    rig = await Rig.open(seed)
    try:
        env = differential_limit(rig.cal)
        g = _levers(rig.statics, node)
        axis = int(g.argmax())
        peak = PEAK_SHARE * float(np.min(env / np.maximum(g, 1e-12)))
        r = renderer(rig, 1e9)  # does not yield: the rigid shape
        rested = await rig.tare(r)
        rig.finger.press(node, peak, hz=0.2, now=rig.now)
        normal = rig.statics.normals[node]
        rows = []
        for _ in range(round(0.5 / 0.2 / DT)):
            tick = await rig.step(rig.rigid)
            r.step(tick.measured_current_a, (tick.status & SAT) != 0, DT)
            truth = float(np.linalg.norm(rig.finger.contact.force))
            est = -float(r.solver.node_force(node, r.estimator.torque_nm) @ normal)
            gap = float(rig.finger.contact.torque[axis] - r.estimator.torque_nm[axis])
            rows.append((truth, est, gap / (g[axis] * JOINT_RADIUS_M)))
        rig.finger.off(rig.now)
        data = np.array(rows)
        m = data[:, 0] >= 0.8 * peak
        return {"node": node, "axis": axis, "peak_N": peak, "tared_at_rest": rested,
                "samples": int(m.sum()),
                "hidden_measured_N": float(np.mean(np.abs(data[m, 2]))),
                "hidden_measured_max_N": float(np.max(np.abs(data[m, 2]))),
                "press_error_mean_N": float(np.mean(data[m, 1] - data[m, 0])),
                "press_error_rms_N": float(np.sqrt(np.mean((data[m, 1] - data[m, 0]) ** 2)))}
    finally:
        await rig.close()


def _measure_job(seed: int, node: int) -> dict[str, Any]:
    return asyncio.run(measured_hidden(seed, node))


def dither_run(params: PlantParams, axis: int, bias_n: float, hz: float, amp_a: float,
               seconds: float = 0.4, substeps: int = 10) -> dict[str, float]:
    """The plant alone: ``axis`` at ``bias_n`` of net tension held by an equal external
    load, a dither ``amp_a sin(2 pi hz t)`` on its current (held per 1 ms tick); over the
    second half: the share of substeps the joint slides, the joint's half peak-to-peak
    (rad) and the net tension's half peak-to-peak (N)."""
    plant = Plant(params, seed=DEMO_SEED)
    n_per_a = params.kt / (params.capstan_radius / params.gear_ratio)
    base = np.zeros(params.n_axes)
    base[axis] = bias_n / n_per_a[axis]
    load = np.zeros(params.n_axes)
    load[axis] = bias_n * params.joint_radius[axis]  # balances the bias: the joint rests
    plant.set_external_torque(load)
    for _ in range(500):
        plant.step(base, DT)
    q, moving, tension = [], [], []
    for k in range(round(seconds / DT)):
        cmd = base.copy()
        cmd[axis] += amp_a * math.sin(2.0 * math.pi * hz * (k + 0.5) * DT)
        for _ in range(substeps):
            plant.step(cmd, DT / substeps)
            q.append(plant.joint_angle[axis])
            moving.append(plant.joint_velocity[axis] != 0.0)
            tension.append(plant.net_tension()[axis])
    h = len(q) // 2
    return {"sliding_share": float(np.mean(moving[h:])),
            "joint_half_pp_rad": float(np.ptp(q[h:])) / 2.0,
            "tension_half_pp_N": float(np.ptp(tension[h:])) / 2.0}


def dither_sweep(params: PlantParams, statics: NodeStatics, cal: AxisCalibration,
                 nodes: list[int]) -> dict[str, Any]:
    """Part 2, per node's most loaded axis: every frequency and amplitude; the smallest
    amplitude that keeps the joint sliding, its vibration at the node against the
    detection threshold and the tension it takes from the envelope."""
    env = differential_limit(cal)
    out: dict[str, Any] = {}
    for node in nodes:
        g = _levers(statics, node)
        axis = int(g.argmax())
        along = abs(float(statics.normals[node] @ statics.node_jacobian(node)[:, axis]))
        bias = float(g[axis]) * TOUCH_PRESS_N
        rows = []
        for hz in DITHER_HZ:
            for share in DITHER_SHARE:
                amp = share * float(params.current_limit[axis])
                x = dither_run(params, axis, bias, hz, amp)
                node_um = x["joint_half_pp_rad"] * along * 1e6
                rows.append({"hz": hz, "current_A": amp, **x, "node_um": node_um,
                             "detection_um": detection_um(hz),
                             "over_detection": node_um / detection_um(hz),
                             "envelope_left_N": float(env[axis]) - bias
                             - x["tension_half_pp_N"]})
        needed = {}
        for hz in DITHER_HZ:
            ok = [x for x in rows if x["hz"] == hz and x["sliding_share"] >= SLIDING]
            needed[f"{hz:g}"] = min(ok, key=lambda x: x["current_A"]) if ok else None
        out[str(node)] = {"axis": axis, "bias_N": bias, "node_m_per_rad": along,
                          "runs": rows, "needed": needed}
    return out


def run(args: Any) -> dict[str, Any]:
    """Parts 0-2 (part 1 with ``--measure``)."""
    params = load_plant(None, DEMO_SEED)
    cal = to_axis_calibration(read_calibration(shipped_calibration(DEMO_SEED)))
    statics = node_statics(fk.forward(dome_targets()).q)
    breakaway = Plant(params, seed=DEMO_SEED).breakaway_tension()
    fig: dict[str, Any] = {
        "seed": DEMO_SEED, "nodes": args.nodes, "press_N": TOUCH_PRESS_N,
        "envelope_N": differential_limit(cal).tolist(),
        "static": static_bounds(statics, cal, breakaway, args.nodes),
        "dither": dither_sweep(params, statics, cal, args.nodes)}
    if args.measure:
        jobs = min(args.jobs, len(args.nodes))
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
            got = list(pool.map(_measure_job, [DEMO_SEED] * len(args.nodes), args.nodes))
        fig["measured"] = {str(x["node"]): x for x in got}
    return fig


def _rows(fig: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    rows = []
    for node, s in fig["static"].items():
        rows.append((f"node {node}: axis {s['axis']}",
                     f"{s['tension_per_N']:.2f} N/N, breakaway {s['breakaway_N']:.2f} N: hides "
                     f"{s['hidden_N']:.3f} N ({100 * s['hidden_over_press']:.0f} % of "
                     f"{fig['press_N']:g} N; fit rms {s['hidden_fit_rms_N']:.3f} N); capacity "
                     f"{s['capacity_N']:.2f} N, sliding {s['capacity_sliding_N']:.2f} N, 10 N "
                     f"{s['capacity_10N_slack_N']:.2f} N; renders >= "
                     f"{s['stiffness_min_N_per_m']:.0f} N/m (approach "
                     f"{s['approach_force_N']:.2f} N)", "hidden < 0.08 N (20 %)", ""))
        m = (fig.get("measured") or {}).get(node)
        if m:
            rows.append(("  measured (truth - estimate)",
                         f"hidden {m['hidden_measured_N']:.3f} N (max "
                         f"{m['hidden_measured_max_N']:.3f}), press error mean "
                         f"{m['press_error_mean_N']:+.3f} N at {m['peak_N']:.2f} N peak", "", ""))
        d = fig["dither"][node]
        for hz, x in d["needed"].items():
            text = ("no amplitude up to 0.9 of the current limit slides it" if x is None else
                    f"{x['current_A']:.2f} A: tension +-{x['tension_half_pp_N']:.2f} N, node "
                    f"{x['node_um']:.1f} um ({x['over_detection']:.0f}x the "
                    f"{x['detection_um']:.2f} um threshold), envelope left "
                    f"{x['envelope_left_N']:.2f} N")
            rows.append((f"  dither {hz} Hz", text, "below detection", ""))
    return rows


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--nodes", nargs="+", default=["all"], help="free nodes 1..8, or all")
    p.add_argument("--measure", action="store_true",
                   help="part 1: measure the hidden press in the emulator (a minute of CPU "
                        "per node)")
    p.add_argument("--jobs", type=count(1), default=os.cpu_count() or 1,
                   help="--measure: nodes at once, each in its own process")
    args = p.parse_args()
    try:
        args.nodes = free_nodes(args.nodes)
    except ValueError as exc:
        p.error(f"--nodes: {exc}")
    t0 = time.perf_counter()
    fig = run(args)
    fig["wall_s"] = time.perf_counter() - t0
    emit("compliance bounds", fig, _rows(fig), as_json=args.json)


if __name__ == "__main__":
    main()
