"""The session pump's CPU per 1 kHz cycle, replayed from recorded emulator wire bytes.

How it works. *Record*: the emulated module (``emu://``, serial kind, lockstep:
deterministic for a seed) is run through connect, NMT start and ``--cycles``
cycles of commands; every byte it puts on the wire to the host is captured
with its module time (the adapter's byte filter) and cut into the bytes of
each SYNC period. *Replay*: the bytes go through the host's real read path:
written to a real pty, read by :class:`~fo_firmware_host.link.serial_link.SerialAdapter`
in the event loop, deframed, decoded, folded into the module core; each
cycle is ``session.next_feedback()`` -> ``FeedbackArrays.take`` ->
``session.send_commands`` (framed and written back on the pty), as the
daemon's loop does. All bytes of a SYNC period are written at once (one read
per cycle: the daemon under load reads about that; a quiet one reads more
often). CPU is ``time.process_time`` (this process alone, so other load on
the machine barely moves it). The harness's own pty writes and reads are
measured alone and reported apart. *Stages*: the same bytes through each
pure stage alone (deframe, decode, core, arrays, command encode), so the
breakdown does not depend on the event loop; where the checkout has
``Deframer.feed_runs``, deframe and core take its runs as the serial link
does (decode stays the per-record decode, for reference: the run path has none);
deframe and command encode use the compiled framing where the checkout has it
(``link/cframing.py``), as its serial link does.

*Instructions* (``instructions``): the replay of N and of 2N cycles, each in
its own process under ``valgrind --tool=callgrind``; their difference over N
is the user-space instructions per cycle, which other load does not move (the
kernel's share of the pty reads and writes is not in it).

The replay runs against another checkout too (``--against DIR``: the same
script in a subprocess with DIR first on the path, on the same recording).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fo_firmware_host.link import LinkStats, open_link
from fo_firmware_host.link.emu import open_emu
from fo_firmware_host.module.arrays import FeedbackArrays
from fo_firmware_host.module.core import ModuleCore
from fo_firmware_host.session import ModuleSession, make_command
from hil_mock.bus import Direction
from hil_mock.server import open_pty
from protocol import codec, framing
from protocol.link_url import parse_link

BOARDS, AXES, PERIOD = 6, 4, 0.001
#: cycles at the start of the replay not timed (caches, first slots)
WARMUP = 100


def record(cycles: int, seed: int = 5) -> dict[str, Any]:
    """Wire bytes module -> host: ``prefix`` (connect and start) and one bytes per SYNC period."""
    return asyncio.run(_record(cycles, seed))


async def _record(cycles: int, seed: int) -> dict[str, Any]:
    captured: list[tuple[float, bytes]] = []
    link: Any = None

    def tap(data: bytes, direction: Any) -> bytes:
        if direction is Direction.TO_HOST:
            captured.append((link.module.t, data))
        return data

    link = await open_emu(parse_link(f"emu://?seed={seed}"), byte_filter=tap)
    session = ModuleSession(link, boards=range(1, BOARDS + 1), sync_hz=1 / PERIOD)
    try:
        await session.connect(1.0)
        await session.start()
        result = await session.cycle()
        commands = [make_command(n, [0.05] * AXES) for n in session.nodes()]
        result = await session.cycle(commands)
        start_t = result.t_sync + PERIOD / 2  # from the middle of a period: SYNC first
        for _ in range(cycles + 1):
            await session.cycle(commands)
    finally:
        await session.close()
    prefix = b"".join(d for t, d in captured if t < start_t)
    periods: list[bytearray] = [bytearray() for _ in range(cycles)]
    for t, data in captured:
        k = int((t - start_t) / PERIOD)
        if t >= start_t and k < cycles:
            periods[k] += data
    return {"prefix": _b64(prefix), "periods": [_b64(bytes(p)) for p in periods]}


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def _bytes(recording: dict[str, Any]) -> tuple[bytes, list[bytes]]:
    return (base64.b64decode(recording["prefix"]),
            [base64.b64decode(p) for p in recording["periods"]])


# ---------------------------------------------------------------- the replay


def replay_cycles(recording: dict[str, Any], cycles: int) -> None:
    """The replay of the first ``cycles`` periods after the warm-up, once, without the
    harness's own measurement (what ``instructions`` counts)."""
    prefix, periods = _bytes(recording)
    asyncio.run(_replay(prefix, periods[:WARMUP + cycles], harness=False))


def replay(recording: dict[str, Any], repeat: int = 3) -> dict[str, float]:
    """CPU us per cycle through the real read path, and the harness's own share (the
    run of least CPU of ``repeat``)."""
    runs = [asyncio.run(_replay(*_bytes(recording))) for _ in range(repeat)]
    return min(runs, key=lambda r: r["cycle_us"])


