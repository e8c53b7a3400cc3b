"""Tension envelope and saturation reporting."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.control.axis_model import AxisCalibration
from fo_firmware_host.control.supervision import (
    TensionSupervisor,
    cable_tensions,
    differential_limit,
)


def test_both_cables_stay_in_envelope() -> None:
    cal = AxisCalibration()
    cal.pretension_n[:] = np.linspace(1.0, 8.0, 24)
    sup = TensionSupervisor(cal)
    rng = np.random.default_rng(0)
    for _ in range(100):
        u = sup.apply(rng.normal(0, 20, 24), 0.001)
        t_pos, t_neg = cable_tensions(u, cal)
        for t in (t_pos, t_neg):
            assert np.all(t >= cal.tension_floor_n - 1e-9)
            assert np.all(t <= cal.tension_max_n + 1e-9)


def test_limit_value() -> None:
    cal = AxisCalibration()  # 3 N pretension, 0.5 N floor, 10 N max
    np.testing.assert_allclose(differential_limit(cal), 5.0)
    cal.pretension_n[0] = 8.0  # max side binds: 2 * (10 - 8)
    assert differential_limit(cal)[0] == 4.0


def test_saturating_too_long_is_reported_per_axis() -> None:
    sup = TensionSupervisor(AxisCalibration(), max_saturated_s=0.1)
    cmd = np.zeros(24)
    cmd[7] = 100.0
    for _ in range(99):
        sup.apply(cmd, 0.001)
    assert sup.saturated[7] and not sup.saturated_long.any()
    for _ in range(5):
        sup.apply(cmd, 0.001)
    assert sup.saturated_long[7] and sup.saturated_long.sum() == 1
    sup.apply(np.zeros(24), 0.001)
    assert not sup.saturated_long.any()
