"""`fo monitor`: a live decoded view of a link's traffic, a raw-frame recorder and a replayer.

    fo monitor serial:///dev/ttyACM0                 one line per message
    fo monitor can://virtual/fo --json --board 3     JSON lines, board 3 only
    fo monitor emu:// --type feedback --type heartbeat --log run.asc
    fo monitor --replay run.asc                      decode a recording
    fo monitor can://slcan/dev/pts/3 --top           a live table, one row per CAN id
    fo monitor --daemon [TAP_SOCKET]                 what a running daemon sends and receives

``--log FILE`` records every raw frame received (before the filters) through
python-can's writers, chosen by suffix (``.log`` candump, ``.asc``, ``.blf``,
``.mf4`` with asammdf; ``.trc``, ``.csv`` and ``.db`` only on classic CAN, since
they cannot hold CAN FD frames), flushed after each frame so a killed monitor loses nothing
already received (``.blf`` writes compressed containers: it is complete
only when the monitor ends normally, e.g. on Ctrl-C or SIGTERM). Statistics
are printed on exit (stderr; with ``--json`` a last ``{"summary": ...}`` line).
``emu://`` runs the emulated module in real time unless ``realtime=0``.
``--daemon`` reads the tap of a running `fo daemon` (its ``[tap]`` section:
``tap.sock`` beside the API socket unless given) instead of opening the port the
daemon holds: both directions, times in Unix time (docs/technician.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from fo_firmware_host import strict_json
from protocol import codec, schema
from protocol.bus_timing import fd_length
from protocol.errors import FileFormatError, FOError, RemoteProtocolError
from protocol.ids import Record
from protocol.link_url import CanLink, EmuLink, LinkSpec, parse_link
from tools._args import (
    MAX_SECONDS,
    count,
    finite,
    input_file,
    link_url,
    output_file,
    socket_path,
)

#: seconds without a frame before the monitor says why the link may be silent.
SILENCE_S = 2.0
MESSAGE_NAMES = {cls.__name__.lower(): cls for cls in schema.MESSAGES}


def _value(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, tuple):
        return [_value(v) for v in value]
    if isinstance(value, float):
        return round(value, 6)
    return value


def describe(t: float, record: Record) -> dict[str, Any]:
    """One record as a JSON-able dict: time, id, node, type and decoded fields (or error)."""
    out: dict[str, Any] = {"t": round(t, 6), "id": record.can_id, "node": record.node}
    try:
        message = codec.decode(record)
    except RemoteProtocolError as exc:
        out.update(type=None, data=record.data.hex(), error=str(exc))
        return out
    out["type"] = type(message).__name__
    for f in dataclasses.fields(message):
        if f.name != "node":
            out[f.name] = _value(getattr(message, f.name))
    return out


def fields_text(entry: dict[str, Any]) -> str:
    """The decoded fields of a :func:`describe` entry as ``key=value`` text (or the error)."""
    if entry["type"] is None:
        return f"{entry['data']}  ({entry['error']})"
    fields = []
    for key, value in entry.items():
        if key in ("t", "id", "node", "type"):
            continue
        text = ",".join(str(v) for v in value) if isinstance(value, list) else str(value)
        if key == "words":
            text = ",".join(f"{v:04X}" for v in value)
        fields.append(f"{key}={text}")
    return " ".join(fields)


def format_line(entry: dict[str, Any]) -> str:
    """The text line of a :func:`describe` entry."""
    head = f"{entry['t']:12.6f}  0x{entry['id']:03X}  node {entry['node']:3d}  "
    if entry["type"] is None:
        return head + "?? " + fields_text(entry)
    return head + f"{entry['type']:<16} " + fields_text(entry)


class Filter:
    """Which records to show: by board (node) and message type."""

    def __init__(self, boards: list[int] | None, types: list[str] | None) -> None:
        self.boards = set(boards) if boards else None
        self.functions: set[int] | None = None
        if types:
            self.functions = set()
            for name in types:
                cls = MESSAGE_NAMES.get(name.lower())
                if cls is None:
                    raise FOError(f"unknown message type {name!r} (one of "
                                  f"{', '.join(sorted(MESSAGE_NAMES))})")
                self.functions.add(cls.FUNCTION)

    def __call__(self, record: Record) -> bool:
        if self.boards is not None and record.node not in self.boards:
            return False
        return self.functions is None or record.function in self.functions


class Printer:
    """Prints records (filtered) as text or JSON lines and counts them."""

    def __init__(self, out: TextIO, *, as_json: bool, keep: Filter) -> None:
        self.out = out
        self.as_json = as_json
        self.keep = keep
        self.counts: Counter[str] = Counter()
        self.shown = 0

    def __call__(self, t: float, record: Record) -> None:
        if not self.keep(record):
            return
        entry = describe(t, record)
        self.counts[entry["type"] or "undecodable"] += 1
        self.shown += 1
        self.out.write((strict_json.dumps(entry) if self.as_json else format_line(entry)) + "\n")
        self.out.flush()

    def idle(self, now: float) -> None:
        """Called after every receive, with the link's time (a live view redraws here)."""


