"""Scripted clutch sequences: the YAML scenario format, loaded and validated.

A scenario file (every key but ``name``, ``duration_s`` and ``reference`` has a default)::

    name: fig3-nominal                  # shown in the report
    description: ...
    duration_s: 1.9
    seed: 1                             # sensor noise; the same seed gives the same report
    reference:                          # position requests, each held until the next
      - {t_s: 0.0, position_mm: 0.0}
      - {t_s: 0.1, position_mm: 12.0}
    observer_initial: {theta: [5, 9], D: 4500}   # default: the parameter file's theta0 / d0
    plant: {actuator: {coulomb_friction_n: 120}} # overrides of the plant's (true) parameters
    ecu: {controller: {stiffness_ratio: 1.2}}            # overrides of the ECU's parameters
    feedback: observer                  # or pressure_sensor (paper Fig. 7 comparison)
    bitrate: 500000                     # of the simulated bus
    noise: true                         # sensor noise
    initial_position_mm: 0.0            # the piston starts at rest here
    requirement: {settle_s: 0.1, band_mm: 0.2, area_mm: [3, 6],
                  relaxed_settle_s: 0.3, relaxed_band_mm: 0.5}

The plant and the ECU read the same parameter file (``--params``); ``plant`` changes only
the emulated actuator (the ECU keeps the nominal model), ``ecu`` only the ECU.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ecu.params import ParameterError, ParameterSet, build, load_parameters, read_yaml


@dataclass(frozen=True)
class ReferencePoint:
    t_s: float = field(metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    position_mm: float = field(metadata={"lo": 0.0, "hi": 100.0, "unit": "mm"})


@dataclass(frozen=True)
class ObserverInitial:
    theta: tuple[float, ...] = field(metadata={"lo": -1e3, "hi": 1e3})
    D: float = field(metadata={"lo": 0.0, "hi": 1e6, "unit": "N s/m"})


@dataclass(frozen=True)
class Requirement:
    """The paper's requirement: strict inside the engage/disengage area, relaxed outside."""

    settle_s: float = field(default=0.1, metadata={"lo": 0.0, "hi": 100.0, "unit": "s"})
    band_mm: float = field(default=0.2, metadata={"lo": 0.0, "hi": 100.0, "unit": "mm"})
    area_mm: tuple[float, ...] = field(default=(3.0, 6.0),
                                       metadata={"lo": 0.0, "hi": 100.0, "unit": "mm"})
    relaxed_settle_s: float = field(default=0.3, metadata={"lo": 0.0, "hi": 100.0, "unit": "s"})
    relaxed_band_mm: float = field(default=0.5, metadata={"lo": 0.0, "hi": 100.0, "unit": "mm"})


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float = field(metadata={"lo": 0.0, "hi": 1e5, "unit": "s", "lo_open": True})
    reference: tuple[ReferencePoint, ...]
    seed: int = 0
    description: str = ""
    observer_initial: ObserverInitial | None = None
    plant: dict[str, Any] = field(default_factory=dict)
    ecu: dict[str, Any] = field(default_factory=dict)
    feedback: str = field(default="observer",
                          metadata={"choices": ("observer", "pressure_sensor")})
    bitrate: int = 500_000
    noise: bool = True
    initial_position_mm: float = field(default=0.0, metadata={"lo": 0.0, "hi": 100.0})
    requirement: Requirement = field(default_factory=Requirement)
    source: str = field(default="<scenario>", compare=False, metadata={"internal": True})

    def target_at(self, t_s: float) -> float:
        """The requested position [mm] at time t (each request held until the next)."""
        target = self.initial_position_mm
        for point in self.reference:
            if point.t_s <= t_s + 1e-12:
                target = point.position_mm
            else:
                break
        return target


def _check(s: Scenario) -> None:
    src = s.source
    if not s.reference:
        raise ParameterError(src, "reference", "needs at least one request")
    times = [p.t_s for p in s.reference]
    for i in range(1, len(times)):
        if times[i] <= times[i - 1]:
            raise ParameterError(src, f"reference[{i}].t_s",
                                 f"{times[i]} s is not after the previous request ({times[i - 1]} s)")
    if times[-1] >= s.duration_s:
        raise ParameterError(src, f"reference[{len(times) - 1}].t_s",
                             f"{times[-1]} s is not before duration_s ({s.duration_s} s)")
    r = s.requirement
    if len(r.area_mm) != 2 or r.area_mm[0] >= r.area_mm[1]:
        raise ParameterError(src, "requirement.area_mm", "must be [low, high] with low < high")
    if not 10_000 <= s.bitrate <= 1_000_000:
        raise ParameterError(src, "bitrate", f"{s.bitrate} bit/s is outside 10000..1000000")


def load_scenario(path: Path | str) -> Scenario:
    """Read and validate a scenario file; errors name the file and the key."""
    path = Path(path)
    data = read_yaml(path)
    scenario = build(Scenario, data, str(path))
    object.__setattr__(scenario, "source", str(path))
    _check(scenario)
    return scenario


def scenario_parameters(scenario: Scenario, params_file: Path | str | None = None
                        ) -> tuple[ParameterSet, ParameterSet]:
    """(plant parameters, ECU parameters): the parameter file with the scenario's overrides."""
    plant = load_parameters(params_file, scenario.plant, f"{scenario.source}: plant")
    ecu = load_parameters(params_file, scenario.ecu, f"{scenario.source}: ecu")
    for key, params in (("plant", plant), ("ecu", ecu)):
        stroke_mm = params.actuator.stroke_m * 1e3
        for i, p in enumerate(scenario.reference):
            if p.position_mm > stroke_mm:
                raise ParameterError(scenario.source, f"reference[{i}].position_mm",
                                     f"{p.position_mm} mm is beyond the {key} stroke ({stroke_mm} mm)")
    if scenario.observer_initial is not None and \
            len(scenario.observer_initial.theta) != len(ecu.load.basis):
        raise ParameterError(scenario.source, "observer_initial.theta",
                             f"has {len(scenario.observer_initial.theta)} values for "
                             f"{len(ecu.load.basis)} load basis terms")
    return plant, ecu
