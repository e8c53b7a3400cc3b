"""The emulated motor module: boards, plant, bridge and bus, as one discrete-event model.

How it works. ``MotorModule`` owns the plant of all axes, one
:class:`~hil_mock.firmware.BoardFirmware` per board and the :class:`~hil_mock.bus.Bus`.
Time only moves in ``advance(t)``, which handles every event up to ``t`` in time
order:

* a **physics tick** every ``physics_dt``: the plant steps with the currents the
  boards drive, then (classic CAN, some axis in POSITION mode) the boards' own loops
  read their encoders and set the currents of the next step
  (``BoardFirmware.position_tick``, with a noise stream of their own), then the board
  timers run (boot, heartbeat, watchdog);
* a **SYNC** every ``1 / sync_hz`` when the module is the clock (the bridge on
  the serial link, a SYNC-producer node on CAN); with ``sync_hz = 0`` the host
  sends SYNC itself;
* a **frame delivery** from the bus: to the boards (decoded and handled; every
  board sees a broadcast), or to the host (returned by ``advance``). On CAN the
  medium is shared, so the host also sees the SYNC frames on it. On the serial
  link the direction to the host is a medium of its own that nothing in the
  module reads, so its deliveries are not events: that medium is advanced once,
  at the end of ``advance`` (the same frames at the same times, without ~7 loop
  turns per SYNC), unless a ``host_listener`` must see each frame as it lands;
* a **scheduled action** (fault injection: ``at(t, action)``).

On serial, frames to the boards delivered before the next tick, SYNC or action
are handled in one turn, each at its own delivery time (the boards only answer
towards the host, so nothing they do can change those deliveries).

On a SYNC every board samples its axes from the plant and answers after its
firmware latency; answers queue on the bus, so an overloaded bus falls
behind the way a real one would.

Two fast paths take the steady state, each giving exactly what the general
path gives (``tests/hil_mock/test_module.py`` runs both through faults and
changes): a board's ``Command`` record is applied straight from its bytes
while the board is operational and the modes are those in force
(``BoardFirmware.take_command``; on serial, a delivery of one such record for
each board in node order is taken at once, ``firmware.SteadyCommands``); and the
*quiet SYNC*: when the motor
counts are those of the last SYNC (which every board sampled), every word is
valid, no current is near a limit and every board is operational with steady
setpoints and no supervision timer running (``BoardFirmware.quiet_limit``),
the readings can change nothing on any board, so the module builds all the
boards' Feedback records from one packed block and skips their supervision.
Anything else (faults, parameters, lifecycle, classic CAN) takes the general
path. The frames of a cycle go onto the bus in one call (``submit_many``).
Where they can be built, the general SYNC's supervision of every board and the
cycle's steady commands are each one compiled call (``hil_mock.boards_native``,
C twins of ``BoardFirmware._supervise`` and ``SteadyCommands.take``; the Python
runs where they decline, or with ``FO_NO_JIT=1``).

Nothing here reads a clock: lockstep and real time differ only in who calls
``advance`` and with which ``t`` (``hil_mock.server``).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil_mock import boards_native, framing_native
from hil_mock.bus import Bus, Direction, LinkKind, Timing
from hil_mock.firmware import (
    STUCK_SHARE,
    VALID_WORDS,
    BoardFirmware,
    BoardIdentity,
    FeedbackBlock,
    SteadyCommands,
)
from hil_mock.plant import Plant, Sample
from hil_mock.plant_params import PlantParams, load_plant
from protocol import codec
from protocol.errors import RemoteProtocolError
from protocol.ids import Record
from protocol.schema import Command, Feedback, Message, Sync

#: a link-level fault hook: given a frame, when it is ready and its direction, return
#: the (ready time, record) pairs that really go on the wire (none = dropped).
_NEVER = float("inf")
LinkFilter = Callable[[Record, float, Direction], list[tuple[float, Record]]]
_SYNC_ID = Sync.FUNCTION << 7
#: the SYNC record of each counter value, encoded once (records are immutable).
SYNC_RECORDS = tuple(codec.encode(Sync(node=0, counter=k)) for k in range(256))


@dataclass(frozen=True)
class ModuleConfig:
    """The shape and timing of an emulated module."""

    boards: int = 6
    axes: int = 4
    seed: int = 0
    sync_hz: float = 1000.0
    link: LinkKind = LinkKind.SERIAL
    bitrate: float = 1e6
    data_bitrate: float = 5e6
    physics_dt: float = 0.001  # the plant substeps itself; commands apply from the next tick
    firmware_latency_s: float = 40e-6
    plant_file: str | Path | None = None

    @property
    def n_axes(self) -> int:
        """Axes of the whole module."""
        return self.boards * self.axes


@dataclass
class ModuleStats:
    """What the module counted."""

    bad_frames: int = 0  # frames from the host that were not valid messages
    syncs: int = 0
    frames_to_host: int = 0
    frames_to_module: int = 0
    dropped: int = 0  # frames removed by the link filter
    bus_errors: int = 0  # CAN frames lost to a bad CRC (fault injection)


def serial_numbers(seed: int, boards: int) -> list[int]:
    """Distinct 16-bit board serial numbers, fixed by the seed (a new seed: a new module)."""
    rng = np.random.default_rng([seed, 0x5E41])
    return [int(s) for s in rng.choice(np.arange(1, 0x10000), size=boards, replace=False)]


@dataclass(order=True)
class _Action:
    t: float
    order: int
    run: Callable[[MotorModule], None] = field(compare=False)


class MotorModule:
    """Boards + plant + bus, advanced in simulated time."""

    def __init__(self, config: ModuleConfig | None = None,
                 params: PlantParams | None = None) -> None:
        self.config = cfg = config or ModuleConfig()
        self.params = params or load_plant(cfg.plant_file, cfg.seed, cfg.n_axes)
        if self.params.n_axes != cfg.n_axes:
            raise ValueError(f"plant has {self.params.n_axes} axes, module {cfg.n_axes}")
        self.plant = Plant(self.params, seed=cfg.seed)
        serials = serial_numbers(cfg.seed, cfg.boards)
        self._currents = np.zeros(cfg.n_axes)  # each board drives its slice (a view)
        self.boards = [
            BoardFirmware(
                BoardIdentity(node=n + 1, serial_number=serials[n], axis_count=cfg.axes,
                              classic=cfg.link is LinkKind.CLASSIC),
                drive=self._currents[n * cfg.axes : (n + 1) * cfg.axes],
            )
            for n in range(cfg.boards)
        ]
        self.bus = Bus(Timing(cfg.link, cfg.bitrate, cfg.data_bitrate))
        self._to_module_medium = self.bus.medium(Direction.TO_MODULE)
        self._to_host_medium = self.bus.medium(Direction.TO_HOST)
        self.t = 0.0
        self.stats = ModuleStats()
        self.link_filter: LinkFilter | None = None
        #: called with (delivery time, record) for every frame as it reaches the host
        #: (makes host-bound deliveries events: slower; ScriptedHost on CAN uses it).
        self.host_listener: Callable[[float, Record], None] | None = None
        #: called with the time of every SYNC the serial bridge emits (ScriptedHost).
        self.sync_listener: Callable[[float], None] | None = None
        #: replaces ``plant.step`` for each physics tick when set: ``(currents, dt, start)``
        #: (the virtual fingertip substeps the plant in contact; hil_mock.fingertip).
        self.physics_step: Callable[[np.ndarray, float, float], None] | None = None
        #: fault hook, called at each SYNC the module is due to emit: False skips it (a
        #: missed beat: no SYNC, no sampling; the counter still advances).
        self.sync_gate: Callable[[float], bool] | None = None
        # event times are k * period (no drift from repeated addition)
        self._physics_k = 1
        self._next_physics = cfg.physics_dt
        self._sync_period = 1.0 / cfg.sync_hz if cfg.sync_hz > 0 else 0.0
        self._sync_k = 1
        self._next_sync = self._sync_period if self._sync_period else _NEVER
        self._host_paced = cfg.link is LinkKind.SERIAL and self._sync_period > 0
        self._by_node = {board.node: board for board in self.boards}
        self._by_command_id = {Command.FUNCTION << 7 | board.node: board for board in self.boards}
        #: a cycle's commands taken at once (``_deliver``; compiled where it can be had; a
        #: hook the tests turn off)
        self._steady_commands = boards_native.steady_commands(self.boards, self._currents) \
            or SteadyCommands(self.boards, self._currents).take
        #: every board's supervision of a SYNC's readings in one compiled call, where it can
        #: be had (``_boards_sample``; a hook the tests turn off)
        self._supervise = boards_native.supervisor(self.boards)
        #: whether some board's timers act at a physics tick, compiled where it can be had
        #: (``_physics``: else every board's ``tick`` runs; a hook the tests turn off)
        self._timers_due = boards_native.timers(self.boards)
        #: the smallest of every board's ``quiet_limit()`` (``_quiet``), compiled where it
        #: can be had
        self._quiet_limit = boards_native.quiet_limit(self.boards) or self._boards_quiet_limit
        self._feedback_block = (FeedbackBlock(cfg.boards, cfg.axes)
                                if cfg.link is not LinkKind.CLASSIC else None)
        #: the quiet SYNC (``_boards_sample``): each board's feedback id and slice of the
        #: block, and the motor counts of the last SYNC if every board sampled them
        stride = self._feedback_block.stride if self._feedback_block is not None else 0
        self._feedback_records = framing_native.splitter(
            tuple(Feedback.FUNCTION << 7 | board.node for board in self.boards), stride)
        self._last_counts: bytes | None = None
        #: the boards' own loops' encoder noise (``_physics``): a stream apart from the
        #: SYNC samples'
        self._loop_rng = np.random.default_rng([cfg.seed, 0xB0A2])
        self._loop_noise = np.empty(cfg.n_axes)
        self._sync_counter = 0
        self._actions: list[_Action] = []
        self._order = itertools.count()
        self._to_host: list[tuple[float, Record]] = []
        for board in self.boards:
            board.power_on(0.0)

    # ------------------------------------------------------------ access
    def board(self, node: int) -> BoardFirmware:
        """The board with node id ``node`` (1-based)."""
        return self.boards[node - 1]

    def at(self, t: float, action: Callable[[MotorModule], None]) -> None:
        """Run ``action(module)`` at simulated time ``t`` (fault injection, tests)."""
        heapq.heappush(self._actions, _Action(max(t, self.t), next(self._order), action))

    def bus_load(self) -> dict[str, float]:
        """Busy share of the link so far."""
        return self.bus.load(self.t)

    # ------------------------------------------------------------ host side
    def receive(self, record: Record, t: float | None = None) -> None:
        """The host puts ``record`` on the link at time ``t`` (default: now)."""
        self._submit(record, self.t if t is None else max(t, self.t), Direction.TO_MODULE)

    def receive_many(self, records: list[Record], t: float) -> None:
        """``receive`` of each of ``records`` in turn, all put on the link at ``t``."""
        ready = max(t, self.t)
        if self.link_filter is not None:
            for record in records:
                self._submit(record, ready, Direction.TO_MODULE)
            return
        self.stats.frames_to_module += len(records)
        self._to_module_medium.submit_many(records, ready, Direction.TO_MODULE, self.t)

    def advance(self, t: float) -> list[tuple[float, Record]]:
        """Run every event up to ``t``; return the frames that reached the host, timed."""
        actions = self._actions
        # the loop runs once per event (~8 per simulated ms on serial): the bus media's
        # next_event is read directly instead of through method calls
        media = self.bus.media
        first = media[0]  # on serial: the medium to the module
        lazy = len(media) > 1 and self.host_listener is None
        second = first if lazy else media[-1]
        while True:
            step = self._next_physics
            sync_t = self._next_sync
            if sync_t < step:
                step = sync_t
            action_t = actions[0].t if actions else _NEVER
            if action_t < step:
                step = action_t
            bus_t = first.next_event
            if second.next_event < bus_t:
                bus_t = second.next_event
            if bus_t < step:
                step = bus_t
            if step > t:
                break
            self.t = step
            if step == action_t:
                heapq.heappop(actions).run(self)
            elif step == bus_t:
                if lazy:  # every frame to the boards before the next other event, at once
                    limit = self._next_physics if self._next_physics < sync_t else sync_t
                    if action_t <= limit:
                        limit = math.nextafter(action_t, -_NEVER)
                    self._deliver(limit if limit < t else t, lazy)
                else:
                    self._deliver(step, lazy)
            elif step == self._next_physics:  # before a SYNC due at the same time
                self._physics(step)
            else:
                self._sync(step)
        if t > self.t:
            self.t = t
        if lazy and media[1].next_event <= t:
            self._to_host += media[1].deliveries(t)
        out, self._to_host = self._to_host, []
        return out

    @property
    def next_sync(self) -> float:
        """Simulated time of the next SYNC the module emits (inf when the host is the clock)."""
        return self._next_sync

    def next_wakeup(self) -> float:
        """When a real-time server should next call ``advance``: the next SYNC, frame
        delivery or scheduled action (physics ticks in between are caught up then)."""
        action_t = self._actions[0].t if self._actions else _NEVER
        return min(self._next_sync, action_t, self.bus.next_event())

    @property
    def host_paced(self) -> bool:
        """True on the serial link with the bridge as the clock: only frames reaching the
        host need a real-time server to be on time (see ``next_host_wakeup``)."""
        return self._host_paced

    def next_host_wakeup(self) -> float:
        """``next_wakeup`` for a real-time server that only must be on time for the host.
        When ``host_paced``, neither a frame reaching the boards nor the SYNC itself is a
        reason to wake: the next frame delivery to the host or scheduled action (the rest is
        handled at the next wake-up, in simulated-time order, with the same result; an
        answer a frame to the boards causes reaches the host up to one SYNC later)."""
        if not self.host_paced:
            return self.next_wakeup()
        action_t = self._actions[0].t if self._actions else _NEVER
        return min(action_t, self._to_host_medium.next_event)

    # ------------------------------------------------------------ events
    def _submit(self, record: Record, ready: float, direction: Direction) -> None:
        stats = self.stats
        if direction is Direction.TO_HOST:
            stats.frames_to_host += 1
            medium = self._to_host_medium
        else:
            stats.frames_to_module += 1
            medium = self._to_module_medium
        if self.link_filter is None:
            medium.submit(record, ready, direction, self.t)
            return
        frames = self.link_filter(record, ready, direction)
        if not frames:
            stats.dropped += 1
        for when, rec in frames:
            medium.submit(rec, when, direction, self.t)

    def _emit(self, messages: list[Message], ready: float) -> None:
        for message in messages:
            self._submit(codec.encode(message), ready, Direction.TO_HOST)

    def _emit_records(self, records: list[Record], ready: float) -> None:
        if self.link_filter is None:  # the usual case: straight onto the medium
            self.stats.frames_to_host += len(records)
            self._to_host_medium.submit_many(records, ready, Direction.TO_HOST, self.t)
            return
        for record in records:
            self._submit(record, ready, Direction.TO_HOST)

    def _physics(self, now: float) -> None:
        dt = self.config.physics_dt
        if self.physics_step is None:
            self.plant.step(self._currents, dt)
        else:
            self.physics_step(self._currents, dt, now - dt)
        self._physics_k += 1
        self._next_physics = self._physics_k * dt
        if self.config.link is LinkKind.CLASSIC and any(b.position_axes for b in self.boards):
            self._loop_rng.standard_normal(out=self._loop_noise)
            words_a, motor_a = self.plant.loop_reading(self._loop_noise)
            words, motor, a = words_a.tolist(), motor_a.tolist(), self.config.axes
            for k, board in enumerate(self.boards):
                if board.position_axes:
                    board.position_tick(words[k * a:(k + 1) * a], motor[k * a:(k + 1) * a], now)
        if self._timers_due is not None and not self._timers_due(now):
            return  # no board's tick would do anything
        for board in self.boards:
            out = board.tick(now)
            if out:
                self._emit(out, now + self.config.firmware_latency_s)

    def _sync(self, now: float) -> None:
        self._sync_k += 1
        self._next_sync = self._sync_k * self._sync_period
        counter = self._sync_counter
        self._sync_counter = (counter + 1) & 0xFF
        if self.sync_gate is not None and not self.sync_gate(now):
            return
        record = SYNC_RECORDS[counter]
        if self.config.link is LinkKind.SERIAL:
            # the bridge is the clock: boards see SYNC at once, the host gets a copy
            self._boards_sample(counter, now)
            self._submit(record, now, Direction.TO_HOST)
            if self.sync_listener is not None:
                self.sync_listener(now)
        else:
            # a SYNC-producer node on the shared CAN bus: everyone sees it when delivered
            self.bus.submit(record, now, Direction.TO_HOST)

    def _boards_sample(self, counter: int, now: float) -> None:
        self.stats.syncs += 1
        block = self._feedback_block
        # the read-out and the feedback packing in one compiled call where it can be had
        tail = block.readout_arguments(counter) if block is not None else None
        sample = self.plant.sample_packed(tail) if tail is not None else None
        packed = None
        if sample is None:
            sample = self.plant.sample()
            if block is not None:
                packed = block.pack(counter, sample.as5040_word, sample.motor_counts,
                                    sample.current_A)
        elif block is not None:
            packed = block.packed()
        self._boards_answer(counter, now, sample, packed)

    def _boards_answer(self, counter: int, now: float, sample: Sample, packed: bytes | None
                       ) -> None:
        """The boards' answers to SYNC ``counter`` at ``now``, given its readings and (full
        layout) their packed feedback block: the quiet SYNC, else every board's supervision
        (compiled, else each board's own) and records, onto the link."""
        words_a, motor_a, amps_a = sample.as5040_word, sample.motor_counts, sample.current_A
        counts = motor_a.tobytes()
        ready = now + self.config.firmware_latency_s
        if packed is not None and counts == self._last_counts and self._quiet(sample):
            self._emit_records(self._feedback_records(packed), ready)
            return
        found = self._supervise(words_a, motor_a, amps_a, now) \
            if self._supervise is not None else False
        if found is None and packed is not None:  # every board answered, none raised a fault
            self._last_counts = counts
            self._emit_records(self._feedback_records(packed), ready)
            return
        words, motor, amps = words_a.tolist(), motor_a.tolist(), amps_a.tolist()
        block = self._feedback_block
        stride = block.stride if block is not None else 0
        a = self.config.axes
        lo = 0
        at = 0
        out: list[Record] = []
        answered = True
        for k, board in enumerate(self.boards):
            hi = lo + a
            feedback = packed[at:at + stride] if packed is not None else None
            if found is False:  # supervised here (sample_records: no message objects)
                records = board.sample_records(counter, words[lo:hi], motor[lo:hi],
                                               amps[lo:hi], now, feedback)
            else:  # supervised by the compiled call: its events raised, then the records
                events = [] if found is None else found[k]  # None: it does not answer
                records = [] if events is None else board.answer_records(
                    counter, board.raise_found(events, now) if events else [], words[lo:hi],
                    motor[lo:hi], amps[lo:hi], feedback)
            if records:
                out += records
            else:
                answered = False  # this board did not sample: its last motor counts are older
            lo = hi
            at += stride
        self._last_counts = counts if answered else None
        if out:
            self._emit_records(out, ready)

    def _quiet(self, sample: Sample) -> bool:
        """Whether this SYNC's readings change nothing on any board but its feedback (the
        motor counts already checked equal to those of the last SYNC, which every board
        sampled): every board's ``quiet_limit`` holds, every word is valid, no current
        above the stuck share of the smallest limit (a bound for every board's). The
        sample's own summaries are used where it has them."""
        limit = self._quiet_limit()
        if limit < 0.0:
            return False
        valid = sample.words_valid
        if valid is None:
            valid = bool(VALID_WORDS[sample.as5040_word].all())
        peak = sample.peak_current_A
        if peak is None:
            peak = float(np.abs(sample.current_A).max())
        return valid and peak <= STUCK_SHARE * limit

    def _boards_quiet_limit(self) -> float:
        """The smallest of every board's ``quiet_limit()``, -1 where one is -1."""
        limit = _NEVER
        for board in self.boards:
            board_limit = board.quiet_limit()
            if board_limit < 0.0:
                return -1.0
            if board_limit < limit:
                limit = board_limit
        return limit

    def _deliver(self, now: float, lazy: bool) -> None:
        if lazy:  # serial, host-bound frames collected at the end of advance
            frames = self._to_module_medium.advance(now)
            if self._steady_commands(frames):
                return  # a cycle's commands, one for each board: taken at once
            by_id = self._by_command_id  # ``_boards_hear`` inlined
            for when, record, _ in frames:
                board = by_id.get(record.can_id)
                if board is None or not board.take_command(record.data, when):
                    self._boards_handle(record, when)
            return
        to_host = Direction.TO_HOST
        for when, record, direction in self.bus.advance(now):
            if direction is to_host:
                self._to_host.append((when, record))
                if self.host_listener is not None:
                    self.host_listener(when, record)
                if record.can_id == _SYNC_ID and self.config.link is not LinkKind.SERIAL:
                    self._boards_hear(record, when)  # a SYNC from the producer node
                continue
            self._boards_hear(record, when)

    def _boards_hear(self, record: Record, now: float) -> None:
        board = self._by_command_id.get(record.can_id)
        if board is None or not board.take_command(record.data, now):
            self._boards_handle(record, now)

    def _boards_handle(self, record: Record, now: float) -> None:
        """The general path of a frame to the boards (``_boards_hear`` without the steady
        command's fast path): decoded and handled by whom it concerns."""
        try:
            message = codec.decode(record)
        except RemoteProtocolError:
            self.stats.bad_frames += 1
            return
        if isinstance(message, Sync):
            self._boards_sample(message.counter, now)
            return
        ready = now + self.config.firmware_latency_s
        node = record.can_id & 0x7F
        if node:  # addressed to one board: only it listens
            board = self._by_node.get(node)
            if board is not None:
                out = board.handle(message, now)
                if out:
                    self._emit(out, ready)
            return
        for board in self.boards:
            out = board.handle(message, now)
            if out:
                self._emit(out, ready)
