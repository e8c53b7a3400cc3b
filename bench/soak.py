"""Soak: the daemon driving the emulated module in real time over a pty serial link at 1 kHz.

Setup: ``fo emulate --serial --json --seed S`` in its own process (real time,
SYNC at 1 kHz, COBS/CRC framing over a pseudo-terminal), the daemon in this
process (shipped calibration and table, telemetry on, live shape at 25 Hz),
enabled and playing the table's shapes in a loop (``play``, 0.5 s dwell) for
``--seconds`` (default 600 = 10 minutes). ``--link can``: classic CAN at 1 Mbit/s
instead, behind an SLCAN adapter on a pty (``fo emulate --slcan``, SYNC at
``CLASSIC_SYNC_HZ`` = 333.3 Hz; the daemon opens ``can://slcan/dev/pts/N`` with its
classic board loop, as ``fo demo --link can`` does); the figures are the same, per
cycle of that SYNC rate. Figures:

- cycles run vs SYNCs expected; **missed** (SYNCs the loop skipped) and **late**
  cycles (commands out after the next SYNC), as a fraction of the cycles;
  target: missed + late <= 0.1 %;
- no fault: the daemon must still be enabled at the end (and its reason);
- loop CPU: the daemon process's CPU time over the run (loop + API; the live-shape
  worker and the telemetry writer are processes, the writer's CPU is
  ``telemetry_writer_cpu_per_cycle_us``), per cycle
  and as a share of one core; the loop's own compute per tick (p50/p99) and
  host latency (last feedback -> commands sent, p50/p99); the emulator's CPU;
- achieved loop rate as a ratio to the SYNC rate (``loop_rate_ratio_to_sync``; 1 kHz on
  serial, where the USB serial budget, docs/protocol.md, allows > 1 kHz for ~300 bytes
  each way);
- telemetry: records written vs cycles, dropped;
- where the daemon's CPU goes (``cpu_breakdown_us_per_cycle``, us per law cycle):
  the daemon cycle's parts (``daemon.sections``: intents, motion/player,
  supervise, telemetry record, API publish, live shape, API turn), the law
  (loop compute p50), the session pump and event loop (the main thread's CPU
  beyond those) and the other threads (executors, the tap's writer).

Per tick while playing (``ticks``): the loop's ticks are logged (SYNC index from the
tick's SYNC time, late, host latency, whether a board's heartbeat came in since the tick
before) and summed up by the SYNC's phase against the boards' 100 ms heartbeats (they
boot together, so their heartbeats share one SYNC phase in 100 ms): ``heartbeat_ticks`` gives the
late ticks at that phase and the next (where a heartbeat's frames are read), their
share of all late ticks, and the host latency there against the other ticks.

Baseline in the same run: the first ``--baseline`` seconds idle (motors off,
the same loop), so the ratio of CPU per cycle playing/idle is printed.

``--hog`` runs a CPU-bound process at normal priority for the whole soak (a
stand-in for the VR program on the lab PC); ``--realtime`` asks for the
real-time set-up (SCHED_FIFO, memory locked, GC out of the cycle, the other
threads at SCHED_FIFO 1) for the daemon's loop and for the emulator, one priority above
the loop, both placed by :func:`fo_firmware_host.realtime.placement`: the emulator on the
first CPU, the daemon's loop on the last, the daemon's helper processes (live shape,
telemetry writer) off the loop's CPU, the hog free to float (``--no-pin``: everything
floats). Without ``--realtime`` they float unless ``--pin`` places them so (no privilege
needed; it measured worse than floating, docs/daemon.md "Placement without privilege").
The JSON says what was granted (``realtime_granted``, ``realtime_grant``, ``placement``).
Without ``--realtime`` the emulator (the hardware's stand-in) runs like the daemon: normal
scheduling, beside the hog; ``emulator_sync_write_late`` (its ``--stats``: how late it handed each
SYNC's frames to the pty) tells its own share of the misses from the host's;
``--emulator-realtime`` gives the emulator alone SCHED_FIFO (root), as a real module keeps
its own time whatever the lab PC runs, while the daemon and the kernel's tty workers keep
what a normal user has: the daemon's figures without the stand-in's lateness in them.
``late_and_skipped`` takes the loop's counts apart (:func:`skip_figures`: a tick that
skipped SYNCs is counted late too, however soon its commands went out). A fault
latched in the idle baseline is ``fault_before_enable`` (``fault_after_s`` is then None).
Targets (10-minute soak with ``--hog``): missed + late <= 0.1 % with ``--realtime``,
<= 1 % without; no fault either way.

Without ``--realtime`` the daemon and the emulator ask for what a normal user may have,
their default (:meth:`~fo_firmware_host.realtime.RealtimeRequest.unprivileged`: the
200 us GIL switch interval, a 100 us fair-scheduler slice; the daemon's GC guard);
``--no-user-tuning`` leaves both at the system's defaults (the GC guard stays), the
comparison; the JSON's ``user_tuning`` and ``realtime_grant`` say which ran.

``--trace DIR`` (root: the kernel's tracing) records a kernel trace of the run into DIR with
every playing tick, and classifies the late ticks and the top 1 % of host latencies by cause
(:mod:`bench.soak_trace`; ``tail_causes`` in the JSON). Keep such a run under a minute: the
trace keeps the newest ~50 s.

    python bench/soak.py [--json] [--seconds 600] [--seed 1] [--link serial|can] [--hog]
                         [--realtime | --emulator-realtime] [--no-pin | --pin]
                         [--no-user-tuning] [--trace DIR]
                         [--cpu-latency-us US]

The machine this runs on may be shared: the figures say how loaded it was
(``loadavg``), and how fast it was before and after (``machine_speed_us``:
:func:`bench.machine.speed_us`; this VM's speed drifts ~2x within minutes).
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import asyncio
import contextlib
import json
import os
import resource
import subprocess
import tempfile
import threading
import time
from typing import Any

import numpy as np

from bench._report import emit, load_row, parser, verdict
from bench.machine import speed_us, start_hog
from bench.soak_trace import Ftrace, analyse
from fo_firmware_host.daemon import api
from fo_firmware_host.daemon.server import ClientInfo
from fo_firmware_host.daemon.service import Daemon
from fo_firmware_host.daemon.state import State
from fo_firmware_host.emulated import daemon_config, fo_command, start_emulator, stop_process
from fo_firmware_host.realtime import Placement, RealtimeRequest, placement
from fo_firmware_host.strict_json import dumps
from protocol.errors import FOError

CLIENT = ClientInfo(1, "bench", "bench")
TARGET_REALTIME = 0.001
TARGET_NORMAL = 0.01
TARGET_COMPUTE_P50_US = 100.0
TARGET_LATENCY_P99_US = 300.0
HEARTBEAT_S = 0.1
"""The boards' heartbeat period (``heartbeat_period_ms``' default)."""
LINKS = {"serial": "serial", "can": "slcan"}
"""``--link``: the emulator's (``fo emulate --serial`` / ``--slcan``)."""


