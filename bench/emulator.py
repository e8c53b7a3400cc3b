"""The emulated motor module: lockstep speed and real-time SYNC jitter / CPU share.

Lockstep: 6 boards / 24 axes at 1 kHz SYNC on the serial link, a scripted host
answering every SYNC with pre-encoded commands; simulated seconds per wall
second (target >= 10x real time on one core). The plant's share (``Plant.step``
+ ``Plant.sample``, measured alone in the same run) is printed beside it, and the
breakdown of the CPU time by part (plant, module, firmware, bus, codec, host) from one
run under cProfile.

Real time: ``fo emulate --serial --stats`` in a subprocess at 1 kHz SYNC; this
process is a simple host on the pty (answers each SYNC with 6 commands) and
stamps the arrival of every SYNC frame. Figures: the emulator's CPU share
(utime+stime from /proc over the window), the SYNC period jitter p50/p99/max
(|period - 1 ms|) seen by the host, and the emulator's own share of it: how late
after their instant it handed each SYNC's frames to the pty (its ``--stats``,
the whole run). Targets: <= 20 % of one core, p99 jitter <= 200 us (<= 50 us
with ``--realtime``). With ``--realtime`` the emulator asks for SCHED_FIFO at
``--rt-priority``, locked memory, the GC kept out of the loop and the kernel's tty
workers raised; this host, the instrument, asks for SCHED_FIFO one priority
above (so it is never the one that waits when both want a CPU), locked memory
and the GC out of its loop, and its children do not inherit its policy; what each
got is printed; without ``--realtime`` this host takes the user tuning the stack's
commands take by default (a 100 us fair-scheduler slice, the 200 us GIL switch interval,
the GC out of its loop: the daemon's host does; ``--no-host-tuning``: an untuned host, the
instrument before 2026-12-24 session 11). The baseline, measured in the same run, is the
same server paced by asyncio ``call_at`` instead of the timerfd.

    python bench/emulator.py [--json] [--seconds 60] [--lockstep-seconds 3] [--realtime]
                             [--rt-priority 20] [--perf] [--hog] [--spin-us N] [--tree DIR]
                             [--trace DIR] [--no-host-tuning] [--cpu-latency-us US] [--pin]
    python bench/emulator.py --digest [--json]

``--perf``: the emulator's task clock, context switches and migrations per SYNC (``perf
stat``); ``--hog``: a CPU-bound process beside the real-time runs; ``--spin-us``: the held
write's spun tail; ``--tree``: serve the emulator of another checkout (two trees, one sitting);
``--trace DIR`` (root): a kernel trace of the first real-time run into DIR, and the causes
of its jitter tail (``bench/emulator_trace.py``; ``rt_trace`` in the JSON); ``--poll-truth
HZ``: a client (another process) asks the emulator's control socket for ``truth`` that often
(what tests and benches of separate processes do), ``rt_truth_polls`` answered;
``--cpu-latency-us 0``: the emulator holds the machine's CPU wake-up latency at 0 (idle
CPUs poll; root only); ``--pin``: the emulator and this host on CPUs of their own, placed
as the soak places the emulator and the daemon's loop.

``--digest`` prints only digests of what lockstep runs give (serial, CAN FD, classic, with
and without faults, two seeds): a change meant to make the emulator faster must leave them
as they are (compare two trees, and with ``FO_NO_JIT=1``).
"""

from __future__ import annotations

import contextlib
import cProfile
import hashlib
import json
import os
import pstats
import select
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np
import serial

from bench._report import emit, parser, verdict
from bench.emulator_trace import analyse
from bench.machine import speed_us
from bench.soak_trace import Ftrace
from fo_firmware_host.realtime import placement
from hil_mock.bus import LinkKind
from hil_mock.faults import FaultInjector
from hil_mock.module import ModuleConfig, MotorModule
from hil_mock.server import Lockstep, ScriptedHost
from protocol import codec
from protocol.framing import Deframer, encode_frame
from protocol.schema import AxisMode, Command, Nmt, NmtCommand
from tools.emulate import grant_text

TARGET_SPEED = 10.0
TARGET_CPU = 0.20
TARGET_P99_US = 200.0
TARGET_P99_RT_US = 50.0
PERF_EVENTS = "task-clock,context-switches,cpu-migrations"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# ---------------------------------------------------------------- lockstep


