"""The SYNC-paced control loop: the module's feedback in, the 24 axes' commands out.

    session = await ModuleSession.open("emu://", boards=range(1, 7))
    loop = ControlLoop(session, AxisController(cal))
    await loop.start()                      # NMT start, first feedback, setpoint := measured
    while running:
        tick = await loop.tick(r, v)        # one SYNC
    await loop.stop()                       # motors off on the wire, then NMT stop

The async glue around the pure :class:`~fo_firmware_host.control.controller.AxisController`
(httpcore's shape: a few lines of I/O around a core with none). Pacing is the
module's SYNC (docs/link.md, "Session"): ``tick`` waits for the next SYNC and
its feedback, computes the commands and sends them at once, before it returns:
host latency (last feedback -> commands) is the law's compute, not whatever
the caller does between ticks (telemetry, API, live shape). An e-stop between
two ticks replaces the commands and the next tick sends the OFF commands
first, before it waits. Nothing runs in the background: only
``tick`` feeds the boards' watchdogs, so a host that stops ticking lets them
latch (the intended failure mode).

Axis order is the module's: board ``n`` (node id, 1-based) drives axes
``(n - 1) * k .. (n - 1) * k + k - 1`` with ``k`` axes per board. Units:
setpoints in joint rad (velocity rad/s, acceleration rad/s^2), commands in A.
Motor counts come every SYNC (on classic CAN too: only the measured currents
come every ``slow_divider``-th); when a board's motor frame is late the loop
extrapolates its motor angle at the last rate. Decoding, validity, 16-bit
unwrapping and staleness are the module core's stages
(``fo_firmware_host.module.arrays``), the board verdict its ``health``
(docs/link.md).

Missing feedback. A board whose feedback did not arrive for a SYNC has its
last sample reused (``AxisStatus.STALE``) for at most ``max_stale_cycles``
cycles in a row. One more and the board is **faulted**; so is a board that
reports the FAULT state or latches a stopping fault (watchdog, over-current,
stuck motor, brown-out, internal), reboots, or goes offline. A faulted board drops the
**whole module to the safe state**: every axis is commanded ``AxisMode.OFF``
(``AxisStatus.OFF``; the faulted board's axes also ``FAULTED``), and the
loop keeps sending those OFF commands every tick, so the healthy boards'
watchdogs stay fed and the state is explicit, not a watchdog trip. The
module is one surface: driving 20 joints while 4 hang limp deforms the shape
in ways nobody asked for, and the daemon's reaction (report, stop the
player) is simpler from a single state. The safe state latches until
:meth:`ControlLoop.clear_faults`. Warnings that do not stop a board
(ENCODER_INVALID, COMMAND_INVALID, SEQUENCE) are reported in ``board_faults`` only; the
host's own verdict on each sample faults just that axis (0 A, OFF).

Statistics (``stats``): cycles, late ticks (our commands went out after the
next SYNC, or SYNCs were skipped), stale board-cycles, faulted boards; the
host latency histogram (link clock: last feedback -> commands sent, from the
session) and the compute time per tick (wall clock: decode, control law,
commands).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host import fastcopy
from fo_firmware_host.control.axis_model import counts_to_rad
from fo_firmware_host.control.controller import AxisController, AxisStatus
from fo_firmware_host.control.counting import count_nonzero
from fo_firmware_host.control.degraded import DegradedAxes
from fo_firmware_host.control.pacing import Pacing
from fo_firmware_host.control.sync_clock import SyncClock
from fo_firmware_host.errors import BoardMissing
from fo_firmware_host.link import Histogram
from fo_firmware_host.module.arrays import FeedbackArrays
from fo_firmware_host.module.health import board_health
from fo_firmware_host.session import BoardCommand, CommandBlock, CycleResult, ModuleSession
from protocol.errors import FOError
from protocol.schema import AxisMode, BoardState, FaultBit

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_STALE, _OFF, _FAULTED = int(AxisStatus.STALE), int(AxisStatus.OFF), int(AxisStatus.FAULTED)
_DEGRADED = np.uint8(int(AxisStatus.DEGRADED))
_FAULTED_BIT = np.uint8(_FAULTED)
#: most SYNCs passed over to catch up after a stall (the watchdogs wait meanwhile).
_CATCH_UP = 3


class LoopTick(NamedTuple):
    """What one SYNC brought and what the loop will answer with (a named tuple: one per
    tick, ~2 us to build where a frozen dataclass took ~7)."""

    t: float
    """Time of this cycle's SYNC: the first SYNC's link time plus SYNC periods counted
    since (never an arrival time; simulated time on a lockstep emulator)."""
    cycle: int
    """Ticks since :meth:`ControlLoop.start` (1 for the first tick)."""
    measured_rad: FloatArray
    """Joint angles the loop used (held where a sample was invalid or stale)."""
    setpoint_rad: FloatArray
    """The setpoint the next commands were computed for."""
    tension_n: FloatArray
    """Next commands as differential cable tension (N); 0 where off."""
    current_a: FloatArray
    """Next commands as motor current (A): what goes on the wire at the next tick."""
    status: NDArray[np.uint8]
    """``AxisStatus`` bits per axis."""
    valid: BoolArray
    """Per axis: the AS5040 verdict of the sample used."""
    missing_boards: frozenset[int]
    """Boards whose feedback did not arrive for this SYNC."""
    board_faults: Mapping[int, frozenset[FaultBit]]
    """Latched fault bits of every board that has any (warnings included)."""
    late: bool
    """This tick's commands went out after the next law SYNC, or SYNCs were skipped."""
    words: NDArray[np.int64]
    """The raw AS5040 words of this cycle (held where a board was stale)."""
    latency_s: float | None
    """Link clock, this cycle's last feedback -> its commands sent."""
    measured_current_a: FloatArray
    """Motor currents the boards measured this cycle (A); NaN where none came."""
    dt_s: float = 0.0
    """The interval the law used: SYNC periods since the last tick, from the counter."""
    divider: int = 1
    """The law ran every ``divider``-th SYNC (``ControlLoop.pacing``)."""
    degradations: int = 0
    """Times the pacing policy halved the rate since the loop was built."""

    @property
    def safe(self) -> bool:
        """The module is in the safe state (every motor off)."""
        return bool(np.all(self.status & _OFF))


