"""One motor-driver board's firmware, as a pure state machine.

How it works. The board is driven by three calls, each given the time:

* ``handle(message, now) -> [Message]``: a message from the bus (NMT, SYNC,
  command, parameter read/write); returns what the board sends in answer;
  ``take_command(data, now)`` is the same for a ``Command`` record in the
  steady case, from its bytes (False otherwise: decode and ``handle`` it);
* ``sample(counter, words, motor_counts, currents, now) -> [Message]``: the
  encoder and current readings of its axes at a SYNC (the module calls it
  right after a SYNC reached the board); returns the feedback frames and
  any fault event the readings raise (over-current, stuck motor);
  ``sample_records`` is the same, encoded (the module's hot path, which can
  hand it its Feedback record's data, packed for all boards at once by
  :class:`FeedbackBlock`); ``quiet_limit()`` tells the module when readings
  can change nothing on the board, so that it need not be called at all;
* ``tick(now) -> [Message]``: timers: boot completion, heartbeat, watchdog (the periodic
  heartbeats on a grid from the board's boot, offset by node: ``heartbeat_phase_ms``; a
  state change's heartbeat is sent at once and leaves the grid as it is);
* ``position_tick(words, motor_counts, now)``: classic CAN, axes in POSITION mode:
  the board's own PD loop, once per physics tick (below).

``currents_out()`` is what the power stage drives into the motors: zero
unless the board is OPERATIONAL and the axis is in CURRENT mode (its setpoint) or
POSITION mode (its loop's output).

The board loop (POSITION mode, classic CAN: docs/control.md, "Board loop"), per axis and
physics tick, from the AS5040 word and motor count read at that tick::

    r    = ref + slope * min(now - t_ref, REFERENCE_SLOPE_MAX_AGE_S)    extrapolated
    v_f  = a v_f + (1 - a) (m - m_prev) / dt,   a = exp(-dt / position_filter_s)
    e    = wrap(r - (count + 0.5))                 to [-512, 512) counts; held if invalid
    I    = clip(ff + kp e - kd v_f, +-min(position_current_max_a, current_limit_a))

``ff`` is the axis's last ``CommandSetpoints`` value (the host's slow terms), ``ref`` its
last ``CommandReference`` value and ``slope`` its change from the one before over the mean
interval between references (``REFERENCE_INTERVAL_WEIGHT``: a real-time host's references
come late and in bursts, and a burst's short interval would make a steep slope); none for
a first reference or one after a gap past ``REFERENCE_SLOPE_MAX_AGE_S``.
Entering POSITION the loop starts bumpless: it holds the current it drove until the
first reference, and its velocity starts from the first reading (no D kick). A fault or
OFF mode stops it (the drive is 0 outside OPERATIONAL); either command frame feeds the
watchdog.

A motor counts as stuck (MOTOR_STUCK after ``stuck_timeout_ms``) while it
is driven (|setpoint| >= ``STUCK_SWING_A``) and its encoder has not moved
although its current is above ``STUCK_SHARE`` of the limit or its setpoint
swung by more than ``STUCK_SWING_A`` since the encoder last moved or the
drive began (see docs/emulator.md).

The lifecycle is ``protocol.lifecycle``'s transition table. Faults in
``STOPPING_FAULTS`` (watchdog, over-current, stuck motor, brown-out) move the
board to FAULT with the motors off; the bit stays latched until an explicit
CLEAR_FAULT. The others (encoder invalid, command invalid, sequence jump)
are warnings: they set their bit and send a FaultEvent once, motion goes on.
Only commands (``Command`` / ``CommandSetpoints`` / ``CommandReference``) feed the
watchdog.
"""

from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil_mock import plant_native
from protocol import as5040, codec, lifecycle
from protocol.codec import param_from_raw, param_to_raw
from protocol.errors import LocalProtocolError
from protocol.ids import Record
from protocol.lifecycle import Event
from protocol.schema import (
    BOARD_AXIS,
    CLASSIC_AXES,
    PARAMETERS,
    PARAMETERS_BY_INDEX,
    STOPPING_FAULTS,
    WIRE_TYPES,
    AxisMode,
    AxisModes,
    BoardState,
    BootUp,
    Command,
    CommandReference,
    CommandSetpoints,
    FaultBit,
    FaultEvent,
    Feedback,
    FeedbackAngles,
    FeedbackCurrent,
    FeedbackMotor,
    Heartbeat,
    Message,
    Nmt,
    ParamError,
    ParamRead,
    ParamReply,
    ParamWrite,
    Sync,
    slow_due,
)

_OFF = int(AxisMode.OFF)
_CURRENT = int(AxisMode.CURRENT)
_POSITION = int(AxisMode.POSITION)
#: the board loop: the longest a reference is extrapolated, and the oldest one before it
#: that still gives it a slope (s)
REFERENCE_SLOPE_MAX_AGE_S = 0.02
#: the board loop: weight of the newest interval in the mean interval between references
#: (the slope's time base: a real-time host's references come late and in bursts)
REFERENCE_INTERVAL_WEIGHT = 0.25
_OPERATIONAL = BoardState.OPERATIONAL
_BOOTING = BoardState.BOOTING
_STOPPED = BoardState.STOPPED

