"""Rendered accuracy after calibration, and goto -> settled time, for every shape of the table.

The daemon (in this process) drives the emulated module (``emu://?seed=S``,
lockstep: the real framing, session, firmware and plant at 1 kHz in simulated
time, so the figures do not depend on this machine's load) with the shipped
calibration of that seed and the shipped table ``demo_shapes.fot`` (the paper's
named shapes, two Table 3 paraboloids, a sphere grid). Per shape:

- ``goto-shape`` from the previous shape (limits 2 rad/s, 20 rad/s^2);
- every 5 ms of module time, the **true** joint angles (hil_mock's ground
  truth, not the encoders) -> the closed pose nearest to them, found from the
  solver's pose (``daemon.live.measure``: minimum-norm loop closure; the
  plant's 24 joints are independent axes and do not close the loops exactly
  by themselves) -> node positions and normals, compared with the
  solver's predicted pose of the table entry;
- settle time: goto request -> the first sample of a run of 20 ms inside
  1 mm / 1 deg that lasts to the end of the hold;
- after the hold (``--hold`` s), the worst node position and normal error over
  the last 100 ms, and the same from the encoder angles (what the daemon's live
  shape reports), and the paper's dm/am against the wanted surface.

Target: every node within 1 mm and every normal within 1 deg of the
predicted pose, for every shape. Baseline in the same run: the same figures
with the nominal (uncalibrated) parameters, on a module whose encoders happen to
read close to nominal (``--baseline``), to show what calibration buys.

``--degraded``: the same shapes three times with ``degraded = "allow"``: all axes
healthy (the in-run baseline), one joint encoder lost (axis 5's magnet, 0.5 s of
module time, after enable) and two (axes 5 and 14): the shape error of a module
running one and two axes on their motor encoders (docs/technician.md).

    python bench/render.py [--json] [--seed 1] [--hold 1.0] [--shapes a,b] [--degraded]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import asyncio
import tempfile
import time
from typing import Any

import numpy as np

from bench._report import emit, parser, verdict
from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.live import measure
from fo_firmware_host.daemon.server import ClientInfo
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.daemon.state import State
from fo_firmware_host.emulated import daemon_config, shipped_calibration

NODE_TOL_MM = 1.0
NORMAL_TOL_DEG = 1.0
SAMPLE_S = 0.005
CLIENT = ClientInfo(1, "bench", "bench")
WAIT_S = 20.0


async def _sim_sleep(daemon: Daemon, seconds: float) -> None:
    """Wait ``seconds`` of the daemon's (simulated) clock, at most WAIT_S of wall time."""
    t0, deadline = daemon.now, time.monotonic() + WAIT_S
    while daemon.now < t0 + seconds:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the loop did not advance {seconds:g} s within {WAIT_S:g} s")
        await asyncio.sleep(0.001)


async def _shape(daemon: Daemon, truth: Any, name: str, hold: float) -> dict[str, Any]:
    reply = await daemon.handle(CLIENT, api.GotoShape(shape=name))
    t0 = daemon.now
    target = daemon.motion.player.motion.target
    assert target is not None and target.solution is not None
    samples: list[tuple[float, float, float, float, float]] = []
    while daemon.now < t0 + reply["duration_s"] + hold:
        t_next = daemon.now + SAMPLE_S
        rep = measure(daemon.now, truth.joint_angles().copy(), target, None)
        tick = daemon.last_tick
        assert tick is not None
        enc = measure(daemon.now, tick.measured_rad.copy(), target, None) \
            if daemon.now > t0 + reply["duration_s"] + hold - 0.1 else None
        samples.append((daemon.now - t0, rep.node_err_mm or np.inf, rep.normal_err_deg or np.inf,
                        enc.node_err_mm if enc and enc.node_err_mm is not None else np.nan,
                        enc.normal_err_deg if enc and enc.normal_err_deg is not None else np.nan))
        if daemon.sm.state is not State.ENABLED:
            raise RuntimeError(f"{name}: daemon left enabled: {daemon.sm.reason}")
        await _sim_sleep(daemon, max(0.0, t_next - daemon.now))
    arr = np.array(samples)
    inside = (arr[:, 1] <= NODE_TOL_MM) & (arr[:, 2] <= NORMAL_TOL_DEG)
    settle = None
    if inside[-1]:
        k = len(inside) - 1
        while k > 0 and inside[k - 1]:
            k -= 1
        if arr[-1, 0] - arr[k, 0] >= 0.02:
            settle = float(arr[k, 0])
    last = arr[arr[:, 0] >= arr[-1, 0] - 0.1]
    final = measure(daemon.now, truth.joint_angles().copy(), target, None)
    return {
        "shape": name, "move_s": reply["duration_s"],
        "node_err_mm": float(np.max(last[:, 1])), "normal_err_deg": float(np.max(last[:, 2])),
        "encoder_node_err_mm": float(np.nanmax(last[:, 3])) if np.isfinite(last[:, 3]).any()
        else None,
        "encoder_normal_err_deg": float(np.nanmax(last[:, 4])) if np.isfinite(last[:, 4]).any()
        else None,
        "settle_s": settle,
        "predicted_dm_mm": target.solution.dm_mm, "predicted_am_deg": target.solution.am_deg,
        "dm_mm": final.dm_mm, "am_deg": final.am_deg,
        "ok": bool(np.max(last[:, 1]) <= NODE_TOL_MM and np.max(last[:, 2]) <= NORMAL_TOL_DEG),
    }


