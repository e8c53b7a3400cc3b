"""Start-up time of the `fo` command: `fo --help` and `fo ctl status`, each a fresh process.

Each command runs ``--runs`` times (``python -m tools.cli ...``, wall time of the
whole process, median and max); ``fo ctl status`` asks a socket where no daemon
listens, so it measures the start-up and the client's imports, then exits 2.
The baseline measured in the same run is a bare interpreter (``python -c pass``).
Target: each command starts in <= 150 ms (issue 11.10). A busy machine slows
all three alike: compare the ratios to the baseline.

    python bench/cli.py [--json] [--runs N]
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time

# run as a script, bench/ would be sys.path[0] and this file would shadow the package
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[0] = ROOT

from bench._report import emit, parser, verdict  # noqa: E402

TARGET_S = 0.150
COMMANDS = {  # figure name -> (label, python arguments)
    "help": ("fo --help", ["-m", "tools.cli", "--help"]),
    "ctl_status": ("fo ctl status", ["-m", "tools.cli", "ctl", "status",
                                     "--socket", "/nonexistent/fo-bench.sock"]),
}


def wall_s(args: list[str], runs: int) -> list[float]:
    """Wall time of ``runs`` fresh ``python args`` processes (output discarded)."""
    env = {**os.environ, "PYTHONPATH": ROOT}
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, *args], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=60, check=False)
        out.append(time.perf_counter() - t0)
    return out


def main() -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5, help="processes per command (default 5)")
    args = p.parse_args()
    base = statistics.median(wall_s(["-c", "pass"], args.runs))
    figures: dict[str, object] = {"runs": args.runs, "python_startup_s": base,
                                  "target_s": TARGET_S, "load_avg_1min": os.getloadavg()[0]}
    rows = [("python -c pass (baseline)", f"{base * 1e3:.0f} ms", "", "")]
    for name, (label, cmd) in COMMANDS.items():
        times = wall_s(cmd, args.runs)
        med = statistics.median(times)
        figures |= {f"{name}_median_s": med, f"{name}_max_s": max(times),
                    f"{name}_vs_python": med / base, f"{name}_met": med <= TARGET_S}
        rows.append((label, f"{med * 1e3:.0f} ms (max {max(times) * 1e3:.0f}, x{med / base:.1f})",
                     f"<= {TARGET_S * 1e3:.0f} ms", verdict(med <= TARGET_S)))
    emit("fo start-up", figures, rows, as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
