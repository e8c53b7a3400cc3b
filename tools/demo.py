"""`fo demo`: the whole system on the emulated motor module, in real time over a pty.

    fo demo [--seed 1] [--out DIR] [--shapes flat,bowl,...] [--shipped-calibration]
            [--link serial|can] [--lockstep] [--faults SPEC] [--json]
    fo demo --touch [--stiffness 300] [--lockstep] [--out DIR] [--json]   (tools/touch.py)

What it does, step by step (each step prints one line):

1. starts the emulated module in real time on a pseudo-terminal serial link
   (a subprocess: ``fo emulate --serial --json --seed S --truth FILE``); with
   ``--link can`` on classic CAN behind an SLCAN adapter on a pty
   (``fo emulate --slcan``, SYNC at ``protocol.schema.CLASSIC_SYNC_HZ``), which
   the calibration and the daemon open as ``can://slcan/dev/pts/N``;
2. calibrates it: ``fo calibrate all --yes --parallel 4`` over the same link, in real time,
   writing ``DIR/calibration.json`` (``"calibration": "measured"``); with
   ``--shipped-calibration`` the file made from the seed-1 emulator's ground
   truth is used instead (``"shipped"``); the line says how far the file's
   zero offsets are from this run's truth;
3. starts the daemon (a subprocess: ``fo daemon --config DIR/daemon.toml``)
   on that file, with the shipped pre-solved table
   ``fo_firmware_host/data/demo_shapes.fot``;
4. enables it and plays the paper's shapes one by one (``goto-shape``), plus
   one surface between two grid entries (interpolated, then corrected online
   by the solver's warm re-solve), and an e-stop at the end;
5. prints per shape the solver's (wanted) dm and am, the measured ones (the
   live shape: forward kinematics of the encoder angles), the measured pose's
   deviation from the solver's predicted pose, and the settle time;
6. writes ``DIR/demo_shapes.png``, stops the daemon (SIGTERM: exit 0) and the
   emulator.

Nothing is hidden: a fault (at start or during a shape) is never cleared by
the demo; it ends the run, is listed in the summary (``faults``) and makes
the exit code 1. ``--json`` prints one summary object: ``wall_s``,
``calibration``, ``faults``, ``late_fraction`` (late + skipped cycles over
the cycles expected) and ``shapes`` (each ``name``, ``node_err_mm``,
``normal_err_deg``, ``settle_s``). ``--lockstep`` runs the module inside the
daemon (and the calibration) in simulated time (``emu://``), for an
overloaded machine; the output says so.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from fo_firmware_host import strict_json
from fo_firmware_host.emulated import (
    DEMO_SEED,
    calibration_from_truth,
    data_dir,
    fo_command,
    read_truth,
    shipped_calibration,
    start_emulator,
    stop_process,
)
from fo_firmware_host.realtime import Placement, placement
from protocol.errors import FOError
from protocol.link_url import MAX_SYNC_HZ
from protocol.schema import CLASSIC_SYNC_HZ
from tools._args import count, finite, output_dir, output_file

DEMO_SHAPES = ("flat", "bowl", "dome", "trough", "ridge", "saddle",
               "paraboloid_A4_B2_ko0.1_kp1")
DEMO_SURFACE = {"kind": "sphere", "rho": 2.25}
"""A sphere between the table's grid entries rho = 1.5 and 3 (interpolated, corrected online)."""
SETTLE_TIMEOUT_S = 5.0
HOLD_SAMPLES_S = 0.6
CALIBRATE_TIMEOUT_S = 600.0
NODE_TOL_MM = 1.0
NORMAL_TOL_DEG = 1.0


class DemoError(FOError):
    """The demo could not run (a process did not start or answer)."""


class _Faulted(DemoError):
    """The daemon left enabled during a shape (its reason is the message)."""


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.json:
        print(text, flush=True)


def _zero_difference(cal_path: Path, truth: dict[str, Any]) -> float:
    """Largest zero-offset difference (counts) between a calibration file and the truth."""
    from fo_firmware_host.calibration.file import read_calibration

    cal = read_calibration(cal_path)
    return max(abs(((e.zero_offset_counts - a["zero_offset_counts"]) + 512) % 1024 - 512)
               for e, a in zip(cal.axes, truth["axes"], strict=True))


