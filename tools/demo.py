"""`fo demo`: the whole system on the emulated motor module, in real time over a pty.

    fo demo [--seed 1] [--out DIR] [--shapes flat,bowl,...] [--calibrate] [--json]

What it does, step by step (each step prints one line):

1. starts the emulated module in real time on a pseudo-terminal serial link
   (a subprocess: ``fo emulate --serial --json --seed S --truth FILE``);
2. picks the calibration: with ``--calibrate`` and a `fo calibrate` command
   installed, runs its procedure against the module (minutes of module time);
   otherwise the shipped calibration file matched to the demo seed
   (``fo_firmware_host/data/demo_calibration_seed<S>.json``, made from the
   emulator's ``--truth`` output by :func:`calibration_from_truth`; the output
   says which, and how far the file is from this run's truth);
3. starts the daemon (a subprocess: ``fo daemon --config DIR/daemon.toml``)
   with the shipped pre-solved table ``fo_firmware_host/data/demo_shapes.fot``
   (solving takes ~0.4-30 s per shape, so it ships; the daemon checks its CRC
   and geometry);
4. enables it and plays the paper's shapes one by one (``goto-shape``), plus
   one surface between two grid entries (interpolated, then corrected online
   by the solver's warm re-solve), and an e-stop at the end;
5. prints per shape the solver's (wanted) dm and am, the measured ones (the
   live shape: forward kinematics of the encoder angles), the measured pose's
   deviation from the solver's predicted pose, and the settle time (goto ->
   nodes within 1 mm and normals within 1 deg of the predicted pose);
6. writes ``DIR/demo_shapes.png``: wanted surface, predicted and measured
   nodes, for every shape; stops the daemon (SIGTERM: exit 0, motors off,
   telemetry flushed) and the emulator.

The emulator and the daemon are separate processes (as in the lab), so the
demo's own plotting never disturbs the 1 kHz loop. Under two minutes on a
2-core machine (about 30-40 s).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from protocol.errors import FOError
from protocol.link_url import MAX_SYNC_HZ
from tools._args import count, finite, output_dir, output_file

DEMO_SEED = 1
DEMO_SHAPES = ("flat", "bowl", "dome", "trough", "ridge", "saddle",
               "paraboloid_A4_B2_ko0.1_kp1")
DEMO_SURFACE = {"kind": "sphere", "rho": 2.25}
"""A sphere between the table's grid entries rho = 1.5 and 3 (interpolated, corrected online)."""
SETTLE_TIMEOUT_S = 5.0
HOLD_SAMPLES_S = 0.6


class DemoError(FOError):
    """The demo could not run (a process did not start or answer)."""


def data_dir() -> Path:
    import fo_firmware_host.data

    return Path(fo_firmware_host.data.__file__).resolve().parent


def shipped_calibration(seed: int) -> Path:
    return data_dir() / f"demo_calibration_seed{seed}.json"


def calibration_from_truth(truth: dict[str, Any], serials: list[int]) -> Any:
    """A calibration file's content from the emulator's ground truth (``fo emulate --truth``).

    What a perfect `fo calibrate` run would find: zero offsets, directions,
    backlash, the sliding friction as Coulomb force, the drive constants.
    """
    from fo_firmware_host.calibration.file import AxisEntry, Calibration, Drive

    axes = []
    for a in truth["axes"]:
        p = a["params"]
        r_joint, r_drum = p["joint_radius_mm"] * 1e-3, p["capstan_radius_mm"] * 1e-3
        axes.append(AxisEntry(
            int(a["axis"]),
            zero_offset_counts=float(a["zero_offset_counts"]) % 1024.0,
            direction=int(a["direction"]),
            motor_sign=1,
            motor_counts_per_rad=p["motor_encoder_cpr"] / (2 * math.pi) * p["gear_ratio"]
            * r_joint / r_drum,
            backlash_rad=math.radians(a["backlash_deg"]),
            coulomb_pos_n=float(a["sliding_tension_N"]),
            coulomb_neg_n=float(a["sliding_tension_N"]),
            drive=Drive(kt_nm_per_a=p["motor_kt_Nm_per_A"], gear_ratio=p["gear_ratio"],
                        capstan_radius_m=r_drum, pretension_n=float(a["pretension_N"])),
            quality={"source_truth": 1.0},
        ))
    boards = tuple((n + 1, int(s)) for n, s in enumerate(serials))
    return Calibration(boards, tuple(axes), "emulator-truth", "2026-01-01T00:00:00Z")


def _fo(*args: str) -> list[str]:
    return [sys.executable, "-m", "tools.cli", *args]


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.json:
        print(text, flush=True)


