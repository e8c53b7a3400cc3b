"""The daemon's TOML configuration (`fo daemon --config FILE`), validated on load.

Every key is optional except where noted; the defaults below are the
documented ones (``fo_firmware_host/data/daemon.example.toml`` lists them
all). Relative paths are taken relative to the config file's directory.
Unknown keys are refused (a typo must not silently fall back to a default),
and every refusal is one :class:`~protocol.errors.FileFormatError` line
naming the file and the key::

    version = 1                      # config format version (only 1)
    link = "emu://"                  # link URL (protocol.link_url)
    calibration = ""                 # calibration file; "" = nominal (uncalibrated)
    tables = "tables"                # directory of .fot lookup tables
    table = ""                       # table loaded at start (file name in `tables`)

    [module]      boards = 6, axes_per_board = 4, first_node = 1
    [limits]      joint_rad = 0.436, velocity_rad_s = 2.0,
                  acceleration_rad_s2 = 20.0, tension_max_n = 10.0, stream_hz = 100.0
    [control]     rate_hz = the link's (1000; 333.3 on classic CAN), late_fault_cycles = 25,
                  silent_board_cycles = 20 (below the 50 ms watchdog: 15 at 333.3 Hz),
                  degraded = "stop" | "allow"   (a failed joint encoder: fault, or run
                  the axis on its motor encoder: docs/technician.md)
    [api]         socket = default_socket_path(), mode = 0o660, group = "",
                  client_queue = 256
    [api.tcp]     host = "127.0.0.1", port = 7878, token_file = "" | token = ""
    [telemetry]   enabled = true, directory = "telemetry", chunk_cycles = 60000,
                  max_bytes = 2_000_000_000, queue_cycles = 16384
    [realtime]    policy = "" | "fifo" | "rr", priority = 20, cpus = [],
                  lock_memory = false, gc = true, kernel_workers = false, threads = false,
                  user_tuning = true, cpu_latency_us = (absent) (opt-in but for gc and
                  user_tuning, which need no privilege; refusals are warnings)
    [tap]         socket = "" (tap.sock beside the API socket), log = "" | "frames.log" |
                  "frames.blf", log_max_bytes = 50_000_000, queue_frames = 65536
                  (absent: no tap; docs/technician.md)
    [web]         listen = "127.0.0.1:8080", token_file = "" | token = "", client_queue = 64
                  (absent: no web server; a token is required unless listen is loopback)
"""

from __future__ import annotations

import ipaddress
import math
import os
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from fo_firmware_host.daemon.paths import default_socket_path
from fo_firmware_host.daemon.tap import LOG_SUFFIXES
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY
from fo_firmware_host.realtime import (
    FAIR_SLICE_S,
    KERNEL_WORKER_PRIORITY,
    OTHER_THREADS_PRIORITY,
    SWITCH_INTERVAL_S,
    Policy,
    RealtimeRequest,
)
from protocol.errors import FileFormatError, LinkURLError
from protocol.link_url import CanLink, EmuLink, parse_link
from protocol.schema import CLASSIC_SYNC_HZ

CONFIG_VERSION = 1
N_AXES = 24
"""Axes the kinematics and the control core are written for."""
MIN_TOKEN_LEN = 16


@dataclass(frozen=True)
class ModuleLayout:
    """The motor module: ``boards`` boards of ``axes_per_board`` axes, node ids from ``first_node``.

    Board ``k`` (0-based) has node id ``first_node + k`` and drives axes
    ``k * axes_per_board ... + axes_per_board - 1`` (docs/kinematics.md).
    """

    boards: int = 6
    axes_per_board: int = 4
    first_node: int = 1

    @property
    def n_axes(self) -> int:
        return self.boards * self.axes_per_board

    @property
    def nodes(self) -> tuple[int, ...]:
        """Node ids of the boards, in axis order."""
        return tuple(range(self.first_node, self.first_node + self.boards))

    def axes_of(self, node: int) -> range:
        """Axes driven by board ``node``."""
        k = node - self.first_node
        if not 0 <= k < self.boards:
            raise KeyError(f"no board with node id {node}")
        return range(k * self.axes_per_board, (k + 1) * self.axes_per_board)


