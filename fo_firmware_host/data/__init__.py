"""Shipped shape specs for `fo solve table` (paper_shapes.toml, curvature_sweep.toml)."""
