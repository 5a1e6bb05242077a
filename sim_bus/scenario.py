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
    arm: auto                           # or manual (see below)
    faults:                             # each from t_s for duration_s (default: to the end)
      - {t_s: 0.95, duration_s: 0.02, kind: drop, message: ClutchPosition}
    expect:                             # judged from the bus and the true position
      - {t_s: 0.95, within_s: 0.005, valves: closed}
      - {from_s: 1.0, to_s: 1.5, position_mm: [2.5, 6.5]}

The plant and the ECU read the same parameter file (``--params``); ``plant`` changes only
the emulated actuator (the ECU keeps the nominal model), ``ecu`` only the ECU.

Reference times lie on the driver's request grid (PositionRequest's cycle time, 10 ms): a
request goes out at a driver tick, and a step is judged from its reference time.
Reference points may carry ``enable: false`` (default true). Arming: with ``arm: auto`` the
driver's first request (t = 0) carries Enable = 0 and every later one its reference point's
``enable``; with ``arm: manual`` every request carries its reference point's ``enable`` from
the first one on (steps before the first Enable 0 -> 1 edge are then not judged);
``arm: rearm`` is ``auto`` and, when the ECU reports Disarmed after a latched fault while
the reference asks for Enable = 1, one request with Enable = 0 to re-arm it, as a
transmission controller might.

Fault kinds (``ecu.safety`` lists what the ECU detects; ``sim_bus.faults`` injects):

======================  =====================================================================
kind                    what happens in [t_s, t_s + duration_s)
======================  =====================================================================
drop                    frames of ``message`` are lost (each with ``probability``, seeded)
delay                   frames of ``message`` reach the bus ``delay_s`` later
corrupt                 frames of ``message`` carry a wrong CRC (a flipped data bit where
                        the message has no CRC)
repeat_counter          frames of ``message`` repeat the last alive counter sent before
set                     ``signal`` of ``message`` carries ``value`` (physical units, even
                        outside the DBC range), with a valid CRC and counter
freeze                  ``signal`` of ``message`` is stuck at its last value before t_s
stall                   ``node`` (ecu, actuator, driver) processes nothing; frames to it wait
silence                 ``node`` sends nothing
stuck_valve             the actuator's ``valve`` (supply, exhaust) is ``state`` (open,
                        closed) whatever it is commanded
======================  =====================================================================

Expectations: ``{t_s, within_s, X}`` holds when at least one observation in
[t_s, t_s + within_s] shows X; ``{from_s, to_s, X}`` when every observation in
[from_s, to_s] does. X is one of ``valves: closed | open`` (ValveCommand frames on the bus;
open: either valve), ``fault: NAME`` (a ClutchECUStatus frame with that flag),
``no_fault: NAME`` (no ClutchECUStatus frame with it: every observation, in either form,
and at least one), ``mode: NAME`` (its Mode: Off, Hold, W1, W2, Fault, Disarmed),
``position_mm: [lo, hi]`` (the true position, every 1 ms sample). A step requested with
``enable: false`` is not judged; steps overlapped by a fault are reported but judged only
by the expectations.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property
from importlib.resources import files
from pathlib import Path
from typing import Any

from ecu.buscheck import MAX_LOAD, bus_load, ecu_uses
from ecu.params import (
    PLANT_SECTIONS,
    ParameterError,
    ParameterSet,
    build,
    check_sample_period,
    flatten_overrides,
    load_parameters,
    read_yaml,
)


