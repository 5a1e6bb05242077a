"""``ClutchRig``: scripted clutch sequences from Python (and pytest), step by step.

    from sim_bus.rig import ClutchRig

    with ClutchRig.virtual(seed=1, observer_initial={"theta": [5, 9], "D": 4500}) as rig:
        rig.arm()                       # the Enable 0 -> 1 edge; returns once armed
        rig.request(4.5)                # mm (enable=True)
        rig.run_for(0.3)                # s of virtual time
        settle = rig.settle_time(band_mm=0.2)  # None while outside the band
        assert settle is not None and settle < 0.1
        rig.inject({"kind": "drop", "message": "ClutchPosition", "duration_s": 0.02})
        rig.run_for(0.01)
        assert rig.valves() == (False, False)

    with ClutchRig.on_bus(bus) as rig: ...  # the same against ECU and plant processes

Two engines behind one API:

* ``ClutchRig.virtual``: the co-simulation (``sim_bus.cosim.CoSimulation``, the engine of
  ``sim_bus run``; ``ClutchRig.from_scenario`` is how ``run`` uses it), advanced by
  ``run_for``. Its arguments are the keys of a scenario file (``plant`` and ``ecu``: the
  same override dictionaries; ``observer_initial``; ``feedback``; ``initial_position_mm``;
  ``bitrate``; ``noise``), validated the same way: a bad one is an error naming the key.
  ``params``: a parameter file for both.
* ``ClutchRig.on_bus``: the scenario driver (the transmission) on the wall-clock runner in a
  thread of its own, on any python-can bus where a plant and an ECU run; ``run_for`` waits
  wall time. The true position comes from PlantTruth where the emulator sends it, else the
  measured ClutchPosition; only the faults the driver can make of its own requests can be
  injected (the others need the processes: ``sim_bus demo``, ``sim_bus plant --faults``).

Times are seconds from the rig's start. A request takes effect at the driver's next 10 ms
request (``request`` returns that time), and ``settle_time`` counts from it.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import TracebackType
from typing import Any

import can
import numpy as np

from ecu.contract import BusContract, FrameError, load_contract
from ecu.controller import Mode
from ecu.j1939 import pgn_of
from ecu.params import ParameterError, ParameterSet, build
from ecu.runner import WallClockRunner
from sim_bus.cosim import CoSimulation
from sim_bus.driver import BusRecord, ScenarioDriver
from sim_bus.faults import FaultInjector
from sim_bus.realtime_run import driver_can_inject, wait_for_nodes
from sim_bus.report import build_report
from sim_bus.scenario import FaultSpec, ReferencePoint, Scenario, _check, _check_fault, scenario_parameters

OPEN_ENDED_S = 1e5          # the rig's scenario has no end of its own
ARMED_MODES = (Mode.HOLD, Mode.W1, Mode.W2)


class RigError(RuntimeError):
    """The rig cannot do what was asked (the ECU did not arm, a fault it cannot inject)."""


def settle_time(t_s: np.ndarray, y_mm: np.ndarray, target_mm: float, since_s: float,
                band_mm: float) -> float | None:
    """Seconds from ``since_s`` until the position entered ``target ± band`` for good (to the
    last sample); 0 if it never left; None if the last sample is outside or there is none."""
    window = t_s >= since_s - 1e-9
    tw, err = t_s[window], np.abs(y_mm[window] - target_mm)
    if not len(err):
        return None
    outside = np.nonzero(err > band_mm)[0]
    if len(outside) == 0:
        return 0.0
    if outside[-1] + 1 >= len(err):
        return None
    return float(tw[outside[-1] + 1] - since_s)


class ClutchRig:
    """The API shared by the virtual and the bus rig (see the module doc)."""

    request_period_s = 0.01

    def __init__(self, scenario: Scenario, contract: BusContract) -> None:
        self.contract = contract
        self.scenario = scenario
        self.points: list[ReferencePoint] = list(scenario.reference)
        self._names = {name: pgn_of(c.frame_id) for name, c in contract.codecs.items()}
        # the frames seen so far by PGN, and those decoded, kept up to date as frames come
        # (a test that polls status() every few ms must not decode the whole run each time)
        self._seen = 0
        self._by_pgn: dict[int, list[tuple[float, int, bytes]]] = {}
        self._decoded: dict[str, list[tuple[float, dict[str, Any]]]] = {}
        self._decoded_upto: dict[str, int] = {}
        self.closed = False
        limit = self.contract["PositionRequest"].signals
        #: the farthest target ``request`` takes [mm] and why: what TargetPosition carries;
        #: a virtual rig's strokes too (a scenario file refuses a target beyond them)
        self.max_target_mm = next(s.maximum for s in limit if s.name == "TargetPosition")
        self.max_target_why = "TargetPosition carries"

    def _require_open(self, call: str) -> None:
        """A closed rig drives nothing more (its reads still work: frames, trace, report)."""
        if self.closed:
            raise RigError(f"{call}: the rig is closed (after close() or its with-block); "
                           f"make a new one")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def virtual(cls, seed: int = 1, params: str | Path | None = None,
                plant: dict[str, Any] | None = None, ecu: dict[str, Any] | None = None,
                observer_initial: dict[str, Any] | None = None, feedback: str = "observer",
                initial_position_mm: float = 0.0, bitrate: int = 500_000, noise: bool = True,
                name: str = "rig") -> VirtualRig:
        """A rig in virtual time; the keyword arguments are the scenario file's keys."""
        data: dict[str, Any] = {
            "name": name, "duration_s": OPEN_ENDED_S, "seed": seed, "arm": "manual",
            "reference": [{"t_s": 0.0, "position_mm": initial_position_mm, "enable": False}],
            "plant": plant or {}, "ecu": ecu or {}, "feedback": feedback,
            "initial_position_mm": initial_position_mm, "bitrate": bitrate, "noise": noise}
        if observer_initial is not None:
            data["observer_initial"] = observer_initial
        scenario = build(Scenario, data, "ClutchRig.virtual")
        object.__setattr__(scenario, "source", "ClutchRig.virtual")
        _check(scenario)
        plant_params, ecu_params = scenario_parameters(scenario, params)
        return VirtualRig(scenario, plant_params, ecu_params)

    @classmethod
    def from_scenario(cls, scenario: Scenario, plant_params: ParameterSet,
                      ecu_params: ParameterSet, record_frames: bool = True) -> VirtualRig:
        """A virtual rig playing a scenario file as it is (``sim_bus run``)."""
        return VirtualRig(scenario, plant_params, ecu_params, record_frames=record_frames,
                          scripted=True)

    @classmethod
    def on_bus(cls, bus: can.BusABC, contract: BusContract | None = None, wait_s: float = 15.0,
               seed: int = 1, name: str = "rig") -> BusRig:
        """A rig on a python-can bus where a plant and an ECU already run."""
        return BusRig(bus, contract or load_contract(), wait_s, seed, name)

    # ----------------------------------------------------------------- engine (subclasses)
    def now(self) -> float:
        """Seconds since the rig's start."""
        raise NotImplementedError

    def run_for(self, seconds: float) -> None:
        raise NotImplementedError

    def _frames_since(self, start: int) -> list[tuple[float, int, bytes]]:
        """The frames seen on the bus from the ``start``-th on: (t_s, identifier, data)."""
        raise NotImplementedError

    def _index(self) -> None:
        new = self._frames_since(self._seen)
        self._seen += len(new)
        for frame in new:
            self._by_pgn.setdefault(pgn_of(frame[1]), []).append(frame)

    def _set_scenario(self, scenario: Scenario) -> None:
        raise NotImplementedError

    def _add_fault(self, spec: FaultSpec) -> None:
        raise NotImplementedError

    def _record(self) -> BusRecord:
        raise NotImplementedError

    def _extra_report(self) -> dict[str, Any]:
        return {}

    @property
    def trace(self) -> dict[str, np.ndarray]:
        """The trace so far, the scenario report's columns (``t_s``, ``y_m``, ...)."""
        raise NotImplementedError

    def position_mm(self) -> float:
        raise NotImplementedError

    def close(self) -> None:
        """End the rig: a bus rig's runner stops; run_for, request, arm and inject refuse."""
        self.closed = True

    def __enter__(self) -> ClutchRig:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ----------------------------------------------------------------- requests
    def _next_request_time(self) -> float:
        """The driver's next 10 ms request at or after now."""
        k = math.ceil(self.now() / self.request_period_s - 1e-6)
        return k * self.request_period_s

    def request(self, position_mm: float, enable: bool = True) -> float:
        """Request ``position_mm`` [mm] from the driver's next request on; returns that time."""
        self._require_open("request")
        hi = self.max_target_mm
        if not (isinstance(position_mm, int | float) and 0.0 <= position_mm <= hi):
            raise RigError(f"request({position_mm!r}): {self.max_target_why} 0..{hi:g} mm")
        # the driver's first request (t = 0) carries the rig's initial Enable = 0: a request
        # made before it went out takes effect from the next one, so that an enabled first
        # request is an Enable 0 -> 1 edge and arms the ECU
        t = max(round(self._next_request_time(), 9), self.request_period_s)
        point = ReferencePoint(t_s=t, position_mm=float(position_mm), enable=bool(enable))
        if self.points and self.points[-1].t_s >= t - 1e-9:
            self.points[-1] = replace(point, t_s=self.points[-1].t_s)
        else:
            self.points.append(point)
        self._set_scenario(replace(self.scenario, reference=tuple(self.points)))
        return self.points[-1].t_s

    def arm(self, timeout_s: float = 0.5) -> float:
        """The arming edge: Enable 0 (if the last request was enabled), then Enable 1 with the
        last target; returns once a ClutchECUStatus says Hold, W1 or W2. RigError naming
        the status when it does not within ``timeout_s``."""
        self._require_open("arm")
        target = self.points[-1].position_mm if self.points else 0.0
        if self.points and self.points[-1].enable:
            self.request(target, enable=False)
        self.run_for(self._next_request_time() - self.now() + self.request_period_s + 1e-4)
        t_edge = self.request(target, enable=True)
        deadline = t_edge + timeout_s
        while self.now() < deadline:
            self.run_for(self.request_period_s)
            status = [(t, v) for t, v in self.frames("ClutchECUStatus") if t > t_edge]
            if status and int(status[-1][1]["Mode"]) in ARMED_MODES:
                return status[-1][0]
        last = self.status()
        raise RigError(f"the ECU did not arm within {timeout_s} s of the Enable 0 -> 1 edge: "
                       f"{self._describe(last)}")

    def _describe(self, status: dict[str, Any] | None) -> str:
        if status is None:
            return "no ClutchECUStatus frame seen"
        from ecu.safety import fault_names

        mode = Mode(int(status["Mode"])).name
        return f"Mode {mode}, faults {', '.join(fault_names(int(status['FaultFlags']))) or 'none'}"

    # ----------------------------------------------------------------- what happened
    def frames(self, message: str) -> list[tuple[float, dict[str, Any]]]:
        """Every frame of ``message`` seen so far (any source address and priority), decoded:
        [(t_s, signals)]; a frame that does not decode (a fault) is left out."""
        if message not in self._names:
            raise RigError(f"no message {message!r} in the DBC (known: "
                           f"{', '.join(sorted(self._names))})")
        self._index()
        raw = self._by_pgn.get(self._names[message], [])
        decoded = self._decoded.setdefault(message, [])
        codec = self.contract[message]
        for t, _, data in raw[self._decoded_upto.get(message, 0):]:
            try:
                decoded.append((t, codec.decode(data)))
            except FrameError:
                continue
        self._decoded_upto[message] = len(raw)
        return [(t, dict(values)) for t, values in decoded]  # the caller's to change

    def _last(self, message: str) -> dict[str, Any] | None:
        self._index()
        codec = self.contract[message]
        for _, _, data in reversed(self._by_pgn.get(self._names[message], [])):
            try:
                return codec.decode(data)
            except FrameError:
                continue
        return None

    def status(self) -> dict[str, Any] | None:
        """The last ClutchECUStatus, decoded (None before the first)."""
        return self._last("ClutchECUStatus")

    def valves(self) -> tuple[bool, bool]:
        """(supply, exhaust) of the last ValveCommand on the bus (closed before the first)."""
        v = self._last("ValveCommand")
        return (False, False) if v is None else (bool(v["SupplyValve"]), bool(v["ExhaustValve"]))

    def last_request(self) -> ReferencePoint:
        return self.points[-1]

    def settle_time(self, band_mm: float = 0.2) -> float | None:
        """Seconds from the last request until the true position entered its target ± band
        for good; None if it is not inside now."""
        point = self.points[-1]
        trace = self.trace
        if not len(trace.get("t_s", ())):
            return None
        return settle_time(trace["t_s"], trace["y_m"] * 1e3, point.position_mm, point.t_s,
                           band_mm)

    def inject(self, fault: dict[str, Any]) -> FaultSpec:
        """A fault in the scenario format (``kind``, ``message``, ``duration_s``, ...) from now
        (or from ``t_s``, not before now); a bad one is an error naming the key."""
        self._require_open("inject")
        if not isinstance(fault, dict):
            raise RigError(f"inject({fault!r}): a fault is a mapping of its keys, e.g. "
                           f"{{'kind': 'drop', 'message': 'ClutchPosition', 'duration_s': 0.02}}")
        now = round(self.now(), 9)
        data = {"t_s": now, **fault}
        spec = build(FaultSpec, data, "ClutchRig.inject")
        _check_fault("ClutchRig.inject", "fault", spec)
        if spec.t_s < now - 1e-9:
            raise ParameterError("ClutchRig.inject", "t_s", f"{spec.t_s} s is in the past "
                                 f"(now {now:.4f} s)")
        self._add_fault(spec)
        self._set_scenario(replace(self.scenario, faults=(*self.scenario.faults, spec)))
        return spec

    def report(self) -> dict[str, Any]:
        """The scenario report so far (steps, expectations, observer, timing)."""
        now = max(self.now(), 1e-3)
        scenario = replace(self.scenario, duration_s=now, reference=tuple(self.points))
        trace = self.trace
        wall = self._wall_s()
        return build_report(scenario, trace, wall, self._record(), self._extra_report())

    def _wall_s(self) -> float:
        return 0.0