DEGRADED_SCENARIOS = {"healthy": (), "one degraded": (5,), "two degraded": (5, 14)}
DEGRADED_AT_S = 0.5


async def _run(seed: int, hold: float, shapes: list[str] | None, calibrated: bool,
               plant: str | None = None, degraded: tuple[int, ...] | None = None
               ) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    from urllib.parse import quote

    from fo_firmware_host.daemon.config import ControlSettings
    from hil_mock.truth import Truth

    with tempfile.TemporaryDirectory(prefix="fo-render-") as tmp:
        url = f"emu://?seed={seed}" + (f"&plant={quote(plant)}" if plant else "")
        if degraded:
            url += "&faults=" + ",".join(f"magnet_loss={a}@{DEGRADED_AT_S}" for a in degraded)
        control = ControlSettings(degraded="allow" if degraded is not None else "stop")
        cfg = daemon_config(Path(tmp), url, control=control,
                            calibration=shipped_calibration(seed) if calibrated else None)
        daemon = Daemon(cfg, shape_hz=0.0, online_correction=False)
        task = asyncio.create_task(daemon.run())
        try:
            await asyncio.wait_for(daemon.ready.wait(), 30)
            while daemon.sm.state is not State.IDLE:
                if task.done():
                    task.result()
                if daemon.sm.state is State.FAULT:
                    raise RuntimeError(f"the daemon did not start: {daemon.sm.reason}")
                await asyncio.sleep(0.01)
            await daemon.handle(CLIENT, api.Enable())
            assert daemon.session is not None and daemon.motion.index is not None
            truth = Truth(daemon.session.link.module.plant)  # type: ignore[attr-defined]
            names = shapes or daemon.motion.index.table.names()
            out = []
            for name in names:
                try:
                    out.append(await _shape(daemon, truth, name, hold))
                except RuntimeError as exc:
                    out.append({"shape": name, "ok": False, "error": str(exc)})
                    break
            loop = daemon.loop.stats.as_dict() if daemon.loop is not None else {}
            if daemon.loop is not None and daemon.loop.degraded is not None:
                loop["degraded"] = daemon.loop.degraded.as_dict()
        finally:
            daemon.request_stop()
            await asyncio.wait_for(task, 30)
    return out, loop


