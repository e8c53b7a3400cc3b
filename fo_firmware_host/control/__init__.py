"""Per-axis joint control: pure, vectorised over the 24 axes (no I/O, no clock).

Modules: ``axis_model`` (calibration, units, sample gate), ``pid``,
``friction``, ``backlash``, ``supervision`` (tension envelope),
``trajectory`` (setpoint generation) and ``controller`` (the per-cycle
composition). See docs/control.md.
"""
