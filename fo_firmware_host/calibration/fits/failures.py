"""Named fit failures: values a fit returns instead of a result (never raised).

One faulty axis never stops the others: each fit returns its result or one of
these, naming the axis and one line of why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class FitError:
    """A fit that could not give a result: the axis and one line of why."""

    axis: int
    detail: str

    @property
    def kind(self) -> str:
        """The error's name (``"NoMotion"``, ...)."""
        return type(self).__name__

    def __str__(self) -> str:
        return f"axis {self.axis}: {self.kind}: {self.detail}"


@dataclass(frozen=True)
class NoMotion(FitError):
    """The axis did not move when driven (stuck motor, broken cable, no power)."""


@dataclass(frozen=True)
class MagnetMissing(FitError):
    """The AS5040 sees no usable field (COF, or MagINC and MagDEC together)."""


@dataclass(frozen=True)
class EncoderFault(FitError):
    """The AS5040 words are unusable for another reason (parity, OCF, noise)."""


@dataclass(frozen=True)
class StopNotFound(FitError):
    """A push did not end on a mechanical stop where one should be."""


@dataclass(frozen=True)
class InconsistentSweeps(FitError):
    """Repeated measurements disagree more than the fit can trust."""


@dataclass(frozen=True)
class InconsistentDirection(FitError):
    """The two pushes, or two steps, disagree on the direction."""


@dataclass(frozen=True)
class SwappedEncoder(FitError):
    """Driving this axis moved another axis' encoder (wiring swapped)."""

    moved_axis: int = -1


@dataclass(frozen=True)
class NotEnoughData(FitError):
    """Too few (valid) samples to fit."""


def summarize(results: Sequence[object]) -> str:
    """One line: how many results are fits and which errors occurred."""
    errors = [r for r in results if isinstance(r, FitError)]
    return f"{len(results) - len(errors)} ok, {len(errors)} failed" + (
        ": " + "; ".join(str(e) for e in errors) if errors else ""
    )