@dataclass(frozen=True)
class ReferencePoint:
    t_s: float = field(metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    position_mm: float = field(metadata={"lo": 0.0, "hi": 100.0, "unit": "mm"})
    enable: bool = True


#: The fault kinds and the keys each reads besides t_s, kind and duration_s; any other is an
#: error (a key that does nothing is a mistake, e.g. ``valve:`` on a drop). The message
#: faults are the kinds that read a message.
FAULT_KEYS: dict[str, frozenset[str]] = {
    "drop": frozenset({"message", "probability"}),
    "delay": frozenset({"message", "probability", "delay_s"}),
    "corrupt": frozenset({"message", "probability"}),
    "repeat_counter": frozenset({"message", "probability"}),
    "set": frozenset({"message", "probability", "signal", "value"}),
    "freeze": frozenset({"message", "probability", "signal"}),
    "stall": frozenset({"node"}), "silence": frozenset({"node"}),
    "stuck_valve": frozenset({"valve", "state"}),
}
FAULT_KINDS = tuple(FAULT_KEYS)
MESSAGE_KINDS = tuple(kind for kind, keys in FAULT_KEYS.items() if "message" in keys)
FAULT_NODES = ("ecu", "actuator", "driver")
MODE_NAMES = ("Off", "Hold", "W1", "W2", "Fault", "Disarmed")


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault (``sim_bus.faults``)."""

    t_s: float = field(metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    kind: str = field(metadata={"choices": FAULT_KINDS})
    # above 0: an empty fault injects nothing, yet would un-judge the step it falls in
    duration_s: float | None = field(default=None, metadata={
        "lo": 0.0, "hi": 1e5, "unit": "s", "lo_open": True})
    message: str | None = None
    signal: str | None = None
    value: float | None = field(default=None, metadata={"lo": -1e9, "hi": 1e9})
    delay_s: float | None = field(default=None, metadata={"lo": 0.0, "hi": 10.0, "unit": "s"})
    #: None (not given) acts as 1: every frame. A default of None, not 1.0, so that
    #: ``probability: 1.0`` on a kind that has no probability is refused, not unseen.
    probability: float | None = field(default=None, metadata={"lo": 0.0, "hi": 1.0})
    node: str | None = field(default=None, metadata={"choices": FAULT_NODES})
    valve: str | None = field(default=None, metadata={"choices": ("supply", "exhaust")})
    state: str | None = field(default=None, metadata={"choices": ("open", "closed")})

    def end_s(self, duration_s: float) -> float:
        return duration_s if self.duration_s is None else self.t_s + self.duration_s


@dataclass(frozen=True)
class Expectation:
    """One expectation, judged from the bus and the true position (``sim_bus.report``)."""

    t_s: float | None = field(default=None, metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    within_s: float | None = field(default=None, metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    from_s: float | None = field(default=None, metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    to_s: float | None = field(default=None, metadata={"lo": 0.0, "hi": 1e5, "unit": "s"})
    valves: str | None = field(default=None, metadata={"choices": ("closed", "open")})
    fault: str | None = None
    no_fault: str | None = None  # no status frame in the window carries this flag
    mode: str | None = field(default=None, metadata={"choices": MODE_NAMES})
    position_mm: tuple[float, ...] | None = field(default=None, metadata={"lo": -100.0, "hi": 100.0})

    @property
    def window(self) -> tuple[float, float]:
        """[start, end] of the observations judged."""
        if self.t_s is not None:
            return self.t_s, self.t_s + (self.within_s or 0.0)
        assert self.from_s is not None and self.to_s is not None
        return self.from_s, self.to_s

    @property
    def every(self) -> bool:
        """True for the window form (every observation), False for the event form (any)."""
        return self.t_s is None

    def describe(self) -> str:
        what = next(f"{k}: {v}" for k, v in (("valves", self.valves), ("fault", self.fault),
                                              ("no_fault", self.no_fault), ("mode", self.mode),
                                              ("position_mm", self.position_mm))
                    if v is not None)
        lo, hi = self.window
        return (f"{what} throughout [{lo:g}, {hi:g}] s" if self.every or self.no_fault
                else f"{what} within [{lo:g}, {hi:g}] s")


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
    seed: int = field(default=0, metadata={"lo": 0, "hi": 2**63 - 1})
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
    arm: str = field(default="auto", metadata={"choices": ("auto", "manual", "rearm")})
    faults: tuple[FaultSpec, ...] = ()
    expect: tuple[Expectation, ...] = ()
    source: str = field(default="<scenario>", compare=False, metadata={"internal": True})

    def target_at(self, t_s: float) -> float:
        """The requested position [mm] at time t (each request held until the next)."""
        return self.request_at(t_s)[0]

    @cached_property
    def _reference_times(self) -> tuple[float, ...]:
        return tuple(point.t_s for point in self.reference)

    def request_at(self, t_s: float) -> tuple[float, bool]:
        """(target [mm], enable) requested at time t (each request held until the next);
        a binary search of the reference times, which are increasing (``_check``)."""
        k = bisect.bisect_right(self._reference_times, t_s + 1e-12)
        if k == 0:
            return self.initial_position_mm, True
        point = self.reference[k - 1]
        return point.position_mm, point.enable

    def fault_windows(self) -> list[tuple[float, float]]:
        return [(f.t_s, f.end_s(self.duration_s)) for f in self.faults]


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
    from ecu.contract import load_contract

    period = load_contract()["PositionRequest"].cycle_s
    for i, t in enumerate(times):
        k = t / period
        if abs(k - round(k)) > 1e-6:
            raise ParameterError(src, f"reference[{i}].t_s", (
                f"{t} s is not on the driver's {period * 1e3:g} ms request grid (PositionRequest's "
                f"cycle time): the request would go out at {math.ceil(k) * period:.3f} s while "
                f"the step is judged from {t} s"))
    r = s.requirement
    if len(r.area_mm) != 2 or r.area_mm[0] >= r.area_mm[1]:
        raise ParameterError(src, "requirement.area_mm", "must be [low, high] with low < high")
    if r.area_mm[1] - r.area_mm[0] < r.band_mm:  # e.g. given in metres: nothing is strict
        raise ParameterError(src, "requirement.area_mm", (
            f"{list(r.area_mm)} mm is narrower than band_mm ({r.band_mm} mm): every step "
            f"inside it would start within the band and pass (millimetres, not metres)"))
    if not 10_000 <= s.bitrate <= 1_000_000:
        raise ParameterError(src, "bitrate", f"{s.bitrate} bit/s is outside 10000..1000000")
    # the ECU's start check on a real bus (ecu.buscheck): its frames, not the emulator's
    load = bus_load(load_contract(), s.bitrate, ecu_uses(s.feedback))
    if load > MAX_LOAD:
        raise ParameterError(src, "bitrate", (
            f"{s.bitrate} bit/s: the ECU's periodic frames need {100 * load:.0f} % of it, "
            f"more than the {100 * MAX_LOAD:.0f} % the ECU accepts on a real bus (at least "
            f"{math.ceil(s.bitrate * load / MAX_LOAD / 1000)} kbit/s)"))
    for i, f in enumerate(s.faults):
        _check_fault(src, f"faults[{i}]", f)
        if f.t_s >= s.duration_s:
            raise ParameterError(src, f"faults[{i}].t_s", f"{f.t_s} s is not before duration_s "
                                 f"({s.duration_s} s): the fault would never act")
        if f.message == "PressureSensor" and s.feedback != "pressure_sensor":
            raise ParameterError(src, f"faults[{i}].message", (
                f"PressureSensor is sent only with feedback: pressure_sensor (this scenario's "
                f"feedback is {s.feedback}): the fault would never act"))
        # a second delay adds to the first, a second random drop draws on its own; any
        # other fault given twice acts on nothing the first has not already done
        if f in s.faults[:i] and f.kind != "delay" and f.probability is None:
            raise ParameterError(src, f"faults[{i}]", (
                f"the same fault as faults[{s.faults.index(f)}]: the second would act on "
                f"nothing the first has not already done"))
    for i, e in enumerate(s.expect):
        _check_expectation(src, f"expect[{i}]", e)
        start = e.window[0]
        if start >= s.duration_s:
            raise ParameterError(src, f"expect[{i}].{'t_s' if e.t_s is not None else 'from_s'}",
                                 f"{start} s is not before duration_s ({s.duration_s} s): nothing "
                                 f"would be observed")
        end = e.window[1]
        if end > s.duration_s + 1e-9:  # it would be cut at the end without a word
            raise ParameterError(src, f"expect[{i}].{'within_s' if e.t_s is not None else 'to_s'}",
                                 f"the window ends at {end:g} s, after duration_s "
                                 f"({s.duration_s} s): nothing is observed after the end")


def _check_fault(src: str, key: str, f: FaultSpec) -> None:
    from ecu.contract import load_contract

    defaults = FaultSpec(t_s=0.0, kind=f.kind)
    for name in (fl.name for fl in dataclasses.fields(FaultSpec)):
        if name in ("t_s", "kind", "duration_s") or name in FAULT_KEYS[f.kind]:
            continue
        if getattr(f, name) != getattr(defaults, name):
            raise ParameterError(src, f"{key}.{name}", f"kind {f.kind} has no {name} (its keys: "
                                 f"{', '.join(sorted({'t_s', 'duration_s', *FAULT_KEYS[f.kind]}))})")

    needs_message = f.kind in MESSAGE_KINDS
    if needs_message:
        if f.message is None:
            raise ParameterError(src, f"{key}.message", f"kind {f.kind} needs a message")
        contract = load_contract()
        if f.message not in contract.codecs:
            raise ParameterError(src, f"{key}.message", f"{f.message!r} is not a message of "
                                 f"the DBC (known: {', '.join(sorted(contract.codecs))})")
        codec = contract[f.message]
        if f.kind in ("set", "freeze"):
            if f.signal is None:
                raise ParameterError(src, f"{key}.signal", f"kind {f.kind} needs a signal")
            if f.signal not in codec.signal_names or f.signal in ("CRC", "AliveCounter"):
                raise ParameterError(src, f"{key}.signal", f"{f.signal!r} is not a data signal of "
                                     f"{f.message} (known: {', '.join(codec.signal_names[2:])})")
        if f.kind == "repeat_counter" and not codec.protected:
            raise ParameterError(src, f"{key}.message", f"{f.message} has no alive counter")
        if f.kind == "set" and f.value is not None and f.signal in codec.signal_names:
            sig = codec.signals[codec.signal_names.index(f.signal)]
            unit = f" {sig.unit}" if sig.unit else ""
            exact = (f.value - sig.offset) / sig.scale
            raw = round(exact)
            if abs(exact - raw) > 1e-6:
                raise ParameterError(src, f"{key}.value", (
                    f"{f.value:g}{unit} is not a value {f.message}.{f.signal} carries: it "
                    f"comes in steps of {sig.scale:g}{unit} from {sig.offset:g} (it would be "
                    f"sent as {raw * sig.scale + sig.offset:g})"))
            if not sig.raw_min <= raw <= sig.raw_max:
                lo, hi = sorted((sig.raw_min * sig.scale + sig.offset,
                                 sig.raw_max * sig.scale + sig.offset))
                raise ParameterError(src, f"{key}.value", f"{f.value}{unit} does not fit "
                                     f"in the {sig.length} bits of {f.message}.{f.signal} "
                                     f"([{lo:g}, {hi:g}] is what the bits can carry)")
    if f.kind == "set" and f.value is None:
        raise ParameterError(src, f"{key}.value", "kind set needs a value")
    if f.kind == "delay" and f.delay_s is None:
        raise ParameterError(src, f"{key}.delay_s", "kind delay needs delay_s")
    if f.kind in ("stall", "silence") and f.node is None:
        raise ParameterError(src, f"{key}.node", f"kind {f.kind} needs a node "
                             f"({', '.join(FAULT_NODES)})")
    if f.kind == "stuck_valve" and (f.valve is None or f.state is None):
        raise ParameterError(src, f"{key}.valve" if f.valve is None else f"{key}.state",
                             "kind stuck_valve needs a valve (supply, exhaust) and a state "
                             "(open, closed)")
    if f.kind == "stall" and f.duration_s is None:
        raise ParameterError(src, f"{key}.duration_s", "a stall needs a duration")


def _check_expectation(src: str, key: str, e: Expectation) -> None:
    from ecu.safety import parse_fault

    event, window = e.t_s is not None, e.from_s is not None or e.to_s is not None
    if event == window:
        raise ParameterError(src, key, "needs either t_s (with within_s) or from_s and to_s")
    if event and e.within_s is None:
        raise ParameterError(src, f"{key}.within_s", "t_s needs within_s")
    if window and (e.from_s is None or e.to_s is None or e.to_s < e.from_s):
        raise ParameterError(src, f"{key}.to_s", "needs from_s <= to_s")
    kinds = ("valves", "fault", "no_fault", "mode", "position_mm")
    given = [k for k in kinds if getattr(e, k) is not None]
    if len(given) != 1:
        raise ParameterError(src, key, f"needs exactly one of {', '.join(kinds)} "
                             f"(got {given or 'none'})")
    for k in ("fault", "no_fault"):
        if getattr(e, k) is not None:
            try:
                parse_fault(getattr(e, k))
            except ValueError as exc:
                raise ParameterError(src, f"{key}.{k}", str(exc)) from None
    if e.position_mm is not None and (len(e.position_mm) != 2 or e.position_mm[0] > e.position_mm[1]):
        raise ParameterError(src, f"{key}.position_mm", "must be [low, high]")


#: The scenarios shipped with the package (``sim_bus/scenarios``, faults in ``faults/``);
#: found as package data, not by ``__file__`` (which compiled, ``ecu.native``, is not this
#: module's path)
SHIPPED_SCENARIOS = Path(str(files("sim_bus") / "scenarios"))


def shipped_scenarios() -> list[str]:
    """The names of the shipped scenarios (``fig3-perturbed``, ``faults/stall-ecu``, ...)."""
    return sorted(str(p.relative_to(SHIPPED_SCENARIOS).with_suffix(""))
                  for p in SHIPPED_SCENARIOS.rglob("*.yaml"))


def scenario_path(name_or_path: Path | str) -> Path:
    """A scenario file: the path if it exists, else the shipped scenario of that name (with
    or without ``.yaml``, with or without ``faults/``); FileNotFoundError listing the names."""
    path = Path(name_or_path)
    if path.exists():
        return path
    stem = str(name_or_path).removesuffix(".yaml")
    for candidate in (SHIPPED_SCENARIOS / f"{stem}.yaml",
                      SHIPPED_SCENARIOS / "faults" / f"{stem}.yaml"):
        if candidate.exists():
            return candidate
    raise FileNotFoundError(f"{name_or_path}: no such file, and no shipped scenario of that "
                            f"name (shipped: {', '.join(shipped_scenarios())})")


def load_scenario(path: Path | str) -> Scenario:
    """Read and validate a scenario file (a path, or a shipped scenario's name); errors name
    the file and the key."""
    path = scenario_path(path)
    data = read_yaml(path)
    scenario = build(Scenario, data, str(path))
    object.__setattr__(scenario, "source", str(path))
    _check(scenario)
    return scenario


def scenario_parameters(scenario: Scenario, params_file: Path | str | None = None
                        ) -> tuple[ParameterSet, ParameterSet]:
    """(plant parameters, ECU parameters): the parameter file with the scenario's overrides.
    The ECU's design model has no plant effects: an ``ecu:`` override of ``effects`` is
    refused; the plant reads no observer, controller or safety settings: a ``plant:``
    override of them is refused (``sim_bus.plant.PLANT_SECTIONS``)."""
    for key, _ in flatten_overrides(scenario.ecu):
        if key == "effects" or key.startswith("effects."):
            raise ParameterError(scenario.source, f"ecu.{key}", "the ECU's design model has no "
                                 "plant effects (set them under plant:)")
    for key, _ in flatten_overrides(scenario.plant):
        if key.split(".")[0] not in PLANT_SECTIONS:
            raise ParameterError(scenario.source, f"plant.{key}", (
                f"the emulated actuator has no {key.split('.')[0]} settings (it reads "
                f"{', '.join(PLANT_SECTIONS)}): set the ECU's under ecu:"))
    plant = load_parameters(params_file, scenario.plant, f"{scenario.source}: plant")
    ecu = load_parameters(params_file, scenario.ecu, f"{scenario.source}: ecu")
    from ecu.contract import load_contract

    contract = load_contract()
    for key, params, overrides in (("plant", plant, scenario.plant), ("ecu", ecu, scenario.ecu)):
        overridden = {k for k, _ in flatten_overrides(overrides)}
        check_sample_period(params, contract["ClutchPosition"].cycle_s,
                            "the DBC's ClutchPosition cycle time",
                            f"{scenario.source}: {key}" if "sensor.sample_period_s" in overridden
                            else None)
    for key, params in (("plant", plant), ("ecu", ecu)):  # first: a rig's first point is it
        stroke_mm = params.actuator.stroke_m * 1e3
        if scenario.initial_position_mm > stroke_mm:
            raise ParameterError(scenario.source, "initial_position_mm",
                                 f"{scenario.initial_position_mm} mm is beyond the {key} stroke "
                                 f"({stroke_mm} mm)")
    target = next(sig for sig in contract["PositionRequest"].signals
                  if sig.name == "TargetPosition")
    for i, p in enumerate(scenario.reference):
        if p.position_mm > target.maximum:
            raise ParameterError(scenario.source, f"reference[{i}].position_mm",
                                 f"{p.position_mm} mm is more than PositionRequest.TargetPosition "
                                 f"carries ({target.minimum:g}-{target.maximum:g} mm, the DBC)")
    for key, params in (("plant", plant), ("ecu", ecu)):
        stroke_mm = params.actuator.stroke_m * 1e3
        for i, p in enumerate(scenario.reference):
            if p.position_mm > stroke_mm:
                raise ParameterError(scenario.source, f"reference[{i}].position_mm",
                                     f"{p.position_mm} mm is beyond the {key} stroke ({stroke_mm} mm)")
    init = scenario.observer_initial
    if init is not None:
        if len(init.theta) != len(ecu.load.basis):
            raise ParameterError(scenario.source, "observer_initial.theta",
                                 f"has {len(init.theta)} values for {len(ecu.load.basis)} load "
                                 f"basis terms")
        lo, hi = ecu.observer.theta_bounds
        if not all(lo <= t <= hi for t in init.theta):
            raise ParameterError(scenario.source, "observer_initial.theta",
                                 f"{list(init.theta)} must lie within the ECU's "
                                 f"observer.theta_bounds [{lo:g}, {hi:g}]")
        d_lo, d_hi = ecu.observer.d_min_n_s_per_m, ecu.observer.d_max_n_s_per_m
        if not d_lo <= init.D <= d_hi:
            raise ParameterError(scenario.source, "observer_initial.D",
                                 f"{init.D:g} N·s/m must lie within the ECU's [observer.d_min, "
                                 f"observer.d_max] = [{d_lo:g}, {d_hi:g}] N·s/m")
    return plant, ecu
