"""Fault injection: a spec grammar, its parser, and a seeded injector with a fault log.

Grammar (a comma-separated list of ``key=value`` items; keys may repeat)::

    spec    := item ("," item)*
    item    := key "=" value
    when    := T            from T on (seconds after the spec is injected)
             | T0 "-" T1    only between T0 and T1

    link faults (every frame, both directions; ``key.up`` = to the host only,
    ``key.down`` = to the module only):
      drop=P[@when]             lose a frame with probability P
      corrupt=P[@when]          flip one bit of a frame with probability P: on the
                                serial link in the real framed bytes (the CRC
                                catches it), on CAN a lost frame and a bus error
      duplicate=P[@when]        send a frame twice with probability P
      delay=S[:P][@when]        hold a frame S seconds (with probability P, default 1)

    timing faults (per SYNC period; the control bench's jitter case):
      stall=S0[-S1]:P[@when]    on a share P of SYNCs the host's reception stalls for S
                                (uniform in S0..S1): every frame to the host ready before
                                SYNC + S arrives then, in order (a host descheduled, a USB
                                latency spike). Serial link: on CAN the SYNC is not held
      sync_skip=P[@when]        the SYNC producer misses a beat with probability P: no
                                SYNC, no sampling; its counter still advances

    board faults (B = node id 1..N, a range B0-B1, or "all"):
      reset=B@T                 the board reboots (BootUp again, motors off)
      brownout=B@T[-T1]         supply lost at T, back at T1 (default T + 5 ms):
                                boots with BROWN_OUT latched
      silence=B@T0-T1           the board's transmitter is mute (it still listens)

    plant faults (A = module axis 0..N-1, a range A0-A1, or "all"):
      magnet_loss=A@T[-T1]      encoder magnet gone (status bits, garbage angles)
      parity=A[:P]@T[-T1]       AS5040 parity bit flipped with probability P (default 1)
      stuck=A@T[-T1]            motor shaft seized
      slip=A:RAD@T              cable slips on the drum: a joint offset jump of RAD

    seed=N                      seed of the injector's random draws

At a running emulator's control socket (``hil_mock.control``) board and plant
faults may leave out ``@when``: they start now and last until ``clear``
(``reset=3``, ``magnet_loss=5``, ``silence=2``); ``parse_spec(spec, now=True)``.

Example: ``drop=0.01,corrupt=0.01,delay=0.002@0.05,reset=3@2.0,slip=2:0.05@1.0``.

A file (``.toml`` or ``.json``) holds the same keys at top level, each value a
string or number in the grammar's form, or a list of them for a repeated key::

    drop = 0.01
    reset = ["3@2.0", "4@2.5"]
    slip = "2:0.05@1.0"

How it works: :func:`parse_spec` turns a spec into :class:`Fault` items (one
:class:`FaultSpecError` line names the bad item). :class:`FaultInjector`
turns them into actions: link faults become rules of the module's
``link_filter`` (and, on the serial server, of the byte hook that corrupts
real framed bytes); board and plant faults are scheduled with
``module.at``. Each fault that happens is appended to ``log`` (ground truth).
On the serial link a frame to the host is dropped by the byte hook, after the
edge gave it its sequence number, so the host's deframer sees the gap as a real
lossy link shows it; ``clear()`` ends every fault at once.
"""

from __future__ import annotations

import json
import random
import tomllib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_mock.bus import Direction, LinkKind
from hil_mock.module import MotorModule
from protocol.errors import FOError
from protocol.framing import Deframer, encode_frame
from protocol.ids import Record

LINK_KINDS = ("drop", "corrupt", "duplicate", "delay")
TIMING_KINDS = ("stall", "sync_skip")
BOARD_KINDS = ("reset", "brownout", "silence")
PLANT_KINDS = ("magnet_loss", "parity", "stuck", "slip")
KINDS = (*LINK_KINDS, *TIMING_KINDS, *BOARD_KINDS, *PLANT_KINDS, "seed")
#: default outage of a brown-out without an end time.
BROWNOUT_S = 0.005
#: gap between a frame and its duplicate.
DUPLICATE_GAP_S = 1e-6
#: most per-frame link events kept in the log (counts go on beyond it).
LOG_LIMIT = 200_000