def _drain(fd: int) -> None:
    try:
        while os.read(fd, 65536):
            pass
    except BlockingIOError:
        pass


async def _replay(prefix: bytes, periods: list[bytes], harness: bool = True
                  ) -> dict[str, float]:
    master, slave, path = open_pty()
    try:
        link = await open_link(f"serial://{path}?baud=2000000")
        session = ModuleSession(link, boards=range(1, BOARDS + 1), sync_hz=1 / PERIOD,
                                host_sync=False, sync_timeout=1.0, feedback_timeout=1.0)
        try:
            os.write(master, prefix)  # after the open: pyserial flushes stale input
            await session.connect(30.0)  # returns once every board is known (slow: valgrind)
            await asyncio.sleep(0.2)  # the rest of the prefix read, and all its SYNCs taken:
            while len(link.inbox) or session.core.has_sync():  # from now on one read a period
                await session.next_feedback()
            arrays = FeedbackArrays(session.nodes(), AXES, BOARDS * AXES, PERIOD)
            commands = [make_command(n, [0.05] * AXES) for n in session.nodes()]
            complete = 0
            t0 = 0.0
            for k, data in enumerate(periods):
                if k == WARMUP:
                    t0 = time.process_time()
                if os.write(master, data) != len(data):
                    raise SystemExit("the pty took a period's bytes only in part")
                result = await session.next_feedback()
                arrays.take(result)
                await session.send_commands(commands)
                _drain(master)
                complete += not result.missing and k >= WARMUP
            cpu = time.process_time() - t0
            framing_stats = session.stats.framing()
        finally:
            await session.close()
        harness_us = _harness(master, slave, periods) if harness else 0.0
    finally:
        os.close(master)
        os.close(slave)
    n = len(periods) - WARMUP
    if framing_stats.get("crc_errors") or complete < n:
        raise SystemExit(f"replay went wrong: {complete}/{n} complete, {framing_stats}")
    return {"cycle_us": cpu / n * 1e6, "harness_us": harness_us}


def _harness(master: int, slave: int, periods: list[bytes]) -> float:
    """CPU us per cycle of the replay's own pty traffic (write, read back, drain)."""
    t0 = time.process_time()
    for data in periods[WARMUP:]:
        os.write(master, data)
        os.write(slave, data[:120])  # about one tick of commands
        _drain(slave)
        _drain(master)
    return (time.process_time() - t0) / (len(periods) - WARMUP) * 1e6


# ---------------------------------------------------------------- the stages


def stages(recording: dict[str, Any], repeat: int = 3) -> dict[str, float]:
    """CPU us per cycle of each pure stage alone (best of ``repeat``)."""
    prefix, periods = _bytes(recording)
    best: dict[str, float] = {}
    for _ in range(repeat):
        for name, us in _stages_once(prefix, periods).items():
            best[name] = min(us, best.get(name, us))
    return best


def _timed(fn: Callable[[], Any], n: int) -> float:
    t0 = time.process_time()
    fn()
    return (time.process_time() - t0) / n * 1e6


def _host_framing() -> tuple[Callable[[], Any], Any]:
    """The host's deframer factory and command framer: the compiled ones where the
    checkout has them (``link/cframing.py``), else the Python deframer and no framer."""
    try:
        from fo_firmware_host.link import cframing
    except ImportError:  # an older checkout
        return framing.Deframer, None
    return cframing.make_deframer, cframing.command_framer()


def _stages_once(prefix: bytes, periods: list[bytes]) -> dict[str, float]:
    n = len(periods)
    make_deframer, framer = _host_framing()
    deframer = make_deframer()
    deframer.feed(prefix)
    batches: list[list[Any]] = []
    out: dict[str, float] = {}
    feed = getattr(deframer, "feed_runs", deframer.feed)  # runs where the checkout has them
    out["deframe"] = _timed(lambda: batches.extend(feed(p) for p in periods), n)
    decode = codec.decode
    records = [framing.Deframer().feed(p) for p in periods]
    out["decode"] = _timed(lambda: [[decode(r) for r in b] for b in records], n)

    session_core = ModuleCore(LinkStats(), expected=range(1, BOARDS + 1),
                              sync_period=PERIOD)
    for record in framing.Deframer().feed(prefix):
        session_core.receive(0.0, record)
    results: list[Any] = []

    def core() -> None:
        receive = session_core.receive
        for k, batch in enumerate(batches):
            t = k * PERIOD
            for record in batch:
                receive(t, record)
            if session_core.has_sync():
                cycle = session_core.open_cycle()
                results.append(session_core.close_cycle(cycle, t))

    out["core"] = _timed(core, n)
    arrays = FeedbackArrays(list(range(1, BOARDS + 1)), AXES, BOARDS * AXES, PERIOD)
    out["arrays"] = _timed(lambda: [arrays.take(r) for r in results], n)
    commands = [make_command(node, [0.05] * AXES) for node in range(1, BOARDS + 1)]

    batch = getattr(framing, "encode_frames", None)  # one pass per send (absent on older
    # checkouts: a frame at a time, as their serial link does)

    def encode() -> None:
        seq = 0
        for _ in range(n):
            seqs = session_core.wire_seqs() if framer is not None else None
            if seqs is not None and framer.frame(commands, seqs, seq) is not None:
                seq = (seq + len(commands)) & 0xFF
                continue
            records = session_core.encode_commands(commands)
            if batch is not None:
                seq = batch(records, seq)[1]
                continue
            for record in records:
                framing.encode_frame(record, seq)
                seq = (seq + 1) & 0xFF

    out["encode"] = _timed(encode, n)
    return out