#: python-can's log formats (by suffix) that it reads back, and whether they hold CAN FD.
LOG_FORMATS = {".log": True, ".asc": True, ".blf": True, ".mf4": True,
               ".trc": False, ".csv": False, ".db": False}


def carries_fd(spec: LinkSpec) -> bool:
    """Whether frames over 8 bytes cross the link (CAN FD, or the serial bridge's records)."""
    if isinstance(spec, CanLink):
        return spec.fd
    if isinstance(spec, EmuLink):
        from fo_firmware_host.link.emu import module_config
        from hil_mock.bus import LinkKind

        return bool(module_config(spec).link is not LinkKind.CLASSIC)
    return True


def check_log_format(path: str | Path, *, fd: bool) -> None:
    """Refuse (FileFormatError, one line) a log format that cannot hold the link's frames."""
    import importlib.util

    name = str(path).lower().removesuffix(".gz")
    suffix = name[name.rfind("."):] if "." in name.rsplit("/", 1)[-1] else ""
    if suffix not in LOG_FORMATS:
        raise FileFormatError(path, f"cannot record: {suffix or 'no suffix'} is not a format "
                              f"python-can reads back (use {', '.join(LOG_FORMATS)})")
    if fd and not LOG_FORMATS[suffix]:
        raise FileFormatError(path, f"cannot record: {suffix} cannot hold the CAN FD frames of "
                              "this link (python-can would drop them); use .log, .asc or .blf")
    if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
        raise FileFormatError(path, "cannot record: .mf4 needs the asammdf package "
                              "(pip install asammdf), or use .log, .asc or .blf")


class Recorder:
    """Raw frames to a python-can log file (format by suffix), flushed frame by frame.

    A frame over 8 bytes is written as CAN FD, padded with zeros to the next
    legal CAN FD length as a controller pads it on the wire (decoders ignore
    the padding).
    """

    def __init__(self, path: str, channel: str = "fo") -> None:
        import can

        try:
            self._writer = can.Logger(path)
        except ValueError as exc:
            raise FileFormatError(path, f"cannot record: {exc}") from None
        except OSError as exc:
            raise FileFormatError(path, f"cannot record: {exc.strerror or exc}") from None
        self._message = can.Message
        self._channel = channel
        self.frames = 0

    def __call__(self, timestamp: float, record: Record) -> None:
        data = record.data
        fd = len(data) > 8
        if fd:
            data = data + bytes(fd_length(len(data)) - len(data))
        self._writer.on_message_received(self._message(
            timestamp=timestamp, arbitration_id=record.can_id, data=data,
            is_extended_id=False, is_fd=fd, bitrate_switch=fd, is_rx=True,
            channel=self._channel))
        self.frames += 1
        file = getattr(self._writer, "file", None)
        if file is not None and not file.closed:
            file.flush()

    def close(self) -> None:
        self._writer.stop()


def silence_hint(spec: LinkSpec, seconds: float) -> str:
    """Why a link may have stayed silent for ``seconds`` (one line)."""
    head = f"nothing received on {spec.url()} in {seconds:g} s: "
    if isinstance(spec, CanLink) and spec.interface == "virtual":
        return head + ("python-can's virtual bus exists only inside one process; serve the "
                       "module with `fo emulate --slcan` and monitor the can://slcan/... link "
                       "it prints")
    if isinstance(spec, CanLink):
        return head + (f"is the adapter on the bus and the bus at this bit rate "
                       f"({spec.bitrate} bit/s)?")
    return head + "is the module powered and connected?"