def lockstep_speed(seconds: float, repeats: int = 3) -> dict[str, float]:
    """Best simulated seconds per wall second (and per CPU second of this process, which a
    loaded machine disturbs less) over ``repeats`` runs, and the plant's share."""
    best = best_cpu = 0.0
    for _ in range(repeats):
        module = MotorModule(ModuleConfig(boards=6, axes=4, sync_hz=1000.0))
        host = ScriptedHost(module, 0.2)
        step = Lockstep(module)
        step.run_until(0.03)
        host.start()
        start, cpu = time.perf_counter(), time.process_time()
        step.step(seconds)
        wall = time.perf_counter() - start
        best = max(best, seconds / wall)
        best_cpu = max(best_cpu, seconds / (time.process_time() - cpu))
        assert host.syncs > 0.99 * seconds * 1000
    # the plant alone, the same calls per simulated second
    module = MotorModule(ModuleConfig())
    plant = module.plant
    currents = np.full(24, 0.2)
    n = 1000
    start = time.perf_counter()
    for _ in range(n):
        plant.step(currents, module.config.physics_dt)
        plant.sample()
    plant_s = (time.perf_counter() - start) / n * 1000  # wall s per simulated s
    return {"lockstep_speed_x": best, "lockstep_cpu_speed_x": best_cpu,
            "plant_wall_s_per_sim_s": plant_s,
            "plant_share": plant_s * best, "module_wall_s_per_sim_s": 1 / best - plant_s}


#: where the lockstep time goes: (label, source file) in the breakdown's order; what no
#: file names (the run loop, numpy's own Python code, the stdlib) is "other".
PARTS = (("plant (physics, sensors)", "hil_mock/plant.py"),
         ("module (events, SYNC, sampling)", "hil_mock/module.py"),
         ("firmware (boards)", "hil_mock/firmware.py"),
         ("bus (frame timing)", "hil_mock/bus.py"),
         ("codec (decode, encode)", "protocol/codec.py"),
         ("scripted host + lockstep", "hil_mock/server.py"))


def lockstep_breakdown(seconds: float) -> dict[str, float]:
    """Share of the lockstep run's CPU time by source file, from one run under cProfile.

    Each Python function's own time counts for its file. Code without a file of its own
    (C functions: numpy, struct, heapq; code generated at import: the codec's encoders
    and decoders, dataclass ``__init__``) counts for the files that called it, split by
    the time of each call edge. cProfile's cost per call inflates the parts that make many
    small Python calls, so the shares are a guide to where the time goes, not exact."""
    module = MotorModule(ModuleConfig(boards=6, axes=4, sync_hz=1000.0))
    host = ScriptedHost(module, 0.2)
    step = Lockstep(module)
    step.run_until(0.03)
    host.start()
    profile = cProfile.Profile()
    profile.runcall(step.step, seconds)
    stats: Any = pstats.Stats(profile).stats  # {(file, line, name): (cc, nc, tt, ct, callers)}
    labels = [label for label, _ in PARTS] + ["other"]
    resolved: dict[Any, dict[str, float]] = {}

    def owners(func: Any, depth: int = 0) -> dict[str, float]:
        """Which parts ``func``'s time belongs to, as weights summing to 1."""
        if func in resolved:
            return resolved[func]
        file = func[0].replace(os.sep, "/")
        callers = stats[func][4] if func in stats else {}
        out = dict.fromkeys(labels, 0.0)
        if not file.startswith(("<", "~")) or not callers or depth > 20:
            out[next((label for label, src in PARTS if file.endswith(src)), "other")] = 1.0
        else:
            edges = sum(edge[2] for edge in callers.values()) or 1.0
            for caller, edge in callers.items():
                for label, w in owners(caller, depth + 1).items():
                    out[label] += w * edge[2] / edges
        resolved[func] = out
        return out

    shares = dict.fromkeys(labels, 0.0)
    for func, (_, _, own, _, _) in stats.items():
        for label, w in owners(func).items():
            shares[label] += own * w
    total = sum(shares.values()) or 1.0
    return {label: value / total for label, value in shares.items()}


