"""Timed control lines from a file: ``fo emulate --scenario FILE``.

A scenario is a TOML file of steps, each a module time (s after power-on) and one
control line (the grammar of ``hil_mock.control``: ``finger ...``, a fault spec,
``clear``, ...)::

    [[step]]
    t = 1.0
    command = "finger press node=4 force=2 hz=0.2"

    [[step]]
    t = 6.0
    command = "finger off"

Every step is checked when the file loads (one line naming the file and the step on
the first bad one); :func:`schedule` then runs each line through
``Control.handle`` at its time, in the module's own event order, so a lockstep run
stays reproducible. Answers of steps that fail all the same (e.g. a fault aimed at a
board the module lacks) are kept in ``Scenario.failures``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil_mock.control import Control, ControlError, parse_finger
from hil_mock.faults import FaultSpecError, parse_spec
from hil_mock.module import MotorModule


@dataclass(frozen=True)
class Step:
    """One scenario line: ``command`` at module time ``t``."""

    t: float
    command: str


@dataclass
class Scenario:
    """The steps of one file and what went wrong while running them."""

    path: str
    steps: list[Step]
    failures: list[dict[str, Any]] = field(default_factory=list)


def _check(command: str, known: set[str]) -> None:
    word, _, rest = command.strip().partition(" ")
    if word == "finger":
        parse_finger(rest)
    elif word == "fault" or (word not in known and "=" in word):
        parse_spec(rest if word == "fault" else command, now=True)
    elif word not in known:
        raise ControlError(f"unknown command {word!r}")


def load_scenario(path: str | Path, known: set[str]) -> Scenario:
    """Read and check a scenario file; ``known`` are the control commands there are."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ControlError(f"scenario {p}: cannot read it ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ControlError(f"scenario {p}: not TOML ({exc})") from None
    extra = set(doc) - {"step"}
    if extra:
        raise ControlError(f"scenario {p}: unknown key {sorted(extra)[0]!r} (only [[step]])")
    raw = doc.get("step", [])
    if not isinstance(raw, list) or not all(isinstance(s, dict) for s in raw):
        raise ControlError(f"scenario {p}: 'step' must be a list of tables ([[step]])")
    steps: list[Step] = []
    for n, entry in enumerate(raw, start=1):
        where = f"scenario {p}: step {n}"
        if set(entry) != {"t", "command"}:
            raise ControlError(f"{where}: needs exactly t and command, has "
                               f"{', '.join(sorted(entry)) or 'nothing'}")
        t, command = entry["t"], entry["command"]
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t) \
                or t < 0:
            raise ControlError(f"{where}: t = {t!r} is not a time >= 0 s")
        if not isinstance(command, str) or not command.strip() or "\n" in command:
            raise ControlError(f"{where}: command must be one non-empty line")
        try:
            _check(command, known)
        except (ControlError, FaultSpecError, ValueError) as exc:
            raise ControlError(f"{where} (t={t:g}): {exc}") from None
        steps.append(Step(float(t), command.strip()))
    return Scenario(str(p), steps)


def schedule(scenario: Scenario, control: Control) -> None:
    """Run every step through ``control`` at its module time."""
    for step in scenario.steps:
        def run(module: MotorModule, step: Step = step) -> None:
            answer = control.handle(step.command)
            if not answer["ok"]:
                scenario.failures.append({"t": step.t, "command": step.command,
                                          "error": answer["error"]})

        control.module.at(step.t, run)