@dataclass(frozen=True)
class Limits:
    """Motion limits the daemon enforces on every target, on top of the calibration's."""

    joint_rad: float = DEFAULT_GEOMETRY.alpha_max
    """|q| <= this for every actuated joint (never above the geometry's limit)."""
    velocity_rad_s: float = 2.0
    acceleration_rad_s2: float = 20.0
    tension_max_n: float = 10.0
    """Cap on either cable's tension (the calibration's own maximum also applies)."""
    stream_hz: float = 100.0
    """Highest sustained rate of stream-shapes requests per client."""


DEGRADED_POLICIES = ("stop", "allow")


@dataclass(frozen=True)
class ControlSettings:
    """The loop: its expected rate and the overrun/silence thresholds that fault it."""

    rate_hz: float = 1000.0
    """SYNC rate the module is asked for (the loop is paced by it); default the link's own
    (:func:`link_rate_hz`)."""
    late_fault_cycles: int = 25
    """Consecutive late cycles at a lowered rate that fault (at full rate the loop's pacing
    halves the rate first: docs/control.md, "Pacing"): 25 at half of 1 kHz span the boards'
    50 ms watchdog. (10 faulted a real-time render at half rate, load 1.7, while the
    pacing's own rule, 50 late of 100, had not.)"""
    silent_board_cycles: int = 20
    """Consecutive cycles without a board's feedback that fault (below its 50 ms watchdog;
    default :func:`silent_cycles` of the rate)."""
    degraded: str = "stop"
    """A failed joint encoder: "stop" faults the module, "allow" runs that axis on its motor
    encoder (``control.degraded``) and reports it degraded."""
    given: tuple[str, ...] = ()
    """Which of ``rate_hz`` and ``silent_board_cycles`` the file gave; the others follow the
    link (`fo daemon --link` derives them again)."""

    def for_link(self, url: str) -> ControlSettings:
        """These settings on ``url``: the rate and silence not given follow its kind."""
        rate = self.rate_hz if "rate_hz" in self.given else link_rate_hz(url)
        silent = (self.silent_board_cycles if "silent_board_cycles" in self.given
                  else silent_cycles(rate))
        return replace(self, rate_hz=rate, silent_board_cycles=silent)


def link_rate_hz(url: str) -> float:
    """The SYNC rate a link carries by default: ``CLASSIC_SYNC_HZ`` (333.3 Hz) on classic CAN,
    whose bus holds no more for 24 axes (docs/link.md, "Bus budget"), 1 kHz on CAN FD and
    serial; an ``emu://`` URL's own ``sync_hz`` when it names one."""
    spec = parse_link(url)
    if isinstance(spec, CanLink):
        return 1000.0 if spec.fd else CLASSIC_SYNC_HZ
    if isinstance(spec, EmuLink):
        opts = spec.options
        if "sync_hz" in opts:
            return float(opts["sync_hz"])
        named = opts.get("link")
        fd = opts.get("fd", "0").lower() in ("1", "true", "yes")
        classic = named == "classic" or (named is None and not fd and "bitrate" in opts)
        return CLASSIC_SYNC_HZ if classic else 1000.0
    return 1000.0


def silent_cycles(rate_hz: float) -> int:
    """The default silence that faults at ``rate_hz``: 20 cycles, at most 45 ms (the boards'
    watchdog trips at 50 ms: 15 cycles at 333.3 Hz)."""
    return max(1, min(20, int(0.045 * rate_hz + 1e-9)))


@dataclass(frozen=True)
class TcpListener:
    """The optional TCP listener: loopback only, every connection authenticates with the token."""

    host: str = "127.0.0.1"
    port: int = 7878
    token: str = field(default="", repr=False)


@dataclass(frozen=True)
class ApiSettings:
    """The local API: a Unix socket, and optionally a loopback TCP listener."""

    socket: Path = field(default_factory=default_socket_path)
    mode: int = 0o660
    group: str = ""
    """Group given to the socket file ("" = the daemon's own)."""
    client_queue: int = 256
    """Replies queued per client (a client that lets it fill waits for room)."""
    tcp: TcpListener | None = None


@dataclass(frozen=True)
class WebSettings:
    """The web page and WebSocket API (``[web]`` or ``fo daemon --web HOST:PORT``)."""

    host: str = "127.0.0.1"
    port: int = 8080
    token: str = field(default="", repr=False)
    """Required whenever ``host`` is not a loopback address ("" = none: loopback only)."""
    client_queue: int = 64
    """Messages queued per WebSocket client; a client that lets it fill is dropped."""

    @property
    def loopback(self) -> bool:
        return is_loopback(self.host)

    def check(self) -> str | None:
        """Why these settings are refused (None: fine)."""
        if not self.loopback and len(self.token) < MIN_TOKEN_LEN:
            return (f"{self.host} is not a loopback address: the web server then needs a token "
                    f"of >= {MIN_TOKEN_LEN} characters ([web] token or token_file)")
        return None


