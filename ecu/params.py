"""Parameters as data: YAML loaded into frozen, validated dataclasses.

Every field carries its unit in its name (``mass_kg``, ``supply_delay_s``) and a range in its
metadata. Loading checks, and names the file and the dotted key of, every

* unknown key (a typo is never silently ignored),
* missing key,
* wrong type (a number where a list belongs, ``true`` where a number belongs, ...),
* value out of range, and cross-field inconsistencies (chamber B volume vanishing inside
  the stroke, valve delays not a multiple of the integration step, ...).

Single values can be overridden by dotted keys (``actuator.coulomb_friction_n=150``), from a
command line or a scenario file, before validation, so an override is checked like the file.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import re
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.resources import files
from pathlib import Path
from typing import Any

import yaml

DEFAULT_PARAMETER_FILE = Path(str(files("ecu") / "data" / "actuator.yaml"))


class ParameterError(ValueError):
    """A parameter file or override is wrong; the message names the file and the key."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        super().__init__(f"{source}: {key}: {problem}")


def _num(lo: float | None = None, hi: float | None = None, unit: str = "", lo_open: bool = False,
         doc: str = "") -> dict[str, Any]:
    """Metadata of a float field with a range [lo, hi] (``lo_open``: lo excluded)."""
    return {"lo": lo, "hi": hi, "unit": unit, "lo_open": lo_open, "doc": doc}


@dataclass(frozen=True)
class ActuatorParams:
    """The physical actuator: eq. (1) of the paper; the values and their sources are in the
    comments of ``ecu/data/actuator.yaml``."""

    mass_kg: float = field(metadata=_num(0.0, 1000.0, "kg", True, "M, piston + rod + reflected mass"))
    area_a_m2: float = field(metadata=_num(0.0, 1.0, "m^2", True, "A_A, chamber A piston area"))
    area_b_m2: float = field(metadata=_num(0.0, 1.0, "m^2", True, "A_B, chamber B (rod side) area"))
    volume_a0_m3: float = field(metadata=_num(0.0, 1.0, "m^3", True, "V_A0, chamber A volume at y = 0"))
    volume_b0_m3: float = field(metadata=_num(0.0, 1.0, "m^3", True, "V_B0, chamber B volume at y = 0"))
    stroke_m: float = field(metadata=_num(0.0, 0.5, "m", True, "L, end stop at y = L"))
    damping_n_s_per_m: float = field(metadata=_num(0.0, 1e6, "N s/m", False, "D, viscous damping"))
    coulomb_friction_n: float = field(metadata=_num(0.0, 1e5, "N", True, "F, Coulomb friction"))
    presliding_stiffness_n_per_m: float = field(metadata=_num(0.0, 1e10, "N/m", True, "K_z"))
    supply_pressure_pa: float = field(metadata=_num(0.0, 5e6, "Pa", True, "P_S, absolute"))
    ambient_pressure_pa: float = field(metadata=_num(0.0, 5e6, "Pa", True, "P_0, absolute"))
    temperature_k: float = field(metadata=_num(150.0, 1000.0, "K", False, "T_0, isothermal"))
    gas_constant_j_per_kg_k: float = field(metadata=_num(0.0, 1e4, "J/(kg K)", True, "R of air"))
    heat_capacity_ratio: float = field(metadata=_num(1.0, 2.0, "", True, "kappa, for the orifice flow"))
    supply_valve_cda_m2: float = field(metadata=_num(0.0, 1e-3, "m^2", True, "C_d A_v of the supply valve"))
    exhaust_valve_cda_m2: float = field(metadata=_num(0.0, 1e-3, "m^2", True, "C_d A_v, exhaust valve"))
    vent_cda_m2: float = field(metadata=_num(0.0, 1e-3, "m^2", False, "C_d A_r of the chamber-B vent"))
    supply_delay_s: float = field(metadata=_num(0.0, 0.1, "s", False, "supply valve response delay"))
    exhaust_delay_s: float = field(metadata=_num(0.0, 0.1, "s", False, "exhaust valve response delay"))
    command_timeout_s: float = field(default=0.003, metadata=_num(
        0.0, 1.0, "s", True, "the actuator closes both valves when no valid ValveCommand "
        "arrived for this long (its own watchdog)"))

    @property
    def area_rod_m2(self) -> float:
        """A_0 = A_A - A_B: with both chambers at P_0 the pressure forces cancel."""
        return self.area_a_m2 - self.area_b_m2


@dataclass(frozen=True)
class LoadTerm:
    """One basis function φ_i(y) of the clutch load φ(y)ᵀθ [N, y in m].

    kinds: ``saturating_exp``: gain_n · (1 - exp(-rate_per_m · y));
    ``linear``: gain_n_per_m · y; ``constant``: gain_n.
    """

    kind: str = field(metadata={"choices": ("saturating_exp", "linear", "constant")})
    gain_n: float = field(default=0.0, metadata={"lo": -1e6, "hi": 1e6, "unit": "N"})
    rate_per_m: float = field(default=0.0, metadata={"lo": 0.0, "hi": 1e6, "unit": "1/m"})
    gain_n_per_m: float = field(default=0.0, metadata={"lo": -1e9, "hi": 1e9, "unit": "N/m"})


