"""The shape player: table entries and surfaces -> joint setpoints, one sample per cycle (pure).

How it works: a :class:`ShapeIndex` holds the playable entries of a loaded
table (converged, and inside the joint limits: every entry is run through
:func:`~fo_firmware_host.daemon.api.check_joint_targets` once, at load) and
resolves a request's target to 24 joint angles: by name, by index, as raw
angles, or as a wanted *surface* between the entries of a parameter grid
(linear in the grid parameter for spheres and cylinders, bilinear in (A, B)
for paraboloids; the nearest entry is kept as the seed of an online warm
re-solve, see :class:`Target.seed`). :class:`ShapePlayer` turns targets into
setpoints over time with one :class:`~fo_firmware_host.control.trajectory.SyncTrapezoid`
(all axes arrive together, within the per-axis velocity and acceleration
limits, re-targetable mid-motion from the current position *and* velocity):

* ``goto``: one move; a requested duration longer than the limits need is
  honoured by slowing the whole profile down in time (velocity scaled by
  ``s``, acceleration by ``s**2``, so it stays inside the limits); a shorter
  one is stretched to the limits and the reply says so.
* ``play``: a sequence of moves with a dwell at each target, optionally
  looping.
* ``stream``: each new target re-targets the trapezoid from where the
  setpoint is now; when no target arrived for ``stream_idle_s`` the stream
  ends and the display holds the last target (the setpoint finishes the move
  it was on, which is inside the limits, and stays there).
* ``stop``: the setpoint comes to rest at the acceleration limit and holds.

Time is an argument (the loop's clock: simulated time on a lockstep
emulator), so the player is deterministic and unit-testable.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.control.trajectory import SyncTrapezoid
from fo_firmware_host.daemon.api import (
    ApiError,
    ErrorCode,
    RequestId,
    RequestLimits,
    SurfaceTarget,
    check_joint_targets,
)
from fo_firmware_host.kinematics.solution import IKSolution
from fo_firmware_host.table_spec import ShapeSpec
from fo_firmware_host.tables import Table

FloatArray = NDArray[np.float64]

STREAM_IDLE_S = 0.5
"""A stream with no new target for this long ends; the display holds its last target."""


@dataclass(frozen=True)
class Target:
    """Where a motion goes: 24 joint angles and, when known, the shape they render."""

    angles: FloatArray
    label: str
    shape: ShapeSpec | None = None
    """The wanted surface (None for raw angles)."""
    solution: IKSolution | None = None
    """The solver's predicted pose for ``angles`` (a table entry; None when interpolated)."""
    entry: int | None = None
    seed: IKSolution | None = None
    """Nearest table entry's solution: the warm start of an online re-solve (surfaces)."""
    note: str = ""

    @property
    def yaw(self) -> float:
        sol = self.solution or self.seed
        return float(sol.yaw) if sol is not None else 0.0

    def describe(self) -> dict[str, Any]:
        out: dict[str, Any] = {"target": self.label}
        if self.entry is not None:
            out["entry"] = self.entry
        if self.shape is not None:
            out["surface"] = {"kind": self.shape.kind, **self.shape.param_dict}
        if self.note:
            out["note"] = self.note
        if self.solution is not None:
            out["predicted_dm_mm"] = self.solution.dm_mm
            out["predicted_am_deg"] = self.solution.am_deg
        return out


@dataclass
class Refused:
    """A table entry the daemon will not play, and why."""

    index: int
    name: str
    reason: str


