"""`fo calibrate`: the technician's bring-up tool (issue 7).

    fo calibrate all --link URL [-o FILE] [--yes] [--json] [--dry-run] [--record DIR]
                     [--axes LIST] [--parallel N] [--zero stops|jig]
    fo calibrate check|direction|zero|cable --link URL ...   one step (and what it needs)
    fo calibrate verify --link URL [-o FILE]                 check an existing file
    fo calibrate fit DIR [-o FILE]                           rerun the fits on a recording
    ... [--realtime] [--rt-policy fifo|rr] [--rt-priority N] [--cpus LIST]   opt-in RT set-up

Steps alone run what they need first: ``direction`` after ``check``, ``zero`` after
``direction``, ``cable`` after ``zero``. ``cable`` and ``all`` write the calibration
file (atomically, the earlier one kept as ``FILE~``; nothing with ``--dry-run``) and a
JSON report ``fo-calibrate-<serials>-<time>.json`` beside it. With ``--axes`` and an
existing FILE, every step but ``verify`` merges: the named axes are renewed, the rest
kept, and the table lists what changed (``calibration.merge``); ``verify`` loads FILE,
refuses it if it was made for another module, and runs the closed-loop check.
Motion is asked for first (``--yes`` skips the questions; the jig zero needs the FO
on the jig); q / Esc or Ctrl-C stops every motor at once and exits 2 with one line.
Exit codes: 0 every selected axis passed, 1 some axis failed (named in the table),
2 an error (one line). Heavy imports happen inside the command.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fo_firmware_host import realtime, strict_json
from protocol.errors import FOError
from tools._args import count, input_dir, link_url, output_dir, output_file

if TYPE_CHECKING:
    from fo_firmware_host.calibration.file import Calibration
    from fo_firmware_host.calibration.merge import Change
    from fo_firmware_host.calibration.procedure import Procedure, Run
    from fo_firmware_host.calibration.session_io import AbortSwitch, SessionIO

STEP_COMMANDS = ("check", "direction", "zero", "cable", "verify", "all")
_NEEDS = {
    "check": ("check",),
    "direction": ("check", "direction"),
    "zero": ("check", "direction", "zero"),
    "cable": ("check", "direction", "zero", "cable"),
    "all": ("check", "direction", "zero", "cable", "verify"),
}
DEFAULT_FILE = "calibration.json"
#: classic CAN: the boards send their currents every 2nd SYNC while calibrating (restored
#: after; 3 frames a cycle more, 2.9 ms of the 3 ms at worst-case stuffing): the friction
#: fits take the measured current, and held for 8 SYNCs it biased them by up to +34 %.
CLASSIC_CURRENTS_DIVIDER = 2


class CalibrateError(FOError):
    """`fo calibrate` was given something it cannot do."""


def parse_axes(text: str) -> list[int]:
    """``"0,3,8-11"`` -> [0, 3, 8, 9, 10, 11]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, dash, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if dash else int(lo)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected axes like 0,3,8-11") from None
        if a < 0 or b < a:
            raise argparse.ArgumentTypeError(f"{text!r}: bad range {part!r}")
        out.extend(range(a, b + 1))
    if not out:
        raise argparse.ArgumentTypeError("no axes given")
    return sorted(set(out))


# ----------------------------------------------------------------------------- abort
@contextmanager
def abort_handlers(switch: AbortSwitch, keys: bool) -> Iterator[Callable[[], Any]]:
    """SIGINT (and, on a terminal, q / Esc) set ``switch``; a second Ctrl-C interrupts hard.

    Yields ``pause()``: a context manager factory that gives the terminal back for a
    prompt."""
    previous = signal.getsignal(signal.SIGINT)

    def on_sigint(signum: int, frame: object) -> None:
        if switch.requested:
            raise KeyboardInterrupt
        switch.request("interrupted (SIGINT)")

    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        signal.signal(signal.SIGINT, on_sigint)
    reader = _KeyReader(switch) if keys else None
    if reader is not None:
        reader.start()
    try:
        yield (reader.paused if reader is not None else _nothing)
    finally:
        if reader is not None:
            reader.stop()
        if in_main:
            signal.signal(signal.SIGINT, previous)


@contextmanager
def _nothing() -> Iterator[None]:
    yield