def _emulator_realtime(pid: int, flags: list[str] | None, place: Placement) -> str:
    """How the emulator got its real-time scheduling: its own ``flags``, or set here from
    outside.

    An emulator without ``--realtime`` (older tree: ``flags`` None) gets SCHED_FIFO for its
    main thread from this process (it blocks on a timerfd between wakeups).
    """
    if flags is not None:
        return "fo emulate " + " ".join(flags)
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(place.emulator_priority))
    except OSError as exc:
        return f"refused: {exc.strerror}"
    return f"SCHED_FIFO {place.emulator_priority} set by the bench"


def _emulator_has_realtime() -> bool:
    """True when this tree's `fo emulate` takes --realtime (an older one does not)."""
    out = subprocess.run(fo_command("emulate", "--help"), capture_output=True, text=True,
                         timeout=60, check=False)
    return "--realtime" in out.stdout


def _emulator_stats(log: Path) -> dict[str, Any] | None:
    """What ``fo emulate --stats`` printed at exit (its last stderr line), or None."""
    try:
        lines = log.read_text().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if line.startswith('{"stats"'):
            try:
                return dict(json.loads(line)["stats"])
            except (ValueError, KeyError, TypeError):
                return None
    return None


def _tasks(pid: int) -> list[int]:
    """The thread ids of process ``pid``."""
    return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _proc_cpu_s(pid: int, task: int | None = None) -> float | None:
    """CPU time of process ``pid`` (or of its thread ``task``) from /proc, s."""
    path = f"/proc/{pid}/stat" if task is None else f"/proc/{pid}/task/{task}/stat"
    try:
        fields = Path(path).read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _main_thread_cpu_s() -> float:
    """This process's main thread (the event loop: session, loop, API, telemetry records)."""
    return _proc_cpu_s(os.getpid(), os.getpid()) or 0.0


