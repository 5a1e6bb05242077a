"""The truck actuator's numerical kernel: the plant emulator's own 0.1 ms explicit-Euler loop.

It shares with the ECU only what is the same physical fact: the orifice (valve) flow
equation, ``ecu.kernels.orifice_flow`` (and, in ``sim_bus.plant``, its coefficients and the
timed command queue ``ecu.valves.ValveDelayLine``, a FIFO, not a model; and the packing of
arrays for one compiled call, ``ecu.kernels.pack_arrays``, no model either). Everything else
(friction, chamber air, valve dynamics, supply line, clutch load, end stops) is written here
for the emulated actuator, a superset of the paper's eq. (1); the equations are in
``sim_bus.plant``.

State vector ``x`` (SI units)::

    Y, V, Z        position [m], velocity [m/s], pre-sliding state [-]
    P_A, P_B       chamber pressures [Pa]
    M_A, M_B       chamber air masses [kg] (bookkeeping: each changes by its integrated flow)
    P_LINE         supply-line pressure upstream of the supply valve [Pa]
    OPEN_S, OPEN_E valve openings in [0, 1] (first-order lag behind the delayed command)
"""

from __future__ import annotations

import math

import numpy as np

from ecu.jit import njit
from ecu.kernels import end_stop, float_part, int_part, orifice_flow
from ecu.valves import OPEN as Q_OPEN
from ecu.valves import queue_advance, queue_next_change

Y, V, Z, P_A, P_B, M_A, M_B, P_LINE, OPEN_S, OPEN_E = range(10)
N_STATES = 10

# constants vector layout
(MASS, AREA_A, AREA_B, AREA_ROD, V_A0, V_B0, STROKE, DAMPING, COULOMB, FRICTION_RATE,
 STATIC, STRIBECK_V, STICK_SLIP, P_S, P_0, RT, N_POLY, LAG_S, LAG_E, LINE_VOLUME) = range(20)
SUPPLY, EXHAUST, VENT, FEED = 20, 26, 32, 38  # offsets of the four orifices' coefficients
N_CONSTANTS = 44

# the plant's arrays packed by ``ecu.kernels.pack_arrays`` (``advance_packed``), in this order
F_X, F_CONSTANTS, F_LOAD_Y, F_LOAD_F, F_TOTALS = range(5)
N_FLOAT_PARTS = F_TOTALS + 1
I_QUEUE_DUE, I_QUEUE_VALUE, I_QUEUE_STATE = range(3)


@njit
def table_load(ys: np.ndarray, fs: np.ndarray, y: float) -> float:
    """The clutch load [N] at y [m]: linear interpolation in the table, flat beyond its ends."""
    n = ys.shape[0]
    if y <= ys[0]:
        return fs[0]
    if y >= ys[n - 1]:
        return fs[n - 1]
    lo, hi = 0, n - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ys[mid] <= y:
            lo = mid
        else:
            hi = mid
    w = (y - ys[lo]) / (ys[hi] - ys[lo])
    return fs[lo] + w * (fs[hi] - fs[lo])


@njit
def pressure_force(c: np.ndarray, p_a: float, p_b: float) -> float:
    """Net force of the air on the piston [N]: A_A·p_A - A_B·p_B - A_0·P_0."""
    return c[AREA_A] * p_a - c[AREA_B] * p_b - c[AREA_ROD] * c[P_0]


@njit
def load_and_friction(c: np.ndarray, load_y: np.ndarray, load_f: np.ndarray,
                      x: np.ndarray) -> float:
    """F_load(y) + friction + D·v [N] in state ``x``, the force the observer's φᵀθ̂ + D̂·v̂ +
    F·ẑ models; a stick-slip seal at rest holds the net pressure force."""
    if c[STICK_SLIP] != 0.0 and x[V] == 0.0:
        return pressure_force(c, x[P_A], x[P_B])
    return table_load(load_y, load_f, x[Y]) + friction_force(c, x[V], x[Z])


@njit
def friction_force(c: np.ndarray, v: float, z: float) -> float:
    """Seal friction + viscous damping [N] opposing the motion (not valid at stick, v = 0,
    for the stick-slip model: there the friction is whatever holds the piston)."""
    if c[STICK_SLIP] == 0.0:
        return c[DAMPING] * v + c[COULOMB] * z
    if v == 0.0:
        return 0.0
    s = 1.0 if v > 0.0 else -1.0
    stribeck = c[COULOMB] + (c[STATIC] - c[COULOMB]) * math.exp(-(v / c[STRIBECK_V]) ** 2)
    return s * stribeck + c[DAMPING] * v