class _KeyReader:
    """A daemon thread that watches the terminal for q / Esc (cbreak mode)."""

    def __init__(self, switch: AbortSwitch) -> None:
        self.switch = switch
        self._run = threading.Event()
        self._quit = threading.Event()
        self._saved: Any = None
        self._thread = threading.Thread(target=self._loop, name="fo-abort-key", daemon=True)

    def _cbreak(self) -> None:
        import termios
        import tty

        fd = sys.stdin.fileno()
        if self._saved is None:
            self._saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)

    def _restore(self) -> None:
        import termios

        if self._saved is not None:
            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._saved)

    def start(self) -> None:
        try:
            self._cbreak()
        except Exception:  # not a real terminal: SIGINT only
            return
        self._run.set()
        self._thread.start()

    def stop(self) -> None:
        self._quit.set()
        self._run.clear()
        self._restore()

    @contextmanager
    def paused(self) -> Iterator[None]:
        self._run.clear()
        self._restore()
        try:
            yield
        finally:
            if not self._quit.is_set() and self._saved is not None:
                self._cbreak()
                self._run.set()

    def _loop(self) -> None:
        import select

        while not self._quit.is_set():
            if not self._run.wait(0.1):
                continue
            ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            if ready and self._run.is_set():
                ch = sys.stdin.read(1)
                if ch in ("q", "Q", "\x1b"):
                    self.switch.request("aborted (key)")


# ----------------------------------------------------------------------------- output
def _console(args: argparse.Namespace) -> Any:
    from rich.console import Console

    width = None if sys.stderr.isatty() else 120
    return Console(stderr=True, width=width, quiet=bool(getattr(args, "quiet", False)))


def _confirm(args: argparse.Namespace, console: Any, question: str, pause: Callable[[], Any],
             *, enter: bool = False) -> None:
    """Ask ``question``; refuse (CalibrateError) unless confirmed. ``--yes`` skips it."""
    if args.yes:
        return
    with pause():
        console.print(question, end=" ")
        try:
            answer = input()
        except EOFError:
            console.print()
            raise CalibrateError("no confirmation on stdin (use --yes for unattended runs)"
                                 ) from None
    if enter:
        if answer.strip().lower() in ("", "y", "yes"):
            return
    elif answer.strip().lower() in ("y", "yes"):
        return
    raise CalibrateError("not confirmed: nothing moved")


def _fmt(value: Any, scale: float = 1.0, digits: int = 2) -> str:
    if value is None:
        return "-"
    return f"{value * scale:.{digits}f}"


def print_table(console: Any, title: str, verdicts: list[dict[str, Any]]) -> None:
    """The per-axis pass/fail table with reasons."""
    import math

    from rich.table import Table

    table = Table(title=title)
    for col in ("axis", "result", "zero (cnt)", "dir", "backlash (deg)", "Coulomb +/- (N)",
                "verify (deg)", "reason"):
        table.add_column(col)
    for v in verdicts:
        ok = v["passed"]
        result = "[green]pass[/green]" if ok else f"[red]FAIL[/red] {v['failed_step']}"
        coulomb = "-"
        if v.get("coulomb_pos_n") is not None:
            coulomb = f"{_fmt(v['coulomb_pos_n'])}/{_fmt(v['coulomb_neg_n'])}"
        direction = "-" if "direction" not in v else f"{v['direction']:+d}/{v['motor_sign']:+d}"
        table.add_row(
            str(v["axis"]), result, _fmt(v.get("zero_offset_counts")), direction,
            _fmt(v.get("backlash_rad"), 180.0 / math.pi),
            coulomb, _fmt(v.get("verify_hold_error_rad"), 180.0 / math.pi),
            "ok" if ok else f"{v['error']}: {v['reason']}",
        )
    console.print(table)


def _show(value: Any) -> str:
    return value if isinstance(value, str) else f"{value:.4g}"


def print_changes(console: Any, path: str, axes: list[int], changed: list[Change]) -> None:
    """What merging the run into ``path`` changed, per axis and value, and by how much."""
    from rich.table import Table

    table = Table(title=f"merged into {path}: axes {', '.join(map(str, axes))} renewed, "
                  "the others kept")
    for col in ("axis", "value", "old", "new", "change"):
        table.add_column(col)
    for c in changed:
        delta = c.delta
        table.add_row(str(c.axis), c.key, _show(c.old), _show(c.new),
                      "-" if delta is None else f"{delta:+.4g}")
    if not changed:
        table.add_row("-", "nothing changed", "", "", "")
    console.print(table)


