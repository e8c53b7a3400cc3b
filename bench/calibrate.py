"""Calibration bench: ``fo calibrate all --yes`` through the wire against the emulator's truth.

Per seed: the real command (``tools.cli.main``), by default **in real time over a
pty** to a separate ``fo emulate --serial --seed S`` process (timerfd clock, 1 kHz
SYNC; ``--realtime`` runs both under SCHED_FIFO where granted), or with
``--lockstep`` on ``emu://?seed=S`` (simulated time). Axis 4 has its magnet gone
and axis 13's motor is stuck from t = 0 (``--faults``). The written calibration
file is compared with ``hil_mock.truth.truth_json`` of the same plant
(``tests/calibration/_truth.errors``): zero error (counts, wrapped), direction
right, backlash and Coulomb (mean of +/-) relative errors, per axis and the worst;
the faulty axes must be flagged with the right error (MagnetMissing, NoMotion) and
every other axis pass; module time of the whole run (target <= 60 s for 24 axes,
axes of different boards driven at once: ``--parallel``, default 6).

    python bench/calibrate.py [--json] [--seeds 5 6 7] [--axes 0 5 13] [--parallel N]
                              [--lockstep] [--realtime [--rt-priority N]] [--slcan] [--per-axis]

``--slcan``: classic CAN at 1 Mbit/s (its 333 Hz SYNC, the classic feedback layout),
behind ``fo emulate --slcan``'s SLCAN adapter on a pty (``--lockstep``:
``emu://?link=classic``); the module's SYNC rate is the link's own, read by the tool.

Real-time figures depend on the machine's load (printed with them). `fo calibrate`
runs in its own process, as a technician runs it; the truth comes from hil_mock.
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import contextlib
import json
import math
import os
import subprocess
import tempfile
import time
from typing import Any
from urllib.parse import quote

from bench._report import emit, parser, verdict
from fo_firmware_host.calibration.file import read_calibration
from fo_firmware_host.emulated import emulator_process
from fo_firmware_host.emulated import truth_errors as errors
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json

ROOT = Path(__file__).resolve().parent.parent

FAULTS = {4: ("magnet_loss", "MagnetMissing"), 13: ("stuck", "NoMotion")}
TARGETS = {"zero_counts": 1.0, "backlash_rel": 0.15, "coulomb_rel": 0.20, "module_time_s": 60.0}


def run_seed(seed: int, axes: list[int], parallel: int, *, lockstep: bool,
             realtime: bool, plant: str | None = None, slcan: bool = False,
             rt_priority: int | None = None) -> dict[str, Any]:
    """One ``fo calibrate all`` run and its errors against truth (``slcan``: classic CAN,
    behind ``fo emulate --slcan`` in real time, ``emu://?link=classic`` in lockstep)."""
    faults = ",".join(f"{kind}={a}@0" for a, (kind, _) in FAULTS.items() if a in axes)
    priority = ["--rt-priority", str(rt_priority)] if realtime and rt_priority else []
    with contextlib.ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
        if lockstep:
            url = f"emu://?seed={seed}" + ("&link=classic" if slcan else "") + (
                f"&faults={faults}" if faults else "") + (
                f"&plant={quote(plant)}" if plant else "")
        else:
            url = stack.enter_context(emulator_process(
                seed, faults or None, plant=plant, realtime=realtime,
                link="slcan" if slcan else "serial", extra=priority))
        out = Path(tmp) / "cal.json"
        argv = ["calibrate", "all", "--yes", "--quiet", "--json", "--link", url, "-o", str(out),
                "--axes", ",".join(map(str, axes)), "--parallel", str(parallel)]
        argv += ["--realtime", *priority] if realtime else []
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "tools.cli", *argv], cwd=ROOT,
                              capture_output=True, text=True, timeout=1800, check=False)
        wall = time.perf_counter() - t0
        rc = proc.returncode
        if rc not in (0, 1):
            # the run ended with an error (a latched fault, a lost link): its line is the figure
            return {"seed": seed, "error": (proc.stderr.strip().splitlines() or ["?"])[-1],
                    "wall_s": wall}
        report = json.loads(proc.stdout.strip().splitlines()[-1])
        cal = read_calibration(out)
    truth = truth_json(load_plant(plant, seed, cal.axes.__len__()))["axes"]
    rows: dict[int, dict[str, float]] = {}
    failed: dict[int, str] = {}
    for v in report["axes"]:
        a = v["axis"]
        if not v["passed"]:
            failed[a] = f"{v['error']}: {v['reason']}"
            continue
        e = cal.axes[a]
        rows[a] = errors(truth[a], e.zero_offset_counts, e.direction, e.backlash_rad,
                         0.5 * (e.coulomb_pos_n + e.coulomb_neg_n))
    flagged = all(a in failed and failed[a].startswith(kind)
                  for a, (_, kind) in FAULTS.items() if a in axes)
    healthy = [a for a in axes if a not in FAULTS]
    worst = {k: max((abs(r[k]) for r in rows.values()), default=math.nan)
             for k in ("zero_counts", "backlash_rel", "coulomb_rel")}
    return {
        "seed": seed,
        "module_time_s": report["module_time_s"],
        "wall_s": wall,
        "step_time_s": report["step_time_s"],
        "axes": len(axes),
        "zero_err_max_counts": worst["zero_counts"],
        "direction_right": sum(int(r["direction_ok"]) for r in rows.values()),
        "direction_of": len(rows),
        "backlash_err_max_pct": 100 * worst["backlash_rel"],
        "coulomb_err_max_pct": 100 * worst["coulomb_rel"],
        "backlash_misses": {a: round(100 * r["backlash_rel"], 1) for a, r in rows.items()
                            if abs(r["backlash_rel"]) > TARGETS["backlash_rel"]},
        "healthy_failed": {a: failed[a] for a in healthy if a in failed},
        "faulty_flagged": flagged,
        "per_axis": {a: {k: round(v, 4) for k, v in r.items()} for a, r in rows.items()},
    }


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[5, 6, 7])
    p.add_argument("--axes", type=int, nargs="+", default=list(range(24)), metavar="A",
                   help="axes to calibrate (default all 24)")
    p.add_argument("--parallel", type=int, default=6, help="axes driven at once (default 6)")
    p.add_argument("--lockstep", action="store_true", help="emu:// on simulated time")
    p.add_argument("--realtime", action="store_true",
                   help="host and emulator under SCHED_FIFO (where granted)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="their SCHED_FIFO priority (default fo's own)")
    p.add_argument("--slcan", action="store_true",
                   help="classic CAN: behind fo emulate --slcan (lockstep: emu://?link=classic)")
    p.add_argument("--per-axis", action="store_true", help="a row per axis in the table")
    p.add_argument("--seed", type=int, help="one seed (instead of --seeds)")
    p.add_argument("--plant", metavar="FILE", help="plant file (TOML) for the emulator")
    args = p.parse_args(argv)
    load_before = os.getloadavg()
    chosen = [args.seed] if args.seed is not None else args.seeds
    seeds = [run_seed(s, args.axes, args.parallel, lockstep=args.lockstep,
                      realtime=args.realtime, plant=args.plant, slcan=args.slcan,
                      rt_priority=args.rt_priority) for s in chosen]
    rows: list[tuple[str, str, str, str]] = []
    ok_all = True
    for s in seeds:
        n = s["seed"]
        if "error" in s:
            ok_all = False
            rows.append((f"seed {n} run", s["error"], "no error", verdict(False)))
            continue
        checks = [
            (f"seed {n} zero error max", f"{s['zero_err_max_counts']:.2f} counts", "<= 1",
             s["zero_err_max_counts"] <= TARGETS["zero_counts"]),
            (f"seed {n} direction right (calibrated axes)",
             f"{s['direction_right']}/{s['direction_of']}", "all",
             s["direction_right"] == s["direction_of"]),
            (f"seed {n} backlash error max", f"{s['backlash_err_max_pct']:.1f} %"
             + (f" (misses {s['backlash_misses']})" if s["backlash_misses"] else ""), "<= 15 %",
             s["backlash_err_max_pct"] <= 100 * TARGETS["backlash_rel"]),
            (f"seed {n} Coulomb error max", f"{s['coulomb_err_max_pct']:.1f} %", "<= 20 %",
             s["coulomb_err_max_pct"] <= 100 * TARGETS["coulomb_rel"]),
            (f"seed {n} faulty axes flagged (4 magnet, 13 stuck)",
             "yes" if s["faulty_flagged"] else "NO", "named error", s["faulty_flagged"]),
            (f"seed {n} healthy axes failed", str(s["healthy_failed"] or "none"), "none",
             not s["healthy_failed"]),
            (f"seed {n} module time ({s['axes']} axes, --parallel {args.parallel})",
             f"{s['module_time_s']:.1f} s (wall {s['wall_s']:.0f} s)", "<= 60 s",
             s["module_time_s"] <= TARGETS["module_time_s"]),
        ]
        for name, value, target, ok in checks:
            ok_all &= bool(ok)
            rows.append((name, value, target, verdict(bool(ok))))
        if args.per_axis:
            for a, r in sorted(s["per_axis"].items()):
                rows.append((f"seed {n} axis {a:2d}",
                             f"zero {r['zero_counts']:+.2f} counts, direction "
                             f"{'ok' if r['direction_ok'] else 'WRONG'}, backlash "
                             f"{100 * r['backlash_rel']:+.1f} %, Coulomb "
                             f"{100 * r['coulomb_rel']:+.1f} %", "", ""))
    link = "classic CAN" if args.slcan else "serial"
    mode = f"lockstep (emu://, {link}, simulated time)" if args.lockstep else \
        ("real time over slcan (classic CAN 1 Mbit/s) to fo emulate --slcan" if args.slcan
         else "real time over a pty to fo emulate") + (" (SCHED_FIFO)" if args.realtime else "")
    figures = {"mode": mode, "parallel": args.parallel, "seeds": seeds, "targets": TARGETS,
               "load_avg_1min_before": load_before[0], "load_avg_1min_after": os.getloadavg()[0],
               "all_met": ok_all}
    emit(f"fo calibrate all vs hil_mock truth ({mode}; load {load_before[0]:.1f})", figures,
         rows, as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