def _calibrate(args: argparse.Namespace, out: Path, link: str) -> Path:
    """``fo calibrate all --yes`` on ``link``, or the shipped file; the file's path."""
    if args.shipped_calibration:
        path = shipped_calibration(args.seed)
        if not path.exists():
            raise DemoError(f"no shipped calibration for seed {args.seed} ({path.name}); use "
                            f"--seed {DEMO_SEED} or calibrate (drop --shipped-calibration)")
        return path
    target, log = out / "calibration.json", out / "calibrate.log"
    cmd = fo_command("calibrate", "all", "--yes", "--parallel", "4", "--link", link, "-o",
                     str(target), *_loop_flags(args))
    _say(args, "calibration: `fo " + " ".join(cmd[3:]) + "`")
    with log.open("w") as fh:
        try:
            rc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False,
                                timeout=CALIBRATE_TIMEOUT_S).returncode
        except subprocess.TimeoutExpired:
            raise DemoError(f"fo calibrate did not finish within {CALIBRATE_TIMEOUT_S:g} s "
                            f"(see {log})") from None
    if rc != 0 or not target.exists():
        last = log.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise DemoError(f"fo calibrate all failed (exit {rc}): {last[0]} (see {log}); "
                        "--shipped-calibration runs on the shipped file instead")
    return target


def _placement(args: argparse.Namespace) -> Placement | None:
    """Where the real-time processes run (emulator and loop on CPUs of their own, the
    emulator one priority above), None when the demo runs without real time."""
    return None if args.no_realtime or args.lockstep else placement(pin=args.pin)


def _loop_flags(args: argparse.Namespace) -> list[str]:
    """The real-time options of the loop's processes (``fo calibrate``)."""
    place = _placement(args)
    return place.loop_args() if place is not None else []


def _realtime_section(place: Placement | None) -> str:
    """The daemon config's ``[realtime]`` for ``place`` ('' without real time)."""
    if place is None:
        return ""
    cpus = list(place.loop_cpus) if place.loop_cpus is not None else []
    return (f'\n[realtime]\npolicy = "fifo"\npriority = {place.loop_priority}\n'
            f"cpus = {cpus}\nlock_memory = true\ngc = true\nkernel_workers = true\n"
            "threads = true\n")


def _write_config(out: Path, link: str, cal: Path, sync_hz: float, place: Placement | None,
                  degraded: str = "stop") -> Path:
    cfg = out / "daemon.toml"
    silent = max(1, min(20, int(0.045 * sync_hz)))  # below the boards' 50 ms watchdog
    cfg.write_text(
        "version = 1\n"
        f"link = {json.dumps(link)}\n"
        f"calibration = {json.dumps(str(cal))}\n"
        f"tables = {json.dumps(str(data_dir()))}\n"
        'table = "demo_shapes.fot"\n\n'
        f"[control]\nrate_hz = {sync_hz:g}\nsilent_board_cycles = {silent}\n"
        f"degraded = {json.dumps(degraded)}\n\n"
        "[api]\n"
        f"socket = {json.dumps(str(out / 'daemon.sock'))}\n\n"
        "[telemetry]\n"
        f"directory = {json.dumps(str(out / 'telemetry'))}\n"
        + _realtime_section(place))
    return cfg


def _wait_checked(proc: subprocess.Popen[bytes], sock: Path, log: Path) -> tuple[Any, str]:
    """A client once the daemon is past its checks: (client, state idle / fault / estop)."""
    from fo_firmware_host.daemon.client import ApiClient

    deadline = time.monotonic() + 60.0
    last = ""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DemoError(f"fo daemon exited with {proc.returncode}; its log: {log}")
        if sock.exists():
            try:
                client = ApiClient(sock, timeout=10.0).connect()
                status = client.request("status")
            except (OSError, FOError) as exc:
                last = str(exc)
            else:
                if status["state"] in ("idle", "fault", "estop"):
                    return client, status["state"]
                last = f"{status['state']}: {status['reason']}"
                client.close()
        time.sleep(0.2)
    raise DemoError(f"the daemon did not reach idle within 60 s ({last}); its log: {log}")


def _late_fraction(loop: dict[str, Any]) -> float | None:
    expected = int(loop.get("cycles", 0)) + int(loop.get("skipped_syncs", 0))
    if not expected:
        return None
    return (int(loop.get("late", 0)) + int(loop.get("skipped_syncs", 0))) / expected