class PlaySamples:
    """The loop's compute and host-latency samples over the whole playing time.

    The status reply summarises the newest 2048 ticks only: after a fault those are
    safe-state ticks (no law: ~1/3 of its compute), which once made the compute of a
    faulted run look 3x faster. Polled every few hundred ms (the loop's rings hold
    65536), compute is kept only where the law ran (enabled and not in the safe state
    at both ends of the poll interval), latency over every playing tick.
    """

    def __init__(self, loop: Any) -> None:
        self.law: list[np.ndarray] = []
        self.safe: list[np.ndarray] = []
        self.latency: list[np.ndarray] = []
        self._follow(loop)

    def _follow(self, loop: Any) -> None:
        self._loop = loop
        self._compute_n = loop.stats.compute.count
        self._latency_n = loop.stats.latency.count
        self._law_ran = False

    @staticmethod
    def _since(hist: Any, start: int) -> np.ndarray:
        data = hist.samples()  # the ring: sample i sits at i % its length
        return data[np.arange(start, hist.count) % max(len(data), 1)].copy()

    def poll(self, loop: Any, law_runs: bool) -> None:
        """Take the samples since the last poll; ``law_runs``: enabled, not safe, now."""
        if loop is not self._loop:  # the link dropped and a new loop began: follow it
            self._follow(loop)
            return
        stats = loop.stats
        compute = self._since(stats.compute, self._compute_n)
        (self.law if law_runs and self._law_ran else self.safe).append(compute)
        self.latency.append(self._since(stats.latency, self._latency_n))
        self._compute_n, self._latency_n = stats.compute.count, stats.latency.count
        self._law_ran = law_runs

    @staticmethod
    def summary(parts: list[np.ndarray]) -> dict[str, Any]:
        """count and p50 / p99 / p99.9 / max in us."""
        data = np.concatenate(parts) if parts else np.zeros(0)
        if not len(data):
            return {"count": 0}
        p50, p99, p999 = np.percentile(data, [50, 99, 99.9]) * 1e6
        return {"count": len(data), "p50_us": round(float(p50), 1),
                "p99_us": round(float(p99), 1), "p99_9_us": round(float(p999), 1),
                "max_us": round(float(data.max()) * 1e6, 1)}

    def figures(self) -> dict[str, Any]:
        return {"compute_law": self.summary(self.law), "compute_safe": self.summary(self.safe),
                "latency": self.summary(self.latency)}


class TickLog:
    """Every tick of one loop while playing: SYNC time, late, host latency, and the first
    board's heartbeat uptime after it (it changes on the tick that read a heartbeat).
    Installed around the loop's ``tick`` (the daemon looks it up on each cycle)."""

    def __init__(self, loop: Any, capacity: int) -> None:
        self.t = np.zeros(capacity)
        self.late = np.zeros(capacity, dtype=bool)
        self.latency = np.full(capacity, np.nan)
        self.uptime = np.zeros(capacity, dtype=np.int64)
        self.end = np.zeros(capacity)
        self.compute = np.zeros(capacity)
        self.n = 0
        self.period = loop.session.sync_period or 0.001
        view = loop.session.boards[loop.nodes[0]]
        inner = loop.tick

        async def tick(*args: Any) -> Any:
            result = await inner(*args)
            i = self.n
            if i < capacity:
                self.end[i] = time.monotonic()
                ring = loop.stats.compute.samples()
                if len(ring):
                    self.compute[i] = ring[(loop.stats.compute.count - 1) % len(ring)]
                self.t[i], self.late[i] = result.t, result.late
                if result.latency_s is not None:
                    self.latency[i] = result.latency_s
                self.uptime[i] = view.uptime_ms or 0
                self.n = i + 1
            return result

        loop.tick = tick

    def save(self, path: Path) -> None:
        """The ticks (``.npz``: SYNC time, tick end, late, latency, the law's compute;
        CLOCK_MONOTONIC s), for
        :mod:`bench.soak_trace`."""
        n = self.n
        np.savez(path, t=self.t[:n], end=self.end[:n], late=self.late[:n],
                 latency=self.latency[:n], compute=self.compute[:n])

    def figures(self) -> dict[str, Any]:
        """The ticks by phase against the heartbeats (see :func:`heartbeat_figures`)."""
        n = self.n
        return heartbeat_figures(self.t[:n], self.late[:n], self.latency[:n],
                                 self.uptime[:n], self.period)

    def skips(self) -> dict[str, int]:
        """The late ticks against the skipped SYNCs (see :func:`skip_figures`)."""
        n = self.n
        return skip_figures(self.t[:n], self.late[:n], self.end[:n], self.period)


