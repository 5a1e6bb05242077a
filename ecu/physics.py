"""The ECU's design model of the actuator (the paper's eq. (1)): pure functions of floats.
The plant emulator uses only its orifice coefficients (the same fact) and tabulates its
φ(y)ᵀθ load when no load table is given.

Sign convention (used everywhere in this project): y [m] is the piston position, 0 = clutch
engaged, increasing as air enters chamber A. The clutch load F_load(y) = φ(y)ᵀθ ≥ 0 pushes
the piston back towards y = 0, so it enters the force balance with a minus sign, as in
eq. (1b) of the paper (eq. (7b) and (14c) are written there with the opposite sign of θ;
this project uses the physical minus sign in all of them):

    M·dv/dt = -φ(y)ᵀθ - D·v - F·z + A_A·p_A - A_B·p_B - A_0·P_0

Chambers (isothermal, eq. (2)-(5)):  V_A(y) = V_A0 + A_A·y,  V_B(y) = V_B0 - A_B·y,
p = m·R·T0 / V.

Valve flow (ideal nozzle, κ = c_p/c_v), from p_up to p_down, r = p_down/p_up:

    choked (r ≤ r_c = (2/(κ+1))^(κ/(κ-1)) ≈ 0.528):
        q = C_dA·p_up·sqrt(κ/(R·T)·(2/(κ+1))^((κ+1)/(κ-1)))
    subsonic:
        q = C_dA·p_up·sqrt(2κ/(R·T·(κ-1))·(r^(2/κ) - r^((κ+1)/κ)))
    r in (r_lin, 1], r_lin = 0.999: linear in (1 - r) through the value at r_lin, because
    dq/dr is unbounded at r = 1 and the equations go stiff near equal pressures.

The valve set's mass flow into chamber A (kg/s), with the supply and exhaust bits s, e
(both may be open at once): w_v = s·q_S(P_S → p_A) - e·q_E(p_A → P_0). The chamber-B vent:
w_r = q_r(P_0 → p_B), signed (flows both ways).
"""

from __future__ import annotations

import math

import numpy as np

from ecu import kernels as k
from ecu.kernels import (
    LINEARISATION_RATIO,
    LOAD_CONSTANT,
    LOAD_LINEAR,
    LOAD_SATURATING_EXP,
    LoadBasis,
    load_basis_into,
    load_force,
    orifice_flow,
)
from ecu.params import ActuatorParams, ClutchLoadParams

_LOAD_KINDS = {"saturating_exp": LOAD_SATURATING_EXP, "linear": LOAD_LINEAR,
               "constant": LOAD_CONSTANT}


def orifice_coefficients(cda_m2: float, gas_constant: float, temperature_k: float,
                         kappa: float) -> np.ndarray:
    """The six coefficients (kernels.CHOKED ... E2) of the flow above for an area C_dA [m²]."""
    rt = gas_constant * temperature_k
    subsonic = cda_m2 * math.sqrt(2.0 * kappa / (rt * (kappa - 1.0)))
    e1, e2 = 2.0 / kappa, (kappa + 1.0) / kappa
    r = LINEARISATION_RATIO
    out = np.zeros(6)
    out[k.CHOKED] = cda_m2 * math.sqrt(
        kappa / rt * (2.0 / (kappa + 1.0)) ** ((kappa + 1.0) / (kappa - 1.0)))
    out[k.SUBSONIC] = subsonic
    out[k.LINEAR] = subsonic * math.sqrt(r**e1 - r**e2) / (1.0 - r)
    out[k.CRITICAL_RATIO] = (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))
    out[k.E1], out[k.E2] = e1, e2
    return out


class OrificeFlow:
    """Signed mass flow [kg/s] through an orifice of effective area C_dA [m²]."""

    def __init__(self, cda_m2: float, gas_constant: float, temperature_k: float,
                 kappa: float) -> None:
        self.coefficients = orifice_coefficients(cda_m2, gas_constant, temperature_k, kappa)

    def __call__(self, p_up: float, p_down: float) -> float:
        """Mass flow from ``p_up`` to ``p_down`` [Pa]; negative when p_down > p_up."""
        return float(orifice_flow(self.coefficients, 0, p_up, p_down))


class ClutchLoad:
    """F_load(y) = φ(y)ᵀθ [N], with the basis functions of the parameter file."""

    def __init__(self, params: ClutchLoadParams) -> None:
        self.terms = params.basis
        self.theta = np.array(params.theta, dtype=float)
        self.size = len(self.terms)
        self.kernel_basis = LoadBasis(
            kinds=np.array([_LOAD_KINDS[t.kind] for t in self.terms], dtype=np.int64),
            gains=np.array([t.gain_n_per_m if t.kind == "linear" else t.gain_n
                            for t in self.terms], dtype=float),
            rates=np.array([t.rate_per_m for t in self.terms], dtype=float),
        )

    def basis(self, y: float, out: np.ndarray | None = None) -> np.ndarray:
        """φ(y) [N per unit θ], y in m."""
        out = np.empty(self.size) if out is None else out
        b = self.kernel_basis
        load_basis_into(b.kinds, b.gains, b.rates, y, out)
        return out

    def force(self, y: float, theta: tuple[float, ...] | list[float] | np.ndarray | None = None
              ) -> float:
        """φ(y)ᵀθ [N]; θ defaults to the parameter file's (true) value."""
        th = self.theta if theta is None else np.asarray(theta, dtype=float)
        b = self.kernel_basis
        return float(load_force(b.kinds, b.gains, b.rates, th, y))