@contextmanager
def _progress(console: Any, enabled: bool) -> Iterator[Callable[[str, int, int], None]]:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    if not enabled:
        yield lambda step, done, total: None
        return
    tasks: dict[str, Any] = {}
    with Progress(TextColumn("{task.description:>10}"), BarColumn(), MofNCompleteColumn(),
                  console=console, transient=False) as bar:

        def tick(step: str, done: int, total: int) -> None:
            if step not in tasks:
                tasks[step] = bar.add_task(step, total=max(total, 1))
            bar.update(tasks[step], completed=done, total=max(total, 1))

        yield tick


def _now() -> str:
    from datetime import UTC, datetime

    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# ----------------------------------------------------------------------------- the steps
async def run_steps(proc: Procedure, steps: tuple[str, ...], axes: list[int] | None,
                    zero_method: str, before_zero: Callable[[], None]) -> Run:
    """The steps in order; every motor at 0 A at the end whatever happened."""
    try:
        for step in steps:
            if step == "check":
                await proc.check()
            elif step == "direction":
                await proc.direction(axes)
            elif step == "zero":
                before_zero()
                await proc.zero(axes, zero_method)
            elif step == "cable":
                await proc.cable(axes)
            elif step == "verify":
                await proc.verify(axes)
    finally:
        await proc.io.stop_all()
    return proc.run


async def load_for(io: SessionIO, path: Path) -> Calibration:
    """The calibration file at ``path``, refused if made for another module."""
    from fo_firmware_host.calibration.file import check_matches, read_calibration

    cal = read_calibration(path)
    check_matches(cal, await io.board_serials())
    return cal


async def verify_file(io: SessionIO, proc: Procedure, cal: Calibration, axes: list[int] | None,
                      tick: Callable[[str, int, int], None]) -> list[int]:
    """The closed-loop check of an existing calibration; returns the axes checked."""
    from fo_firmware_host.calibration.file import to_axis_calibration
    from fo_firmware_host.calibration.fits import FitError
    from fo_firmware_host.calibration.laws import Hold, verify_schedule
    from fo_firmware_host.calibration.procedure import fit_verify
    from fo_firmware_host.calibration.record import StepRecord

    ac = to_axis_calibration(cal)
    usable = cal.usable
    chosen = axes if axes is not None else list(range(io.n_axes))
    todo = [a for a in chosen if a < usable.size and usable[a]]
    for a in chosen:
        if a not in todo:
            proc.run.axes[a].verify = FitError(a, f"not calibrated in {cal.source}")
    cfg = proc.cfg
    try:
        for i, a in enumerate(todo):
            law = Hold(cfg, io.dt, [a], ac, io.n_axes)
            trace = await io.drive([a], law, verify_schedule(cfg)[-1][0] + 0.5)
            proc._keep(StepRecord("verify", f"verify_{a:02d}", (a,), trace, {}))
            proc.run.axes[a].verify = fit_verify(trace, a, float(ac.zero_offset_counts[a]),
                                                 int(ac.direction[a]), cfg)
            tick("verify", i + 1, len(todo))
    finally:
        await io.stop_all()
    return chosen


def _write_outputs(args: argparse.Namespace, console: Any, report: dict[str, Any],
                   cal_bytes: bytes | None) -> None:
    from fo_firmware_host.calibration.report import report_name
    from fo_firmware_host.files import atomic_write

    if args.dry_run:
        console.print("[yellow]--dry-run: nothing written[/yellow]")
        return
    out = Path(args.output)
    had = out.with_name(out.name + "~").exists()
    name = report_name([(b["node"], b["serial"]) for b in report["boards"]], report["created"])
    atomic_write(out.parent / name, (strict_json.dumps(report, indent=1) + "\n").encode())
    if cal_bytes is not None:
        kept = f" (earlier file kept as {out.name}~)" if had else ""
        console.print(f"calibration written to {out}{kept}")


def _finish(args: argparse.Namespace, console: Any, title: str, report: dict[str, Any]) -> int:
    print_table(console, title, report["axes"])
    console.print(f"module time {report['module_time_s']:.1f} s; "
                  f"{report['axes_passed']}/{len(report['axes'])} axes passed")
    if args.json:
        print(strict_json.dumps(report))
    return 0 if not report["axes_failed"] else 1


@contextmanager
def _merge_refusal() -> Iterator[None]:
    """A file the run cannot be merged into: one line naming the option (nothing moved)."""
    from protocol.errors import FileFormatError

    try:
        yield
    except FileFormatError as exc:
        raise CalibrateError(f"--output: cannot merge --axes into {exc}") from exc


