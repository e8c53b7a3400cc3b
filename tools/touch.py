"""`fo demo --touch`: the emulator's fingertip presses a soft dome the host renders compliant.

    fo demo --touch [--stiffness 300] [--lockstep [--seed 1]] [--out DIR] [--json]

Real time by default, as the demo: ``fo emulate --realtime`` and ``fo daemon --realtime``
in their own processes over a pty (:class:`RealtimeRig`, seed 1's shipped calibration),
the daemon's ``render`` API, the finger steered through the emulator's control socket
(:func:`render_run_realtime`; a press during which the daemon faulted is reported, not
measured). ``--lockstep``: simulated time (lockstep 1 kHz through the wire:
``ControlLoop`` over a ``ModuleSession`` on ``emu://?seed=S``), the emulator's own virtual
fingertip (``hil_mock.fingertip``) hooked into the in-process module's physics. The display goes to
a dome (sphere rho = -15 1/m, a cold IK solve); the host renders it with the wanted
stiffness (``fo_firmware_host.compliance``); the finger, in position mode, goes down
node 1's normal to the depth that gives 0.4 N on the wanted object and holds. It prints
the wanted and the rendered stiffness (truth force over truth indentation, settled) and
writes ``DIR/touch.png``: force against indentation, wanted and rendered. The rig
(:class:`Rig`, :func:`render_run`) is shared with ``bench/compliance.py``; its real-time
counterpart (:class:`RealtimeRig`: separate emulator and daemon processes over a pty)
with ``bench/compliance.py --realtime`` and the real-time render test.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from fo_firmware_host import strict_json
from fo_firmware_host.compliance.admittance import ObjectSpec
from fo_firmware_host.compliance.render import CompliantRenderer
from fo_firmware_host.compliance.statics import NodeStatics, node_statics
from fo_firmware_host.compliance.tare import RestTare
from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.controller import AxisController, AxisStatus
from fo_firmware_host.control.loop import ControlLoop, LoopTick
from fo_firmware_host.control.trajectory import SyncTrapezoid
from fo_firmware_host.emulated import DEMO_SEED, base_calibration, fo_command
from fo_firmware_host.kinematics import fk, ik
from fo_firmware_host.kinematics.surfaces import Sphere
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.fingertip import PARK, RADIUS, STIFFNESS, Fingertip

DT = 1e-3
HOLD_S = 3.0  # the finger holds its depth at least this long (see :func:`hold_s`)
SETTLED_S = 1.0  # the figures are taken over the last second of the hold
APPROACH_MM_S = 2.0
"""The position-mode finger's speed into the object: the object's damping (its 150 N s/m
floor) asks ``c v`` on top of the press, 0.3 N at 2 mm/s, 0.75 N at 5 mm/s (with the
0.4 N press, past node 1's 0.8 N capacity). The approach's peak force in real time is
set mostly by the estimate's lag at first contact with the rigid mesh: 0.83-1.38 N at
2 mm/s, 0.84-1.16 N at 5 mm/s (measured, docs/compliance.md round 6)."""
DOME_RHO = -15.0
SAT = int(AxisStatus.SATURATED)
TOUCH_NODE = 1
TOUCH_PRESS_N = 0.4



def _untouched_figures(idle: list[tuple[float, bool]]) -> dict[str, float]:
    """Press (N rms) and dent share over the cycles nothing touched (press, dent) pairs."""
    rest = np.array(idle, dtype=float).reshape(-1, 2)
    if not len(rest):
        return {"untouched_press_rms_N": math.nan, "untouched_dent_share": math.nan}
    return {"untouched_press_rms_N": float(np.sqrt(np.mean(rest[:, 0] ** 2))),
            "untouched_dent_share": float(rest[:, 1].mean())}

def truth_calibration(params: Any) -> AxisCalibration:
    """Drive constants and the sliding friction from the plant's truth (a perfect
    ``fo calibrate``: the same values ``emulated.calibration_from_truth`` writes)."""
    cal = base_calibration(params)
    s = -np.log1p(-params.friction_frac)
    cal.coulomb_pos_n[:] = 2.0 * params.pretension * np.tanh(s)
    cal.coulomb_neg_n[:] = cal.coulomb_pos_n
    cal.pretension_n[:] = params.pretension
    return cal


def dome_targets() -> np.ndarray:
    """The 24 actuated angles of the test dome (a cold IK solve of sphere DOME_RHO)."""
    return ik.solve(Sphere(DOME_RHO), ko=0.1).actuated


class Rig:
    """The loop on a lockstep module with the emulator's fingertip, at the dome."""

    def __init__(self, loop: ControlLoop, finger: Fingertip, cal: AxisCalibration,
                 rigid: np.ndarray, statics: NodeStatics) -> None:
        self.loop, self.finger, self.cal = loop, finger, cal
        self.rigid, self.statics = rigid, statics
        self.tick: LoopTick | None = None

    @classmethod
    async def open(cls, seed: int, finger_stiffness: float | None = None) -> Rig:
        session = await ModuleSession.open(f"emu://?seed={seed}", boards=range(1, 7))
        assert isinstance(session.link, EmuAdapter)
        module = session.link.module
        finger = Fingertip.attach(module)
        if finger_stiffness is not None:
            finger.stiffness = finger_stiffness
        cal = truth_calibration(module.params)
        loop = ControlLoop(session, AxisController(cal))
        rigid = dome_targets()
        statics = node_statics(fk.forward(rigid).q)
        rig = cls(loop, finger, cal, rigid, statics)
        await loop.start()
        traj = SyncTrapezoid(1.0, 5.0, loop.measured_rad)
        traj.move_to(rigid, 0.0)
        for k in range(800):
            await rig.step(*traj.sample((k + 1) * DT))
        return rig

    @property
    def now(self) -> float:
        assert isinstance(self.loop.session.link, EmuAdapter)
        return float(self.loop.session.link.module.t)

    async def step(self, target: np.ndarray | None = None, *rest: np.ndarray) -> LoopTick:
        self.tick = await self.loop.tick(target, *rest)
        return self.tick

    async def settle(self, cycles: int) -> None:
        for _ in range(cycles):
            await self.step(self.rigid)

    async def tare(self, r: CompliantRenderer) -> bool:
        """Hold the rigid shape until the joints rest (``RestTare``, as the daemon does),
        then tare ``r`` with that bias; whether they rested (else ``max_wait_s`` passed)."""
        tare = RestTare()
        while True:
            tick = await self.step(self.rigid)
            r.untouched(tick.measured_current_a, tick.measured_rad, DT)
            bias = tare.update(r.estimator.tension_n, DT)
            if bias is not None:
                r.tare(bias)
                return tare.rested

    async def close(self) -> None:
        await self.loop.session.close()


