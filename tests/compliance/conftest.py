"""The dome the compliance tests render on (one cold solve per session)."""

from __future__ import annotations

import numpy as np
import pytest

from fo_firmware_host.compliance.statics import NodeStatics, node_statics
from fo_firmware_host.kinematics import fk, ik
from fo_firmware_host.kinematics.surfaces import Sphere

DOME_RHO = -15.0


@pytest.fixture(scope="session")
def dome() -> tuple[np.ndarray, NodeStatics]:
    """(actuated targets, statics) of the soft dome (sphere rho = -15 1/m)."""
    rigid = ik.solve(Sphere(DOME_RHO), ko=0.1).actuated
    return rigid, node_statics(fk.forward(rigid).q)
