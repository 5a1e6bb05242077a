"""An independent high-accuracy integration of the paper's eq. (1), for checking the plant.

Written from the equations, in the pressure form (1d)-(1e) rather than the plant's mass form,
with its own orifice-flow formula (ISO-style choked / subsonic flow), and integrated by scipy's LSODA
at tight tolerances, segment by segment between valve switching instants (the command times
shifted by the valve delays), so the solver never steps across a discontinuity.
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
    """States [y, v, z, p_A, p_B] at ``t_eval`` for valve ``commands`` (t, supply, exhaust)."""
    a = params.actuator
    rt = a.gas_constant_j_per_kg_k * a.temperature_k
    kappa = a.heat_capacity_ratio
    basis = params.load.basis
    theta = params.load.theta

    def load(y: float) -> float:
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

    def rhs(_t: float, x: np.ndarray) -> list[float]:
        y, v, z, p_a, p_b = x
        v_a = a.volume_a0_m3 + a.area_a_m2 * y
        v_b = a.volume_b0_m3 - a.area_b_m2 * y
        w_v = 0.0
        if supply:
            w_v += orifice(a.supply_valve_cda_m2, a.supply_pressure_pa, p_a,
                           a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        if exhaust:
            w_v -= orifice(a.exhaust_valve_cda_m2, p_a, a.ambient_pressure_pa,
                           a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        w_r = orifice(a.vent_cda_m2, a.ambient_pressure_pa, p_b,
                      a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        a0 = a.area_a_m2 - a.area_b_m2
        dv = (-load(y) - a.damping_n_s_per_m * v - a.coulomb_friction_n * z
              + a.area_a_m2 * p_a - a.area_b_m2 * p_b - a0 * a.ambient_pressure_pa) / a.mass_kg
        dz = a.presliding_stiffness_n_per_m / a.coulomb_friction_n * (v - abs(v) * z)
        dpa = -a.area_a_m2 * v / v_a * p_a + rt / v_a * w_v
        dpb = a.area_b_m2 * v / v_b * p_b + rt / v_b * w_r
        return [v, dv, dz, dpa, dpb]

    x = np.array([y0, 0.0, z0, p_a0, p_b0])
    out = np.full((len(t_eval), 5), np.nan)
    bounds = [0.0] + [ev[0] for ev in events if 0 < ev[0] < t_end] + [t_end]
    ev_iter = iter(events)
    pending = next(ev_iter, None)
    for t_a, t_b in itertools.pairwise(bounds):
        while pending is not None and pending[0] <= t_a:
            if pending[1] == "s":
                supply = pending[2]
            else:
                exhaust = pending[2]
            pending = next(ev_iter, None)
        if t_b <= t_a:
            continue
        mask = (t_eval >= t_a) & (t_eval < t_b)
        seg_t = np.append(t_eval[mask], t_b)
        sol = solve_ivp(rhs, (t_a, t_b), x, method="LSODA", rtol=1e-10,
                        atol=[1e-12, 1e-10, 1e-10, 1e-4, 1e-4], t_eval=seg_t, max_step=1e-3)
        if not sol.success:
            raise RuntimeError(sol.message)
        out[mask] = sol.y[:, :-1].T
        x = sol.y[:, -1]
    return out