class ShapeIndex:
    """The playable entries of one table, by name, index and grid parameters."""

    def __init__(self, table: Table, limits: RequestLimits, name: str = "") -> None:
        self.table = table
        self.name = name
        self.limits = limits
        self.refused: list[Refused] = []
        self.playable: dict[int, FloatArray] = {}
        for i, entry in enumerate(table.entries):
            if not entry.ok:
                self.refused.append(Refused(i, entry.name,
                                            f"solver did not converge ({entry.solution.status})"))
                continue
            try:
                q = check_joint_targets(entry.solution.actuated, limits, what=entry.name)
            except ApiError as exc:
                self.refused.append(Refused(i, entry.name, exc.message))
                continue
            self.playable[i] = np.array(q)

    def __len__(self) -> int:
        return len(self.table)

    def summary(self) -> dict[str, Any]:
        return {"table": self.name, "entries": len(self.table), "playable": len(self.playable),
                "refused": [{"entry": r.index, "name": r.name, "reason": r.reason}
                            for r in self.refused],
                "names": self.table.names()}

    def _entry_target(self, index: int, rid: RequestId) -> Target:
        if not 0 <= index < len(self.table):
            raise ApiError(ErrorCode.NOT_FOUND,
                           f"no entry {index} (table {self.name} has {len(self.table)})", rid)
        entry = self.table.entries[index]
        q = self.playable.get(index)
        if q is None:
            why = next(r.reason for r in self.refused if r.index == index)
            raise ApiError(ErrorCode.BAD_STATE, f"entry {index} ({entry.name}) is refused: {why}",
                           rid)
        return Target(q.copy(), entry.name, entry.shape, entry.solution, index)

    def by_name(self, name: str, rid: RequestId = None) -> Target:
        try:
            entry = self.table[name]
        except KeyError:
            raise ApiError(ErrorCode.NOT_FOUND,
                           f"no shape {name!r} in table {self.name}", rid) from None
        return self._entry_target(self.table.entries.index(entry), rid)

    def by_index(self, index: int, rid: RequestId = None) -> Target:
        return self._entry_target(index, rid)

    def by_surface(self, surface: SurfaceTarget, rid: RequestId = None) -> Target:
        """The grid entry at ``surface``, or an interpolation between its neighbours."""
        want = surface.as_dict()
        cands = [(i, self.table.entries[i]) for i in self.playable
                 if self.table.entries[i].shape.kind == surface.kind]
        if not cands:
            raise ApiError(ErrorCode.NOT_FOUND,
                           f"table {self.name} has no playable {surface.kind} entries", rid)
        # the weight group (ko, kp) with the most entries of this kind
        groups: dict[tuple[float, float], list[tuple[int, Any]]] = {}
        for i, e in cands:
            groups.setdefault((e.shape.ko, e.shape.kp), []).append((i, e))
        (ko, kp), group = max(groups.items(), key=lambda kv: len(kv[1]))
        spec = ShapeSpec.make(surface.kind, ko, kp, "", **want)
        names = list(want)
        pts = np.array([[e.shape.param_dict[k] for k in names] for _, e in group])
        x = np.array([want[k] for k in names])
        exact = np.flatnonzero(np.all(np.isclose(pts, x, rtol=1e-9, atol=1e-9), axis=1))
        if exact.size:
            i = group[int(exact[0])][0]
            t = self._entry_target(i, rid)
            return Target(t.angles, t.label, t.shape, t.solution, i, note="grid entry")
        nearest = group[int(np.argmin(np.linalg.norm(pts - x, axis=1)))]
        if len(names) == 1:
            q, note = self._interp_1d(group, pts[:, 0], float(x[0]), rid)
        else:
            q, note = self._interp_2d(group, pts, x, rid)
        q = np.array(check_joint_targets(q, self.limits, rid, "interpolated angles"))
        label = f"{surface.kind}(" + ", ".join(f"{k}={want[k]:g}" for k in names) + ")"
        return Target(q, label, spec, None, None, seed=nearest[1].solution, note=note)

    def _interp_1d(self, group: list[tuple[int, Any]], p: FloatArray, x: float,
                   rid: RequestId) -> tuple[FloatArray, str]:
        order = np.argsort(p)
        ps = p[order]
        if not ps[0] <= x <= ps[-1]:
            raise ApiError(ErrorCode.NOT_FOUND,
                           f"{x:g} outside the table's grid [{ps[0]:g}, {ps[-1]:g}]", rid)
        k = int(np.searchsorted(ps, x))
        lo, hi = order[k - 1], order[k]
        w = (x - p[lo]) / (p[hi] - p[lo])
        qa = self.playable[group[lo][0]]
        qb = self.playable[group[hi][0]]
        return (1 - w) * qa + w * qb, (f"interpolated between {group[lo][1].name} and "
                                       f"{group[hi][1].name} (w={w:.3f})")

    def _interp_2d(self, group: list[tuple[int, Any]], pts: FloatArray, x: FloatArray,
                   rid: RequestId) -> tuple[FloatArray, str]:
        xs, ys = np.unique(pts[:, 0]), np.unique(pts[:, 1])
        if not (xs[0] <= x[0] <= xs[-1] and ys[0] <= x[1] <= ys[-1]) or len(xs) < 2 or \
                len(ys) < 2:
            raise ApiError(ErrorCode.NOT_FOUND,
                           f"({x[0]:g}, {x[1]:g}) is not inside the table's grid", rid)
        i = min(max(int(np.searchsorted(xs, x[0])), 1), len(xs) - 1)
        j = min(max(int(np.searchsorted(ys, x[1])), 1), len(ys) - 1)
        corners = {}
        for a in (xs[i - 1], xs[i]):
            for b in (ys[j - 1], ys[j]):
                hit = np.flatnonzero(np.all(np.isclose(pts, [a, b]), axis=1))
                if not hit.size:
                    raise ApiError(ErrorCode.NOT_FOUND,
                                   f"the grid has no entry at ({a:g}, {b:g}) to interpolate "
                                   f"({x[0]:g}, {x[1]:g})", rid)
                corners[(a, b)] = self.playable[group[int(hit[0])][0]]
        u = (x[0] - xs[i - 1]) / (xs[i] - xs[i - 1])
        v = (x[1] - ys[j - 1]) / (ys[j] - ys[j - 1])
        q = ((1 - u) * (1 - v) * corners[(xs[i - 1], ys[j - 1])]
             + u * (1 - v) * corners[(xs[i], ys[j - 1])]
             + (1 - u) * v * corners[(xs[i - 1], ys[j])]
             + u * v * corners[(xs[i], ys[j])])
        return q, f"bilinear in the grid cell ({xs[i - 1]:g}..{xs[i]:g}, {ys[j - 1]:g}..{ys[j]:g})"