#: consecutive over-limit current samples that latch OVER_CURRENT.
OVER_CURRENT_SAMPLES = 3
#: measured current above this share of the limit counts as over-current.
OVER_CURRENT_MARGIN = 1.25
#: consecutive invalid AS5040 words on an axis that raise the ENCODER_INVALID warning.
ENCODER_INVALID_SAMPLES = 5
#: share of the current limit above which a motor that does not turn counts as stuck.
STUCK_SHARE = 0.8
#: swing of an axis's current setpoint (A) with no motor-encoder count that counts as stuck,
#: while it is driven (|setpoint| at least this much throughout). A free motor cannot do
#: that: 50 mA is 0.95 N of net cable tension, over twice the gearbox's Coulomb friction
#: (~0.2 N at the cable), so it stretches the cable loop (2 x 12.5 kN/m) by ~20 um, ~13
#: motor counts; a holding motor's setpoint wanders by a few mA. The share-of-limit rule
#: alone never fires in the host's range (<= ~0.25 A).
STUCK_SWING_A = 0.05
#: the periodic heartbeats of board n are offset by (n - 1) times this from its boot (modulo
#: the period): boards that boot together beat on different SYNCs, as unsynchronised real
#: boards do (``heartbeat_phase_ms``; 7 ms: six boards on 0, 7, ..., 35 ms of the 100 ms
#: period, distinct SYNCs for any period over 35 ms and for the shortest, 10 ms)
HEARTBEAT_STAGGER_MS = 7
#: the faults ``_supervise`` raises, as a compiled twin names them (``raise_found``).
SUPERVISED_FAULTS = (FaultBit.ENCODER_INVALID, FaultBit.OVER_CURRENT, FaultBit.MOTOR_STUCK)
#: 1 where a raw AS5040 word is valid (the rule of ``protocol.as5040.is_valid``), by word.
_VALID_WORD = bytes(as5040.is_valid(w) for w in range(0x10000))
#: the same as a numpy table (index it with an array of words).
VALID_WORDS = np.frombuffer(_VALID_WORD, dtype=np.uint8).astype(bool)
#: feedback encoders from field values (no message objects): see ``codec.encoder``.
_ENCODE_FEEDBACK = codec.encoder(Feedback)
_ENCODE_ANGLES = codec.encoder(FeedbackAngles)
_ENCODE_MOTOR = codec.encoder(FeedbackMotor)
_ENCODE_CURRENT = codec.encoder(FeedbackCurrent)
_FEEDBACK_LAYOUT = codec.LAYOUTS[Feedback]
_COMMAND_LAYOUT = codec.LAYOUTS[Command]
assert tuple(dict(_COMMAND_LAYOUT.axes_fields)) == ("modes", "setpoints"), "Command changed"
#: the codec's scaling of a raw setpoint (the same products as ``codec.decode``)
_SETPOINT_SCALE = float(dict(_COMMAND_LAYOUT.axes_fields)["setpoints"].scale).__mul__
_SETPOINT_TYPE = WIRE_TYPES[dict(_COMMAND_LAYOUT.axes_fields)["setpoints"].kind]
_NO_LIMIT = float("inf")
#: parameters that may change only outside OPERATIONAL.
_LOCKED_WHILE_OPERATIONAL = frozenset({"watchdog_timeout_ms", "slow_divider", "store_parameters"})
#: what ``store_parameters`` keeps across a reset (the board's flash in real firmware).
_SAVED_PARAMS = tuple(p for p in PARAMETERS if p.writable and p.name != "store_parameters")


def heartbeat_phase_ms(node: int, period_ms: float) -> float:
    """How far board ``node``'s periodic heartbeats are offset from its boot (ms, under
    ``period_ms``): ``(node - 1) * HEARTBEAT_STAGGER_MS`` modulo the period."""
    return (node - 1) * HEARTBEAT_STAGGER_MS % period_ms


def _wire_readings(motor_counts: list[int], currents: list[float]
                   ) -> tuple[list[int], list[float]]:
    """Readings as the feedback carries them: 16-bit motor counters wrap, currents clamp
    to the wire's +-32 A."""
    if min(motor_counts) >= -0x8000 and max(motor_counts) <= 0x7FFF:
        motor16 = motor_counts
    else:
        motor16 = [((c + 0x8000) & 0xFFFF) - 0x8000 for c in motor_counts]
    if max(map(abs, currents)) <= 32.0:
        return motor16, currents
    return motor16, [min(max(c, -32.0), 32.0) for c in currents]