@dataclass(frozen=True)
class ClutchLoadParams:
    """The clutch load characteristic: F_load(y) = φ(y)ᵀθ, pushing the piston towards y = 0."""

    basis: tuple[LoadTerm, ...]
    theta: tuple[float, ...] = field(metadata={"lo": -1e3, "hi": 1e3})


@dataclass(frozen=True)
class SensorParams:
    """Sensor noise and sampling (paper section 2.1)."""

    position_noise_variance_m2: float = field(metadata=_num(0.0, 1e-6, "m^2"))
    pressure_noise_variance_pa2: float = field(metadata=_num(0.0, 1e8, "Pa^2"))
    sample_period_s: float = field(metadata=_num(0.0, 1.0, "s", True))


@dataclass(frozen=True)
class SimulationParams:
    """Numerical settings of the plant emulator."""

    integration_step_s: float = field(metadata=_num(0.0, 0.01, "s", True, "explicit Euler step"))


@dataclass(frozen=True)
class ObserverParams:
    """The adaptive observer, eq. (8)-(10): the paper's gains, but l_v (ten times the
    paper's, see docs/choices.md) and l_m (sized here, see the parameter file)."""

    l_y_per_s: float = field(metadata=_num(0.0, 1e6, "1/s", False, "position injection gain l_y"))
    l_v_n_s_per_m: float = field(metadata=_num(0.0, 1e7, "N s/m", False, "velocity injection gain l_v"))
    l_m_kg_m2: float = field(metadata=_num(0.0, 1.0, "kg m^2", False, "air-mass injection gain l_m"))
    gamma_theta: float = field(metadata=_num(0.0, 1e6, "1/(N m/s) per s", False, "Γ = gamma_theta·I"))
    gamma_theta_area_factor: float = field(metadata=_num(1.0, 1e4, "", False, "Γ multiplier inside the area"))
    gamma_area_m: tuple[float, ...] = field(metadata={"lo": 0.0, "hi": 0.5, "unit": "m"})
    gamma_d: float = field(metadata=_num(0.0, 1e12, "", False, "γ_D"))
    adaptation_min_speed_m_s: float = field(metadata=_num(0.0, 1.0, "m/s", False,
                                           "adaptation frozen while |dy/dt| is below this"))
    theta0: tuple[float, ...] = field(metadata={"lo": -1e3, "hi": 1e3})
    d0_n_s_per_m: float = field(metadata=_num(0.0, 1e6, "N s/m", False, "initial D estimate"))
    d_min_n_s_per_m: float = field(metadata=_num(0.0, 1e6, "N s/m", False, "projection bound of D estimate"))
    d_max_n_s_per_m: float = field(metadata=_num(0.0, 1e6, "N s/m", True, "projection bound of D estimate"))
    velocity_filter_alpha: float = field(metadata=_num(0.0, 1.0, "", True, "alpha-beta filter position gain"))
    velocity_filter_beta: float = field(metadata=_num(0.0, 2.0, "", True, "alpha-beta filter velocity gain"))
    transport_delay_s: float = field(metadata=_num(0.0, 0.01, "s", False,
                                    "bus latency from a position sample to the valve frame "
                                    "acting, added to the valve delays"))
    theta_bounds: tuple[float, ...] = field(default=(-20.0, 20.0), metadata={
        "lo": -1e3, "hi": 1e3, "doc": "projection: every θ̂_i is kept in [low, high]"})


@dataclass(frozen=True)
class ControllerParams:
    """The dual-mode switched controller, eq. (11)-(14); the paper gives none of these."""

    stiffness_ratio: float = field(metadata=_num(0.0, 100.0, "", True,
                                                 "backstepping stiffness D k + M k^2 over the "
                                                 "actuator's own stiffness at the target"))
    lambda2: float = field(metadata=_num(0.0, 1e6, "", True, "sliding surface weight of x3 error"))
    alpha2_j_kg: float = field(metadata=_num(0.0, 1e9, "J kg", False, "sliding surface weight of ln(V/V*)"))
    omega1_position_m: float = field(metadata=_num(0.0, 0.1, "m", True, "Ω1: |ξ1| below this"))
    omega1_velocity_m_s: float = field(metadata=_num(0.0, 10.0, "m/s", True, "Ω1: |dy/dt| below this"))
    pulse_deadband_fraction: float = field(metadata=_num(0.0, 10.0, "", False,
                                          "|ξ3| below this fraction of one 1 ms valve pulse's "
                                          "air counts as ξ3 = 0"))
    hold_enter_m: float = field(metadata=_num(0.0, 0.01, "m", True, "valves closed within this, at rest"))
    hold_exit_m: float = field(metadata=_num(0.0, 0.01, "m", True, "control resumes outside this error"))
    rest_speed_m_s: float = field(metadata=_num(0.0, 1.0, "m/s", True, "at rest below this speed"))
    detune_reversals: int = field(metadata={"doc": "valve reversals per detuning step"})
    detune_factor: float = field(metadata=_num(0.0, 1.0, "", True, "k multiplier per step"))
    anticipation_s: float = field(metadata=_num(0.0, 1.0, "s", False,
                                                "horizon of the coasting position x1 + ẏ·t"))
    nudge_interval_s: float = field(metadata=_num(0.0, 1.0, "s", True,
                                                  "moving, not going to reach the band: one "
                                                  "pulse per this, once the last has acted"))
    precise_area_m: tuple[float, ...] = field(metadata={"lo": 0.0, "hi": 0.5, "unit": "m"})
    relaxed_hold_enter_m: float = field(metadata=_num(0.0, 0.01, "m", True,
                                                      "hold_enter_m for targets outside the area"))
    relaxed_hold_exit_m: float = field(metadata=_num(0.0, 0.01, "m", True,
                                                     "hold_exit_m for targets outside the area"))
    hold_tracks_back_pressure: bool = field(default=True, metadata={
        "doc": "in HOLD, pulses that keep A_A·p_A - A_B·p_B as it was on entering HOLD while "
               "chamber B relaxes through its vent"})
    creep_horizon_s: float = field(default=0.0, metadata=_num(
        0.0, 10.0, "s", False, "a piston moving towards the target that at its speed "
        "would still be more than half Ω1's radius short of it after this time (outside Ω1: "
        "Ω1's radius) gets a pulse every sample (0: off)"))
    stuck_load_rate_n_per_s: float = field(default=0.0, metadata=_num(
        0.0, 1e7, "N/s", False, "at rest outside the band (a seal holding the piston): the "
        "nudges come as often as this rate of air force allows, in flight or not (0: as when "
        "moving)"))


