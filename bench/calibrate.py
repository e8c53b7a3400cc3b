"""Calibration bench: ``fo calibrate all --yes`` through the wire against the emulator's truth.

Per seed: the real command (``tools.cli.main``) on ``emu://?seed=S`` in lockstep
(framing, session, board firmware, watchdog), axis 4 with its magnet gone and
axis 13's motor stuck from t = 0 (``faults=``); then the written calibration
file compared with ``hil_mock.truth.truth_json`` of the same plant, with the
colleague's comparison (``tests/calibration/_truth.errors``): zero error
(counts, wrapped), direction right, backlash and Coulomb (mean of +/-) relative
errors; the faulty axes must be flagged with the right error (MagnetMissing,
NoMotion) and every other axis pass; module time of the whole run (target
< 180 s for 24 axes). Printed per seed; ``--json`` one object.

    python bench/calibrate.py [--json] [--seeds 5 6 7] [--axes 0-23] [--parallel N]

Wall time: ~1 ms per SYNC here, so ~1.5-3 min per seed for 24 axes. This bench may
import hil_mock and tests; fo_firmware_host never does.
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import contextlib
import io
import json
import math
import tempfile
import time
from typing import Any
from urllib.parse import quote

from bench._report import emit, parser, verdict
from fo_firmware_host.calibration.file import read_calibration
from hil_mock.plant_params import load_plant
from hil_mock.truth import truth_json
from tests.calibration._truth import errors
from tools.calibrate import parse_axes
from tools.cli import main as fo_main

FAULTS = {4: ("magnet_loss", "MagnetMissing"), 13: ("stuck", "NoMotion")}
TARGETS = {"zero_counts": 1.0, "backlash_rel": 0.15, "coulomb_rel": 0.20, "module_time_s": 180.0}


def run_seed(seed: int, axes: list[int], parallel: int, plant: str | None = None
             ) -> dict[str, Any]:
    """One ``fo calibrate all`` run and its errors against truth."""
    faults = ",".join(f"{kind}={a}@0" for a, (kind, _) in FAULTS.items() if a in axes)
    url = f"emu://?seed={seed}" + (f"&faults={faults}" if faults else "") + (
        f"&plant={quote(plant)}" if plant else "")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cal.json"
        argv = ["calibrate", "all", "--yes", "--quiet", "--json", "--link", url, "-o", str(out),
                "--axes", ",".join(map(str, axes)), "--parallel", str(parallel)]
        buf = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(buf):
            rc = fo_main(argv)
        wall = time.perf_counter() - t0
        if rc not in (0, 1):
            raise SystemExit(f"seed {seed}: fo calibrate exited {rc}")
        report = json.loads(buf.getvalue().strip().splitlines()[-1])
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
    p.add_argument("--axes", type=parse_axes, default=list(range(24)))
    p.add_argument("--parallel", type=int, default=1)
    p.add_argument("--seed", type=int, help="one seed (instead of --seeds)")
    p.add_argument("--plant", metavar="FILE", help="plant file (TOML) for the emulator")
    args = p.parse_args(argv)
    chosen = [args.seed] if args.seed is not None else args.seeds
    seeds = [run_seed(s, args.axes, args.parallel, args.plant) for s in chosen]
    rows: list[tuple[str, str, str, str]] = []
    ok_all = True
    for s in seeds:
        n = s["seed"]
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
            (f"seed {n} module time ({s['axes']} axes)",
             f"{s['module_time_s']:.1f} s (wall {s['wall_s']:.0f} s)", "< 180 s",
             s["module_time_s"] < TARGETS["module_time_s"]),
        ]
        for name, value, target, ok in checks:
            ok_all &= bool(ok)
            rows.append((name, value, target, verdict(bool(ok))))
    figures = {"seeds": seeds, "targets": TARGETS, "all_met": ok_all}
    emit("fo calibrate all vs hil_mock truth (through the wire, lockstep)", figures, rows,
         as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
