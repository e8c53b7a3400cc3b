"""Real-time set-up: refusals are one line each and nothing else changes; grants are real."""

from __future__ import annotations

import argparse
import gc
import json
import os
import re
import subprocess
import sys
import time
import weakref
from pathlib import Path

import pytest

from fo_firmware_host.daemon.config import RealtimeSettings
from fo_firmware_host.realtime import (
    FAIR_SLICE_S,
    OTHER_THREADS_PRIORITY,
    SWITCH_INTERVAL_S,
    GcGuard,
    RealtimeGrant,
    RealtimeRequest,
    add_arguments,
    apply_realtime,
    fifo_while,
    placement,
    request_from_args,
)

ROOT = Path(__file__).resolve().parents[2]


def test_refused_parts_are_one_line_each_and_work_goes_on() -> None:
    grant = apply_realtime(RealtimeRequest(policy="fifo", priority=500, cpus=(999,)))
    assert not grant.granted
    assert grant.scheduler is None and grant.cpus is None
    assert len(grant.refused) == 2
    assert "priority 500" in grant.refused[0] and "\n" not in grant.refused[0]
    assert "[999]" in grant.refused[1]
    json.dumps(grant.as_dict(), allow_nan=False)


def test_empty_request_asks_for_nothing() -> None:
    assert RealtimeRequest().empty
    grant = apply_realtime(RealtimeRequest())
    assert grant.granted and grant.scheduler is None and not grant.memory_locked