def _play_once(client: Any, label: str, request: dict[str, Any]) -> dict[str, Any]:
    t0 = time.monotonic()
    reply = client.request("goto-shape", **request)
    motion = reply["motion"]
    settle = None
    status: dict[str, Any] = {}
    while time.monotonic() - t0 < SETTLE_TIMEOUT_S:
        time.sleep(0.1)
        status = client.request("status")
        if status["state"] != "enabled":
            raise _Faulted(status["reason"])
        s = status["settle"]
        if s["settled"] and status["motion"]["kind"] == "hold":
            settle = s["settle_s"]
            break
        if "surface" in request and not status["motion"]["moving"] and \
                time.monotonic() - t0 > 2.0:
            break  # an interpolated target has no predicted pose to settle to
    # average the live shape over a short hold
    samples: list[dict[str, Any]] = []
    seen: set[float] = set()
    t1 = time.monotonic()
    while time.monotonic() - t1 < HOLD_SAMPLES_S:
        status = client.request("status")
        if status["state"] != "enabled":
            raise _Faulted(status["reason"])
        shape = status.get("shape")
        if shape and shape.get("ok") and shape["t"] not in seen and \
                shape.get("target") == status["motion"].get("target"):
            seen.add(shape["t"])
            samples.append(shape)
        time.sleep(0.08)
    if not samples:
        raise DemoError(f"{label}: no live-shape sample")

    def worst(key: str) -> float | None:
        vals = [s[key] for s in samples if s.get(key) is not None]
        return max(vals) if vals else None

    return {"shape": label, "motion": motion, "target": status["motion"],
            "predicted_dm_mm": reply.get("predicted_dm_mm"),
            "predicted_am_deg": reply.get("predicted_am_deg"),
            "dm_mm": worst("dm_mm"), "am_deg": worst("am_deg"),
            "node_err_mm": worst("node_err_mm"), "normal_err_deg": worst("normal_err_deg"),
            "settle_s": settle, "samples": len(samples), "last": samples[-1],
            "note": status["motion"].get("note", ""),
            "degraded_axes": status.get("degraded", {}).get("axes", [])}


def _plot(results: list[dict[str, Any]], path: Path) -> Path:
    from fo_firmware_host.extras import requires_extra

    with requires_extra("plot"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
    import numpy as np

    from fo_firmware_host.table_spec import ShapeSpec
    from fo_firmware_host.tables import read_table

    table = read_table(data_dir() / "demo_shapes.fot")
    n = len(results)
    cols = min(4, n)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(4.2 * cols, 4.0 * rows))
    for k, r in enumerate(results):
        ax = fig.add_subplot(rows, cols, k + 1, projection="3d")
        entry = table.get(r["shape"])
        if entry is not None:
            spec, yaw, predicted = entry.shape, entry.solution.yaw, entry.solution.nodes
        else:
            surf = r["target"].get("surface", {})
            spec = ShapeSpec.make(surf.get("kind", "sphere"), 0.05, 1.0, "",
                                  **{k2: v for k2, v in surf.items() if k2 != "kind"})
            yaw, predicted = 0.0, None
        surface = spec.surface()
        xs, ys = np.meshgrid(np.linspace(-0.05, 0.05, 25), np.linspace(-0.05, 0.05, 25))
        c, s = math.cos(yaw), math.sin(yaw)
        # the surface in the base frame: evaluate at Rz(yaw) p
        zs = np.asarray(surface.height(c * xs - s * ys, s * xs + c * ys), dtype=float)
        ax.plot_surface(xs * 1e3, ys * 1e3, zs * 1e3, color="tab:blue", alpha=0.15,
                        linewidth=0.2, edgecolor="tab:blue", rstride=2, cstride=2, shade=False)
        measured = np.array(r["last"]["nodes_mm"])
        if predicted is not None:
            p = np.asarray(predicted) * 1e3
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], color="k", marker="o", s=30,
                       facecolors="none", label="solver (predicted)")
        ax.scatter(measured[:, 0], measured[:, 1], measured[:, 2], color="crimson", marker="x",
                   s=30, label="measured")
        ax.set_zlim(-10, 40)
        settle = f"{r['settle_s']:.2f} s" if r["settle_s"] is not None else "-"
        ax.set_title(f"{r['shape']}\nwanted dm {_fmt(r['predicted_dm_mm'])} mm, am "
                     f"{_fmt(r['predicted_am_deg'])} deg\nmeasured dm {_fmt(r['dm_mm'])} mm, am "
                     f"{_fmt(r['am_deg'])} deg, settle {settle}", fontsize=8)
        ax.tick_params(labelsize=6)
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("fo demo: wanted surface (blue), solver's pose (o) and measured pose (x), mm",
                 fontsize=11)
    fig.savefig(path, dpi=90)
    return path


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"



