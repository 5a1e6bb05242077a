"""Numerical kernels of the ECU's design model: the valve flow, the clutch load φ(y)ᵀθ and
the 0.1 ms explicit-Euler loop of the observer (eq. 8-10). Plain Python over floats and numpy
arrays, compiled by numba when available (``ecu.jit``). The equations are documented in
``ecu.physics`` and ``ecu.observer``; these functions only evaluate them. The plant emulator
has its own kernel (``sim_bus.plant_kernels``) and shares only ``orifice_flow``, the same
physical fact.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ecu.jit import njit
from ecu.valves import OPEN as Q_OPEN
from ecu.valves import queue_advance, queue_next_change, queue_open_ticks

LINEARISATION_RATIO = 0.999
LOAD_SATURATING_EXP, LOAD_LINEAR, LOAD_CONSTANT = 0, 1, 2


# The actuator's parameters travel to the kernels as one float64 vector (a numba call with
# plain arrays costs ~0.3 µs; with named tuples ~5 µs). Its layout, SI units:
MASS, AREA_A, AREA_B, AREA_ROD, V_A0, V_B0, STROKE, DAMPING, FRICTION = range(9)
FRICTION_RATE, P_S, P_0, RT = 9, 10, 11, 12  # FRICTION_RATE = K_z / F [1/m]
SUPPLY, EXHAUST, VENT = 13, 19, 25  # offsets of the three orifices' coefficients
N_CONSTANTS = 31
# an orifice's six coefficients, from its offset: q = CHOKED·p_up, or
# SUBSONIC·p_up·sqrt(r^E1 - r^E2), or LINEAR·p_up·(1 - r) near r = 1 (see ecu.physics)
CHOKED, SUBSONIC, LINEAR, CRITICAL_RATIO, E1, E2 = range(6)

# Observer gains vector: Γ already chosen for the sample's position (30x inside the area)
L_Y, L_V, L_M, GAMMA_THETA, GAMMA_D, D_MIN, D_MAX, THETA_MIN, THETA_MAX = range(9)
N_GAINS = 9


class LoadBasis(NamedTuple):
    """φ(y): kind (0 saturating exp, 1 linear, 2 constant), gain, rate of each term."""

    kinds: np.ndarray
    gains: np.ndarray
    rates: np.ndarray


@njit
def orifice_flow(c: np.ndarray, o: int, p_up: float, p_down: float) -> float:
    """Signed mass flow [kg/s] from p_up to p_down [Pa] through the orifice at offset o."""
    sign = 1.0
    if p_up < p_down:
        p_up, p_down = p_down, p_up
        sign = -1.0
    if p_up <= 0.0:
        return 0.0
    r = p_down / p_up
    if r <= c[o + CRITICAL_RATIO]:
        q = c[o + CHOKED] * p_up
    elif r < LINEARISATION_RATIO:
        q = c[o + SUBSONIC] * p_up * math.sqrt(r ** c[o + E1] - r ** c[o + E2])
    else:
        q = c[o + LINEAR] * p_up * (1.0 - r)
    return sign * q


@njit
def load_term(kind: int, gain: float, rate: float, y: float) -> float:
    if kind == LOAD_SATURATING_EXP:
        return gain * (1.0 - math.exp(-rate * y))
    if kind == LOAD_LINEAR:
        return gain * y
    return gain


@njit
def load_force(kinds: np.ndarray, gains: np.ndarray, rates: np.ndarray, theta: np.ndarray,
               y: float) -> float:
    """φ(y)ᵀθ [N]."""
    total = 0.0
    for i in range(theta.shape[0]):
        total += theta[i] * load_term(kinds[i], gains[i], rates[i], y)
    return total


@njit
def load_and_friction(kinds: np.ndarray, gains: np.ndarray, rates: np.ndarray,
                      theta: np.ndarray, x: np.ndarray, y: float, coulomb_n: float) -> float:
    """The observer's load + damping + friction φ(y)ᵀθ̂ + D̂·v̂ + F·ẑ [N] at y [m], its
    state ``x`` = [ŷ, v̂, ẑ, m̂_A, m̂_B, D̂], F the Coulomb friction [N]."""
    return load_force(kinds, gains, rates, theta, y) + x[5] * x[1] + coulomb_n * x[2]


@njit
def load_basis_into(kinds: np.ndarray, gains: np.ndarray, rates: np.ndarray, y: float,
                    out: np.ndarray) -> None:
    """out = φ(y)."""
    for i in range(out.shape[0]):
        out[i] = load_term(kinds[i], gains[i], rates[i], y)


@njit
def end_stop(y: float, v: float, stroke: float) -> tuple[float, float]:
    """The end stops at 0 and ``stroke`` [m]: a piston that reaches one rests against it
    (an inelastic stop: y held at the stop, its velocity [m/s] into the stop zeroed). The
    plant's piston and the observer's estimate of it obey the same geometry."""
    if y <= 0.0:
        return 0.0, max(v, 0.0)
    if y >= stroke:
        return stroke, min(v, 0.0)
    return y, v


@njit
def observer_steps(x: np.ndarray, theta: np.ndarray, n: int, h: float, y: float, ydot: float,
                   supply_open: bool, exhaust_open: bool, adapting: bool,
                   c: np.ndarray, g: np.ndarray, kinds: np.ndarray, gains: np.ndarray,
                   rates: np.ndarray, phi_y: np.ndarray) -> None:
    """n explicit-Euler steps of eq. (8)-(10) with y, ẏ and the valves held.

    x = [ŷ, v̂, ẑ, m̂_A, m̂_B, D̂] and θ̂ are updated in place; φ(y) is ``phi_y``;
    g holds the gains (L_Y, L_V, L_M, GAMMA_THETA, GAMMA_D, D_MIN, D_MAX, THETA_MIN,
    THETA_MAX).
    """
    yh, vh, zh, m_a, m_b, d = x[0], x[1], x[2], x[3], x[4], x[5]
    v_a = volume_a(c, y)
    v_b = volume_b(c, y)
    speed = abs(ydot)
    decay = math.exp(-c[FRICTION_RATE] * speed * h)
    for _ in range(n):
        p_a = m_a * c[RT] / v_a
        p_b = m_b * c[RT] / v_b
        v_err = ydot - vh
        force = (-load_force(kinds, gains, rates, theta, yh) - d * vh - c[FRICTION] * zh
                 + c[AREA_A] * p_a - c[AREA_B] * p_b - c[AREA_ROD] * c[P_0] + g[L_V] * v_err)
        w_v = 0.0
        if supply_open:
            w_v += orifice_flow(c, SUPPLY, c[P_S], p_a)
        if exhaust_open:
            w_v -= orifice_flow(c, EXHAUST, p_a, c[P_0])
        w_r = orifice_flow(c, VENT, c[P_0], p_b)
        if adapting:
            for i in range(theta.shape[0]):
                theta[i] = min(max(theta[i] - h * g[GAMMA_THETA] * phi_y[i] * v_err,
                                   g[THETA_MIN]), g[THETA_MAX])
            d = min(max(d - h * g[GAMMA_D] * vh * v_err, g[D_MIN]), g[D_MAX])
        if speed > 0.0:
            z_ss = vh / speed
            zh = z_ss + (zh - z_ss) * decay
        else:
            zh = zh + c[FRICTION_RATE] * vh * h
        zh = min(max(zh, -1.0), 1.0)
        yh += h * (vh + g[L_Y] * (y - yh))
        vh += h * force / c[MASS]
        # the estimate cannot pass the end stops either: against a stop the stop takes the
        # model's force (without it, held at the stroke's end by ~2 kN of air, v̂ rose to
        # ~F/L_V and ŷ ran ~v̂/L_Y past the stroke, tripping the divergence check)
        yh, vh = end_stop(yh, vh, c[STROKE])
        m_a = max(m_a + h * (w_v + g[L_M] / v_a * v_err), 0.0)
        m_b += h * w_r
    x[0], x[1], x[2], x[3], x[4], x[5] = yh, vh, zh, m_a, m_b, d


# The observer's scalar state (``s``) and settings (``cfg``) vectors, beside x and θ̂:
S_Y_MEASURED, S_YDOT, S_ADAPTING, S_TICK, S_FILTER_POSITION, S_FILTER_VELOCITY = range(6)
N_OBSERVER_SCALARS = 6
CFG_ALPHA, CFG_BETA_OVER_T, CFG_PERIOD, CFG_MIN_SPEED, CFG_AREA_LO, CFG_AREA_HI = range(6)
CFG_SAMPLE_TICKS, CFG_DT = 6, 7
N_OBSERVER_SETTINGS = 8


@njit
def alpha_beta_update(f: np.ndarray, alpha: float, beta_over_t: float, period_s: float,
                      y: float, slots: int) -> float:
    """The alpha-beta filter (``ecu.observer.AlphaBetaFilter``) on f = [position, velocity]:
    x⁻ = x + slots·T·v;  r = y - x⁻;  x = x⁻ + α·r;  v = v + (β/T)/slots·r. Returns v."""
    predicted = f[0] + slots * period_s * f[1]
    residual = y - predicted
    f[0] = predicted + alpha * residual
    f[1] += beta_over_t / slots * residual
    return f[1]


@njit
def observer_update(x: np.ndarray, theta: np.ndarray, s: np.ndarray, cfg: np.ndarray,
                    c: np.ndarray, g: np.ndarray, g_area: np.ndarray, kinds: np.ndarray,
                    gains: np.ndarray, rates: np.ndarray, phi_y: np.ndarray,
                    q_due: np.ndarray, q_value: np.ndarray, q_state: np.ndarray,
                    y: float, tick: int, slots: int) -> None:
    """``AdaptiveObserver.update``: take the sample y [m] received at integration tick
    ``tick`` (``slots`` sample periods after the previous one): filter ẏ, gate the
    adaptation, and integrate eq. (8)-(10) from the tick the state stands at to
    tick + one sample period, y and ẏ held, the valves as the delay line (q_*) has them."""
    s[S_Y_MEASURED] = y
    ydot = alpha_beta_update(s[S_FILTER_POSITION:S_FILTER_VELOCITY + 1], cfg[CFG_ALPHA],
                             cfg[CFG_BETA_OVER_T], cfg[CFG_PERIOD], y, slots)
    s[S_YDOT] = ydot
    adapting = abs(ydot) >= cfg[CFG_MIN_SPEED]
    s[S_ADAPTING] = 1.0 if adapting else 0.0
    gv = g_area if cfg[CFG_AREA_LO] <= y <= cfg[CFG_AREA_HI] else g
    load_basis_into(kinds, gains, rates, y, phi_y)
    t = int(s[S_TICK])
    end = tick + int(cfg[CFG_SAMPLE_TICKS])
    while t < end:
        queue_advance(q_due, q_value, q_state, t)
        stop = min(end, queue_next_change(q_due, q_state, t))
        observer_steps(x, theta, stop - t, cfg[CFG_DT], y, ydot, q_state[Q_OPEN] != 0,
                       q_state[Q_OPEN + 1] != 0, adapting, c, gv, kinds, gains, rates, phi_y)
        t = stop
    s[S_TICK] = max(s[S_TICK], float(end))


@njit
def committed_air(p_a: float, c: np.ndarray, q_due: np.ndarray, q_value: np.ndarray,
                  q_state: np.ndarray, tick: int, horizon_ticks: int, dt: float) -> float:
    """Air [J of x3] the commands already sent move into chamber A over
    [tick, tick + horizon): R·T0·(n_supply·w(P_S, p̂_A) - n_exhaust·w(p̂_A, P_0))·h, at the
    present p̂_A [Pa], n the ticks each valve is open by the delay line."""
    supply_ticks = queue_open_ticks(q_due, q_value, q_state, 0, tick, tick + horizon_ticks)
    exhaust_ticks = queue_open_ticks(q_due, q_value, q_state, 1, tick, tick + horizon_ticks)
    q_in = orifice_flow(c, SUPPLY, c[P_S], p_a) if supply_ticks else 0.0
    q_out = orifice_flow(c, EXHAUST, p_a, c[P_0]) if exhaust_ticks else 0.0
    return (supply_ticks * q_in - exhaust_ticks * q_out) * dt * c[RT]


# estimates_check's verdicts
CREDIBLE, NOT_FINITE, BEYOND_STROKE, FAR_FROM_MEASURED, TOO_FAST = 0, 1, 2, 3, 4
PRESSURE_A_OUT, PRESSURE_B_OUT = 5, 6


@njit
def estimates_check(x: np.ndarray, theta: np.ndarray, s: np.ndarray, c: np.ndarray,
                    margin_m: float, max_error_m: float, max_speed_m_s: float,
                    max_pressure_pa: float) -> int:
    """Whether the observer's estimates are credible (CREDIBLE), else the first thing
    that is not: a non-finite value, ŷ beyond the stroke ± margin, ŷ more than max_error
    from the measured y, |v̂| above max_speed, p̂_A or p̂_B outside (0, max_pressure]
    (``ecu.core.EcuCore.diverged`` words it)."""
    if not math.isfinite(s[S_YDOT]):
        return NOT_FINITE
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return NOT_FINITE
    for i in range(theta.shape[0]):
        if not math.isfinite(theta[i]):
            return NOT_FINITE
    y = s[S_Y_MEASURED]
    if not -margin_m <= x[0] <= c[STROKE] + margin_m:
        return BEYOND_STROKE
    if abs(x[0] - y) > max_error_m:
        return FAR_FROM_MEASURED
    if abs(x[1]) > max_speed_m_s:
        return TOO_FAST
    if not 0.0 < pressure_a(x, c, y) <= max_pressure_pa:
        return PRESSURE_A_OUT
    if not 0.0 < pressure_b(x, c, y) <= max_pressure_pa:
        return PRESSURE_B_OUT
    return CREDIBLE


@njit
def volume_a(c: np.ndarray, y: float) -> float:
    """V_A(y) = V_A0 + A_A·y [m³]."""
    return c[V_A0] + c[AREA_A] * y


@njit
def volume_b(c: np.ndarray, y: float) -> float:
    """V_B(y) = V_B0 - A_B·y [m³]."""
    return c[V_B0] - c[AREA_B] * y


@njit
def back_force(c: np.ndarray, p_b: float) -> float:
    """Force of chamber B and the rod side: A_B·p_B + A_0·P_0 [N] (= A_A·P_0 at p_B = P_0)."""
    return c[AREA_B] * p_b + c[AREA_ROD] * c[P_0]


@njit
def pressure_a(x: np.ndarray, c: np.ndarray, y: float) -> float:
    """p̂_A = m̂_A·R·T0/V_A(y) [Pa], x the observer's state."""
    return x[3] * c[RT] / volume_a(c, y)


