"""Timing faults through the wire (emu:// lockstep): the law tolerates jitter, the pacing
degrades before it faults. Ground truth from the emulated plant; bounded runs."""

from __future__ import annotations

from bench.control import JITTER_FAULTS, WireLoop, identify, sine_ref
from fo_firmware_host.control.controller import AxisController, ControllerConfig
from fo_firmware_host.control.pacing import Pacing, PacingConfig
from hil_mock.plant_params import load_plant


async def _open(faults: str, seed: int = 2) -> WireLoop:
    params = load_plant(seed=seed)
    cal = identify(params, seed, ControllerConfig())
    return await WireLoop.open(seed, AxisController(cal), faults)


async def test_jitter_keeps_tracking_without_fault_or_over_tension() -> None:
    loop = await _open(JITTER_FAULTS)
    try:
        fig = await loop.run_jitter(sine_ref, 3.0, 1.0, counter_time=True)
        injector = loop.loop.session.link.injector  # type: ignore[attr-defined]
        assert injector.counts["stall"] > 50 and injector.counts["sync_skip"] > 10
    finally:
        await loop.close()
    assert fig["sine_rms_deg"] <= 0.5, fig
    assert fig["safe_entries"] == 0 and fig["board_faults"] == 0, fig
    cal = loop.loop.controller.cal
    assert fig["cable_max_n"] <= float(cal.tension_max_n.min()), fig
    assert fig["skipped_syncs"] > 10 and fig["pacing_degradations"] == 0, fig


async def test_half_rate_law_tracks() -> None:
    """What a degradation runs: the law every 2nd SYNC, gains scheduled by the true dt."""
    loop = await _open("")
    lp = loop.loop
    lp.pacing = Pacing(PacingConfig(recover_s=1e9))
    lp.pacing.divider = 2
    try:
        fig = await loop.run_jitter(sine_ref, 2.0, 0.8, counter_time=True)
        assert fig["sine_rms_deg"] <= 0.5 and fig["safe_entries"] == 0, fig
        tick = await lp.tick()
        assert tick.divider == 2 and abs(tick.dt_s - 0.002) < 1e-5 and not tick.late
    finally:
        await loop.close()


async def test_sustained_lateness_degrades_then_faults_safely() -> None:
    """From 0.1 s on 70 % of the SYNCs are lost: every tick comes late, at full rate and at
    half rate; the loop halves its rate first, then gives up into the safe state."""
    loop = await _open("sync_skip=0.7@0.1")
    lp = loop.loop
    try:
        ticks = [await lp.tick() for _ in range(250)]
        first_late = next(i for i, t in enumerate(ticks) if t.late)
        assert not any(t.safe for t in ticks[:first_late + 10])
        assert lp.pacing.status.degradations == 1
        assert any(t.divider == 2 for t in ticks)
        assert ticks[-1].safe and lp.fault is not None and "late at 1/2" in lp.fault
        assert not ticks[-1].current_a.any() and lp.stats.safe_entries == 1
        await lp.clear_faults()
        assert lp.fault is None and lp.pacing.divider == 1
    finally:
        await loop.close()
