"""Records per second through encode -> frame -> deframe -> decode, for a 24-axis cycle mix.

One cycle on the serial link: the host sends SYNC and 6 Commands, the 6
boards answer with 6 Feedbacks (4 axes each): 13 records, each encoded,
framed, deframed and decoded once. The baseline measured in the same run is
the floor: struct pack/unpack + COBS + CRC of the same bytes with no schema,
no checks and no message objects. Target: >= 100,000 records/s on one core,
i.e. a 1 kHz cycle under 15 % of a core.

    python bench/protocol.py [--json] [--cycles N]

``--pump``: the session pump's CPU per 1 kHz cycle instead, on one second of
recorded emulator wire bytes replayed through the host's serial read path
(bench/_pump.py); ``--against DIR`` runs the same replay on another checkout
(e.g. a worktree of main) in the same run, side by side. The pump (replay
less the harness's pty traffic) is a part of the 200 us per cycle the whole
daemon may spend (issue 12): no verdict is printed for it alone.

    python bench/protocol.py --pump [--json] [--against DIR]

``--instructions N``: with ``--pump``, also the replay's user-space instructions
per cycle by callgrind (2N cycles less N, each its own process under valgrind;
load-independent; takes minutes), for this checkout and ``--against``.
"""

from __future__ import annotations

import os
import struct
import sys
import tempfile
import time
from pathlib import Path

# run as a script, bench/ would be sys.path[0] and this file would shadow the package
sys.path[0] = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from cobs import cobs  # noqa: E402

from bench import _pump  # noqa: E402
from bench._report import emit, parser, verdict  # noqa: E402
from protocol import codec, framing, schema  # noqa: E402
from protocol.framing import Deframer, encode_frame  # noqa: E402

TARGET_RECORDS_S = 100_000
TARGET_DAEMON_US = 200.0
BOARDS, AXES = 6, 4


def cycle_messages(k: int) -> tuple[list[schema.Message], list[schema.Message]]:
    """(host -> boards, boards -> host) messages of cycle ``k``."""
    down: list[schema.Message] = [schema.Sync(node=0, counter=k & 0xFF)]
    up: list[schema.Message] = []
    for node in range(1, BOARDS + 1):
        down.append(
            schema.Command(
                node=node,
                seq=k & 0xFF,
                modes=(schema.AxisMode.CURRENT,) * AXES,
                setpoints=tuple(0.001 * ((k + a) % 900) for a in range(AXES)),
            )
        )
        up.append(
            schema.Feedback(
                node=node,
                sync=k & 0xFF,
                words=tuple((k * 7 + a) & 0xFFFF for a in range(AXES)),
                motor_counts=tuple(((k + a) % 60000) - 30000 for a in range(AXES)),
                currents=tuple(0.001 * ((k - a) % 900) for a in range(AXES)),
            )
        )
    return down, up


def run_stack(cycles: int) -> tuple[float, int]:
    """CPU seconds and records for ``cycles`` through the real stack."""
    plan = [cycle_messages(k) for k in range(64)]
    host_rx, board_rx = Deframer(), Deframer()
    seq_down = seq_up = 0
    records = 0
    start = time.process_time()
    for k in range(cycles):
        down, up = plan[k & 63]
        wire = bytearray()
        for message in down:
            wire += encode_frame(codec.encode(message), seq_down)
            seq_down = (seq_down + 1) & 0xFF
        for record in board_rx.feed(bytes(wire)):
            codec.decode(record)
            records += 1
        wire = bytearray()
        for message in up:
            wire += encode_frame(codec.encode(message), seq_up)
            seq_up = (seq_up + 1) & 0xFF
        for record in host_rx.feed(bytes(wire)):
            codec.decode(record)
            records += 1
    elapsed = time.process_time() - start
    assert host_rx.stats["crc_errors"] == board_rx.stats["crc_errors"] == 0
    return elapsed, records


def run_floor(cycles: int) -> tuple[float, int]:
    """The same bytes with bare struct + COBS + CRC: no schema, checks or objects."""
    plan = [[codec.encode(m) for m in d + u] for d, u in (cycle_messages(k) for k in range(64))]
    head = struct.Struct("<BBHB")
    crc = framing.crc16
    records = 0
    start = time.process_time()
    for k in range(cycles):
        for record in plan[k & 63]:
            body = head.pack(0x10, 0, record.can_id, len(record.data)) + record.data
            encoded = cobs.encode(body + crc(body).to_bytes(2, "big"))
            frame = cobs.decode(encoded)
            crc(frame[:-2])
            head.unpack_from(frame)
            records += 1
    return time.process_time() - start, records