def is_loopback(host: str) -> bool:
    """True for a loopback IP address or ``localhost``."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) -> (host, port); ValueError with the reason."""
    host, sep, port_s = text.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ValueError(f"{text!r} is not HOST:PORT (e.g. 127.0.0.1:8080; port 0..65535)")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ValueError(f"{host!r} is not an IP address (or localhost)") from None
    return host, int(port_s)


@dataclass(frozen=True)
class TelemetrySettings:
    """Per-cycle recording to a rotating set of .npy chunks."""

    enabled: bool = True
    directory: Path = Path("telemetry")
    chunk_cycles: int = 60_000
    """Records per chunk file (60 s at 1 kHz)."""
    max_bytes: int = 2_000_000_000
    """Oldest chunks are deleted once the set is larger than this."""
    queue_cycles: int = 16_384
    """Records the loop may queue ahead of the writer before it drops (counted)."""


@dataclass(frozen=True)
class RealtimeSettings:
    """Opt-in real-time set-up of the loop's thread (:mod:`fo_firmware_host.realtime`)."""

    policy: Policy | None = None
    """None (normal scheduling), "fifo" or "rr"."""
    priority: int = 20
    cpus: tuple[int, ...] | None = None
    """CPU affinity of the loop's thread (None: any CPU); the helper processes (live shape,
    re-solver, telemetry writer) then run on the other CPUs."""
    lock_memory: bool = False
    gc: bool = True
    """Keep the garbage collector out of the cycle (frozen after start-up, run in the slack).
    On by default: it needs no privilege, and a full collection of the daemon's heap takes
    ~100 ms on a loaded PC, twice the boards' watchdog."""
    kernel_workers: bool = False
    """Raise the kernel's tty-delivering workers to SCHED_FIFO while the daemon runs."""
    threads: bool = False
    """The daemon's other threads (they share the loop's GIL) at SCHED_FIFO 1, and a short
    GIL switch interval."""
    user_tuning: bool = True
    """Under normal scheduling (no ``policy``), what needs no privilege: the 200 us GIL
    switch interval and a 100 us fair-scheduler slice (Linux >= 6.12; left out silently
    where the kernel does not take it). On by default: beside a CPU-bound program it cut
    the late cycles of a 40 s soak from 7.9 / 3.4 % to 2.9 / 1.6 % (docs/daemon.md)."""
    cpu_latency_us: int | None = None
    """The machine's CPU wake-up latency bound held while the daemon runs (PM QoS
    ``/dev/cpu_dma_latency``, root only; 0: idle CPUs poll instead of halting). None:
    leave it."""

    def request(self) -> RealtimeRequest:
        """What to ask the system for."""
        tuned = self.user_tuning and self.policy is None
        return RealtimeRequest(policy=self.policy, priority=self.priority, cpus=self.cpus,
                               lock_memory=self.lock_memory, freeze_gc=self.gc,
                               kernel_workers=KERNEL_WORKER_PRIORITY
                               if self.kernel_workers else None,
                               other_threads=OTHER_THREADS_PRIORITY if self.threads else None,
                               switch_interval_s=SWITCH_INTERVAL_S
                               if self.threads or tuned else None,
                               fair_slice_s=FAIR_SLICE_S if tuned else None, best_effort=tuned,
                               helpers_elsewhere=self.cpus is not None,
                               cpu_latency_us=self.cpu_latency_us)


@dataclass(frozen=True)
class TapSettings:
    """The frame tap (``daemon/tap.py``): its socket and its rotating log."""

    socket: Path | None = None
    """None: ``tap.sock`` beside the API socket."""
    log: Path | None = None
    """A .log (candump) or .blf file, rotated; None: no log."""
    log_max_bytes: int = 50_000_000
    queue_frames: int = 65_536
    """Frames queued ahead of the writer thread before it drops (counted)."""


