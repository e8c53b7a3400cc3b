"""Closed-loop control bench: lockstep 1 kHz, through the wire (default) or direct to the plant.

For plain PID (same gains, no compensation) and ours, on the default plant seed and
two others:

- sinusoid tracking (0.5 Hz, +-0.3 rad, all 24 axes): RMS and max joint error;
- 0.2 rad step: settling time to +-1 count, overshoot, hunting amplitude over 2 s
  after settling;
- host compute per cycle (24 axes): p50/p99.

Default: **through the wire**. ``fo_firmware_host.control.loop.ControlLoop`` over a
``ModuleSession`` on ``emu://?seed=S`` (the emulated module in lockstep: the real
framing, session, board firmware and watchdog; the same plant file and seed).
``--direct``: the controller coupled directly to ``hil_mock.plant.Plant`` (no wire),
the colleague's original bench. Compute per cycle: through the wire, the loop's
own work per tick (decode + control law + commands, ``ControlLoop.stats.compute``);
direct, ``AxisController.update`` alone.

Per seed the host first runs a short calibration (``identify``, always direct: it
stands in for the calibration tool's run): encoder zero and
direction come from the plant file (the calibration tool's job, issue 3); Coulomb
friction per direction, viscous friction, the motor-side gap centre and the
backlash are *measured* with slow closed-loop ramps, as a technician run would.

    python bench/control.py [--json] [--seeds 0 1 2] [--quick] [--direct]
    python bench/control.py --link classic [--law classic-host] [--json] [--seeds 0 1 2]
    python bench/control.py --link serial --sync-hz 333.3 --law classic [--json]
    python bench/control.py --link serial --sync-hz 333.3 --law classic --board-delay MS x6
    python bench/control.py ... [--gains KP KD KI]
    python bench/control.py --slcan [--seconds 20] [--json] [--seed 0]
    python bench/control.py --serial-rt [--realtime] [--seconds 20] [--json] [--seed 0]
    python bench/control.py --jitter [--json] [--seeds 0 1 2]
    python bench/control.py --delay-sweep [--json] [--seed 0] [--quick]
    python bench/control.py --link-delay 0.0005 0.001 [--json] [--seed 0]

``--delay-sweep`` / ``--link-delay S``: our law under a link delay of S seconds on every
frame both ways (``emu://?faults=delay=S``: a sample reaches the host S later, its commands
reach the boards S later again), without and with the delay schedule
(``control.delay``), in the same run: sine and step figures, the share of axis-cycles on
the tension envelope, the command's spread (std over time, mean over axes), and the
SYNC-to-send time the loop measured (docs/control.md, "Transport delay").

``--link classic``: the module on classic CAN at 1 Mbit/s (``emu://?link=classic``, the
classic layout and the bus's bit timing), SYNC at ``protocol.schema.CLASSIC_SYNC_HZ``
(the highest rate the bus carries for 24 axes: docs/link.md, "Bus budget"), the law
``ControllerConfig.classic()``: the board loop (the P and D terms on the boards at their
1 ms tick, the host's references and feed-forward: docs/control.md, "Board loop"); the
host's rate is printed with its ratio to the bus limit, and the board loop's rate
(``board_loop_hz``). ``--law classic-host``: the host-side classic law before it, on the
same link (the in-run comparison). ``--slcan``: the same law in real time over classic CAN behind
``fo emulate --slcan`` in its own process (python-can's slcan interface over a pty):
the rate achieved, late and skipped cycles, host latency, and the sine's tracking
error as the joint encoders measure it (the plant's true angle is in the other
process; the 10-bit counts add ~0.1 deg RMS of quantisation); then the start pose held
1 s and the lockstep bench's 0.2 rad step, 2.6 s recorded: its figures (``step_*``) from
the angles the joint encoders measured at each SYNC, held over skipped SYNCs
(``step_held_syncs``), so quantised to a count and flickering by one, not the plant's
truth; again on their centred mean over ~60 ms (``step_on_N_sync_mean``: in lockstep it
can call a settled axis unsettled: seed 3's axis 15 rests 0.76 count off, its mean
wanders over 0.54..1.02 counts); and on the plant's truth (``step_on_truth``),
asked for every ``STEP_TRUTH_POLL_S`` over the emulator's control socket (``fo emulate
--control``) by a process of its own (``TRUTH_POLL``), held onto the SYNCs as the
lockstep bench samples it (``truth_gap_max_ms``: the longest wait for an answer).

``--serial-rt``: our serial law in real time over ``fo emulate --serial`` (the pty
bridge, own process), without and with the delay schedule, one after the other: the
same figures as ``--slcan`` plus the share of axis-cycles on the tension envelope and the
delay the schedule measured.

``--per-axis`` (through the wire): our law's figures per axis too (``<figure>_axes``,
axis 0 first): sine max, step settling (None: unsettled), overshoot, hunting and the
step's final true error in counts; the worst axis decides the settling figure.

``--law classic`` (or ``classic-host``) on ``--link serial --sync-hz 333.3``: the host-side
classic law at classic CAN's rate without its transport delay (the serial bridge's
~0.3 ms): what an ideal predictor over that delay could give the same law at best
(docs/control.md, "Classic CAN").

``--board-delay MS1 .. MS6`` (with ``--link serial``): board n's commands held so that
they land MS_n ms after the SYNC they answer: a bus's per-board schedule (classic CAN's
today, or early per-board commands) on its own, without its layout (docs/control.md,
"The bus schedule's delay"). Through the wire every run reports, per board, the median
time from its SYNC (as the host got it: on CAN when every board samples) to its commands
applied (``command_landing_ms_by_board``).

``--jitter``: the sine through the wire under timing faults (``JITTER_FAULTS``: 1..3 ms
host stalls on 5 % of SYNCs, 1 % skipped SYNCs), scored on the plant's true angle; the
law as it was (setpoint on arrival time, no rate change) against ours in the same run
(docs/control.md, "Jitter").

This bench may import hil_mock; fo_firmware_host never does.
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as a script, bench/ is sys.path[0] and bench/protocol.py would shadow the package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import argparse
import asyncio
import contextlib
import json
import os
import subprocess
import time
from dataclasses import dataclass, replace
from typing import Any
from urllib.parse import quote

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host import strict_json
from fo_firmware_host.control.axis_model import RAD_PER_COUNT, AxisCalibration
from fo_firmware_host.control.controller import (
    DEFAULT_GAINS,
    AxisController,
    AxisStatus,
    ControllerConfig,
)
from fo_firmware_host.control.loop import ControlLoop
from fo_firmware_host.control.pacing import Pacing, PacingConfig
from fo_firmware_host.control.pid import PID, PIDGains
from fo_firmware_host.emulated import base_calibration
from fo_firmware_host.link.emu import EmuAdapter
from fo_firmware_host.session import ModuleSession
from hil_mock.bus import Direction as BusDirection
from hil_mock.bus import LinkKind
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.plant import Plant
from hil_mock.plant_params import PlantParams, load_plant
from protocol.errors import FOError
from protocol.ids import Record, make_id
from protocol.reference import budget_rows
from protocol.schema import CLASSIC_SYNC_HZ, Command, Sync

DT = 0.001
N = 24
SYNC_ID = make_id(Sync.FUNCTION, 0)
_SATURATED = int(AxisStatus.SATURATED)
#: ``--plant FILE``: the emulator's plant file (None: the defaults).
PLANT_FILE: str | None = None
#: ``--link``: the emulated module's link (``serial``: the bridge; ``classic``: CAN 2.0).
LINK = "serial"
#: ``--law``: the controller law (``auto``: the classic CAN one on ``--link classic``).
LAW = "auto"
#: ``--sync-hz``: the module's SYNC rate, the loop's rate through the wire.
SYNC_HZ = 1000.0
#: ``--board-delay``: board n's commands held to land ``BOARD_DELAY_S[n - 1]`` after the
#: sample they answer (serial link only; None: as the link delivers them).
BOARD_DELAY_S: tuple[float, ...] | None = None
#: ``--gains KP KD KI``: our law's kp, kd and ki replaced (None: as the law has them).
GAINS: tuple[float, float, float] | None = None
#: ``--per-axis``: each axis' figures too (lists ``<figure>_axes``; the worst axis decides
#: the settling).
PER_AXIS = False
DEG = 180.0 / np.pi
TARGETS = {
    "sine_rms_deg": 0.5,
    "sine_max_deg": 1.5,
    "sine_rms_ratio_plain_over_ours": 3.0,
    "step_settling_ms": 150.0,
    "step_overshoot_pct": 5.0,
    "step_hunting_amplitude_counts": 1.0,
    "compute_p50_us": 100.0,
}

FloatArray = NDArray[np.float64]


def decode_words(words: NDArray[np.uint16]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Vectorised AS5040 verdict (same rules as ``protocol.as5040.decode``)."""
    w = words.astype(np.int64)
    counts = (w >> 6) & 0x3FF
    parity_ok = (np.bitwise_count(words) & 1) == 0
    ocf = (w >> 5) & 1 == 1
    cof = (w >> 4) & 1 == 1
    inc_dec = ((w >> 2) & 1 == 1) & ((w >> 1) & 1 == 1)
    return counts, parity_ok & ocf & ~cof & ~inc_dec


