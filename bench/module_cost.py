"""Instructions per SYNC of the emulated module's advance, and of its parts, by callgrind.

How it works. A 6 x 4 serial module (``MotorModule``, no server, no clock) is driven the
way the held real-time driver drives it (``hil_mock.server.RealTimeDriver``): at each
SYNC the host's six ``Command`` records are put on the link at the module's clock (the
last write instant) and the module is advanced to ``batch_s`` (250 us) past the SYNC.
The host's traffic is pre-encoded: ``steady`` (0.2 A on every axis, what
``bench/emulator.py``'s real-time host sends) or ``varying`` (setpoints that move a few
mA each SYNC, as a control law's do; no quiet SYNC then). A *part* is one piece of that
SYNC run alone on the module's own objects after the same warm-up, as often as the SYNC
calls it: ``sync`` (the whole advance), ``commands`` (the six boards' commands as the
medium delivers them, the module's ``_steady_commands``: ``SteadyCommands.take`` or its
compiled twin; a checkout without it: ``take_command``), ``to_module`` / ``to_host`` (the
two serial media as the module has them, compiled where they are: the six commands, the
SYNC copy and the six feedback records in and out), ``physics`` (``Plant.step``),
``readout`` (the plant's read-out and the six feedback records), ``quiet`` (the
quiet-SYNC test), ``beat`` (the whole advance of a SYNC on which a heartbeat falls, the
earliest board's; the SYNCs between two such run uncounted; ``--beats`` of them).

All parts run in one process under ``valgrind --tool=callgrind``, counting only inside
each part's loop of N iterations (``--toggle-collect`` on the one ``functools.reduce``
call that runs it, a profile dump after each): user-space instructions per iteration,
which other load on the machine does not move (the set-up and warm-up are not counted).
``--against DIR`` runs the same script on another checkout (its modules first on the
path) for a before / after in one sitting.

    python bench/module_cost.py [--syncs 1000] [--beats 100] [--traffic steady|varying]
                                [--parts sync,commands,...] [--against DIR] [--json]
    python bench/module_cost.py --run PARTS N BEATS TRAFFIC   (what callgrind executes)
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

#: the checkout measured: this one, or the one ``--against`` names (its modules first)
sys.path.insert(0, os.environ.get("FO_COST_CHECKOUT")
                or os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


from bench._report import emit, parser
from hil_mock import bus
from hil_mock.bus import Direction, Medium
from hil_mock.module import SYNC_RECORDS, ModuleConfig, MotorModule
from protocol import codec
from protocol.ids import Record
from protocol.schema import AxisMode, Command, Nmt, NmtCommand

PARTS = ("sync", "commands", "to_module", "to_host", "physics", "readout", "quiet", "boards",
         "beat")
TRAFFIC = ("steady", "varying")
BATCH_S = 250e-6
#: SYNCs run before the counted ones (boot, NMT start, the plant settling)
WARMUP = 300


def host_commands(module: MotorModule, traffic: str) -> list[list[Record]]:
    """Each sequence number's six ``Command`` records (256 of them)."""
    cfg = module.config
    modes = (AxisMode.CURRENT,) * cfg.axes
    out = []
    for seq in range(256):
        per_board = []
        for node in range(1, cfg.boards + 1):
            if traffic == "steady":
                setpoints = (0.2,) * cfg.axes
            else:  # a few mA of wander, different on every axis
                setpoints = tuple(0.2 + 0.004 * math.sin(0.1 * seq + node + 0.7 * a)
                                  for a in range(cfg.axes))
            per_board.append(codec.encode(Command(node=node, seq=seq, modes=modes,
                                                  setpoints=setpoints)))
        out.append(per_board)
    return out


def held_sync(module: MotorModule, commands: list[list[Record]]) -> Callable[[int], None]:
    """One held SYNC: the host's commands at the module's clock, then the advance."""
    def run(k: int) -> None:
        module.receive_many(commands[k & 0xFF], module.t)
        module.advance(module.next_sync + BATCH_S)
    return run


def warmed(traffic: str) -> tuple[MotorModule, list[list[Record]], Callable[[int], None]]:
    """A module past boot with ``WARMUP`` held SYNCs of the host's traffic."""
    module = MotorModule(ModuleConfig(boards=6, axes=4, sync_hz=1000.0))
    commands = host_commands(module, traffic)
    module.advance(0.03)
    module.receive(codec.encode(Nmt(node=0, command=NmtCommand.START, target=0)))
    run = held_sync(module, commands)
    for k in range(WARMUP):
        run(k)
    return module, commands, run