def replay(path: str) -> Iterator[tuple[float, Record]]:
    """The frames of a python-can recording (any format its LogReader reads)."""
    import can

    try:
        reader = can.LogReader(path)
    except (ValueError, OSError) as exc:
        raise FileFormatError(path, f"cannot read recording: {exc}") from None
    for msg in reader:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            continue
        yield msg.timestamp, Record(msg.arbitration_id, bytes(msg.data))


def _summary(printer: Printer, stats: dict[str, Any] | None, recorded: int | None,
             seconds: float | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"shown": printer.shown, "by_type": dict(printer.counts)}
    if seconds is not None:  # watched on a link: how fast it decoded
        out["seconds"] = round(seconds, 3)
        out["per_s"] = round(printer.shown / seconds, 1) if seconds > 0 else None
    if recorded is not None:
        out["recorded"] = recorded
    if stats is not None:
        out["link"] = stats
    return out


def _print_summary(summary: dict[str, Any], *, as_json: bool, out: TextIO) -> None:
    if as_json:
        out.write(strict_json.dumps({"summary": summary}) + "\n")
        return
    err = sys.stderr
    by_type = ", ".join(f"{k} {v}" for k, v in sorted(summary["by_type"].items())) or "none"
    rate = f", {summary['per_s']:g}/s" if summary.get("per_s") is not None else ""
    print(f"fo monitor: {summary['shown']} messages shown{rate} ({by_type})", file=err)
    link = summary.get("link")
    if link:
        keys = ("frames_rx", "frames_tx", "crc_errors", "seq_gaps", "decode_errors",
                "rx_overflows")
        print("fo monitor: link " + ", ".join(f"{k} {link.get(k, 0)}" for k in keys), file=err)
    if "recorded" in summary:
        print(f"fo monitor: {summary['recorded']} frames recorded", file=err)


async def monitor(url: str, printer: Printer, *, count: int | None = None,
                  duration: float | None = None, log: str | None = None) -> dict[str, Any]:
    """Watch ``url`` until ``count`` messages shown, ``duration`` s passed or SIGINT/SIGTERM."""
    import asyncio
    import signal
    import time

    from fo_firmware_host.link import open_link

    spec = parse_link(url)
    options: dict[str, Any] = {}
    if isinstance(spec, EmuLink):
        options["realtime"] = spec.options.get("realtime", "1").lower() in ("1", "true", "yes")
    if log:
        check_log_format(log, fd=carries_fd(spec))
    recorder = Recorder(log) if log else None
    link = await open_link(spec, **options)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    handled = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            handled.append(sig)
        except (RuntimeError, ValueError):  # not the main thread
            pass
    t_link0, t_wall0 = link.now(), time.time()
    end = None if duration is None else t_link0 + duration
    heard = False
    try:
        while not stop.is_set():
            now = link.now()
            if end is not None and now >= end:
                break
            if not heard and now - t_link0 >= SILENCE_S:
                heard = True
                print(f"fo monitor: {silence_hint(spec, SILENCE_S)}", file=sys.stderr)
            item = await link.recv(min(now + 0.1, end) if end is not None else now + 0.1)
            printer.idle(link.now())
            if item is None:
                continue
            heard = True
            t, record = item
            if recorder is not None:
                recorder(t_wall0 + (t - t_link0), record)
            printer(t, record)
            if count is not None and printer.shown >= count:
                break
    finally:
        for sig in handled:
            loop.remove_signal_handler(sig)
        t_last = link.now()
        await link.close()
        if recorder is not None:
            recorder.close()
    return _summary(printer, link.stats.as_dict(), recorder.frames if recorder else None,
                    t_last - t_link0)


def watch_daemon(path: Path, printer: Printer, *, count: int | None = None,
                 duration: float | None = None, log: str | None = None) -> dict[str, Any]:
    """Print a running daemon's tap until ``count`` shown, ``duration`` s or Ctrl-C."""
    import selectors
    import socket
    import time

    from fo_firmware_host.daemon.tap import parse_candump_line

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.connect(str(path))
    except OSError as exc:
        sock.close()
        raise FOError(f"--daemon: no tap at {path} ({exc.strerror or exc}); does the daemon's "
                      "config have a [tap] section?") from None
    if log:
        check_log_format(log, fd=True)
    recorder = Recorder(log) if log else None
    sel = selectors.DefaultSelector()
    sel.register(sock, selectors.EVENT_READ)
    end = None if duration is None else time.monotonic() + duration
    rest, frames, ended = b"", 0, False
    try:
        while not ended and (end is None or time.monotonic() < end):
            if not sel.select(0.1):
                continue
            chunk = sock.recv(1 << 16)
            if not chunk:
                print("fo monitor: the daemon closed the tap", file=sys.stderr)
                break
            *lines, rest = (rest + chunk).split(b"\n")
            for line in lines:
                parsed = parse_candump_line(line.decode("ascii", "replace"))
                if parsed is None:
                    continue
                frames += 1
                t, record, _rx = parsed
                if recorder is not None:
                    recorder(t, record)
                printer(t, record)
                if count is not None and printer.shown >= count:
                    ended = True
                    break
    finally:
        sel.close()
        sock.close()
        if recorder is not None:
            recorder.close()
    return {**_summary(printer, None, recorder.frames if recorder else None),
            "tap_frames": frames}