async def _calibrate(args: argparse.Namespace, console: Any) -> int:
    from fo_firmware_host.calibration.file import read_calibration, write_calibration
    from fo_firmware_host.calibration.merge import (
        MERGE_STEPS,
        changes,
        check_mergeable,
        merge_axes,
    )
    from fo_firmware_host.calibration.procedure import (
        Procedure,
        ProcedureConfig,
        build_calibration,
        tool_version,
    )
    from fo_firmware_host.calibration.record import Recorder
    from fo_firmware_host.calibration.report import run_report
    from fo_firmware_host.calibration.session_io import AbortSwitch, SessionIO

    if args.parallel < 1:
        raise CalibrateError(f"--parallel {args.parallel}: must be >= 1")
    cfg = ProcedureConfig(axes_at_once=args.parallel, zero_method=args.zero)
    switch = AbortSwitch()
    keys = sys.stdin.isatty() and not args.yes
    created = _now()
    version = tool_version()
    base = None  # the file the run is merged into (--axes and an existing file)
    if args.axes is not None and args.command_step in MERGE_STEPS and Path(args.output).exists():
        with _merge_refusal():
            base = read_calibration(args.output)
    with abort_handlers(switch, keys) as pause:
        if args.command_step != "check":
            what = ("runs the closed-loop check (small steps) on" if args.command_step == "verify"
                    else "drives, one at a time and current-limited to "
                    f"{cfg.current_limit_a:.2f} A, to the mechanical stops")
            _confirm(args, console, f"fo calibrate {args.command_step} {what} every selected "
                     "joint. Keep hands clear; q/Esc or Ctrl-C stops all motors. Continue? [y/N]",
                     pause)
        io = await SessionIO.open(args.link, board_current_limit_a=1.4 * cfg.current_limit_a,
                                  slow_divider=CLASSIC_CURRENTS_DIVIDER,
                                  clear_faults=args.clear_faults, abort=switch,
                                  gc_guard=args.gc_guard)
        if io.classic:
            cfg = cfg.for_classic_can()
        try:
            boards = await io.board_serials()
            if args.axes is not None and max(args.axes) >= io.n_axes:
                raise CalibrateError(f"--axes: the module has axes 0..{io.n_axes - 1}")
            if base is not None:
                with _merge_refusal():
                    check_mergeable(base, boards, io.n_axes)
            existing = (await load_for(io, Path(args.output))
                        if args.command_step == "verify" else None)
            recorder = None
            if args.record is not None:
                selected = args.axes if args.axes is not None else list(range(io.n_axes))
                recorder = Recorder(args.record, io.n_axes, boards, tool_version=version,
                                    created=created,
                                    config={**cfg.to_json(), "selected_axes": selected})
            with _progress(console, not args.quiet) as tick:
                proc = Procedure(io, cfg, recorder, tick)
                if existing is not None:
                    await proc.check()
                    chosen = await verify_file(io, proc, existing, args.axes, tick)
                else:

                    def before_zero() -> None:
                        if cfg.zero_method == "jig":
                            _confirm(args, console, "Put the FO on the flat calibration jig, "
                                     "every joint resting in it, then press Enter [Y/n]",
                                     pause, enter=True)

                    await run_steps(proc, _NEEDS[args.command_step], args.axes,
                                    cfg.zero_method, before_zero)
                    chosen = args.axes if args.axes is not None else list(range(io.n_axes))
            warnings = sorted(f"board {n}: {bit}" for n, bit in io.warnings)
            sync_hz = 1.0 / io.dt
        except BaseException:
            await io.close(after_error=True)
            raise
        await io.close()
    run = proc.run
    writes = args.command_step in ("cable", "all") or base is not None
    cal_bytes = None
    changed: list[Change] = []
    if base is not None:
        cal = merge_axes(base, run.axes, chosen, args.command_step, created, version)
        changed = changes(base, cal, chosen)
    elif writes:
        cal = build_calibration(run.axes, boards, created, version)
    if writes:
        cal_bytes = write_calibration(args.output, cal, dry_run=args.dry_run)
    report = run_report(
        args.command_step, run, chosen, boards, link=args.link, created=created,
        tool_version=version, calibration_file=str(args.output) if writes or
        args.command_step == "verify" else None,
        written=writes and not args.dry_run,
        extra={"board_warnings": warnings, "zero_method": cfg.zero_method, "sync_hz": sync_hz,
               "merged": base is not None, "changes": [c.to_json() for c in changed]},
    )
    if base is not None:
        print_changes(console, str(args.output), chosen, changed)
    if writes or args.command_step == "verify":
        _write_outputs(args, console, report, cal_bytes)
    return _finish(args, console, f"fo calibrate {args.command_step}", report)


