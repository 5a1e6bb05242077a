"""Shared fixtures."""

from __future__ import annotations

import pytest

from ecu.contract import BusContract, load_contract
from ecu.params import ParameterSet, load_parameters


@pytest.fixture(scope="session")
def params() -> ParameterSet:
    return load_parameters()


@pytest.fixture(scope="session")
def contract() -> BusContract:
    return load_contract()
