"""One motor-driver board's firmware, as a pure state machine.

How it works. The board is driven by three calls, each given the time:

* ``handle(message, now) -> [Message]``: a message from the bus (NMT, SYNC,
  command, parameter read/write); returns what the board sends in answer;
* ``sample(counter, words, motor_counts, currents, now) -> [Message]``: the
  encoder and current readings of its axes at a SYNC (the module calls it
  right after a SYNC reached the board); returns the feedback frames and
  any fault event the readings raise (over-current, stuck motor);
* ``tick(now) -> [Message]``: timers: boot completion, heartbeat, watchdog.

``currents_out()`` is what the power stage drives into the motors: zero
unless the board is OPERATIONAL and the axis is in CURRENT mode.

The lifecycle is ``protocol.lifecycle``'s transition table. Faults in
``STOPPING_FAULTS`` (watchdog, over-current, stuck motor, brown-out) move the
board to FAULT with the motors off; the bit stays latched until an explicit
CLEAR_FAULT. The others (encoder invalid, command invalid, sequence jump)
are warnings: they set their bit and send a FaultEvent once, motion goes on.
Only commands (``Command`` / ``CommandSetpoints``) feed the watchdog.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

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
    AxisMode,
    AxisModes,
    BoardState,
    BootUp,
    Command,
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
)

_OFF = int(AxisMode.OFF)
_CURRENT = int(AxisMode.CURRENT)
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
#: 1 where a raw AS5040 word is valid (the rule of ``protocol.as5040.is_valid``), by word.
_VALID_WORD = bytes(as5040.is_valid(w) for w in range(0x10000))
#: feedback encoders from field values (no message objects): see ``codec.encoder``.
_ENCODE_FEEDBACK = codec.encoder(Feedback)
_ENCODE_ANGLES = codec.encoder(FeedbackAngles)
_ENCODE_MOTOR = codec.encoder(FeedbackMotor)
_ENCODE_CURRENT = codec.encoder(FeedbackCurrent)
#: parameters that may change only outside OPERATIONAL.
_LOCKED_WHILE_OPERATIONAL = frozenset({"watchdog_timeout_ms", "slow_divider", "store_parameters"})
#: what ``store_parameters`` keeps across a reset (the board's flash in real firmware).
_SAVED_PARAMS = tuple(p for p in PARAMETERS if p.writable and p.name != "store_parameters")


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
        self.n_axes = identity.axis_count
        self.state = BoardState.BOOTING
        self.fault_word = 0
        self.powered = False
        self._boot_done_at = 0.0
        self._booted_at = 0.0
        self._next_heartbeat = 0.0
        self._last_command_at = 0.0
        self._cmd_seq: int | None = None
        self._brown_out = False
        n = self.n_axes
        #: the currents the power stage drives (A); the module may pass a view of its array.
        self.drive = drive if drive is not None else np.zeros(n)
        self.modes: list[int] = [_OFF] * n
        self._all_current = [_CURRENT] * n
        self.setpoints: list[float] = [0.0] * n
        self._over_current = [0] * n
        self._invalid_run = [0] * n
        self._stuck_since: list[float | None] = [None] * n
        self._last_motor: list[int] = [0] * n
        self.board_params: dict[str, float] = {}
        self.axis_params: dict[str, NDArray[np.float64]] = {}
        self._limits: list[float] = []
        self._limit_min = 0.0
        self._stuck_s: list[float] = []
        self._quiet_a = 0.0  # below this current no axis can be over-current or stuck
        self._supervising = False  # some over-current or stuck timer is running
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

    def _refresh_axis_cache(self) -> None:
        self._limits = self.axis_params["current_limit_a"].tolist()
        self._limit_min = min(self._limits)  # setpoints within it need no clamping
        self._stuck_s = [ms / 1000.0 for ms in self.axis_params["stuck_timeout_ms"].tolist()]
        self._quiet_a = STUCK_SHARE * min(self._limits)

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
        self._reset_supervision_timers()

    def _reset_supervision_timers(self) -> None:
        n = self.n_axes
        self._over_current = [0] * n
        self._stuck_since = [None] * n
        self._supervising = False

    def _motors_off(self) -> None:
        self.modes = [_OFF] * self.n_axes
        self.setpoints = [0.0] * self.n_axes
        self.drive[:] = 0.0

    def _update_drive(self) -> None:
        if self.powered and self.state is _OPERATIONAL:
            if self.modes == self._all_current:  # the usual case: every axis driven
                self.drive[:] = self.setpoints
            else:
                self.drive[:] = [sp if m == _CURRENT else 0.0
                                 for m, sp in zip(self.modes, self.setpoints, strict=True)]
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
        self._next_heartbeat = now + self._param("heartbeat_period_ms") / 1000.0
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
            return out
        if self.state is _OPERATIONAL:
            timeout = self.board_params["watchdog_timeout_ms"] / 1000.0
            if now - self._last_command_at > timeout:
                late_ms = int((now - self._last_command_at) * 1000)
                out += self._raise(FaultBit.WATCHDOG, now, detail=late_ms)
        due = self._next_heartbeat
        if now >= due - 1e-9:  # periodic: keep the period, do not slip by a tick each beat
            out.append(self._heartbeat(now))
            period = self._param("heartbeat_period_ms") / 1000.0
            if now - due < period:
                self._next_heartbeat = due + period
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
        if isinstance(message, AxisModes):
            return self._set_modes(message.modes, now)
        if isinstance(message, ParamRead):
            return [self._read(message.index, message.axis)]
        if isinstance(message, ParamWrite):
            return [self._write(message.index, message.axis, message.value)]
        return []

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
        if seq is not None:
            if seq == self._cmd_seq:
                return []  # a duplicate: already applied
            if self._cmd_seq is not None and seq != (self._cmd_seq + 1) & 0xFF:
                out += self._raise(FaultBit.SEQUENCE, now, detail=(seq - self._cmd_seq) & 0xFF)
            self._cmd_seq = seq
        self._last_command_at = now
        if modes is not None and list(modes) != self.modes:
            out += self._set_modes(modes, now)
        if max(map(abs, setpoints)) <= self._limit_min:  # nothing to clamp (the usual case)
            self.setpoints = list(setpoints)
        else:
            self.setpoints = [min(max(sp, -lim), lim)
                              for sp, lim in zip(setpoints, self._limits, strict=True)]
        self._update_drive()
        return out

    def _set_modes(self, modes: tuple[AxisMode, ...], now: float) -> list[Message]:
        if len(modes) != self.n_axes:
            return self._raise(FaultBit.COMMAND_INVALID, now, detail=len(modes))
        enabled = self.axis_params["axis_enable"].tolist()
        refused = [a for a, (m, on) in enumerate(zip(modes, enabled, strict=True))
                   if m != _OFF and not on]
        if self.state is _OPERATIONAL:
            self.modes = [_OFF if a in refused else int(m) for a, m in enumerate(modes)]
        self._update_drive()
        if refused:
            return self._raise(FaultBit.COMMAND_INVALID, now, axis=refused[0])
        return []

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
        readings = self._readings(words, motor_counts, currents, now)
        if readings is None:
            return []
        out, motor16, amps = readings
        word_tuple = tuple(words)
        if not self.identity.classic:
            out.append(Feedback(node=self.node, sync=counter, words=word_tuple,
                                motor_counts=tuple(motor16), currents=tuple(amps)))
            return out
        out.append(FeedbackAngles(node=self.node, words=word_tuple))
        if counter % int(self.board_params["slow_divider"]) == 0:
            out.append(FeedbackMotor(node=self.node, motor_counts=tuple(motor16)))
            out.append(FeedbackCurrent(node=self.node, currents=tuple(amps)))
        return out

    def sample_records(
        self,
        counter: int,
        words: list[int],
        motor_counts: list[int],
        currents: list[float],
        now: float,
    ) -> list[Record]:
        """``sample``, encoded: the records of the messages it returns (the same bytes and
        board state), with the feedback packed straight from the readings instead of
        through message objects (the module calls this once per board and SYNC)."""
        readings = self._readings(words, motor_counts, currents, now)
        if readings is None:
            return []
        events, motor16, amps = readings
        out = [codec.encode(m) for m in events] if events else []
        node = self.node
        if not self.identity.classic:
            out.append(_ENCODE_FEEDBACK(node, counter, words, motor16, amps))
            return out
        out.append(_ENCODE_ANGLES(node, words))
        if counter % int(self.board_params["slow_divider"]) == 0:
            out.append(_ENCODE_MOTOR(node, motor16))
            out.append(_ENCODE_CURRENT(node, amps))
        return out

    def _readings(self, words: list[int], motor_counts: list[int], currents: list[float],
                  now: float) -> tuple[list[Message], list[int], list[float]] | None:
        """What ``sample`` reports: (fault events raised, 16-bit motor counts, currents
        clamped to the wire range); None when the board does not answer SYNC."""
        if not self.powered or self.state is _BOOTING or self.state is _STOPPED:
            return None
        peak = max(map(abs, currents))
        out = self._supervise(words, motor_counts, currents, peak, now)
        if min(motor_counts) >= -0x8000 and max(motor_counts) <= 0x7FFF:
            motor16 = motor_counts
        else:  # 16-bit counters wrap
            motor16 = [((c + 0x8000) & 0xFFFF) - 0x8000 for c in motor_counts]
        amps = currents if peak <= 32.0 else [min(max(c, -32.0), 32.0) for c in currents]
        return out, motor16, amps

    def _supervise(self, words: list[int], motor_counts: list[int], currents: list[float],
                   peak: float, now: float) -> list[Message]:
        out: list[Message] = []
        runs = self._invalid_run
        valid = _VALID_WORD
        for a, word in enumerate(words):
            if valid[word]:
                runs[a] = 0
                continue
            runs[a] += 1
            if runs[a] >= ENCODER_INVALID_SAMPLES:
                out += self._raise(FaultBit.ENCODER_INVALID, now, axis=a)
        last = self._last_motor
        self._last_motor = motor_counts
        if self.state is not _OPERATIONAL:
            return out
        if peak <= self._quiet_a:  # the common case: nothing can be over-current or stuck
            if self._supervising:
                self._reset_supervision_timers()
            return out
        self._supervising = True
        limits = self._limits
        stuck_s = self._stuck_s
        for a, (amps, limit) in enumerate(zip(currents, limits, strict=True)):
            if abs(amps) > limit * OVER_CURRENT_MARGIN:
                self._over_current[a] += 1
                if self._over_current[a] >= OVER_CURRENT_SAMPLES:
                    out += self._raise(FaultBit.OVER_CURRENT, now, axis=a,
                                       detail=int(amps * 1000))
            else:
                self._over_current[a] = 0
            pushing = (self.modes[a] == _CURRENT and abs(amps) > STUCK_SHARE * limit
                       and motor_counts[a] == last[a])
            if not pushing:
                self._stuck_since[a] = None
                continue
            since = self._stuck_since[a]
            if since is None:
                self._stuck_since[a] = now
            elif now - since >= stuck_s[a]:
                out += self._raise(FaultBit.MOTOR_STUCK, now, axis=a)
        return out

    # ------------------------------------------------------------ outputs
    def currents_out(self) -> NDArray[np.float64]:
        """Motor currents the power stage drives now (A)."""
        return self.drive.copy()