def _make_calibration(args: argparse.Namespace) -> int:
    """Write the shipped calibration for ``--seed`` from a `fo emulate --truth` run."""
    from fo_firmware_host.calibration.file import write_calibration

    with tempfile.TemporaryDirectory(prefix="fo-demo-cal-") as tmp:
        truth = Path(tmp) / "truth.json"
        emu, info = start_emulator(args.seed, truth, Path(tmp) / "emulate.log")
        try:
            cal = calibration_from_truth(read_truth(truth), info["serials"])
        finally:
            stop_process(emu)
    path = Path(args.make_calibration)
    write_calibration(path, cal)
    print(f"wrote {path} (seed {args.seed}, boards {info['serials']})")
    return 0


def _module(args: argparse.Namespace, out: Path) -> tuple[subprocess.Popen[str] | None, str]:
    """The emulated module: (its process or None in lockstep, its link URL)."""
    truth = out / "truth.json"
    if args.lockstep:  # the emulated module inside each process, simulated time
        from hil_mock.plant_params import load_plant
        from hil_mock.truth import write_truth_json

        write_truth_json(truth, load_plant(seed=args.seed))
        _say(args, f"emulator: seed {args.seed}, inside each process, LOCKSTEP (simulated "
                   f"time, not real time), SYNC {args.sync_hz:g} Hz")
        faults = f"&faults={args.faults}" if args.faults else ""
        kind = "&link=classic" if args.link == "can" else ""
        return None, f"emu://?seed={args.seed}&sync_hz={args.sync_hz:g}{kind}{faults}"
    place = _placement(args)
    emu, info = start_emulator(args.seed, truth, out / "emulate.log", sync_hz=args.sync_hz,
                               extra=(["--faults", args.faults] if args.faults else [])
                               + (place.emulator_args() if place is not None else []),
                               link="slcan" if args.link == "can" else "serial")
    _say(args, f"emulator: seed {args.seed}, {info['boards']} boards x {info['axes']} axes, "
               f"real time, SYNC {info.get('sync_hz', 1000):g} Hz, on {info['link']}")
    return emu, str(info["link"])


def _shapes(args: argparse.Namespace, client: Any, faults: list[str]) -> list[dict[str, Any]]:
    """Play every shape until the first fault (which ends the run)."""
    names = [s for s in args.shapes.split(",") if s] if args.shapes else list(DEMO_SHAPES)
    plays = [(name, {"shape": name}) for name in names]
    plays.append((f"sphere rho={DEMO_SURFACE['rho']:g} (interpolated)",
                  {"surface": DEMO_SURFACE}))
    results = []
    for label, request in plays:
        try:
            r = _play_once(client, label, request)
        except _Faulted as exc:
            faults.append(f"{label}: {exc}")
            _say(args, f"  {label:<28} FAULT: {exc} (not cleared; the demo stops)")
            break
        results.append(r)
        _say(args, f"  {label:<28} measured dm {_fmt(r['dm_mm'])} mm, am {_fmt(r['am_deg'])} "
                   f"deg; node err {_fmt(r['node_err_mm'])} mm, normal err "
                   f"{_fmt(r['normal_err_deg'])} deg; settle {_fmt(r['settle_s'])} s")
    return results


