"""Open-loop step tool: the plant alone, one valve command held for a whole duration."""

from __future__ import annotations

from dataclasses import dataclass

from ecu.params import ParameterSet
from sim_bus.plant import ClutchPlant, PlantOutputs

APPROACH_Z = {"rising": 1.0, "falling": -1.0, "none": 0.0}
VALVE_COMMANDS = {"supply": (True, False), "exhaust": (False, True), "hold": (False, False)}


@dataclass(frozen=True)
class OpenLoopResult:
    valve: str
    from_mm: float
    final: PlantOutputs
    #: time [s] at which the true position first crossed each of these positions [mm]
    crossings_s: dict[float, float | None]

    def as_dict(self) -> dict[str, object]:
        f = self.final
        return {
            "valve": self.valve,
            "from_mm": self.from_mm,
            "t_s": round(f.t_s, 9),
            "y_mm": f.y_m * 1e3,
            "v_m_s": f.v_m_s,
            "pA_bar": f.p_a_pa / 1e5,
            "pB_bar": f.p_b_pa / 1e5,
            "z": f.z,
            "crossings_s": {str(k): v for k, v in self.crossings_s.items()},
        }


def run_open_loop(params: ParameterSet, valve: str, duration_s: float, from_mm: float = 0.0,
                  noise: bool = False, seed: int = 0,
                  marks_mm: tuple[float, ...] = (), approach: str = "rising") -> OpenLoopResult:
    """Hold ``valve`` (supply / exhaust / hold) from t = 0 for ``duration_s``.

    The plant starts at rest at ``from_mm`` in static equilibrium, p_B = P_0 and p_A holding
    the load plus the friction force of the way it got there: ``approach`` ``rising``
    (pushed up by supply and stopped, z = +1), ``falling`` (z = -1) or ``none`` (z = 0). At
    0 mm the piston rests on its stop at ambient pressure (z = 0). The valve delays apply.
    The true position's first crossing of each of ``marks_mm`` is recorded.
    """
    if valve not in VALVE_COMMANDS:
        raise ValueError(f"valve must be one of {sorted(VALVE_COMMANDS)}, got {valve!r}")
    if duration_s <= 0:
        raise ValueError(f"duration must be positive, got {duration_s} s")
    if approach not in APPROACH_Z:
        raise ValueError(f"approach must be one of {sorted(APPROACH_Z)}, got {approach!r}")
    z0 = APPROACH_Z[approach] if from_mm > 0 else 0.0
    plant = ClutchPlant(params, seed=seed, noise=noise, y0_m=from_mm * 1e-3, z0=z0)
    supply, exhaust = VALVE_COMMANDS[valve]
    plant.set_inputs(supply, exhaust)
    h = params.simulation.integration_step_s
    n = round(duration_s / h)
    crossings: dict[float, float | None] = {m: None for m in marks_mm}
    y_prev = plant.y
    for k in range(n):
        plant.do_step(k * h, h)
        for m in marks_mm:
            crossed = (y_prev - m * 1e-3) * (plant.y - m * 1e-3) <= 0 and y_prev != plant.y
            if crossings[m] is None and crossed:
                crossings[m] = plant.t
        y_prev = plant.y
    return OpenLoopResult(valve=valve, from_mm=from_mm, final=plant.outputs(),
                          crossings_s=crossings)
