"""Live shape: the FO's real pose from the measured joint angles, and its error (pure numerics).

How it works: the 24 measured actuated angles (AS5040, 0.35 deg per count)
almost never close the four kinematic loops exactly (the closure is close to
singular in its in-plane stretch: a 0.5 mrad change of one angle already
leaves the closure manifold, so ``fk.forward`` with the measured angles fails).
So the pose is the *closed* pose nearest to the measurement:
``fk.close`` (minimum-norm Gauss-Newton over all 48 joints) starting from the
measured alpha/beta and the target's predicted pose (a table entry), else the
previous measurement's passive joints. ``closure_shift_deg`` says how far the actuated angles had to
move to close (a few tenths of a degree is quantisation; more is a sensor or
calibration problem). From the closed pose:

* ``dm_mm``, ``am_deg``: the paper's eq. 9/10 errors of nodes 2..9 against the
  wanted surface, at the target's base yaw (``ik.evaluate``);
* ``node_err_mm``, ``normal_err_deg``: deviation of every node's surface point
  and normal from the solver's predicted pose (the rendered-accuracy figure),
  when the target is a table entry.

The daemon runs :func:`measure` in a worker thread at a lower rate than the
loop (``shape_hz``); it costs ~1-3 ms.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fo_firmware_host.daemon.player import Target
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY, flat_pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ShapeReport:
    """One live-shape measurement."""

    t: float
    """Loop time of the measured angles."""
    ok: bool
    error: str
    nodes: FloatArray
    """(9, 3) node surface points, base frame, m."""
    normals: FloatArray
    q: FloatArray
    """(4, 12) closed joint array (alpha, beta, tau, l)."""
    dm_mm: float | None
    am_deg: float | None
    node_err_mm: float | None
    normal_err_deg: float | None
    closure_shift_deg: float
    compute_ms: float
    target: str

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "t": self.t, "ok": self.ok, "target": self.target,
            "dm_mm": self.dm_mm, "am_deg": self.am_deg,
            "node_err_mm": self.node_err_mm, "normal_err_deg": self.normal_err_deg,
            "closure_shift_deg": self.closure_shift_deg, "compute_ms": self.compute_ms,
        }
        if self.error:
            out["error"] = self.error
        if self.ok:
            out["nodes_mm"] = np.round(self.nodes * 1e3, 4).tolist()
            out["joints"] = self.q.tolist()
        return out


def _angle_deg(u: FloatArray, v: FloatArray) -> FloatArray:
    c = np.linalg.norm(np.cross(u, v), axis=-1)
    return np.degrees(np.arctan2(c, np.sum(u * v, axis=-1)))


def measure(t: float, measured: FloatArray, target: Target | None,
            warm: FloatArray | None) -> ShapeReport:
    """The closed pose nearest to ``measured`` (24 rad, axis order) and its errors."""
    from fo_firmware_host.kinematics import fk, ik
    from fo_firmware_host.kinematics.mesh import FO9

    t0 = time.perf_counter()
    n = FO9.n_links
    if target is not None and target.solution is not None:
        # from the predicted pose, every time: chaining from the previous closed pose
        # can drift along the near-singular stretch direction (measured: up to 2.7 deg)
        s = target.solution
        q = np.stack([s.alpha, s.beta, s.tau, s.l])
    elif warm is not None:
        q = np.array(warm, dtype=np.float64).reshape(4, n)
    elif target is not None and target.seed is not None:
        s = target.seed
        q = np.stack([s.alpha, s.beta, s.tau, s.l])
    else:
        q = np.asarray(flat_pose(n, DEFAULT_GEOMETRY), dtype=np.float64).reshape(4, n).copy()
    m = np.asarray(measured, dtype=np.float64)
    q[0], q[1] = m[0::2], m[1::2]
    label = target.label if target is not None else ""
    nan3 = np.full((9, 3), np.nan)
    try:
        qc = fk.close(q)
    except fk.FKError as exc:
        return ShapeReport(t, False, str(exc), nan3, nan3, q, None, None, None, None,
                           float("nan"), (time.perf_counter() - t0) * 1e3, label)
    pose = fk.pose_of(qc)
    shift = float(np.degrees(np.max(np.abs(fk.actuated_of(qc) - m))))
    dm = am = node_err = normal_err = None
    if target is not None and target.shape is not None:
        spec = target.shape
        ev = ik.evaluate(qc, target.yaw, spec.surface(), spec.ko, spec.kp, FO9, DEFAULT_GEOMETRY)
        dm = float(np.max(np.abs(ev.d)) * 1e3)
        am = float(np.degrees(np.max(np.abs(ev.a))))
    if target is not None and target.solution is not None:
        sol = target.solution
        node_err = float(np.max(np.linalg.norm(pose.nodes - sol.nodes, axis=1)) * 1e3)
        normal_err = float(np.max(_angle_deg(pose.normals, sol.normals)))
    return ShapeReport(t, True, "", pose.nodes, pose.normals, qc, dm, am, node_err, normal_err,
                       shift, (time.perf_counter() - t0) * 1e3, label)


def warm_up() -> None:
    """Load the kinematics functions once (the first call compiles or loads them)."""
    from fo_firmware_host.kinematics import fk

    n = 12
    q = np.asarray(flat_pose(n, DEFAULT_GEOMETRY), dtype=np.float64).reshape(4, n).copy()
    q[0] += 0.01
    with contextlib.suppress(fk.FKError):
        fk.pose_of(fk.close(q))


class SettleTracker:
    """Time from a goto to the pose settling inside a tolerance of the predicted pose.

    Settled: ``hold`` consecutive live-shape samples inside the tolerance; the
    settle time is that of the first sample of the run (from the request).
    """

    def __init__(self, node_tol_mm: float = 1.0, normal_tol_deg: float = 1.0,
                 hold: int = 5) -> None:
        self.node_tol_mm = node_tol_mm
        self.normal_tol_deg = normal_tol_deg
        self.hold = hold
        self.t_request: float | None = None
        self.serial = -1
        self.run_start: float | None = None
        self.run = 0
        self.settle_s: float | None = None

    def start(self, t: float, serial: int) -> None:
        self.t_request, self.serial = t, serial
        self.run_start, self.run, self.settle_s = None, 0, None

    def update(self, report: ShapeReport, serial: int) -> None:
        if self.t_request is None or serial != self.serial or self.settle_s is not None:
            return
        inside = (report.ok and report.node_err_mm is not None
                  and report.normal_err_deg is not None
                  and report.node_err_mm <= self.node_tol_mm
                  and report.normal_err_deg <= self.normal_tol_deg)
        if not inside:
            self.run_start, self.run = None, 0
            return
        if self.run_start is None:
            self.run_start = report.t
        self.run += 1
        if self.run >= self.hold:
            self.settle_s = max(0.0, self.run_start - self.t_request)

    def as_dict(self) -> dict[str, Any]:
        return {"settle_s": self.settle_s, "settled": self.settle_s is not None,
                "node_tol_mm": self.node_tol_mm, "normal_tol_deg": self.normal_tol_deg}


__all__ = ["SettleTracker", "ShapeReport", "measure", "warm_up"]
