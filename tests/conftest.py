"""Shared fixtures."""

from __future__ import annotations

import logging

import pytest

from ecu.contract import BusContract, load_contract
from ecu.params import ParameterSet, load_parameters


@pytest.fixture(scope="session")
def params() -> ParameterSet:
    return load_parameters()


@pytest.fixture(scope="session")
def contract() -> BusContract:
    return load_contract()


# The stock socketcand client logs "Got incomplete message" at WARNING for every TCP read
# that ends mid-frame (python-can 4.x): normal under load, and it would drown the test log.
logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
