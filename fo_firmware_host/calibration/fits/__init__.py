"""Pure fits of recorded calibration samples: arrays in, frozen results (or named errors) out.

One module per step, each readable on its own::

    failures.py   FitError and its named kinds (values, never raised), summarize
    signals.py    circular statistics, unwrapping, joint angle, smoothing, derivative
    encoder.py    check: AS5040 words at rest judged per axis
    zero.py       zero: offset from the jig or the two stops (+ direction, slide force)
    stiffness.py  loop stiffness on a stop: the probe (and gearbox friction), the ramp
    direction.py  direction: encoder direction and motor sign from a push each way
    cable.py      cable: backlash, stiffness and friction from reversal sweeps, in stages

Nothing here raises on bad data: a fit returns a result with its quality figures,
or a :class:`FitError` value naming what went wrong (``NoMotion``,
``MagnetMissing``, ``StopNotFound``, ``InconsistentSweeps``, ...), so one faulty
axis never stops the others. Units: joint angles in rad, AS5040 angles in counts
(0..1023, fractional allowed), tension in N of differential cable tension (the
measured motor current times the nominal N/A), motor angles in motor encoder
counts.

Conventions (the same as ``control/axis_model``): the AS5040 truncates, so count
``c`` stands for raw angle ``c + 0.5``; the zero offset is the raw angle at joint
angle 0; ``direction`` maps counts to joint angle; positive current pulls the
joint towards +angle (the wiring convention every fit relies on: a motor wired
the other way shows as a joint that moves against the push).
"""

from fo_firmware_host.calibration.fits.cable import (
    Breakaway,
    CableFit,
    CableLimits,
    LoadedCable,
    ReversalBacklash,
    SlidingFriction,
    SweepSignals,
    breakaway,
    fit_cable,
    loaded_cable,
    reversal_backlash,
    sliding_friction,
    sweep_signals,
)
from fo_firmware_host.calibration.fits.direction import DirectionFit, fit_direction
from fo_firmware_host.calibration.fits.encoder import (
    EncoderCheck,
    EncoderLimits,
    Words,
    decode_words,
    fit_encoder_check,
)
from fo_firmware_host.calibration.fits.failures import (
    EncoderFault,
    FitError,
    InconsistentDirection,
    InconsistentSweeps,
    MagnetMissing,
    NoMotion,
    NotEnoughData,
    StopNotFound,
    SwappedEncoder,
    summarize,
)
from fo_firmware_host.calibration.fits.signals import (
    COUNTS,
    COUNTS_PER_RAD,
    RAD_PER_COUNT,
    BoolArray,
    FloatArray,
    IntArray,
    circular_mean_std,
    derivative,
    joint_angle,
    smooth,
    unwrap_counts,
    unwrap_motor,
    wrap_counts,
)
from fo_firmware_host.calibration.fits.stiffness import probe_fit, probe_stiffness, stop_stiffness
from fo_firmware_host.calibration.fits.zero import ZeroFit, fit_zero_jig, fit_zero_stops

__all__ = [
    "COUNTS",
    "COUNTS_PER_RAD",
    "RAD_PER_COUNT",
    "BoolArray",
    "Breakaway",
    "CableFit",
    "CableLimits",
    "DirectionFit",
    "EncoderCheck",
    "EncoderFault",
    "EncoderLimits",
    "FitError",
    "FloatArray",
    "InconsistentDirection",
    "InconsistentSweeps",
    "IntArray",
    "LoadedCable",
    "MagnetMissing",
    "NoMotion",
    "NotEnoughData",
    "ReversalBacklash",
    "SlidingFriction",
    "StopNotFound",
    "SwappedEncoder",
    "SweepSignals",
    "Words",
    "ZeroFit",
    "breakaway",
    "circular_mean_std",
    "decode_words",
    "derivative",
    "fit_cable",
    "fit_direction",
    "fit_encoder_check",
    "fit_zero_jig",
    "fit_zero_stops",
    "joint_angle",
    "loaded_cable",
    "probe_fit",
    "probe_stiffness",
    "reversal_backlash",
    "sliding_friction",
    "smooth",
    "stop_stiffness",
    "summarize",
    "sweep_signals",
    "unwrap_counts",
    "unwrap_motor",
    "wrap_counts",
]
