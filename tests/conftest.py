"""Fixtures shared by several test modules."""

from __future__ import annotations

import pytest

from vehicle_side.nmpc import Nmpc, NmpcParams
from vehicle_side.plant import Plant


@pytest.fixture(scope="session")
def plant():
    """The compiled 14-dof plant (stateless: one for every test)."""
    return Plant()


@pytest.fixture(scope="session")
def nmpc(plant):
    """The NMPC with the default parameters (its state is passed in, not kept)."""
    return Nmpc(plant.params, NmpcParams())