# ---------------------------------------------------------------- lockstep digest

#: faults for the digest: every kind the lockstep module runs (stall is serial's only)
DIGEST_FAULTS = ("drop=0.02,corrupt=0.01,duplicate=0.01,delay=0.002:0.05@0.1,reset=3@0.4,"
                 "magnet_loss=5@0.3-0.6,stuck=7@0.2-0.5,slip=2:0.05@0.5,"
                 "stall=0.0002-0.0008:0.05,sync_skip=0.01,silence=2@0.6-0.7,seed=7")


def lockstep_digest() -> dict[str, str]:
    """Digests of what lockstep runs give (every frame to the host with its time, and the
    final motor counts): serial, CAN FD and classic, with and without faults, two seeds;
    1 s each, setpoints changed per axis at 0.4 s. A speed-up must leave every one as it
    was: compare them between two trees (and with ``FO_NO_JIT=1``)."""
    out = {}
    for link in (LinkKind.SERIAL, LinkKind.FD, LinkKind.CLASSIC):
        for faults in (None, DIGEST_FAULTS):
            for seed in (0, 3):
                module = MotorModule(ModuleConfig(link=link, seed=seed))
                if faults is not None:
                    FaultInjector(module, faults if link is LinkKind.SERIAL
                                  else faults.replace("stall=0.0002-0.0008:0.05,", "")).install()
                host = ScriptedHost(module, 0.15)
                host.start()
                step = Lockstep(module)
                digest = hashlib.sha256()
                for k in range(100):
                    if k == 40:
                        host.set_setpoints([0.05 * (a % 5 - 2)
                                            for a in range(module.config.n_axes)])
                    for t, record in step.step(0.01):
                        digest.update(f"{t!r} {record.can_id} ".encode() + record.data)
                digest.update(module.plant.sample().motor_counts.tobytes())
                key = f"{link.value} {'faults' if faults else 'clean'} seed={seed}"
                out[key] = digest.hexdigest()[:16]
    out["all"] = hashlib.sha256(repr(sorted(out.items())).encode()).hexdigest()[:16]
    return out