class ActuatorPhysics:
    """The actuator's constitutive relations, built once from the parameters."""

    def __init__(self, actuator: ActuatorParams, load: ClutchLoadParams) -> None:
        a = actuator
        self.p = a
        self.rt = a.gas_constant_j_per_kg_k * a.temperature_k
        kappa = a.heat_capacity_ratio
        self.supply = OrificeFlow(a.supply_valve_cda_m2, a.gas_constant_j_per_kg_k,
                                  a.temperature_k, kappa)
        self.exhaust = OrificeFlow(a.exhaust_valve_cda_m2, a.gas_constant_j_per_kg_k,
                                   a.temperature_k, kappa)
        self.vent = OrificeFlow(a.vent_cda_m2, a.gas_constant_j_per_kg_k, a.temperature_k, kappa)
        self.load = ClutchLoad(load)
        c = np.zeros(k.N_CONSTANTS)
        c[k.MASS], c[k.AREA_A], c[k.AREA_B], c[k.AREA_ROD] = (
            a.mass_kg, a.area_a_m2, a.area_b_m2, a.area_rod_m2)
        c[k.V_A0], c[k.V_B0], c[k.STROKE] = a.volume_a0_m3, a.volume_b0_m3, a.stroke_m
        c[k.DAMPING], c[k.FRICTION] = a.damping_n_s_per_m, a.coulomb_friction_n
        c[k.FRICTION_RATE] = a.presliding_stiffness_n_per_m / a.coulomb_friction_n
        c[k.P_S], c[k.P_0], c[k.RT] = a.supply_pressure_pa, a.ambient_pressure_pa, self.rt
        c[k.SUPPLY:k.SUPPLY + 6] = self.supply.coefficients
        c[k.EXHAUST:k.EXHAUST + 6] = self.exhaust.coefficients
        c[k.VENT:k.VENT + 6] = self.vent.coefficients
        #: the kernels' constants vector (layout in ecu.kernels)
        self.constants = c

    def volume_a(self, y: float) -> float:
        """V_A(y) = V_A0 + A_A·y [m³] (``ecu.kernels.volume_a``)."""
        return float(k.volume_a(self.constants, y))

    def volume_b(self, y: float) -> float:
        """V_B(y) = V_B0 - A_B·y [m³] (``ecu.kernels.volume_b``)."""
        return float(k.volume_b(self.constants, y))

    def mass_force_n(self, y: float, m_kg: float) -> float:
        """The force [N] an air mass m [kg] in chamber A at y [m] adds on the piston,
        isothermal: A_A·m·R·T0/V_A(y)."""
        return float(self.constants[k.AREA_A]) * m_kg * self.rt / self.volume_a(y)

    def air_force_n(self, y: float, m_a_kg: float, p_b_pa: float) -> float:
        """The net force of the air on the piston at y [m] with the air mass m_A [kg] in
        chamber A and p_B [Pa] in chamber B [N]; positive pushes it towards the stroke's end:

            A_A·m_A·R·T0/V_A(y) - A_B·p_B - A_0·P_0.
        """
        c = self.constants
        p_a = m_a_kg * self.rt / self.volume_a(y)
        return float(c[k.AREA_A] * p_a - k.back_force(c, p_b_pa))

    def rest_force_n(self, y: float, m_a_kg: float, p_b_pa: float,
                     theta: tuple[float, ...] | list[float] | np.ndarray) -> float:
        """The net force [N] on the piston at rest at y [m] with the air mass m_A [kg] in
        chamber A, p_B [Pa] in chamber B, the load φ(y)ᵀθ and no friction; positive pushes
        it towards the stroke's end: ``air_force_n`` - φ(y)ᵀθ.
        """
        return self.air_force_n(y, m_a_kg, p_b_pa) - self.load.force(y, theta)

    def holding_pressure_a(self, y: float, theta: tuple[float, ...] | None = None) -> float:
        """p_A that holds y at rest with p_B = P_0 and no friction [Pa]:

        A_A·p_A = φ(y)ᵀθ + A_B·P_0 + A_0·P_0 = φ(y)ᵀθ + A_A·P_0.
        """
        return self.load.force(y, theta) / self.p.area_a_m2 + self.p.ambient_pressure_pa