class FeedbackBlock:
    """The data of every board's ``Feedback`` record at one SYNC, packed at once.

    ``pack(counter, words, motor_counts, currents)`` takes the whole module's readings
    and returns ``boards * stride`` bytes; board ``k``'s slice ``[k*stride:(k+1)*stride]``
    is the data of ``codec.encode(Feedback(sync=counter, ...))`` for it (the header, then
    the per-axis fields with the same wrapping, clamping and rounding as
    :func:`_wire_readings` and the codec), so the boards need not pack their feedback one
    by one. Field types and scales come from the schema. One call of the compiled
    ``fo_feedback_pack`` (:mod:`hil_mock.plant_native`, on a little-endian machine) or,
    without it or with ``native=False``, about ten numpy calls: the same bytes.
    """

    def __init__(self, boards: int, axes: int, *, native: bool = True) -> None:
        fields = dict(_FEEDBACK_LAYOUT.axes_fields)
        assert tuple(fields) == ("words", "motor_counts", "currents"), "Feedback changed"
        sizes = {np.dtype(WIRE_TYPES[w.kind]).itemsize for w in fields.values()}
        assert sizes == {2}, "Feedback fields are no longer 16-bit"
        assert _FEEDBACK_LAYOUT.head.format == "<BB", "Feedback header changed"
        self._scale = 1.0 / fields["currents"].scale
        # all three fields as int64 rows; the cast to 16 bits wraps (two's complement)
        self._rows = np.empty((3, boards * axes), dtype=np.int64)
        self._by_board = self._rows.reshape(3, boards, axes).transpose(1, 0, 2)
        # a board's record as little-endian 16-bit words: the header (sync counter in the
        # low byte, axis count in the high one), then its three fields
        self._out = np.empty((boards, 1 + 3 * axes), dtype="<u2")
        self._head = self._out[:, 0]
        self._body = self._out[:, 1:].reshape(boards, 3, axes)
        assert np.shares_memory(self._body, self._out)
        self._axis_count = axes << 8
        self.stride = self._out.itemsize * self._out.shape[1]
        compiled = plant_native.load() if native and sys.byteorder == "little" else None
        self._packer = compiled.pack if compiled is not None else None
        # the compiled packer's inputs (the readings are copied in: an address per call
        # would cost more than the copies) and its arguments for each sync counter (the
        # header's low byte), made once
        self._words = np.empty(boards * axes, dtype=np.uint16)
        self._counts = np.empty(boards * axes, dtype=np.int64)
        self._currents = np.empty(boards * axes)
        self._arguments = [compiled.arguments(boards, axes, counter | self._axis_count,
                                              self._scale, self._words, self._counts,
                                              self._currents, self._out)
                           for counter in range(256)] if compiled is not None else []
        # the packer's arguments after the readings' (``readout_arguments``), by counter
        self._tails = [(a[0], a[1], a[2], a[3], a[7]) for a in self._arguments]

    def readout_arguments(self, counter: int) -> tuple[Any, ...] | None:
        """The trailing arguments of the compiled read-out and packing in one call
        (``Plant.sample_packed``) at SYNC ``counter``, which writes the data ``packed``
        returns; None without the compiled packer."""
        return self._tails[counter] if self._tails else None

    def packed(self) -> bytes:
        """The data of the last packing (``pack``'s return value, or that of the compiled
        read-out given ``readout_arguments``)."""
        return self._out.tobytes()

    def pack(self, counter: int, words: NDArray[np.uint16], motor_counts: NDArray[np.int64],
             currents: NDArray[np.float64]) -> bytes:
        """The feedback data of all boards at SYNC ``counter``, board after board."""
        if self._packer is not None:
            np.copyto(self._words, words, casting="unsafe")  # as the int64 row, then 16 bits
            np.copyto(self._counts, motor_counts)
            np.copyto(self._currents, currents)
            self._packer(*self._arguments[counter])
            return self._out.tobytes()
        rows = self._rows
        rows[0] = words
        rows[1] = motor_counts  # wraps to 16 bits in the cast below, like the firmware's
        rows[2] = np.rint(np.minimum(np.maximum(currents, -32.0), 32.0) * self._scale)
        self._head[:] = counter | self._axis_count
        self._body[...] = self._by_board
        return self._out.tobytes()


@dataclass(frozen=True)
class BoardIdentity:
    """What a board says about itself at boot."""

    node: int
    serial_number: int
    axis_count: int = 4
    firmware_version: int = 0x10
    fingerprint: int = codec.FINGERPRINT
    classic: bool = False  # classic CAN layout (8-byte frames) instead of full