@dataclass
class Motion:
    """What the player is doing (``kind``: hold, goto, play, stream)."""

    kind: str = "hold"
    target: Target | None = None
    started: float = 0.0
    duration: float = 0.0
    scale: float = 1.0
    """Time scale of the profile (< 1 when a longer duration than the limits need was asked)."""
    sequence: list[Target] = field(default_factory=list)
    index: int = 0
    dwell_s: float = 0.0
    dwell_until: float | None = None
    loop: bool = False
    seq_duration: float | None = None
    last_stream: float = 0.0
    serial: int = 0
    """Bumped by every new motion (so late results of a background re-solve are dropped)."""


class ShapePlayer:
    """Targets -> per-cycle setpoints (position, velocity, acceleration) for all axes."""

    def __init__(self, vmax: float | FloatArray, amax: float | FloatArray,
                 limit: FloatArray, stream_idle_s: float = STREAM_IDLE_S) -> None:
        self.vmax, self.amax = vmax, amax
        self.limit = np.asarray(limit, dtype=np.float64)
        self.n = self.limit.shape[0]
        self.stream_idle_s = stream_idle_s
        self.trap = SyncTrapezoid(vmax, amax, np.zeros(self.n), self.limit)
        self.motion = Motion()
        self._serial = 0

    # ------------------------------------------------------------ commands
    def reset(self, position: FloatArray, now: float) -> None:
        """Hold ``position`` (bumpless enable: the measured pose)."""
        p = np.clip(np.asarray(position, dtype=np.float64), -self.limit, self.limit)
        self.trap = SyncTrapezoid(self.vmax, self.amax, p, self.limit)
        self.trap.t0 = now
        self._new("hold", None, now)

    def _new(self, kind: str, target: Target | None, now: float) -> Motion:
        self._serial += 1
        self.motion = Motion(kind=kind, target=target, started=now, serial=self._serial)
        return self.motion

    def _move(self, target: Target, now: float, duration: float | None) -> tuple[float, float]:
        """Start a move; return (planned duration, time scale)."""
        t_min = self.trap.move_to(target.angles, now)
        if duration is not None and duration > t_min and t_min > 0:
            return duration, t_min / duration
        return t_min, 1.0

    def goto(self, target: Target, now: float, duration: float | None = None) -> dict[str, Any]:
        """Move to ``target``; the reply's ``duration_s`` (and ``stretched`` if the limits
        needed longer than asked)."""
        m = self._new("goto", target, now)
        m.duration, m.scale = self._move(target, now, duration)
        out = {**target.describe(), "duration_s": m.duration}
        if duration is not None and m.duration > duration + 1e-9:
            out["stretched_from_s"] = duration
        return out

    def retarget(self, serial: int, target: Target, now: float) -> bool:
        """Replace the running goto's target (online correction); False if the motion moved on."""
        m = self.motion
        if m.serial != serial or m.kind != "goto":
            return False
        m.target = target
        t_min = self.trap.move_to(target.angles, now)
        m.started, m.duration, m.scale = now, t_min, 1.0
        return True

    def play(self, targets: Sequence[Target], now: float, dwell_s: float,
             duration: float | None, loop: bool) -> dict[str, Any]:
        m = self._new("play", targets[0], now)
        m.sequence, m.index, m.dwell_s, m.loop, m.seq_duration = list(targets), 0, dwell_s, loop, \
            duration
        m.duration, m.scale = self._move(targets[0], now, duration)
        return {"shapes": [t.label for t in targets], "dwell_s": dwell_s, "loop": loop,
                "first_duration_s": m.duration}

    def stream(self, target: Target, now: float) -> dict[str, Any]:
        m = self.motion
        if m.kind != "stream":
            m = self._new("stream", target, now)
        m.target = target
        m.last_stream = now
        m.started = now
        m.duration = self.trap.move_to(target.angles, now)
        m.scale = 1.0
        return {"duration_s": m.duration, "stream_idle_s": self.stream_idle_s}

    def stop(self, now: float) -> None:
        """Come to rest at the acceleration limit and hold there."""
        p, v, _ = self.sample(now)
        amax = np.broadcast_to(np.asarray(self.amax, dtype=np.float64), p.shape)
        stop_at = p + v * np.abs(v) / (2.0 * amax)
        self.trap.move_to(np.clip(stop_at, -self.limit, self.limit), now)
        self._new("hold", None, now)

    # ------------------------------------------------------------ per cycle
    def _profile_time(self, now: float) -> float:
        m = self.motion
        if m.scale == 1.0:
            return now
        return self.trap.t0 + (now - self.trap.t0) * m.scale

    def moving(self, now: float) -> bool:
        """The setpoint is still changing."""
        return not self.trap.done(self._profile_time(now))

    def active(self, now: float) -> bool:
        """A goto, play or stream is running (motion ownership applies)."""
        m = self.motion
        if m.kind == "hold":
            return False
        if m.kind == "stream":
            return now - m.last_stream <= self.stream_idle_s
        if m.kind == "goto":
            return self.moving(now)
        return True  # play: until its sequence ends (the sample advances it)

    def sample(self, now: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """This cycle's setpoint (rad, rad/s, rad/s^2); advances a play sequence."""
        p, v, a = self.sample_block(now)
        return p, v, a

    def sample_block(self, now: float) -> FloatArray:
        """:meth:`sample` as the rows of one new (3, n) array."""
        m = self.motion
        if m.kind == "stream" and now - m.last_stream > self.stream_idle_s:
            m.kind = "hold"  # the stream ended: finish the move and hold its target
        elif m.kind == "goto" and not self.moving(now):
            m.kind = "hold"
        elif m.kind == "play" and not self.moving(now):
            if m.dwell_until is None:
                m.dwell_until = now + m.dwell_s
            elif now >= m.dwell_until:
                m.dwell_until = None
                m.index += 1
                if m.index >= len(m.sequence):
                    if m.loop:
                        m.index = 0
                    else:
                        m.kind = "hold"
                if m.kind == "play":
                    m.target = m.sequence[m.index]
                    m.started = now
                    m.duration, m.scale = self._move(m.target, now, m.seq_duration)
        block = self.trap.sample_block(self._profile_time(now))
        s = self.motion.scale
        if s != 1.0:
            block[1] *= s
            block[2] *= s * s
        return block

    def describe(self, now: float) -> dict[str, Any]:
        m = self.motion
        out: dict[str, Any] = {"kind": m.kind, "active": self.active(now),
                               "moving": self.moving(now)}
        if m.target is not None:
            out.update(m.target.describe())
        if m.kind in ("goto", "play", "stream"):
            out["elapsed_s"] = max(0.0, now - m.started)
            out["duration_s"] = m.duration
        if m.kind == "play":
            out["index"] = m.index
            out["of"] = len(m.sequence)
            out["dwell"] = m.dwell_until is not None
        return out


def finite_or_hold(p: FloatArray, hold: FloatArray) -> FloatArray:
    """``p`` where finite, else ``hold`` (a last line: no NaN ever reaches a motor)."""
    return np.where(np.isfinite(p), p, hold)


def max_abs(x: FloatArray) -> float:
    return float(np.max(np.abs(x))) if x.size else 0.0


__all__ = [
    "STREAM_IDLE_S",
    "Motion",
    "Refused",
    "ShapeIndex",
    "ShapePlayer",
    "Target",
    "finite_or_hold",
]
