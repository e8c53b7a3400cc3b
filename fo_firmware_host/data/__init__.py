"""Shipped data: shape specs for `fo solve table` (paper_shapes.toml, curvature_sweep.toml,
demo_shapes.toml), the pre-solved demo table (demo_shapes.fot), the demo's calibration
matched to emulator seed 1 (demo_calibration_seed1.json), the daemon's example config and
systemd unit."""