@dataclass
class LoopStats:
    """What the loop counted since it was built."""

    cycles: int = 0
    late: int = 0
    """Ticks whose commands missed their SYNC (or that skipped SYNCs)."""
    stale: int = 0
    """Board-cycles answered with a reused sample."""
    skipped_syncs: int = 0
    """SYNCs passed over beyond those the pacing divider intends."""
    board_faults: int = 0
    """Boards faulted by the loop (silent, FAULT state, rebooted, offline)."""
    safe_entries: int = 0
    latency: Histogram = field(default_factory=lambda: Histogram(1 << 16))
    """Link clock, last feedback -> commands sent (from the session)."""
    compute: Histogram = field(default_factory=lambda: Histogram(1 << 16))
    """Wall clock per tick: decode + control law + commands."""

    def as_dict(self) -> dict[str, object]:
        """Counters plus latency/compute summaries (microseconds)."""
        return {
            "cycles": self.cycles, "late": self.late, "stale": self.stale,
            "skipped_syncs": self.skipped_syncs, "board_faults": self.board_faults,
            "safe_entries": self.safe_entries,
            "latency": self.latency.summary(), "compute": self.compute.summary(),
        }


class ControlLoop:
    """The module's control loop, one :meth:`tick` per SYNC."""

    def __init__(self, session: ModuleSession, controller: AxisController, *,
                 max_stale_cycles: int = 3, pacing: Pacing | None = None,
                 degraded: DegradedAxes | None = None) -> None:
        if max_stale_cycles < 0:
            raise ValueError("max_stale_cycles must be >= 0")
        if controller.config.board_loop and not session.classic:
            raise ValueError("the board loop (ControllerConfig.board_loop) runs on classic CAN "
                             "only: its boards take references (CommandReference)")
        self.session = session
        self.controller = controller
        self.max_stale_cycles = max_stale_cycles
        cal = controller.cal
        n = cal.zero_offset_counts.shape[0]
        self.n_axes = n
        nodes = sorted(session.expected or session.nodes())
        if not nodes:
            raise BoardMissing(0, "no boards to control")
        per = {node: session.boards[node].axis_count if node in session.boards else None
               for node in nodes}
        k = next((c for c in per.values() if c), None) or session.axes_per_board or 4
        for node, count in per.items():
            if count not in (None, k):
                raise ValueError(f"board {node}: {count} axes, the others {k}")
            if node * k > n:
                raise ValueError(f"board {node} drives axes beyond the controller's {n}")
        self.nodes: list[int] = nodes
        self.axes_per_board = k
        self.arrays = FeedbackArrays(nodes, k, n, session.sync_period or 0.001)
        self._slices = self.arrays.slices
        self._node_tuple = tuple(nodes)
        self._axis_order = None if self.arrays.contiguous else np.concatenate(
            [np.arange(n)[sl] for sl in self._slices])
        #: module axes that some board drives (the others stay at 0 A, status OFF).
        self.driven = self.arrays.driven
        self._all_driven = bool(self.driven.all())
        self._off_of = {node: BoardCommand(node, (0.0,) * k, (AxisMode.OFF,) * k)
                        for node in nodes}
        # the same OFF commands of every board as arrays (framed whole, as the law's)
        every_axis = np.ones(k * len(nodes), dtype=bool)
        every_axis.setflags(write=False)  # (a framer keeps the modes of a read-only mask)
        self._off_block = CommandBlock(self._node_tuple, np.zeros(k * len(nodes)), every_axis,
                                       tuple(self._off_of.values()))
        self.stats = LoopStats()
        self.measured_rad = np.zeros(n)
        self.setpoint_rad = np.zeros(n)
        self.setpoint_vel = np.zeros(n)
        self.status = np.zeros(n, dtype=np.uint8)
        self._safe_status = np.full(n, _OFF, dtype=np.uint8)
        self._safe_status.setflags(write=False)  # every safe tick's (copied where changed)
        self.valid = np.zeros(n, dtype=bool)
        self.safe = True  # until started
        self.nonfinite_axes: NDArray[np.intp] = np.zeros(0, dtype=np.intp)
        """Axes whose computed current (or board-loop reference) was NaN or infinite (the
        loop went safe for them)."""
        self.faulted_boards: set[int] = set()
        self._pending: CommandBlock | list[BoardCommand] = self.safe_commands()
        self._unsent = False
        """``_pending`` replaced since the last send (an e-stop): the next tick sends it first."""
        self._zeros = np.zeros(n)
        self._lim = self._neg_lim = self._zeros  # the joint limit and its negation, cached
        self._fast = fastcopy.load()
        self._cycle = 0
        self._period = session.sync_period or 0.001
        # docs/control.md, "Jitter" and "Pacing": time from the SYNC counter, the law's rate
        self.pacing = pacing or Pacing()
        self.fault: str | None = None
        """Why the loop itself entered the safe state (seized motor, overrun), latched."""
        self._clock = SyncClock(self._period, 0.0)
        self._sync = 0
        self._restarted = True
        self.degraded = degraded
        """Degraded mode (None: off): failed joint encoders replaced by the motor's."""

    # ------------------------------------------------------------ commands
    def safe_commands(self) -> list[BoardCommand]:
        """Every motor off (still a valid command: it feeds the watchdogs)."""
        return self._off(self._sendable())

    def _safe_tick(self) -> CommandBlock | list[BoardCommand]:
        """The safe state's commands for a tick: :meth:`safe_commands`, as one block when
        every board takes commands."""
        if self.session.core.board_sets().operational.issuperset(self._node_tuple):
            return self._off_block
        return self.safe_commands()

    def _off(self, nodes: Iterable[int]) -> list[BoardCommand]:
        off = self._off_of  # made once (named tuples of tuples: immutable)
        return [off[node] for node in nodes]

    def _sendable(self) -> list[int]:
        """Boards that take commands now (OPERATIONAL in the session's view): a FAULT or
        PRE_OPERATIONAL board ignores them, and would see a gap in the sequence numbers."""
        operational = self.session.core.board_sets().operational
        return [n for n in self.nodes if n in operational]

    def _commands(self, current_a: FloatArray, off: BoolArray | None,
                  references: FloatArray | None = None) -> CommandBlock | list[BoardCommand]:
        """The law's currents (A), OFF axes and (classic CAN's board loop) references as
        this tick's commands: the arrays whole (a :class:`CommandBlock`) when every board
        takes commands, else per board."""
        if self._axis_order is not None:  # boards not 1..n in order: their axes gathered
            current_a = current_a[self._axis_order]
            off = None if off is None else off[self._axis_order]
            references = None if references is None else references[self._axis_order]
        block = CommandBlock(self._node_tuple, current_a, off, None, references)  # (by position)
        operational = self.session.core.board_sets().operational
        if operational.issuperset(self._node_tuple):
            return block
        return [c for c in block.commands() if c.node in operational]

    # ------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        """NMT start, first feedback, bumpless: setpoint := measured; computes the first
        commands (sent by the first :meth:`tick`). Raises BoardMissing if a board does not
        answer within a few cycles."""
        session = self.session
        ctrl = self.controller
        delay = ctrl.delay
        if delay is not None or ctrl.config.board_loop:
            # the link both ways, which no tick sees (control.delay; the board loop's lead)
            link, trips = session.link, []
            try:
                for _ in range(3):
                    t0 = link.now()
                    await session.read_param(self.nodes[0], "watchdog_timeout_ms",
                                             timeout=0.05)
                    trips.append(link.now() - t0)
                ctrl.round_trip_s = sorted(trips)[1]
                if delay is not None:
                    delay.round_trip_s = ctrl.round_trip_s
            except FOError:  # a silent board: the start below names it
                pass
        if self.controller.config.board_loop:
            await self._write_board_loop()
        await session.start(self.nodes, feed=self._off(self.nodes))  # fed till confirmed
        self.controller.reset()
        self.arrays.reset()
        self.faulted_boards.clear()
        self._cycle = 0
        result = await session.cycle()  # watchdog runs: no commands yet, it allows 50 ms
        for _ in range(self.max_stale_cycles + 2):
            if not result.missing:
                break
            result = await session.cycle(self.safe_commands())
        if result.missing:
            node = min(result.missing)
            raise BoardMissing(node, "no feedback after NMT start")
        self._period = session.sync_period or self._period
        self.arrays.period = self._period
        self._clock = SyncClock(self._period, result.t_sync)
        self._sync, self._restarted = result.sync, True
        self._decode(result)
        q = counts_to_rad(self.arrays.counts(), self.controller.cal)
        self.measured_rad = np.where(self.valid, q, 0.0)
        self.setpoint_rad = self.measured_rad.copy()
        self.setpoint_vel = self._zeros
        self.safe = False
        self._compute(result, None, self._period)
        await self._send()

    async def _write_board_loop(self) -> None:
        """Classic CAN's board loop: its gains and clamp to every axis (``control.board_loop``),
        the boards one after the other, all at once across boards."""
        values = {name: v.tolist() for name, v in self.controller.board_parameters().items()}
        k = self.axes_per_board

        async def write(node: int) -> None:
            for axis in range(k):
                for name, v in values.items():
                    await self.session.write_param(node, name, v[(node - 1) * k + axis], axis)

        await asyncio.gather(*(write(node) for node in self.nodes))

    async def tick(self, setpoint_rad: FloatArray | None = None,
                   setpoint_vel: FloatArray | None = None,
                   setpoint_acc: FloatArray | None = None) -> LoopTick:
        """One law SYNC: await its feedback, compute the commands and send them at once.
        ``setpoint_rad`` None holds the current setpoint (at rest); a setpoint without
        ``setpoint_vel`` is taken as at rest (feed a trajectory generator's velocity for
        the feed-forward). Setpoints are clamped to the joint range. This is the loop's
        one target input (the daemon's player, a stream or a render mode feed it)."""
        if setpoint_rad is not None:
            lim = self.controller.cal.joint_limit_rad
            if lim is not self._lim:
                self._lim, self._neg_lim = lim, -lim
            fast = self._fast  # (numpy's two calls in one, the same bits: fastcopy.clamp)
            clamped = None if fast is None else fast.clamp(setpoint_rad, self._neg_lim, lim)
            self.setpoint_rad = np.minimum(np.maximum(setpoint_rad, self._neg_lim), lim) \
                if clamped is None else clamped
            self.setpoint_vel = self._zeros if setpoint_vel is None else np.asarray(
                setpoint_vel, dtype=np.float64)
        elif setpoint_vel is None:
            self.setpoint_vel = self._zeros
        session = self.session
        if self._unsent:  # an e-stop since the last send: OFF on the wire now
            await self._send(sync=False)
        divider = self.pacing.divider
        result, periods = await self._next_law_sync(divider)
        t = self._clock.advance(periods, result.t_sync)
        dt = self._clock.period_s * periods
        self._cycle += 1
        current, tension = self._compute(result, setpoint_acc, dt)
        link = session.link  # (its stats: session.stats, without the property's call)
        late_before = link.stats.late_commands
        latency = await self._send()
        sent = link.now()  # (the commands went out just now)
        # late: past this rate's budget (at half rate the SYNC in between is not a miss)
        late = (periods > divider or sent - t > divider * self._clock.period_s
                or (divider == 1 and link.stats.late_commands > late_before))
        stats = self.stats
        stats.cycles += 1
        if late:
            stats.late += 1
        stats.skipped_syncs += max(periods - divider, 0)
        if latency is not None:
            stats.latency.add(latency)
        if not self._restarted:  # the first tick after a (re)start spans the NMT exchange
            self.pacing.observe(late, dt)
            # docs/control.md, "Transport delay": SYNC arrival -> commands sent
            self.controller.observe_delay(sent - result.t_sync)
        self._restarted = False
        # every field, in order, straight into the tuple: the named tuple's Python
        # ``__new__`` costs ~2.8 k instructions more (callgrind)
        return tuple.__new__(LoopTick, (
            t, self._cycle, self.measured_rad, self.setpoint_rad, tension, current,
            self.status, self.valid, result.missing, result.faults, late,
            self.arrays.words.copy(), latency, self.arrays.currents_of(result), dt, divider,
            self.pacing.degradations))

    async def _send(self, *, sync: bool = True) -> float | None:
        """The commands computed last (or the safe ones) to the boards that take them now;
        the latency from the last feedback (None: none)."""
        operational = self.session.core.board_sets().operational
        pending = self._pending
        if isinstance(pending, CommandBlock):
            if operational.issuperset(pending.nodes):
                self._unsent = False
                return await self.session.send_commands(pending, sync=sync)
            pending = pending.commands()
        pending = [c for c in pending if c.node in operational]
        self._unsent = False
        return await self.session.send_commands(pending, sync=sync)

    async def _next_law_sync(self, divider: int) -> tuple[CycleResult, int]:
        """Wait for the SYNC ``divider`` periods on (or later, if late: a sample older
        than a period is passed over for the next one, so commands are never computed
        from stale feedback); board events of the SYNCs passed over are merged into its
        result. Returns it and the SYNC periods since the last tick (from the counter)."""
        session, clock = self.session, self._clock
        result = await session.next_feedback()
        while True:
            periods = (result.sync - self._sync - 1) % 256 + 1
            if result.rebooted or result.offline or periods >= divider + _CATCH_UP or (
                    periods >= divider and session.link.now() - clock.now
                    - periods * clock.period_s <= clock.period_s):
                break  # else behind (a stall): catch up, a few SYNCs at most
            nxt = await session.next_feedback()
            result = nxt._replace(rebooted=result.rebooted | nxt.rebooted,
                                  late=result.late | nxt.late)
        periods = (result.sync - self._sync - 1) % 256 + 1
        self._sync = result.sync
        return result, periods

    def enter_safe(self) -> None:
        """Every motor off from the very next send (e-stop): replaces the computed commands.
        Latched until :meth:`clear_faults`."""
        self.safe = True
        self._pending = self.safe_commands()
        self._unsent = True

    async def stop(self) -> None:
        """Motors off on the wire, then NMT stop (boards that still answer)."""
        session = self.session
        self.enter_safe()
        await self._send(sync=False)
        alive = [n for n in self.nodes if n in session.boards and session.boards[n].usable
                 and n not in self.faulted_boards]
        if alive:
            await session.stop(alive)

    async def clear_faults(self) -> None:
        """Leave the safe state: clear the boards' latched faults (NMT CLEAR_FAULT), start
        the boards that are not OPERATIONAL, clear the axes' faults and restart bumplessly
        (setpoint := measured). The next tick computes and sends the commands."""
        session = self.session
        nodes = [n for n in self.nodes if n in session.boards and session.boards[n].usable]
        faulty = [n for n in nodes if session.boards[n].fault_word
                  or session.boards[n].state is BoardState.FAULT]
        if faulty:
            await session.clear_faults(faulty, feed=self._off(nodes))
        idle = [n for n in nodes if session.boards[n].state is not BoardState.OPERATIONAL]
        if idle:  # the others run meanwhile: every board is fed until the idle ones confirm
            await session.start(idle, feed=self._off(nodes))
        self.controller.clear_faults()
        self.controller.reset()
        if self.degraded is not None:
            self.degraded.clear()
        self.pacing.reset()
        self.fault = None
        self._restarted = True
        self.faulted_boards.clear()
        self.arrays.reset()
        self.setpoint_rad = self.measured_rad.copy()
        self.setpoint_vel = self._zeros
        self.safe = False

    # ------------------------------------------------------------ the cycle
    def _decode(self, result: CycleResult) -> None:
        """This cycle's words and motor counts into the loop's arrays (stale boards: kept)."""
        self.arrays.take(result)
        self.valid = self.arrays.valid

    def _board_check(self, result: CycleResult) -> None:
        """Fault the boards that cannot be driven; any faulted board: the safe state."""
        boards, stale = self.session.boards, self.arrays.stale
        for i, node in enumerate(self.nodes):
            if node in self.faulted_boards:
                continue
            verdict = board_health(result, boards.get(node), node, stale=stale[i],
                                   max_stale=self.max_stale_cycles)
            if verdict.stops:
                self.faulted_boards.add(node)
                self.stats.board_faults += 1
        if self.faulted_boards and not self.safe:
            self.safe = True
            self.stats.safe_entries += 1

    def _compute(self, result: CycleResult, setpoint_acc: FloatArray | None, dt: float
                 ) -> tuple[FloatArray, FloatArray]:
        """Decode ``result``, run the law (or hold the safe state), set the commands to
        send; returns the commanded currents (A) and tensions (N)."""
        t0 = time.perf_counter_ns()
        if self._cycle:
            self._decode(result)
        arrays = self.arrays
        n_stale = len(arrays.stale) - arrays.stale.count(0)
        if n_stale or result.rebooted or result.offline or result.faults:
            self.stats.stale += n_stale
            self._board_check(result)
        ctrl = self.controller
        counts: NDArray[np.int64] | FloatArray = arrays.counts()
        if self.safe:
            angle = ctrl.angle_of(counts)  # (a new array: the held angles need no copy)
            valid = self.valid
            self.measured_rad = angle if count_nonzero(valid) == valid.size else np.where(
                valid, angle, self.measured_rad)
            status = self._safe_status
            current = tension = self._zeros
            self._pending = self._safe_tick()
        else:
            motor: NDArray[np.int64] | FloatArray | None = None
            if arrays.have_motor:
                motor = arrays.motor
                if not arrays.motor_all_fresh:  # extrapolate at the last rate
                    motor = motor + arrays.motor_rate * arrays.motor_age
            valid = self.valid
            if self.degraded is not None and motor is not None:  # the measurement, substituted
                if result.rebooted:
                    self.degraded.forget(result.rebooted, self.axes_per_board)
                counts, valid = self.degraded.substitute(counts, valid, motor)
            out = ctrl.update(counts, valid, motor, self.setpoint_rad, self.setpoint_vel,
                              dt, setpoint_acc)
            self.measured_rad = out.angle_rad
            status, current, tension = out.status, out.current_a, out.tension_n
            if self.degraded is not None and self.degraded.any_degraded:
                status = status | self.degraded.degraded * _DEGRADED
            off = None
            if count_nonzero(ctrl.gate.faulted):
                off = ctrl.gate.faulted
            refs = out.reference_counts  # the board loop's: a NaN there too (an OFF axis's)
            fast = self._fast
            if refs is None and fast is not None and fast.finite(current):
                finite = None  # every current finite (fastcopy.finite: True only then)
            else:  # numpy's verdict
                finite = np.isfinite(current)
                if refs is not None:
                    finite &= np.isfinite(refs)
                if count_nonzero(finite) == current.size:
                    finite = None
            if finite is None:
                self._pending = self._commands(current, off, refs)
            else:  # a NaN/inf never reaches the wire: motors off, latched like an e-stop
                self.nonfinite_axes = np.flatnonzero(~finite)
                self.enter_safe()
                self.stats.safe_entries += 1
                current = tension = self._zeros
            reason = self.pacing.fault or self._stuck_reason(out.tension_n)
            if reason is not None:  # the loop's own faults: every motor off, latched
                self.fault = reason
                self.enter_safe()
                self.stats.safe_entries += 1
        if not self._all_driven:
            status = np.where(self.driven, status, _OFF).astype(np.uint8)
        if self.faulted_boards:
            status = status.copy()
            for node, sl in zip(self.nodes, self._slices, strict=True):
                if node in self.faulted_boards:
                    status[sl] |= _FAULTED_BIT
        if n_stale:
            status = status.copy()
            for i, sl in enumerate(self._slices):
                if arrays.stale[i]:
                    status[sl] |= np.uint8(_STALE)
        self.status = status
        self.stats.compute.add((time.perf_counter_ns() - t0) * 1e-9)
        return current, tension

    def _stuck_reason(self, tension_n: FloatArray) -> str | None:
        """The first axis the controller found seized, as one line (None: none)."""
        stuck = self.controller.stuck.stuck
        if not count_nonzero(stuck):
            return None
        axis = int(np.flatnonzero(stuck)[0])
        k = self.axes_per_board
        err = float(self.setpoint_rad[axis] - self.measured_rad[axis]) * 180.0 / np.pi
        return (f"axis {axis} (board {axis // k + 1} axis {axis % k}): motor stuck: it does"
                f" not follow its command (joint error {err:+.1f} deg)")


__all__ = ["ControlLoop", "LoopStats", "LoopTick"]