@njit
def pressure_b(x: np.ndarray, c: np.ndarray, y: float) -> float:
    """p̂_B = m̂_B·R·T0/V_B(y) [Pa]."""
    return x[4] * c[RT] / volume_b(c, y)


def pack_arrays(float_parts: list[np.ndarray], int_parts: list[np.ndarray]
                ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Lay 1-D arrays end to end in one float64 and one int64 array, so that a compiled
    function takes them as two arguments (numba's dispatcher costs ~0.2 µs per array
    argument on this class of machine; the ECU's sample step works on 18 arrays).

    Returns (floats, ints, float views, int views): each view shares the packed memory and
    holds a copy of its part; the owners of the parts take the views in their place. The
    head of ``ints`` is the layout: the offsets of the float parts (len + 1), then those of
    the int parts (``float_part`` / ``int_part`` read it).
    """
    nf, ni = len(float_parts), len(int_parts)
    f_off = np.cumsum([0] + [p.size for p in float_parts])
    i_off = nf + 1 + ni + 1 + np.cumsum([0] + [p.size for p in int_parts])
    floats = np.empty(int(f_off[-1]))
    ints = np.empty(int(i_off[-1]), dtype=np.int64)
    ints[:nf + 1] = f_off
    ints[nf + 1:nf + 2 + ni] = i_off
    f_views: list[np.ndarray] = [floats[f_off[k]:f_off[k + 1]] for k in range(nf)]
    i_views: list[np.ndarray] = [ints[i_off[k]:i_off[k + 1]] for k in range(ni)]
    for view, part in zip([*f_views, *i_views], [*float_parts, *int_parts], strict=True):
        view[:] = part.ravel()
    return floats, ints, f_views, i_views


@njit
def float_part(floats: np.ndarray, ints: np.ndarray, k: int) -> np.ndarray:
    """Float part k of ``pack_arrays``."""
    return floats[ints[k]:ints[k + 1]]


@njit
def int_part(ints: np.ndarray, n_float_parts: int, k: int) -> np.ndarray:
    """Int part k of ``pack_arrays`` with ``n_float_parts`` float parts."""
    return ints[ints[n_float_parts + 1 + k]:ints[n_float_parts + 2 + k]]
