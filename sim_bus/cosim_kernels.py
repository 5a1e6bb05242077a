"""The co-simulation's trace row in one compiled call (``record_row``): the plant's state and
the ECU's estimates as ``sim_bus.trace.COLUMNS``, with the derived columns (p̂_A, p̂_B, the
load forces) from the kernels that define them, written into the row of a
``sim_bus.trace.TraceTable``. Apart from ``sim_bus.cosim`` because a module with numba
functions cannot be compiled by mypyc (``ecu.native``).

Each column is what the Python properties give (a test compares them): ``ClutchPlant``'s
state and ``load_and_friction_force_n``, ``AdaptiveObserver``'s ``p_a_pa``, ``p_b_pa`` and
``load_and_friction_force_n`` at the plant's true position.
"""

from __future__ import annotations

import math

import numpy as np

from ecu import core as ecu_core
from ecu import kernels
from ecu.jit import njit
from sim_bus import plant_kernels as pk
from sim_bus.trace import COLUMNS

(T_S, TARGET, Y, Y_MEASURED, V, P_A, P_B, Z, Y_HAT, V_HAT, P_A_HAT, P_B_HAT, D_HAT, THETA1,
 THETA2, SUPPLY, EXHAUST, MODE, LOAD, LOAD_HAT) = range(len(COLUMNS))
# the layout above is COLUMNS' order
assert COLUMNS.index("load_force_hat_n") == LOAD_HAT and COLUMNS.index("p_a_hat_pa") == P_A_HAT


@njit
def record_row(table: np.ndarray, row: int, plant_floats: np.ndarray, plant_ints: np.ndarray,
               ecu_floats: np.ndarray, ecu_ints: np.ndarray, t_s: float, target_m: float,
               y_measured_m: float, supply: float, exhaust: float, mode: float,
               coulomb_n: float) -> None:
    """Row ``row`` of ``table``: the plant's packed arrays (``ClutchPlant.packed_*``), the
    ECU core's (``EcuCore.packed_*``), the time [s], target [m], sensor reading [m], the
    valves on the bus and the mode, and the ECU's Coulomb friction [N] (its φᵀθ̂ + D̂·v̂ +
    F·ẑ)."""
    x = kernels.float_part(plant_floats, plant_ints, pk.F_X)
    c = kernels.float_part(plant_floats, plant_ints, pk.F_CONSTANTS)
    load_y = kernels.float_part(plant_floats, plant_ints, pk.F_LOAD_Y)
    load_f = kernels.float_part(plant_floats, plant_ints, pk.F_LOAD_F)
    est = kernels.float_part(ecu_floats, ecu_ints, ecu_core.F_X)
    theta = kernels.float_part(ecu_floats, ecu_ints, ecu_core.F_THETA)
    s = kernels.float_part(ecu_floats, ecu_ints, ecu_core.F_SCALARS)
    ec = kernels.float_part(ecu_floats, ecu_ints, ecu_core.F_CONSTANTS)
    kinds = kernels.int_part(ecu_ints, ecu_core.N_FLOAT_PARTS, ecu_core.I_LOAD_KINDS)
    gains = kernels.float_part(ecu_floats, ecu_ints, ecu_core.F_LOAD_GAINS)
    rates = kernels.float_part(ecu_floats, ecu_ints, ecu_core.F_LOAD_RATES)
    y_ecu = s[kernels.S_Y_MEASURED]  # the sample the observer last took
    r = table[row]
    r[T_S], r[TARGET], r[Y], r[Y_MEASURED] = t_s, target_m, x[pk.Y], y_measured_m
    r[V], r[P_A], r[P_B], r[Z] = x[pk.V], x[pk.P_A], x[pk.P_B], x[pk.Z]
    r[Y_HAT], r[V_HAT], r[D_HAT] = est[0], est[1], est[5]
    r[P_A_HAT] = kernels.pressure_a(est, ec, y_ecu)
    r[P_B_HAT] = kernels.pressure_b(est, ec, y_ecu)
    r[THETA1] = theta[0]
    r[THETA2] = theta[1] if theta.shape[0] > 1 else math.nan
    r[SUPPLY], r[EXHAUST], r[MODE] = supply, exhaust, mode
    r[LOAD] = pk.load_and_friction(c, load_y, load_f, x)
    r[LOAD_HAT] = kernels.load_and_friction(kinds, gains, rates, theta, est, x[pk.Y], coulomb_n)
