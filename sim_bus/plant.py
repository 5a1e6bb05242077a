"""The plant emulator: the paper's 5th-order simulation model of the clutch actuator.

Equations (paper eq. (1a)-(1e), physical sign of the load, see ``ecu.physics``)::

    dy/dt     = v
    M·dv/dt   = -φ(y)ᵀθ - D·v - F·z + A_A·p_A - A_B·p_B - A_0·P_0
    (F/K_z)·dz/dt = v - |v|·z
    dm_A/dt   = w_v(p_A, u(t - τ))            p_A = m_A·R·T0 / V_A(y)
    dm_B/dt   = w_r(p_B)                       p_B = m_B·R·T0 / V_B(y)

The pressure equations (1d)-(1e) are integrated in their mass form (eq. (2)-(3) and (6d)-(6e)
of the paper, the same model): the air mass then changes by exactly the integrated valve
flow, step by step. Integration is explicit Euler at ``simulation.integration_step_s``
(0.1 ms by default; the loop is ``ecu.kernels.plant_steps``), except the pre-sliding
state z: for the step's velocity v it is advanced by the exact solution of the linear equation (1c),
``z ← sgn(v) + (z - sgn(v))·exp(-(K_z/F)·|v|·h)``, because K_z/F·|v|·h exceeds 2 (explicit
Euler unstable) at piston speeds above ~0.4 m/s.

Valves: a command set at time t acts at t + 2 ms (supply) / t + 3.5 ms (exhaust); a valve
in ``stuck`` (fault injection) is open or closed whatever it is commanded.
End stops at y = 0 and y = stroke: inelastic, velocity into the stop set to zero.
Sensors: position and both pressures with seeded white noise, sampled every 1 ms
(sample-and-hold).

Co-simulation shape (as FMI): ``set_inputs``, ``do_step(t, h)``, ``outputs``,
``get_state`` / ``set_state``. The master computes t = t0 + k·h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ecu.kernels import plant_steps
from ecu.params import ParameterSet
from ecu.physics import ActuatorPhysics
from ecu.valves import ValveDelayLine


class PlantDivergedError(RuntimeError):
    """A plant state left its physical domain; the message names the state and the time."""


class CoSimulationError(RuntimeError):
    """do_step was called with a time or step the plant cannot honour."""


@dataclass(frozen=True)
class PlantOutputs:
    """What the sensors report (sample-and-hold) and the true state, SI units."""

    t_s: float
    y_measured_m: float
    p_a_measured_pa: float
    y_m: float
    v_m_s: float
    z: float
    p_a_pa: float
    p_b_pa: float
    supply_open: bool
    exhaust_open: bool


@dataclass(frozen=True)
class PlantSnapshot:
    """The complete plant state, for get_state / set_state (checkpoint, replay)."""

    tick: int
    y_m: float
    v_m_s: float
    z: float
    m_a_kg: float
    m_b_kg: float
    valves: tuple[bool, bool, tuple[tuple[int, bool], ...], tuple[tuple[int, bool], ...]]
    y_measured_m: float
    p_a_measured_pa: float
    rng_state: dict[str, Any] = field(compare=False)
    supplied_kg: float = 0.0
    exhausted_kg: float = 0.0
    vented_kg: float = 0.0


class ClutchPlant:
    """The actuator: the 5th-order model with valves, delays, end stops and noisy sensors."""

    def __init__(self, params: ParameterSet, seed: int = 0, noise: bool = True,
                 y0_m: float = 0.0, z0: float = 0.0) -> None:
        self.params = params
        self.physics = ActuatorPhysics(params.actuator, params.load)
        a = params.actuator
        self.dt = params.simulation.integration_step_s
        self.valves = ValveDelayLine(round(a.supply_delay_s / self.dt),
                                     round(a.exhaust_delay_s / self.dt))
        self.sample_ticks = round(params.sensor.sample_period_s / self.dt)
        self.noise = noise
        self.position_sigma_m = math.sqrt(params.sensor.position_noise_variance_m2)
        self.pressure_sigma_pa = math.sqrt(params.sensor.pressure_noise_variance_pa2)
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros(5)  # [y, v, z, m_A, m_B]
        self.totals = np.zeros(3)  # integrated supply, exhaust and vent flow [kg]
        #: a valve stuck open (True) or closed (False) whatever it is commanded; None: follows
        self.stuck: dict[str, bool | None] = {"supply": None, "exhaust": None}
        self.tick = 0
        self.set_equilibrium(y0_m, z0)

    # ----------------------------------------------------------------- state
    def set_equilibrium(self, y_m: float, z: float = 0.0) -> None:
        """Put the piston at rest at ``y_m`` with pre-sliding state ``z`` in [-1, 1].

        p_B = P_0 and p_A balances the load and the friction force F·z:
        A_A·p_A = φ(y)ᵀθ + F·z + A_A·P_0. z = +1 is a piston that was pushed up to y_m and
        stopped there (the usual way a held position is reached), z = -1 one that came down.
        """
        a = self.params.actuator
        if not 0.0 <= y_m <= a.stroke_m:
            raise ValueError(f"initial position {y_m} m is outside the stroke [0, {a.stroke_m}]")
        if not -1.0 <= z <= 1.0:
            raise ValueError(f"pre-sliding state z = {z} is outside [-1, 1]")
        ph = self.physics
        self.y = y_m
        self.v = 0.0
        self.z = z
        p_a = ph.holding_pressure_a(y_m) + a.coulomb_friction_n * z / a.area_a_m2
        self.m_a = p_a * ph.volume_a(y_m) / ph.rt
        self.m_b = a.ambient_pressure_pa * ph.volume_b(y_m) / ph.rt
        self._sample()

    # the state, as named attributes over the kernel's array
    y = property(lambda self: float(self.x[0]), lambda self, v: self.x.__setitem__(0, v))
    v = property(lambda self: float(self.x[1]), lambda self, v: self.x.__setitem__(1, v))
    z = property(lambda self: float(self.x[2]), lambda self, v: self.x.__setitem__(2, v))
    m_a = property(lambda self: float(self.x[3]), lambda self, v: self.x.__setitem__(3, v))
    m_b = property(lambda self: float(self.x[4]), lambda self, v: self.x.__setitem__(4, v))
    supplied_kg = property(lambda self: float(self.totals[0]))
    exhausted_kg = property(lambda self: float(self.totals[1]))
    vented_kg = property(lambda self: float(self.totals[2]))

    @property
    def t(self) -> float:
        """Plant time [s] = tick · integration step."""
        return self.tick * self.dt

    @property
    def p_a(self) -> float:
        return self.m_a * self.physics.rt / self.physics.volume_a(self.y)

    @property
    def p_b(self) -> float:
        return self.m_b * self.physics.rt / self.physics.volume_b(self.y)

    def get_state(self) -> PlantSnapshot:
        return PlantSnapshot(
            tick=self.tick, y_m=self.y, v_m_s=self.v, z=self.z, m_a_kg=self.m_a,
            m_b_kg=self.m_b, valves=self.valves.snapshot(),
            y_measured_m=self.y_measured, p_a_measured_pa=self.p_a_measured,
            rng_state=dict(self.rng.bit_generator.state), supplied_kg=self.supplied_kg,
            exhausted_kg=self.exhausted_kg, vented_kg=self.vented_kg,
        )

    def set_state(self, s: PlantSnapshot) -> None:
        self.tick, self.y, self.v, self.z = s.tick, s.y_m, s.v_m_s, s.z
        self.m_a, self.m_b = s.m_a_kg, s.m_b_kg
        self.valves.restore(s.valves)
        self.y_measured, self.p_a_measured = s.y_measured_m, s.p_a_measured_pa
        self.rng.bit_generator.state = s.rng_state
        self.totals[:] = (s.supplied_kg, s.exhausted_kg, s.vented_kg)

    # ----------------------------------------------------------------- co-simulation
    def set_inputs(self, supply: bool, exhaust: bool) -> None:
        """Command the valves now; each acts after its response delay."""
        self.valves.command(self.tick, supply, exhaust)

    def do_step(self, t: float, h: float) -> None:
        """Advance from ``t`` (must be the plant's time) to ``t + h`` (a multiple of the step)."""
        if abs(t - self.t) > 1e-3 * self.dt:
            raise CoSimulationError(f"do_step at t = {t} s, but the plant is at {self.t} s")
        n = round(h / self.dt)
        if n < 1 or abs(n * self.dt - h) > 1e-6 * self.dt:
            raise CoSimulationError(
                f"step h = {h} s is not a positive multiple of the integration step {self.dt} s")
        end = self.tick + n
        ph = self.physics
        while self.tick < end:
            supply_open, exhaust_open = self.valves.advance(self.tick)
            stuck_supply, stuck_exhaust = self.stuck["supply"], self.stuck["exhaust"]
            if stuck_supply is not None:
                supply_open = stuck_supply
            if stuck_exhaust is not None:
                exhaust_open = stuck_exhaust
            next_sample = (self.tick // self.sample_ticks + 1) * self.sample_ticks
            stop = min(end, next_sample, self.valves.next_change(self.tick))
            plant_steps(self.x, stop - self.tick, self.dt, supply_open, exhaust_open,
                        ph.constants, *ph.load.kernel_basis, ph.load.theta, self.totals)
            self.tick = stop
            if stop == next_sample:
                self._check(self.t)
                self._sample()

    def outputs(self) -> PlantOutputs:
        return PlantOutputs(
            t_s=self.t, y_measured_m=self.y_measured, p_a_measured_pa=self.p_a_measured,
            y_m=self.y, v_m_s=self.v, z=self.z, p_a_pa=self.p_a, p_b_pa=self.p_b,
            supply_open=self.valves.supply_open, exhaust_open=self.valves.exhaust_open,
        )

    # ----------------------------------------------------------------- internals
    def _sample(self) -> None:
        if self.noise:
            self.y_measured = self.y + self.position_sigma_m * float(self.rng.standard_normal())
            self.p_a_measured = self.p_a + self.pressure_sigma_pa * float(
                self.rng.standard_normal())
        else:
            self.y_measured = self.y
            self.p_a_measured = self.p_a

    def _check(self, t: float) -> None:
        """Raise PlantDivergedError if a state left its domain (checked every sample)."""
        checks = (("y", self.y), ("v", self.v), ("z", self.z),
                  ("m_A", self.m_a), ("m_B", self.m_b))
        for name, value in checks:
            if not math.isfinite(value):
                raise PlantDivergedError(f"plant state {name} = {value} at t = {t:.4f} s")
        for name, value in (("p_A", self.p_a), ("p_B", self.p_b)):
            if value <= 0.0:
                raise PlantDivergedError(
                    f"plant state {name} = {value:.1f} Pa is not positive at t = {t:.4f} s")
