"""Link URLs: the one parser every subcommand uses to name a link to a motor module.

    serial:///dev/ttyACM0?baud=2000000
    can://socketcan/can0?bitrate=1000000&fd=1&data_bitrate=5000000
    can://virtual/fo
    emu://?boards=6&axes=4&seed=7&link=serial|classic|fd&faults=SPEC&plant=FILE&sync_hz=1000

A malformed URL raises :class:`~protocol.errors.LinkURLError` with one line
naming the bad part: an unknown, repeated or unparseable option (booleans are
0 or 1; numbers finite and in range) is refused, never guessed at.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlsplit

from protocol.errors import LinkURLError


@dataclass(frozen=True)
class SerialLink:
    """A serial port (USB CDC to the bridge, or a pty)."""

    path: str
    baud: int = 2_000_000

    def url(self) -> str:
        return f"serial://{self.path}?baud={self.baud}"


@dataclass(frozen=True)
class CanLink:
    """A python-can bus."""

    interface: str
    channel: str
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int = 5_000_000

    def url(self) -> str:
        tail = f"&fd=1&data_bitrate={self.data_bitrate}" if self.fd else ""
        return f"can://{self.interface}/{self.channel}?bitrate={self.bitrate}{tail}"


@dataclass(frozen=True)
class EmuLink:
    """The emulated motor module, built in the caller's process."""

    boards: int = 6
    axes: int = 4
    seed: int = 0
    options: dict[str, str] = field(default_factory=dict)

    def url(self) -> str:
        extra = "".join(f"&{k}={v}" for k, v in sorted(self.options.items()))
        return f"emu://?boards={self.boards}&axes={self.axes}&seed={self.seed}{extra}"


LinkSpec = SerialLink | CanLink | EmuLink

MAX_SYNC_HZ = 10_000.0
"""Fastest SYNC an emulated module is asked to emit (10x the nominal 1 kHz)."""
_EMU_LINKS = ("serial", "classic", "fd")


def _int(url: str, query: dict[str, str], key: str, default: int, lo: int, hi: int) -> int:
    raw = query.pop(key, None)
    if raw is None:
        return default
    try:
        value = int(raw, 0)
    except ValueError:
        raise LinkURLError(f"link {url!r}: {key}={raw!r} is not an integer") from None
    if not lo <= value <= hi:
        raise LinkURLError(f"link {url!r}: {key}={value} outside {lo}..{hi}")
    return value


def _bool(url: str, query: dict[str, str], key: str) -> bool:
    raw = query.pop(key, "0")
    if raw not in ("0", "1"):
        raise LinkURLError(f"link {url!r}: {key}={raw!r} is not a boolean (0 or 1)")
    return raw == "1"


def _sync_hz(url: str, raw: str) -> None:
    try:
        value = float(raw)
    except ValueError:
        raise LinkURLError(f"link {url!r}: sync_hz={raw!r} is not a number") from None
    if not (value == 0 or 1 <= value <= MAX_SYNC_HZ):  # also refuses nan
        raise LinkURLError(f"link {url!r}: sync_hz={raw} outside 0 or 1..{MAX_SYNC_HZ:g}")


def _check_emu_options(url: str, options: dict[str, str]) -> None:
    """Refuse an emu:// option value its consumer could not use (values stay strings)."""
    probe = dict(options)
    for key in ("realtime", "fd"):
        _bool(url, probe, key)
    _int(url, probe, "bitrate", 0, 10_000, 1_000_000)
    if "sync_hz" in probe:
        _sync_hz(url, probe["sync_hz"])
    if probe.get("link", "serial") not in _EMU_LINKS:
        raise LinkURLError(f"link {url!r}: link={probe['link']!r} is not serial, classic or fd")
    for key in ("faults", "plant"):
        if probe.get(key) == "":
            raise LinkURLError(f"link {url!r}: {key}= is empty")


def parse_link(url: str) -> LinkSpec:
    """Parse a link URL; raise LinkURLError naming the bad part."""
    parts = urlsplit(url)
    if parts.scheme not in ("serial", "can", "emu"):
        raise LinkURLError(
            f"link {url!r}: unknown scheme {parts.scheme!r} (use serial://, can:// or emu://)"
        )
    try:
        pairs = parse_qsl(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query))
    except ValueError:
        raise LinkURLError(f"link {url!r}: malformed query {parts.query!r}") from None
    twice = [key for key, n in Counter(key for key, _ in pairs).items() if n > 1]
    if twice:
        raise LinkURLError(f"link {url!r}: option {twice[0]!r} given more than once")
    query = dict(pairs)
    spec: LinkSpec
    if parts.scheme == "serial":
        path = parts.netloc + parts.path
        if not path.startswith("/"):
            raise LinkURLError(f"link {url!r}: serial needs an absolute device path")
        spec = SerialLink(path, _int(url, query, "baud", 2_000_000, 300, 100_000_000))
    elif parts.scheme == "can":
        interface, channel = parts.netloc, parts.path.lstrip("/")
        if not interface:
            raise LinkURLError(f"link {url!r}: missing python-can interface (can://virtual/fo)")
        if not interface.isidentifier():
            raise LinkURLError(f"link {url!r}: {interface!r} is not a python-can interface name")
        if not channel:
            raise LinkURLError(f"link {url!r}: missing channel after the interface")
        spec = CanLink(
            interface,
            channel,
            _int(url, query, "bitrate", 1_000_000, 10_000, 1_000_000),
            _bool(url, query, "fd"),
            _int(url, query, "data_bitrate", 5_000_000, 1_000_000, 12_000_000),
        )
    else:
        if parts.netloc or parts.path not in ("", "/"):
            raise LinkURLError(f"link {url!r}: emu:// takes only query options")
        spec = EmuLink(
            _int(url, query, "boards", 6, 1, 127),
            _int(url, query, "axes", 4, 1, 10),
            _int(url, query, "seed", 0, 0, 2**63 - 1),
            {},
        )
        allowed = {"faults", "plant", "sync_hz", "bitrate", "realtime", "fd", "link"}
        unknown = set(query) - allowed
        if unknown:
            raise LinkURLError(f"link {url!r}: unknown emu option {sorted(unknown)[0]!r}")
        _check_emu_options(url, query)
        return EmuLink(spec.boards, spec.axes, spec.seed, query)
    if query:
        raise LinkURLError(f"link {url!r}: unknown option {sorted(query)[0]!r}")
    return spec
