"""The plant emulator: the truck actuator, a superset of the paper's eq. (1).

With every ``effects`` setting at its default this is the paper's 5th-order simulation model
(physical sign of the load, see ``ecu.physics``)::

    dy/dt     = v
    M·dv/dt   = -F_load(y) - D·v - F·z + A_A·p_A - A_B·p_B - A_0·P_0
    (F/K_z)·dz/dt = v - |v|·z
    dp_A/dt   = n/V_A(y)·(R·T0·w_v - p_A·A_A·v)         V_A(y) = V_A0 + A_A·y
    dp_B/dt   = n/V_B(y)·(R·T0·w_r + p_B·A_B·v)         V_B(y) = V_B0 - A_B·y
    dm_A/dt = w_v,  dm_B/dt = w_r                        (air bookkeeping)

with n = 1 (isothermal) and F_load(y) = φ(y)ᵀθ of the parameter file. The effects of a real
truck actuator (``effects`` section of the parameters, ``ecu.params.PlantEffects``):

* friction ``stick_slip`` (Karnopp): at v = 0 the seal holds the piston while the net force
  |F_net| ≤ F_s; moving, the friction is sgn(v)·(F_c + (F_s - F_c)·exp(-(v/v_s)²)) + D·v, and
  a velocity that crosses zero sticks. (The default is the paper's pre-sliding model.)
* air: polytropic exponent n in [1.0, 1.4] in the pressure equations above. The chamber
  temperature is not a state: the heat exchange is folded into n (a closed chamber keeps
  its pressure; there is no slow cooling after a fill), the inflow enters at T0 and the
  orifice coefficients use T0; the air masses are bookkeeping of the flows (with n > 1 they
  are no longer p·V/(R·T0)).
* valves: each switching edge acts after its delay + a seeded jitter, a whole number of
  integration steps drawn uniformly in [-j, +j]; the opening
  a in [0, 1] follows the delayed command u with a first-order lag, da/dt = (u - a)/τ, and
  the flow is a·q(p_up, p_down).
* supply: a line of volume V_L between a restriction C_dA_feed (fed from the reservoir at
  P_S) and the supply valve, dp_L/dt = R·T0/V_L·(q_feed(P_S → p_L) - w_s): the supply
  pressure sags while the valve is open and recovers.
* clutch load: a table of (position, force) points, linearly interpolated; without one, the
  parameter file's φ(y)ᵀθ tabulated at 0.05 mm.
* sensor: the reported position is quantise(y + drift·t + noise) with the resolution step.

Integration is explicit Euler at ``simulation.integration_step_s`` (0.1 ms; the loop is
``sim_bus.plant_kernels.actuator_steps``), except the pre-sliding state z, advanced by the
exact solution of (1c) for the step's v (K_z/F·|v|·h exceeds 2 above ~0.4 m/s).
End stops at y = 0 and y = stroke: inelastic, velocity into the stop set to zero. A valve in
``stuck`` (fault injection) is open or closed whatever it is commanded. Sensors: position
and chamber-A pressure with seeded white noise, sampled every 1 ms (sample-and-hold).

Co-simulation shape (as FMI): ``set_inputs``, ``do_step(t, h)``, ``outputs``,
``get_state`` / ``set_state``. The master computes t = t0 + k·h.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from mypy_extensions import mypyc_attr

from ecu import kernels
from ecu.params import ParameterSet
from ecu.physics import orifice_coefficients
from ecu.runner import NodeHalt
from ecu.valves import Snapshot as ValveSnapshot
from ecu.valves import ValveDelayLine, ValveQueue
from sim_bus import plant_kernels as pk

#: spacing of the table a φ(y)ᵀθ load is tabulated at [m]
LOAD_TABLE_STEP_M = 5e-5


def actuator_constants(params: ParameterSet) -> np.ndarray:
    """The kernel's constants vector (layout in ``sim_bus.plant_kernels``)."""
    a, fx = params.actuator, params.effects
    c = np.zeros(pk.N_CONSTANTS)
    c[pk.MASS], c[pk.AREA_A], c[pk.AREA_B], c[pk.AREA_ROD] = (
        a.mass_kg, a.area_a_m2, a.area_b_m2, a.area_rod_m2)
    c[pk.V_A0], c[pk.V_B0], c[pk.STROKE] = a.volume_a0_m3, a.volume_b0_m3, a.stroke_m
    c[pk.DAMPING], c[pk.COULOMB] = a.damping_n_s_per_m, a.coulomb_friction_n
    c[pk.FRICTION_RATE] = a.presliding_stiffness_n_per_m / a.coulomb_friction_n
    fr = fx.friction
    c[pk.STICK_SLIP] = 1.0 if fr.model == "stick_slip" else 0.0
    c[pk.STATIC] = fr.static_n(a.coulomb_friction_n)
    c[pk.STRIBECK_V] = fr.stribeck_velocity_m_s
    rt = a.gas_constant_j_per_kg_k * a.temperature_k
    c[pk.P_S], c[pk.P_0], c[pk.RT] = a.supply_pressure_pa, a.ambient_pressure_pa, rt
    c[pk.N_POLY] = fx.air.polytropic_exponent
    c[pk.LAG_S], c[pk.LAG_E] = fx.valves.supply_lag_s, fx.valves.exhaust_lag_s
    c[pk.LINE_VOLUME] = fx.supply.line_volume_m3
    for offset, cda in ((pk.SUPPLY, a.supply_valve_cda_m2), (pk.EXHAUST, a.exhaust_valve_cda_m2),
                        (pk.VENT, a.vent_cda_m2), (pk.FEED, fx.supply.feed_cda_m2)):
        c[offset:offset + 6] = orifice_coefficients(cda, a.gas_constant_j_per_kg_k,
                                                    a.temperature_k, a.heat_capacity_ratio)
    return c


