"""An independent high-accuracy integration of the paper's eq. (1), for checking the plant.

Written from the equations, in the pressure form (1d)-(1e) rather than the plant's mass form,
with its own orifice-flow formula (ISO-style choked / subsonic flow), and integrated by scipy's LSODA
at tight tolerances, segment by segment between valve switching instants (the command times
shifted by the valve delays), so the solver never steps across a discontinuity.

The truck actuator's effects (``effects`` of the parameters) are written here again from
their equations: the polytropic exponent in the pressure equations, the valves' first-order
lag as two more states, the supply line as one more state, the load table by
``numpy.interp``, and stick-slip friction with a stuck phase that ends (an event) when the net
force reaches the break-away force and a sliding phase that ends when v returns to 0.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from scipy.integrate import solve_ivp

from ecu.params import ParameterSet


def orifice(cda: float, p_up: float, p_down: float, r_gas: float, t0: float,
            kappa: float) -> float:
    if p_up < p_down:
        return -orifice(cda, p_down, p_up, r_gas, t0, kappa)
    r = p_down / p_up
    crit = (2 / (kappa + 1)) ** (kappa / (kappa - 1))

    def subsonic(rr: float) -> float:
        return cda * p_up * math.sqrt(
            2 * kappa / (r_gas * t0 * (kappa - 1)) * (rr ** (2 / kappa) - rr ** ((kappa + 1) / kappa)))

    if r <= crit:
        return cda * p_up * math.sqrt(
            kappa / (r_gas * t0) * (2 / (kappa + 1)) ** ((kappa + 1) / (kappa - 1)))
    if r < 0.999:
        return subsonic(r)
    return subsonic(0.999) * (1 - r) / 0.001


def simulate_reference(params: ParameterSet, commands: list[tuple[float, bool, bool]],
                       t_end: float, y0: float, z0: float, p_a0: float, p_b0: float,
                       t_eval: np.ndarray) -> np.ndarray:
    """States [y, v, z, p_A, p_B, p_line, a_s, a_e] at ``t_eval`` for valve ``commands``
    (t, supply, exhaust); NaN after a stick-slip piston stopped (not modelled here)."""
    a = params.actuator
    fx = params.effects
    rt = a.gas_constant_j_per_kg_k * a.temperature_k
    kappa = a.heat_capacity_ratio
    basis = params.load.basis
    theta = params.load.theta
    n_poly = fx.air.polytropic_exponent
    table = fx.load.table
    stick_slip = fx.friction.model == "stick_slip"
    f_c = a.coulomb_friction_n
    f_s = fx.friction.static_n(f_c)
    v_s = fx.friction.stribeck_velocity_m_s
    table_y = np.array([p[0] * 1e-3 for p in table])
    table_f = np.array([p[1] for p in table])

    def load(y: float) -> float:
        if table:
            return float(np.interp(y, table_y, table_f))
        total = 0.0
        for term, th in zip(basis, theta, strict=True):
            if term.kind == "saturating_exp":
                total += th * term.gain_n * (1 - math.exp(-term.rate_per_m * y))
            elif term.kind == "linear":
                total += th * term.gain_n_per_m * y
            else:
                total += th * term.gain_n
        return total

    events: list[tuple[float, str, bool]] = []
    for t, s, e in commands:
        events.append((t + a.supply_delay_s, "s", s))
        events.append((t + a.exhaust_delay_s, "e", e))
    events.sort(key=lambda ev: ev[0])
    supply = exhaust = False
    stuck = stick_slip

    def pressure_force(y: float, p_a: float, p_b: float) -> float:
        return (a.area_a_m2 * p_a - a.area_b_m2 * p_b
                - (a.area_a_m2 - a.area_b_m2) * a.ambient_pressure_pa - load(y))

    def rhs(_t: float, x: np.ndarray) -> list[float]:
        y, v, z, p_a, p_b, p_line, a_s, a_e = x
        v_a = a.volume_a0_m3 + a.area_a_m2 * y
        v_b = a.volume_b0_m3 - a.area_b_m2 * y
        w_s = a_s * orifice(a.supply_valve_cda_m2, p_line, p_a,
                            a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        w_e = a_e * orifice(a.exhaust_valve_cda_m2, p_a, a.ambient_pressure_pa,
                            a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        w_r = orifice(a.vent_cda_m2, a.ambient_pressure_pa, p_b,
                      a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        if stick_slip:
            if stuck:
                v, dv = 0.0, 0.0
            else:
                friction = (math.copysign(f_c + (f_s - f_c) * math.exp(-(v / v_s) ** 2), v)
                            + a.damping_n_s_per_m * v)
                dv = (pressure_force(y, p_a, p_b) - friction) / a.mass_kg
            dz = 0.0
        else:
            dv = (pressure_force(y, p_a, p_b) - a.damping_n_s_per_m * v
                  - a.coulomb_friction_n * z) / a.mass_kg
            dz = a.presliding_stiffness_n_per_m / a.coulomb_friction_n * (v - abs(v) * z)
        dpa = n_poly / v_a * (rt * (w_s - w_e) - p_a * a.area_a_m2 * v)
        dpb = n_poly / v_b * (rt * w_r + p_b * a.area_b_m2 * v)
        dline = 0.0
        if fx.supply.line_volume_m3 > 0:
            w_feed = orifice(fx.supply.feed_cda_m2, a.supply_pressure_pa, p_line,
                             a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
            dline = rt / fx.supply.line_volume_m3 * (w_feed - w_s)

        def lag(target: float, opening: float, tau: float) -> float:
            return 0.0 if tau == 0 else (target - opening) / tau

        das = lag(float(supply), a_s, fx.valves.supply_lag_s)
        dae = lag(float(exhaust), a_e, fx.valves.exhaust_lag_s)
        return [v, dv, dz, dpa, dpb, dline, das, dae]

    def breakaway(_t: float, x: np.ndarray) -> float:
        return abs(pressure_force(x[0], x[3], x[4])) - f_s if stuck else 1.0

    def stops(_t: float, x: np.ndarray) -> float:
        return x[1] if not stuck else 1.0

    breakaway.terminal = True  # type: ignore[attr-defined]
    stops.terminal = True  # type: ignore[attr-defined]
    stops.direction = 0  # type: ignore[attr-defined]

    x = np.array([y0, 0.0, z0, p_a0, p_b0, a.supply_pressure_pa, 0.0, 0.0])
    out = np.full((len(t_eval), 8), np.nan)
    bounds = [0.0] + [ev[0] for ev in events if 0 < ev[0] < t_end] + [t_end]
    ev_iter = iter(events)
    pending = next(ev_iter, None)
    stopped = False
    for t_a, t_b in itertools.pairwise(bounds):
        while pending is not None and pending[0] <= t_a:
            if pending[1] == "s":
                supply = pending[2]
                if fx.valves.supply_lag_s == 0:
                    x[6] = float(supply)
            else:
                exhaust = pending[2]
                if fx.valves.exhaust_lag_s == 0:
                    x[7] = float(exhaust)
            pending = next(ev_iter, None)
        t = t_a
        while t < t_b and not stopped:
            mask = (t_eval >= t) & (t_eval < t_b)
            sol = solve_ivp(rhs, (t, t_b), x, method="LSODA", rtol=1e-10,
                            atol=[1e-12, 1e-10, 1e-10, 1e-4, 1e-4, 1e-4, 1e-10, 1e-10],
                            dense_output=True, max_step=1e-3,
                            events=[breakaway, stops] if stick_slip else None)
            if not sol.success:
                raise RuntimeError(sol.message)
            t_stop = sol.t[-1]
            inside = mask & (t_eval <= t_stop)
            if inside.any():
                out[inside] = sol.sol(t_eval[inside]).T
            x = sol.y[:, -1].copy()
            if stick_slip and sol.status == 1:  # an event ended the segment
                if stuck:
                    stuck = False  # broke away; the piston slides from here
                    x[1] = math.copysign(1e-9, pressure_force(x[0], x[3], x[4]))
                else:
                    stopped = True  # came to rest: the comparison ends here
            t = t_stop
        if stopped:
            break
    return out