def hold_s(stiffness: float | None) -> float:
    """How long the finger holds its depth: ``HOLD_S``, or long enough for the object to
    settle from the approach (4 time constants ``c / k`` before the last ``SETTLED_S``;
    at 100 N/m ``c / k`` is 1.5 s: after a 3 s hold the 100 N/m object still relaxed
    from the approach's overshoot, its dent 0.4-1 mm off the press's, read as -6..-27 %
    of stiffness with the estimate right on the truth)."""
    if stiffness is None:
        return HOLD_S
    return max(HOLD_S, SETTLED_S + 4.0 * ObjectSpec(stiffness).damping / stiffness)


def renderer(rig: Rig, stiffness: float) -> CompliantRenderer:
    """A renderer of ``stiffness`` around the rig's dome."""
    return CompliantRenderer(rig.rigid, rig.statics, ObjectSpec(stiffness), rig.cal)


async def render_run(rig: Rig, node: int, stiffness: float | None, press: float,
                     speed_mm_s: float = APPROACH_MM_S) -> dict[str, Any]:
    """Position-mode finger down ``node``'s normal onto the object (None: rigid) at
    ``speed_mm_s``: from the first contact ``press / k`` deeper (plus the finger's own
    penalty sink), held :func:`hold_s`; the indentation is the travel since first contact
    less the sink. ``envelope_longest_ms``: the longest run of cycles with some axis on
    the tension envelope (a daemon faults a render after 250 ms of it). As in real time
    (:func:`render_run_realtime`) the finger goes from where it waits (``PARK`` after an
    ``off``) to 3 mm above the node at 50 mm/s once the object is tared; until it
    touches, the renderer's view of the untouched mesh (``untouched_press_rms_N``,
    ``untouched_dent_share``) and the largest force the finger put on the way
    (``travel_force_max_N``: 0 unless it came on inside the mesh)."""
    r = renderer(rig, stiffness) if stiffness is not None else None
    normal = rig.statics.normals[node]
    top = rig.statics.points[node]
    finger = rig.finger
    k_env = finger.stiffness
    depth = press / (stiffness if stiffness is not None else 1000.0) + press / k_env
    above = top + (finger.radius + 3e-3) * normal
    if r is not None:
        await rig.tare(r)
    tick = rig.tick
    assert tick is not None
    idle: list[tuple[float, bool]] = []  # untouched: (contact press N, dent on a node)
    travel_force = 0.0
    compute: list[float] = []

    def step(tick: LoopTick) -> np.ndarray:
        if r is None:
            return rig.rigid
        t0 = time.perf_counter()
        target = r.step(tick.measured_current_a, (tick.status & SAT) != 0, DT,
                        tick.measured_rad)
        compute.append(time.perf_counter() - t0)
        return target

    def untouched() -> None:
        if r is not None:
            idle.append((r.state.contact.press_n, r.node is not None and r.admittance.delta > 0))

    travel_s = float(np.linalg.norm(above - finger.position)) / 50e-3 + 0.3
    finger.move(above, speed=50e-3, now=rig.now)
    for _ in range(int(travel_s / DT)):
        tick = await rig.step(step(tick))
        travel_force = max(travel_force, float(np.linalg.norm(finger.contact.force)))
        untouched()
    # down the normal until the sphere touches (the mesh need not sit at its rigid pose:
    # a press before can leave it a few tenths of a mm off, inside the loop's dead band),
    # then ``depth`` further from that first contact
    speed = speed_mm_s * 1e-3
    finger.move(top + (finger.radius - 5e-3) * normal, speed=speed, now=rig.now)
    first: np.ndarray | None = None
    n_hold = int(hold_s(stiffness) / DT)
    rows = []
    run = envelope = 0  # cycles in a row with some axis on the tension envelope, longest
    for _ in range(int(8e-3 / speed / DT) + n_hold):
        tick = await rig.step(step(tick))
        run = run + 1 if np.any(tick.status & SAT) else 0
        envelope = max(envelope, run)
        c = finger.contact
        if first is None:
            if c.node is None:
                untouched()
                continue
            first = finger.position.copy()
            finger.move(first - depth * normal, speed=speed, now=rig.now)
        indent = float((first - finger.position) @ normal) - c.indentation
        rows.append((float(-c.force @ normal), indent,
                     r.admittance.delta if r is not None else 0.0,
                     r.state.press_n if r is not None else 0.0))
        if len(rows) >= depth / speed / DT + n_hold:
            break
    finger.off(rig.now)
    await rig.settle(400)
    data = np.array(rows) if rows else np.zeros((1, 4))
    last = data[-int(SETTLED_S / DT):]
    force, indent = float(last[:, 0].mean()), float(last[:, 1].mean())
    return {"node": node, "wanted_N_per_m": stiffness, "force_N": force,
            "travel_force_max_N": travel_force, **_untouched_figures(idle),
            "indent_mm": indent * 1e3, "rendered_N_per_m": force / indent if indent > 0 else
            math.inf, "oscillation_mm": float(np.ptp(last[:, 1])) * 0.5e3,
            "force_std_N": float(np.std(last[:, 0])),
            "estimate_N": float(last[:, 3].mean()), "fault": r.fault if r is not None else "",
            "envelope_longest_ms": envelope * DT * 1e3,
            "step_us_p50": float(np.median(compute)) * 1e6 if compute else 0.0,
            "rows": data}