@dataclass(frozen=True)
class DaemonConfig:
    """The whole configuration; :func:`load_config` builds it from a file."""

    link: str = "emu://"
    module: ModuleLayout = ModuleLayout()
    calibration: Path | None = None
    tables: Path = Path("tables")
    table: str = ""
    limits: Limits = Limits()
    control: ControlSettings = ControlSettings()
    api: ApiSettings = field(default_factory=ApiSettings)
    telemetry: TelemetrySettings = TelemetrySettings()
    realtime: RealtimeSettings = RealtimeSettings()
    web: WebSettings | None = None
    """None: no web server (the default)."""
    source: Path | None = None
    """The file this was loaded from (None for the built-in defaults)."""
    tap: TapSettings | None = None
    """None: no frame tap (the default)."""

    def with_link(self, url: str) -> DaemonConfig:
        """A copy with another link URL (`fo daemon --link`), checked like the file's."""
        _check_link(url, self.module, self.source or "<command line>")
        return replace(self, link=url, control=self.control.for_link(url))


class _Section:
    """Typed access to one TOML table; every read key is consumed, leftovers are refused."""

    def __init__(self, path: object, name: str, data: Any) -> None:
        self.path, self.name = path, name
        if not isinstance(data, dict):
            raise self.error("", "must be a table")
        self.data = dict(data)

    def key(self, key: str) -> str:
        return f"{self.name}.{key}" if self.name else key

    def error(self, key: str, reason: str) -> FileFormatError:
        where = f"[{self.name}] " if self.name and not key else ""
        what = f"{self.key(key)}: " if key else ""
        return FileFormatError(self.path, f"{where}{what}{reason}")

    def section(self, key: str) -> _Section | None:
        raw = self.data.pop(key, None)
        return None if raw is None else _Section(self.path, self.key(key), raw)

    def number(self, key: str, default: float | None, lo: float, hi: float, *,
               lo_open: bool = False, integer: bool = False) -> Any:
        raw = self.data.pop(key, None)
        if raw is None:
            return default
        kind = "an integer" if integer else "a number"
        if isinstance(raw, bool) or not isinstance(raw, int if integer else (int, float)):
            raise self.error(key, f"must be {kind}, got {raw!r}")
        if not math.isfinite(raw):
            raise self.error(key, f"must be finite, got {raw!r}")
        below = raw <= lo if lo_open else raw < lo
        if below or raw > hi:
            opening = "(" if lo_open else "["
            raise self.error(key, f"{raw:g} outside {opening}{lo:g}, {hi:g}]")
        return int(raw) if integer else float(raw)

    def string(self, key: str, default: str) -> str:
        raw = self.data.pop(key, None)
        if raw is None:
            return default
        if not isinstance(raw, str):
            raise self.error(key, f"must be a string, got {raw!r}")
        return raw

    def boolean(self, key: str, default: bool) -> bool:
        raw = self.data.pop(key, None)
        if raw is None:
            return default
        if not isinstance(raw, bool):
            raise self.error(key, f"must be true or false, got {raw!r}")
        return raw

    def done(self) -> None:
        if self.data:
            key = sorted(self.data)[0]
            raise self.error(key, "unknown key")


def _resolve(base: Path, raw: str) -> Path:
    p = Path(raw).expanduser()
    return p if p.is_absolute() else base / p


def _check_link(url: str, module: ModuleLayout, path: object) -> None:
    try:
        spec = parse_link(url)
    except LinkURLError as exc:
        raise FileFormatError(path, f"link: {exc}") from None
    if isinstance(spec, EmuLink) and (spec.boards, spec.axes) != (
        module.boards,
        module.axes_per_board,
    ):
        raise FileFormatError(
            path,
            f"link: emulated module has {spec.boards}x{spec.axes} axes but [module] says "
            f"{module.boards}x{module.axes_per_board}",
        )


def _mode(sec: _Section, key: str, default: int) -> int:
    raw = sec.data.pop(key, None)
    if raw is None:
        return default
    if isinstance(raw, str):
        try:
            raw = int(raw, 8)
        except ValueError:
            raise sec.error(key, f"{raw!r} is not an octal mode like \"0660\"") from None
    if isinstance(raw, bool) or not isinstance(raw, int):
        raise sec.error(key, f"must be an octal mode (0o660 or \"0660\"), got {raw!r}")
    if raw & ~0o770 or (raw & 0o600) != 0o600:
        raise sec.error(key, f"0o{raw:o}: must give the owner rw and others nothing "
                        "(0o600..0o660)")
    return raw


