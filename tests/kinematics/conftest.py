"""Build the compiled solver (once per machine) after collection, before any test runs.

A first build takes about a minute of CPU (minutes on a loaded machine), longer than a
test's timeout allows; afterwards it is a cached load (docs/kinematics.md).
"""

from __future__ import annotations

import pytest


def pytest_collection_finish(session: pytest.Session) -> None:
    from fo_firmware_host.kinematics.mesh import FO9
    from fo_firmware_host.kinematics.problem import problem_for
    from fo_firmware_host.kinematics.surfaces import Paraboloid

    if session.items:
        problem_for(FO9, Paraboloid(0.0, 0.0)).load()