def part(name: str, traffic: str) -> Callable[[int], None]:
    """The loop body of part ``name`` (called with the iteration number)."""
    module, commands, run = warmed(traffic)
    if name == "sync":
        return lambda k: run(k + WARMUP)
    if name == "commands":
        t0 = module.t
        take = getattr(module, "_steady_commands", None)

        def commands_(k: int) -> None:
            t = t0 + k * 1e-3
            records = commands[(k + WARMUP) & 0xFF]
            if take is not None:
                ok = take([(t, record, None) for record in records])
            else:  # a checkout before SteadyCommands
                ok = all([board.take_command(record.data, t)
                          for board, record in zip(module.boards, records, strict=True)])
            if not ok:
                raise SystemExit("the steady commands were declined")
        return commands_
    if name in ("to_module", "to_host"):
        timing = module.bus.timing
        # the medium the module uses: compiled where it is (a checkout before: the Python)
        fifo = getattr(bus, "fifo_medium", None)
        medium = fifo(timing, ties_by_id=name == "to_host") if fifo is not None else \
            Medium(timing, arbitrate=False, ties_by_id=name == "to_host")
        t0 = module.t

        def media(k: int) -> None:
            t = t0 + k * 1e-3
            if name == "to_module":
                medium.submit_many(commands[k & 0xFF], t, Direction.TO_MODULE, t)
            else:
                # as the module's SYNC: the feedback, then the SYNC's copy ahead of it
                medium.submit_many(last_feedback, t + 40e-6, Direction.TO_HOST, t)
                medium.submit(SYNC_RECORDS[k & 0xFF], t, Direction.TO_HOST, t)
            medium.advance(t + 0.9e-3)
        last_feedback = sample_feedback(module)
        return media
    if name == "physics":
        plant, currents, dt = module.plant, module._currents, module.config.physics_dt
        return lambda k: plant.step(currents, dt)
    if name == "readout":
        block = module._feedback_block
        plant, split = module.plant, module._feedback_records
        assert block is not None

        def readout(k: int) -> None:
            tail = block.readout_arguments(k & 0xFF)
            if tail is None or plant.sample_packed(tail) is None:
                sample = plant.sample()
                split(block.pack(k & 0xFF, sample.as5040_word, sample.motor_counts,
                                 sample.current_A))
            else:
                split(block.packed())
        return readout
    if name == "boards":
        return boards_answer(module, run)
    if name == "quiet":
        sample = module.plant.sample()
        return lambda k: module._quiet(sample)
    raise SystemExit(f"module_cost: no part {name!r} (parts: {', '.join(PARTS)})")


def boards_answer(module: MotorModule, run: Callable[[int], None]) -> Callable[[int], None]:
    """The ``boards`` part: the module's answer to recorded readings, setpoints in force."""
    block = module._feedback_block
    assert block is not None
    recorded = []
    for k in range(256):
        run(WARMUP + k)
        sample = module.plant.sample()
        packed = block.pack(k, sample.as5040_word, sample.motor_counts, sample.current_A)
        recorded.append((sample, packed, [board.setpoints for board in module.boards]))
    module._emit_records = lambda records, ready: None  # type: ignore[method-assign]
    answer = getattr(module, "_boards_answer", None)
    boards, axes, stride, t0 = module.boards, module.config.axes, block.stride, module.t

    def answer_(k: int) -> None:
        sample, packed, setpoints = recorded[k & 0xFF]
        for board, sp in zip(boards, setpoints, strict=True):
            board.setpoints = sp
        now = t0 + k * 1e-3
        if answer is not None:
            answer(k & 0xFF, now, sample, packed)
            return
        words, motor = sample.as5040_word.tolist(), sample.motor_counts.tolist()
        amps = sample.current_A.tolist()
        for b, board in enumerate(boards):
            at = slice(b * axes, (b + 1) * axes)
            board.sample_records(k & 0xFF, words[at], motor[at], amps[at], now,
                                 packed[b * stride:(b + 1) * stride])
    return answer_