@njit
def actuator_steps(x: np.ndarray, n: int, h: float, supply_cmd: bool, exhaust_cmd: bool,
                   c: np.ndarray, load_y: np.ndarray, load_f: np.ndarray,
                   totals: np.ndarray) -> None:
    """n explicit-Euler steps of the truck actuator with the (delayed) valve commands held.

    ``x`` is updated in place; totals += [supplied, exhausted, vented] kg.
    """
    y, v, z, p_a, p_b = x[Y], x[V], x[Z], x[P_A], x[P_B]
    m_a, m_b, p_line, a_s, a_e = x[M_A], x[M_B], x[P_LINE], x[OPEN_S], x[OPEN_E]
    u_s = 1.0 if supply_cmd else 0.0
    u_e = 1.0 if exhaust_cmd else 0.0
    k_s = 1.0 if c[LAG_S] == 0.0 else 1.0 - math.exp(-h / c[LAG_S])
    k_e = 1.0 if c[LAG_E] == 0.0 else 1.0 - math.exp(-h / c[LAG_E])
    n_poly = c[N_POLY]
    for _ in range(n):
        a_s += (u_s - a_s) * k_s
        a_e += (u_e - a_e) * k_e
        v_a = c[V_A0] + c[AREA_A] * y
        v_b = c[V_B0] - c[AREA_B] * y
        w_s = a_s * orifice_flow(c, SUPPLY, p_line, p_a) if a_s > 0.0 else 0.0
        w_e = a_e * orifice_flow(c, EXHAUST, p_a, c[P_0]) if a_e > 0.0 else 0.0
        w_r = orifice_flow(c, VENT, c[P_0], p_b)
        net_force = pressure_force(c, p_a, p_b) - table_load(load_y, load_f, y)
        if c[STICK_SLIP] == 0.0:
            # the paper's pre-sliding model, eq. (1b)-(1c); z by the exact solution of (1c)
            v_new = v + h * (net_force - c[DAMPING] * v - c[COULOMB] * z) / c[MASS]
            if v != 0.0:
                s = 1.0 if v > 0.0 else -1.0
                z = s + (z - s) * math.exp(-c[FRICTION_RATE] * abs(v) * h)
        elif v == 0.0:
            # stuck: the seal holds up to the break-away force F_s
            if abs(net_force) <= c[STATIC]:
                v_new = 0.0
            else:
                s = 1.0 if net_force > 0.0 else -1.0
                v_new = h * (net_force - s * c[STATIC]) / c[MASS]
        else:
            v_new = v + h * (net_force - friction_force(c, v, z)) / c[MASS]
            if v_new * v <= 0.0:
                v_new = 0.0  # the velocity crossed zero: the seal sticks (Karnopp)
        y_new, v_new = end_stop(y + h * v, v_new, c[STROKE])
        # polytropic chambers: dp/dt = n/V (R T0 w - p dV/dt), n = 1 isothermal
        p_a += h * n_poly / v_a * (c[RT] * (w_s - w_e) - p_a * c[AREA_A] * v)
        p_b += h * n_poly / v_b * (c[RT] * w_r + p_b * c[AREA_B] * v)
        if c[LINE_VOLUME] > 0.0:
            w_feed = orifice_flow(c, FEED, c[P_S], p_line)
            p_line += h * c[RT] / c[LINE_VOLUME] * (w_feed - w_s)
        m_a += h * (w_s - w_e)
        m_b += h * w_r
        totals[0] += h * w_s
        totals[1] += h * w_e
        totals[2] += h * w_r
        y, v = y_new, v_new
    x[Y], x[V], x[Z], x[P_A], x[P_B] = y, v, z, p_a, p_b
    x[M_A], x[M_B], x[P_LINE], x[OPEN_S], x[OPEN_E] = m_a, m_b, p_line, a_s, a_e


@njit
def advance_to_sample(x: np.ndarray, tick: int, end: int, sample_ticks: int, h: float,
                      q_due: np.ndarray, q_value: np.ndarray, q_state: np.ndarray,
                      stuck_supply: int, stuck_exhaust: int, c: np.ndarray,
                      load_y: np.ndarray, load_f: np.ndarray, totals: np.ndarray) -> int:
    """Integrate from ``tick`` to the next sample instant (a multiple of ``sample_ticks``)
    or ``end``, whichever comes first; return the tick reached. The valves are the delay
    line's (q_*, ``ecu.valves``) as their commands come due, unless stuck (fault
    injection: 1 open, 0 closed, -1 follows the command)."""
    stop_at = min(end, (tick // sample_ticks + 1) * sample_ticks)
    while tick < stop_at:
        queue_advance(q_due, q_value, q_state, tick)
        supply_open = q_state[Q_OPEN] != 0 if stuck_supply < 0 else stuck_supply == 1
        exhaust_open = q_state[Q_OPEN + 1] != 0 if stuck_exhaust < 0 else stuck_exhaust == 1
        stop = min(stop_at, queue_next_change(q_due, q_state, tick))
        actuator_steps(x, stop - tick, h, supply_open, exhaust_open, c, load_y, load_f, totals)
        tick = stop
    return tick


@njit
def advance_packed(floats: np.ndarray, ints: np.ndarray, tick: int, end: int,
                   sample_ticks: int, h: float, stuck_supply: int, stuck_exhaust: int) -> int:
    """``advance_to_sample`` on the plant's arrays packed in two (the F_* and I_* parts):
    two array arguments instead of eight (numba's dispatcher costs ~0.1-0.2 µs for each
    array it is given, and this is called once or twice per 1 ms sample)."""
    return advance_to_sample(
        float_part(floats, ints, F_X), tick, end, sample_ticks, h,
        int_part(ints, N_FLOAT_PARTS, I_QUEUE_DUE), int_part(ints, N_FLOAT_PARTS, I_QUEUE_VALUE),
        int_part(ints, N_FLOAT_PARTS, I_QUEUE_STATE), stuck_supply, stuck_exhaust,
        float_part(floats, ints, F_CONSTANTS), float_part(floats, ints, F_LOAD_Y),
        float_part(floats, ints, F_LOAD_F), float_part(floats, ints, F_TOTALS))