class VirtualRig(ClutchRig):
    """The rig in virtual time (``ClutchRig.virtual``, ``ClutchRig.from_scenario``)."""

    def __init__(self, scenario: Scenario, plant_params: ParameterSet, ecu_params: ParameterSet,
                 record_frames: bool = True, scripted: bool = False) -> None:
        super().__init__(scenario, load_contract())
        self.sim = CoSimulation(scenario, plant_params, ecu_params, self.contract,
                                record_frames=record_frames)
        self.scripted = scripted
        for who, params in (("the plant's", plant_params), ("the ECU's", ecu_params)):
            stroke_mm = params.actuator.stroke_m * 1e3
            if stroke_mm < self.max_target_mm:
                self.max_target_mm, self.max_target_why = stroke_mm, f"{who} stroke is"

    def now(self) -> float:
        return self.sim.now_s

    def run_for(self, seconds: float) -> None:
        self._require_open("run_for")
        if seconds < 0:
            raise RigError(f"run_for({seconds}): a duration is not negative")
        self.sim.run_until(self.sim.now_s + seconds)

    def _frames_since(self, start: int) -> list[tuple[float, int, bytes]]:
        return [(t, i, d) for t, _, i, d in self.sim.frames[start:]]

    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.sim.set_scenario(scenario)

    def _add_fault(self, spec: FaultSpec) -> None:
        self.sim.inject(spec)

    def _record(self) -> BusRecord:
        return self.sim.driver.record

    @property
    def trace(self) -> dict[str, np.ndarray]:
        return self.sim.trace.array()

    def position_mm(self) -> float:
        """The true piston position now [mm]."""
        return self.sim.plant.y * 1e3

    def report(self) -> dict[str, Any]:
        if self.scripted:  # a scenario file: judged over its own duration
            return build_report(self.scenario, self.trace, self.sim.wall_s, self._record(),
                                self._extra_report())
        return super().report()

    def _wall_s(self) -> float:
        return self.sim.wall_s

    def _extra_report(self) -> dict[str, Any]:
        sim = self.sim
        return {"mode": "virtual_time",
                "bus": {"bitrate": self.scenario.bitrate, "frames": sim.bus.frames,
                        "load": round(sim.bus.busy_ns / max(sim.now_ns, 1), 4)},
                "faults": sim.injector.counts()}