class RealtimeRig:
    """Real time, as in the lab: ``fo emulate --serial --control SOCK --realtime`` and
    ``fo daemon --realtime`` (the shipped calibration of seed 1) in their own processes
    over a pty; the display renders through the daemon's ``render`` API, the finger is
    steered and read through the emulator's control socket (``finger ...``, ``truth``).
    Blocking clients: :meth:`sample` takes one (truth, status) pair, a few ms apart."""

    def __init__(self, tmp: Path) -> None:
        from fo_firmware_host.emulated import start_emulator

        self.tmp = tmp
        self.daemon: subprocess.Popen[bytes] | None = None
        self.emulator, info = start_emulator(
            DEMO_SEED, tmp / "truth.json", tmp / "emulate.log",
            extra=["--control", str(tmp / "emu.sock"), "--realtime"])
        self.link = str(info["link"])

    def start(self, timeout: float = 60.0) -> RealtimeRig:
        """Start the daemon on the emulator's link; idle, then enabled."""
        from fo_firmware_host.daemon.client import ApiClient
        from fo_firmware_host.emulated import data_dir, shipped_calibration
        from hil_mock.control import ControlClient

        with (self.tmp / "daemon.log").open("w") as log:
            self.daemon = subprocess.Popen(
                fo_command("daemon", "--link", self.link, "--socket", str(self.tmp / "fo.sock"),
                           "--tables", str(data_dir()), "--calibration",
                           str(shipped_calibration(DEMO_SEED)), "--telemetry",
                           str(self.tmp / "telemetry"), "--shape-hz", "0", "--no-correction",
                           "--realtime"), stdout=log, stderr=subprocess.STDOUT)
        self.ctl = ControlClient(self.tmp / "emu.sock")
        deadline = time.monotonic() + timeout
        while not (self.tmp / "fo.sock").exists():
            self._alive()
            if time.monotonic() > deadline:
                raise TimeoutError(f"no daemon API within {timeout:g} s ({self.tmp})")
            time.sleep(0.1)
        self.api = ApiClient(self.tmp / "fo.sock", timeout=10.0).connect()
        self.wait(lambda st: st["state"] == "idle", timeout, "idle")
        self.api.request("enable")
        self.wait(lambda st: st["state"] == "enabled", 20.0, "enabled")
        return self

    def _alive(self) -> None:
        for name, proc in (("fo emulate", self.emulator), ("fo daemon", self.daemon)):
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{name} exited with {proc.returncode} (logs in {self.tmp})")

    def status(self) -> dict[str, Any]:
        """The daemon's ``status``."""
        return self.api.request("status")

    def wait(self, done: Any, timeout: float, what: str) -> dict[str, Any]:
        """Poll ``status`` until ``done(status)``; TimeoutError naming ``what``."""
        deadline = time.monotonic() + timeout
        while True:
            self._alive()
            st = self.status()
            if done(st):
                return st
            if st["state"] == "fault" or time.monotonic() > deadline:
                raise TimeoutError(f"not {what} within {timeout:g} s: state {st['state']} "
                                   f"({st.get('reason')}), render {st.get('render')}")
            time.sleep(0.05)

    def recover(self) -> str | None:
        """A faulted daemon: its reason, after ``clear-fault`` and ``enable`` (None: none)."""
        st = self.status()
        if st["state"] != "fault":
            return None
        self.api.request("clear-fault")
        self.wait(lambda s: s["state"] == "idle", 30.0, "idle after clear-fault")
        self.api.request("enable")
        self.wait(lambda s: s["state"] == "enabled", 20.0, "enabled")
        return str(st.get("reason"))

    def render(self, angles: np.ndarray, stiffness: float, timeout: float = 30.0
               ) -> dict[str, Any]:
        """Render ``angles`` with ``stiffness``; the status once rendering (tared)."""
        self.api.request("render", angles=angles.tolist(), stiffness_n_per_m=stiffness)
        return self.wait(lambda st: (st.get("render") or {}).get("phase") == "rendering",
                         timeout, "rendering")

    def finger(self, command: str) -> dict[str, Any]:
        """One ``finger ...`` control line; its answer (ValueError if refused)."""
        answer = self.ctl.request(f"finger {command}")
        if not answer.get("ok"):
            raise ValueError(f"finger {command}: {answer.get('error')}")
        return answer

    def sample(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """(the emulator's finger truth, the daemon's status), taken one after the other."""
        truth = self.ctl.request("truth")["finger"]
        return truth, self.status()

    def close(self) -> None:
        """Stop both processes (the daemon first)."""
        from fo_firmware_host.emulated import stop_process

        for client in ("api", "ctl"):
            if hasattr(self, client):
                getattr(self, client).close()
        stop_process(self.daemon, timeout=20)
        stop_process(self.emulator, timeout=20)


def render_run_realtime(rig: RealtimeRig, statics: NodeStatics, rigid: np.ndarray, node: int,
                        k: float, press: float, speed_mm_s: float = APPROACH_MM_S
                        ) -> dict[str, Any]:
    """The finger in position mode down ``node``'s normal onto the object rendered with
    ``k`` (as :func:`render_run`, polled through the control socket). A run
    in which the daemon left ``enabled`` (a fault: the mesh is unpowered, the finger's
    force means nothing) reports the daemon's reason and no stiffness. Before the finger
    touches, the renderer's own view of the untouched mesh: the share of samples its
    dent sits on a node, the rms of the contact solver's press (the estimate's noise).
    ``rows``: per sample from first contact, the truth force (N) and indentation (m),
    the time (s), the press the object yields to (N), its dent (m) and the node it
    yields at (-1: none), the renderer's from ``status``."""
    st = rig.render(rigid, k)
    normal, top = statics.normals[node], statics.points[node]
    depth = press / k + press / STIFFNESS
    states: set[str] = set()
    reason = None
    idle: list[tuple[float, bool]] = []  # untouched: (contact press N, dent on a node)

    def go(p: np.ndarray, speed: float) -> None:
        x, y, z = p * 1e3
        rig.finger(f"move x={x:.4f} y={y:.4f} z={z:.4f} speed={speed:g}")

    def sample() -> tuple[dict[str, Any], dict[str, Any]]:
        nonlocal reason
        truth, st = rig.sample()
        states.add(st["state"])
        if st["state"] != "enabled" and reason is None:
            reason = str(st.get("reason"))
        return truth, st

    above = top + (RADIUS + 3e-3) * normal
    go(above, 50.0)
    time.sleep(np.linalg.norm(above - PARK) / 50e-3 + 0.3)
    go(top + (RADIUS - 5e-3) * normal, speed_mm_s)
    first = None
    deadline = time.monotonic() + 5e-3 / (speed_mm_s * 1e-3) + 1.0
    while first is None and time.monotonic() < deadline:
        truth, st = sample()
        render = st.get("render") or {}
        if truth["node"] is not None:
            first = np.array(truth["pos_mm"]) * 1e-3
        else:
            idle.append((((render.get("contact") or {}).get("press_N")) or 0.0,
                         render.get("node") is not None and (render.get("indent_mm") or 0) > 0))
    base = {"node": node, "wanted_N_per_m": k, "approach_mm_s": speed_mm_s,
            **_untouched_figures(idle)}
    if first is None:
        rig.finger("off")
        return {**base, "contact": False, "daemon_fault": reason}
    go(first - depth * normal, speed_mm_s)
    rows = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < depth / (speed_mm_s * 1e-3) + hold_s(k):
        truth, st = sample()
        pos = np.array(truth["pos_mm"]) * 1e-3
        force = -float(np.array(truth["force_N"]) @ normal)
        indent = float((first - pos) @ normal) - truth["indentation_mm"] * 1e-3
        render = st.get("render") or {}
        followed = render.get("node")
        rows.append((force, indent, time.monotonic() - t0, render.get("press_N") or 0.0,
                     (render.get("indent_mm") or 0.0) * 1e-3,
                     -1 if followed is None else followed))
    render = st.get("render") or {}
    rig.finger("off")
    if reason is not None:
        return {**base, "contact": True, "daemon_fault": reason}
    data = np.array(rows)
    last = data[data[:, 2] >= data[-1, 2] - SETTLED_S]
    f, d = float(last[:, 0].mean()), float(last[:, 1].mean())
    return {**base, "contact": True, "daemon_fault": None, "force_N": f,
            "indent_mm": d * 1e3, "rendered_N_per_m": f / d if d > 0 else math.inf,
            "oscillation_mm": float(np.ptp(last[:, 1])) * 0.5e3,
            "force_std_N": float(np.std(last[:, 0])), "force_max_N": float(data[:, 0].max()),
            "samples_settled": len(last),
            "fault": render.get("fault"), "estimate_N": render.get("press_N"),
            "step_us": render.get("step_us"), "tared_at_rest": st["render"]["tared_at_rest"],
            "rows": data}


def _plot(run: dict[str, Any], path: Path) -> Path:
    from fo_firmware_host.extras import requires_extra

    with requires_extra("plot"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
    rows = run["rows"]
    fig = Figure(figsize=(6.0, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    indent = rows[:, 1] * 1e3
    ax.plot(indent, rows[:, 0], color="crimson", lw=0.8, label="rendered (truth force)")
    d = np.linspace(0.0, max(float(indent.max()), 1e-3), 20)
    k = run["wanted_N_per_m"]
    ax.plot(d, k * d * 1e-3, "k--", label=f"wanted {k:g} N/m")
    kr = run["rendered_N_per_m"]
    ax.plot(d, kr * d * 1e-3, color="tab:blue", lw=1.2,
            label=f"rendered {kr:.0f} N/m (settled)")
    ax.set_xlabel("indentation (mm)")
    ax.set_ylabel("force (N)")
    ax.set_xlim(left=0.0)
    ax.set_ylim(bottom=0.0)
    ax.legend(fontsize=8)
    ax.set_title(f"fo demo --touch: node {run['node']} of a dome, finger in position mode",
                 fontsize=10)
    fig.savefig(path, dpi=90)
    return path


async def _touch(seed: int, stiffness: float) -> dict[str, Any]:
    rig = await Rig.open(seed)
    try:
        return await render_run(rig, TOUCH_NODE, stiffness, TOUCH_PRESS_N)
    finally:
        await rig.close()


def _touch_realtime(stiffness: float) -> dict[str, Any]:
    """The same press in real time (:class:`RealtimeRig`: ``fo emulate --realtime`` and
    ``fo daemon --realtime`` over a pty, the daemon's ``render`` API)."""
    rigid = dome_targets()
    statics = node_statics(fk.forward(rigid).q)
    with tempfile.TemporaryDirectory(prefix="fo-touch-rt-") as name:
        rig = RealtimeRig(Path(name))
        try:
            rig.start()
            return render_run_realtime(rig, statics, rigid, TOUCH_NODE, stiffness,
                                       TOUCH_PRESS_N)
        finally:
            rig.close()


def run_touch(args: argparse.Namespace) -> int:
    """``fo demo --touch``: print rendered against wanted stiffness, write the picture.
    Real time (separate processes over a pty) unless ``--lockstep``."""
    t0 = time.monotonic()
    realtime = not args.lockstep
    if realtime and args.seed != DEMO_SEED:
        print(f"fo demo --touch: real time runs the shipped calibration's module (seed "
              f"{DEMO_SEED}), not seed {args.seed}: --lockstep for other seeds",
              file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fo-touch-"))
    out.mkdir(parents=True, exist_ok=True)
    result = (_touch_realtime(args.stiffness) if realtime
              else asyncio.run(_touch(args.seed, args.stiffness)))
    summary = {k: v for k, v in result.items() if k != "rows"}
    where = "real time" if realtime else "simulated time"
    summary["time"] = ("real time (fo emulate and fo daemon --realtime over a pty)"
                       if realtime else "simulated (lockstep 1 kHz)")
    if realtime:
        summary["load_average"] = list(os.getloadavg())
    measured = "rendered_N_per_m" in result
    if not measured:  # real time: no contact, or the daemon faulted during the press
        summary["png"] = None
        summary["wall_s"] = time.monotonic() - t0
        why = (f"daemon fault: {result['daemon_fault']}" if result.get("daemon_fault")
               else "the finger found no contact")
        print(strict_json.dumps(summary) if args.json else
              f"touch: node {result['node']} of a dome ({where}): not measured, {why}")
        return 1
    summary["rel_error"] = result["rendered_N_per_m"] / args.stiffness - 1.0
    try:
        summary["png"] = str(_plot(result, out / "touch.png"))
    except ImportError as exc:
        summary["png"] = None
        if not args.json:
            print(f"no picture: {exc} (pip install the [plot] extra)")
    summary["wall_s"] = time.monotonic() - t0
    if args.json:
        print(strict_json.dumps(summary))
    else:
        print(f"touch: node {summary['node']} of a dome ({where}), wanted "
              f"{args.stiffness:g} N/m, rendered {summary['rendered_N_per_m']:.0f} N/m "
              f"({100 * summary['rel_error']:+.0f} %): {summary['force_N']:.2f} N at "
              f"{summary['indent_mm']:.2f} mm, oscillation {summary['oscillation_mm']:.3f} mm")
        if summary["png"]:
            print(f"picture: {summary['png']}")
    return 0 if math.isfinite(summary["rendered_N_per_m"]) and not summary["fault"] else 1


__all__ = ["APPROACH_MM_S", "DOME_RHO", "DT", "RealtimeRig", "Rig", "hold_s", "render_run",
           "render_run_realtime", "run_touch", "truth_calibration"]
