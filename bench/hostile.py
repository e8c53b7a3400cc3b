"""The hostile-input sweep: every bad number and path of ``tests/cli_cases.py``, each run as
its own ``fo`` process, counted.

    python bench/hostile.py [--json] [--repo DIR] [--baseline DIR] [--timeout S] [--jobs N]
                            [--only TEXT] [--list]

``--repo`` is the tree whose ``fo`` is run (default: this one), ``--baseline``
a second tree run in the same sweep (e.g. a checkout of main) for a before/after
count. Each case runs in a fresh sandbox directory (its cwd) and is one of:

* clear: refused (exit code not 0), no traceback, one line on stderr naming the option;
* unclear: refused without a traceback, but in several lines or not naming the option;
* traceback: a Python traceback on stderr;
* hang: still running after ``--timeout`` and not stopped by SIGTERM within 3 s;
* accepted: exit code 0, or still running after ``--timeout`` and stopped by SIGTERM;

and independently "data lost" when a file or directory of the sandbox was
changed, moved or deleted. Targets: every case clear, none lost.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench._report import emit, parser, verdict  # noqa: E402
from tests.cli_cases import CASES, Case, fill, make_sandbox, snapshot  # noqa: E402

OUTCOMES = ("clear", "unclear", "traceback", "hang", "accepted")


@dataclass(frozen=True)
class Result:
    case: Case
    outcome: str
    lost: bool
    stderr_tail: str


def run_case(case: Case, repo: Path, timeout_s: float) -> Result:
    """Run ``fo`` on one case in a fresh sandbox and judge what it did."""
    with tempfile.TemporaryDirectory(prefix="fo-hostile-") as tmp:
        root = Path(tmp)
        values = make_sandbox(root)
        before = snapshot(root)
        env = {**os.environ, "PYTHONPATH": str(repo), "FO_SOCKET": str(root / "fo.sock")}
        proc = subprocess.Popen([sys.executable, "-m", "tools.cli", *fill(case, values)],
                                cwd=root, env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        stopped_by = ""
        try:
            _, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                _, err = proc.communicate(timeout=3.0)
                stopped_by = "SIGTERM"
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                _, err = proc.communicate()
                stopped_by = "SIGKILL"
        with_children_gone(proc.pid)
        now = snapshot(root)
        lost = any(now.get(path, b"gone") != content for path, content in before.items())
    lines = [line for line in err.splitlines() if line.strip()]
    if "Traceback (most recent call last)" in err:
        outcome = "traceback"
    elif stopped_by == "SIGKILL":
        outcome = "hang"
    elif stopped_by or proc.returncode == 0:
        outcome = "accepted"
    elif len(lines) == 1 and case.option in lines[0]:
        outcome = "clear"
    else:
        outcome = "unclear"
    return Result(case, outcome, lost, lines[-1][:160] if lines else "")


def with_children_gone(pgid: int) -> None:
    """Kill what the case left in its process group (a daemon's workers, an emulator)."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, signal.SIGKILL)


def sweep(repo: Path, timeout_s: float, jobs: int, only: str = "") -> list[Result]:
    cases = [c for c in CASES if only in c.name]
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        return list(pool.map(lambda c: run_case(c, repo, timeout_s), cases))


def counts(results: list[Result]) -> dict[str, int]:
    seen = Counter(r.outcome for r in results)
    return {"cases": len(results), **{k: seen[k] for k in OUTCOMES},
            "data_lost": sum(r.lost for r in results)}


def main() -> None:
    p = parser(__doc__.split("\n\n")[0] if __doc__ else "")
    p.add_argument("--repo", type=Path, default=ROOT, help="tree whose fo is run")
    p.add_argument("--baseline", type=Path, default=None, help="a second tree, e.g. main")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds before a case is stopped")
    p.add_argument("--jobs", type=int, default=2, help="cases run at once")
    p.add_argument("--list", action="store_true", help="print every case that is not clear")
    p.add_argument("--only", default="", metavar="TEXT", help="only the cases containing TEXT")
    args = p.parse_args()
    t0 = time.monotonic()
    results = sweep(args.repo.resolve(), args.timeout, args.jobs, args.only)
    figures: dict[str, object] = {"repo": str(args.repo), **counts(results)}
    base: dict[str, int] | None = None
    if args.baseline is not None:
        base_results = sweep(args.baseline.resolve(), args.timeout, args.jobs, args.only)
        base = counts(base_results)
        figures["baseline"] = {"repo": str(args.baseline), **base}
        if args.list:
            _print_not_clear("baseline", base_results)
    figures["clear_ratio"] = figures["clear"] / len(results)  # type: ignore[operator]
    figures["sweep_s"] = round(time.monotonic() - t0, 1)
    figures["timeout_s"] = args.timeout
    if args.list:
        _print_not_clear("repo", results)
    target = {"clear": len(results), "data_lost": 0}
    rows = []
    for key in ("cases", *OUTCOMES, "data_lost"):
        want = target.get(key, 0 if key != "cases" else len(results))
        have = figures[key]
        was = f" (baseline {base[key]})" if base else ""
        rows.append((key, f"{have}{was}", str(want), verdict(have == want)))
    emit(f"fo hostile-input sweep ({figures['sweep_s']} s)", figures, rows, as_json=args.json)


def _print_not_clear(label: str, results: list[Result]) -> None:
    for r in results:
        if r.outcome != "clear" or r.lost:
            lost = " DATA LOST" if r.lost else ""
            print(f"{label}: {r.outcome}{lost}: fo {r.case.name}\n    {r.stderr_tail}",
                  file=sys.stderr)


if __name__ == "__main__":
    main()