def skip_figures(t: np.ndarray, late: np.ndarray, end: np.ndarray, period: float
                 ) -> dict[str, int]:
    """How the late ticks and the missed SYNCs overlap (``ControlLoop``'s counts, kept as
    they are: a tick that skipped SYNCs is late however soon its commands went out, so
    a skip counts once in ``missed`` and once more in ``late``). ``skips``: ticks that
    skipped SYNCs; ``skipped``: the SYNCs they skipped; ``late_on_time_after_skip``: late
    ticks whose commands still went out within a period of their own SYNC (late only for
    the skip before them); ``syncs_without_timely_commands``: the SYNC periods the boards
    really went without fresh commands (skipped, or commands after the next SYNC)."""
    if len(t) < 2:
        return {"ticks": len(t)}
    step = np.rint(np.diff(t) / period).astype(np.int64)
    skip = np.concatenate(([False], step > 1))
    on_time = (end - t) <= period
    after_skip = int((late & skip & on_time).sum())
    skipped = int((step[step > 1] - 1).sum())
    return {"ticks": len(t), "skips": int(skip.sum()), "skipped": skipped,
            "late": int(late.sum()), "late_on_time_after_skip": after_skip,
            "syncs_without_timely_commands": skipped + int(late.sum()) - after_skip}


def heartbeat_figures(t: np.ndarray, late: np.ndarray, latency: np.ndarray,
                      uptime: np.ndarray, period: float) -> dict[str, Any]:
    """Late ticks and host latency by the SYNC's phase in the 100 ms heartbeat period
    (100 phases at 1 kHz, 33 at 333.3 Hz): the phase where the heartbeat uptime changes
    most often is the heartbeat tick's, ``at`` counts it and the next phase. ``period``:
    the SYNC period (s)."""
    if len(t) < 200:
        return {"ticks": len(t)}
    phases = max(round(HEARTBEAT_S / period), 1)
    phase = np.rint(((t - t[0]) % HEARTBEAT_S) / period).astype(np.int64) % phases
    beat = np.flatnonzero(np.diff(uptime) != 0) + 1
    if not len(beat):
        return {"ticks": len(t), "heartbeats_seen": 0}
    hb = int(np.bincount(phase[beat], minlength=phases).argmax())
    at = ((phase - hb) % phases) <= 1
    lat_us = latency * 1e6

    def pct(x: np.ndarray, q: float) -> float | None:
        x = x[np.isfinite(x)]
        return round(float(np.percentile(x, q)), 1) if len(x) else None

    n_late = int(late.sum())
    return {
        "ticks": len(t), "heartbeats_seen": len(beat),
        "late": n_late, "late_at_heartbeat": int(late[at].sum()),
        "late_share_at_heartbeat": float(late[at].sum() / n_late) if n_late else None,
        "share_of_ticks_at_heartbeat": float(at.mean()),
        "latency_p50_us_at_heartbeat": pct(lat_us[at], 50),
        "latency_p50_us_elsewhere": pct(lat_us[~at], 50),
        "latency_p99_us_elsewhere": pct(lat_us[~at], 99),
        "late_by_phase_top": sorted(((int(c), int((p - hb) % phases)) for p, c in enumerate(
            np.bincount(phase[late], minlength=phases)) if c), reverse=True)[:5],
    }


