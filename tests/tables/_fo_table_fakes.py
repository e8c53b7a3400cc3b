"""Helpers for the table tests: realistic IKSolution objects and a fake solver.

The fake solver is deterministic in the shape spec, so a test can check that
each table entry holds the solution of its own shape (order across workers).
"""

from __future__ import annotations

import numpy as np

from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY, flat_pose
from fo_firmware_host.kinematics.mesh import design1
from fo_firmware_host.kinematics.solution import IKSolution
from fo_firmware_host.table_spec import ShapeSpec

BOOM_A = 666.0  # a paraboloid with this A makes the fake solver raise


def flat_solution(ko: float = 0.1, kp: float = 1.0) -> IKSolution:
    """The flat pose: every angle 0, every rod at mid length, nodes on the grid."""
    g = DEFAULT_GEOMETRY
    q = flat_pose(12, g)
    grid = design1(1).grid.astype(float)
    nodes = np.column_stack([grid * g.spacing, np.full(9, g.h / 2)])
    normals = np.tile([0.0, 0.0, 1.0], (9, 1))
    return IKSolution(alpha=q[0], beta=q[1], tau=q[2], l=q[3], yaw=0.0, nodes=nodes,
                      normals=normals, d=np.zeros(8), a=np.zeros(8), F=0.0, Fp=0.0, Fo=0.0,
                      ko=ko, kp=kp, loop_residual_m=0.0, converged=True, status="ok",
                      time_s=0.0, iterations=0, domain_margin=float("inf"),
                      min_clearance_mm=(g.spacing - g.w) * 1e3, clearance_between="nodes 1-2")


def perturbed_solution(seed: int, ko: float = 0.1, kp: float = 1.0) -> IKSolution:
    """The flat pose moved by seeded noise inside the limits (full float64 mantissas)."""
    rng = np.random.default_rng(seed)
    f = flat_solution(ko, kp)
    d = rng.normal(0, 1e-3, 8)
    a = np.abs(rng.normal(0, 0.1, 8))
    normals = f.normals + rng.normal(0, 0.05, (9, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    Fp, Fo = float(np.linalg.norm(d)), float(np.linalg.norm(a))
    return IKSolution(
        alpha=rng.uniform(-0.4, 0.4, 12), beta=rng.uniform(-0.4, 0.4, 12),
        tau=rng.uniform(-0.5, 0.5, 12), l=rng.uniform(0.022, 0.037, 12),
        yaw=float(rng.uniform(-np.pi, np.pi)), nodes=f.nodes + rng.normal(0, 1e-3, (9, 3)),
        normals=normals, d=d, a=a, F=ko * Fo / (np.pi / 2) + kp * Fp, Fp=Fp, Fo=Fo,
        ko=ko, kp=kp, loop_residual_m=float(rng.uniform(0, 1e-12)),
        converged=bool(seed % 2 == 0), status="ok" if seed % 2 == 0 else "max_iter",
        time_s=float(rng.uniform(0.1, 1.0)), iterations=int(rng.integers(1, 500)),
        active_limits=("alpha[3]=max", "l[0]=min") if seed % 3 == 0 else (),
        mode=("smooth", "pos0", "ori0")[seed % 3],
        lam_g=None if seed % 4 == 1 else rng.normal(0, 1, 24 + 8 * (seed % 3)),
    )


def fake_solve(spec: ShapeSpec) -> IKSolution:
    """A deterministic stand-in for ik.solve: yaw encodes the first parameter."""
    first = spec.params[0][1]
    if first == BOOM_A:
        raise RuntimeError("fake solver refuses this shape\nsecond line")
    base = flat_solution(spec.ko, spec.kp)
    return IKSolution(**{**base.__dict__, "yaw": first, "F": spec.ko + first,
                         "alpha": np.full(12, spec.ko)})
