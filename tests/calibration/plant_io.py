"""In-process ModuleIO over a hil_mock Plant (tests only: fo_firmware_host never imports hil_mock).

Lockstep: each cycle samples the plant, asks the law, and steps the physics by
``dt``; the command computed from sample k acts after ``latency`` cycles (1, as on
the real link: the host answers SYNC k before SYNC k+1).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fo_firmware_host.calibration.config import CurrentLaw, Row
from fo_firmware_host.calibration.record import Trace
from hil_mock.module import serial_numbers
from hil_mock.plant import Plant
from hil_mock.plant_params import load_plant


class PlantIO:
    """ModuleIO for a Plant; ``max_current_a`` is the board-side clip (a second line)."""

    def __init__(
        self,
        plant: Plant,
        dt: float = 0.001,
        seed: int = 0,
        latency: int = 1,
        max_current_a: float = 1.0,
    ) -> None:
        self.plant = plant
        self._dt = dt
        self.latency = latency
        self.max_current_a = max_current_a
        self._serials = serial_numbers(seed, (plant.n_axes + 3) // 4)
        self._pending = [np.zeros(plant.n_axes) for _ in range(latency)]
        self.stops = 0
        self.peak_current_a = 0.0

    @classmethod
    def seeded(cls, seed: int, n_axes: int = 24, **kwargs: float) -> PlantIO:
        """A fresh plant of ``load_plant(None, seed, n_axes)``."""
        return cls(Plant(load_plant(None, seed, n_axes), seed=seed), seed=seed, **kwargs)  # type: ignore[arg-type]

    @property
    def n_axes(self) -> int:
        return self.plant.n_axes

    @property
    def axes_per_board(self) -> int:
        return 4

    @property
    def dt(self) -> float:
        return self._dt

    async def board_serials(self) -> list[tuple[int, int]]:
        return [(n + 1, s) for n, s in enumerate(self._serials)]

    def _apply(self, command: np.ndarray) -> None:
        self._pending.append(np.clip(command, -self.max_current_a, self.max_current_a))
        applied = self._pending.pop(0)
        self.peak_current_a = max(self.peak_current_a, float(np.max(np.abs(applied))))
        self.plant.step(applied, self._dt)

    def run(self, axes: Sequence[int], law: CurrentLaw | None, cycles: int) -> Trace:
        cols = list(axes)
        t0 = self.plant.t
        rows: list[tuple[Row, np.ndarray]] = []
        for _ in range(cycles):
            s = self.plant.sample()
            row = Row(self.plant.t, s.as5040_word.copy(), s.motor_counts.copy(), s.current_A.copy())
            cmd = np.zeros(self.n_axes)
            if law is not None:
                out = law(self.plant.t - t0, row)
                if out is None:
                    break
                cmd[cols] = out
            rows.append((row, cmd))
            self._apply(cmd)
        return Trace.from_rows(
            [r.t for r, _ in rows],
            [r.words for r, _ in rows],
            [r.motor_counts for r, _ in rows],
            [r.current_a for r, _ in rows],
            [c for _, c in rows],
        )

    async def read_samples(self, n: int) -> Trace:
        return self.run([], None, n)

    async def drive(self, axes: Sequence[int], law: CurrentLaw, seconds: float) -> Trace:
        return self.run(axes, law, max(1, round(seconds / self._dt)))

    async def stop_all(self) -> None:
        self.stops += 1
        self._pending = [np.zeros(self.n_axes) for _ in range(self.latency)]