def _token(sec: _Section, base: Path) -> str:
    token = sec.string("token", "")
    token_file = sec.string("token_file", "")
    if token and token_file:
        raise sec.error("token", "give token or token_file, not both")
    if token_file:
        tpath = _resolve(base, token_file)
        try:
            token = tpath.read_text().strip()
        except OSError as exc:
            raise sec.error("token_file", f"cannot read {tpath}: {exc.strerror or exc}") from None
    if token and len(token) < MIN_TOKEN_LEN:
        raise sec.error("token", f"needs a token of >= {MIN_TOKEN_LEN} characters")
    return token


def _web(sec: _Section, base: Path) -> WebSettings:
    try:
        host, port = parse_listen(sec.string("listen", "127.0.0.1:8080"))
    except ValueError as exc:
        raise sec.error("listen", str(exc)) from None
    web = WebSettings(host, port, _token(sec, base),
                      sec.number("client_queue", 64, 4, 65536, integer=True))
    if (why := web.check()) is not None:
        raise sec.error("listen", why)
    sec.done()
    return web


def _tcp(sec: _Section, base: Path) -> TcpListener:
    host = sec.string("host", "127.0.0.1")
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        raise sec.error("host", f"{host!r} is not an IP address (use 127.0.0.1 or ::1)") from None
    if not loopback:
        raise sec.error("host", f"{host} is not a loopback address: the API is local only")
    port = sec.number("port", 7878, 1, 65535, integer=True)
    token = _token(sec, base)
    if len(token) < MIN_TOKEN_LEN:
        raise sec.error("token", f"a TCP listener needs a token of >= {MIN_TOKEN_LEN} characters")
    sec.done()
    return TcpListener(host, port, token)


def parse_config(data: dict[str, Any], path: object = "<config>",
                 base: Path | None = None) -> DaemonConfig:
    """Validate parsed TOML ``data``; relative paths are resolved against ``base``."""
    base = base if base is not None else Path.cwd()
    top = _Section(path, "", data)
    version = top.number("version", CONFIG_VERSION, 0, 1 << 31, integer=True)
    if version != CONFIG_VERSION:
        raise top.error("version",
                        f"{version} is not supported (this daemon reads {CONFIG_VERSION})")

    module = ModuleLayout()
    if (sec := top.section("module")) is not None:
        module = ModuleLayout(
            sec.number("boards", 6, 1, 127, integer=True),
            sec.number("axes_per_board", 4, 1, 10, integer=True),
            sec.number("first_node", 1, 1, 127, integer=True),
        )
        if module.first_node + module.boards - 1 > 127:
            raise sec.error("first_node", "node ids must stay within 1..127")
        if module.n_axes != N_AXES:
            raise sec.error("boards", f"{module.boards} boards x {module.axes_per_board} axes = "
                            f"{module.n_axes}, the FO has {N_AXES} actuated joints")
        sec.done()

    link = top.string("link", "emu://")
    _check_link(link, module, path)
    cal_raw = top.string("calibration", "")
    calibration = _resolve(base, cal_raw) if cal_raw else None
    tables = _resolve(base, top.string("tables", "tables"))
    table = top.string("table", "")
    if table and (Path(table).name != table or table in (".", "..")):
        raise top.error("table", f"{table!r} must be a file name inside `tables`")

    limits = Limits()
    if (sec := top.section("limits")) is not None:
        jmax = DEFAULT_GEOMETRY.alpha_max
        limits = Limits(
            sec.number("joint_rad", jmax, 0.0, jmax, lo_open=True),
            sec.number("velocity_rad_s", 2.0, 0.0, 50.0, lo_open=True),
            sec.number("acceleration_rad_s2", 20.0, 0.0, 5000.0, lo_open=True),
            sec.number("tension_max_n", 10.0, 0.0, 50.0, lo_open=True),
            sec.number("stream_hz", 100.0, 0.0, 100.0, lo_open=True),
        )
        sec.done()

    control = ControlSettings().for_link(link)
    if (sec := top.section("control")) is not None:
        given = tuple(k for k in ("rate_hz", "silent_board_cycles") if k in sec.data)
        rate = sec.number("rate_hz", control.rate_hz, 10.0, 2000.0)
        control = ControlSettings(
            rate,
            sec.number("late_fault_cycles", ControlSettings.late_fault_cycles, 1, 10_000,
                       integer=True),
            sec.number("silent_board_cycles", silent_cycles(rate), 1, 10_000, integer=True),
            sec.string("degraded", "stop"),
            given,
        )
        if control.degraded not in DEGRADED_POLICIES:
            raise sec.error("degraded", f"must be one of {', '.join(DEGRADED_POLICIES)}, got "
                            f"{control.degraded!r}")
        sec.done()
        if control.silent_board_cycles / control.rate_hz >= 0.05:
            raise sec.error("silent_board_cycles", f"{control.silent_board_cycles} cycles at "
                            f"{control.rate_hz:g} Hz is not below the boards' 50 ms watchdog")

    api = ApiSettings()
    if (sec := top.section("api")) is not None:
        raw_socket = sec.string("socket", "")
        socket = _resolve(base, raw_socket) if raw_socket else default_socket_path()
        mode = _mode(sec, "mode", 0o660)
        group = sec.string("group", "")
        queue = sec.number("client_queue", 256, 16, 65536, integer=True)
        tcp_sec = sec.section("tcp")
        tcp = _tcp(tcp_sec, base) if tcp_sec is not None else None
        sec.done()
        api = ApiSettings(socket, mode, group, queue, tcp)

    telemetry = TelemetrySettings(directory=base / "telemetry")
    if (sec := top.section("telemetry")) is not None:
        telemetry = TelemetrySettings(
            sec.boolean("enabled", True),
            _resolve(base, sec.string("directory", "telemetry")),
            sec.number("chunk_cycles", 60_000, 100, 10_000_000, integer=True),
            sec.number("max_bytes", 2_000_000_000, 1_000_000, 1 << 50, integer=True),
            sec.number("queue_cycles", 16_384, 64, 10_000_000, integer=True),
        )
        sec.done()

    realtime = RealtimeSettings()
    if (sec := top.section("realtime")) is not None:
        realtime = _realtime(sec)

    web = _web(sec, base) if (sec := top.section("web")) is not None else None

    tap = None
    if (sec := top.section("tap")) is not None:
        raw_socket, raw_log = sec.string("socket", ""), sec.string("log", "")
        tap = TapSettings(_resolve(base, raw_socket) if raw_socket else None,
                          _resolve(base, raw_log) if raw_log else None,
                          sec.number("log_max_bytes", 50_000_000, 10_000, 1 << 40, integer=True),
                          sec.number("queue_frames", 65_536, 1024, 1 << 24, integer=True))
        if tap.log is not None and tap.log.suffix.lower() not in LOG_SUFFIXES:
            raise sec.error("log", f"{raw_log!r}: use a .log (candump) or .blf file")
        sec.done()

    top.done()
    return DaemonConfig(link, module, calibration, tables, table, limits, control, api, telemetry,
                        realtime, web, tap=tap)


