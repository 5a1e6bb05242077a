"""Physics shared by the plant emulator and the ECU's model of it: pure functions of floats.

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

from ecu.params import ActuatorParams, ClutchLoadParams

LINEARISATION_RATIO = 0.999


class OrificeFlow:
    """Signed mass flow [kg/s] through an orifice of effective area C_dA [m²]."""

    def __init__(self, cda_m2: float, gas_constant: float, temperature_k: float,
                 kappa: float) -> None:
        self.cda_m2 = cda_m2
        rt = gas_constant * temperature_k
        self.critical_ratio = (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))
        self._choked = cda_m2 * math.sqrt(
            kappa / rt * (2.0 / (kappa + 1.0)) ** ((kappa + 1.0) / (kappa - 1.0))
        )
        self._subsonic = cda_m2 * math.sqrt(2.0 * kappa / (rt * (kappa - 1.0)))
        self._e1 = 2.0 / kappa
        self._e2 = (kappa + 1.0) / kappa
        r = LINEARISATION_RATIO
        self._linear_slope = self._subsonic * math.sqrt(r**self._e1 - r**self._e2) / (1.0 - r)

    def __call__(self, p_up: float, p_down: float) -> float:
        """Mass flow from ``p_up`` to ``p_down`` [Pa]; negative when p_down > p_up."""
        if p_up < p_down:
            return -self(p_down, p_up)
        if p_up <= 0.0:
            return 0.0
        r = p_down / p_up
        if r <= self.critical_ratio:
            return self._choked * p_up
        if r < LINEARISATION_RATIO:
            return self._subsonic * p_up * math.sqrt(r**self._e1 - r**self._e2)
        return self._linear_slope * p_up * (1.0 - r)


class ClutchLoad:
    """F_load(y) = φ(y)ᵀθ [N], with the basis functions of the parameter file."""

    def __init__(self, params: ClutchLoadParams) -> None:
        self.terms = params.basis
        self.theta = params.theta
        self.size = len(self.terms)

    def basis(self, y: float) -> list[float]:
        """φ(y) [N per unit θ], y in m."""
        out = []
        for t in self.terms:
            if t.kind == "saturating_exp":
                out.append(t.gain_n * (1.0 - math.exp(-t.rate_per_m * y)))
            elif t.kind == "linear":
                out.append(t.gain_n_per_m * y)
            else:
                out.append(t.gain_n)
        return out

    def force(self, y: float, theta: tuple[float, ...] | list[float] | None = None) -> float:
        """φ(y)ᵀθ [N]; θ defaults to the parameter file's (true) value."""
        th = self.theta if theta is None else theta
        return sum(p * t for p, t in zip(self.basis(y), th, strict=True))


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

    def volume_a(self, y: float) -> float:
        """V_A(y) = V_A0 + A_A·y [m³]."""
        return self.p.volume_a0_m3 + self.p.area_a_m2 * y

    def volume_b(self, y: float) -> float:
        """V_B(y) = V_B0 - A_B·y [m³]."""
        return self.p.volume_b0_m3 - self.p.area_b_m2 * y

    def valve_flow(self, p_a: float, supply_open: bool, exhaust_open: bool) -> float:
        """w_v: mass flow into chamber A [kg/s] = s·q_S(P_S→p_A) - e·q_E(p_A→P_0)."""
        w = 0.0
        if supply_open:
            w += self.supply(self.p.supply_pressure_pa, p_a)
        if exhaust_open:
            w -= self.exhaust(p_a, self.p.ambient_pressure_pa)
        return w

    def vent_flow(self, p_b: float) -> float:
        """w_r: mass flow into chamber B through its vent [kg/s], signed."""
        return self.vent(self.p.ambient_pressure_pa, p_b)

    def holding_pressure_a(self, y: float, theta: tuple[float, ...] | None = None) -> float:
        """p_A that holds y at rest with p_B = P_0 and no friction [Pa]:

        A_A·p_A = φ(y)ᵀθ + A_B·P_0 + A_0·P_0 = φ(y)ᵀθ + A_A·P_0.
        """
        return self.load.force(y, theta) / self.p.area_a_m2 + self.p.ambient_pressure_pa