class BoardFirmware:
    """The firmware of one board: lifecycle, watchdog, parameters, SYNC feedback."""

    BOOT_TIME_S = 0.02

    def __init__(self, identity: BoardIdentity, drive: NDArray[np.float64] | None = None) -> None:
        if identity.classic and identity.axis_count != CLASSIC_AXES:
            raise LocalProtocolError(
                f"board {identity.node}: the classic layout needs {CLASSIC_AXES} axes"
            )
        self.identity = identity
        self.node = identity.node
        self._feedback_id = Feedback.FUNCTION << 7 | identity.node
        self.n_axes = n = identity.axis_count
        # a Command record for this board: (seq, axis count), modes, setpoints; unpacked
        # without its modes (compared as bytes)
        head = _COMMAND_LAYOUT.head
        self._command_size = _COMMAND_LAYOUT.size(n)
        self._command_struct = struct.Struct(f"{head.format}{n}x{n}{_SETPOINT_TYPE}")
        self._command_modes = slice(head.size, head.size + n)
        self._current_modes = bytes([_CURRENT] * n)  # a command's modes: all axes driven
        self.state = BoardState.BOOTING
        self.fault_word = 0
        self.powered = False
        self._boot_done_at = 0.0
        self._booted_at = 0.0
        self._next_heartbeat = 0.0
        self._last_command_at = 0.0
        self._cmd_seq: int | None = None
        self._brown_out = False
        #: the currents the power stage drives (A); the module may pass a view of its array.
        self.drive = drive if drive is not None else np.zeros(n)
        #: ``_update_drive``'s write of the drive: the setpoints packed into its memory
        self._pack_drive = struct.Struct(f"={n}d").pack_into
        self._drive_memory = memoryview(self.drive.data).cast("B")
        self.modes: list[int] = [_OFF] * n
        self._all_current = [_CURRENT] * n
        self.setpoints: list[float] = [0.0] * n
        self._over_current = [0] * n
        self._invalid_run = [0] * n
        self._stuck_since: list[float | None] = [None] * n
        self._last_motor: list[int] = [0] * n
        self._swing_lo: list[float] = [0.0] * n  # setpoint range since the motor last moved
        self._swing_hi: list[float] = [0.0] * n
        # the board loop (POSITION mode): reference, its slope and time, the velocity
        # filter's state, the last reading, the loop's output (A)
        self._ref: list[float | None] = [None] * n
        self._ref_slope: list[float] = [0.0] * n
        self._ref_t = 0.0
        self._ref_interval: float | None = None
        self._vel_f: list[float] = [0.0] * n
        self._loop_motor: list[int | None] = [None] * n
        self._loop_count: list[float | None] = [None] * n
        self._loop_t = 0.0
        self._loop_dt: float | None = None  # the tick length of ``_loop_k``
        self._loop_k: list[float] = []
        self._loop_out: list[float] = [0.0] * n
        self.position_axes = False  # some axis is in POSITION mode (the module asks)
        self.board_params: dict[str, float] = {}
        self.axis_params: dict[str, NDArray[np.float64]] = {}
        self._limits: list[float] = []
        self._watchdog_s = 0.0
        self._limit_min = 0.0
        self._stuck_s: list[float] = []
        self._supervising = False  # some over-current or stuck timer is running
        self._invalid_any = False  # some axis has a run of invalid encoder words
        self.saved: dict[str, float | NDArray[np.float64]] | None = None  # survives power_on
        self._load_defaults()

    # ------------------------------------------------------------ parameters
    def _load_defaults(self) -> None:
        for p in PARAMETERS:
            if p.per_axis:
                self.axis_params[p.name] = np.full(self.n_axes, float(p.default))
            else:
                self.board_params[p.name] = float(p.default)
        ident = self.identity
        self.board_params.update(
            serial_number=ident.serial_number,
            firmware_version=ident.firmware_version,
            fingerprint=ident.fingerprint,
            axis_count=ident.axis_count,
        )
        for name, value in (self.saved or {}).items():
            if isinstance(value, np.ndarray):
                self.axis_params[name] = value.copy()
            else:
                self.board_params[name] = value
        self.board_params["store_parameters"] = float(self.saved is not None)
        self._refresh_axis_cache()
        self._refresh_board_cache()

    def _refresh_axis_cache(self) -> None:
        params = self.axis_params
        self._limits = params["current_limit_a"].tolist()
        self._kp = params["position_kp_a_per_count"].tolist()
        self._kd = params["position_kd_a_s_per_count"].tolist()
        self._tf = params["position_filter_s"].tolist()
        self._loop_dt = None  # the filters' factors: made again at the next tick
        self._loop_max = np.minimum(params["position_current_max_a"],
                                    params["current_limit_a"]).tolist()
        self._limit_min = min(self._limits)  # setpoints within it need no clamping
        self._stuck_s = [ms / 1000.0 for ms in self.axis_params["stuck_timeout_ms"].tolist()]

    def _refresh_board_cache(self) -> None:
        self._watchdog_s = self.board_params["watchdog_timeout_ms"] / 1000.0

    def _param(self, name: str) -> float:
        return self.board_params[name]

    # ------------------------------------------------------------ lifecycle
    def power_on(self, now: float, *, brown_out: bool = False) -> None:
        """(Re)start the board: BOOTING, parameters back to defaults (or the saved set),
        motors off."""
        self.powered = True
        self.state = BoardState.BOOTING
        self.fault_word = 0
        self._brown_out = brown_out
        self._boot_done_at = now + self.BOOT_TIME_S
        self._cmd_seq = None
        self._reset_supervision()
        self._motors_off()
        self._load_defaults()

    def power_off(self) -> None:
        """The board goes silent (no supply)."""
        self.powered = False
        self._motors_off()

    def _reset_supervision(self) -> None:
        self._invalid_run = [0] * self.n_axes
        self._invalid_any = False
        n = self.n_axes
        self._over_current = [0] * n
        self._stuck_since = [None] * n
        self._swing_lo = list(self.setpoints)
        self._swing_hi = list(self.setpoints)
        self._supervising = False

    def _motors_off(self) -> None:
        self.modes = [_OFF] * self.n_axes
        self.setpoints = [0.0] * self.n_axes
        self.position_axes = False
        self.drive[:] = 0.0

    def _update_drive(self) -> None:
        if self.powered and self.state is _OPERATIONAL:
            if self.modes == self._all_current:  # the usual case: every axis driven
                # packed into its memory: ~0.7 k instructions fewer than numpy's assignment
                self._pack_drive(self._drive_memory, 0, *self.setpoints)
            else:
                self.drive[:] = [sp if m == _CURRENT else out if m == _POSITION else 0.0
                                 for m, sp, out in zip(self.modes, self.setpoints,
                                                       self._loop_out, strict=True)]
        else:
            self.drive[:] = 0.0

    def _move(self, event: Event, now: float) -> list[Message]:
        after = lifecycle.try_next(self.state, event)
        if after is None or after is self.state:
            return []
        self.state = after
        if after is BoardState.OPERATIONAL:
            self._last_command_at = now  # the watchdog starts on entering OPERATIONAL
            self._cmd_seq = None  # a new run of commands: any first sequence number is fine
        if not lifecycle.motors_allowed(after):
            self._motors_off()
        return [self._heartbeat(now)]

    def _raise(self, bit: FaultBit, now: float, axis: int = BOARD_AXIS, detail: int = 0
               ) -> list[Message]:
        if self.fault_word & (1 << bit):
            return []  # already latched: one event per fault
        self.fault_word |= 1 << bit
        out: list[Message] = [FaultEvent(node=self.node, fault_word=self.fault_word, axis=axis,
                                         bit=int(bit), detail=detail)]
        if bit in STOPPING_FAULTS:
            out += self._move(Event.FAULT, now)
        return out

    def _heartbeat(self, now: float) -> Heartbeat:
        return Heartbeat(
            node=self.node,
            state=self.state,
            fault_word=self.fault_word,
            uptime_ms=int((now - self._booted_at) * 1000) & 0xFFFFFFFF,
            cmd_seq=self._cmd_seq if self._cmd_seq is not None else 0,
        )

    # ------------------------------------------------------------ inputs
    def tick(self, now: float) -> list[Message]:
        """Timers: boot completion, heartbeat, watchdog."""
        if not self.powered:
            return []
        out: list[Message] = []
        if self.state is _BOOTING:
            if now < self._boot_done_at:
                return []
            self._booted_at = now
            ident = self.identity
            out.append(BootUp(node=self.node, fingerprint=ident.fingerprint,
                              serial_number=ident.serial_number,
                              firmware_version=ident.firmware_version,
                              axis_count=ident.axis_count))
            self.state = BoardState.PRE_OPERATIONAL
            if self._brown_out:
                out += self._raise(FaultBit.BROWN_OUT, now)
            out.append(self._heartbeat(now))
            period_ms = self._param("heartbeat_period_ms")
            self._next_heartbeat = now + (period_ms + heartbeat_phase_ms(self.node, period_ms)
                                          ) / 1000.0
            return out
        if self.state is _OPERATIONAL and now - self._last_command_at > self._watchdog_s:
            late_ms = int((now - self._last_command_at) * 1000)
            out += self._raise(FaultBit.WATCHDOG, now, detail=late_ms)
        due = self._next_heartbeat
        if now >= due - 1e-9:  # periodic: keep the period, do not slip by a tick each beat
            out.append(self._heartbeat(now))
            period = self._param("heartbeat_period_ms") / 1000.0
            self._next_heartbeat = due + period if now - due < period else now + period
        return out

    def handle(self, message: Message, now: float) -> list[Message]:
        """React to one message from the bus; return the board's answers."""
        if not self.powered or self.state is _BOOTING:
            return []
        if isinstance(message, Nmt):
            if message.target not in (0, self.node):
                return []
            event = lifecycle.NMT_EVENTS[message.command]
            if event is Event.RESET:
                self.power_on(now)
                return []
            if event is Event.CLEAR_FAULT:
                return self._clear_fault(now)
            return self._move(event, now)
        if message.node != self.node or isinstance(message, Sync):
            return []
        if isinstance(message, Command):
            return self._command(message.seq, message.modes, message.setpoints, now)
        if isinstance(message, CommandSetpoints):
            return self._command(None, None, message.setpoints, now)
        if isinstance(message, CommandReference):
            return self._reference(message.references, now)
        if isinstance(message, AxisModes):
            return self._set_modes(message.modes, now)
        if isinstance(message, ParamRead):
            return [self._read(message.index, message.axis)]
        if isinstance(message, ParamWrite):
            return [self._write(message.index, message.axis, message.value)]
        return []

    def steady_command(self, data: bytes) -> tuple[int, ...] | None:
        """This board's ``Command`` record ``data`` as (seq, axis count, raw setpoints...) when
        it is steady: the board operational with every axis in CURRENT mode, the record well
        formed with those modes and its sequence number the next one; else None (a duplicate,
        a jump, a mode change or a bad record: the general path answers it). The setpoints'
        limits are the caller's check (``take_command``, ``SteadyCommands``)."""
        if len(data) != self._command_size or self.state is not _OPERATIONAL \
                or not self.powered or self.modes != self._all_current \
                or data[self._command_modes] != self._current_modes:
            return None
        fields = self._command_struct.unpack(data)  # seq, axis count, setpoints
        last = self._cmd_seq
        if fields[1] != self.n_axes or (last is not None and fields[0] != (last + 1) & 0xFF):
            return None
        return fields

    def take_command(self, data: bytes, now: float) -> bool:
        """``handle`` of this board's ``Command`` record ``data`` in the steady case, without a
        message object: ``steady_command`` and its setpoints within every axis's limit. Then
        the command is applied (there is nothing to answer) and True returned; otherwise
        nothing changes and False: decode the record and ``handle`` it (the module's path for
        a command outside a cycle's ``SteadyCommands``)."""
        fields = self.steady_command(data)
        if fields is None:
            return False
        setpoints = [*map(_SETPOINT_SCALE, fields[2:])]
        if max(map(abs, setpoints)) > self._limit_min:
            return False  # to be clamped
        self._take(fields[0], setpoints, now)
        return True

    def _clear_fault(self, now: float) -> list[Message]:
        self.fault_word = 0
        self._brown_out = False
        self._reset_supervision()
        out = self._move(Event.CLEAR_FAULT, now)
        return out or [self._heartbeat(now)]

    def _command(self, seq: int | None, modes: tuple[AxisMode, ...] | None,
                 setpoints: tuple[float, ...], now: float) -> list[Message]:
        if self.state is not _OPERATIONAL:
            return []
        if len(setpoints) != self.n_axes:
            return self._raise(FaultBit.COMMAND_INVALID, now, detail=len(setpoints))
        out: list[Message] = []
        last = self._cmd_seq
        if seq is not None:
            if seq == last:
                return []  # a duplicate: already applied
            if last is not None and seq != (last + 1) & 0xFF:
                out += self._raise(FaultBit.SEQUENCE, now, detail=(seq - last) & 0xFF)
            last = seq
        if modes is not None and list(modes) != self.modes:
            out += self._set_modes(modes, now)
        if max(map(abs, setpoints)) <= self._limit_min:  # nothing to clamp (the usual case)
            self._take(last, list(setpoints), now)
        else:
            self._take(last, [min(max(sp, -lim), lim)
                              for sp, lim in zip(setpoints, self._limits, strict=True)], now)
        return out

    def _take(self, seq: int | None, setpoints: list[float], now: float) -> None:
        """A command's setpoints in force (both paths: ``take_command``, ``_command``), its
        sequence number the last one and the watchdog fed."""
        self._cmd_seq = seq
        self._last_command_at = now
        self.setpoints = setpoints
        self._update_drive()

    def _set_modes(self, modes: tuple[AxisMode, ...], now: float) -> list[Message]:
        if len(modes) != self.n_axes:
            return self._raise(FaultBit.COMMAND_INVALID, now, detail=len(modes))
        enabled = self.axis_params["axis_enable"].tolist()
        refused = [a for a, (m, on) in enumerate(zip(modes, enabled, strict=True))
                   if (m != _OFF and not on) or (m == _POSITION and not self.identity.classic)]
        if self.state is _OPERATIONAL:
            before = self.modes
            self.modes = [_OFF if a in refused else int(m) for a, m in enumerate(modes)]
            for a, (was, mode) in enumerate(zip(before, self.modes, strict=True)):
                if mode == _POSITION and was != _POSITION:
                    self._loop_start(a)
            self.position_axes = _POSITION in self.modes
        self._update_drive()
        if refused:
            return self._raise(FaultBit.COMMAND_INVALID, now, axis=refused[0])
        return []

    # ------------------------------------------------------------ the board loop
    def _loop_start(self, a: int) -> None:
        """Axis ``a`` enters POSITION mode: bumpless, from the current it drives now (no P
        term until a reference comes, the velocity from the next reading)."""
        self._loop_out[a] = float(self.drive[a])
        self._ref[a] = None
        self._ref_slope[a] = 0.0
        self._ref_interval = None
        self._vel_f[a] = 0.0
        self._loop_motor[a] = None
        self._loop_count[a] = None

    def _reference(self, references: tuple[float, ...], now: float) -> list[Message]:
        """A ``CommandReference``: the references (and their slopes) in force; feeds the
        watchdog like a command."""
        if self.state is not _OPERATIONAL:
            return []
        if len(references) != self.n_axes:
            return self._raise(FaultBit.COMMAND_INVALID, now, detail=len(references))
        age, interval = now - self._ref_t, self._ref_interval
        if age > REFERENCE_SLOPE_MAX_AGE_S:
            interval = None
        elif age > 0.0:
            interval = age if interval is None else \
                interval + REFERENCE_INTERVAL_WEIGHT * (age - interval)
        self._ref_interval, self._ref_t = interval, now
        refs, slopes = self._ref, self._ref_slope
        for a, ref in enumerate(references):
            last = refs[a]
            slopes[a] = 0.0 if last is None or interval is None else \
                ((ref - last + 512.0) % 1024.0 - 512.0) / interval
            refs[a] = ref
        self._last_command_at = now
        return []

    def position_tick(self, words: list[int], motor_counts: list[int], now: float) -> None:
        """One physics tick of the board loop on this tick's readings (the law at the top
        of the module): the module calls it while ``position_axes``."""
        dt = now - self._loop_t
        self._loop_t = now
        if self.state is not _OPERATIONAL or not self.powered or dt <= 0.0:
            return
        if dt != self._loop_dt:  # the filters' factors for this tick length
            self._loop_dt = dt
            self._loop_k = [math.exp(-dt / tf) if tf > 0.0 else 0.0 for tf in self._tf]
        ahead = now - self._ref_t
        if ahead > REFERENCE_SLOPE_MAX_AGE_S:
            ahead = REFERENCE_SLOPE_MAX_AGE_S
        valid, inv_dt = _VALID_WORD, 1.0 / dt
        out, vel_f, motor, held, refs = (self._loop_out, self._vel_f, self._loop_motor,
                                         self._loop_count, self._ref)
        for a, mode in enumerate(self.modes):
            if mode != _POSITION:
                continue
            m, last = motor_counts[a], motor[a]
            motor[a] = m
            if last is not None:
                k = self._loop_k[a]
                vel_f[a] = k * vel_f[a] + (1.0 - k) * (m - last) * inv_dt
            word = words[a]
            if valid[word]:
                held[a] = (word >> 6) + 0.5
            count, ref = held[a], refs[a]
            if ref is None or count is None:
                continue  # holds the current it drives (bumpless entry)
            e = (ref + self._ref_slope[a] * ahead - count + 512.0) % 1024.0 - 512.0
            u = self.setpoints[a] + self._kp[a] * e - self._kd[a] * vel_f[a]
            limit = self._loop_max[a]
            out[a] = u if -limit <= u <= limit else (limit if u > 0 else -limit)
        self._update_drive()

    def _read(self, index: int, axis: int) -> ParamReply:
        param = PARAMETERS_BY_INDEX.get(index)
        if param is None:
            return self._reply(index, axis, ParamError.UNKNOWN_PARAMETER)
        if param.per_axis and not 0 <= axis < self.n_axes:
            return self._reply(index, axis, ParamError.BAD_AXIS)
        if not param.per_axis and axis != BOARD_AXIS:
            return self._reply(index, axis, ParamError.BAD_AXIS)
        value = self.axis_params[param.name][axis] if param.per_axis else self._param(param.name)
        return self._reply(index, axis, ParamError.OK, param_to_raw(param, float(value)))

    def _write(self, index: int, axis: int, raw: int) -> ParamReply:
        param = PARAMETERS_BY_INDEX.get(index)
        if param is None:
            return self._reply(index, axis, ParamError.UNKNOWN_PARAMETER)
        if (param.per_axis and not 0 <= axis < self.n_axes) or (
            not param.per_axis and axis != BOARD_AXIS
        ):
            return self._reply(index, axis, ParamError.BAD_AXIS)
        if not param.writable:
            return self._reply(index, axis, ParamError.READ_ONLY)
        if self.state is _OPERATIONAL and param.name in _LOCKED_WHILE_OPERATIONAL:
            return self._reply(index, axis, ParamError.WRONG_STATE)
        value = param_from_raw(param, raw)
        if not param.minimum <= value <= param.maximum:  # NaN fails too
            return self._reply(index, axis, ParamError.OUT_OF_RANGE)
        if param.name == "store_parameters":
            self._store(bool(value))
        elif param.per_axis:
            self.axis_params[param.name][axis] = value
            self._refresh_axis_cache()
            if param.name == "axis_enable" and not value:
                self.modes[axis] = _OFF
                self._update_drive()
        else:
            self.board_params[param.name] = value
            self._refresh_board_cache()
        return self._read(index, axis)

    def _store(self, keep: bool) -> None:
        """Save the writable values now in force (or forget the saved set)."""
        self.saved = {p.name: (self.axis_params[p.name].copy() if p.per_axis
                               else self.board_params[p.name]) for p in _SAVED_PARAMS
                      } if keep else None
        self.board_params["store_parameters"] = float(keep)

    def _reply(self, index: int, axis: int, error: ParamError, value: int = 0) -> ParamReply:
        return ParamReply(node=self.node, index=index, axis=axis, error=error, value=value)

    # ------------------------------------------------------------ SYNC
    def sample(
        self,
        counter: int,
        words: list[int],
        motor_counts: list[int],
        currents: list[float],
        now: float,
    ) -> list[Message]:
        """The readings at SYNC ``counter``: feedback frames plus any faults they raise."""
        if not self._answers_sync():
            return []
        out = self._supervise(words, motor_counts, currents, now)
        motor16, amps = _wire_readings(motor_counts, currents)
        word_tuple = tuple(words)
        if not self.identity.classic:
            out.append(Feedback(node=self.node, sync=counter, words=word_tuple,
                                motor_counts=tuple(motor16), currents=tuple(amps)))
            return out
        out.append(FeedbackAngles(node=self.node, words=word_tuple))
        out.append(FeedbackMotor(node=self.node, motor_counts=tuple(motor16)))
        if self._slow_due(counter):
            out.append(FeedbackCurrent(node=self.node, currents=tuple(amps)))
        return out

    def sample_records(
        self,
        counter: int,
        words: list[int],
        motor_counts: list[int],
        currents: list[float],
        now: float,
        feedback: bytes | None = None,
    ) -> list[Record]:
        """``sample``, encoded: the records of the messages it returns (the same bytes and
        board state), with the feedback packed straight from the readings instead of
        through message objects (the module calls this once per board and SYNC).
        ``feedback``: this board's slice of :meth:`FeedbackBlock.pack` (full layout)."""
        if not self._answers_sync():
            return []
        return self.answer_records(counter, self._supervise(words, motor_counts, currents, now),
                                   words, motor_counts, currents, feedback)

    def answer_records(self, counter: int, events: list[Message], words: list[int],
                       motor_counts: list[int], currents: list[float],
                       feedback: bytes | None = None) -> list[Record]:
        """The records of this board's answer to SYNC ``counter`` once its readings were
        supervised: the ``events`` their supervision raised, then the feedback
        (``sample_records``' tail; the module's after a compiled supervision)."""
        out = [codec.encode(m) for m in events] if events else []
        node = self.node
        if not self.identity.classic:
            if feedback is not None:
                out.append(Record(self._feedback_id, feedback))
            else:
                motor16, amps = _wire_readings(motor_counts, currents)
                out.append(_ENCODE_FEEDBACK(node, counter, words, motor16, amps))
            return out
        motor16, amps = _wire_readings(motor_counts, currents)
        out.append(_ENCODE_ANGLES(node, words))
        out.append(_ENCODE_MOTOR(node, motor16))
        if self._slow_due(counter):
            out.append(_ENCODE_CURRENT(node, amps))
        return out

    def _slow_due(self, counter: int) -> bool:
        """Classic CAN: this board's currents go with SYNC ``counter`` (every
        ``slow_divider``-th, staggered by node so that the boards' slow frames fall on
        different SYNCs: ``protocol.schema.slow_due``)."""
        return slow_due(counter, self.node, int(self.board_params["slow_divider"]))

    def quiet_limit(self) -> float:
        """The smallest current limit of the axes while a SYNC's readings can change nothing
        on this board but the feedback they give, else -1. That is while it is operational
        (full layout), with no invalid encoder run and no supervision timer running and its
        setpoints where they were: then readings with every word valid, the motor counts
        those of the last SYNC and no current above ``STUCK_SHARE`` of this limit raise
        nothing and change no state (``_supervise``'s first return). The module's quiet
        SYNC (``MotorModule._boards_sample``) checks the readings of all boards at once."""
        setpoints = self.setpoints
        if self.state is _OPERATIONAL and self.powered and not self._invalid_any \
                and not self._supervising and setpoints == self._swing_lo \
                and setpoints == self._swing_hi and not self.identity.classic:
            return self._limit_min
        return -1.0

    def raise_found(self, found: list[tuple[int, int, int]], now: float) -> list[Message]:
        """The faults a compiled twin of ``_supervise`` found (``(kind, axis, detail)``, kind
        an index of ``SUPERVISED_FAULTS``, in its order), raised as ``_supervise`` raises
        them: the messages it returns (``hil_mock.boards_native``)."""
        out: list[Message] = []
        for kind, axis, detail in found:
            out += self._raise(SUPERVISED_FAULTS[kind], now, axis=axis, detail=detail)
        return out

    def _answers_sync(self) -> bool:
        state = self.state
        return self.powered and state is not _BOOTING and state is not _STOPPED

    def _supervise(self, words: list[int], motor_counts: list[int], currents: list[float],
                   now: float) -> list[Message]:
        """Faults the readings raise: invalid encoder words, over-current, stuck motor."""
        out: list[Message] = []
        valid = _VALID_WORD
        if self._invalid_any or not all(map(valid.__getitem__, words)):
            runs = self._invalid_run
            for a, word in enumerate(words):
                if valid[word]:
                    runs[a] = 0
                    continue
                runs[a] += 1
                if runs[a] >= ENCODER_INVALID_SAMPLES:
                    out += self._raise(FaultBit.ENCODER_INVALID, now, axis=a)
            self._invalid_any = any(runs)
        last = self._last_motor
        self._last_motor = motor_counts
        if self.state is not _OPERATIONAL:
            return out
        if motor_counts == last and not self._supervising and self.setpoints == self._swing_lo \
                and self.setpoints == self._swing_hi and max(map(abs, currents)) <= \
                STUCK_SHARE * self._limit_min:
            return out  # holding still at a steady setpoint: nothing can be stuck or over
        supervising = False
        limits, stuck_s, modes, setpoints = self._limits, self._stuck_s, self.modes, self.setpoints
        lo, hi, since_all, over = self._swing_lo, self._swing_hi, self._stuck_since, \
            self._over_current
        for a, amps in enumerate(currents):
            limit = limits[a]
            if abs(amps) > limit * OVER_CURRENT_MARGIN:
                supervising = True
                over[a] += 1
                if over[a] >= OVER_CURRENT_SAMPLES:
                    out += self._raise(FaultBit.OVER_CURRENT, now, axis=a,
                                       detail=int(amps * 1000))
            else:
                over[a] = 0
            sp = setpoints[a]
            if motor_counts[a] != last[a] or modes[a] != _CURRENT or -STUCK_SWING_A < sp < \
                    STUCK_SWING_A:  # moved, or not driven: a new window
                lo[a] = hi[a] = sp
                since_all[a] = None
                continue
            if sp < lo[a]:
                lo[a] = sp
            elif sp > hi[a]:
                hi[a] = sp
            if not (hi[a] - lo[a] > STUCK_SWING_A or abs(amps) > STUCK_SHARE * limit):
                since_all[a] = None
                continue
            supervising = True
            since = since_all[a]
            if since is None:
                since_all[a] = now
            elif now - since >= stuck_s[a]:
                out += self._raise(FaultBit.MOTOR_STUCK, now, axis=a)
        self._supervising = supervising
        return out

    # ------------------------------------------------------------ outputs
    @property
    def last_command_at(self) -> float:
        """When the last command that fed the watchdog was applied (the module's clock; or
        when the board entered OPERATIONAL, if later): commands are applied on receipt."""
        return self._last_command_at

    def currents_out(self) -> NDArray[np.float64]:
        """Motor currents the power stage drives now (A)."""
        return self.drive.copy()