# ---------------------------------------------------------------- entry points


def measure(recording: dict[str, Any]) -> dict[str, Any]:
    """Replay and stage figures of this checkout on ``recording``."""
    return {"replay": replay(recording), "stages": stages(recording)}


def least(runs: dict[str, dict[str, dict[str, float]]], name: str,
          run: dict[str, dict[str, float]]) -> None:
    """Keep in ``runs[name]`` the least of each figure so far."""
    kept = runs.setdefault(name, {})
    for part, figures in run.items():
        if part == "replay":  # the replay's figures belong together: its run of least CPU
            if "replay" not in kept or figures["cycle_us"] < kept["replay"]["cycle_us"]:
                kept["replay"] = dict(figures)
            continue
        old = kept.setdefault(part, dict(figures))
        for key, value in figures.items():
            old[key] = min(old[key], value)


#: this file loaded by its path (every package it imports from the checkout on the path)
_LOAD = ("import importlib.util, json, sys; "
         "spec = importlib.util.spec_from_file_location('pump', sys.argv[1]); "
         "pump = importlib.util.module_from_spec(spec); spec.loader.exec_module(pump); "
         "recording = json.loads(open(sys.argv[2]).read()); ")


def _in_checkout(checkout: str, call: str, recording: dict[str, Any], tmp: Path,
                 args: tuple[str, ...] = (), prefix: tuple[str, ...] = (),
                 timeout: float = 300) -> str:
    """Run ``call`` (Python, with ``pump`` and ``recording`` bound) in a subprocess with
    ``checkout`` first on the path (``prefix``: a command in front, e.g. valgrind)."""
    rec_file = tmp / "pump_recording.json"
    if not rec_file.exists():
        rec_file.write_text(json.dumps(recording))
    checkout = os.path.abspath(checkout)
    env = {**os.environ, "PYTHONPATH": checkout}
    out = subprocess.run([*prefix, sys.executable, "-c", _LOAD + call, __file__, str(rec_file),
                          *args], env=env, cwd=checkout, capture_output=True, text=True,
                         check=False, timeout=timeout)
    if out.returncode:
        raise SystemExit(f"the run in {checkout} failed:\n{out.stderr[-2000:]}")
    return out.stdout


def measure_against(checkout: str, recording: dict[str, Any], tmp: Path) -> dict[str, Any]:
    """:func:`measure` run in a subprocess with ``checkout`` first on the path."""
    out = _in_checkout(checkout, "print(json.dumps(pump.measure(recording)))", recording, tmp)
    return dict(json.loads(out.strip().splitlines()[-1]))


def instructions(checkout: str, recording: dict[str, Any], tmp: Path, cycles: int) -> float:
    """User-space instructions per cycle of the replay in ``checkout``, by callgrind: the
    replay of 2 ``cycles`` less that of ``cycles``, over ``cycles``."""
    totals = []
    for n in (cycles, 2 * cycles):
        out_file = tmp / f"callgrind.{os.getpid()}.{n}"
        _in_checkout(checkout, "pump.replay_cycles(recording, int(sys.argv[3]))", recording,
                     tmp, (str(n),), ("valgrind", "--tool=callgrind",
                                      f"--callgrind-out-file={out_file}"), timeout=1800)
        totals.append(_callgrind_total(out_file))
        out_file.unlink()
    return (totals[1] - totals[0]) / cycles


def _callgrind_total(path: Path) -> int:
    """The instruction total (``summary:`` or ``totals:``) of a callgrind output file."""
    for line in path.read_text().splitlines():
        if line.startswith(("summary:", "totals:")):
            return int(line.split()[1])
    raise SystemExit(f"{path}: no instruction total")