def _step_command(args: argparse.Namespace) -> int:
    import asyncio

    console = _console(args)
    args.gc_guard = realtime.GcGuard()
    grant = realtime.apply_realtime(realtime.request_from_args(args), gc_guard=args.gc_guard)
    for line in grant.refused:
        print(f"fo calibrate: warning: {line}", file=sys.stderr)
    try:
        return asyncio.run(_calibrate(args, console))
    finally:
        args.gc_guard.disarm()


def _fit_command(args: argparse.Namespace) -> int:
    from fo_firmware_host.calibration.file import write_calibration
    from fo_firmware_host.calibration.procedure import (
        ProcedureConfig,
        Run,
        build_calibration,
        fit_recording,
    )
    from fo_firmware_host.calibration.record import load_recording
    from fo_firmware_host.calibration.report import run_report

    console = _console(args)
    rec = load_recording(args.dir)
    axes = fit_recording(rec)
    cfg = ProcedureConfig.from_json(dict(rec.config))
    run = Run(cfg, axes, list(rec.steps))
    for r in rec.steps:
        run.module_time_s += r.trace.duration
        run.step_time_s[r.step] = run.step_time_s.get(r.step, 0.0) + r.trace.duration
    chosen = rec.config.get("selected_axes")
    driven = [int(a) for a in chosen] if isinstance(chosen, list) else list(range(rec.n_axes))
    cal = build_calibration(axes, rec.boards, rec.created, rec.tool_version)
    write_calibration(args.output, cal, dry_run=args.dry_run)
    report = run_report("fit", run, driven, list(rec.boards), link=f"recording:{rec.path}",
                        created=rec.created, tool_version=rec.tool_version,
                        calibration_file=str(args.output), written=not args.dry_run)
    _write_outputs(args, console, report, b"")
    return _finish(args, console, f"fo calibrate fit {rec.path}", report)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", type=output_file, default=Path(DEFAULT_FILE),
                   help=f"calibration file (default {DEFAULT_FILE})")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--dry-run", action="store_true", help="write nothing")
    p.add_argument("--quiet", action="store_true", help="no table or progress on stderr")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``fo calibrate``."""
    top = subparsers.add_parser("calibrate", help="calibrate a motor module (zero, direction, "
                                "backlash, friction)", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    steps = top.add_subparsers(dest="command_step", metavar="STEP", required=True)
    helps = {
        "check": "boards and every encoder judged at rest",
        "direction": "encoder direction and motor sign per axis (after check)",
        "zero": "zero offsets from the stops or the jig (after direction)",
        "cable": "backlash and friction sweeps; writes the file (after zero)",
        "verify": "closed-loop check of an existing calibration file",
        "all": "check, direction, zero, cable, verify; writes the file",
    }
    for name in STEP_COMMANDS:
        p = steps.add_parser(name, help=helps[name])
        p.add_argument("--link", type=link_url, required=True,
                       help="module link URL (emu://?seed=5, ...)")
        _common(p)
        p.add_argument("--yes", "-y", action="store_true", help="no questions (unattended)")
        p.add_argument("--record", type=output_dir, default=None, metavar="DIR",
                       help="keep every sample in DIR (for `fo calibrate fit DIR`)")
        p.add_argument("--axes", type=parse_axes, default=None, metavar="LIST",
                       help="only these axes, e.g. 0,3,8-11 (default all)")
        p.add_argument("--parallel", type=count(1), default=6, metavar="N",
                       help="axes driven at once, at most one per board (default 6; 1: one "
                       "axis at a time)")
        p.add_argument("--zero", choices=("stops", "jig"), default="stops",
                       help="zero method: automatic stops (default) or the flat jig")
        p.add_argument("--clear-faults", action="store_true",
                       help="clear latched board faults before starting")
        realtime.add_arguments(p)
        p.set_defaults(func=_step_command)
    p = steps.add_parser("fit", help="rerun the fits on a recording (--record DIR)")
    p.add_argument("dir", type=input_dir, help="recording directory")
    _common(p)
    p.set_defaults(func=_fit_command)
