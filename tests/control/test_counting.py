"""control.counting: numpy's C count, the same int as np.count_nonzero."""

from __future__ import annotations

import numpy as np

from fo_firmware_host.control.counting import count_nonzero


def test_count_nonzero_matches_numpy() -> None:
    rng = np.random.default_rng(0)
    arrays = [np.zeros(24, dtype=bool), np.ones(24, dtype=bool), rng.random(24) < 0.3,
              np.array([0.0, np.nan, -0.0, np.inf, 1e-300]), rng.integers(-2, 3, (4, 6)),
              np.zeros(0), np.ones(24, dtype=bool)[::2], np.array(True)]
    for a in arrays:
        got, want = count_nonzero(a), np.count_nonzero(a)
        assert type(got) is type(want) and got == want
