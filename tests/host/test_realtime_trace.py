"""bench/soak_trace.py: a late tick is blamed on what the kernel trace shows kept the loop
from running (a thread of its own holding the GIL, another real-time job, the work)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import soak_trace as st

LOOP, WRITER, EMU, OTHER, HOG = 100, 101, 200, 300, 400
PRIO = {LOOP: 79, WRITER: 98, EMU: 78, OTHER: 79, HOG: 120}
COMM = {LOOP: "python", WRITER: "python", EMU: "python", OTHER: "python", HOG: "python"}
N = 200
US = 1e-6
GIL_TICK, PREEMPTED_TICK, LAW_TICK = 50, 100, 150


def _run_and_trace() -> tuple[st.Run, st.Trace]:
    """200 ticks 1 ms apart: the emulator writes 50 us before each SYNC time, the loop reads
    30 us after it and sends 200 us later; three ticks take 600 us, each for a reason."""
    tr = st.Trace()
    tr.comm.update(COMM)
    tr.prio.update(PRIO)
    cpu_segments: dict[int, list[tuple[float, float, int, str]]] = {0: [], 1: []}
    t = 1.0 + np.arange(N) * 1e-3
    latency = np.full(N, 200 * US)
    compute = np.full(N, 60 * US)
    for k, tk in enumerate(t):
        cpu_segments[0].append((tk - 100 * US, tk - 50 * US, EMU, "S"))
        tr.writes[EMU].append(tk - 50 * US)
        tr.wakeups[EMU].append(tk - 100 * US)
        tr.reads[LOOP].append(tk + 30 * US)
        loop = cpu_segments[1]
        if k == GIL_TICK:  # asleep on the GIL while the telemetry writer runs
            loop.append((tk + 20 * US, tk + 100 * US, LOOP, "S"))
            cpu_segments[0].append((tk + 100 * US, tk + 400 * US, WRITER, "S"))
            loop.append((tk + 400 * US, tk + 630 * US, LOOP, "S"))
            tr.wakeups[LOOP] += [tk + 20 * US, tk + 400 * US]
            latency[k] = 600 * US
        elif k == PREEMPTED_TICK:  # runnable while another job's real-time thread runs
            loop.append((tk + 20 * US, tk + 100 * US, LOOP, "R"))
            loop.append((tk + 100 * US, tk + 400 * US, OTHER, "S"))
            loop.append((tk + 400 * US, tk + 630 * US, LOOP, "S"))
            tr.wakeups[LOOP].append(tk + 20 * US)
            latency[k] = 600 * US
        else:
            end = tk + (630 if k == LAW_TICK else 230) * US
            loop.append((tk + 20 * US, end, LOOP, "S"))
            tr.wakeups[LOOP].append(tk + 20 * US)
            if k == LAW_TICK:  # the law itself took 400 us more
                latency[k], compute[k] = 600 * US, 460 * US
    for cpu, segments in cpu_segments.items():
        segments.sort()
        prev, prev_state, last_end = HOG, "R", 0.0
        for start, end, tid, leaves in segments:
            if start > last_end and prev != HOG:  # the hog fills every gap
                tr.switches.append((last_end, cpu, prev, prev_state, HOG))
                prev, prev_state = HOG, "R"
            tr.switches.append((start, cpu, prev, prev_state, tid))
            prev, prev_state, last_end = tid, leaves, end
        tr.switches.append((last_end, cpu, prev, prev_state, HOG))
    tr.switches.sort()
    for times in (*tr.writes.values(), *tr.reads.values(), *tr.wakeups.values()):
        times.sort()
    tr.start = 0.5
    end = t + 30 * US + latency
    late = np.zeros(N, dtype=bool)
    late[[GIL_TICK, PREEMPTED_TICK, LAW_TICK]] = True
    run = st.Run(t, end, late, latency, compute, LOOP,
                 {LOOP: "MainThread", WRITER: "fo-telemetry"}, EMU, [EMU])
    return run, tr


def test_each_late_tick_is_blamed_on_what_kept_the_loop_from_running() -> None:
    run, tr = _run_and_trace()
    out = st.classify(tr, run)
    assert out["late"]["causes"] == {"host: GIL held by daemon fo-telemetry": 1,
                                     "host: preempted by python (rt20)": 1,
                                     "host: CPU, the law": 1}
    example = out["late"]["example"]["host: GIL held by daemon fo-telemetry"]
    assert example["tick"] == GIL_TICK and example["who_us"] == {"daemon fo-telemetry": 300}
    assert out["baseline_us"]["host"] == 200.0


def test_parse_reads_the_kernels_text(tmp_path: Path) -> None:
    """Each kind of event lands in its place; a thread's name and priority are the last
    seen (the emulator names its tick thread after it started); events before ``since``
    are left out."""
    text = (
        "  python-7203  [001] d..2. 70919.700000: sched_switch: prev_comm=python "
        "prev_pid=7203 prev_prio=120 prev_state=S ==> next_comm=swapper/1 next_pid=0 "
        "next_prio=120\n"
        "  python-7203  [000] d..2. 70919.754329: sched_switch: prev_comm=python "
        "prev_pid=7203 prev_prio=78 prev_state=S ==> next_comm=kworker/u8:2 next_pid=6888 "
        "next_prio=98\n"
        "  python-6888  [000] dNh6. 70919.754952: sched_wakeup: comm=python pid=7203 "
        "prio=78 target_cpu=000\n"
        "  kworker/u8:2-6888  [000] ..... 70919.754960: workqueue_execute_start: work "
        "struct 000000003c5f2f4b: function flush_to_ldisc\n"
        "  kworker/u8:2-6888  [000] ..... 70919.754961: workqueue_execute_start: work "
        "struct 000000003c5f2f4c: function vmstat_update\n"
        "  Web Content-42  [001] d..2. 70919.754970: sched_switch: prev_comm=Web Content "
        "prev_pid=42 prev_prio=120 prev_state=R ==> next_comm=hil_mock-tick next_pid=7203 "
        "next_prio=78\n"
        "  python-7203  [000] ..... 70919.754992: sys_read -> 0x8\n"
        "  hil_mock-tick-7203  [001] d..2. 70919.755000: sched_switch: prev_comm=hil_mock-tick "
        "prev_pid=7203 prev_prio=78 prev_state=R+ ==> next_comm=Web Content next_pid=42 "
        "next_prio=120\n"
        "  python-7203  [000] ..... 70919.755001: sys_write(fd: 5, buf: 7f00, count: 120)\n"
        "  python-7203  [000] d.... 70919.755101: page_fault_user: address=0x7f39 ip=0x7f3 "
        "error_code=0x7\n")
    (tmp_path / "trace.txt").write_text(text)
    tr = st.parse(tmp_path / "trace.txt", since=70919.75)
    sw = tr.switch_columns
    assert sw is not None
    assert sw.t.tolist() == [70919.754329, 70919.75497, 70919.755]
    assert sw.cpu.tolist() == [0, 1, 1] and sw.runnable.tolist() == [False, True, True]
    assert sw.prev.tolist() == [7203, 42, 7203] and sw.next.tolist() == [6888, 7203, 42]
    assert tr.prio[6888] == 98 and tr.comm[6888] == "kworker/u8:2"
    assert tr.comm[7203] == "hil_mock-tick" and tr.comm[42] == "Web Content"
    assert 0 not in tr.comm  # seen only before ``since``
    assert tr.wakeup_columns is not None
    assert [a.tolist() for a in tr.wakeup_columns] == [[70919.754952], [7203]]
    assert tr.ldisc == [(70919.75496, 6888)]
    assert tr.reads[7203] == [70919.754992] and tr.writes[7203] == [70919.755001]
    assert tr.faults[7203] == [70919.755101] and tr.start == 70919.754329
    assert tr.states(7203, 70919.754, 70919.7552) == [
        (70919.754329, 70919.754952, "sleep", 0), (70919.754952, 70919.75497, "wait", 0),
        (70919.75497, 70919.755, "run", 1)]
    ran = tr.ran(1, 70919.75, 70919.7552)
    assert ran == {7203: pytest.approx(30e-6), 42: pytest.approx(200e-6)}


TICK, EMU_MAIN, STUCK_TICK = 201, 200, 100


def test_the_emulators_tick_thread_writes_and_a_cpu_kept_from_it_is_named() -> None:
    """The emulator's writes come from its tick thread (``fo emulate`` holds the SYNCs'
    frames there), not its main thread: the writer is found by its writes. Woken but kept
    waiting 900 us by a normally scheduled program on its CPU (a kernel without full
    preemption), its write comes late and the tick is blamed on that program."""
    tr = st.Trace()
    tr.comm.update({LOOP: "python", TICK: "hil_mock-tick", EMU_MAIN: "python", HOG: "python"})
    tr.prio.update({LOOP: 79, TICK: 78, EMU_MAIN: 78, HOG: 120})
    t = 1.0 + np.arange(N) * 1e-3
    segments: dict[int, list[tuple[float, float, int, str]]] = {0: [], 1: []}
    end = np.empty(N)
    for k, tk in enumerate(t):
        run_at = tk + (800 if k == STUCK_TICK else -100) * US
        segments[0].append((run_at, run_at + 50 * US, TICK, "S"))
        tr.wakeups[TICK].append(tk - 100 * US)
        tr.writes[TICK].append(run_at + 50 * US)
        read = run_at + 130 * US  # the loop wakes 80 us after the write, reads 10 us later
        segments[1].append((read - 10 * US, read + 200 * US, LOOP, "S"))
        tr.wakeups[LOOP].append(read - 10 * US)
        tr.reads[LOOP].append(read)
        end[k] = read + 200 * US
    for cpu, segs in segments.items():
        prev, prev_state, last_end = HOG, "R", 0.0
        for start, stop, tid, leaves in sorted(segs):
            if start > last_end and prev != HOG:
                tr.switches.append((last_end, cpu, prev, prev_state, HOG))
                prev, prev_state = HOG, "R"
            tr.switches.append((start, cpu, prev, prev_state, tid))
            prev, prev_state, last_end = tid, leaves, stop
        tr.switches.append((last_end, cpu, prev, prev_state, HOG))
    tr.switches.sort()
    tr.start = 0.5
    late = (end - t) > 1e-3
    assert late.sum() == 1
    run = st.Run(t, end, late, np.full(N, 200 * US), np.full(N, 60 * US), LOOP,
                 {LOOP: "MainThread"}, EMU_MAIN, [EMU_MAIN, TICK])
    out = st.classify(tr, run)
    assert out["baseline_us"]["emulator"] == -50.0
    assert out["late"]["causes"] == {"emulator: rt kept waiting by python": 1}
    assert out["late"]["example"]["emulator: rt kept waiting by python"]["tick"] == STUCK_TICK


def test_a_skip_counts_once_as_a_period_without_commands() -> None:
    """bench/soak.py's ``skip_figures``: SYNC 5 skipped (the loop's tick for SYNC 6 is late
    for the skip, its commands on time), tick 8's commands after SYNC 9: three bad counts,
    two periods without timely commands."""
    from bench.soak import skip_figures

    t = 1.0 + np.array([0, 1, 2, 3, 4, 6, 7, 8, 9]) * 1e-3
    end = t + 300 * US
    end[7] = t[7] + 1.4e-3
    late = np.zeros(len(t), dtype=bool)
    late[[5, 7]] = True
    out = skip_figures(t, late, end, 1e-3)
    assert out["skips"] == 1 and out["skipped"] == 1 and out["late"] == 2
    assert out["late_on_time_after_skip"] == 1
    assert out["syncs_without_timely_commands"] == 2


WORKER, SLOW_TICK, FAULT_TICK = 300, 60, 120


def test_a_tty_worker_kept_waiting_and_page_faults_are_named() -> None:
    """The pty's workers flush each SYNC's frames 10 us after the emulator's write and the
    loop reads them 20 us later; once the worker waits 500 us behind the hog (woken at the
    write, switched in late): the delivery is blamed on it. Another tick's host stretch
    is 400 us longer, with the loop's page faults in it: blamed on those."""
    tr = st.Trace()
    tr.comm.update({WORKER: "kworker/u8:2", WORKER + 1: "kworker/u8:3", HOG: "python"})
    tr.prio.update({WORKER: 120, WORKER + 1: 120, HOG: 120})
    t = 1.0 + np.arange(N) * 1e-3
    latency = np.full(N, 200 * US)
    for k, tk in enumerate(t):
        wrote = tk - 50 * US
        flush = wrote + (500 if k == SLOW_TICK else 10) * US
        worker = WORKER + k % 2  # two workers by turns: the one of this write is blamed
        tr.writes[EMU].append(wrote)
        tr.wakeups[worker].append(wrote)
        tr.switches += [(flush, 0, HOG, "R", worker), (flush + 5 * US, 0, worker, "S", HOG)]
        tr.ldisc.append((flush, worker))
        tr.reads[LOOP].append(flush + 20 * US)
        if k == FAULT_TICK:
            latency[k] = 600 * US
            tr.faults[LOOP] += [flush + 100 * US, flush + 300 * US]
    arrive = np.array(tr.reads[LOOP])
    end = arrive + latency
    tr.start = 0.5
    late = np.zeros(N, dtype=bool)
    late[[SLOW_TICK, FAULT_TICK]] = True
    run = st.Run(t, end, late, latency, np.full(N, 60 * US), LOOP, {LOOP: "MainThread"}, EMU,
                 [EMU])
    out = st.classify(tr, run)
    assert out["late"]["causes"] == {"delivery: tty worker preempted by python": 1,
                                     "host: page faults": 1}
    example = out["late"]["example"]["delivery: tty worker preempted by python"]
    assert example["tick"] == SLOW_TICK and example["who_us"] == {"python": 500}
    assert out["late"]["example"]["host: page faults"]["faults"] == 2


