"""The trace of a run: one row per observation instant, named columns, SI units.

One column set for every runner, so a column can never be filled from the wrong place: a
row is a mapping from column name to value (``TraceBuilder``, the wall-clock runs) or a row
of a float table written by a compiled function (``TraceTable``, the co-simulation);
columns a runner cannot observe stay NaN (the report says null for figures that need
them).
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

    def __len__(self) -> int:
        return len(self._values) // len(COLUMNS)

    def array(self) -> dict[str, np.ndarray]:
        return _by_column(np.array(self._values, dtype=float).reshape(-1, len(COLUMNS)))


class TraceTable:
    """Rows written in place by a compiled function (the co-simulation's 1 ms rows,
    ``sim_bus.cosim_kernels.record_row``): a float buffer of ``COLUMNS``, grown by doubling;
    ``array()`` as ``TraceBuilder``'s."""

    def __init__(self, capacity: int = 1024) -> None:
        self.buffer = np.full((max(1, capacity), len(COLUMNS)), math.nan)
        self.rows = 0

    def next_row(self) -> int:
        """The index of a new row in ``buffer`` (its columns NaN until written)."""
        if self.rows == self.buffer.shape[0]:
            grown = np.full((2 * self.rows, len(COLUMNS)), math.nan)
            grown[:self.rows] = self.buffer
            self.buffer = grown
        self.rows += 1
        return self.rows - 1

    def __len__(self) -> int:
        return self.rows

    def array(self) -> dict[str, np.ndarray]:
        return _by_column(self.buffer[:self.rows])


def _by_column(table: np.ndarray) -> dict[str, np.ndarray]:
    """A table of rows in ``COLUMNS`` order as {column: its values} (copies)."""
    return {name: table[:, k].copy() for k, name in enumerate(COLUMNS)}