async def _soak(link: str, seconds: float, baseline: float, tmp: Path,
                place: Placement, realtime: bool, user_tuning: bool = True,
                trace: Path | None = None) -> dict[str, Any]:
    cfg = daemon_config(tmp).with_link(link)  # the rate and silence of the link's kind
    # without --realtime the daemon's own default (its config's [realtime]: the GC guard
    # and the user tuning), or the GC guard alone; on the placement's CPU
    cpus = place.loop_cpus
    request = RealtimeRequest.full(place.loop_priority, cpus) if realtime else \
        RealtimeRequest.unprivileged(cpus) if user_tuning else \
        RealtimeRequest(cpus=cpus, freeze_gc=True, helpers_elsewhere=cpus is not None)
    daemon = Daemon(cfg, shape_hz=25.0, online_correction=False, realtime=request)
    task = asyncio.create_task(daemon.run())
    out: dict[str, Any] = {}
    try:
        await asyncio.wait_for(daemon.ready.wait(), 60)
        deadline = time.monotonic() + 60
        while daemon.sm.state not in (State.IDLE, State.FAULT) or daemon.loop is None:
            if task.done():
                task.result()
            if time.monotonic() > deadline:
                raise RuntimeError(f"not idle: {daemon.sm.state.value} ({daemon.sm.reason})")
            await asyncio.sleep(0.05)
        if daemon.sm.state is State.FAULT:  # reported (enable_error), the loop measured anyway
            out["fault_before_enable"] = daemon.sm.reason
        loop = daemon.loop
        assert loop is not None and daemon.motion.index is not None

        writer = getattr(daemon.telemetry, "process", None)  # the telemetry writer process

        def snap() -> tuple[float, float, int, int, int, float, float]:
            s = (daemon.loop or loop).stats  # the first loop's counters if the link dropped
            return (time.monotonic(), _cpu_s(), s.cycles, s.late, s.skipped_syncs,
                    _main_thread_cpu_s(), (_proc_cpu_s(writer.pid) or 0.0) if writer else 0.0)

        b0 = snap()
        await asyncio.sleep(baseline)
        b1 = snap()
        if daemon.sm.state is State.FAULT and "fault_before_enable" not in out:
            out["fault_before_enable"] = daemon.sm.reason  # latched in the idle baseline
        names = daemon.motion.index.table.names()
        try:
            await daemon.handle(CLIENT, api.Enable())
            await daemon.handle(CLIENT, api.Play(shapes=tuple(names), dwell_s=0.5, loop=True))
        except FOError as exc:  # faulted while idle (e.g. a watchdog): measure the loop anyway
            out["enable_error"] = str(exc)
        daemon.sections.reset()
        p0 = snap()
        end = time.monotonic() + seconds
        fault_after = None
        samples = PlaySamples(loop)
        ticks = TickLog(loop, int(seconds * cfg.control.rate_hz * 1.1) + 1000)

        def law_runs() -> bool:
            return daemon.sm.state is State.ENABLED and daemon.loop is not None \
                and not daemon.loop.safe

        samples.poll(loop, law_runs())
        while time.monotonic() < end:  # the full time even after a fault: the loop goes on
            if fault_after is None and daemon.sm.state is not State.ENABLED \
                    and "fault_before_enable" not in out:
                fault_after = time.monotonic() - p0[0]
            await asyncio.sleep(0.2)
            samples.poll(daemon.loop or loop, law_runs())
        p1 = snap()
        if trace is not None:
            out["threads"] = {t.native_id: t.name for t in threading.enumerate() if t.native_id}
        out["sections_us"] = daemon.sections.as_dict()
        out["sections_cycles"] = daemon.sections.cycles
        out["fault_after_s"] = fault_after
        st = daemon.status()
        out["realtime"] = st["realtime"]
        out["state_at_end"] = st["state"]
        out["reason_at_end"] = st["reason"]
        out["link"] = st["module"]["link"] if "module" in st else {}
        out["telemetry"] = st.get("telemetry", {})
        out["shape"] = {k: st["shape"][k] for k in ("compute_ms", "node_err_mm")} \
            if st.get("shape") else None
        out["idle"] = {"wall_s": b1[0] - b0[0], "cycles": b1[2] - b0[2],
                       "cpu_s": b1[1] - b0[1], "late": b1[3] - b0[3],
                       "missed": b1[4] - b0[4]}
        out["play"] = {"wall_s": p1[0] - p0[0], "cycles": p1[2] - p0[2],
                       "cpu_s": p1[1] - p0[1], "late": p1[3] - p0[3],
                       "missed": p1[4] - p0[4], "main_cpu_s": p1[5] - p0[5],
                       "writer_cpu_s": p1[6] - p0[6]}
    finally:
        daemon.request_stop()
        await asyncio.wait_for(task, 60)
    # the figures once the daemon stopped: computed in its loop's thread they hold the loop
    # up (~0.1 s after a 10-minute soak: the boards' watchdog latched at its shutdown)
    out["play_samples"] = samples.figures()
    out["ticks"] = ticks.figures()
    out["sync_hz"] = 1.0 / ticks.period
    out["skips"] = ticks.skips()
    if trace is not None:
        ticks.save(trace / "ticks.npz")
    tel = daemon.telemetry
    if tel is not None and tel.summary is not None:
        out["telemetry_summary"] = {"records": tel.summary.records,
                                    "dropped": tel.summary.dropped}
    return out


def _breakdown(play: dict[str, Any], sections: dict[str, float], compute: dict[str, Any]
               ) -> dict[str, float]:
    """Daemon CPU per law cycle by part (us): the main thread's parts from the cycle's
    sections (wall time; ``tick`` minus the law is the session pump plus the SYNC wait,
    so the session's CPU is what the main thread spent beyond every other part), the
    law (loop compute p50) and the other threads (executors, the tap's writer)."""
    cycles = max(play["cycles"], 1)
    main = play["main_cpu_s"] / cycles * 1e6
    law = float(compute.get("p50_us") or 0.0)
    parts = {k: v for k, v in sections.items() if k != "tick"}
    return {"total": play["cpu_s"] / cycles * 1e6, "main_thread": main,
            "other_threads": (play["cpu_s"] - play["main_cpu_s"]) / cycles * 1e6,
            "law": law, **parts,
            "session_and_event_loop": max(main - law - sum(parts.values()), 0.0)}