class SteadyCommands:
    """A cycle's ``Command`` records, one for each board in node order, taken at once.

    How it works. ``take(frames)`` is ``take_command`` of each board's record at its
    delivery time, with the per-record work done once for all: every board's
    ``steady_command`` first (nothing changes if one declines), then the setpoints of all
    boards scaled in one pass and checked against the smallest limit of any axis, and the
    drive of every board written by one pack into the module's array (board ``k`` drives
    its slice ``k * axes ..``). False, with nothing changed, where any record is not its
    board's steady command or a setpoint would be clamped: then each frame takes its own
    path (``take_command``, else decode and ``handle``), with the same result.
    """

    def __init__(self, boards: list[BoardFirmware], drive: NDArray[np.float64]) -> None:
        axes = {board.n_axes for board in boards}
        assert len(axes) == 1 and drive.size == len(boards) * boards[0].n_axes
        assert all(np.shares_memory(board.drive, drive) for board in boards)
        self._boards = boards
        self._ids = tuple(Command.FUNCTION << 7 | board.node for board in boards)
        self._axes = boards[0].n_axes
        self._pack = struct.Struct(f"={drive.size}d").pack_into
        self._memory = memoryview(drive.data).cast("B")

    def take(self, frames: list[tuple[float, Record, Any]]) -> bool:
        """Apply the frames (``(delivery time, record, _)``, as a medium delivers them) if they
        are every board's steady command, in node order; else change nothing: False."""
        boards = self._boards
        if len(frames) != len(boards):
            return False
        raw: list[int] = []
        seqs: list[int] = []
        limit = _NO_LIMIT
        for board, can_id, (_, record, _) in zip(boards, self._ids, frames, strict=True):
            if record.can_id != can_id:
                return False
            fields = board.steady_command(record.data)
            if fields is None:
                return False
            seqs.append(fields[0])
            raw += fields[2:]
            if board._limit_min < limit:
                limit = board._limit_min
        setpoints = [*map(_SETPOINT_SCALE, raw)]
        if max(map(abs, setpoints)) > limit:
            return False  # some board clamps: each on its own
        a = self._axes
        lo = 0
        for board, seq, (when, _, _) in zip(boards, seqs, frames, strict=True):
            board._cmd_seq = seq  # ``BoardFirmware._take``, the drive written below
            board._last_command_at = when
            board.setpoints = setpoints[lo:lo + a]
            lo += a
        self._pack(self._memory, 0, *setpoints)
        return True

