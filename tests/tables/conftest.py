"""The tables' tests solve too: build the compiled solver before they run."""

from tests.kinematics.conftest import pytest_collection_finish

__all__ = ["pytest_collection_finish"]