def sample_feedback(module: MotorModule) -> list[Record]:
    """Six feedback records as the module's SYNC makes them (from the last sample)."""
    block = module._feedback_block
    assert block is not None
    sample = module.plant.sample()
    return module._feedback_records(block.pack(0, sample.as5040_word, sample.motor_counts,
                                               sample.current_A))


def run_parts(names: list[str], n: int, beats: int, traffic: str) -> None:
    """What the callgrind run executes: each part's set-up, then ``n`` iterations of it
    (``beat``: ``beats`` heartbeat SYNCs, the SYNCs between them uncounted)."""
    for name in names:
        if name == "beat":
            beat_syncs(beats, traffic)
            continue
        body = part(name, traffic)
        # the counted loop is this part's one call of functools.reduce: callgrind counts
        # inside it only and dumps the counts at its end (one profile part per part)
        functools.reduce(lambda _, k: body(k), range(n), None)


def beat_syncs(beats: int, traffic: str) -> None:
    """The ``beat`` part: ``beats`` held SYNCs on which a board's periodic heartbeat falls,
    each counted in a reduce (a dump) of its own, the SYNCs between them run uncounted."""
    module, _, run = warmed(traffic)
    k = WARMUP
    for _ in range(beats):
        # a heartbeat is sent at the physics tick of its instant, just before that SYNC
        due = min(board._next_heartbeat for board in module.boards)
        while module.next_sync < due - 1e-9:
            run(k)
            k += 1
        functools.reduce(lambda _, j: run(j), [k], None)
        k += 1


def _total(path: Path) -> int:
    for line in path.read_text().splitlines():
        if line.startswith(("summary:", "totals:")):
            return int(line.split()[1])
    raise SystemExit(f"{path}: no instruction total")


def instructions(checkout: str, names: list[str], n: int, beats: int, traffic: str,
                 tmp: Path) -> dict[str, float]:
    """Instructions per iteration of each part in ``checkout``: one process under callgrind,
    counting only inside each part's loop (``run_parts``: one dump a part, ``beat`` one a
    heartbeat SYNC)."""
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "module_cost.py")
    env = {**os.environ, "PYTHONPATH": checkout, "FO_COST_CHECKOUT": checkout,
           "OPENBLAS_NUM_THREADS": "1"}
    out = tmp / "cg"
    subprocess.run(["valgrind", "--tool=callgrind", "--collect-atstart=no",
                    "--toggle-collect=functools_reduce", "--dump-after=functools_reduce",
                    f"--callgrind-out-file={out}", sys.executable, script, "--run",
                    ",".join(names), str(n), str(beats), traffic],
                   env=env, cwd=checkout, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=3600)
    figures = {}
    dump = 1
    for name in names:
        count = beats if name == "beat" else 1
        total = sum(_total(Path(f"{out}.{dump + i}")) for i in range(count))
        figures[name] = total / (beats if name == "beat" else n)
        dump += count
    for path in tmp.glob("cg*"):
        path.unlink()
    return figures


def main() -> None:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--syncs", type=int, default=1000, help="counted iterations of each part")
    p.add_argument("--traffic", choices=TRAFFIC, default="steady")
    p.add_argument("--parts", default=",".join(PARTS), help="comma-separated parts")
    p.add_argument("--against", default=None, help="another checkout, measured alike")
    p.add_argument("--beats", type=int, default=100, help="counted heartbeat SYNCs (beat)")
    p.add_argument("--run", nargs=4, metavar=("PARTS", "N", "BEATS", "TRAFFIC"),
                   help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.run:
        run_parts(args.run[0].split(","), int(args.run[1]), int(args.run[2]), args.run[3])
        return
    names = [s for s in args.parts.split(",") if s]
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = {"this": here, **({"against": os.path.abspath(args.against)} if args.against else {})}
    figures: dict[str, dict[str, float]] = {tree: {} for tree in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for tree, checkout in trees.items():
            figures[tree] = instructions(checkout, names, args.syncs, args.beats, args.traffic,
                                         Path(tmp))
    rows = [(f"{name} ({tree})", f"{figures[tree][name]:,.0f}", "-", "-")
            for name in names for tree in trees]
    emit(f"module instructions per SYNC ({args.traffic})",
         {"traffic": args.traffic, "syncs": args.syncs, "beats": args.beats,
          "instructions": figures}, rows,
         as_json=args.json)


if __name__ == "__main__":
    main()