@dataclass(frozen=True)
class SafetyParams:
    """The ECU's fault detection and reactions (``ecu.safety``); every field has a default,
    so a parameter file may leave the section out."""

    watchdog_s: float = field(default=0.003, metadata=_num(
        0.0, 1.0, "s", True, "valves closed when no accepted position sample came for this long"))
    request_timeout_s: float = field(default=0.1, metadata=_num(
        0.0, 100.0, "s", True, "REQUEST_TIMEOUT when no accepted PositionRequest came for this long"))
    request_timeout_action: str = field(default="close", metadata={
        "choices": ("close", "keep"),
        "doc": "on a request timeout: close the valves and disarm, or keep the last target"})
    position_margin_m: float = field(default=0.0005, metadata=_num(
        0.0, 0.01, "m", False, "a position sample beyond the stroke by more than this is implausible"))
    max_position_rate_m_s: float = field(default=0.5, metadata=_num(
        0.0, 100.0, "m/s", True, "the fastest the piston can move: a bigger jump between samples "
        "is implausible"))
    position_jump_margin_m: float = field(default=0.0002, metadata=_num(
        0.0, 0.01, "m", False, "allowance for sensor noise on top of the rate limit"))
    max_position_jump_m: float = field(default=0.003, metadata=_num(
        0.0, 0.1, "m", True, "cap of the rate-limit allowance after a long gap (a bigger jump "
        "from the last accepted sample is never accepted; re-arming re-synchronises)"))
    position_resync_s: float = field(default=0.1, metadata=_num(
        0.0, 10.0, "s", True, "rejected samples steady among themselves this long re-synchronise "
        "the rate limit to them (a latched IMPLAUSIBLE_POSITION)"))
    pressure_expiry_samples: int = field(default=2, metadata={
        "doc": "a pressure-sensor reading is used for this many position sample periods"})
    pressure_min_pa: float = field(default=5.0e4, metadata=_num(
        0.0, 1e7, "Pa", False, "plausible absolute chamber pressure, lower bound"))
    pressure_max_pa: float = field(default=1.2e6, metadata=_num(
        0.0, 1e7, "Pa", True, "plausible absolute chamber pressure, upper bound (chamber A "
        "cannot hold more than the supply; not below actuator.supply_pressure_pa)"))
    max_estimated_speed_m_s: float = field(default=5.0, metadata=_num(
        0.0, 1e3, "m/s", True, "an estimate beyond this speed has diverged"))
    max_estimated_pressure_pa: float = field(default=3.0e6, metadata=_num(
        0.0, 1e8, "Pa", True, "an estimated pressure beyond this (or not positive) has diverged"))
    max_position_error_m: float = field(default=0.005, metadata=_num(
        0.0, 1.0, "m", True, "a position estimate this far from the measured position has diverged"))
    estimate_margin_m: float = field(default=0.005, metadata=_num(
        0.0, 1.0, "m", True, "a position estimate beyond the stroke by more than this has diverged"))
    not_following_settle_s: float = field(default=0.05, metadata=_num(
        0.0, 10.0, "s", True, "valves closed this long (after their delays): the piston must be "
        "at rest"))
    not_following_speed_m_s: float = field(default=0.02, metadata=_num(
        0.0, 10.0, "m/s", True, "moving faster than this with the valves closed and settled: "
        "NOT_FOLLOWING"))
    not_following_travel_m: float = field(default=0.001, metadata=_num(
        0.0, 0.1, "m", False, "... and travelled this far that way (more than a stick-slip "
        "jump)"))
    not_following_coast_speed_m_s: float = field(default=0.05, metadata=_num(
        0.0, 10.0, "m/s", False, "a rise that the air already in chamber A could explain is "
        "excused only below this speed (a coast on that air: 25-35 mm/s; a supply stuck open "
        "drives the piston faster: 100-160 mm/s in the shipped stuck-supply scenario)"))
    air_leak_window_s: float = field(default=0.2, metadata=_num(
        0.0, 10.0, "s", True, "AIR_LEAK: the supply's share of the samples of this window of a "
        "steady hold is judged"))
    air_leak_supply_fraction: float = field(default=0.25, metadata=_num(
        0.0, 1.0, "", True, "... this share or more, with the exhaust never commanded: air is "
        "leaving chamber A (healthy holds: 8 % at most; an exhaust stuck open: 35-67 %)"))
    air_leak_band_m: float = field(default=0.001, metadata=_num(
        0.0, 0.1, "m", True, "... while the piston is not this far above the target, nor "
        "has risen this far over the window (an approach)"))
    air_leak_settle_s: float = field(default=0.1, metadata=_num(
        0.0, 10.0, "s", False, "... and the target has stood this long (the approach is over)"))
    air_leak_target_tolerance_m: float = field(default=5e-5, metadata=_num(
        0.0, 0.01, "m", False, "... moving by no more than this (a controller's rounding)"))
    air_leak_back_pressure_pa: float = field(default=5e3, metadata=_num(
        0.0, 1e6, "Pa", True, "... and the observer's p̂_B this close to ambient (while chamber "
        "B relaxes after a stroke the hold needs air)"))
    no_response_band_m: float = field(default=5e-5, metadata=_num(
        0.0, 0.01, "m", True, "NO_RESPONSE: while the reading stays within this of where it "
        "settled ..."))
    no_response_force_n: float = field(default=1200.0, metadata=_num(
        0.0, 1e6, "N", True, "... the estimated air force on the piston changes by this or "
        "more the way ŷ goes ..."))
    no_response_growth_m: float = field(default=0.001, metadata=_num(
        0.0, 0.1, "m", True, "... and the observer's |ŷ - y| grows by this or more: the air "
        "the ECU moved did not move the reading"))
    no_response_end_margin_m: float = field(default=0.001, metadata=_num(
        0.0, 0.1, "m", False, "... judged only this far short of the stroke's end (the end "
        "stop takes up any excess of air)"))


