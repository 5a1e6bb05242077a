"""Fuzzing the ECU node (20,000 frames here; ``make fuzz`` runs 1,000,000)."""

from __future__ import annotations

import logging

import pytest

from sim_bus.fuzz import fuzz_ecu


@pytest.mark.parametrize("seed,valid_fraction", [(1, 0.7), (2, 0.95)])
def test_random_frames_never_crash_the_ecu_nor_open_a_valve_on_bad_input(
        seed: int, valid_fraction: float) -> None:
    logging.getLogger("ecu.node").setLevel(logging.CRITICAL)  # it logs every fault it sees
    try:
        result = fuzz_ecu(20_000, seed, valid_fraction=valid_fraction)
    finally:
        logging.getLogger("ecu.node").setLevel(logging.NOTSET)
    assert result.exceptions == []
    assert result.counters["internal_errors"] == 0
    assert result.unsafe_answers == []
    # the fuzz reached the armed paths: valves did open on good input
    assert result.armings > 10 and result.open_answers > 10
    # bounded state: no growth of live objects with the frame count
    assert result.objects_after - result.objects_before < 2_000
