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
        self._values: list[float] = []  # the rows end to end, COLUMNS order
        self._names = frozenset(COLUMNS)

    def add(self, row: Mapping[str, float]) -> None:
        """A row by column name; the columns it does not name are NaN."""
        if not row.keys() <= self._names:
            raise KeyError(f"unknown trace columns {sorted(set(row) - self._names)}")
        get = row.get
        nan = math.nan
        self._values.extend([float(get(name, nan)) for name in COLUMNS])

    def add_values(self, values: tuple[float, ...]) -> None:
        """A row with every column, in ``COLUMNS`` order (the co-simulation's 1 ms rows)."""
        if len(values) != len(COLUMNS):
            raise ValueError(f"a trace row has {len(COLUMNS)} values, not {len(values)}")
        self._values.extend([float(v) for v in values])  # a bad value fails here, not later

    def __len__(self) -> int:
        return len(self._values) // len(COLUMNS)

    def array(self) -> dict[str, np.ndarray]:
        table = np.array(self._values, dtype=float).reshape(-1, len(COLUMNS))
        return {name: table[:, k].copy() for k, name in enumerate(COLUMNS)}