def test_full_request_in_a_child_process() -> None:
    """SCHED_FIFO as root is granted (or refused with a reason where it is not)."""
    code = (
        "import json, os\n"
        "from fo_firmware_host.realtime import RealtimeRequest, apply_realtime\n"
        "g = apply_realtime(RealtimeRequest.full(priority=5, cpus=(0,)))\n"
        "print(json.dumps({'grant': g.as_dict(), 'policy': os.sched_getscheduler(0),"
        " 'cpus': sorted(os.sched_getaffinity(0))}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=30, check=True)
    report = json.loads(out.stdout)
    grant = report["grant"]
    if grant["scheduler"] is not None:
        assert grant["scheduler"] == "fifo:5"
        assert report["policy"] == 1  # SCHED_FIFO
    else:
        assert any("SCHED_FIFO" in line for line in grant["refused"])
    assert report["cpus"] == [0]
    assert grant["gc_frozen"] is True


def test_gc_guard_keeps_collection_out_until_idle() -> None:
    guard = GcGuard(full_every=2, young=0)
    try:
        guard.arm()
        assert not gc.isenabled()
        guard.idle()
        guard.idle()
        assert guard.collections == 2
        assert gc.get_freeze_count() > 0
    finally:
        guard.disarm()
    assert gc.isenabled() and gc.get_freeze_count() == 0  # nothing left frozen


def test_gc_guard_with_young_collects_once_enough_objects_live() -> None:
    """``young``: no collection while few objects were made; a cycle of garbage is
    collected once the youngest generation holds ``young`` objects."""
    guard = GcGuard(full_every=10**6, young=500)
    try:
        guard.arm()
        for _ in range(20):
            [(i,) for i in range(50)]  # made and freed within the call: nothing left young
            guard.idle()
        assert guard.collections == 0
        cycle: list[object] = []
        cycle.append(cycle)
        probe = weakref.ref(_Node(cycle))
        del cycle
        kept = [[i] for i in range(600)]  # live objects: the generation fills
        guard.idle()
        assert guard.collections == 1 and probe() is None  # the garbage cycle went
        del kept
    finally:
        guard.disarm()


def test_gc_guard_collects_the_older_generations_on_their_own_schedule() -> None:
    """The middle generation every ``middle_every`` idle calls (a garbage cycle that
    outlived a young collection goes there), everything every ``full_every`` (rarely: a
    full collection also empties the interpreter's free lists)."""
    seen: list[int] = []

    def watch(phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            seen.append(info["generation"])

    guard = GcGuard(full_every=6, young=10**9, middle_every=3)
    gc.callbacks.append(watch)
    try:
        guard.arm()
        cycle: list[object] = []
        cycle.append(cycle)
        node = _Node(cycle)
        probe = weakref.ref(node)
        gc.collect(0)  # alive at a young collection: now in the middle generation
        del cycle, node  # garbage there
        seen.clear()
        guard.idle()
        guard.idle()
        assert seen == [] and probe() is not None
        guard.idle()
        assert seen == [1] and probe() is None
        for _ in range(3):
            guard.idle()
        assert seen == [1, 2] and guard.collections == 2
    finally:
        gc.callbacks.remove(watch)
        guard.disarm()


class _Node:
    def __init__(self, other: object) -> None:
        self.me, self.other = self, other


@pytest.mark.parametrize("argv, policy, cpus, tuned", [
    ([], None, None, True),
    (["--no-user-tuning"], None, None, False),
    (["--realtime"], "fifo", None, False),
    (["--rt-policy", "rr", "--cpus", "1,0"], "rr", (0, 1), False),
])
def test_arguments(argv: list[str], policy: str | None, cpus: tuple[int, ...] | None,
                   tuned: bool) -> None:
    """Without a real-time policy a command asks for the user tuning (best effort) unless
    told not to; with one, for the whole real-time set-up and no fair slice."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    request = request_from_args(parser.parse_args(argv))
    assert request.policy == policy and request.cpus == cpus
    assert request.lock_memory == (policy is not None)
    assert (request.kernel_workers is not None) == (policy is not None)
    assert (request.other_threads is not None) == (policy is not None)
    assert (request.switch_interval_s is not None) == (policy is not None or tuned)
    assert (request.fair_slice_s is not None) == tuned == request.best_effort
    assert not request.freeze_gc or policy is not None


def test_config_user_tuning_is_the_default_under_normal_scheduling() -> None:
    """The daemon's [realtime] defaults ask for the slice and the switch interval; a policy
    or ``user_tuning = false`` leaves them out."""
    tuned = RealtimeSettings().request()
    assert tuned.fair_slice_s == FAIR_SLICE_S and tuned.switch_interval_s == SWITCH_INTERVAL_S
    assert tuned.best_effort and tuned.freeze_gc
    assert RealtimeSettings(user_tuning=False).request().fair_slice_s is None
    fifo = RealtimeSettings(policy="fifo").request()
    assert fifo.fair_slice_s is None and fifo.switch_interval_s is None


def test_best_effort_slice_refused_is_not_a_refusal() -> None:
    """A default slice the kernel does not take (here: under SCHED_FIFO) is left out
    silently; asked for explicitly it is one refused line."""
    with fifo_while(5) as granted:
        if not granted:
            pytest.skip("SCHED_FIFO not allowed here")
        quiet = apply_realtime(RealtimeRequest(fair_slice_s=100e-6, best_effort=True))
        loud = apply_realtime(RealtimeRequest(fair_slice_s=100e-6))
    assert quiet.granted and quiet.fair_slice_s is None
    assert not loud.granted and len(loud.refused) == 1 and "slice" in loud.refused[0]


def test_config_threads_key_asks_for_the_other_threads() -> None:
    assert RealtimeSettings().request().other_threads is None
    request = RealtimeSettings(policy="fifo", threads=True).request()
    assert request.other_threads == OTHER_THREADS_PRIORITY
    assert request.switch_interval_s is not None and request.switch_interval_s < 0.005


def test_other_threads_share_the_gil_so_they_go_real_time_too() -> None:
    """In a child: a thread started before the set-up is SCHED_FIFO 3 after it, the caller
    keeps its own policy, the switch interval is the one asked for (or one refusal line)."""
    code = (
        "import json, os, sys, threading\n"
        "from fo_firmware_host.realtime import RealtimeRequest, apply_realtime\n"
        "ev = threading.Event()\n"
        "t = threading.Thread(target=ev.wait, daemon=True)\n"
        "t.start()\n"
        "g = apply_realtime(RealtimeRequest(other_threads=3, switch_interval_s=0.0002))\n"
        "print(json.dumps({'grant': g.as_dict(), 'me': os.sched_getscheduler(0),"
        " 'other': os.sched_getscheduler(t.native_id),"
        " 'other_prio': os.sched_getparam(t.native_id).sched_priority,"
        " 'switch': sys.getswitchinterval()}))\n"
        "ev.set()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=30, check=True)
    report = json.loads(out.stdout)
    grant = report["grant"]
    assert report["switch"] == pytest.approx(0.0002)
    assert grant["switch_interval_s"] == pytest.approx(0.0002)
    assert report["me"] == os.SCHED_OTHER
    if grant["other_threads"] is None:
        assert len(grant["refused"]) == 1 and "other threads" in grant["refused"][0]
        return
    assert grant["other_threads"] == "fifo:3 (1 threads)"
    assert report["other"] == os.SCHED_FIFO and report["other_prio"] == 3


def test_placement_gives_the_emulator_a_cpu_and_a_priority_above_the_loop() -> None:
    cpus = sorted(os.sched_getaffinity(0))
    place = placement(20)
    assert (place.emulator_priority, place.loop_priority) == (21, 20)
    if len(cpus) >= 2:
        assert place.emulator_cpus == (cpus[0],) and place.loop_cpus == (cpus[-1],)
        assert place.emulator_args() == ["--realtime", "--rt-priority", "21",
                                         "--cpus", str(cpus[0])]
    else:
        assert place.emulator_cpus is None and place.loop_cpus is None
    loose = placement(20, pin=False)
    assert loose.loop_cpus is None and loose.loop_args() == ["--realtime", "--rt-priority", "20"]
    json.dumps(place.as_dict(), allow_nan=False)


def test_no_kernel_workers_flag() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    request = request_from_args(parser.parse_args(["--realtime", "--no-rt-kernel-workers"]))
    assert request.policy == "fifo" and request.kernel_workers is None


_HOLDER = (
    "import json, os, sys\n"
    "from fo_firmware_host.realtime import (KernelWorkers, RealtimeRequest,"
    " _unbound_workers, apply_realtime)\n"
    "KernelWorkers.HOLDERS = sys.argv[1]\n"
    "g = apply_realtime(RealtimeRequest(kernel_workers=1))\n"
    "tids = _unbound_workers()\n"
    "print(json.dumps({'grant': g.as_dict(), 'tids': tids,"
    " 'raised': sorted(KernelWorkers._raised),"
    " 'fifo': [os.sched_getscheduler(t) == os.SCHED_FIFO for t in tids]}), flush=True)\n"
    "sys.stdin.readline()\n"
)


def _fifo_now(tids: list[int]) -> list[bool]:
    out = []
    for tid in tids:
        try:
            out.append(os.sched_getscheduler(tid) == os.SCHED_FIFO)
        except ProcessLookupError:
            continue
    return out


def test_kernel_workers_raised_while_the_process_runs_and_put_back_at_exit(tmp_path: Path
                                                                          ) -> None:
    """A child raises the kernel's kworker/u* threads to SCHED_FIFO 1 and exits; they are
    SCHED_FIFO while it runs and the ones it raised are back to normal scheduling after (or
    refused, one line). Workers another real-time process raised are not the child's to
    put back (a shared machine)."""
    out = subprocess.run([sys.executable, "-c", _HOLDER, str(tmp_path / "holders.json")],
                         cwd=ROOT, capture_output=True, text=True, timeout=30, check=True,
                         input="\n")
    report = json.loads(out.stdout)
    grant = report["grant"]
    if grant["kernel_workers"] is None:
        assert len(grant["refused"]) == 1 and "kernel tty workers" in grant["refused"][0]
        return
    assert report["tids"] and all(report["fifo"])
    assert set(report["raised"]) <= set(report["tids"])
    assert not any(_fifo_now(report["raised"]))


def test_kernel_workers_stay_raised_until_the_last_holder_exits(tmp_path: Path) -> None:
    """Two real-time processes (the emulator, then the daemon): when the one that raised
    the workers exits first they stay raised for the other; the last one out puts back
    every worker either raised."""
    holders = str(tmp_path / "holders.json")
    procs = [subprocess.Popen([sys.executable, "-c", _HOLDER, holders], cwd=ROOT,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
             for _ in range(2)]
    try:
        reports = []
        for proc in procs:  # one after the other: the first raises, the second finds them
            assert proc.stdout is not None
            reports.append(json.loads(proc.stdout.readline()))
        if reports[0]["grant"]["kernel_workers"] is None:
            pytest.skip("kernel workers refused: " + "; ".join(reports[0]["grant"]["refused"]))
        raised = sorted(set(reports[0]["raised"]) | set(reports[1]["raised"]))
        if not raised:
            pytest.skip("every worker was SCHED_FIFO already (another real-time process)")
        first, second = procs
        assert first.stdin is not None and second.stdin is not None
        first.stdin.write("\n")
        first.stdin.flush()
        assert first.wait(timeout=30) == 0
        assert all(_fifo_now(raised))  # the raiser left: the second still holds them
        assert json.loads(Path(holders).read_text())["holders"] == [second.pid]
        second.stdin.write("\n")
        second.stdin.flush()
        assert second.wait(timeout=30) == 0
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert not any(_fifo_now(raised))
    assert json.loads(Path(holders).read_text()) == {"holders": [], "raised": []}


@pytest.mark.parametrize("argv", [["--rt-priority", "0"], ["--rt-priority", "x"],
                                  ["--cpus", "a"], ["--cpus", "-1"],
                                  ["--cpu-latency-us", "-1"], ["--cpu-latency-us", "x"],
                                  ["--cpu-latency-us", str(2**31)]])  # the kernel's s32
def test_bad_arguments_are_usage_errors(argv: list[str]) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(argv)


@pytest.mark.parametrize("seconds", [100e-6, 100 * 1e-6])  # the second is 99.99...e-6
def test_fair_slice_is_one_line_when_refused(seconds: float) -> None:
    """An unprivileged part: granted where the kernel takes a slice request (Linux >= 6.12),
    else one refusal line and work goes on (asked in a thread of its own: it is per
    thread). A float a hair under the kernel's 100 us minimum asks for 100 us, not 99 999
    ns (which the kernel would raise to its minimum: read back unequal, refused)."""
    import threading

    out: list[RealtimeGrant] = []
    t = threading.Thread(target=lambda: out.append(
        apply_realtime(RealtimeRequest(fair_slice_s=seconds))))
    t.start()
    t.join(10)
    (grant,) = out
    release = tuple(int(n) for n in re.findall(r"\d+", os.uname().release)[:2])
    if grant.refused:
        assert release < (6, 12)  # a kernel that takes no slice request
        assert len(grant.refused) == 1 and "slice 100 us refused" in grant.refused[0]
        assert grant.fair_slice_s is None
    else:
        assert grant.fair_slice_s == pytest.approx(100e-6)
        assert grant.as_dict()["fair_slice_s"] == pytest.approx(100e-6)


def test_the_fair_slice_leaves_the_other_threads_real_time_policy() -> None:
    """``[realtime] threads = true`` without a policy (user tuning on, the default): the
    other threads raised to SCHED_FIFO stay there when the fair-scheduler slice is asked
    for every thread afterwards (it is a normal-scheduling request: for those alone)."""
    code = (
        "import json, os, threading\n"
        "from fo_firmware_host.daemon.config import RealtimeSettings\n"
        "from fo_firmware_host.realtime import apply_realtime\n"
        "ev = threading.Event()\n"
        "t = threading.Thread(target=ev.wait, daemon=True)\n"
        "t.start()\n"
        "r = RealtimeSettings(threads=True).request()\n"
        "assert r.other_threads is not None and r.fair_slice_s is not None\n"
        "g = apply_realtime(r)\n"
        "print(json.dumps({'grant': g.as_dict(), 'other': os.sched_getscheduler(t.native_id)}))\n"
        "ev.set()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=30, check=True)
    report = json.loads(out.stdout)
    if report["grant"]["other_threads"] is None:
        pytest.skip("SCHED_FIFO refused here")
    assert report["other"] == os.SCHED_FIFO


def _cpus_allowed(pid: int, tid: int | None = None) -> list[int]:
    """A thread's CPU affinity as the kernel reports it (``Cpus_allowed_list``)."""
    path = f"/proc/{pid}/status" if tid is None else f"/proc/{pid}/task/{tid}/status"
    for line in Path(path).read_text().splitlines():
        if line.startswith("Cpus_allowed_list:"):
            out: list[int] = []
            for part in line.split(":", 1)[1].strip().split(","):
                lo, _, hi = part.partition("-")
                out += range(int(lo), int(hi or lo) + 1)
            return out
    raise AssertionError(f"no Cpus_allowed_list in {path}")


_HELPER = "import threading, sys; threading.Thread(target=sys.stdin.read).start(); sys.stdin.read()"


def test_helper_processes_go_off_the_loops_cpu() -> None:
    """``cpus`` with ``helpers_elsewhere``: the caller on its CPU, every thread of each
    helper process on the others (read back from /proc), the grant says where."""
    usable = sorted(os.sched_getaffinity(0))
    if len(usable) < 2:
        pytest.skip("one CPU: nowhere else to put the helpers")
    helper = subprocess.Popen([sys.executable, "-c", _HELPER], stdin=subprocess.PIPE)
    code = (
        "import json, sys\n"
        "from fo_firmware_host.realtime import RealtimeRequest, apply_realtime\n"
        f"g = apply_realtime(RealtimeRequest.unprivileged(({usable[-1]},)),"
        f" helpers=[{helper.pid}])\n"
        "print(json.dumps(g.as_dict()))\n"
    )
    try:
        for _ in range(100):  # its second thread started
            if len(os.listdir(f"/proc/{helper.pid}/task")) >= 2:
                break
            time.sleep(0.05)
        child = subprocess.Popen([sys.executable, "-c", code + "sys.stdin.read()\n"], cwd=ROOT,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout is not None
            grant = json.loads(child.stdout.readline())
            assert _cpus_allowed(child.pid) == [usable[-1]]
        finally:
            child.communicate("", timeout=30)
        assert grant["granted"] and grant["cpus"] == [usable[-1]]
        assert grant["helper_cpus"] == usable[:-1] and grant["helpers"] == 1
        tasks = os.listdir(f"/proc/{helper.pid}/task")
        assert len(tasks) >= 2
        assert all(_cpus_allowed(helper.pid, int(t)) == usable[:-1] for t in tasks)
    finally:
        helper.communicate(b"", timeout=30)


def _per_cpu_kernel_thread() -> int | None:
    """A kernel thread bound to its CPU (``migration/0``: nobody may move it), or None."""
    with open("/proc/2/task/2/children") as f:
        for pid in f.read().split():
            try:
                if Path(f"/proc/{pid}/comm").read_text().startswith("migration/"):
                    return int(pid)
            except OSError:
                continue
    return None


def test_helper_processes_refused_is_one_line() -> None:
    """A helper that may not be moved (a per-CPU kernel thread): one refusal line, the
    loop's own CPU still granted, the helper left as it was."""
    usable = sorted(os.sched_getaffinity(0))
    target = _per_cpu_kernel_thread()
    if len(usable) < 2 or target is None:
        pytest.skip("one CPU, or no per-CPU kernel thread to try")
    before = _cpus_allowed(target)
    code = (
        "import json\n"
        "from fo_firmware_host.realtime import RealtimeRequest, apply_realtime\n"
        f"g = apply_realtime(RealtimeRequest(cpus=({usable[-1]},), helpers_elsewhere=True),"
        f" helpers=[{target}])\n"
        "print(json.dumps(g.as_dict()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=30, check=True)
    grant = json.loads(out.stdout)
    assert grant["cpus"] == [usable[-1]] and grant["helper_cpus"] is None
    assert len(grant["refused"]) == 1 and "helper processes" in grant["refused"][0]
    assert "\n" not in grant["refused"][0]
    assert _cpus_allowed(target) == before


def test_a_helper_refused_leaves_the_others_moved_and_said_so() -> None:
    """One helper that may not be moved (a per-CPU kernel thread) before one that may: the
    second is still moved, the grant counts it and says where, and the refusal is one
    line (the grant used to say none was moved, and stop at the first refusal)."""
    usable = sorted(os.sched_getaffinity(0))
    target = _per_cpu_kernel_thread()
    if len(usable) < 2 or target is None:
        pytest.skip("one CPU, or no per-CPU kernel thread to try")
    helper = subprocess.Popen([sys.executable, "-c", _HELPER], stdin=subprocess.PIPE)
    code = (
        "import json\n"
        "from fo_firmware_host.realtime import RealtimeRequest, apply_realtime\n"
        f"g = apply_realtime(RealtimeRequest(cpus=({usable[-1]},), helpers_elsewhere=True),"
        f" helpers=[{target}, {helper.pid}])\n"
        "print(json.dumps(g.as_dict()))\n"
    )
    try:
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                             text=True, timeout=30, check=True)
        grant = json.loads(out.stdout)
        assert grant["helpers"] == 1 and grant["helper_cpus"] == usable[:-1]
        assert len(grant["refused"]) == 1 and "helper processes" in grant["refused"][0]
        assert _cpus_allowed(helper.pid) == usable[:-1]
    finally:
        helper.communicate(b"", timeout=30)


def test_cpus_in_the_config_move_the_helpers_too() -> None:
    assert RealtimeSettings(cpus=(1,)).request().helpers_elsewhere
    assert not RealtimeSettings().request().helpers_elsewhere
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    for argv in (["--cpus", "1"], ["--realtime", "--cpus", "1"],
                 ["--no-user-tuning", "--cpus", "1"]):
        assert request_from_args(parser.parse_args(argv)).helpers_elsewhere
    assert not request_from_args(parser.parse_args([])).helpers_elsewhere


_READ_LATENCY = ("import os, sys; fd = os.open('/dev/cpu_dma_latency', os.O_RDONLY); "
                 "print(int.from_bytes(os.read(fd, 4), sys.byteorder, signed=True))")


def _machine_cpu_latency() -> int:
    """The machine's CPU wake-up latency bound now, read in a process of its own."""
    out = subprocess.run([sys.executable, "-c", _READ_LATENCY], capture_output=True,
                         text=True, timeout=30, check=True)
    return int(out.stdout)


def test_cpu_latency_is_held_while_the_process_runs_and_dropped_at_exit() -> None:
    """The PM QoS request is the kernel's: held by the open file, visible machine-wide,
    gone when the process ends (root only; elsewhere one refusal line naming the file).
    The machine's bound is the lowest request of any process: another's at 7 us or less
    (an emulator's ``--cpu-latency-us 0``) hides ours, and its drop then goes unseen."""
    before = _machine_cpu_latency() if os.access("/dev/cpu_dma_latency", os.R_OK) else None
    code = (
        "import json, sys\n"
        "from fo_firmware_host.realtime import RealtimeRequest, apply_realtime\n"
        "g = apply_realtime(RealtimeRequest(cpu_latency_us=7))\n"
        "print(json.dumps(g.as_dict()), flush=True)\n"
        "sys.stdin.read()\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        grant = json.loads(proc.stdout.readline())
        if grant["cpu_latency_us"] is None:
            assert len(grant["refused"]) == 1
            assert "/dev/cpu_dma_latency" in grant["refused"][0]
            return
        assert grant["cpu_latency_us"] == 7 and grant["granted"]
        assert _machine_cpu_latency() <= 7
    finally:
        proc.communicate("", timeout=30)
    if before is not None and before > 7:
        assert _machine_cpu_latency() > 7


def test_cpu_latency_refused_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path
                                         ) -> None:
    import fo_firmware_host.realtime as realtime

    missing = tmp_path / "no-such-dir" / "cpu_dma_latency"
    monkeypatch.setattr(realtime, "CPU_LATENCY_FILE", str(missing))
    monkeypatch.setattr(realtime, "_cpu_latency_fd", None)
    grant = apply_realtime(RealtimeRequest(cpu_latency_us=0))
    assert grant.cpu_latency_us is None
    assert len(grant.refused) == 1 and str(missing) in grant.refused[0]
    assert "\n" not in grant.refused[0]


def test_a_cpu_latency_beyond_the_kernels_range_is_refused_not_raised(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The request is an s32: a larger one is one refusal line (it used to raise
    ``OverflowError`` out of ``apply_realtime``)."""
    import fo_firmware_host.realtime as realtime

    file = tmp_path / "cpu_dma_latency"
    file.write_bytes(b"")
    monkeypatch.setattr(realtime, "CPU_LATENCY_FILE", str(file))
    monkeypatch.setattr(realtime, "_cpu_latency_fd", None)
    grant = apply_realtime(RealtimeRequest(cpu_latency_us=2**31))
    assert grant.cpu_latency_us is None
    assert len(grant.refused) == 1 and "CPU wake-up latency" in grant.refused[0]
    assert file.read_bytes() == b""
    fd = realtime._cpu_latency_fd
    if fd is not None:
        os.close(fd)


def test_cpu_latency_from_the_flag_and_the_config() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    for argv in ([], ["--realtime"], ["--no-user-tuning"]):
        request = request_from_args(parser.parse_args([*argv, "--cpu-latency-us", "0"]))
        assert request.cpu_latency_us == 0 and not request.empty
        assert request_from_args(parser.parse_args(argv)).cpu_latency_us is None
    assert RealtimeSettings(cpu_latency_us=0).request().cpu_latency_us == 0
    assert RealtimeSettings().request().cpu_latency_us is None