# ---------------------------------------------------------------- real time


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _perf_stat(pid: int) -> subprocess.Popen[str] | None:
    """``perf stat`` of ``pid``'s task clock, context switches and migrations until SIGINT
    (None where perf is not installed)."""
    try:
        return subprocess.Popen(["perf", "stat", "-x", ",", "-e", PERF_EVENTS, "-p", str(pid)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    except OSError:
        return None


def _perf_result(perf: subprocess.Popen[str] | None, syncs: int) -> dict[str, float]:
    """Stop ``perf stat`` and give its counts per SYNC (task clock in us)."""
    if perf is None or syncs == 0:
        return {}
    perf.send_signal(signal.SIGINT)
    _, err = perf.communicate(timeout=10)
    out = {}
    for line in err.splitlines():
        fields = line.split(",")
        if len(fields) > 2 and fields[2] in PERF_EVENTS.split(","):
            with contextlib.suppress(ValueError):
                value = float(fields[0]) * (1e3 if fields[2] == "task-clock" else 1.0)
                out[f"{fields[2].replace('-', '_')}_per_sync"] = value / syncs
    if "task_clock_per_sync" in out:  # perf counts task clock in ms
        out["task_clock_us_per_sync"] = out.pop("task_clock_per_sync")
    return out


def _threads(pid: int) -> dict[int, str]:
    """A process's threads: native id -> name (the kernel's ``comm``)."""
    out = {}
    for task in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            out[int(task)] = Path(f"/proc/{pid}/task/{task}/comm").read_text().strip()
    return out


#: the ``--poll-truth`` client: ``truth`` requests at a rate until stdin closes, then the
#: count of answers on stdout
POLL_TRUTH = """
import sys, time, threading
from hil_mock.control import ControlClient
path, period = sys.argv[1], 1.0 / float(sys.argv[2])
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
answered, next_t = 0, time.monotonic()
with ControlClient(path) as client:
    while not done.is_set():
        answered += client.request("truth")["ok"]
        next_t += period
        done.wait(max(next_t - time.monotonic(), 0.0))
print(answered)
"""


def real_time(seconds: float, clock: str, warmup: float = 1.0, realtime: bool = False,
              priority: int = 20, perf: bool = False, extra: list[str] | None = None,
              tree: str = ROOT, trace: Path | None = None,
              poll_truth_hz: float | None = None) -> dict[str, Any]:
    """Serve over a pty in a subprocess; a simple host measures SYNC jitter; CPU share;
    ``perf``: the emulator's task clock and context switches per SYNC over the window;
    ``extra``: more ``fo emulate`` options; ``tree``: the checkout whose emulator runs;
    ``trace``: a kernel trace of the window into that directory, and its jitter causes;
    ``poll_truth_hz``: a control client asking for ``truth`` that often meanwhile."""
    control = f"/tmp/fo-bench-emulator-{os.getpid()}.sock" if poll_truth_hz else None
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "emulate", "--serial", "--json", "--stats",
         "--clock", clock, "--sync-hz", "1000",
         *(["--realtime", "--rt-priority", str(priority)] if realtime else []),
         *(["--control", control] if control else []), *(extra or [])],
        cwd=tree, env={**os.environ, "PYTHONPATH": tree},
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    poller: subprocess.Popen[str] | None = None
    polls = None
    stats: dict[str, Any] = {}
    tracing = contextlib.ExitStack()
    tracer: Ftrace | None = None
    threads: dict[int, str] = {}
    try:
        assert proc.stdout is not None
        if not select.select([proc.stdout], [], [], 30.0)[0]:
            raise RuntimeError("fo emulate did not start")
        info = json.loads(proc.stdout.readline())
        if control is not None:
            poller = subprocess.Popen([sys.executable, "-c", POLL_TRUTH, control,
                                       f"{poll_truth_hz:g}"], cwd=tree,
                                      env={**os.environ, "PYTHONPATH": tree},
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        port = serial.Serial(info["link"][len("serial://"):], timeout=0)
        fd = port.fileno()
        deframer = Deframer()
        commands = [[encode_frame(codec.encode(Command(node=n, seq=s, modes=(AxisMode.CURRENT,) * 4,
                                                       setpoints=(0.1,) * 4)), 0)
                     for n in range(1, 7)] for s in range(256)]
        tx_seq = 0
        os.write(fd, encode_frame(codec.encode(Nmt(node=0, command=NmtCommand.START, target=0)),
                                  tx_seq))
        if trace is not None:  # from the warm-up on: turning the events on stalls the machine
            threads = _threads(proc.pid)
            tracer = tracing.enter_context(Ftrace("fo-emulator"))
            tracer.follow([os.getpid(), *threads])
        arrivals: list[float] = []
        cmd_seq = 0
        write_drops = 0
        begin = time.monotonic()
        measure_from = begin + warmup
        cpu0 = None
        perf_run = None
        end = measure_from + seconds
        while (now := time.monotonic()) < end:
            if cpu0 is None and now >= measure_from:
                cpu0, wall0 = _cpu_s(proc.pid), now
                perf_run = _perf_stat(proc.pid) if perf else None
            if not select.select([fd], [], [], 0.1)[0]:
                continue
            stamp = time.monotonic()
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:  # a spurious wake-up
                continue
            for record in deframer.feed(data):
                if record.can_id != 0x080:
                    continue
                if stamp >= measure_from:
                    arrivals.append(stamp)
                wire = b"".join(commands[cmd_seq])
                cmd_seq = (cmd_seq + 1) & 0xFF
                try:
                    os.write(fd, wire)
                except BlockingIOError:  # the emulator fell behind reading: drop this tick
                    write_drops += 1
        assert cpu0 is not None
        cpu = (_cpu_s(proc.pid) - cpu0) / (time.monotonic() - wall0)
        per_sync = _perf_result(perf_run, len(arrivals))
        if trace is not None and tracer is not None:
            _save_trace(trace, tracer, arrivals, threads)
        if poller is not None:
            polls = int(poller.communicate("", timeout=30)[0].strip() or 0)
        port.close()
    finally:
        tracing.close()
        if poller is not None and poller.poll() is None:
            poller.kill()
            poller.wait()
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate(timeout=5)
        for line in err.splitlines():
            if line.startswith('{"stats"'):
                stats = json.loads(line)["stats"]
            elif line.strip():
                print(line, file=sys.stderr)  # the emulator's warnings
    periods = np.diff(np.asarray(arrivals))
    jitter = np.abs(periods - 1e-3) * 1e6
    return {
        "cpu_share": cpu,
        "syncs_per_s": len(arrivals) / seconds,
        "jitter_p50_us": float(np.percentile(jitter, 50)),
        "jitter_p99_us": float(np.percentile(jitter, 99)),
        "jitter_max_us": float(jitter.max()),
        "crc_errors": float(deframer.stats["crc_errors"]),
        "host_write_drops": float(write_drops),
        "emulator_realtime": info.get("realtime"),
        "emulator_sync_write_late": stats.get("sync_write_late"),
        "emulator_sync_hold": stats.get("sync_hold"),
        "emulator_stalls": stats.get("stalls"),
        "emulator_stalled_ms": stats.get("stalled_ms"),
        "emulator_wakeups_per_sync": _per_sync(stats, "wakeups"),
        "emulator_timer_sets_per_sync": _per_sync(stats, "timer_sets"),
        "truth_polls": polls,
        **{f"perf_{k}": v for k, v in per_sync.items()},
    }


def _save_trace(directory: Path, tracer: Ftrace, arrivals: list[float],
                threads: dict[int, str]) -> None:
    """Stop the trace; save it, the arrivals and the emulator's threads (the tick thread by
    its name, ``hil_mock-tick``) for ``bench/emulator_trace.py``."""
    directory.mkdir(parents=True, exist_ok=True)
    tracer.save(directory / "trace.txt")
    np.save(directory / "arrivals.npy", np.asarray(arrivals))
    tick = next((tid for tid, name in threads.items() if name == "hil_mock-tick"), None)
    (directory / "run.json").write_text(json.dumps(
        {"host": os.getpid(), "tick": tick, "emulator_threads": threads}))


def _per_sync(stats: dict[str, Any], name: str) -> float | None:
    """``stats[name]`` per SYNC the emulator emitted (its whole run), or None."""
    syncs = stats.get("syncs")
    return stats[name] / syncs if syncs and name in stats else None


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="real-time window per clock")
    p.add_argument("--lockstep-seconds", type=float, default=3.0, help="simulated seconds")
    p.add_argument("--no-baseline", action="store_true", help="skip the asyncio-clock run")
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO, locked memory, GC out of the loop: emulator and this host")
    p.add_argument("--rt-priority", type=int, default=20,
                   help="SCHED_FIFO priority of the emulator with --realtime (this host runs "
                        "one above; above other real-time jobs on a shared machine)")
    p.add_argument("--digest", action="store_true",
                   help="only print the lockstep output digests (to compare two trees)")
    p.add_argument("--perf", action="store_true",
                   help="also the emulator's task clock and context switches per SYNC (perf stat)")
    p.add_argument("--hog", action="store_true",
                   help="a CPU-bound process at normal priority beside the real-time runs")
    p.add_argument("--tree", default=ROOT,
                   help="serve the emulator of this checkout (compare two trees in one sitting)")
    p.add_argument("--trace", type=Path, metavar="DIR", default=None,
                   help="a kernel trace of the real-time run into DIR (root) and the causes of "
                        "its jitter tail (bench/emulator_trace.py)")
    p.add_argument("--poll-truth", type=float, default=None, metavar="HZ",
                   help="a control client asks the emulator for its truth this often")
    p.add_argument("--no-host-tuning", action="store_true",
                   help="without --realtime: leave this host untuned (by default it takes "
                        "the user tuning, as the daemon does)")
    p.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                   help="the emulator holds the machine's CPU wake-up latency at US "
                        "(fo emulate --cpu-latency-us; 0: idle CPUs poll)")
    p.add_argument("--pin", action="store_true",
                   help="the emulator and this host each on a CPU of its own, as the soak and "
                        "the demo place the emulator and the daemon's loop "
                        "(fo_firmware_host.realtime.placement)")
    p.add_argument("--spin-us", type=float, default=None,
                   help="the held SYNC write's spun tail (fo emulate --spin-us; default its own)")
    args = p.parse_args()
    if args.digest:
        digests = lockstep_digest()
        emit("hil_mock lockstep digests", {"lockstep_digest": digests},
             [(key, value, "as before", "-") for key, value in digests.items()],
             as_json=args.json)
        return
    speed = lockstep_speed(args.lockstep_seconds)
    breakdown = lockstep_breakdown(min(args.lockstep_seconds, 1.0))
    host_grant = _host_realtime(min(args.rt_priority + 1, 99)) if args.realtime else \
        None if args.no_host_tuning else _host_user_tuning()
    extra = ([] if args.spin_us is None else ["--spin-us", f"{args.spin_us:g}"]) + \
        ([] if args.cpu_latency_us is None else ["--cpu-latency-us", str(args.cpu_latency_us)])
    machine = [speed_us()]
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.hog else None
    place = placement(pin=args.pin)  # after the hog: it floats
    if place.loop_cpus is not None and place.emulator_cpus is not None:
        os.sched_setaffinity(0, place.loop_cpus)
        extra += ["--cpus", ",".join(map(str, place.emulator_cpus))]
    try:
        rt = real_time(args.seconds, "timerfd", realtime=args.realtime,
                       priority=args.rt_priority, perf=args.perf, extra=extra,
                       tree=args.tree, trace=args.trace, poll_truth_hz=args.poll_truth)
        base = None if args.no_baseline else real_time(args.seconds, "asyncio",
                                                       realtime=args.realtime,
                                                       priority=args.rt_priority,
                                                       perf=args.perf, extra=extra,
                                                       tree=args.tree,
                                                       poll_truth_hz=args.poll_truth)
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    machine.append(speed_us())
    p99_target = TARGET_P99_RT_US if args.realtime else TARGET_P99_US
    figures: dict[str, Any] = {
        **speed, "lockstep_target_x": TARGET_SPEED,
        **{f"rt_{k}": v for k, v in rt.items()},
        "rt_cpu_target": TARGET_CPU, "rt_jitter_p99_target_us": p99_target,
        "rt_seconds": args.seconds, "realtime_requested": args.realtime, "hog": args.hog,
        "spin_us": args.spin_us, "tree": args.tree, "poll_truth_hz": args.poll_truth,
        "host_realtime": host_grant, "load_average_1m": os.getloadavg()[0],
        "machine_speed_us": machine,
        "placement": place.as_dict() if args.pin else None,
        "lockstep_breakdown_share": breakdown,
    }
    if args.trace is not None:
        figures["rt_trace"] = analyse(args.trace)
    if base is not None:
        figures.update({f"baseline_asyncio_{k}": v for k, v in base.items()})
        figures["jitter_p99_ratio_baseline"] = base["jitter_p99_us"] / rt["jitter_p99_us"]
    rows = [
        ("load average (1 min) at the end", f"{figures['load_average_1m']:.2f}", "-",
         f"{os.cpu_count()} cores"),
        ("machine speed before / after the real-time runs (bench/machine.py)",
         "{} / {} us".format(*machine), "-", "this VM's drifts ~2x"),
        ("lockstep speed (sim s / wall s)", f"{speed['lockstep_speed_x']:.2f}x",
         f">= {TARGET_SPEED:g}x", verdict(speed["lockstep_speed_x"] >= TARGET_SPEED)),
        ("lockstep speed (sim s / CPU s)", f"{speed['lockstep_cpu_speed_x']:.2f}x",
         f">= {TARGET_SPEED:g}x", verdict(speed["lockstep_cpu_speed_x"] >= TARGET_SPEED)),
        ("  plant step+sample share", f"{speed['plant_share']:.0%}",
         "-", f"{speed['plant_wall_s_per_sim_s'] * 1e3:.0f} ms per sim s"),
        *[(f"  share (cProfile): {label}", f"{share:.0%}", "-",
           f"{share / speed['lockstep_cpu_speed_x'] * 1e3:.0f} ms CPU per sim s")
          for label, share in breakdown.items()],
        ("real time CPU share (emulator)", f"{rt['cpu_share']:.0%}", f"<= {TARGET_CPU:.0%}",
         verdict(rt["cpu_share"] <= TARGET_CPU)),
        ("SYNC rate at the host", f"{rt['syncs_per_s']:.0f}/s", "1000/s", ""),
        ("SYNC jitter p50", f"{rt['jitter_p50_us']:.0f} us", "-", ""),
        ("SYNC jitter p99", f"{rt['jitter_p99_us']:.0f} us", f"<= {p99_target:g} us",
         verdict(rt["jitter_p99_us"] <= p99_target)),
        ("SYNC jitter max", f"{rt['jitter_max_us']:.0f} us", "-", ""),
        ("  emulator's share: SYNC write lateness p50/p99/max",
         _late_text(rt["emulator_sync_write_late"]), "-",
         "held to its instant" if rt["emulator_sync_hold"] else "written when advanced"),
        ("  emulator's own stalls (over 20 ms: clock moved on)",
         f"{rt['emulator_stalls']}, {rt['emulator_stalled_ms'] or 0:.0f} ms", "-", ""),
        ("  emulator's wake-ups / timer sets per SYNC",
         f"{rt['emulator_wakeups_per_sync'] or 0:.2f} / "
         f"{rt['emulator_timer_sets_per_sync'] or 0:.2f}", "-", ""),
    ]
    if "perf_task_clock_us_per_sync" in rt:
        rows.append(("  emulator's task clock / context switches per SYNC (perf)",
                     f"{rt['perf_task_clock_us_per_sync']:.0f} us / "
                     f"{rt.get('perf_context_switches_per_sync', 0):.2f}", "-", ""))
    if args.trace is not None:
        causes = figures["rt_trace"]["jitter_top"]["causes"]
        rows.append(("  jitter top 1 % by cause (trace)",
                     ", ".join(f"{n} {label}" for label, n in causes.items()), "-", ""))
    if base is not None:
        rows += [
            ("baseline asyncio clock: p50/p99/max",
             f"{base['jitter_p50_us']:.0f}/{base['jitter_p99_us']:.0f}/"
             f"{base['jitter_max_us']:.0f} us", "-",
             f"p99 ratio {figures['jitter_p99_ratio_baseline']:.1f}x"),
            ("baseline asyncio clock: CPU share", f"{base['cpu_share']:.0%}", "-", ""),
            ("baseline asyncio clock: SYNC write lateness p50/p99/max",
             _late_text(base["emulator_sync_write_late"]), "-", ""),
        ]
    rows += [("real-time set-up: emulator", grant_text(rt["emulator_realtime"]), "-", ""),
             ("real-time set-up: bench host", grant_text(host_grant), "-", "")]
    emit("hil_mock emulator", figures, rows, as_json=args.json)