def _late_text(late: dict[str, float] | None) -> str:
    if not late:
        return "not reported"
    return " / ".join(f"{late[k]:.0f}" for k in ("p50_us", "p99_us", "p999_us", "max_us")) + " us"


def _heartbeat_text(beat: dict[str, Any]) -> str:
    if "late" not in beat:
        return f"not measured ({beat})"
    share = beat["late_share_at_heartbeat"]
    return (f"{beat['late_at_heartbeat']} / {beat['late']}"
            + (f" = {share * 100:.0f} %" if share is not None else "")
            + f" ({beat['share_of_ticks_at_heartbeat'] * 100:.0f} % of ticks); latency p50"
            f" there {beat['latency_p50_us_at_heartbeat']} us, elsewhere"
            f" {beat['latency_p50_us_elsewhere']} us")


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=600.0, help="playing time (default 600)")
    p.add_argument("--baseline", type=float, default=10.0, help="idle seconds first")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--link", choices=tuple(LINKS), default="serial",
                   help="serial: the USB bridge on a pty at 1 kHz (default); can: classic CAN "
                        "behind an SLCAN adapter on a pty (`fo emulate --slcan`, 333.3 Hz)")
    p.add_argument("--hog", action="store_true",
                   help="a CPU-bound process at normal priority for the whole soak")
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, memory lock and GC set-up for the daemon and the emulator")
    p.add_argument("--emulator-realtime", action="store_true",
                   help="without --realtime: the emulator alone at SCHED_FIFO (the module's "
                        "own punctuality: a real module never waits for the lab PC's CPUs); "
                        "the daemon and the kernel's tty workers stay as a normal user has them")
    p.add_argument("--rt-priority", type=int, default=20,
                   help="with --realtime: the loop's SCHED_FIFO priority (the emulator's is one "
                        "above; default 20)")
    p.add_argument("--no-pin", dest="pin", action="store_false",
                   help="with --realtime: leave the emulator and the daemon's loop unpinned "
                        "(by default each on a CPU of its own, the daemon's helper processes "
                        "off the loop's)")
    p.add_argument("--pin", dest="pin_normal", action="store_true",
                   help="without --realtime: place them so too (by default they float; "
                        "pinned measured worse, docs/daemon.md)")
    p.add_argument("--no-user-tuning", dest="user_tuning", action="store_false",
                   help="without --realtime: the daemon and the emulator leave the fair "
                        "scheduler's slice and the GIL switch interval at the system's "
                        "defaults (their default asks for 100 us and 200 us)")
    p.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                   help="the emulator holds the machine's CPU wake-up latency at US "
                        "(fo emulate --cpu-latency-us; 0: idle CPUs poll)")
    p.add_argument("--plant", metavar="FILE", help="plant file (TOML) for the emulator")
    p.add_argument("--trace", type=Path, metavar="DIR",
                   help="record a kernel trace of the run into DIR (root) and classify the "
                        "late ticks and the latency tail by cause (bench/soak_trace.py)")
    args = p.parse_args()
    load0 = os.getloadavg()
    speed0 = speed_us()
    place = placement(args.rt_priority, pin=args.pin if args.realtime else args.pin_normal)
    emu_fifo = args.realtime or args.emulator_realtime
    emu_flags = None
    if emu_fifo and _emulator_has_realtime():
        emu_flags = [*place.emulator_args(), *([] if args.realtime else ["--no-rt-kernel-workers"])]
    hog = start_hog() if args.hog else None
    if args.trace is not None:
        args.trace.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory(prefix="fo-soak-") as tmpdir, \
                (Ftrace() if args.trace else contextlib.nullcontext()) as tracer:
            tmp = Path(tmpdir)
            emu, info = start_emulator(args.seed, tmp / "truth.json", tmp / "emulate.log",
                                       extra=["--stats"]
                                       + (emu_flags if emu_flags is not None
                                          else place.emulator_args(realtime=False))
                                       + ([] if args.user_tuning or args.realtime
                                          else ["--no-user-tuning"])
                                       + (["--plant", args.plant] if args.plant else [])
                                       + ([] if args.cpu_latency_us is None else
                                          ["--cpu-latency-us", str(args.cpu_latency_us)]),
                                       link=LINKS[args.link])
            emu_rt = _emulator_realtime(emu.pid, emu_flags, place) if emu_fifo else None
            emu_cpu0 = _proc_cpu_s(emu.pid) or 0.0
            t0 = time.monotonic()
            try:
                if tracer is not None:  # the emulator's every thread: its tick thread writes
                    tracer.follow([os.getpid(), *_tasks(emu.pid)])
                res = asyncio.run(_soak(info["link"], args.seconds, args.baseline, tmp, place,
                                        args.realtime, args.user_tuning, args.trace))
            except RuntimeError as exc:  # never got going (e.g. no boards heard on a busy box)
                emit("soak: did not start", {"error": str(exc), "hog": args.hog,
                                             "realtime": args.realtime, "no_fault": False,
                                             "loadavg_before": load0,
                                             "loadavg_after": os.getloadavg()},
                     [("error", str(exc), "-", "MISSED")], as_json=args.json)
                return 1
            finally:
                emu_tasks = _tasks(emu.pid) if emu.poll() is None else []
                if tracer is not None and args.trace is not None:
                    tracer.save(args.trace / "trace.txt")
                emu_cpu = (_proc_cpu_s(emu.pid) or 0.0) - emu_cpu0
                wall = time.monotonic() - t0
                stop_process(emu)
                emu_stats = _emulator_stats(tmp / "emulate.log")
    finally:
        stop_process(hog, timeout=2.0)
    speed = [speed0, speed_us()]
    causes = None
    if args.trace is not None:
        (args.trace / "run.json").write_text(dumps({
            "daemon": os.getpid(), "threads": res.get("threads", {}), "emulator": emu.pid,
            "emulator_tasks": emu_tasks, "period_s": 1.0 / res["sync_hz"]}))
        causes = analyse(args.trace)
    target = TARGET_REALTIME if args.realtime else TARGET_NORMAL
    grant = res.get("realtime")
    realtime_granted = bool(grant and grant["granted"]) if args.realtime else None
    play, idle = res["play"], res["idle"]
    cycles = max(play["cycles"], 1)
    expected = play["cycles"] + play["missed"]
    bad = play["late"] + play["missed"]
    frac = bad / max(expected, 1)
    cpu_cycle_us = play["cpu_s"] / cycles * 1e6
    idle_cycle_us = idle["cpu_s"] / max(idle["cycles"], 1) * 1e6
    loop_hz = play["cycles"] / max(play["wall_s"], 1e-9)
    sync_hz = res["sync_hz"]
    no_fault = res["state_at_end"] == "enabled"
    play_samples = res["play_samples"]
    breakdown = _breakdown(play, res["sections_us"], play_samples["compute_law"])
    figures = {
        "seconds": play["wall_s"], "seed": args.seed, "link": info["link"],
        "cycles": play["cycles"], "syncs_expected": expected,
        "late_cycles": play["late"], "missed_cycles": play["missed"],
        "missed_or_late_fraction": frac, "missed_or_late_target": target,
        "realtime": args.realtime, "realtime_granted": realtime_granted,
        "user_tuning": args.user_tuning and not args.realtime,
        "realtime_grant": grant, "emulator_realtime": emu_rt, "hog": args.hog,
        "cpu_latency_us": args.cpu_latency_us,
        "placement": place.as_dict(),
        "no_fault": no_fault, "state_at_end": res["state_at_end"],
        "reason_at_end": res["reason_at_end"], "enable_error": res.get("enable_error"),
        "fault_after_s": res.get("fault_after_s"),
        "fault_before_enable": res.get("fault_before_enable"),
        "loop_hz": loop_hz, "sync_hz": sync_hz, "loop_rate_ratio_to_sync": loop_hz / sync_hz,
        "daemon_cpu_per_cycle_us": cpu_cycle_us,
        "telemetry_writer_cpu_per_cycle_us": play["writer_cpu_s"] / cycles * 1e6,
        "daemon_cpu_share_of_core": play["cpu_s"] / max(play["wall_s"], 1e-9),
        "idle_cpu_per_cycle_us": idle_cycle_us,
        "cpu_ratio_play_to_idle": cpu_cycle_us / max(idle_cycle_us, 1e-9),
        "idle_late_cycles": idle["late"], "idle_missed_cycles": idle["missed"],
        "cpu_breakdown_us_per_cycle": breakdown, "daemon_sections_us": res["sections_us"],
        "loop_compute": play_samples["compute_law"],
        "loop_compute_safe_state": play_samples["compute_safe"],
        "host_latency": play_samples["latency"],
        "heartbeat_ticks": res["ticks"],
        "late_and_skipped": res["skips"],
        "emulator_cpu_share_of_core": emu_cpu / max(wall, 1e-9),
        "emulator_sync_write_late": (emu_stats or {}).get("sync_write_late"),
        "link_crc_errors": res["link"].get("crc_errors"),
        "link_missing_feedback": res["link"].get("missing_feedback"),
        "telemetry": res.get("telemetry_summary"),
        "live_shape": res.get("shape"),
        "loadavg_before": load0, "loadavg_after": os.getloadavg(),
        "machine_speed_us": speed,
        "tail_causes": causes,
    }
    ok = frac <= target and no_fault
    comp = figures["loop_compute"] or {}
    lat = figures["host_latency"] or {}
    rows = [
        ("cycles / SYNCs expected", f"{play['cycles']} / {expected}", "-", "-"),
        ("missed + late", f"{play['missed']} + {play['late']} = {frac * 100:.3f} %",
         f"<= {target * 100:g} %", verdict(frac <= target)),
        ("state at end", f"{res['state_at_end']} ({res['reason_at_end']})"
         + (f", after {res['fault_after_s']:.1f} s" if res.get("fault_after_s") else "")
         + (", latched before enable" if res.get("fault_before_enable") else ""),
         "enabled, no fault", verdict(no_fault)),
        ("loop rate", f"{loop_hz:.1f} Hz ({loop_hz / sync_hz:.3f} of the SYNC rate)",
         f"{sync_hz:.1f} Hz", "-"),
        ("daemon CPU per cycle (playing / idle)",
         f"{cpu_cycle_us:.0f} / {idle_cycle_us:.0f} us ({figures['cpu_ratio_play_to_idle']:.2f}x)",
         "-", "-"),
        ("daemon CPU, share of one core", f"{figures['daemon_cpu_share_of_core'] * 100:.0f} %",
         "-", "-"),
        ("daemon CPU by part (us per cycle)",
         ", ".join(f"{k} {v:.0f}" for k, v in breakdown.items()), "-", "-"),
        ("loop compute per law tick p50 / p99 (safe state p50)",
         f"{comp.get('p50_us')} / {comp.get('p99_us')} us "
         f"({figures['loop_compute_safe_state'].get('p50_us')} us)",
         f"p50 <= {TARGET_COMPUTE_P50_US:g} us",
         verdict(comp.get("p50_us") is not None and comp["p50_us"] <= TARGET_COMPUTE_P50_US)),
        ("host latency p50 / p99 / p99.9",
         f"{lat.get('p50_us')} / {lat.get('p99_us')} / {lat.get('p99_9_us')} us",
         f"p99 <= {TARGET_LATENCY_P99_US:g} us",
         verdict(lat.get("p99_us") is not None and lat["p99_us"] <= TARGET_LATENCY_P99_US)),
        ("SYNC periods without timely commands (a skip counts in both missed and late)",
         f"{res['skips'].get('syncs_without_timely_commands')} "
         f"({res['skips'].get('late_on_time_after_skip')} late ticks on time after a skip)",
         "-", "-"),
        ("late ticks at the heartbeat tick and the next / all (their share of the ticks)",
         _heartbeat_text(res["ticks"]), "-", "-"),
        ("emulator CPU, share of one core", f"{figures['emulator_cpu_share_of_core'] * 100:.0f} %",
         "-", "-"),
        ("emulator's SYNC writes late p50 / p99 / p99.9 / max (its own share of the misses)",
         _late_text(figures["emulator_sync_write_late"]), "-", "-"),
        ("telemetry records / dropped", f"{figures['telemetry']}", "none dropped", "-"),
        load_row(load0),
        ("machine speed before / after (bench/machine.py's fixed workload)",
         "{} / {} us".format(*speed), "-", "-"),
        ("hog / realtime (granted)", f"{args.hog} / {args.realtime} ({realtime_granted}"
         + ("" if not grant or not grant["refused"] else "; " + "; ".join(grant["refused"]))
         + f"), emulator realtime: {emu_rt}", "-", "-"),
    ]
    if causes is not None and causes.get("machine_silences"):
        quiet = causes["machine_silences"]
        rows.append(("the machine still over 1 ms / 2 ms (no CPU scheduled anything; trace)",
                     f"{quiet['over_1_ms']} / {quiet['over_2_ms']}, longest {quiet['max_ms']} ms; "
                     f"{quiet['late_ticks_held']} of {quiet['late_ticks']} late ticks held one",
                     "-", "-"))
    for what in ("late", "latency_top"):
        if causes is None:
            break
        rows.append((f"causes of {what.replace('_', ' ')} ({causes[what]['count']} ticks)",
                     "; ".join(f"{c} {label}" for label, c in causes[what]["causes"].items())
                     or "-", "-", "-"))
    emit(f"soak: {play['wall_s']:.0f} s real time over {info['link']} at {sync_hz:.1f} Hz",
         figures, rows,
         as_json=args.json)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
