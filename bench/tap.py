"""What the daemon's frame tap (daemon/tap.py) costs the loop, and its writer thread.

- the link hook per frame (on the loop): no tap (the ``is None`` test: the in-run
  baseline), the tap installed; times 13 frames per 1 kHz cycle (a classic-CAN
  cycle's frames; the serial bridge carries fewer), as a share of the 1 ms cycle;
- the writer thread per frame (off the loop, but it shares the GIL): the candump
  ``.log`` and the ``.blf`` (python-can's writer) of ``RotatingLog``, the socket's
  candump lines.

    python bench/tap.py [--json] [--frames 100000]
"""

from __future__ import annotations

import sys
from pathlib import Path

if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path[0] = str(Path(__file__).resolve().parent.parent)

import tempfile
import time
from typing import Any

from bench._report import emit, parser, verdict
from fo_firmware_host.daemon.tap import FrameTap, candump_line
from protocol.ids import Record

FRAMES_PER_CYCLE = 13
CYCLE_S = 1e-3
TARGET_SHARE = 0.01
"""The tap may cost the loop at most 1 % of its cycle."""


def _hook_ns(tap: FrameTap | None, n: int) -> float:
    """Per frame, in cycles of 13 frames, the queue emptied every 20 cycles (the writer's
    FLUSH_S at 1 kHz: as in the daemon, few frames live long enough to burden the GC)."""
    record = Record(0x181, bytes(8))
    spent = 0
    cycles = n // FRAMES_PER_CYCLE
    for c in range(cycles):
        t0 = time.perf_counter_ns()
        for i in range(FRAMES_PER_CYCLE):
            if tap is not None:  # what Inbox.put does
                tap(float(i), record, True)
        spent += time.perf_counter_ns() - t0
        if tap is not None and c % 20 == 19:
            tap._queue.clear()
    return spent / (cycles * FRAMES_PER_CYCLE)


def _writer_us(tmp: Path, n: int, log: str | None) -> float:
    tap = FrameTap(log_path=tmp / log if log else None, queue_frames=n + 1)
    record = Record(0x181, bytes(8))
    for i in range(n):
        tap(i * 1e-4, record, i % 2 == 0)
    if log is None:  # the socket's lines
        t0 = time.perf_counter_ns()
        "".join(candump_line(t, r.can_id, r.data, rx) for _, t, r, rx in tap._queue).encode()
        return (time.perf_counter_ns() - t0) / n / 1e3
    tap.start()
    t0 = time.perf_counter_ns()
    tap.close()  # drains the queue into the log
    return (time.perf_counter_ns() - t0) / n / 1e3


def main() -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100_000)
    args = p.parse_args()
    n = args.frames
    base = _hook_ns(None, n)
    hook = _hook_ns(FrameTap(queue_frames=n + 1), n)
    with tempfile.TemporaryDirectory(prefix="fo-tap-") as d:
        tmp = Path(d)
        writer = {"log": _writer_us(tmp, n, "f.log"), "blf": _writer_us(tmp, n, "f.blf"),
                  "socket_lines": _writer_us(tmp, n, None)}
    share = hook * 1e-9 * FRAMES_PER_CYCLE / CYCLE_S
    figures: dict[str, Any] = {
        "frames": n, "hook_none_ns_per_frame": base, "hook_tap_ns_per_frame": hook,
        "hook_tap_us_per_cycle": hook * FRAMES_PER_CYCLE / 1e3,
        "hook_share_of_cycle": share, "hook_share_target": TARGET_SHARE,
        "writer_log_us_per_frame": writer["log"], "writer_blf_us_per_frame": writer["blf"],
        "writer_socket_us_per_frame": writer["socket_lines"],
        "writer_log_share_of_core": writer["log"] * 1e-6 * FRAMES_PER_CYCLE / CYCLE_S,
    }
    rows = [
        ("link hook, no tap (baseline)", f"{base:.0f} ns/frame", "-", "-"),
        ("link hook, tap installed", f"{hook:.0f} ns/frame, {hook * 13 / 1e3:.1f} us/cycle "
         f"({share:.2%} of 1 ms)", f"<= {TARGET_SHARE:.0%}", verdict(share <= TARGET_SHARE)),
        ("writer: candump .log", f"{writer['log']:.2f} us/frame "
         f"({figures['writer_log_share_of_core']:.1%} of a core at 13 kframe/s)", "-", "-"),
        ("writer: .blf", f"{writer['blf']:.2f} us/frame", "-", "-"),
        ("writer: socket lines", f"{writer['socket_lines']:.2f} us/frame", "-", "-"),
    ]
    emit("the daemon's frame tap (bench/tap.py)", figures, rows, as_json=args.json)
    return 0 if share <= TARGET_SHARE else 1


if __name__ == "__main__":
    sys.exit(main())