def _start_emulator(seed: int, truth: Path, log: Path, sync_hz: float = 1000.0
                    ) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    proc = subprocess.Popen(_fo("emulate", "--serial", "--json", "--seed", str(seed),
                                "--truth", str(truth), "--sync-hz", f"{sync_hz:g}"),
                            stdout=subprocess.PIPE, stderr=log.open("w"), text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DemoError(f"fo emulate exited with {proc.returncode} (see {log})")
        ready, _, _ = select.select([proc.stdout], [], [], 0.2)
        if ready:
            line = proc.stdout.readline()  # the emulator prints one whole line, flushed
            if line:
                return proc, json.loads(line)
    proc.kill()
    raise DemoError("fo emulate did not print its link within 30 s")


def _calibrate(args: argparse.Namespace, out: Path, info: dict[str, Any], truth: Path
               ) -> tuple[Path, str]:
    import importlib.util

    if args.calibrate and importlib.util.find_spec("tools.calibrate") is not None:
        target = out / "calibration.json"
        cmd = _fo("calibrate", "all", "--yes", "--link", info["link"], "-o", str(target))
        _say(args, "calibration: running `" + " ".join(cmd[3:]) + "` (minutes of module time)")
        rc = subprocess.run(cmd, check=False, timeout=600).returncode
        if rc == 0 and target.exists():
            return target, "fo calibrate all (run now)"
        _say(args, f"calibration: fo calibrate failed (exit {rc}); using the shipped file")
    elif args.calibrate:
        _say(args, "calibration: no `fo calibrate` installed; using the shipped file")
    from fo_firmware_host.calibration.file import read_calibration

    path = shipped_calibration(args.seed)
    if not path.exists():
        raise DemoError(f"no shipped calibration for seed {args.seed} ({path.name}); use "
                        f"--seed {DEMO_SEED} or --calibrate")
    cal = read_calibration(path)
    want = json.loads(truth.read_text())
    dz = max(abs(((e.zero_offset_counts - a["zero_offset_counts"]) + 512) % 1024 - 512)
             for e, a in zip(cal.axes, want["axes"], strict=True))
    return path, (f"shipped file {path.name} (from the seed-{args.seed} emulator's --truth; "
                  f"max zero-offset difference to this run's truth {dz:.3g} counts)")


def _write_config(out: Path, link: str, cal: Path, sync_hz: float) -> Path:
    cfg = out / "daemon.toml"
    silent = max(1, min(20, int(0.045 * sync_hz)))  # below the boards' 50 ms watchdog
    cfg.write_text(
        "version = 1\n"
        f"link = {json.dumps(link)}\n"
        f"calibration = {json.dumps(str(cal))}\n"
        f"tables = {json.dumps(str(data_dir()))}\n"
        'table = "demo_shapes.fot"\n\n'
        f"[control]\nrate_hz = {sync_hz:g}\nsilent_board_cycles = {silent}\n\n"
        "[api]\n"
        f"socket = {json.dumps(str(out / 'daemon.sock'))}\n\n"
        "[telemetry]\n"
        f"directory = {json.dumps(str(out / 'telemetry'))}\n")
    return cfg


def _wait_idle(client_factory: Any, proc: subprocess.Popen[bytes], sock: Path,
               log: Path) -> Any:
    deadline = time.monotonic() + 60.0
    last = ""
    faults = 0
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DemoError(f"fo daemon exited with {proc.returncode}; its log: {log}")
        if sock.exists():
            try:
                client = client_factory(sock).connect()
                status = client.request("status")
            except (OSError, FOError) as exc:
                last = str(exc)
            else:
                if status["state"] == "idle":
                    return client
                if status["state"] in ("fault", "estop"):
                    faults += 1
                    if faults > 5:
                        raise DemoError(f"the daemon faulted at start: {status['reason']}; "
                                        f"its log: {log}")
                    print(f"daemon: FAULT at start ({status['reason']}); clear-fault",
                          flush=True)
                    with contextlib.suppress(FOError):
                        client.request("clear-fault")
                last = f"{status['state']}: {status['reason']}"
                client.close()
        time.sleep(0.2)
    raise DemoError(f"the daemon did not reach idle within 60 s ({last}); its log: {log}")


class _Faulted(DemoError):
    """The daemon left enabled during a shape (its reason is the message)."""


def _play(client: Any, label: str, request: dict[str, Any], args: argparse.Namespace,
          retries: int = 2) -> dict[str, Any]:
    """One shape; after a fault: report it, clear-fault, enable and try again (bounded)."""
    faults: list[str] = []
    for _attempt in range(retries + 1):
        try:
            r = _play_once(client, label, request)
        except _Faulted as exc:
            faults.append(str(exc))
            _say(args, f"  {label}: FAULT ({exc}); clear-fault, enable, retry")
            _recover(client)
            continue
        r["faults"] = faults
        return r
    return {"shape": label, "failed": True, "faults": faults, "settle_s": None,
            "predicted_dm_mm": None, "predicted_am_deg": None, "dm_mm": None, "am_deg": None,
            "node_err_mm": None, "normal_err_deg": None, "note": "faulted"}


def _recover(client: Any, timeout: float = 5.0) -> None:
    """clear-fault until idle (a fault may latch again during the check), then enable."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = client.request("status")["state"]
        if state == "idle":
            with contextlib.suppress(FOError):
                client.request("enable")
            if client.request("status")["state"] == "enabled":
                return
        elif state in ("fault", "estop"):
            with contextlib.suppress(FOError):
                client.request("clear-fault")
        time.sleep(0.2)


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
            "note": status["motion"].get("note", "")}


def _plot(results: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np
    from matplotlib.figure import Figure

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


def _stop(proc: subprocess.Popen[Any] | None, timeout: float = 15.0) -> int | None:
    if proc is None or proc.poll() is not None:
        return None if proc is None else proc.returncode
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait(5)


def _make_calibration(args: argparse.Namespace) -> int:
    """Write the shipped calibration for ``--seed`` from a `fo emulate --truth` run."""
    from fo_firmware_host.calibration.file import write_calibration

    with tempfile.TemporaryDirectory(prefix="fo-demo-cal-") as tmp:
        truth = Path(tmp) / "truth.json"
        emu, info = _start_emulator(args.seed, truth, Path(tmp) / "emulate.log")
        try:
            cal = calibration_from_truth(json.loads(truth.read_text()), info["serials"])
        finally:
            _stop(emu)
    path = Path(args.make_calibration)
    write_calibration(path, cal)
    print(f"wrote {path} (seed {args.seed}, boards {info['serials']})")
    return 0


def _run(args: argparse.Namespace) -> int:
    from fo_firmware_host.daemon.client import ApiClient

    if args.make_calibration:
        return _make_calibration(args)

    t_start = time.monotonic()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fo-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    emu: subprocess.Popen[str] | None = None
    daemon: subprocess.Popen[bytes] | None = None
    client: Any = None
    results: list[dict[str, Any]] = []
    summary: dict[str, Any] = {"out": str(out), "seed": args.seed}
    try:
        truth = out / "truth.json"
        if args.lockstep:  # the emulated module inside the daemon, simulated time
            from hil_mock.module import serial_numbers
            from hil_mock.plant_params import load_plant
            from hil_mock.truth import write_truth_json

            write_truth_json(truth, load_plant(seed=args.seed))
            info = {"link": f"emu://?seed={args.seed}&sync_hz={args.sync_hz:g}", "boards": 6,
                    "axes": 4, "serials": serial_numbers(args.seed, 6), "sync_hz": args.sync_hz}
            _say(args, f"emulator: seed {args.seed}, in the daemon's process, LOCKSTEP "
                       f"(simulated time, not real time), SYNC {args.sync_hz:g} Hz")
        else:
            emu, info = _start_emulator(args.seed, truth, out / "emulate.log", args.sync_hz)
            _say(args, f"emulator: seed {args.seed}, {info['boards']} boards x {info['axes']} "
                       f"axes, real time, SYNC {info.get('sync_hz', 1000):g} Hz, on "
                       f"{info['link']}")
        cal, how = _calibrate(args, out, info, truth)
        _say(args, f"calibration: {how}")
        summary["calibration"] = how
        cfg = _write_config(out, info["link"], cal, args.sync_hz)
        log = out / "daemon.log"
        daemon = subprocess.Popen(_fo("daemon", "--config", str(cfg)), stdout=log.open("w"),
                                  stderr=subprocess.STDOUT)
        client = _wait_idle(lambda p: ApiClient(p, timeout=10.0), daemon, out / "daemon.sock",
                            log)
        status = client.request("status")
        table = status["table"]
        _say(args, f"daemon: {status['state']} ({status['reason']}); table {table['table']}: "
                   f"{table['playable']} of {table['entries']} entries playable; "
                   f"telemetry in {out / 'telemetry'}")
        _recover(client, timeout=20.0)  # enable (clearing a fault that latched meanwhile)
        if client.request("status")["state"] != "enabled":
            raise DemoError("the daemon would not stay enabled (faults at start; see "
                            f"{log})")
        _say(args, "daemon: enabled (holding the measured pose)")
        shapes = [s for s in args.shapes.split(",") if s] if args.shapes else list(DEMO_SHAPES)
        for name in shapes:
            r = _play(client, name, {"shape": name}, args)
            results.append(r)
            if r.get("failed"):
                _say(args, f"  {name:<28} FAILED after {len(r['faults'])} faults")
                continue
            _say(args, f"  {name:<28} measured dm {_fmt(r['dm_mm'])} mm, am "
                       f"{_fmt(r['am_deg'])} deg; settle {_fmt(r['settle_s'])} s")
        label = f"sphere rho={DEMO_SURFACE['rho']:g} (interpolated)"
        r = _play(client, label, {"surface": DEMO_SURFACE}, args)
        results.append(r)
        if not r.get("failed"):
                _say(args, f"  {label:<28} measured dm {_fmt(r['dm_mm'])} mm, am "
                       f"{_fmt(r['am_deg'])} deg ({r['note']})")
        client.request("estop")
        st = client.request("status")
        summary["estop"] = {"state": st["state"], "reason": st["reason"],
                            "latency_cycles": st["estop_latency_cycles"]}
        summary["loop"] = {k: st["loop"][k] for k in ("cycles", "late", "stale", "latency",
                                                      "compute", "loop_hz")}
        _say(args, f"e-stop: {st['state']} ({st['reason']}); OFF commands sent "
                   f"{st['estop_latency_cycles']} cycle(s) after the request")
        client.close()
        client = None
        rc = _stop(daemon)
        daemon = None
        summary["daemon_exit"] = rc
        played = [r for r in results if not r.get("failed")]
        if played:
            summary["png"] = str(_plot(played, out / "demo_shapes.png"))
    finally:
        if client is not None:
            with contextlib.suppress(Exception):
                client.close()
        _stop(daemon)
        _stop(emu)
    summary["shapes"] = [{k: v for k, v in r.items() if k not in ("last", "target")}
                         for r in results]
    summary["wall_s"] = time.monotonic() - t_start
    failed = any(r.get("failed") for r in results)
    if args.json:
        print(json.dumps(summary))
        return 1 if failed else 0
    from rich.console import Console
    from rich.table import Table

    table_out = Table(title=f"fo demo, seed {args.seed}: wanted (solver) vs measured "
                            "(live shape from the encoders)")
    for col in ("shape", "wanted dm mm", "wanted am deg", "measured dm mm", "measured am deg",
                "node err mm", "normal err deg", "settle s"):
        table_out.add_column(col)
    for r in results:
        if r.get("failed"):
            table_out.add_row(r["shape"], "FAILED", "", "", "", "", "", "")
            continue
        table_out.add_row(r["shape"], _fmt(r["predicted_dm_mm"]), _fmt(r["predicted_am_deg"]),
                          _fmt(r["dm_mm"]), _fmt(r["am_deg"]), _fmt(r["node_err_mm"]),
                          _fmt(r["normal_err_deg"]), _fmt(r["settle_s"]))
    console = Console()
    console.print(table_out)
    loop = summary.get("loop", {})
    console.print(f"loop: {loop.get('cycles')} cycles, {loop.get('late')} late, "
                  f"{_fmt(loop.get('loop_hz'), 1)} Hz; node err / normal err: measured pose vs "
                  "the solver's predicted pose (tolerance 1 mm / 1 deg); settle: goto -> inside "
                  "that tolerance")
    faults = [f for r in results for f in r.get("faults", [])]
    if faults:
        console.print(f"[bold red]{len(faults)} fault(s) during the demo[/] (cleared and "
                      f"retried): " + "; ".join(faults))
    console.print(f"daemon exit code {summary.get('daemon_exit')}; picture: {summary.get('png')}; "
                  f"wall time {summary['wall_s']:.1f} s")
    return 1 if failed else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `fo demo`."""
    parser = subparsers.add_parser("demo", help="run the whole system on the emulated module")
    parser.add_argument("--seed", type=count(0, 2**63 - 1), default=DEMO_SEED,
                        help=f"emulated module seed (default {DEMO_SEED}: the shipped "
                             "calibration matches it)")
    parser.add_argument("--out", type=output_dir, metavar="DIR",
                        help="output directory (default: a temp dir)")
    parser.add_argument("--shapes", metavar="A,B,...", help="table shapes to play")
    parser.add_argument("--calibrate", action="store_true",
                        help="run `fo calibrate all` first (if installed) instead of the "
                             "shipped calibration")
    parser.add_argument("--sync-hz", type=finite(1, MAX_SYNC_HZ), default=1000.0,
                        help="SYNC (control loop) rate of the emulated module (default 1000)")
    parser.add_argument("--lockstep", action="store_true",
                        help="run the emulated module inside the daemon in simulated time "
                             "(emu://) instead of real time on a pty: for an overloaded machine")
    parser.add_argument("--json", action="store_true", help="print one JSON summary")
    parser.add_argument("--make-calibration", type=output_file, metavar="FILE",
                        help=argparse.SUPPRESS)
    parser.set_defaults(func=_run)