@dataclass(frozen=True)
class FrictionEffect:
    """The piston seal's friction in the emulated actuator."""

    model: str = field(default="presliding", metadata={
        "choices": ("presliding", "stick_slip"),
        "doc": "presliding: the paper's eq. (1c) with F and K_z of the actuator section; "
        "stick_slip: static friction, Stribeck curve down to Coulomb, viscous D (Karnopp)"})
    static_friction_n: float | None = field(default=None, metadata=_num(
        0.0, 1e5, "N", False, "stick_slip: break-away force F_s >= coulomb_friction_n "
        "(default: 1.5 x coulomb_friction_n)"))
    stribeck_velocity_m_s: float = field(default=0.01, metadata=_num(
        0.0, 10.0, "m/s", True, "stick_slip: F_c + (F_s - F_c) exp(-(v/v_s)^2)"))

    def static_n(self, coulomb_n: float) -> float:
        """F_s [N]: the given break-away force, or 1.5 x the Coulomb friction F_c."""
        return self.static_friction_n if self.static_friction_n is not None else 1.5 * coulomb_n


@dataclass(frozen=True)
class AirEffect:
    """The chamber air in the emulated actuator."""

    polytropic_exponent: float = field(default=1.0, metadata=_num(
        1.0, 1.4, "", False, "n of dp/dt = n/V (R T0 w - p dV/dt); 1.0 = the paper's isothermal, "
        "1.4 = adiabatic"))


@dataclass(frozen=True)
class ValveEffect:
    """The solenoid valves of the emulated actuator."""

    supply_lag_s: float = field(default=0.0, metadata=_num(
        0.0, 0.05, "s", False, "first-order opening/closing time constant after the delay"))
    exhaust_lag_s: float = field(default=0.0, metadata=_num(
        0.0, 0.05, "s", False, "first-order opening/closing time constant after the delay"))
    delay_jitter_s: float = field(default=0.0, metadata=_num(
        0.0, 0.01, "s", False, "each switching edge acts after its delay + U(-j, +j), seeded"))


@dataclass(frozen=True)
class SupplyEffect:
    """The air supply of the emulated actuator."""

    line_volume_m3: float = field(default=0.0, metadata=_num(
        0.0, 0.1, "m^3", False, "volume between the reservoir restriction and the supply valve; "
        "0 = an ideal source at supply_pressure_pa (the paper)"))
    feed_cda_m2: float = field(default=2.0e-5, metadata=_num(
        0.0, 1e-3, "m^2", True, "C_d A of the restriction that refills the line from the "
        "reservoir at supply_pressure_pa"))


@dataclass(frozen=True)
class LoadEffect:
    """The clutch spring of the emulated actuator."""

    table: tuple[tuple[float, ...], ...] = field(default=(), metadata={
        "doc": "[[position_mm, force_n], ...] with increasing positions and forces >= 0 (the "
        "spring pushes the piston back), interpolated linearly (held flat beyond the ends); "
        "empty = the load section's phi(y)^T theta"})


