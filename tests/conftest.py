"""Build the compiled parts (once per machine) after collection, before any test runs.

The solver's first build takes about a minute of CPU (minutes on a loaded machine), longer
than a test's timeout allows, and the control law's kernel and the serial deframer print
that they are being built on stderr, which tests of the tools' one-line errors read;
afterwards all are cached loads (docs/kinematics.md, docs/control.md).
"""

from __future__ import annotations

import pytest


def pytest_collection_finish(session: pytest.Session) -> None:
    from fo_firmware_host.control import kernel
    from fo_firmware_host.kinematics.mesh import FO9
    from fo_firmware_host.kinematics.problem import problem_for
    from fo_firmware_host.kinematics.surfaces import Paraboloid
    from fo_firmware_host.link import cframing

    if session.items:
        kernel.load()
        cframing.load()
        problem_for(FO9, Paraboloid(0.0, 0.0)).load()
