"""Start-up time of the `fo` command: `fo --help` and `fo ctl status`, each a fresh process.

Each command runs ``--runs`` times (``python -m tools.cli ...``): the wall time of
the whole process (median and max) and its CPU time (user + system, median: what
a busy machine does not inflate); ``fo ctl status`` asks a socket where no daemon
listens, so it measures the start-up and the client's imports, then exits 2.
The baseline measured in the same run is a bare interpreter (``python -c pass``).
Target: each command starts in <= 150 ms (issue 11.10). A busy machine slows
all three alike: compare the ratios to the baseline.

    python bench/cli.py [--json] [--runs N]
"""

from __future__ import annotations

import os
import resource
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


def _child_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def timed(args: list[str], runs: int) -> tuple[list[float], list[float]]:
    """(wall s, CPU s) of ``runs`` fresh ``python args`` processes (output discarded)."""
    env = {**os.environ, "PYTHONPATH": ROOT}
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), _child_cpu_s()
        subprocess.run([sys.executable, *args], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=60, check=False)
        wall.append(time.perf_counter() - t0)
        cpu.append(_child_cpu_s() - c0)
    return wall, cpu


def main() -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5, help="processes per command (default 5)")
    args = p.parse_args()
    wall, cpu = timed(["-c", "pass"], args.runs)
    base, base_cpu = statistics.median(wall), statistics.median(cpu)
    figures: dict[str, object] = {"runs": args.runs, "python_startup_s": base,
                                  "python_startup_cpu_s": base_cpu, "target_s": TARGET_S,
                                  "load_avg_1min": os.getloadavg()[0]}
    rows = [("python -c pass (baseline)", f"{base * 1e3:.0f} ms, CPU {base_cpu * 1e3:.0f} ms",
             "", "")]
    for name, (label, cmd) in COMMANDS.items():
        wall, cpu = timed(cmd, args.runs)
        med, med_cpu = statistics.median(wall), statistics.median(cpu)
        figures |= {f"{name}_median_s": med, f"{name}_max_s": max(wall),
                    f"{name}_cpu_median_s": med_cpu, f"{name}_vs_python": med / base,
                    f"{name}_met": med <= TARGET_S}
        rows.append((label, f"{med * 1e3:.0f} ms (max {max(wall) * 1e3:.0f}, x{med / base:.1f}),"
                            f" CPU {med_cpu * 1e3:.0f} ms",
                     f"<= {TARGET_S * 1e3:.0f} ms", verdict(med <= TARGET_S)))
    emit("fo start-up", figures, rows, as_json=args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
