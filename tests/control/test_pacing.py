"""The overrun policy: degrade on sustained lateness, recover, fault only when needed."""

from __future__ import annotations

import pytest

from fo_firmware_host.control.pacing import Pacing, PacingConfig

P = 0.001


def _run(pacing: Pacing, late: list[bool]) -> list[int]:
    return [pacing.observe(x, P * pacing.divider) for x in late]


def test_jitter_does_not_degrade() -> None:
    pacing = Pacing()
    pattern = ([True] * 3 + [False] * 37) * 50  # a 3 ms stall every 40 ms: 7.5 % late
    assert set(_run(pacing, pattern)) == {1}
    assert pacing.status.degradations == 0 and pacing.fault is None


def test_a_long_stall_does_not_degrade() -> None:
    pacing = Pacing()
    pattern = [False] * 200 + [True] * 40 + [False] * 200  # a 40 ms stall's catch-up
    assert set(_run(pacing, pattern)) == {1}
    assert pacing.status.degradations == 0 and pacing.fault is None


def test_sustained_lateness_halves_the_rate_then_recovers() -> None:
    pacing = Pacing(PacingConfig(recover_s=0.5))
    half = pacing.config.window // 2
    divs = _run(pacing, [True] * half)
    assert divs[-1] == 2 and divs[:-1] == [1] * (half - 1)  # half a window late
    st = pacing.status
    assert st.degradations == 1 and st.fault is None and st.divider == 2
    # at half rate the loop keeps up: after 0.5 s of clean ticks, back to full rate
    divs = _run(pacing, [False] * 260)
    assert divs[-1] == 1 and pacing.status.recoveries == 1


def test_recovery_needs_a_clean_span_not_a_perfect_one() -> None:
    pacing = Pacing(PacingConfig(recover_s=0.5))
    _run(pacing, [True] * (pacing.config.window // 2))
    assert pacing.divider == 2
    _run(pacing, ([True] + [False] * 19) * 13)  # 5 % late at half rate
    assert pacing.divider == 1


def test_late_at_the_lowest_rate_faults() -> None:
    pacing = Pacing(PacingConfig(max_divider=2))
    _run(pacing, [True] * pacing.config.window)
    st = pacing.status
    assert st.fault is not None and "late at 1/2" in st.fault
    assert st.degradations == 1
    pacing.reset()
    assert pacing.fault is None and pacing.divider == 1 and pacing.degradations == 1


def test_watchdog_margin_faults_at_once() -> None:
    pacing = Pacing()
    pacing.observe(False, 0.001)
    pacing.observe(False, 0.030)  # 30 ms without commands: 20 ms left of a 50 ms watchdog
    assert pacing.fault is not None and "watchdog" in pacing.fault
    assert pacing.status.min_margin_s == pytest.approx(0.020)
    assert pacing.status.as_dict()["fault"] == pacing.fault


@pytest.mark.parametrize("kw", [{"max_divider": 3}, {"window": 0}, {"degrade_share": 0.0},
                                {"min_margin_s": 0.05}])
def test_bad_config_is_refused(kw: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        PacingConfig(**kw)  # type: ignore[arg-type]