@dataclass(frozen=True)
class SensorEffect:
    """The position sensor of the emulated actuator (its noise is the sensor section's)."""

    resolution_m: float = field(default=0.0, metadata=_num(
        0.0, 0.001, "m", False, "quantisation step of the reported position; 0 = none"))
    drift_m_per_s: float = field(default=0.0, metadata=_num(
        -0.01, 0.01, "m/s", False, "slow offset growing linearly with time"))


@dataclass(frozen=True)
class PlantEffects:
    """How the emulated truck actuator differs from the paper's eq. (1), the ECU's design model.

    Read by the plant emulator only (``sim_bus.plant``); every default is the paper's
    behaviour, so a file without this section emulates the paper's actuator."""

    friction: FrictionEffect = field(default_factory=FrictionEffect)
    air: AirEffect = field(default_factory=AirEffect)
    valves: ValveEffect = field(default_factory=ValveEffect)
    supply: SupplyEffect = field(default_factory=SupplyEffect)
    load: LoadEffect = field(default_factory=LoadEffect)
    sensor: SensorEffect = field(default_factory=SensorEffect)

    @property
    def structural(self) -> list[str]:
        """The names of the effects that make this actuator differ from the paper's (a
        setting that has no effect, like a static friction for the pre-sliding model, does
        not count)."""
        active = {
            "friction": self.friction.model == "stick_slip",
            "air": self.air.polytropic_exponent != 1.0,
            "valves": bool(self.valves.supply_lag_s or self.valves.exhaust_lag_s
                           or self.valves.delay_jitter_s),
            "supply": self.supply.line_volume_m3 > 0.0,
            "load": bool(self.load.table),
            "sensor": bool(self.sensor.resolution_m or self.sensor.drift_m_per_s),
        }
        return [name for name, on in active.items() if on]


#: the sections of a parameter set the plant emulator (``sim_bus.plant``) reads; the others
#: (observer, controller, safety) are the ECU's alone, and a scenario's plant override or a
#: spread key in them is refused
PLANT_SECTIONS = ("actuator", "load", "sensor", "simulation", "effects")


@dataclass(frozen=True)
class ParameterSet:
    """Everything the plant (and, as its model, the ECU) needs."""

    actuator: ActuatorParams
    load: ClutchLoadParams
    sensor: SensorParams
    simulation: SimulationParams
    observer: ObserverParams
    controller: ControllerParams
    safety: SafetyParams = field(default_factory=SafetyParams)
    effects: PlantEffects = field(default_factory=PlantEffects)
    source: str = field(default="<defaults>", compare=False, metadata={"internal": True})


def _is_multiple(value: float, step: float) -> bool:
    n = value / step
    return abs(n - round(n)) < 1e-6