def _drive(args: argparse.Namespace, out: Path, link: str, cal: Path,
           summary: dict[str, Any]) -> list[dict[str, Any]]:
    """The daemon on ``cal``: enable, the shapes, e-stop; its figures into ``summary``."""
    cfg = _write_config(out, link, cal, args.sync_hz, _placement(args), args.degraded)
    log = out / "daemon.log"
    faults: list[str] = summary["faults"]
    results: list[dict[str, Any]] = []
    with log.open("w") as fh:
        daemon = subprocess.Popen(fo_command("daemon", "--config", str(cfg)), stdout=fh,
                                  stderr=subprocess.STDOUT)
    client = None
    try:
        client, state = _wait_checked(daemon, out / "daemon.sock", log)
        status = client.request("status")
        table = status["table"]
        _say(args, f"daemon: {status['state']} ({status['reason']}); table {table['table']}: "
                   f"{table['playable']} of {table['entries']} entries playable; "
                   f"telemetry in {out / 'telemetry'}")
        if state != "idle":
            faults.append(f"at start: {status['reason']}")
        else:
            try:
                client.request("enable")
            except FOError as exc:
                faults.append(f"enable: {exc}")
        if not faults:
            _say(args, "daemon: enabled (holding the measured pose)")
            results = _shapes(args, client, faults)
        st = client.request("status")
        loop = st.get("loop") or {}
        summary["late_fraction"] = _late_fraction(loop)
        summary["loop"] = {k: loop.get(k) for k in ("cycles", "late", "skipped_syncs", "stale",
                                                    "latency", "compute", "loop_hz")}
        summary["degraded"] = st.get("degraded")
        client.request("estop")
        st = client.request("status")
        deadline = time.monotonic() + 1.0  # the OFF commands go out with the next cycle
        while not st["estop_latency_cycles"] and time.monotonic() < deadline:
            time.sleep(0.01)
            st = client.request("status")
        summary["estop"] = {"state": st["state"], "latency_cycles": st["estop_latency_cycles"]}
        _say(args, f"e-stop: {st['state']}; OFF commands sent {st['estop_latency_cycles']} "
                   "cycle(s) after the request")
    finally:
        if client is not None:
            client.close()
        summary["daemon_exit"] = stop_process(daemon)
    return results


def _run(args: argparse.Namespace) -> int:
    if args.touch:
        from tools.touch import run_touch

        return run_touch(args)
    if args.make_calibration:
        return _make_calibration(args)
    if args.sync_hz is None:  # classic CAN cannot carry 1 kHz (docs/link.md, "Bus budget")
        args.sync_hz = CLASSIC_SYNC_HZ if args.link == "can" else 1000.0
    t_start = time.monotonic()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fo-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {
        "out": str(out), "seed": args.seed, "real_time": not args.lockstep,
        "calibration": "shipped" if args.shipped_calibration else "measured",
        "faults": [], "late_fraction": None, "shapes": []}
    emu = None
    results: list[dict[str, Any]] = []
    try:
        emu, link = _module(args, out)
        cal = _calibrate(args, out, link)
        dz = _zero_difference(cal, read_truth(out / "truth.json"))
        summary["calibration_file"] = str(cal)
        summary["zero_offset_error_counts"] = dz
        _say(args, f"calibration: {summary['calibration']}, {cal} (zero offsets within "
                   f"{dz:.3g} counts of this module's truth)")
        results = _drive(args, out, link, cal, summary)
    finally:
        stop_process(emu)
    if results:
        try:
            summary["png"] = str(_plot(results, out / "demo_shapes.png"))
        except ImportError as exc:
            _say(args, f"no picture: {exc} (pip install the [plot] extra)")
    summary["shapes"] = [_shape_summary(r) for r in results]
    summary["wall_s"] = time.monotonic() - t_start
    failed = bool(summary["faults"]) or summary.get("daemon_exit") != 0
    summary["ok"] = not failed
    if args.json:
        print(strict_json.dumps(summary))
    else:
        _print_table(args, summary, results)
    return 1 if failed else 0


def _shape_summary(r: dict[str, Any]) -> dict[str, Any]:
    within = (r["node_err_mm"] is not None and r["normal_err_deg"] is not None
              and r["node_err_mm"] <= NODE_TOL_MM and r["normal_err_deg"] <= NORMAL_TOL_DEG)
    return {"name": r["shape"], "node_err_mm": r["node_err_mm"],
            "normal_err_deg": r["normal_err_deg"], "settle_s": r["settle_s"],
            "dm_mm": r["dm_mm"], "am_deg": r["am_deg"],
            "predicted_dm_mm": r["predicted_dm_mm"], "predicted_am_deg": r["predicted_am_deg"],
            "within_tolerance": within if r["node_err_mm"] is not None else None,
            "note": r["note"], "degraded_axes": r["degraded_axes"]}


