"""The trace of a run: one row per observation instant, named columns, SI units.

One builder for every runner, so a column can never be filled from the wrong place: a row
is a mapping from column name to value; columns a runner cannot observe stay NaN (the
report says null for figures that need them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

COLUMNS: tuple[str, ...] = (
    "t_s", "target_m", "y_m", "y_measured_m", "v_m_s", "p_a_pa", "p_b_pa", "z",
    "y_hat_m", "v_hat_m_s", "p_a_hat_pa", "p_b_hat_pa", "d_hat", "theta1_hat", "theta2_hat",
    "supply", "exhaust", "mode", "load_force_n", "load_force_hat_n")


class TraceBuilder:
    """Rows in, a dict of numpy arrays out."""

    def __init__(self) -> None:
        self._columns: dict[str, list[float]] = {name: [] for name in COLUMNS}
        self._names = frozenset(COLUMNS)

    def add(self, row: Mapping[str, float]) -> None:
        if not row.keys() <= self._names:
            raise KeyError(f"unknown trace columns {sorted(set(row) - self._names)}")
        get = row.get
        nan = math.nan
        for name, values in self._columns.items():
            values.append(float(get(name, nan)))

    def __len__(self) -> int:
        return len(self._columns["t_s"])

    def array(self) -> dict[str, np.ndarray]:
        return {name: np.array(values, dtype=float) for name, values in self._columns.items()}