class Loop:
    """Controller + plant in lockstep; records true joint angles and compute times."""

    def __init__(self, plant: Plant, ctrl: AxisController) -> None:
        self.plant = plant
        self.ctrl = ctrl
        self.t = 0.0
        self.compute_ns: list[int] = []
        self.cmd_n = np.zeros(N)

    def run(
        self, ref: Any, seconds: float, record: bool = True
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Run ``ref(t) -> (pos, vel)`` for ``seconds``; returns (t, q_true, q_ref, cmd)."""
        steps = round(seconds / DT)
        ts = np.empty(steps)
        qs = np.empty((steps, N))
        rs = np.empty((steps, N))
        for k in range(steps):
            s = self.plant.sample()
            counts, valid = decode_words(s.as5040_word)
            r, v = ref(self.t)
            t0 = time.perf_counter_ns()
            out = self.ctrl.update(counts, valid, s.motor_counts, r, v, DT)
            t1 = time.perf_counter_ns()
            if record:
                self.compute_ns.append(t1 - t0)
            self.cmd_n = out.tension_n
            self.plant.step(out.current_a, DT)
            self.t += DT
            ts[k] = self.t
            qs[k] = self.plant.joint_angle
            rs[k] = r
        return ts, qs, rs


class WireLoop:
    """ControlLoop -> ModuleSession -> emu:// (lockstep); true angles from the emulated plant."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        link = loop.session.link
        assert isinstance(link, EmuAdapter)
        self.plant = link.module.plant
        self.t = 0.0
        period = loop.session.sync_period or DT
        self.dt = period * loop.pacing.divider  # a fixed divider (the bench's rate cases)
        self.envelope: dict[str, Any] = {}

    @classmethod
    async def open(cls, seed: int, ctrl: AxisController, faults: str = "",
                   pacing: Pacing | None = None) -> WireLoop:
        url = f"emu://?seed={seed}&link={LINK}&sync_hz={SYNC_HZ:g}" + (
            f"&faults={faults}" if faults else "") + (
            f"&plant={quote(PLANT_FILE)}" if PLANT_FILE else "")
        session = await ModuleSession.open(url, boards=range(1, 7))
        if BOARD_DELAY_S is not None:
            link = session.link
            assert isinstance(link, EmuAdapter)
            hold_commands(link.module, BOARD_DELAY_S)
        loop = ControlLoop(session, ctrl, pacing=pacing)
        await loop.start()
        return cls(loop)

    async def run(
        self, ref: Any, seconds: float, record: bool = True
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        loop, plant = self.loop, self.plant
        steps = round(seconds / self.dt)
        ts = np.empty(steps)
        qs = np.empty((steps, N))
        rs = np.empty((steps, N))
        comp = loop.stats.compute
        link = loop.session.link
        sat = np.zeros(steps)
        tension = np.empty((steps, N))
        delay = np.empty(steps)
        assert isinstance(link, EmuAdapter)
        boards = link.module.boards
        landed: list[list[float]] = [[] for _ in boards]
        sync_t = np.inf
        for k in range(steps):
            r, v = ref(self.t)
            n0 = comp.count
            tick = await loop.tick(r, v)
            if not record:
                comp.count = n0  # keep only the scored cycles
            if tick.late or tick.missing_boards or tick.safe:
                raise RuntimeError(f"bench loop disturbed at t={tick.t:.3f}: {tick}")
            self.t += tick.dt_s
            ts[k] = self.t
            qs[k] = plant.joint_angle
            rs[k] = r
            sat[k] = np.count_nonzero(tick.status & _SATURATED)
            tension[k] = tick.tension_n
            delay[k] = link.now() - tick.t  # SYNC -> commands sent (the link's clock)
            for board, times in zip(boards, landed, strict=True):  # the last tick's commands
                if board.last_command_at > sync_t:
                    times.append(board.last_command_at - sync_t)
            sync_t = tick.t
        if record:
            self.envelope = {  # share of axis-cycles on the tension envelope, and its spread
                "saturated_fraction": float(sat.sum() / sat.size / N),
                "tension_std_n": float(np.mean(np.std(tension, axis=0))),
                "sync_to_send_p50_us": float(np.median(delay)) * 1e6,
                # per board: its SYNC at the host -> its commands applied (on receipt)
                "command_landing_ms_by_board": [round(float(np.median(t)) * 1e3, 3) if t
                                                else None for t in landed],
            }
        return ts, qs, rs

    async def run_jitter(self, ref: Any, seconds: float, skip_s: float, counter_time: bool
                         ) -> dict[str, float]:
        """Run ``ref`` under timing faults, scored on ground truth at the module's time.

        The setpoint's time base is the loop's SYNC-counter time (``tick.t``) or, as the
        daemon did before, the link time the SYNC's feedback arrived (``counter_time``
        False). Nothing may disturb the run but the timing faults: a safe state or a board
        fault is reported, not raised.
        """
        loop, plant = self.loop, self.plant
        link = loop.session.link
        assert isinstance(link, EmuAdapter)
        module = link.module
        t0 = link.now()
        tau = 0.0
        errs, hi, lo = [], 0.0, np.inf
        steps = round(seconds / DT)
        for _ in range(steps):
            r, v = ref(tau)
            tick = await loop.tick(r, v)
            tau = (tick.t if counter_time else link.now()) - t0
            if module.t - t0 < skip_s:
                continue
            rt, _ = ref(module.t - t0)
            errs.append(plant.joint_angle - rt)
            ta, tb = plant.cable_tensions()
            hi = max(hi, float(ta.max()), float(tb.max()))
            lo = min(lo, float(ta.min()), float(tb.min()))
        err = np.array(errs) * DEG
        s = loop.stats
        return {
            "sine_rms_deg": float(np.sqrt(np.mean(err**2))),
            "sine_max_deg": float(np.max(np.abs(err))),
            "cable_max_n": hi, "cable_min_n": lo,
            "safe_entries": s.safe_entries, "board_faults": s.board_faults,
            "late_ticks": s.late, "skipped_syncs": s.skipped_syncs,
            "pacing_degradations": loop.pacing.degradations,
        }

    def compute_us(self) -> FloatArray:
        return self.loop.stats.compute.samples() * 1e6

    async def close(self) -> None:
        await self.loop.stop()
        await self.loop.session.close()


def hold_commands(module: MotorModule, delays_s: tuple[float, ...]) -> None:
    """``--board-delay`` on the serial link: board n's ``Command`` records held so that they
    land ``delays_s[n - 1]`` after the SYNC they answer reached the host (never earlier than
    the host sent them): the per-board schedule of a bus, without its layout (issue 14.2).
    On CAN every node hears the SYNC, and samples, as the host does; the bridge's boards
    sample as it sends the SYNC, one serial frame (~8 us) before."""
    if module.config.link is not LinkKind.SERIAL or module.link_filter is not None:
        raise ValueError("--board-delay needs the serial link and no faults")
    timing = module.bus.medium(BusDirection.TO_MODULE).timing
    synced = [0.0]  # the last SYNC's arrival at the host

    def hold(record: Record, ready: float, direction: BusDirection
             ) -> list[tuple[float, Record]]:
        node = record.can_id & 0x7F
        if direction is BusDirection.TO_HOST:
            if record.can_id == SYNC_ID:
                synced[0] = ready + timing.frame_time(record)
        elif record.can_id >> 7 == Command.FUNCTION and 1 <= node <= len(delays_s):
            land = synced[0] + delays_s[node - 1] - timing.frame_time(record)
            ready = max(ready, land)
        return [(ready, record)]

    module.link_filter = hold


def identify(params: PlantParams, seed: int, config: ControllerConfig) -> AxisCalibration:
    """Short technician run: slow ramps both ways at two speeds, all axes at once."""
    cal = base_calibration(params)
    plant = Plant(params, seed=seed)
    probe = replace(
        config, friction_scale=0.0, backlash=replace(config.backlash, k_gap_n_per_rad=0.0)
    )
    ctrl = AxisController(cal, probe)
    loop = Loop(plant, ctrl)
    stats = {}
    for speed in (0.1, 0.3):
        for sgn in (1.0, -1.0):
            start = loop.t
            amp = 0.25

            def ref(
                t: float,
                start: float = start,
                sgn: float = sgn,
                speed: float = speed,
                amp: float = amp,
            ) -> Any:
                pos = min(max(-sgn * amp + sgn * speed * (t - start), -amp), amp)
                vel = sgn * speed if abs(pos) < amp else 0.0
                return np.full(N, pos), np.full(N, vel)

            dur = 2 * amp / speed
            cmds, dels = [], []
            for k in range(round(dur / DT)):
                s = plant.sample()
                counts, valid = decode_words(s.as5040_word)
                r, v = ref(loop.t)
                out = ctrl.update(counts, valid, s.motor_counts, r, v, DT)
                plant.step(out.current_a, DT)
                loop.t += DT
                if 0.3 * dur / DT < k < 0.95 * dur / DT:
                    qm = s.motor_counts / cal.motor_counts_per_rad
                    cmds.append(out.tension_n)
                    dels.append(qm - out.angle_rad)
            stats[(speed, sgn)] = (np.mean(cmds, axis=0), np.mean(dels, axis=0))
    f_pos = {sp: stats[(sp, 1.0)][0] for sp in (0.1, 0.3)}
    f_neg = {sp: -stats[(sp, -1.0)][0] for sp in (0.1, 0.3)}
    b_pos = np.maximum((f_pos[0.3] - f_pos[0.1]) / 0.2, 0.0)
    b_neg = np.maximum((f_neg[0.3] - f_neg[0.1]) / 0.2, 0.0)
    cal.viscous_pos_n_s_per_rad[:] = b_pos
    cal.viscous_neg_n_s_per_rad[:] = b_neg
    cal.coulomb_pos_n[:] = np.maximum(f_pos[0.1] - 0.1 * b_pos, 0.0)
    cal.coulomb_neg_n[:] = np.maximum(f_neg[0.1] - 0.1 * b_neg, 0.0)
    d_pos = stats[(0.1, 1.0)][1]
    d_neg = stats[(0.1, -1.0)][1]
    k_loop = 2.0 * params.cable_stiffness.mean() * params.joint_radius.mean()  # nominal N/rad
    stretch = (cal.coulomb_pos_n + cal.coulomb_neg_n) / k_loop
    cal.backlash_rad[:] = np.maximum(d_pos - d_neg - stretch, 0.0)
    centre = 0.5 * (d_pos + d_neg) - 0.5 * (cal.coulomb_pos_n - cal.coulomb_neg_n) / k_loop
    cal.motor_zero_counts[:] = centre * cal.motor_counts_per_rad
    return cal.validated()


def sine_ref(t: float) -> tuple[FloatArray, FloatArray]:
    w = 2 * np.pi * 0.5
    return np.full(N, 0.3 * np.sin(w * t)), np.full(N, 0.3 * w * np.cos(w * t))


def step_figures(ts: FloatArray, q: FloatArray, dt: float = DT, per_axis: bool = False
                 ) -> dict[str, Any]:
    """Settling to +-1 count (worst and median axis), overshoot, hunting over 2 s after
    (samples ``dt`` apart); ``per_axis``: also each axis' settling (ms, None: unsettled),
    overshoot, hunting and final true error (counts), as lists ``<figure>_axes``."""
    band = RAD_PER_COUNT
    hold = round(2.0 / dt)
    outside = np.abs(q - 0.2) > band
    last_out = np.where(outside.any(axis=0), outside.shape[0] - np.argmax(outside[::-1], axis=0), 0)
    settle_ms = (last_out) * dt * 1000.0
    overshoot = np.max((q - 0.2) / 0.2, axis=0) * 100.0
    idx = np.minimum(last_out, len(ts) - hold)
    hunt = np.array([np.ptp(q[i : i + hold, a]) / RAD_PER_COUNT for a, i in enumerate(idx)])
    settled = last_out <= len(ts) - hold
    axes: dict[str, Any] = {} if not per_axis else {
        "step_settling_ms_axes": [round(float(m), 1) if ok else None
                                  for m, ok in zip(settle_ms, settled, strict=True)],
        "step_overshoot_pct_axes": np.round(overshoot, 2).tolist(),
        "step_hunting_amplitude_counts_axes": np.round(hunt / 2.0, 3).tolist(),
        "step_final_error_counts_axes": np.round((q[-1] - 0.2) / band, 3).tolist(),
    }
    return axes | {
        "step_settling_ms": float(np.max(np.where(settled, settle_ms, np.inf))),
        "step_settling_ms_median": float(np.median(settle_ms)),
        "step_overshoot_pct": float(np.max(np.maximum(overshoot, 0.0))),
        "step_hunting_ptp_counts": float(np.max(hunt)),
        "step_hunting_amplitude_counts": float(np.max(hunt)) / 2.0,
        "step_unsettled_axes": int(np.sum(~settled)),
    }


def run_case(
    params: PlantParams, seed: int, config: ControllerConfig, cal: AxisCalibration, quick: bool
) -> dict[str, float]:
    """Sine and step figures for one controller on one plant."""
    # sinusoid: fade in over 0.5 s (no start-up transient), score two full periods
    plant = Plant(params, seed=seed)
    ctrl = AxisController(cal, config)
    loop = Loop(plant, ctrl)
    periods = 2 if quick else 3

    def sine(t: float) -> tuple[FloatArray, FloatArray]:
        return sine_ref(t)

    loop.run(sine, 2.0, record=False)  # settle into the periodic regime
    _, q, r = loop.run(sine, 2.0 * periods)
    err = (q - r) * DEG
    sine_rms = float(np.sqrt(np.mean(err**2)))
    sine_max = float(np.max(np.abs(err)))
    # step: start at rest at 0, step to 0.2 rad
    plant = Plant(params, seed=seed)
    ctrl = AxisController(cal, config)
    loop2 = Loop(plant, ctrl)
    zero = np.zeros(N)
    loop2.run(lambda t: (zero, zero), 0.5)
    tgt = np.full(N, 0.2)
    ts, q, _ = loop2.run(lambda t: (tgt, zero), 0.6 + 2.0)
    comp = np.array(loop.compute_ns + loop2.compute_ns) / 1000.0
    return {
        "sine_rms_deg": sine_rms,
        "sine_max_deg": sine_max,
        **step_figures(ts, q),
        "compute_p50_us": float(np.percentile(comp, 50)),
        "compute_p99_us": float(np.percentile(comp, 99)),
    }


async def run_case_wire(
    params: PlantParams, seed: int, config: ControllerConfig, cal: AxisCalibration, quick: bool,
    faults: str = "",
) -> dict[str, Any]:
    """``run_case`` through the wire: same references, same scoring (``faults``: the
    emulator's fault string, e.g. a link delay); plus, on the sine, the share of
    axis-cycles on the tension envelope and the command's spread."""
    periods = 2 if quick else 3
    loop = await WireLoop.open(seed, AxisController(cal, config), faults)
    try:
        await loop.run(sine_ref, 2.0, record=False)
        _, q, r = await loop.run(sine_ref, 2.0 * periods)
        comp = list(loop.compute_us())
    finally:
        await loop.close()
    err = (q - r) * DEG
    zero = np.zeros(N)
    tgt = np.full(N, 0.2)
    loop2 = await WireLoop.open(seed, AxisController(cal, config), faults)
    try:
        await loop2.run(lambda t: (zero, zero), 0.5)
        ts, q, _ = await loop2.run(lambda t: (tgt, zero), 0.6 + 2.0)
        comp += list(loop2.compute_us())
    finally:
        await loop2.close()
    sine_axes = {"sine_max_deg_axes": np.round(np.max(np.abs(err), axis=0), 3).tolist()}
    return (sine_axes if PER_AXIS else {}) | {
        "sine_rms_deg": float(np.sqrt(np.mean(err**2))),
        "sine_max_deg": float(np.max(np.abs(err))),
        **step_figures(ts, q, loop2.dt, PER_AXIS),
        "compute_p50_us": float(np.percentile(comp, 50)),
        "compute_p99_us": float(np.percentile(comp, 99)),
        **loop.envelope,
    }


DELAY_SWEEP_S = (0.0, 0.25e-3, 0.5e-3, 0.75e-3, 1.0e-3, 1.5e-3)
"""``--delay-sweep``: the link delays (s, on every frame both ways: ``faults=delay=S``)."""
DELAY_KEYS = ("sine_rms_deg", "sine_max_deg", "step_settling_ms", "step_overshoot_pct",
              "step_hunting_amplitude_counts", "step_unsettled_axes", "saturated_fraction",
              "tension_std_n", "sync_to_send_p50_us")


def run_delay(seeds: list[int], delays: list[float], quick: bool) -> dict[str, Any]:
    """Our law without and with the delay schedule (``control.delay``) under a link delay
    on every frame, per seed and delay: the in-run baseline of the delay work."""
    ours = ours_config()
    laws = {"no_schedule": replace(ours, delay=None), "ours": ours}
    out: dict[str, Any] = {}
    for seed in seeds:
        params = load_plant(PLANT_FILE, seed=seed)
        cal = identify(params, seed, ControllerConfig())
        out[str(seed)] = {
            f"{d * 1e3:g}ms": {
                name: {k: v for k, v in asyncio.run(run_case_wire(
                    params, seed, cfg, cal, quick, f"delay={d:g}" if d else "")).items()
                    if k in DELAY_KEYS}
                for name, cfg in laws.items()}
            for d in delays}
    return out


class _PyPID:
    """The same PID law over Python floats, one loop over the axes (speed baseline)."""

    def __init__(self, g: PIDGains) -> None:
        gb = g.broadcast(N)
        self.kp, self.ki, self.kd = gb.kp.tolist(), gb.ki.tolist(), gb.kd.tolist()  # type: ignore[union-attr]
        self.tf, self.tt = gb.tf.tolist(), gb.tt.tolist()  # type: ignore[union-attr]
        self.w, self.db = gb.vel_weight.tolist(), gb.i_deadband.tolist()  # type: ignore[union-attr]
        self.i = [0.0] * N
        self.vf = [0.0] * N
        self.yp = [0.0] * N

    def update(
        self,
        r: list[float],
        y: list[float],
        dt: float,
        v: list[float],
        ff: list[float],
        lo: list[float],
        hi: list[float],
    ) -> list[float]:
        out = [0.0] * N
        for k in range(N):
            a = self.tf[k] / (self.tf[k] + dt)
            vf = a * self.vf[k] + (1.0 - a) * (y[k] - self.yp[k]) / dt
            self.vf[k], self.yp[k] = vf, y[k]
            e = r[k] - y[k]
            us = self.kp[k] * e + self.kd[k] * (self.w[k] * v[k] - vf) + ff[k] + self.i[k]
            u = min(max(us, lo[k]), hi[k])
            di = self.ki[k] * e * dt if abs(e) > self.db[k] else 0.0
            self.i[k] = min(max(self.i[k] + di + dt / self.tt[k] * (u - us), lo[k]), hi[k])
            out[k] = u
        return out


def pid_speed(cycles: int = 20000) -> dict[str, float]:
    """p50 of one 24-axis PID update: numpy arrays vs a Python loop over floats."""
    g = DEFAULT_GAINS
    pid = PID(g, N)
    rng = np.random.default_rng(0)
    r, y, v = rng.normal(0, 0.1, N), rng.normal(0, 0.1, N), rng.normal(0, 0.1, N)
    ff, lo, hi = np.zeros(N), np.full(N, -5.0), np.full(N, 5.0)
    t_np = []
    for _ in range(cycles):
        t0 = time.perf_counter_ns()
        pid.update(r, y, DT, setpoint_vel=v, feedforward=ff, lo=lo, hi=hi)
        t_np.append(time.perf_counter_ns() - t0)
    py = _PyPID(g)
    rl, yl, vl, fl, ll, hl = (x.tolist() for x in (r, y, v, ff, lo, hi))
    t_py = []
    for _ in range(cycles):
        t0 = time.perf_counter_ns()
        py.update(rl, yl, DT, vl, fl, ll, hl)
        t_py.append(time.perf_counter_ns() - t0)
    return {
        "pid_numpy_p50_us": float(np.percentile(t_np, 50)) / 1e3,
        "pid_python_floats_p50_us": float(np.percentile(t_py, 50)) / 1e3,
    }


JITTER_FAULTS = "stall=0.001-0.003:0.05,sync_skip=0.01"
"""Timing faults of the jitter case: 1..3 ms host stalls on 5 % of SYNCs, 1 % skipped."""
JITTER_TARGETS = {"sine_rms_deg": 0.5, "safe_entries": 0, "board_faults": 0,
                  "cable_max_n": 10.0}
CURRENT_LAW = ControllerConfig(gains=DEFAULT_GAINS.with_(
    tf=DT / float(np.log(1.0 + DT / 0.002)), full_rate_dt=np.inf))
"""The law before the jitter work: no gain schedule, and its backward-Euler 2 ms filter
(identical at 1 kHz to the exact filter with this tf)."""


async def run_jitter_case(seed: int, config: ControllerConfig, cal: AxisCalibration,
                          counter_time: bool, seconds: float,
                          pacing: Pacing | None = None) -> dict[str, float]:
    """The sine under ``JITTER_FAULTS`` through the wire, scored on ground truth."""
    loop = await WireLoop.open(seed, AxisController(cal, config), JITTER_FAULTS, pacing)
    try:
        return await loop.run_jitter(sine_ref, seconds, 1.0, counter_time)
    finally:
        await loop.close()


def run_jitter(seeds: list[int], quick: bool) -> dict[str, Any]:
    """Current law (setpoint time: arrival; no rate change) against ours (SYNC-counter
    time, pacing) under the same timing faults, per seed."""
    out: dict[str, Any] = {}
    seconds = 4.0 if quick else 7.0
    for seed in seeds:
        params = load_plant(seed=seed)
        cal = identify(params, seed, ControllerConfig())
        current = asyncio.run(run_jitter_case(seed, CURRENT_LAW, cal, False, seconds,
                                              Pacing(PacingConfig(max_divider=1))))
        ours = asyncio.run(run_jitter_case(seed, ControllerConfig(), cal, True, seconds))
        out[str(seed)] = {"current": current, "ours": {
            k: {"value": v, "target": JITTER_TARGETS.get(k)} for k, v in ours.items()},
            "sine_rms_ratio_current_over_ours": current["sine_rms_deg"] / ours["sine_rms_deg"]}
    return out


STEP_HOLD_S = 1.0
"""``--slcan`` / ``--serial-rt``: the start pose held after the sine, before the step."""
STEP_RECORD_S = 0.6 + 2.0
"""... and the step recorded (the lockstep step's length: settling, then 2 s of hunting)."""


def hold_on_grid(index: NDArray[np.int64], q: FloatArray, n: int) -> FloatArray:
    """Samples taken at SYNC ``index`` (increasing, 0 first: the step's SYNC) held onto
    the SYNCs 1..n (each row the last sample at or before that SYNC): a real-time record,
    where SYNCs can be skipped, on the lockstep step's uniform grid for ``step_figures``."""
    return q[np.searchsorted(index, np.arange(1, n + 1), side="right") - 1]


STEP_MEAN_S = 0.06
"""The real-time step's second scoring: the measured angles' centred mean over ~60 ms."""


def centred_mean(q: FloatArray, n: int) -> FloatArray:
    """Each row the mean of the ``n`` rows centred on it (``n`` odd; the ends repeated):
    the encoders' count flicker averaged out, with no lag."""
    h = n // 2
    padded = np.concatenate([np.repeat(q[:1], h, axis=0), q, np.repeat(q[-1:], h, axis=0)])
    c = np.cumsum(np.concatenate([np.zeros((1, q.shape[1])), padded]), axis=0)
    return (c[n:] - c[:-n]) / n


STEP_TRUTH_POLL_S = 0.004
"""``--slcan`` / ``--serial-rt``: the step scored on the plant's truth too, asked for this
often (``truth`` over the emulator's control socket, from a process of its own)."""

#: the truth poller: waits for a line on stdin, then asks for ``truth`` every period until
#: stdin closes; prints one JSON list of [sent, answered (monotonic s), module t, angles]
TRUTH_POLL = """
import json, sys, threading, time
from hil_mock.control import ControlClient
path, period = sys.argv[1], float(sys.argv[2])
sys.stdin.readline()
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
rows, next_t = [], time.monotonic()
with ControlClient(path) as client:
    while not done.is_set():
        sent = time.monotonic()
        answer = client.request("truth")
        rows.append((sent, time.monotonic(), answer["t"], answer["joint_angle_rad"]))
        next_t += period
        done.wait(max(next_t - time.monotonic(), 0.0))
json.dump(rows, sys.stdout)
"""


def _poller_priority() -> None:
    """The truth poller's scheduling (in the child, before exec): SCHED_OTHER whatever the
    bench has, nice -10 where allowed (a loaded machine's hogs delayed answers by 60 ms)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, -10)


def truth_rows(poller: subprocess.Popen[str]) -> list[Any]:
    """The truth poller's answers (its stdin closed: it stops); none if it does not end."""
    try:
        out = poller.communicate(timeout=30)[0]
    except subprocess.TimeoutExpired:
        poller.kill()
        poller.communicate()
        return []
    rows: list[Any] = json.loads(out or "[]")
    return rows


def truth_on_grid(rows: list[Any], t_first: float, period: float, n: int
                  ) -> tuple[FloatArray, FloatArray]:
    """The poller's true angles (``TRUTH_POLL``) held onto the SYNCs ``t_first + k period``,
    k = 1..n (host monotonic s), and the gaps between the answers over them (s). The module's
    clock is put on the host's by the answer with the shortest round trip (the module's
    time of an answer lies between its sending and its arrival)."""
    sent, got, t_mod = (np.array([r[i] for r in rows]) for i in range(3))
    best = int(np.argmin(got - sent))
    t_host = t_mod + 0.5 * (sent[best] + got[best]) - t_mod[best]
    q = np.array([r[3] for r in rows])
    grid = t_first + np.arange(1, n + 1) * period
    at = np.searchsorted(t_host, grid, side="right") - 1
    if at[0] < 0:
        raise RuntimeError("the truth poller started after the step")
    return q[at], np.diff(t_host[at[0]:at[-1] + 2])


async def run_slcan_case(seed: int, cal: AxisCalibration, seconds: float, realtime: bool,
                         link: str = "slcan", config: ControllerConfig | None = None
                         ) -> dict[str, Any]:
    """The sine, then the step, in real time over ``fo emulate --slcan`` (``link="serial"``:
    ``--serial``, the pty serial bridge) in its own process: over the sine the rate run,
    lateness, host latency, the tracking error the joint encoders measure, the share of
    axis-cycles on the tension envelope and the schedule's measured delay
    (``control.delay``); then the start pose held ``STEP_HOLD_S`` and the 0.2 rad step
    scored by ``step_figures`` on what the joint encoders measure at each SYNC."""
    from fo_firmware_host.emulated import emulator_process
    from fo_firmware_host.realtime import RealtimeRequest, apply_realtime

    grant = apply_realtime(RealtimeRequest.full()) if realtime else None
    zero, pose = np.zeros(N), np.full(N, 0.2)
    sine_end = seconds + 2.0  # 2 s to settle into the periodic regime, then scored
    step_at = sine_end + STEP_HOLD_S
    control = f"/tmp/fo-bench-control-{os.getpid()}.sock"
    root = str(Path(__file__).resolve().parent.parent)
    poller: subprocess.Popen[str] | None = None
    with emulator_process(seed, link=link, sync_hz=SYNC_HZ, realtime=realtime,
                          extra=("--control", control)) as url:
        session = await ModuleSession.open(url, boards=range(1, 7), sync_hz=SYNC_HZ,
                                           connect_timeout=3.0)
        period = session.sync_period or 1.0 / SYNC_HZ
        step_n = round(STEP_RECORD_S / period)
        ctrl = AxisController(cal, config or ours_config())
        loop = ControlLoop(session, ctrl)
        try:
            # the truth poller (own process, idle until the hold): not real-time (SCHED_OTHER,
            # nice -10 where allowed), so that it cannot hold up the loop or the emulator
            poller = subprocess.Popen(
                [sys.executable, "-c", TRUTH_POLL, control, f"{STEP_TRUTH_POLL_S:g}"],
                cwd=root, env={**os.environ, "PYTHONPATH": root}, text=True,
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, preexec_fn=_poller_priority)
            await loop.start()
            t0: float | None = None
            tau = 0.0  # the last SYNC's time since the first
            errs: list[FloatArray] = []
            tension: list[FloatArray] = []
            ticks = late = sat = 0
            wall0 = time.perf_counter()

            def sine_end_figures() -> tuple[float, dict[str, Any], int]:
                """The sine's wall time, the link's figures and the skipped SYNCs."""
                return (time.perf_counter() - wall0, session.stats.as_dict(),
                        loop.stats.skipped_syncs)

            at_sine_end: tuple[float, dict[str, Any], int] | None = None
            t_step: float | None = None  # the step's SYNC (its first reference)
            step_index: list[int] = []
            step_q: list[FloatArray] = []
            stopped = None
            while True:
                stepping = tau >= step_at
                r, v = sine_ref(tau) if tau < sine_end else (pose if stepping else zero, zero)
                try:
                    tick = await loop.tick(r, v)
                except FOError as exc:  # a real-time run can lose the module: report it
                    stopped = str(exc)
                    break
                if tick.safe:
                    faults = {n: sorted(b.name or "" for b in bits)
                              for n, bits in tick.board_faults.items()}
                    stopped = (f"the loop went safe at t={tick.t - (t0 or tick.t):.3f} s "
                               f"(board faults {faults}, loop: {loop.fault})")
                    break
                t0 = tick.t if t0 is None else t0
                tau = tick.t - t0
                if stepping:  # this SYNC's measured angles (taken before its commands)
                    t_step = tick.t if t_step is None else t_step
                    step_index.append(round((tick.t - t_step) / period))
                    step_q.append(tick.measured_rad.copy())
                    if step_index[-1] >= step_n:
                        break
                    continue
                if tau >= sine_end:  # the start pose held
                    if at_sine_end is None:
                        at_sine_end = sine_end_figures()
                        assert poller.stdin is not None
                        poller.stdin.write("go\n")  # polls from the hold on
                        poller.stdin.flush()
                    continue
                if tau < 2.0:  # settle into the periodic regime
                    wall0 = time.perf_counter()
                    continue
                ticks += 1
                late += tick.late
                # the measured angle of this SYNC against the setpoint at its time
                errs.append(tick.measured_rad - sine_ref(tau)[0])
                sat += np.count_nonzero(tick.status & _SATURATED)
                tension.append(tick.tension_n)
            wall, stats, skipped = at_sine_end or sine_end_figures()  # or stopped in it
        finally:
            with contextlib.suppress(FOError):  # the boards' watchdogs stop the rest
                await loop.stop()
            await session.close()
            rows = [] if poller is None else truth_rows(poller)
    err = np.array(errs) * DEG if errs else np.full(1, np.nan)
    lat = stats["feedback_to_command"]
    step: dict[str, Any] = {}
    if step_index and step_index[-1] >= step_n:
        index = np.array(step_index)
        q = hold_on_grid(index, np.array(step_q), step_n)
        ts = np.arange(1, step_n + 1) * period
        mean_n = 2 * round(STEP_MEAN_S / period / 2) + 1
        step = step_figures(ts, q, period) | {
            # SYNCs of the record without a sample of their own (skipped, or paced out)
            "step_held_syncs": step_n - int(np.count_nonzero(index[1:] <= step_n)),
            f"step_on_{mean_n}_sync_mean": step_figures(ts, centred_mean(q, mean_n), period)}
        if rows and t_step is not None:  # the plant's truth, at the SYNCs as in lockstep
            truth, gap = truth_on_grid(rows, t_step, period, step_n)
            step["step_on_truth"] = step_figures(ts, truth, period) | {
                "truth_answers": len(rows), "truth_gap_max_ms": float(gap.max()) * 1e3,
                "truth_gaps_over_10_ms": int(np.count_nonzero(gap > 0.01))}
    return {
        "link": f"fo emulate --{link} (own process)", "law": law_name(ctrl.config),
        "sync_hz": SYNC_HZ, "loop_hz": ticks / wall, "wall_s": wall,
        "late_fraction": late / max(ticks, 1),
        "skipped_syncs": skipped, "safe_entries": loop.stats.safe_entries,
        "latency_p50_us": lat["p50_us"], "latency_p99_us": lat["p99_us"],
        "measured_rms_deg": float(np.sqrt(np.mean(err**2))),
        "measured_max_deg": float(np.max(np.abs(err))),
        "saturated_fraction": sat / max(ticks * N, 1),
        "tension_std_n": float(np.mean(np.std(tension, axis=0))) if tension else None,
        "delay_estimate_us": None if ctrl.delay is None else ctrl.delay.delay_s * 1e6,
        "round_trip_us": None if ctrl.delay is None else ctrl.delay.round_trip_s * 1e6,
        "delay_factor": None if ctrl.delay is None else ctrl.delay.factor,
        # the step as the joint encoders measure it (a count's quantisation): {} if stopped
        **step,
        "realtime_granted": None if grant is None else grant.granted,
        "stopped": stopped,
    }


@dataclass
class Result:
    seed: int
    plain: dict[str, Any]
    ours: dict[str, Any]


def law_name(config: ControllerConfig) -> str:
    """How the real-time figures name a law."""
    return "no_schedule" if config.delay is None else "ours"


def ours_config() -> ControllerConfig:
    """Our law for the bench's link: the classic CAN one on ``--link classic`` (the board
    loop); ``--law classic-host`` the host-side classic law before it, on any link (on
    ``--link serial``: without classic CAN's transport delay; so is ``--law classic``
    there, the board loop being classic CAN's)."""
    board_loop = LINK == "classic" and LAW in ("auto", "classic")
    host = LAW == "classic-host" or (LAW == "classic" and not board_loop)
    config = ControllerConfig.classic() if board_loop else \
        ControllerConfig.classic_host() if host else ControllerConfig()
    if GAINS is None:
        return config
    kp, kd, ki = GAINS
    return replace(config, gains=config.gains.with_(kp=kp, kd=kd, ki=ki))


def run(seeds: list[int], quick: bool, direct: bool = False) -> list[Result]:
    results = []
    ours_cfg = ours_config()
    plain_cfg = ControllerConfig.plain(ours_cfg.gains)
    for seed in seeds:
        params = load_plant(PLANT_FILE, seed=seed)
        cal = identify(params, seed, ControllerConfig())  # the calibration run, any link
        plain_cal = base_calibration(params)
        if direct:
            plain = run_case(params, seed, plain_cfg, plain_cal, quick)
            ours = run_case(params, seed, ours_cfg, cal, quick)
        else:
            plain = asyncio.run(run_case_wire(params, seed, plain_cfg, plain_cal, quick))
            ours = asyncio.run(run_case_wire(params, seed, ours_cfg, cal, quick))
        results.append(Result(seed, plain, ours))
    return results


def _print_realtime(out: dict[str, Any], title: str, as_json: bool) -> None:
    """A real-time run's figures: JSON, or one line per figure (a nested dict indented)."""
    if as_json:
        print(strict_json.dumps(out, indent=1))
        return
    print(f"control bench, {title}")

    def lines(d: dict[str, Any], indent: str) -> None:
        for k, v in d.items():
            if isinstance(v, dict):
                print(f"{indent}{k}")
                lines(v, indent + "  ")
            else:
                print(f"{indent}{k:24s} {v}")

    lines(out, "  ")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--seed", type=int, help="one seed (instead of --seeds)")
    ap.add_argument("--plant", metavar="FILE", help="plant file (TOML) for the emulator")
    ap.add_argument("--quick", action="store_true", help="shorter sine run")
    ap.add_argument("--pid-only", action="store_true", help="only time numpy vs Python PID")
    ap.add_argument("--direct", action="store_true",
                    help="couple the controller directly to the plant (no wire, no firmware)")
    ap.add_argument("--jitter", action="store_true",
                    help=f"only the jitter case: the sine under faults {JITTER_FAULTS}")
    ap.add_argument("--link", choices=("serial", "classic"), default="serial",
                    help="the emulated module's link through the wire (default serial)")
    ap.add_argument("--law", choices=("auto", "default", "classic", "classic-host"),
                    default="auto",
                    help="our law: auto (classic CAN's board loop on --link classic), "
                         "default, classic, classic-host (the host-side classic law)")
    ap.add_argument("--sync-hz", type=float,
                    help=f"SYNC rate (default 1000; {CLASSIC_SYNC_HZ:.4g} on classic CAN)")
    ap.add_argument("--slcan", action="store_true",
                    help="only the sine and the step in real time over `fo emulate --slcan` "
                    "(classic CAN)")
    ap.add_argument("--serial-rt", action="store_true",
                    help="only the sine and the step in real time over `fo emulate --serial` "
                    "(pty), our "
                    "law without and with the delay schedule")
    ap.add_argument("--per-axis", action="store_true",
                    help="through the wire: each axis' sine max and step figures too")
    ap.add_argument("--board-delay", type=float, nargs=6, metavar="MS",
                    help="--link serial: board n's commands land MS_n ms after the SYNC "
                    "they answer (a bus's per-board schedule without its layout)")
    ap.add_argument("--gains", type=float, nargs=3, metavar=("KP", "KD", "KI"),
                    help="our law's kp, kd and ki replaced (the rest of the law as it is)")
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="--slcan, --serial-rt: scored seconds")
    ap.add_argument("--realtime", action="store_true",
                    help="--slcan: SCHED_FIFO for the bench and the emulator where granted")
    ap.add_argument("--delay-sweep", action="store_true",
                    help="only our law without/with the delay schedule under link delays "
                    f"{', '.join(f'{d * 1e3:g}' for d in DELAY_SWEEP_S)} ms")
    ap.add_argument("--link-delay", type=float, nargs="+", metavar="S",
                    help="the same at these link delays (s, every frame both ways)")
    args = ap.parse_args(argv)
    global PLANT_FILE, LINK, SYNC_HZ, LAW, PER_AXIS, BOARD_DELAY_S, GAINS
    PLANT_FILE = args.plant
    GAINS = None if args.gains is None else tuple(args.gains)
    if args.board_delay is not None:
        if args.slcan or args.link != "serial" or args.direct:
            ap.error("--board-delay is for the lockstep serial link (--link serial)")
        BOARD_DELAY_S = tuple(ms * 1e-3 for ms in args.board_delay)
    PER_AXIS = args.per_axis
    LINK = "classic" if args.slcan else args.link
    LAW = args.law
    SYNC_HZ = args.sync_hz or (CLASSIC_SYNC_HZ if LINK == "classic" else 1000.0)
    seeds = [args.seed] if args.seed is not None else args.seeds
    rate: dict[str, Any] = {"link": LINK, "sync_hz": SYNC_HZ, "law": LAW}
    if BOARD_DELAY_S is not None:
        rate["board_delay_ms"] = args.board_delay
    if GAINS is not None:
        rate["gains_kp_kd_ki"] = args.gains
    if LINK == "classic":  # the rate against what the bus can carry for 24 axes
        limit = budget_rows()[1][3]
        rate |= {"classic_limit_hz": limit, "rate_ratio_to_limit": SYNC_HZ / limit}
        if ours_config().board_loop:  # the P and D terms' rate: the boards' physics tick
            rate["board_loop_hz"] = 1.0 / ModuleConfig().physics_dt
    if args.serial_rt:
        seed = seeds[0]
        params = load_plant(PLANT_FILE, seed=seed)
        cal = identify(params, seed, ControllerConfig())
        ours = ours_config()
        figs = {law_name(c): asyncio.run(run_slcan_case(
            seed, cal, args.seconds, args.realtime, "serial", c))
            for c in (replace(ours, delay=None), ours)}
        _print_realtime({**rate, "seed": seed, "load_avg": os.getloadavg(), "laws": figs},
                        f"real time over the pty serial link: seed {seed}", args.json)
        return 0
    if args.slcan:
        seed = seeds[0]
        params = load_plant(PLANT_FILE, seed=seed)
        cal = identify(params, seed, ControllerConfig())
        fig = asyncio.run(run_slcan_case(seed, cal, args.seconds, args.realtime))
        _print_realtime({**rate, "seed": seed, "load_avg": os.getloadavg(), **fig,
                         "loop_ratio_to_sync": fig["loop_hz"] / SYNC_HZ},
                        f"real time over slcan: seed {seed}, SYNC {SYNC_HZ:.1f} Hz", args.json)
        return 0
    if args.delay_sweep or args.link_delay:
        t0 = time.perf_counter()
        sweep = run_delay(seeds, args.link_delay or list(DELAY_SWEEP_S), args.quick)
        wall = time.perf_counter() - t0
        if args.json:
            print(strict_json.dumps({"mode": "through the wire (emu:// lockstep), link delay",
                                     **rate, "wall_s": round(wall, 1), "targets": TARGETS,
                                     "load_avg": os.getloadavg(), "seeds": sweep}, indent=1))
            return 0
        print(f"control bench, link delay sweep on {LINK}, {wall:.0f} s wall")
        for seed, rows in sweep.items():
            print(f"\nseed {seed}  (per delay: no schedule / ours)")
            print("  " + f"{'delay':>6s} " + " ".join(f"{k[:13]:>13s}" for k in DELAY_KEYS))
            for d, laws in rows.items():
                for name, fig in laws.items():
                    print(f"  {d if name == 'ours' else '':>6s} "
                          + " ".join(f"{fig[k]:13.3f}" for k in DELAY_KEYS) + f"  {name}")
        return 0
    if args.jitter:
        t0 = time.perf_counter()
        jit = run_jitter(seeds, args.quick)
        wall = time.perf_counter() - t0
        if args.json:
            print(strict_json.dumps({"mode": "through the wire (emu:// lockstep), timing faults",
                              "faults": JITTER_FAULTS, "wall_s": round(wall, 1),
                              "targets": JITTER_TARGETS, "seeds": jit}, indent=1))
            return 0
        print(f"control bench, jitter case: faults {JITTER_FAULTS}, {wall:.0f} s wall")
        for seed, r in jit.items():
            print(f"\nseed {seed}")
            print(f"  {'figure':22s} {'current law':>12s} {'ours':>12s}   target")
            for k, cur in r["current"].items():
                v, t = r["ours"][k]["value"], r["ours"][k]["target"]
                ok = "" if t is None else ("ok" if v <= t else "MISSED")
                print(f"  {k:22s} {cur:12.3f} {v:12.3f}   {'' if t is None else t:<8} {ok}")
            print(f"  {'rms ratio current/ours':22s} {r['sine_rms_ratio_current_over_ours']:25.2f}")
        return 0
    speed = pid_speed()
    if args.pid_only:
        print(
            strict_json.dumps(speed) if args.json
            else "\n".join(f"{k}: {v:.1f}" for k, v in speed.items())
        )
        return 0
    t0 = time.perf_counter()
    results = run(seeds, args.quick, args.direct)
    wall = time.perf_counter() - t0
    mode = "direct to hil_mock.plant" if args.direct else "through the wire (emu:// lockstep)"
    if args.json:
        out: dict[str, Any] = {"mode": mode, "wall_s": round(wall, 1), "dt_s": 1.0 / SYNC_HZ,
                               "n_axes": N, **rate, "targets": TARGETS, **speed, "seeds": {}}
        for r in results:
            ratio = r.plain["sine_rms_deg"] / max(r.ours["sine_rms_deg"], 1e-12)
            out["seeds"][str(r.seed)] = {
                "plain": r.plain,
                "ours": {
                    **{k: {"value": v, "target": TARGETS.get(k)} for k, v in r.ours.items()},
                    "sine_rms_ratio_plain_over_ours": {
                        "value": ratio,
                        "target": TARGETS["sine_rms_ratio_plain_over_ours"],
                    },
                },
            }
        print(strict_json.dumps(out, indent=1))
        return 0
    keys = [k for k, v in results[0].ours.items() if not isinstance(v, list)]
    ratio = f" ({rate['rate_ratio_to_limit']:.2f} of the bus limit " \
        f"{rate['classic_limit_hz']:.0f} Hz)" if LINK == "classic" else ""
    board = f", board loop {rate['board_loop_hz']:.0f} Hz" if "board_loop_hz" in rate else ""
    print(f"control bench: lockstep {SYNC_HZ:.1f} Hz{ratio}{board} on {LINK}, {N} axes, "
          f"{mode}, {wall:.0f} s wall")
    print("PID update alone, p50: " + ", ".join(f"{k} {v:.1f}" for k, v in speed.items()))
    for r in results:
        print(f"\nseed {r.seed}")
        print(f"  {'figure':28s} {'plain PID':>12s} {'ours':>12s}   target")
        for k in keys:
            t = TARGETS.get(k)
            ok = "" if t is None else ("ok" if r.ours[k] <= t else "MISSED")
            ts = "" if t is None else f"<= {t:g}"
            print(f"  {k:28s} {r.plain[k]:12.3f} {r.ours[k]:12.3f}   {ts:10s} {ok}")
        ratio = r.plain["sine_rms_deg"] / max(r.ours["sine_rms_deg"], 1e-12)
        ok = "ok" if ratio >= 3.0 else "MISSED"
        print(f"  {'sine rms ratio plain/ours':28s} {'':12s} {ratio:12.2f}   >= 3       {ok}")
        for k, v in r.ours.items():
            if isinstance(v, list):  # --per-axis: ours, axis 0 first
                print(f"  {k}: " + " ".join("-" if x is None else f"{x:g}" for x in v))
    return 0


if __name__ == "__main__":
    sys.exit(main())