def test_a_stretch_with_no_cpu_scheduling_is_a_machine_silence() -> None:
    """Switches on both CPUs every 0.5 ms but for one 3 ms stretch where neither CPU
    recorded anything (the hypervisor ran someone else): one silence over 1 ms and over
    2 ms; the late tick whose SYNC-to-commands span holds it is counted, the other not."""
    tr = st.Trace()
    for k in range(40):
        t0 = 1.0 + k * 0.5e-3
        if 1.0100 < t0 < 1.0130:
            continue  # the silence: 1.0100 -> 1.0130 (the next event at 1.0130)
        tr.switches.append((t0, k % 2, LOOP, "S", HOG))
    t = np.array([1.0005, 1.0095, 1.0150])
    end = t + np.array([200e-6, 3.6e-3, 1.2e-3])
    late = np.array([False, True, True])
    run = st.Run(t, end, late, end - t, np.full(3, 60e-6), LOOP, {LOOP: "MainThread"}, EMU,
                 [EMU])
    quiet = st.silences(tr, float(t[0]), float(end[-1]))
    assert quiet.shape == (1, 2) and quiet[0] == pytest.approx([1.0100, 1.0130])
    out = st.silence_figures(tr, run)
    assert out == {"over_1_ms": 1, "over_2_ms": 1, "max_ms": 3.0, "late_ticks_held": 1,
                   "late_ticks": 2}