def pump_main(against: str | None, rounds: int, as_json: bool, instructions: int) -> None:
    """The ``--pump`` case: replay and stage figures (and another checkout's, side by side)."""
    recording = _pump.record(1000)
    runs: dict[str, dict[str, dict[str, float]]] = {}
    ir: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):  # interleaved, the least CPU of each: load moves both alike
            _pump.least(runs, "this", _pump.measure(recording))
            if against:
                _pump.least(runs, "against", _pump.measure_against(against, recording,
                                                                   Path(tmp)))
        if instructions:
            checkouts = {"this": str(Path(__file__).resolve().parent.parent)}
            if against:
                checkouts["against"] = against
            ir = {name: _pump.instructions(path, recording, Path(tmp), instructions)
                  for name, path in checkouts.items()}
    figures: dict[str, object] = {"cycles": len(recording["periods"]) - _pump.WARMUP,
                                  "rounds": rounds,
                                  "daemon_us_target": TARGET_DAEMON_US}
    rows = []
    for name, run in runs.items():
        replay = run["replay"]
        pump_us = replay["cycle_us"] - replay["harness_us"]
        mine: dict[str, object] = {
            "pump_us_per_cycle": round(pump_us, 1),
            "replay_us_per_cycle": round(replay["cycle_us"], 1),
            "harness_us_per_cycle": round(replay["harness_us"], 1),
            "stages_us_per_cycle": {k: round(v, 1) for k, v in run["stages"].items()}}
        figures[name] = mine
        label = "this checkout" if name == "this" else against
        # no verdict: the target is the whole daemon's cycle, of which the pump is a part
        rows.append((f"{label}: pump CPU per cycle (replay - harness)", f"{pump_us:.1f} us",
                     f"daemon total <= {TARGET_DAEMON_US:.0f} us", ""))
        rows.append((f"{label}: harness pty traffic", f"{replay['harness_us']:.1f} us", "", ""))
        rows += [(f"{label}: stage {k} alone", f"{v:.1f} us", "", "")
                 for k, v in run["stages"].items()]
        if name in ir:
            mine["instructions_per_cycle"] = round(ir[name])
            rows.append((f"{label}: instructions per cycle (callgrind)", f"{ir[name]:,.0f}",
                         "", ""))
    if against:
        this, base = (runs[k]["replay"] for k in ("this", "against"))
        ratio = (this["cycle_us"] - this["harness_us"]) / (base["cycle_us"] - base["harness_us"])
        figures["ratio_to_against"] = round(ratio, 2)
        rows.append(("this / against", f"{ratio:.2f}", "", ""))
        if "against" in ir:
            figures["instructions_ratio_to_against"] = round(ir["this"] / ir["against"], 3)
            rows.append(("this / against, instructions", f"{ir['this'] / ir['against']:.3f}",
                         "", ""))
    emit("protocol: session pump CPU per 24-axis cycle (recorded wire bytes, real pty)",
         figures, rows, as_json=as_json)


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--cycles", type=int, default=20_000)
    p.add_argument("--pump", action="store_true", help="the session pump case")
    p.add_argument("--against", metavar="DIR", help="--pump: also replay on this checkout")
    p.add_argument("--rounds", type=int, default=3, help="--pump: interleaved rounds")
    p.add_argument("--instructions", type=int, default=0, metavar="N",
                   help="--pump: callgrind instruction counts, 2N less N cycles (0: none)")
    args = p.parse_args()
    if args.pump:
        pump_main(args.against, args.rounds, args.json, args.instructions)
        return
    run_stack(500)  # warm up
    stack_s, stack_n = run_stack(args.cycles)
    floor_s, floor_n = run_floor(args.cycles)
    records_s = stack_n / stack_s
    cycle_us = stack_s / args.cycles * 1e6
    core_share = cycle_us * 1e-6 * 1000  # share of one core at a 1 kHz cycle
    figures = {
        "records_per_s": round(records_s),
        "records_per_s_target": TARGET_RECORDS_S,
        "ratio_to_target": round(records_s / TARGET_RECORDS_S, 2),
        "cpu_us_per_24_axis_cycle": round(cycle_us, 1),
        "core_share_at_1khz_pct": round(core_share * 100, 1),
        "core_share_at_1khz_pct_target": 15.0,
        "floor_records_per_s": round(floor_n / floor_s),
        "ratio_to_floor": round(records_s / (floor_n / floor_s), 2),
        "cycles": args.cycles,
    }
    rows = [
        ("records/s, encode->frame->deframe->decode", f"{records_s:,.0f}", ">= 100,000",
         verdict(records_s >= TARGET_RECORDS_S)),
        ("ratio to target", f"{records_s / TARGET_RECORDS_S:.2f}x", ">= 1", ""),
        ("CPU per 24-axis cycle (13 records)", f"{cycle_us:.1f} us", "", ""),
        ("core share at 1 kHz", f"{core_share * 100:.1f} %", "< 15 %", verdict(core_share < 0.15)),
        ("floor (bare struct+COBS+CRC) records/s", f"{floor_n / floor_s:,.0f}", "", ""),
        ("stack / floor", f"{records_s / (floor_n / floor_s):.2f}", "", ""),
    ]
    emit("protocol: 24-axis cycle mix over the serial framing", figures, rows, as_json=args.json)


if __name__ == "__main__":
    main()