_NEVER = float("inf")


class FaultSpecError(FOError):
    """A fault spec (string or file) could not be parsed."""


@dataclass(frozen=True)
class Fault:
    """One parsed fault item."""

    kind: str
    targets: tuple[int, ...] = ()  # boards (node ids) or axes; () = "all"
    value: float = 0.0  # probability, delay seconds (stall: the shortest), or slip radians
    value_max: float = 0.0  # stall: the longest hold (s)
    probability: float = 1.0
    start: float = 0.0
    end: float = _NEVER
    direction: Direction | None = None  # link faults: None = both ways
    text: str = ""


@dataclass(frozen=True)
class FaultRecord:
    """One fault that happened (the ground-truth log)."""

    t: float
    kind: str
    target: str
    detail: dict[str, float] = field(default_factory=dict)


# ---------------------------------------------------------------- parsing


def _bad(item: str, why: str) -> FaultSpecError:
    return FaultSpecError(f"fault spec item {item!r}: {why}")


def _float(item: str, text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _bad(item, f"{text!r} is not {what}") from None
    if value != value or value in (_NEVER, -_NEVER):
        raise _bad(item, f"{text!r} is not {what}")
    return value


def _probability(item: str, text: str) -> float:
    p = _float(item, text, "a probability")
    if not 0.0 <= p <= 1.0:
        raise _bad(item, f"probability {text} outside 0..1")
    return p


def _when(item: str, text: str | None, *, window: bool | None = None) -> tuple[float, float]:
    """(start, end) of ``T`` or ``T0-T1``; window=True requires a range, False forbids it."""
    if text is None:
        if window:
            raise _bad(item, "needs a time window @T0-T1")
        return 0.0, _NEVER
    start_text, dash, end_text = text.partition("-")
    start = _float(item, start_text, "a time in seconds")
    end = _float(item, end_text, "a time in seconds") if dash else _NEVER
    if start < 0:
        raise _bad(item, f"time {start_text} is negative")
    if dash and end <= start:
        raise _bad(item, f"window {text} ends before it starts")
    if window and not dash:
        raise _bad(item, "needs a time window @T0-T1")
    if window is False and dash:
        raise _bad(item, "takes one time @T, not a window")
    return start, end


def _targets(item: str, text: str, what: str, lo: int) -> tuple[int, ...]:
    if text == "all":
        return ()
    first, dash, last = text.partition("-")
    try:
        a = int(first)
        b = int(last) if dash else a
    except ValueError:
        raise _bad(item, f"{text!r} is not a {what} number, range or 'all'") from None
    if a < lo or b < a:
        raise _bad(item, f"{what} {text} is not valid (lowest {lo})")
    return tuple(range(a, b + 1))


def _parse_item(item: str, now: bool = False) -> Fault:
    key, eq, value = item.partition("=")
    key, value = key.strip(), value.strip()
    if not eq or not value:
        raise _bad(item, "expected key=value")
    kind, dot, way = key.partition(".")
    if kind not in KINDS:
        raise _bad(item, f"unknown fault {kind!r} (one of {', '.join(KINDS)})")
    direction = None
    if dot:
        if kind not in LINK_KINDS or way not in ("up", "down"):
            raise _bad(item, f"{key!r}: only link faults take .up or .down")
        direction = Direction.TO_HOST if way == "up" else Direction.TO_MODULE
    body, at, when = value.partition("@")
    when_text = when if at else None
    if kind == "seed":
        try:
            return Fault("seed", value=float(int(value)), text=item)
        except ValueError:
            raise _bad(item, f"{value!r} is not an integer") from None
    if kind in ("drop", "corrupt", "duplicate"):
        start, end = _when(item, when_text)
        return Fault(kind, value=_probability(item, body), probability=_probability(item, body),
                     start=start, end=end, direction=direction, text=item)
    if kind == "delay":
        seconds, colon, p = body.partition(":")
        delay = _float(item, seconds, "a delay in seconds")
        if delay < 0:
            raise _bad(item, "delay is negative")
        start, end = _when(item, when_text)
        prob = _probability(item, p) if colon else 1.0
        return Fault(kind, value=delay, probability=prob, start=start, end=end,
                     direction=direction, text=item)
    if kind == "sync_skip":
        start, end = _when(item, when_text)
        share = _probability(item, body)
        return Fault(kind, value=share, probability=share, start=start, end=end, text=item)
    if kind == "stall":
        span, colon, share_text = body.partition(":")
        if not colon:
            raise _bad(item, "stall needs S0[-S1]:P")
        lo_text, dash, hi_text = span.partition("-")
        lo = _float(item, lo_text, "a stall in seconds")
        hi = _float(item, hi_text, "a stall in seconds") if dash else lo
        if lo < 0 or hi < lo:
            raise _bad(item, f"stall {span} is not S0 <= S1, both >= 0")
        start, end = _when(item, when_text)
        return Fault(kind, value=lo, value_max=hi, probability=_probability(item, share_text),
                     start=start, end=end, text=item)
    immediate = when_text is None
    if immediate:
        if not now:
            raise _bad(item, "needs a time @T")
        when_text = "0"  # from now until cleared
    if kind in BOARD_KINDS:
        boards = _targets(item, body, "board", 1)
        window = {"reset": False, "silence": None if immediate else True}.get(kind)
        start, end = _when(item, when_text, window=window)
        if kind == "brownout" and end == _NEVER:
            end = start + BROWNOUT_S
        return Fault(kind, boards, start=start, end=end, text=item)
    # plant faults
    axes_text, colon, extra = body.partition(":")
    axes = _targets(item, axes_text, "axis", 0)
    if kind == "slip":
        if not colon:
            raise _bad(item, "slip needs AXIS:RADIANS")
        start, _ = _when(item, when_text, window=False)
        return Fault(kind, axes, value=_float(item, extra, "an angle in radians"), start=start,
                     text=item)
    if colon and kind != "parity":
        raise _bad(item, f"{kind} takes no ':' value")
    prob = _probability(item, extra) if colon else 1.0
    start, end = _when(item, when_text)
    return Fault(kind, axes, probability=prob, start=start, end=end, text=item)


def parse_spec(spec: str, *, now: bool = False) -> list[Fault]:
    """Parse a spec string (or the path of a .toml / .json spec file); ``now``: board
    and plant faults without ``@when`` start at once (the control socket's form)."""
    text = spec.strip()
    if text.endswith((".toml", ".json")) or Path(text).is_file():
        return parse_file(text)
    if not text:
        return []
    return [_parse_item(item.strip(), now) for item in text.split(",") if item.strip()]


def parse_file(path: str | Path) -> list[Fault]:
    """Parse a spec file: top-level keys of the grammar, values as strings/numbers/lists."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise FaultSpecError(f"fault file {p}: {exc.strerror or exc}") from None
    try:
        doc: Any = json.loads(raw) if p.suffix == ".json" else tomllib.loads(raw.decode())
    except (ValueError, UnicodeDecodeError) as exc:
        raise FaultSpecError(f"fault file {p}: not valid {p.suffix[1:] or 'toml'} ({exc})"
                             ) from None
    if not isinstance(doc, dict):
        raise FaultSpecError(f"fault file {p}: expected a table of fault keys")
    faults = []
    for key, value in doc.items():
        values = value if isinstance(value, list) else [value]
        for v in values:
            if isinstance(v, bool) or not isinstance(v, str | int | float):
                raise FaultSpecError(f"fault file {p}: {key} = {v!r} is not a string or number")
            try:
                faults.append(_parse_item(f"{key}={v}"))
            except FaultSpecError as exc:
                raise FaultSpecError(f"fault file {p}: {exc}") from None
    return faults


# ---------------------------------------------------------------- injector


@dataclass
class _LinkRule:
    kind: str
    probability: float
    value: float
    start: float
    end: float
    direction: Direction | None
    nodes: frozenset[int] = frozenset()  # silence: boards whose frames are lost
    value_max: float = 0.0  # stall: the longest hold


class FaultInjector:
    """Injects faults into a module, seeded; every fault that happens is logged.

    ``inject(spec)`` at any time (times in the spec count from that moment).
    On the serial server, ``attach_byte_edge()`` returns the byte hook that
    corrupts real framed bytes; without it (lockstep) corruption is done in
    the link filter by framing, flipping a bit and deframing.
    """

    def __init__(self, module: MotorModule, spec: str | None = None, *,
                 seed: int | None = None) -> None:
        self.module = module
        self.seed = module.config.seed if seed is None else seed
        self._rng = random.Random(self.seed ^ 0xFA17)
        self._rules: list[_LinkRule] = []
        self._byte_edge = False
        self._check = Deframer()
        self.log: list[FaultRecord] = []
        self.counts: Counter[str] = Counter()
        self.faults: list[Fault] = []
        self._generation = 0  # bumped by clear(): scheduled starts of older faults lapse
        self._timing: list[_LinkRule] = []  # stall and sync_skip, drawn once per SYNC
        self._hold_until = -_NEVER  # stall: frames to the host wait until then
        if spec:
            self.inject(spec)

    # ------------------------------------------------------------ public
    def inject(self, spec: str | list[Fault], *, at: float | None = None, now: bool = False
               ) -> list[Fault]:
        """Parse (if needed) and schedule ``spec``; its times count from ``at`` (default now).
        ``now``: board and plant faults without ``@when`` start at once."""
        faults = parse_spec(spec, now=now) if isinstance(spec, str) else list(spec)
        base = self.module.t if at is None else at
        self._validate(faults)
        for fault in faults:
            if fault.kind == "seed":
                self.seed = int(fault.value)
                self._rng = random.Random(self.seed ^ 0xFA17)
        for fault in faults:
            if fault.kind != "seed":
                self._schedule(fault, base)
        self.faults += faults
        self.install()
        return faults

    def clear(self) -> None:
        """End every fault now: link rules and silences go, magnet loss, parity errors and
        stuck motors end (a slip stays: the cable has moved), a board without power gets it
        back, and faults scheduled for later never start."""
        self._rules.clear()
        self._generation += 1
        module = self.module
        module.plant.clear_faults()
        for board in module.boards:
            if not board.powered:
                board.power_on(module.t, brown_out=True)
        self.record(module.t, "clear", "all")

    def install(self) -> None:
        """Make this injector the module's link filter (when it has link rules)."""
        if self._rules or self._timing:
            self.module.link_filter = self._filter
        if self._timing:
            self.module.sync_gate = self._sync_gate

    def attach_byte_edge(self) -> Callable[[bytes, Direction], bytes]:
        """The serial server's byte hook: from now on corruption flips real bytes."""
        self._byte_edge = True
        return self._corrupt_bytes

    def record(self, t: float, kind: str, target: str, **detail: float) -> None:
        """Append to the fault log (bounded for per-frame events) and count."""
        self.counts[kind] += 1
        if len(self.log) < LOG_LIMIT:
            self.log.append(FaultRecord(t, kind, target, dict(detail)))

    def log_json(self) -> list[dict[str, Any]]:
        """The fault log as JSON-ready dicts."""
        return [{"t": r.t, "kind": r.kind, "target": r.target, **r.detail} for r in self.log]

    # ------------------------------------------------------------ scheduling
    def _validate(self, faults: list[Fault]) -> None:
        cfg = self.module.config
        for f in faults:
            if f.kind in BOARD_KINDS and f.targets and max(f.targets) > cfg.boards:
                raise _bad(f.text, f"no board {max(f.targets)} (module has 1..{cfg.boards})")
            if f.kind in PLANT_KINDS and f.targets and max(f.targets) >= cfg.n_axes:
                raise _bad(f.text, f"no axis {max(f.targets)} (module has 0..{cfg.n_axes - 1})")

    def _at(self, t: float, action: Callable[[MotorModule], None]) -> None:
        """Schedule the start of a fault: it lapses if ``clear()`` comes first."""
        generation = self._generation

        def run(m: MotorModule) -> None:
            if generation == self._generation:
                action(m)
        self.module.at(t, run)

    def _schedule(self, f: Fault, base: float) -> None:
        start, end = base + f.start, base + f.end
        module = self.module
        if f.kind in TIMING_KINDS:
            self._timing.append(_LinkRule(f.kind, f.probability, f.value, start, end,
                                          Direction.TO_HOST, value_max=f.value_max))
            return
        if f.kind in LINK_KINDS:
            self._rules.append(_LinkRule(f.kind, f.probability, f.value, start, end,
                                         f.direction))
            return
        boards = f.targets or tuple(range(1, module.config.boards + 1))
        axes = list(f.targets) if f.targets else list(range(module.config.n_axes))
        what = ",".join(map(str, f.targets)) if f.targets else "all"
        if f.kind == "silence":
            self._rules.append(_LinkRule("silence", 1.0, 0.0, start, end, Direction.TO_HOST,
                                         frozenset(boards)))
            self._at(start, lambda m: self.record(m.t, "silence", f"board {what}", until=end))
            return
        if f.kind == "reset":
            def reset(m: MotorModule) -> None:
                for node in boards:
                    m.board(node).power_on(m.t)
                self.record(m.t, "reset", f"board {what}")
            self._at(start, reset)
            return
        if f.kind == "brownout":
            def off(m: MotorModule) -> None:
                for node in boards:
                    m.board(node).power_off()
                self.record(m.t, "brownout", f"board {what}", until=end)

            def on(m: MotorModule) -> None:
                for node in boards:
                    if not m.board(node).powered:  # (clear() may have restored it)
                        m.board(node).power_on(m.t, brown_out=True)
                self.record(m.t, "power_restored", f"board {what}")
            self._at(start, off)
            module.at(end, on)
            return
        target = f"axis {what}"
        if f.kind == "slip":
            def slip(m: MotorModule) -> None:
                m.plant.cable_slip(axes, f.value)
                self.record(m.t, "slip", target, delta_rad=f.value)
            self._at(start, slip)
            return
        begin, finish = self._plant_actions(f.kind, axes, f.probability)

        def run_begin(m: MotorModule) -> None:
            begin(m)
            self.record(m.t, f.kind, target, probability=f.probability)

        def run_finish(m: MotorModule) -> None:
            finish(m)
            self.record(m.t, f"{f.kind}_end", target)
        self._at(start, run_begin)
        if end != _NEVER:
            module.at(end, run_finish)

    @staticmethod
    def _plant_actions(kind: str, axes: list[int], p: float
                       ) -> tuple[Callable[[MotorModule], None], Callable[[MotorModule], None]]:
        if kind == "magnet_loss":
            return (lambda m: m.plant.magnet_loss(axes),
                    lambda m: m.plant.magnet_loss(axes, lost=False))
        if kind == "parity":
            return (lambda m: m.plant.parity_errors(axes, p),
                    lambda m: m.plant.parity_errors(axes, 0.0))
        return (lambda m: m.plant.stuck_motor(axes),
                lambda m: m.plant.stuck_motor(axes, stuck=False))

    # ------------------------------------------------------------ timing faults
    def _sync_gate(self, now: float) -> bool:
        """The module's SYNC hook: draw this period's skip and stall."""
        rng = self._rng
        for rule in self._timing:
            if not rule.start <= now < rule.end or rng.random() >= rule.probability:
                continue
            if rule.kind == "sync_skip":
                self.record(now, "sync_skip", "sync")
                return False
            hold = rng.uniform(rule.value, rule.value_max)
            self._hold_until = max(self._hold_until, now + hold)
            self.record(now, "stall", "host", seconds=hold)
        return True

    # ------------------------------------------------------------ link faults
    def _filter(self, record: Record, ready: float, direction: Direction
                ) -> list[tuple[float, Record]]:
        if direction is Direction.TO_HOST and ready < self._hold_until:
            ready = self._hold_until
        frames = [(ready, record)]
        rng = self._rng.random
        for rule in self._rules:
            if not rule.start <= ready < rule.end:
                continue
            if rule.direction is not None and rule.direction is not direction:
                continue
            kind = rule.kind
            if kind == "silence":
                if record.can_id & 0x7F in rule.nodes:
                    self.record(ready, "silenced", f"id 0x{record.can_id:03X}")
                    return []
                continue
            if rng() >= rule.probability:
                continue
            if kind == "drop":
                if self._edge_drops(direction):
                    continue  # the byte hook drops it, after its sequence number
                self.record(ready, "drop", f"id 0x{record.can_id:03X}",
                            up=float(direction is Direction.TO_HOST))
                return []
            if kind == "corrupt":
                if self._byte_edge and self.module.config.link is LinkKind.SERIAL:
                    continue  # the server flips real bytes
                if self._corrupt_record(record, ready, direction) is None:
                    return []
            elif kind == "duplicate":
                self.record(ready, "duplicate", f"id 0x{record.can_id:03X}")
                frames = frames + [(when + DUPLICATE_GAP_S, rec) for when, rec in frames]
            else:  # delay
                self.record(ready, "delay", f"id 0x{record.can_id:03X}", seconds=rule.value)
                frames = [(when + rule.value, rec) for when, rec in frames]
        return frames

    def _corrupt_record(self, record: Record, t: float, direction: Direction) -> Record | None:
        """Corrupt in the filter: on CAN a bus error, on serial (lockstep) real bytes."""
        target = f"id 0x{record.can_id:03X}"
        if self.module.config.link is not LinkKind.SERIAL:
            self.module.stats.bus_errors += 1
            self.record(t, "corrupt", target, bus_error=1.0)
            return None
        wire = bytearray(encode_frame(record, 0))
        bit = self._rng.randrange((len(wire) - 1) * 8)  # never the delimiter
        wire[bit // 8] ^= 1 << (bit % 8)
        self._check.reset()
        got = self._check.feed(bytes(wire))
        self.record(t, "corrupt", target, bit=float(bit), caught=float(not got))
        return got[0] if got else None

    def _active(self, kind: str, direction: Direction) -> list[_LinkRule]:
        t = self.module.t
        return [r for r in self._rules if r.kind == kind and r.start <= t < r.end
                and (r.direction is None or r.direction is direction)]

    def _edge_drops(self, direction: Direction) -> bool:
        """Whether the byte hook, not the link filter, drops frames going ``direction``: on
        the serial link, frames to the host (one frame per call, numbered already)."""
        return (self._byte_edge and direction is Direction.TO_HOST
                and self.module.config.link is LinkKind.SERIAL)

    def _corrupt_bytes(self, data: bytes, direction: Direction) -> bytes:
        """The serial byte hook: drop a framed frame to the host with the drop probability
        (its sequence number is spent: the host sees a gap), flip one bit per frame with the
        corrupt probability."""
        if data and self._edge_drops(direction):
            for rule in self._active("drop", direction):
                if self._rng.random() < rule.probability:
                    self.record(self.module.t, "drop", "frame", up=1.0, seq_spent=1.0)
                    return b""
        rules = self._active("corrupt", direction)
        if not rules or not data:
            return data
        frames = max(1, data.count(0))
        out: bytearray | None = None
        for rule in rules:
            for _ in range(frames):
                if self._rng.random() >= rule.probability:
                    continue
                if out is None:
                    out = bytearray(data)
                bit = self._rng.randrange(len(out) * 8)
                out[bit // 8] ^= 1 << (bit % 8)
                self.record(self.module.t, "corrupt", "bytes", bit=float(bit),
                            up=float(direction is Direction.TO_HOST))
        return data if out is None else bytes(out)