def _check_consistency(p: ParameterSet) -> None:
    src = p.source
    a = p.actuator
    if a.area_b_m2 >= a.area_a_m2:
        raise ParameterError(src, "actuator.area_b_m2",
                             f"{a.area_b_m2} must be smaller than area_a_m2 {a.area_a_m2}")
    if a.volume_b0_m3 - a.area_b_m2 * a.stroke_m <= 0:
        raise ParameterError(
            src, "actuator.volume_b0_m3",
            f"{a.volume_b0_m3} m^3 leaves no chamber B volume at the full stroke "
            f"(needs > area_b_m2 * stroke_m = {a.area_b_m2 * a.stroke_m:.3e} m^3)")
    if a.supply_pressure_pa <= a.ambient_pressure_pa:
        raise ParameterError(src, "actuator.supply_pressure_pa",
                             f"{a.supply_pressure_pa:g} Pa must be above ambient_pressure_pa "
                             f"({a.ambient_pressure_pa:g} Pa)")
    h = p.simulation.integration_step_s
    for key in ("supply_delay_s", "exhaust_delay_s"):
        if not _is_multiple(getattr(a, key), h):
            raise ParameterError(src, f"actuator.{key}",
                                 f"must be a multiple of simulation.integration_step_s ({h})")
    if not _is_multiple(p.sensor.sample_period_s, h):
        raise ParameterError(src, "sensor.sample_period_s",
                             f"must be a multiple of simulation.integration_step_s ({h})")
    if a.command_timeout_s <= p.sensor.sample_period_s:
        raise ParameterError(src, "actuator.command_timeout_s",
                             f"{a.command_timeout_s} s is not longer than the command period "
                             f"(sensor.sample_period_s, {p.sensor.sample_period_s} s): the "
                             f"actuator would close its valves between every two commands")
    for i, term in enumerate(p.load.basis):
        if term.kind == "saturating_exp" and term.rate_per_m <= 0:
            raise ParameterError(src, f"load.basis[{i}].rate_per_m",
                                 "a saturating_exp term needs rate_per_m > 0")
    if len(p.load.basis) != len(p.load.theta) or not p.load.basis:
        raise ParameterError(src, "load.theta",
                             f"has {len(p.load.theta)} values for {len(p.load.basis)} basis terms")
    o = p.observer
    if len(o.theta0) != len(p.load.basis):
        raise ParameterError(src, "observer.theta0",
                             f"has {len(o.theta0)} values for {len(p.load.basis)} basis terms")
    if len(o.gamma_area_m) != 2 or o.gamma_area_m[0] >= o.gamma_area_m[1]:
        raise ParameterError(src, "observer.gamma_area_m", "must be [low, high] with low < high")
    if len(o.theta_bounds) != 2 or o.theta_bounds[0] >= o.theta_bounds[1]:
        raise ParameterError(src, "observer.theta_bounds", "must be [low, high] with low < high")
    if not all(o.theta_bounds[0] <= t <= o.theta_bounds[1] for t in o.theta0):
        raise ParameterError(src, "observer.theta0", "must lie within observer.theta_bounds")
    if not o.d_min_n_s_per_m <= o.d0_n_s_per_m <= o.d_max_n_s_per_m:
        raise ParameterError(src, "observer.d0_n_s_per_m",
                             "must lie within [d_min_n_s_per_m, d_max_n_s_per_m]")
    c = p.controller
    if c.hold_enter_m > c.hold_exit_m:
        raise ParameterError(src, "controller.hold_enter_m", "must not exceed hold_exit_m")
    if c.detune_reversals < 1:
        raise ParameterError(src, "controller.detune_reversals", "must be at least 1")
    if 0.0 < c.creep_horizon_s < c.anticipation_s:
        raise ParameterError(
            src, "controller.creep_horizon_s",
            f"{c.creep_horizon_s:g} s must be 0 (off) or at least anticipation_s "
            f"({c.anticipation_s:g} s): a shorter horizon counts almost every approach as "
            "creeping and pulses the valve on it every sample")
    if c.relaxed_hold_enter_m > c.relaxed_hold_exit_m:
        raise ParameterError(src, "controller.relaxed_hold_enter_m",
                             "must not exceed relaxed_hold_exit_m")
    if len(c.precise_area_m) != 2 or c.precise_area_m[0] >= c.precise_area_m[1]:
        raise ParameterError(src, "controller.precise_area_m", "must be [low, high] with low < high")
    sf = p.safety
    if sf.pressure_expiry_samples < 1:
        raise ParameterError(src, "safety.pressure_expiry_samples", "must be at least 1")
    if sf.pressure_min_pa >= sf.pressure_max_pa:
        raise ParameterError(src, "safety.pressure_min_pa",
                             f"{sf.pressure_min_pa:g} Pa must be below pressure_max_pa "
                             f"({sf.pressure_max_pa:g} Pa)")
    jitter = p.effects.valves.delay_jitter_s
    if not _is_multiple(jitter, h):
        raise ParameterError(src, "effects.valves.delay_jitter_s",
                             f"must be a multiple of simulation.integration_step_s ({h})")
    if jitter > min(a.supply_delay_s, a.exhaust_delay_s):
        raise ParameterError(src, "effects.valves.delay_jitter_s",
                             f"{jitter} s exceeds a valve delay (supply {a.supply_delay_s} s, "
                             f"exhaust {a.exhaust_delay_s} s): a delay cannot be negative")
    fr = p.effects.friction
    if fr.static_friction_n is not None and fr.static_friction_n < a.coulomb_friction_n:
        raise ParameterError(src, "effects.friction.static_friction_n",
                             f"{fr.static_friction_n} N is below actuator.coulomb_friction_n "
                             f"({a.coulomb_friction_n} N)")
    table = p.effects.load.table
    if table:
        if len(table) < 2:
            raise ParameterError(src, "effects.load.table", "needs at least two points")
        for i, point in enumerate(table):
            if len(point) != 2:
                raise ParameterError(src, f"effects.load.table[{i}]",
                                     f"must be [position_mm, force_n], got {list(point)}")
            if i and point[0] <= table[i - 1][0]:
                raise ParameterError(src, f"effects.load.table[{i}]",
                                     f"position {point[0]} mm does not increase")
            if not point[1] >= 0.0:  # NaN too
                raise ParameterError(src, f"effects.load.table[{i}]",
                                     f"force {point[1]} N is negative: the clutch spring "
                                     f"pushes the piston back (force >= 0)")


def _type_name(value: object) -> str:
    return "a list" if isinstance(value, list) else (
        "a mapping" if isinstance(value, dict) else f"{type(value).__name__} {value!r}")