class _Recorder:
    """The bus rig's node: the scenario driver, and every frame kept with its time."""

    def __init__(self, driver: ScenarioDriver) -> None:
        self.driver = driver
        self.period_s = driver.period_s
        self.frames: list[tuple[float, int, bytes]] = []
        self.t0: float | None = None

    def on_frame(self, frame_id: int, data: bytes, t_s: float,
                 now_s: float | None = None) -> list[tuple[int, bytes]]:
        if self.t0 is not None:
            self.frames.append((t_s - self.t0, frame_id, data))
        return self.driver.on_frame(frame_id, data, t_s, now_s)

    def on_tick(self, t_s: float) -> list[tuple[int, bytes]]:
        if self.t0 is None:
            self.t0 = t_s
        return self.driver.on_tick(t_s)

    def on_stop(self, t_s: float) -> list[tuple[int, bytes]]:
        return self.driver.on_stop(t_s)


class BusRig(ClutchRig):
    """The rig on a live bus (``ClutchRig.on_bus``)."""

    def __init__(self, bus: can.BusABC, contract: BusContract, wait_s: float, seed: int,
                 name: str) -> None:
        data = {"name": name, "duration_s": OPEN_ENDED_S, "seed": seed, "arm": "manual",
                "reference": [{"t_s": 0.0, "position_mm": 0.0, "enable": False}]}
        scenario = build(Scenario, data, "ClutchRig.on_bus")
        super().__init__(scenario, contract)
        wait_for_nodes(bus, contract, wait_s)
        self.injector = FaultInjector([], contract, OPEN_ENDED_S, seed)
        self.driver = ScenarioDriver(scenario, contract, record_trace=True,
                                     injector=self.injector)
        self.recorder = _Recorder(self.driver)
        self.runner = WallClockRunner(bus, self.recorder)
        self._wall0 = time.perf_counter()
        self._thread = threading.Thread(target=self.runner.run, name="clutch-rig", daemon=True)
        self._thread.start()
        while self.recorder.t0 is None and self._thread.is_alive():
            time.sleep(0.001)

    def now(self) -> float:
        t0 = self.recorder.t0
        return 0.0 if t0 is None else self.runner.clock.now() - t0

    def run_for(self, seconds: float) -> None:
        self._require_open("run_for")
        if seconds < 0:
            raise RigError(f"run_for({seconds}): a duration is not negative")
        end = time.perf_counter() + seconds
        while (rest := end - time.perf_counter()) > 0:
            if not self._thread.is_alive():
                raise RigError(f"the rig's bus runner stopped: {self.runner.bus_error}")
            time.sleep(min(rest, 0.05))

    def _frames_since(self, start: int) -> list[tuple[float, int, bytes]]:
        return self.recorder.frames[start:]  # one slice: the runner thread only appends

    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.driver.scenario = scenario  # one reference swap: atomic for the runner thread

    def _add_fault(self, spec: FaultSpec) -> None:
        if not driver_can_inject(spec):
            raise RigError(f"on a bus the rig can fault only its own PositionRequest frames "
                           f"(drop, corrupt, repeat_counter, set, freeze) or silence itself "
                           f"(kind silence, node driver); {spec.kind} needs the processes "
                           f"(sim_bus demo, sim_bus plant --faults)")
        self.injector.add(spec, OPEN_ENDED_S)

    def _record(self) -> BusRecord:
        return self.driver.record

    @property
    def trace(self) -> dict[str, np.ndarray]:
        return self.driver.trace.array()

    def position_mm(self) -> float:
        """The true position from the last PlantTruth, else the last measured ClutchPosition."""
        truth = self._last("PlantTruth")
        if truth is not None:
            return float(truth["TruePosition"])
        position = self._last("ClutchPosition")
        if position is None:
            raise RigError("no position frame seen on the bus")
        return float(position["PistonPosition"])

    def _wall_s(self) -> float:
        return time.perf_counter() - self._wall0

    def _extra_report(self) -> dict[str, Any]:
        return {"mode": "realtime", "driver": self.runner.summary().as_dict()}

    def close(self) -> None:
        super().close()
        self.runner.stop_requested = True
        self._thread.join(timeout=5)