def run(args: argparse.Namespace) -> int:
    """The `fo monitor` command."""
    import asyncio

    keep = Filter(args.board, args.type)
    if args.daemon is not None:
        if args.link or args.replay or args.top:
            raise FOError("--daemon reads a running daemon's tap: no LINK, --replay or --top")
        from fo_firmware_host.daemon.paths import default_socket_path

        path = args.daemon or default_socket_path().with_name("tap.sock")
        try:
            summary = watch_daemon(path, Printer(sys.stdout, as_json=args.json, keep=keep),
                                   count=args.count, duration=args.duration, log=args.log)
        except KeyboardInterrupt:
            return 130
        _print_summary(summary, as_json=args.json, out=sys.stdout)
        return 0
    if args.top:
        if args.replay or not args.link:
            raise FOError("--top watches a LINK (not --replay)")
        return _run_top(args, keep)
    printer = Printer(sys.stdout, as_json=args.json, keep=keep)
    if args.replay:
        if args.link:
            raise FOError("give a LINK or --replay FILE, not both")
        for t, record in replay(args.replay):
            printer(t, record)
            if args.count is not None and printer.shown >= args.count:
                break
        summary = _summary(printer, None, None)
    else:
        if not args.link:
            raise FOError("give a LINK (serial://..., can://..., emu://) or --replay FILE")
        try:
            summary = asyncio.run(monitor(args.link, printer, count=args.count,
                                          duration=args.duration, log=args.log))
        except KeyboardInterrupt:
            return 130
    _print_summary(summary, as_json=args.json, out=sys.stdout)
    return 0


def _run_top(args: argparse.Namespace, keep: Filter) -> int:
    """``--top``: the live per-id table until Ctrl-C, ``--count`` or ``--duration``."""
    import asyncio

    from tools._top import LiveTop

    top = LiveTop(sys.stdout, keep=keep, title=f"fo monitor {args.link}")
    try:
        with top:
            summary = asyncio.run(monitor(args.link, top, count=args.count,
                                          duration=args.duration, log=args.log))
    except KeyboardInterrupt:
        return 130
    if args.json:
        summary["top"] = [row.as_dict() for row in top.model.rows(top.now)]
    _print_summary(summary, as_json=args.json, out=sys.stdout)
    return 0


def register(subparsers: Any) -> None:
    """Add `fo monitor`."""
    p = subparsers.add_parser("monitor", help="watch, record or replay a link's traffic",
                              description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("link", nargs="?", type=link_url, help="link URL (serial://, can://, emu://)")
    p.add_argument("--replay", type=input_file, metavar="FILE",
                   help="decode a recording instead of a link")
    p.add_argument("--daemon", nargs="?", const="", type=socket_path, metavar="TAP_SOCKET",
                   help="a running daemon's traffic, from its tap (default tap.sock beside "
                   "the default API socket)")
    p.add_argument("--json", action="store_true", help="one JSON object per message")
    p.add_argument("--top", action="store_true",
                   help="a live table, one row per CAN id: rate, last value, counters")
    p.add_argument("--board", type=count(1, 127), action="append", metavar="N",
                   help="only board N (repeatable)")
    p.add_argument("--type", action="append", metavar="NAME",
                   help="only messages of this type, e.g. feedback, heartbeat (repeatable)")
    p.add_argument("--log", type=output_file, metavar="FILE",
                   help="record raw frames (.log, .asc, .blf, ...)")
    p.add_argument("--count", type=count(1), metavar="N", help="stop after N messages shown")
    p.add_argument("--duration", type=finite(0, MAX_SECONDS, lo_open=True), metavar="S",
                   help="stop after S seconds")
    p.set_defaults(func=run)