def _convert(tp: Any, value: Any, key: str, meta: Mapping[str, Any], source: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        args = [t for t in typing.get_args(tp) if t is not type(None)]
        if value is None and len(args) < len(typing.get_args(tp)):
            return None
        return _convert(args[0], value, key, meta, source)
    if tp is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise ParameterError(source, key, f"expected a mapping, got {_type_name(value)}")
        return dict(value)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return build(tp, value, source, key)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ParameterError(source, key, f"expected a list, got {_type_name(value)}")
        return tuple(_convert(item_tp, v, f"{key}[{i}]", meta, source) for i, v in enumerate(value))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ParameterError(source, key, f"expected a number, got {_type_name(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise ParameterError(source, key, f"expected a finite number, got {value}")
        lo, hi = meta.get("lo"), meta.get("hi")
        unit = f" {meta['unit']}" if meta.get("unit") else ""
        if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
            bound = "above" if meta.get("lo_open") else "at least"
            raise ParameterError(source, key, f"{value}{unit} is out of range: must be {bound} {lo}")
        if hi is not None and value > hi:
            raise ParameterError(source, key, f"{value}{unit} is out of range: must be at most {hi}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(source, key, f"expected an integer, got {_type_name(value)}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ParameterError(source, key, f"{value} is out of range [{lo}, {hi}]")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ParameterError(source, key, f"expected true or false, got {_type_name(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            hint = (" (YAML reads an unquoted yes, no, on, off, true or false as a boolean: "
                    "put the word in quotes, e.g. 'Off')" if isinstance(value, bool) else "")
            raise ParameterError(source, key, f"expected a string, got {_type_name(value)}{hint}")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ParameterError(source, key, f"{value!r} is not one of {list(choices)}")
        return value
    raise TypeError(f"unsupported parameter type {tp!r} for {key}")  # a bug in this module


T = typing.TypeVar("T")


def build(cls: type[T], data: Any, source: str, prefix: str = "") -> T:
    """Build the frozen dataclass ``cls`` from ``data``, checking every key and value."""
    where = prefix or "<top level>"
    if not isinstance(data, Mapping):
        raise ParameterError(source, where, f"expected a mapping, got {_type_name(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)  # type: ignore[arg-type]
              if not f.metadata.get("internal")}
    for key in data:
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ParameterError(source, f"{prefix}.{key}" if prefix else str(key),
                                 f"unknown key (known keys here: {known})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in data:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise ParameterError(source, key, "missing key")
        kwargs[name] = _convert(hints[name], data[name], key, f.metadata, source)
    return cls(**kwargs)


def parse_override(text: str) -> tuple[str, Any]:
    """``"actuator.coulomb_friction_n=150"`` → (``"actuator.coulomb_friction_n"``, 150)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ParameterError("<command line>", text, "an override must look like section.key=value")
    try:
        return key.strip(), yaml_load(raw)
    except yaml.YAMLError as exc:
        problem = " ".join(str(exc).split())
        if isinstance(exc, yaml.MarkedYAMLError) and exc.problem and exc.problem_mark:
            problem = f"{exc.problem}, at character {exc.problem_mark.column + 1}"
        raise ParameterError("--set", key.strip(), f"{raw!r} is not a YAML value: {problem}") from None


def merge_overrides(data: dict[str, Any], overrides: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Return a copy of ``data`` with dotted-key (or nested-mapping) overrides applied."""
    out = copy.deepcopy(data)
    for dotted, value in flatten_overrides(overrides):
        parts = dotted.split(".")
        node: Any = out
        for i, part in enumerate(parts[:-1]):
            if not isinstance(node, dict):
                raise ParameterError(source, ".".join(parts[:i]), "override inside a value that "
                                     "is not a mapping")
            # a section the file leaves out (all defaults) is created; an unknown one is then
            # named by the validation with the keys known there
            node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ParameterError(source, dotted, "override of a key that is not in a mapping")
        node[parts[-1]] = value
    return out


def flatten_overrides(mapping: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``{"actuator": {"mass_kg": 9}}`` → ``[("actuator.mass_kg", 9)]`` (dotted keys pass)."""
    items: list[tuple[str, Any]] = []
    for key, value in mapping.items():
        dotted = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, Mapping) and value:
            items.extend(flatten_overrides(value, dotted))
        else:
            items.append((dotted, value))
    return items


class _UniqueKeys:
    """A mapping that gives a key twice is an error naming the key and both lines (PyYAML
    keeps the last silently: a second ``faults:`` block replaced the first).

    Checked on the composed document before anything is constructed: constructing a
    mapping with a merge (``<<: *anchor``) flattens the merged mappings into it in place,
    after which a merged key and the mapping's own override of it would look like a key
    given twice. A key given by a merge and again by the mapping itself is no repeat."""

    def construct_document(self, node: yaml.Node) -> Any:
        _check_unique_keys(node)
        return super().construct_document(node)  # type: ignore[misc]


def _check_unique_keys(root: yaml.Node) -> None:
    """Raise ConstructorError at the first mapping of ``root``'s tree that gives a scalar
    key twice (merge keys ``<<`` aside); each node is visited once (aliases share nodes)."""
    seen_nodes: set[int] = set()
    stack = [root]
    while stack:
        node = stack.pop()
        if id(node) in seen_nodes:
            continue
        seen_nodes.add(id(node))
        if isinstance(node, yaml.MappingNode):
            first: dict[tuple[str, str], yaml.Mark] = {}
            for key_node, value_node in node.value:
                stack.append(value_node)
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(
                        key_node, yaml.ScalarNode):
                    stack.append(key_node)
                    continue
                key = (key_node.tag, key_node.value)
                if key in first:
                    raise yaml.constructor.ConstructorError(
                        "while constructing a mapping", node.start_mark,
                        f"found the key {key_node.value!r} twice (first on line "
                        f"{first[key].line + 1})", key_node.start_mark)
                first[key] = key_node.start_mark
        elif isinstance(node, yaml.SequenceNode):
            stack.extend(node.value)


class _Yaml12FloatLoader(_UniqueKeys, yaml.SafeLoader):
    """SafeLoader that also reads ``5e6`` / ``1.0e-4`` as floats (YAML 1.2; PyYAML's 1.1
    resolver would read them as strings), and refuses a key given twice in a mapping."""


class _FastYaml12FloatLoader(_UniqueKeys, getattr(yaml, "CSafeLoader", yaml.SafeLoader)):  # type: ignore[misc]
    """The same with libyaml's parser where PyYAML has it (its wheels do): the same
    documents, ~5x faster (a fleet spread's check loads the parameter file 62 times: 0.7 s
    with the pure-Python parser, 0.15 s with this one)."""


_YAML12_FLOAT = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)
for _loader in (_Yaml12FloatLoader, _FastYaml12FloatLoader):
    _loader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT,
                                  list("-+0123456789."))


def yaml_load(text: str, name: str | None = None) -> Any:
    """Parse YAML text (safe, YAML 1.2 floats, no key twice in a mapping). Text that libyaml
    refuses is parsed again by the pure-Python parser, whose error names the place better
    (the line shown, the character where the problem is); ``name`` (a file's) is the name
    the error's marks give instead of ``<unicode string>``."""
    try:
        return yaml.load(text, Loader=_FastYaml12FloatLoader)
    except yaml.YAMLError:
        try:
            return yaml.load(text, Loader=_Yaml12FloatLoader)
        except yaml.MarkedYAMLError as exc:
            for mark in (exc.context_mark, exc.problem_mark):
                if mark is not None and name is not None:
                    mark.name = name
            raise


def read_yaml(path: Path | str) -> Any:
    """Read a YAML file; a syntax error names the file and the line. The file is read
    every time; the parse of a text read before is a copy of the last one (a spread's check
    and a campaign's runs load the one parameter file hundreds of times: 5.6 ms a load)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ParameterError(str(path), "<file>", f"cannot read: {exc.strerror}") from exc
    try:
        return copy.deepcopy(_parsed(text, str(path)))
    except yaml.YAMLError as exc:
        raise ParameterError(str(path), "<file>", f"invalid YAML: {exc}") from exc


@functools.lru_cache(maxsize=16)
def _parsed(text: str, name: str) -> Any:
    """``yaml_load(text, name)``, kept for the next read of the same text (``read_yaml``
    hands out copies: the caller may change what it gets)."""
    return yaml_load(text, name)


def check_ecu_parameters(p: ParameterSet) -> None:
    """The checks that concern only the ECU's own parameter set (a plant's, which has no
    safety settings of its own, may have any supply): ``safety.pressure_max_pa`` not below
    the supply pressure the ECU's model expects, else a chamber at the supply would read as
    a pressure-sensor fault."""
    if p.safety.pressure_max_pa < p.actuator.supply_pressure_pa:
        raise ParameterError(p.source, "safety.pressure_max_pa",
                             f"{p.safety.pressure_max_pa:g} Pa is below actuator.supply_pressure_pa "
                             f"({p.actuator.supply_pressure_pa:g} Pa): a chamber at the supply "
                             "pressure would read as a sensor fault")


def check_sample_period(params: ParameterSet, cycle_s: float, what: str,
                        source: str | None = None) -> None:
    """``sensor.sample_period_s`` must be the bus's sample period ``cycle_s`` [s] (``what``
    names it): the nodes tick and sample on the bus's, the observer and the plant integrate
    over the file's; two periods would put every sample off by their difference.
    ``source``: where the value came from (default: the parameter file)."""
    if abs(params.sensor.sample_period_s - cycle_s) > 1e-9:
        raise ParameterError(source or params.source, "sensor.sample_period_s",
                             f"{params.sensor.sample_period_s} s is not {what} ({cycle_s} s)")


def load_parameters(
    path: Path | str | None = None,
    overrides: Mapping[str, Any] | None = None,
    override_source: str = "<override>",
) -> ParameterSet:
    """Load and validate a parameter file (the packaged default when ``path`` is None)."""
    path = Path(path) if path is not None else DEFAULT_PARAMETER_FILE
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise ParameterError(str(path), "<top level>", f"expected a mapping, got {_type_name(data)}")
    if not overrides:
        params = build(ParameterSet, data, str(path))
        params = dataclasses.replace(params, source=str(path))
        _check_consistency(params)
        return params
    file_data = copy.deepcopy(data)
    data = merge_overrides(data, overrides, override_source)
    overridden = [key for key, _ in flatten_overrides(overrides)]
    try:
        params = build(ParameterSet, data, str(path))
        params = dataclasses.replace(params, source=str(path))
        _check_consistency(params)
    except ParameterError as exc:
        # a value that came from an override is the override's fault: name that source
        if any(exc.key == k or exc.key.startswith(k + ".") or exc.key.startswith(k + "[")
               or k.startswith(exc.key + ".")  # a section the override made up
               for k in overridden):
            raise ParameterError(override_source, exc.key, exc.problem) from None
        # a cross-field check on a key the overrides did not set: theirs too when the file
        # alone passes it (an integration step of 0.3 ms makes the file's 2 ms valve delay
        # "not a multiple": the override, not the file, is what to change)
        try:
            _check_consistency(build(ParameterSet, file_data, str(path)))
        except ParameterError:
            raise exc from None
        raise ParameterError(override_source, exc.key, f"{exc.problem} (with "
                             f"{', '.join(overridden)} from {override_source}; the file alone "
                             f"passes)") from None
    return params