def _degraded(args: Any, shapes: list[str] | None, rows: list[tuple[str, ...]]
              ) -> dict[str, Any]:
    """Shape error with 0 (in-run baseline), 1 and 2 axes running on their motor encoders."""
    out: dict[str, Any] = {"at_s": DEGRADED_AT_S, "rows": []}
    base = None
    for name, axes in DEGRADED_SCENARIOS.items():
        results, loop = asyncio.run(_run(args.seed, args.hold, shapes, True, args.plant, axes))
        done = [r for r in results if "error" not in r]
        node = max((r["node_err_mm"] for r in done), default=float("inf"))
        normal = max((r["normal_err_deg"] for r in done), default=float("inf"))
        fig = {"axes": list(axes), "degraded_axes": loop.get("degraded", {}).get("axes", []),
               "expected_error_rad": loop.get("degraded", {}).get("expected_error_rad", []),
               "node_err_mm_max": node, "normal_err_deg_max": normal,
               "node_err_mm_mean": float(np.mean([r["node_err_mm"] for r in done]))
               if done else None,
               "shapes_rendered": sum(bool(r.get("ok")) for r in results),
               "shapes": len(results), "errors": [r["error"] for r in results if "error" in r]}
        if base is None:
            base = fig
        fig["node_err_ratio_to_healthy"] = node / base["node_err_mm_max"]
        out[name] = fig
        out["rows"].append((f"{name} (axes {list(axes) or '-'}): worst node / normal err",
                            f"{node:.3f} mm / {normal:.3f} deg "
                            f"(x{fig['node_err_ratio_to_healthy']:.2f} of healthy)",
                            "<= 1 mm / 1 deg", verdict(fig["shapes_rendered"] == len(results))))
    return out


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--plant", metavar="FILE", help="plant file (TOML) for the emulator")
    p.add_argument("--hold", type=float, default=1.0, help="hold after each move, s")
    p.add_argument("--shapes", help="comma-separated table shapes (default: all)")
    p.add_argument("--baseline", action="store_true",
                   help="also run with the nominal parameters (uncalibrated)")
    p.add_argument("--degraded", action="store_true",
                   help="also run with one and two joint encoders lost (degraded = allow)")
    args = p.parse_args()
    shapes = args.shapes.split(",") if args.shapes else None
    t0 = time.monotonic()
    results, loop = asyncio.run(_run(args.seed, args.hold, shapes, True, args.plant))
    figures: dict[str, Any] = {
        "seed": args.seed, "mode": "lockstep emu:// 1 kHz, true joint angles",
        "node_tol_mm": NODE_TOL_MM, "normal_tol_deg": NORMAL_TOL_DEG,
        "shapes": results,
        "node_err_mm_max": max((r.get("node_err_mm", np.inf) for r in results), default=None),
        "normal_err_deg_max": max((r.get("normal_err_deg", np.inf) for r in results),
                                  default=None),
        "settle_s_max": max((r["settle_s"] if r.get("settle_s") is not None else np.inf
                             for r in results), default=None),
        "all_rendered": all(r.get("ok") for r in results),
        "loop": loop,
    }
    if args.baseline:
        base, _ = asyncio.run(_run(args.seed, args.hold, shapes, False, args.plant))
        figures["baseline_uncalibrated"] = base
    rows = []
    if args.degraded:
        figures["degraded"] = _degraded(args, shapes, rows)
    figures["wall_s"] = time.monotonic() - t0
    for r in results:
        if "error" in r:
            rows.append((r["shape"], r["error"], "", "MISSED"))
            continue
        rows.append((f"{r['shape']}: node / normal err (true pose)",
                     f"{r['node_err_mm']:.3f} mm / {r['normal_err_deg']:.3f} deg",
                     "<= 1 mm / 1 deg", verdict(r["ok"])))
        enc = r["encoder_node_err_mm"], r["encoder_normal_err_deg"]
        rows.append((f"{r['shape']}: from the encoders", "-" if enc[0] is None else
                     f"{enc[0]:.3f} mm / {enc[1]:.3f} deg", "-", "-"))
        rows.append((f"{r['shape']}: goto -> settled", "never" if r["settle_s"] is None
                     else f"{r['settle_s']:.3f} s (move {r['move_s']:.3f} s)", "-",
                     verdict(r["settle_s"] is not None)))
        rows.append((f"{r['shape']}: dm / am vs wanted (solver)",
                     f"{r['dm_mm']:.2f} mm / {r['am_deg']:.2f} deg "
                     f"({r['predicted_dm_mm']:.2f} / {r['predicted_am_deg']:.2f})", "-", "-"))
    if args.baseline:
        for r in figures["baseline_uncalibrated"]:
            rows.append((f"baseline nominal cal, {r['shape']}",
                         r.get("error") or f"{r['node_err_mm']:.2f} mm / "
                         f"{r['normal_err_deg']:.2f} deg", "-", "-"))
    if args.degraded:
        rows.extend(figures["degraded"].pop("rows"))
    emit("rendered accuracy after calibration (bench/render.py)", figures, rows,
         as_json=args.json)
    return 0 if figures["all_rendered"] else 1


if __name__ == "__main__":
    sys.exit(main())