def load_table(params: ParameterSet) -> tuple[np.ndarray, np.ndarray]:
    """The clutch load curve as (positions [m], forces [N]): the effects table, or the
    parameter file's φ(y)ᵀθ tabulated every LOAD_TABLE_STEP_M over the stroke (evaluated
    here from the file's basis terms, not by the ECU's model)."""
    table = params.effects.load.table
    if table:
        return (np.array([p[0] * 1e-3 for p in table]), np.array([p[1] for p in table]))
    ys = np.linspace(0.0, params.actuator.stroke_m,
                     round(params.actuator.stroke_m / LOAD_TABLE_STEP_M) + 1)
    forces = np.zeros_like(ys)
    for term, theta in zip(params.load.basis, params.load.theta, strict=True):
        if term.kind == "saturating_exp":
            forces += theta * term.gain_n * (1.0 - np.exp(-term.rate_per_m * ys))
        elif term.kind == "linear":
            forces += theta * term.gain_n_per_m * ys
        else:
            forces += theta * term.gain_n
    return ys, forces


@mypyc_attr(native_class=False)  # mypyc compiles no subclass of RuntimeError (ecu.native)
class PlantDivergedError(NodeHalt, RuntimeError):
    """A plant state left its physical domain; the message names the state and the time.
    A ``NodeHalt``: it ends the run (the J1939 layer does not swallow it)."""


@mypyc_attr(native_class=False)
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
    x: tuple[float, ...]
    totals: tuple[float, float, float]
    valves: ValveSnapshot
    last_command: tuple[bool, bool]
    y_measured_m: float
    p_a_measured_pa: float
    #: the sensor noise stream where its current block of draws began, and how many of
    #: the block were used (``ClutchPlant.NOISE_BLOCK``)
    rng_state: dict[str, Any] = field(compare=False)
    jitter_rng_state: dict[str, Any] = field(compare=False)
    noise_used: int = field(default=0, compare=False)