def _realtime(sec: _Section) -> RealtimeSettings:
    raw_policy = sec.string("policy", "")
    if raw_policy not in ("", "fifo", "rr"):
        raise sec.error("policy", f"{raw_policy!r}: expected \"fifo\", \"rr\" or \"\" (normal)")
    policy: Policy | None = "fifo" if raw_policy == "fifo" else "rr" if raw_policy == "rr" else None
    priority = sec.number("priority", 20, 1, 99, integer=True)
    raw = sec.data.pop("cpus", None)
    cpus = None
    if raw is not None:
        if not isinstance(raw, list) or any(isinstance(c, bool) or not isinstance(c, int)
                                            or c < 0 for c in raw):
            raise sec.error("cpus", f"must be a list of CPU numbers like [1], got {raw!r}")
        cpus = tuple(sorted(set(raw))) or None
    out = RealtimeSettings(policy, priority, cpus, sec.boolean("lock_memory", False),
                           sec.boolean("gc", True), sec.boolean("kernel_workers", False),
                           sec.boolean("threads", False), sec.boolean("user_tuning", True),
                           sec.number("cpu_latency_us", None, 0, 2**31 - 1, integer=True))
    sec.done()
    return out


def load_config(path: str | os.PathLike[str]) -> DaemonConfig:
    """Read and validate a config file; :class:`FileFormatError` (one line) if refused."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise FileFormatError(p, f"cannot read config: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise FileFormatError(p, "config is not UTF-8 text") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FileFormatError(p, f"not valid TOML: {exc}") from None
    return replace(parse_config(data, p, p.resolve().parent), source=p)


__all__ = [
    "CONFIG_VERSION",
    "ApiSettings",
    "ControlSettings",
    "DaemonConfig",
    "Limits",
    "ModuleLayout",
    "RealtimeSettings",
    "TcpListener",
    "TelemetrySettings",
    "WebSettings",
    "default_socket_path",
    "is_loopback",
    "load_config",
    "parse_config",
    "parse_listen",
]