def _print_table(args: argparse.Namespace, summary: dict[str, Any],
                 results: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.table import Table

    table_out = Table(title=f"fo demo, seed {args.seed} ({summary['calibration']} calibration): "
                            "wanted (solver) vs measured (live shape from the encoders)")
    for col in ("shape", "wanted dm mm", "wanted am deg", "measured dm mm", "measured am deg",
                "node err mm", "normal err deg", "settle s", "degraded axes"):
        table_out.add_column(col)
    for r in results:
        table_out.add_row(r["shape"], _fmt(r["predicted_dm_mm"]), _fmt(r["predicted_am_deg"]),
                          _fmt(r["dm_mm"]), _fmt(r["am_deg"]), _fmt(r["node_err_mm"]),
                          _fmt(r["normal_err_deg"]), _fmt(r["settle_s"]),
                          ",".join(map(str, r["degraded_axes"])) or "-")
    console = Console()
    console.print(table_out)
    loop = summary.get("loop") or {}
    late = summary["late_fraction"]
    console.print(f"loop: {loop.get('cycles')} cycles, {loop.get('late')} late, "
                  f"{loop.get('skipped_syncs')} skipped ("
                  f"{'-' if late is None else f'{late * 100:.2f} %'}), "
                  f"{_fmt(loop.get('loop_hz'), 1)} Hz; node err / normal err: measured pose vs "
                  f"the solver's predicted pose (tolerance {NODE_TOL_MM:g} mm / "
                  f"{NORMAL_TOL_DEG:g} deg)")
    degraded = summary.get("degraded") or {}
    if degraded.get("axes"):
        console.print("[yellow]degraded[/] (joint encoder failed, on the motor encoder): "
                      + ", ".join(f"axis {a} (expected +-{math.degrees(e):.2f} deg)" for a, e
                                  in zip(degraded["axes"], degraded["expected_error_rad"],
                                         strict=True)))
    if summary["faults"]:
        console.print(f"[bold red]{len(summary['faults'])} fault(s), not cleared:[/] "
                      + "; ".join(summary["faults"]))
    console.print(f"daemon exit code {summary.get('daemon_exit')}; picture: {summary.get('png')}; "
                  f"wall time {summary['wall_s']:.1f} s")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo demo`."""
    parser = subparsers.add_parser("demo", help="run the whole system on the emulated module")
    parser.add_argument("--seed", type=count(0, 2**63 - 1), default=DEMO_SEED,
                        help=f"emulated module seed (default {DEMO_SEED})")
    parser.add_argument("--out", type=output_dir, metavar="DIR",
                        help="output directory (default: a temp dir)")
    parser.add_argument("--shapes", metavar="A,B,...", help="table shapes to play")
    parser.add_argument("--shipped-calibration", action="store_true",
                        help="skip `fo calibrate`: drive on the shipped file made from the "
                             f"seed-{DEMO_SEED} emulator's ground truth")
    parser.add_argument("--link", choices=("serial", "can"), default="serial",
                        help="serial: the USB bridge on a pty (default); can: classic CAN "
                             "at 1 Mbit/s behind an SLCAN adapter on a pty "
                             "(`fo emulate --slcan`)")
    parser.add_argument("--sync-hz", type=finite(1, MAX_SYNC_HZ), default=None,
                        help="SYNC (control loop) rate of the emulated module (default 1000, "
                             f"{CLASSIC_SYNC_HZ:.4g} with --link can)")
    parser.add_argument("--lockstep", action="store_true",
                        help="the emulated module in simulated time (emu://) inside the "
                             "calibration and the daemon, instead of real time on a pty")
    parser.add_argument("--no-realtime", action="store_true",
                        help="do not ask for SCHED_FIFO (by default the emulator, the "
                             "calibration and the daemon ask; a refusal is one warning line)")
    parser.add_argument("--no-pin", dest="pin", action="store_false",
                        help="real time without pinning (by default the emulator runs on "
                             "the first CPU one priority above the daemon, which runs on "
                             "the last)")
    parser.add_argument("--faults", metavar="SPEC",
                        help="inject emulator faults (as `fo emulate --faults`), e.g. "
                             "'silence=3@2-9': see how a fault is reported")
    parser.add_argument("--degraded", choices=("stop", "allow"), default="stop",
                        help="the daemon's [control] degraded: a failed joint encoder stops "
                             "(default) or runs on the motor encoder, e.g. with --faults "
                             "magnet_loss=5@6")
    parser.add_argument("--json", action="store_true", help="print one JSON summary")
    parser.add_argument("--touch", action="store_true",
                        help="the fingertip presses a compliant dome (real time; simulated "
                             "with --lockstep): rendered against wanted stiffness, "
                             "DIR/touch.png")
    parser.add_argument("--stiffness", type=finite(0, 1e5, lo_open=True), default=300.0,
                        help="--touch: the dome's wanted stiffness, N/m (default 300)")
    parser.add_argument("--make-calibration", type=output_file, metavar="FILE",
                        help=argparse.SUPPRESS)
    parser.set_defaults(func=_run)