class ClutchPlant:
    """The truck actuator: eq. (1) and the ``effects``, valves, delays, end stops, sensors."""

    NOISE_BLOCK = 256  # sensor noise draws made at a time

    def __init__(self, params: ParameterSet, seed: int | np.integer = 0,
                 noise: bool | np.bool_ = True, y0_m: float = 0.0, z0: float = 0.0) -> None:
        # a numpy seed or flag as well as Python's (compiled, ecu.native, an int or bool
        # annotation refuses numpy's scalars)
        seed, noise = int(seed), bool(noise)
        self.params = params
        a, fx = params.actuator, params.effects
        self.dt = params.simulation.integration_step_s
        self.constants = actuator_constants(params)
        self.load_y, self.load_f = load_table(params)
        self.rt = a.gas_constant_j_per_kg_k * a.temperature_k
        self.valves = ValveDelayLine(round(a.supply_delay_s / self.dt),
                                     round(a.exhaust_delay_s / self.dt))
        self.jitter_ticks = round(fx.valves.delay_jitter_s / self.dt)
        self.sample_ticks = round(params.sensor.sample_period_s / self.dt)
        self.noise = noise
        self.position_sigma_m = math.sqrt(params.sensor.position_noise_variance_m2)
        self.pressure_sigma_pa = math.sqrt(params.sensor.pressure_noise_variance_pa2)
        self.resolution_m = fx.sensor.resolution_m
        self.drift_m_per_s = fx.sensor.drift_m_per_s
        self.rng = np.random.default_rng(seed)
        self._noise: list[float] = []  # the block of draws in use (``_normal``)
        self._noise_next = 0
        self._noise_state: dict[str, Any] = dict(self.rng.bit_generator.state)
        # the valve-delay jitter has its own stream: it never shifts the sensor noise
        self.jitter_rng = np.random.default_rng([seed, 0x7A1E])
        self.x = np.zeros(pk.N_STATES)
        self.totals = np.zeros(3)  # integrated supply, exhaust and vent flow [kg]
        #: the integration loop's arrays packed (``plant_kernels.F_*``, ``I_*``), as the
        #: compiled functions take them
        self.packed_floats, self.packed_ints = self._pack()
        self._last_command = (False, False)
        #: a valve stuck open (True) or closed (False) whatever it is commanded; None: follows
        self.stuck: dict[str, bool | None] = {"supply": None, "exhaust": None}
        self.tick = 0
        self.set_equilibrium(y0_m, z0)

    def _pack(self) -> tuple[np.ndarray, np.ndarray]:
        """The integration loop's arrays packed for ``plant_kernels.advance_packed`` (two
        arguments instead of eight); each attribute becomes a view of its part."""
        q = self.valves.queue
        floats, ints, f, i = kernels.pack_arrays(
            [self.x, self.constants, self.load_y, self.load_f, self.totals],
            [q.due, q.value, q.state])
        self.x, self.constants, self.load_y, self.load_f, self.totals = f
        self.valves.queue = ValveQueue(i[pk.I_QUEUE_DUE], i[pk.I_QUEUE_VALUE],
                                       i[pk.I_QUEUE_STATE])
        return floats, ints

    # ----------------------------------------------------------------- state
    def set_equilibrium(self, y_m: float, z: float = 0.0) -> None:
        """Put the piston at rest at ``y_m`` with friction state ``z`` in [-1, 1].

        p_B = P_0 and p_A balances the load and the friction force F·z:
        A_A·p_A = F_load(y) + F·z + A_A·P_0. z = +1 is a piston that was pushed up to y_m and
        stopped there (the usual way a held position is reached), z = -1 one that came down.
        At y_m = 0 the end stop carries the load and chamber A is vented, p_A = P_0 (a
        truck at key-on): a clutch with a preload F_load(0) > 0 lifts off only once the air
        let in has built A_A·(p_A - P_0) above it.
        """
        a = self.params.actuator
        if not 0.0 <= y_m <= a.stroke_m:
            raise ValueError(f"initial position {y_m} m is outside the stroke [0, {a.stroke_m}]")
        if not -1.0 <= z <= 1.0:
            raise ValueError(f"pre-sliding state z = {z} is outside [-1, 1]")
        x = self.x
        x[:] = 0.0
        x[pk.Y], x[pk.Z] = y_m, z
        x[pk.P_A] = a.ambient_pressure_pa if y_m == 0.0 else (
            self.load_force(y_m) / a.area_a_m2 + a.ambient_pressure_pa
            + a.coulomb_friction_n * z / a.area_a_m2)
        x[pk.P_B] = a.ambient_pressure_pa
        x[pk.M_A] = x[pk.P_A] * self.volume_a(y_m) / self.rt
        x[pk.M_B] = x[pk.P_B] * self.volume_b(y_m) / self.rt
        x[pk.P_LINE] = a.supply_pressure_pa
        self._sample()

    # the state, as named attributes over the kernel's array
    @property
    def y(self) -> float:
        return float(self.x[pk.Y])

    @y.setter
    def y(self, v: float) -> None:
        self.x[pk.Y] = v

    @property
    def v(self) -> float:
        return float(self.x[pk.V])

    @v.setter
    def v(self, v: float) -> None:
        self.x[pk.V] = v

    @property
    def z(self) -> float:
        return float(self.x[pk.Z])

    @z.setter
    def z(self, v: float) -> None:
        self.x[pk.Z] = v

    @property
    def p_a(self) -> float:
        return float(self.x[pk.P_A])

    @p_a.setter
    def p_a(self, v: float) -> None:
        self.x[pk.P_A] = v

    @property
    def p_b(self) -> float:
        return float(self.x[pk.P_B])

    @p_b.setter
    def p_b(self, v: float) -> None:
        self.x[pk.P_B] = v

    @property
    def m_a(self) -> float:
        return float(self.x[pk.M_A])

    @property
    def m_b(self) -> float:
        return float(self.x[pk.M_B])

    @property
    def supply_line_pa(self) -> float:
        return float(self.x[pk.P_LINE])

    @property
    def supplied_kg(self) -> float:
        return float(self.totals[0])

    @property
    def exhausted_kg(self) -> float:
        return float(self.totals[1])

    @property
    def vented_kg(self) -> float:
        return float(self.totals[2])

    @property
    def t(self) -> float:
        """Plant time [s] = tick · integration step."""
        return self.tick * self.dt

    def volume_a(self, y: float) -> float:
        """V_A(y) = V_A0 + A_A·y [m³]."""
        return self.params.actuator.volume_a0_m3 + self.params.actuator.area_a_m2 * y

    def volume_b(self, y: float) -> float:
        """V_B(y) = V_B0 - A_B·y [m³]."""
        return self.params.actuator.volume_b0_m3 - self.params.actuator.area_b_m2 * y

    def load_force(self, y: float) -> float:
        """The clutch load F_load(y) [N], pushing towards y = 0."""
        return float(pk.table_load(self.load_y, self.load_f, y))

    def load_and_friction_force_n(self) -> float:
        """F_load(y) + friction + D·v [N], the force the observer's φᵀθ̂ + D̂·v̂ + F·ẑ models;
        a stick-slip seal at rest holds the net pressure force."""
        return float(pk.load_and_friction(self.constants, self.load_y, self.load_f, self.x))

    def get_state(self) -> PlantSnapshot:
        return PlantSnapshot(
            tick=self.tick, x=tuple(float(v) for v in self.x),
            totals=(self.supplied_kg, self.exhausted_kg, self.vented_kg),
            valves=self.valves.snapshot(), last_command=self._last_command,
            y_measured_m=self.y_measured, p_a_measured_pa=self.p_a_measured,
            rng_state=dict(self._noise_state), noise_used=self._noise_next,
            jitter_rng_state=dict(self.jitter_rng.bit_generator.state))

    def set_state(self, s: PlantSnapshot) -> None:
        self.tick = s.tick
        self.x[:] = s.x
        self.totals[:] = s.totals
        self.valves.restore(s.valves)
        self._last_command = s.last_command
        self.y_measured, self.p_a_measured = s.y_measured_m, s.p_a_measured_pa
        self.rng.bit_generator.state = s.rng_state
        self._noise_state = dict(s.rng_state)
        self._noise = self.rng.standard_normal(self.NOISE_BLOCK).tolist() if s.noise_used else []
        self._noise_next = s.noise_used
        self.jitter_rng.bit_generator.state = s.jitter_rng_state

    # ----------------------------------------------------------------- co-simulation
    @property
    def commanded_valves(self) -> tuple[bool, bool]:
        """(supply, exhaust) as last commanded by ``set_inputs``."""
        return self._last_command

    def set_inputs(self, supply: bool, exhaust: bool, tick: int | None = None) -> None:
        """Command the valves now, or at integration ``tick`` (not before the plant's own:
        a command the next ``do_step`` reaches, which need not integrate up to it first);
        each acts after its response delay (and, with ``effects.valves.delay_jitter_s``, a
        seeded jitter on every switching edge)."""
        if tick is None:
            tick = self.tick
        elif tick < self.tick:
            raise CoSimulationError(f"a valve command at tick {tick}, but the plant is at tick "
                                    f"{self.tick}")
        supply, exhaust = bool(supply), bool(exhaust)
        jitter = [0, 0]
        if self.jitter_ticks:
            for i, (new, old) in enumerate(zip((supply, exhaust), self._last_command,
                                               strict=True)):
                if new != old:
                    jitter[i] = int(self.jitter_rng.integers(-self.jitter_ticks,
                                                             self.jitter_ticks + 1))
        self._last_command = (supply, exhaust)
        self.valves.command(tick, supply, exhaust, jitter[0], jitter[1])

    def do_step(self, t: float, h: float) -> None:
        """Advance from ``t`` (must be the plant's time) to ``t + h`` (a multiple of the step)."""
        if abs(t - self.t) > 1e-3 * self.dt:
            raise CoSimulationError(f"do_step at t = {t} s, but the plant is at {self.t} s")
        n = round(h / self.dt)
        if n < 1 or abs(n * self.dt - h) > 1e-6 * self.dt:
            raise CoSimulationError(
                f"step h = {h} s is not a positive multiple of the integration step {self.dt} s")
        end = self.tick + n
        stuck_supply, stuck_exhaust = self.stuck["supply"], self.stuck["exhaust"]
        stuck = (-1 if stuck_supply is None else int(stuck_supply),
                 -1 if stuck_exhaust is None else int(stuck_exhaust))
        while self.tick < end:
            self.tick = int(pk.advance_packed(self.packed_floats, self.packed_ints, self.tick,
                                              end, self.sample_ticks, self.dt, stuck[0],
                                              stuck[1]))
            if self.tick % self.sample_ticks == 0:
                self._check(self.t)
                self._sample()

    def outputs(self) -> PlantOutputs:
        return PlantOutputs(
            t_s=self.t, y_measured_m=self.y_measured, p_a_measured_pa=self.p_a_measured,
            y_m=self.y, v_m_s=self.v, z=self.z, p_a_pa=self.p_a, p_b_pa=self.p_b,
            supply_open=self.valves.supply_open, exhaust_open=self.valves.exhaust_open,
        )

    # ----------------------------------------------------------------- internals
    def _normal(self) -> float:
        """The sensor noise stream's next standard normal draw. Drawn ``NOISE_BLOCK`` at a
        time (a draw of one costs ~0.6 µs from Python, two per sample): the same numbers,
        in the same order, as one draw at a time."""
        if self._noise_next == len(self._noise):
            self._noise_state = dict(self.rng.bit_generator.state)
            self._noise = self.rng.standard_normal(self.NOISE_BLOCK).tolist()
            self._noise_next = 0
        self._noise_next += 1
        return self._noise[self._noise_next - 1]

    def _sample(self) -> None:
        y = self.y + self.drift_m_per_s * self.t
        p_a = self.p_a
        if self.noise:
            y += self.position_sigma_m * self._normal()
            p_a += self.pressure_sigma_pa * self._normal()
        if self.resolution_m > 0.0:
            y = round(y / self.resolution_m) * self.resolution_m
        self.y_measured = y
        self.p_a_measured = p_a

    def _check(self, t: float) -> None:
        """Raise PlantDivergedError if a state left its domain (checked every sample)."""
        x = self.x.tolist()  # one read of the state, not a property per value
        if math.isfinite(sum(x)) and x[pk.P_A] > 0.0 and x[pk.P_B] > 0.0:
            return  # the common case, without building the report
        checks = (("y", self.y), ("v", self.v), ("z", self.z), ("p_A", self.p_a),
                  ("p_B", self.p_b), ("m_A", self.m_a), ("m_B", self.m_b))
        for name, value in checks:
            if not math.isfinite(value):
                raise PlantDivergedError(f"plant state {name} = {value} at t = {t:.4f} s")
        for name, value in (("p_A", self.p_a), ("p_B", self.p_b)):
            if value <= 0.0:
                raise PlantDivergedError(
                    f"plant state {name} = {value:.1f} Pa is not positive at t = {t:.4f} s")