def _host_user_tuning() -> dict[str, Any]:
    """This process, the instrument, without ``--realtime``: the user tuning every command
    of the stack takes by default (the daemon's host among them: a 100 us fair-scheduler
    slice, the 200 us GIL switch interval, the GC out of its loop; no privilege), so the
    host's own wake-up is a tuned host's, as the emulator's is."""
    from fo_firmware_host.realtime import GcGuard, RealtimeRequest, apply_realtime

    grant = apply_realtime(RealtimeRequest.unprivileged(), gc_guard=GcGuard())
    for line in grant.refused:
        print(f"bench/emulator.py: warning: {line}", file=sys.stderr)
    return grant.as_dict()


def _host_realtime(priority: int) -> dict[str, Any]:
    """This process, the instrument, at SCHED_FIFO ``priority`` (memory locked, GC out of the
    loop); the emulators it starts do not inherit the policy (SCHED_RESET_ON_FORK: each asks
    for its own). The kernel's tty workers are the emulator's to raise: a second process
    rescanning them would only add its thread to this one."""
    from fo_firmware_host.realtime import GcGuard, RealtimeRequest, apply_realtime

    grant = apply_realtime(RealtimeRequest(policy="fifo", priority=priority, lock_memory=True,
                                           freeze_gc=True), gc_guard=GcGuard())
    if grant.scheduler is not None:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                              os.sched_param(priority))
    for line in grant.refused:
        print(f"bench/emulator.py: warning: {line}", file=sys.stderr)
    return grant.as_dict()


def _late_text(late: dict[str, float] | None) -> str:
    if late is None:
        return "not reported"
    return f"{late['p50_us']:.0f}/{late['p99_us']:.0f}/{late['max_us']:.0f} us"


if __name__ == "__main__":
    main()
