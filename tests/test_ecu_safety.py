"""The ECU node's safety rules, one test each, driven frame by frame with explicit times.

Each test states the rule and would catch its violation: frames go in with their receive
times, ticks with theirs, and what comes out is decoded through the DBC.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ecu.contract import BusContract, Frame
from ecu.controller import Mode
from ecu.core import EcuCore, Feedback
from ecu.node import EcuNode
from ecu.params import ParameterError, ParameterSet, load_parameters
from ecu.safety import Fault, ResponseMonitor
from sim_bus.cosim import run_cosimulation
from sim_bus.scenario import FaultSpec, ReferencePoint, scenario_parameters

T = 0.001  # the sample period


class Bench:
    """An ECU node with a scripted actuator and transmission controller."""

    def __init__(self, params: ParameterSet, contract: BusContract,
                 feedback: Feedback = Feedback.OBSERVER, **safety: object) -> None:
        sp = dataclasses.replace(params.safety, **safety)  # type: ignore[arg-type]
        self.contract = contract
        self.node = EcuNode(EcuCore(params, feedback=feedback), contract, sp)
        self.counters = {"ClutchPosition": 0, "PositionRequest": 0, "PressureSensor": 0}
        self.valves: list[tuple[float, int, int]] = []
        self.status: list[tuple[float, int, int]] = []

    def _counter(self, name: str) -> int:
        c = self.counters[name]
        self.counters[name] += 1
        return c % 16

    def _take(self, frames: list[Frame], t: float) -> list[Frame]:
        for frame_id, data in frames:
            if frame_id == self.contract["ValveCommand"].frame_id:
                v = self.contract.decode("ValveCommand", data)
                self.valves.append((t, int(v["SupplyValve"]), int(v["ExhaustValve"])))
            elif frame_id == self.contract["ClutchECUStatus"].frame_id:
                v = self.contract.decode("ClutchECUStatus", data)
                self.status.append((t, int(v["Mode"]), int(v["FaultFlags"])))
        return frames

    def position(self, y_mm: float, t: float, status: int = 0, counter: int | None = None,
                 corrupt: bool = False) -> list[Frame]:
        codec = self.contract["ClutchPosition"]
        data = bytearray(codec.encode({"SensorStatus": status, "PistonPosition": y_mm},
                                      self._counter("ClutchPosition") if counter is None else counter))
        if corrupt:
            data[0] ^= 0xFF
        return self._take(self.node.on_frame(codec.frame_id, bytes(data), t), t)

    def request(self, target_mm: float, enable: bool, t: float, corrupt: bool = False,
                check_range: bool = True) -> list[Frame]:
        codec = self.contract["PositionRequest"]
        data = bytearray(codec.encode({"Enable": int(enable), "TargetPosition": target_mm},
                                      self._counter("PositionRequest"), check_range=check_range))
        if corrupt:
            data[0] ^= 0xFF
        return self._take(self.node.on_frame(codec.frame_id, bytes(data), t), t)

    def pressure(self, p_kpa: float, t: float, status: int = 0) -> list[Frame]:
        codec = self.contract["PressureSensor"]
        data = codec.encode({"SensorStatus": status, "PressureA": p_kpa},
                            self._counter("PressureSensor"))
        return self._take(self.node.on_frame(codec.frame_id, data, t), t)

    def tick(self, t: float) -> list[Frame]:
        return self._take(self.node.on_tick(t), t)

    def arm(self, target_mm: float, t: float) -> None:
        self.request(target_mm, False, t)
        self.request(target_mm, True, t + 0.0001)

    def run(self, y_mm: float, t0: float, t1: float, request: tuple[float, bool] | None = None
            ) -> float:
        """Position samples (and ticks, and requests every 10 ms) from t0 to t1."""
        t = t0
        k = 0
        while t < t1 - 1e-12:
            self.tick(t)
            if request is not None and k % 10 == 0:
                self.request(request[0], request[1], t + 0.0001)
            self.position(y_mm, t + 0.0002)
            k += 1
            t = t0 + k * T
        return t

    def last_valves(self) -> tuple[int, int]:
        return self.valves[-1][1:]

    def opened_since(self, t: float) -> bool:
        return any(s or e for tv, s, e in self.valves if tv >= t)


@pytest.fixture
def bench(params: ParameterSet, contract: BusContract) -> Bench:
    return Bench(params, contract)


def test_no_valve_opens_before_an_arming_edge(bench: Bench) -> None:
    """Enable = 1 alone (no 0 before it) arms nothing: valves closed, Mode Disarmed."""
    bench.run(0.0, 0.0, 0.05, request=(10.0, True))
    assert not bench.opened_since(0.0)
    assert bench.status and bench.status[-1][1] == Mode.DISARMED
    # the edge: Enable 0, then 1 -> the supply opens towards 10 mm
    bench.request(10.0, False, 0.0501)
    bench.run(0.0, 0.051, 0.06, request=(10.0, True))
    assert bench.opened_since(0.051) and bench.last_valves() == (1, 0)


def test_enable_zero_closes_the_valves_and_reports_off(bench: Bench) -> None:
    bench.arm(10.0, 0.0)
    bench.run(0.0, 0.0, 0.01, request=(10.0, True))
    assert bench.last_valves() == (1, 0)
    bench.run(0.0, 0.01, 0.03, request=(10.0, False))
    assert bench.last_valves() == (0, 0) and bench.status[-1][1] == Mode.OFF


def test_a_non_finite_estimate_is_a_latched_fault_not_a_crash(bench: Bench) -> None:
    """NaN in the observer: valves closed at once, ESTIMATE_DIVERGED, the observer reset at
    the next good sample, disarmed until a new edge; the node keeps serving."""
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.01, request=(10.0, True))
    bench.node.core.observer.state.x[1] = math.nan  # v̂
    out = bench.position(0.0, t)
    assert out and bench.last_valves() == (0, 0)
    t = bench.run(0.0, t + T, t + 0.05, request=(10.0, True))
    flags = [f for _, _, f in bench.status]
    assert any(f & Fault.ESTIMATE_DIVERGED for f in flags)
    assert not bench.opened_since(0.0101)  # nothing opens again without an edge
    assert bench.status[-1][1] == Mode.DISARMED
    assert np.isfinite(bench.node.core.observer.state.x).all()  # reset
    bench.request(10.0, False, t)
    bench.run(0.0, t + 0.001, t + 0.01, request=(10.0, True))
    assert bench.last_valves() == (1, 0)


def test_an_exception_inside_puts_the_ecu_in_fault_and_it_keeps_serving(
        bench: Bench, monkeypatch: pytest.MonkeyPatch) -> None:
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.01, request=(10.0, True))

    def broken(*_args: object, **_kw: object) -> None:
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(bench.node.core, "step", broken)
    out = bench.position(0.0, t)
    assert len(out) == 1 and bench.last_valves() == (0, 0)
    assert bench.node.counters.internal_errors == 1
    monkeypatch.undo()
    bench.run(0.0, t + T, t + 0.03, request=(10.0, True))
    assert any(f & Fault.INTERNAL for _, _, f in bench.status)
    assert not bench.opened_since(t)


def test_a_crc_valid_request_beyond_the_dbc_range_is_not_acted_on(bench: Bench) -> None:
    """A 60 mm request at 20 mm (the review's R3): rejected, flagged, the target kept."""
    bench.arm(20.0, 0.0)
    t = bench.run(20.0, 0.0, 0.05, request=(20.0, True))
    bench.request(60.0, True, t, check_range=False)
    assert bench.node.target_m == pytest.approx(0.020)
    bench.run(20.0, t + 0.0005, t + 0.03)
    assert not any(s for tv, s, _ in bench.valves if tv > t)  # no supply towards 60 mm
    assert any(f & Fault.REQUEST_INVALID for _, _, f in bench.status)


def test_bad_crc_requests_do_not_refresh_the_request_timeout(bench: Bench) -> None:
    """Only corrupt requests for 150 ms: REQUEST_TIMEOUT fires after 100 ms, the
    valves close and the ECU disarms."""
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.01, request=(10.0, True))
    assert bench.last_valves() == (1, 0)
    k = 0
    while k < 150:
        tk = t + k * T
        bench.tick(tk)
        if k % 10 == 0:
            bench.request(10.0, True, tk + 0.0001, corrupt=True)
        bench.position(0.0, tk + 0.0002)
        k += 1
    timeout_at = [tv for tv, _, f in bench.status if f & Fault.REQUEST_TIMEOUT]
    assert timeout_at and timeout_at[0] <= t + 0.11 + 0.011
    assert not bench.opened_since(timeout_at[0])
    assert bench.node.counters.bad_frames["PositionRequest"] == 15


def test_on_request_timeout_keep_holds_the_last_target(params: ParameterSet,
                                                       contract: BusContract) -> None:
    bench = Bench(params, contract, request_timeout_action="keep")
    bench.arm(4.0, 0.0)
    bench.run(4.0, 0.0, 0.01, request=(4.0, True))
    bench.run(4.0, 0.01, 0.2)  # no requests at all
    assert any(f & Fault.REQUEST_TIMEOUT for _, _, f in bench.status)
    # still armed and holding the last target, not in FAULT
    assert bench.node.armed and bench.node.core.enabled
    assert bench.node.core.target_m == pytest.approx(0.004)
    assert bench.node.mode() == Mode.HOLD


def test_the_watchdog_closes_the_valves_and_the_observer_hears_it(bench: Bench) -> None:
    """No samples for more than 3 ms: valves-closed frames, Mode Fault, POSITION_TIMEOUT;
    the observer's delay line has the closed command, so it integrates no air."""
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.02, request=(10.0, True))
    assert bench.last_valves() == (1, 0)
    last_sample = t - T + 0.0002
    for k in range(20):
        bench.tick(t + k * T)
    closed_at = [tv for tv, s, e in bench.valves if tv > last_sample and not s and not e]
    assert closed_at and closed_at[0] - last_sample <= 0.003 + T + 1e-9
    queue = bench.node.core.observer.valves.supply_queue
    assert queue and queue[-1][1] is False
    assert bench.status[-1][1] == Mode.FAULT and bench.status[-1][2] & Fault.POSITION_TIMEOUT


@pytest.mark.parametrize("jump_mm", [5.0, 20.0])
def test_an_impossible_jump_is_rejected_answered_closed_and_still_advances_the_clock(
        bench: Bench, jump_mm: float) -> None:
    bench.arm(10.0, 0.0)
    t = bench.run(4.0, 0.0, 0.02, request=(10.0, True))
    assert bench.last_valves() == (1, 0)
    bench.tick(t)
    bench.position(4.0 + jump_mm, t + 0.0002)
    assert bench.last_valves() == (0, 0)
    assert bench.node.counters.rejected_samples["IMPLAUSIBLE_POSITION"] == 1
    assert bench.node.mode() == Mode.FAULT
    # the next plausible sample: the observer integrated over the rejected one's time too
    bench.tick(t + T)
    bench.position(4.0, t + T + 0.0002)
    obs = bench.node.core.observer
    assert obs.tick == bench.node.sample_tick(t + T + 0.0002) + obs.sample_ticks
    assert bench.last_valves() == (1, 0)


def test_a_plausible_move_is_accepted(bench: Bench) -> None:
    """0.5 mm in one sample is fast but possible (1 m/s allowed): accepted."""
    bench.arm(10.0, 0.0)
    t = bench.run(4.0, 0.0, 0.01, request=(10.0, True))
    bench.position(4.5, t)
    assert bench.node.counters.rejected_samples == {}


def test_a_bad_sensor_status_is_rejected_and_reported(bench: Bench) -> None:
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.01, request=(10.0, True))
    bench.tick(t)
    bench.position(0.0, t + 0.0002, status=2)
    bench.tick(t + T)
    assert bench.last_valves() == (0, 0)
    assert bench.node.mode() == Mode.FAULT and bench.node.fault_flags() & Fault.SENSOR_STATUS


def test_a_gap_of_sixteen_frames_is_not_taken_for_a_repeat(bench: Bench) -> None:
    """Counter 3 at t, counter 3 again 16 ms later (16 frames lost, R8): accepted, 15 lost."""
    bench.arm(10.0, 0.0)
    bench.position(4.0, 0.0, counter=2)
    bench.position(4.0, 0.001, counter=3)
    bench.position(4.0, 0.017, counter=3)
    c = bench.node.counters
    assert c.stale_frames == {} and c.lost_frames["ClutchPosition"] == 15
    assert c.accepted_samples == 3
    # the same counter 1 ms later is a repeat: dropped as stale
    bench.position(4.0, 0.018, counter=3)
    assert c.stale_frames["ClutchPosition"] == 1 and c.accepted_samples == 3


def test_a_fault_flag_is_carried_by_at_least_one_status_frame(bench: Bench) -> None:
    bench.arm(4.0, 0.0)
    t = bench.run(4.0, 0.0, 0.02, request=(4.0, True))
    bench.position(4.0, t, corrupt=True)  # one bad CRC between two status frames
    bench.run(4.0, t + 0.0005, t + 0.03, request=(4.0, True))
    carried = [f & Fault.POSITION_E2E for tv, _, f in bench.status if tv > t]
    assert carried[0] and not any(carried[1:])  # once, then cleared


def test_a_pressure_reading_expires_after_two_sample_periods(params: ParameterSet,
                                                             contract: BusContract) -> None:
    bench = Bench(params, contract, feedback=Feedback.PRESSURE_SENSOR)
    bench.pressure(300.0, 0.0)
    assert bench.node._pressure_now(0.0015) == pytest.approx(300e3)
    assert bench.node._pressure_now(0.0021) is None
    assert bench.node.fault_flags() & Fault.PRESSURE_SENSOR


# 1300 kPa: above the 950 kPa supply, and CRC-valid (PressureA carries up to 1310.7 kPa);
# taken as plausible while the upper bound was 1.5 MPa
@pytest.mark.parametrize("p_kpa,status", [(0.0, 0), (20.0, 0), (300.0, 2), (1300.0, 0)])
def test_an_implausible_or_faulty_pressure_reading_is_not_used(
        params: ParameterSet, contract: BusContract, p_kpa: float, status: int) -> None:
    bench = Bench(params, contract, feedback=Feedback.PRESSURE_SENSOR)
    bench.pressure(p_kpa, 0.0, status=status)
    assert bench.node._pressure_now(0.0005) is None
    assert bench.node.fault_flags() & Fault.PRESSURE_SENSOR


def test_a_pressure_bound_below_the_supply_is_refused_for_the_ecu_only() -> None:
    """The ECU's: a chamber at the supply pressure would read as a sensor fault. A plant's
    parameter set (a truck with a higher supply than the ECU's file) has no safety settings
    of its own, and loads."""
    low = load_parameters(overrides={"safety.pressure_max_pa": 9.0e5})
    with pytest.raises(ParameterError, match=r"safety.pressure_max_pa: 900000 Pa is below "
                                             r"actuator.supply_pressure_pa \(950000 Pa\)"):
        EcuCore(low)
    load_parameters(overrides={"actuator.supply_pressure_pa": 1.25e6})  # a plant's: fine


def test_the_built_in_safety_defaults_are_the_parameter_files() -> None:
    """A parameter file without a safety key gets the built-in default: the shipped file's
    value, never an older one (max_position_rate_m_s had stayed at 1.0 in the code when the
    file went to 0.5, which let a 1.08 mm spike latch NOT_FOLLOWING)."""
    from ecu.params import SafetyParams

    built_in, shipped = SafetyParams(), load_parameters().safety
    differ = {f.name: (getattr(built_in, f.name), getattr(shipped, f.name))
              for f in dataclasses.fields(SafetyParams)
              if getattr(built_in, f.name) != getattr(shipped, f.name)}
    assert not differ, differ


def test_the_observer_integrates_over_the_real_time_between_samples(bench: Bench) -> None:
    """A sample 5 ms after the previous one: the state is integrated to 5 ms + T, not to
    one sample period after the previous one."""
    bench.position(4.0, 0.0)
    obs = bench.node.core.observer
    assert obs.tick == obs.sample_ticks
    bench.position(4.0, 0.005)
    assert obs.tick == 50 + obs.sample_ticks


def test_a_stalled_ecu_knows_the_actuator_closed_its_valves(bench: Bench) -> None:
    """The ECU handles frames 20 ms late (a stall): the actuator's own command timeout
    (3 ms) closed the valves meanwhile, and the observer's delay line says so."""
    bench.arm(10.0, 0.0)
    bench.run(0.0, 0.0, 0.01, request=(10.0, True))
    assert bench.last_valves() == (1, 0)
    codec = bench.contract["ClutchPosition"]
    data = codec.encode({"SensorStatus": 0, "PistonPosition": 0.0}, bench._counter("ClutchPosition"))
    bench.node.on_frame(codec.frame_id, data, 0.0102, now_s=0.030)
    supply = [(due, v) for due, v in bench.node.core.observer.valves.supply_queue]
    delay = bench.node.core.observer.valves.supply_delay_ticks
    closed_at = round((0.0092 + 0.003) / 1e-4) + delay  # last send 9.2 ms + timeout
    assert (closed_at, False) in supply


@pytest.mark.parametrize("message", ["ClutchPosition", "PositionRequest"])
def test_a_sender_stuck_on_one_frame_stays_stale_however_long(bench: Bench, message: str) -> None:
    """The same frame (same alive counter) every period for 0.3 s: every repeat is stale,
    never taken for 16 lost frames; a stuck PositionRequest does not hold off the timeout."""
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.01, request=(10.0, True))
    codec = bench.contract[message]
    if message == "ClutchPosition":
        data = codec.encode({"SensorStatus": 0, "PistonPosition": 0.0}, bench._counter(message))
        period = T
    else:
        data = codec.encode({"Enable": 1, "TargetPosition": 10.0}, bench._counter(message))
        period = 0.01
    accepted = (bench.node.counters.accepted_samples if message == "ClutchPosition"
                else bench.node.counters.requests)
    for k in range(round(0.3 / period)):
        tk = t + k * period
        bench.tick(tk)
        bench._take(bench.node.on_frame(codec.frame_id, data, tk + 0.0001), tk)
        if message == "PositionRequest":  # the actuator keeps sampling meanwhile
            for j in range(1, 10):
                bench.position(0.0, tk + j * T)
    after = (bench.node.counters.accepted_samples if message == "ClutchPosition"
             else bench.node.counters.requests)
    assert after == accepted + 1  # the first of the stuck frames only
    if message == "ClutchPosition":
        assert not bench.opened_since(t + 0.005)
    else:
        assert any(f & Fault.REQUEST_TIMEOUT for _, _, f in bench.status)


def test_a_steady_new_track_after_a_jump_resyncs_as_a_latched_fault(bench: Bench) -> None:
    """The piston read 5 mm away for good (it moved while the sensor was frozen): rejected
    for position_resync_s, then taken as the new reference, IMPLAUSIBLE_POSITION latched
    (disarmed), the observer reset there; no lockout for ever."""
    bench.arm(10.0, 0.0)
    t = bench.run(4.0, 0.0, 0.02, request=(10.0, True))
    t = bench.run(9.0, t, t + 0.09, request=(10.0, True))
    assert bench.node.counters.rejected_samples["IMPLAUSIBLE_POSITION"] >= 85
    assert bench.node.armed
    t = bench.run(9.0, t, t + 0.03, request=(10.0, True))
    assert not bench.node.armed and bench.node.latched & Fault.IMPLAUSIBLE_POSITION
    assert bench.node.plausibility.reference_m == pytest.approx(0.009)
    assert bench.node.core.observer.state.y_m == pytest.approx(0.009, abs=1e-4)
    assert not bench.opened_since(t - 0.02)


def test_an_unsteady_bogus_reading_never_resyncs(bench: Bench) -> None:
    """Readings that jump about (a broken sensor) never form a steady track: rejected."""
    bench.arm(10.0, 0.0)
    t = bench.run(4.0, 0.0, 0.02, request=(10.0, True))
    rng = np.random.default_rng(0)
    for k in range(300):
        tk = t + k * T
        bench.tick(tk)
        bench.position(float(rng.uniform(10, 25)), tk + 0.0002)
    assert bench.node.plausibility.reference_m == pytest.approx(0.004)
    assert not bench.opened_since(t + 0.001)


def test_the_events_of_a_status_frame_that_failed_to_send_go_into_the_next(bench: Bench) -> None:
    bench.arm(4.0, 0.0)
    bench.run(4.0, 0.0, 0.005, request=(4.0, True))
    bench.position(4.0, 0.0052, corrupt=True)   # POSITION_E2E raised
    status_id = bench.contract["ClutchECUStatus"].frame_id
    bench.node.status_frame()                  # ... carried by a frame that is then lost
    bench.node.transmit_failed(status_id)
    _, data = bench.node.status_frame()
    flags = int(bench.contract.decode("ClutchECUStatus", data)["FaultFlags"])
    assert flags & Fault.POSITION_E2E and flags & Fault.TRANSMIT


def test_only_accepted_samples_keep_the_watchdog_quiet(bench: Bench) -> None:
    """Rejected samples arriving every 1 ms do not refresh the watchdog: after 3 ms of
    them, POSITION_TIMEOUT."""
    bench.arm(10.0, 0.0)
    t = bench.run(4.0, 0.0, 0.02, request=(10.0, True))
    for k in range(8):
        bench.tick(t + k * T)
        bench.position(4.0, t + k * T + 0.0002, status=2)  # sensor fault: rejected
    assert bench.node.blind and bench.node.fault_flags() & Fault.POSITION_TIMEOUT


def test_an_expired_pressure_reading_does_not_reach_the_controller(
        params: ParameterSet, contract: BusContract, monkeypatch: pytest.MonkeyPatch) -> None:
    bench = Bench(params, contract, feedback=Feedback.PRESSURE_SENSOR)
    bench.arm(4.0, 0.0)
    seen: list[float | None] = []
    original = bench.node.core.step

    def spy(y: float, tick: int, p_a: float | None = None, *args: object, **kw: object) -> object:
        seen.append(p_a)
        return original(y, tick, p_a, *args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(bench.node.core, "step", spy)
    bench.pressure(300.0, 0.0)
    bench.position(4.0, 0.0005)   # fresh: used
    bench.position(4.0, 0.0015)   # 1.5 ms old: used
    bench.position(4.0, 0.0035)   # 3.5 ms old: expired, the observer's estimate instead
    assert seen[0] == pytest.approx(300e3) and seen[1] == pytest.approx(300e3)
    assert seen[2] is None


# --------------------------------------------------------------- NOT_FOLLOWING, rising
# The monitor alone (``ecu.safety.NotFollowingMonitor``), fed sample by sample: the supply
# closed at t = 0, the piston rising from 4 mm. The air in chamber A when the supply's air
# settled holds the piston at rest at 5 mm (m_A = p_hold(5 mm)·V_A(5 mm)/(R·T0) with the
# parameter file's θ0, chamber B at ambient): the piston may coast there, and, since it
# cannot stop dead, 1 mm on (``not_following_travel_m``); beyond, only air the ECU did not
# command can push it, whatever the observer learns after the settling.

HOLD_Y_M = 0.005


def rise_flagged_at_mm(params: ParameterSet, speed_m_s: float,
                       learned: str = "nothing") -> float | None:
    """Where [mm] the monitor first flags the rise from 4 mm at ``speed_m_s`` (None: not
    up to 7 mm). ``learned``: what the observer's estimates do after the settling, as
    they do against a supply stuck open: m̂_A grows (its l_m term takes the inflow for a
    mass error) up to 1.5×, θ̂ falls (the extra force read as a lighter load) to 0.3×, or
    p̂_B stands at 2.5 bar (chamber B compressed by the stroke, not yet vented); or, as
    when the ECU pulses the exhaust against a coast, m̂_A falls to 0.7× ("vented")."""
    from ecu.safety import NotFollowingMonitor

    physics = EcuCore(params).observer.physics
    theta0 = np.array(params.observer.theta0)
    ambient = physics.p.ambient_pressure_pa
    m_hold = physics.holding_pressure_a(HOLD_Y_M, tuple(theta0)) * physics.volume_a(
        HOLD_Y_M) / physics.rt
    monitor = NotFollowingMonitor(params.safety, 0.003, physics)
    monitor.commanded(0.0, supply=False, exhaust=False)
    t0 = 0.003 + params.safety.not_following_settle_s
    for k in range(-20, 0):  # at rest at 4 mm while the supply's air settles
        assert not monitor.check(t0 + k * T, 0.0, 0.004, m_hold, ambient, theta0)
    for k in range(int(0.003 / (speed_m_s * T)) + 1):
        y = 0.004 + k * speed_m_s * T
        share = min(1.0, k / 30)  # what the observer learns, over the first 30 ms
        m_a = m_hold * {"m_A": 1 + 0.5 * share, "vented": 1 - 0.3 * share}.get(learned, 1.0)
        theta = theta0 * (1 - 0.7 * share) if learned == "theta" else theta0
        p_b = 2.5e5 if learned == "p_B" else ambient
        if monitor.check(t0 + k * T, speed_m_s, y, m_a, p_b, theta):
            return y * 1e3
    return None


@pytest.mark.parametrize("learned", ["nothing", "m_A", "theta", "p_B", "vented"])
def test_a_coast_on_chamber_as_own_air_is_excused_up_to_1_mm_past_where_it_holds(
        params: ParameterSet, learned: str) -> None:
    """At 30 mm/s (below the 50 mm/s coast bound) the rise is flagged once the piston stands
    1 mm past 5 mm, where the air of the settling holds it: not before (the air carried it
    there; at 5.0 mm the travel since the settling is 1 mm already), and not later for what
    the observer learned since, nor sooner for the air it reckons the ECU let out since
    (on worn trucks that reckoning ran 20 % high and latched healthy coasts). The excuse
    takes the m̂_A and θ̂ of the settling, and p̂_B at most ambient; with the m̂_A, θ̂ of
    now, or the compressed p̂_B, the rest force there is far from zero (checked first, so
    the case would show the difference)."""
    physics = EcuCore(params).observer.physics
    theta0 = np.array(params.observer.theta0)
    m_hold = physics.holding_pressure_a(HOLD_Y_M, tuple(theta0)) * physics.volume_a(
        HOLD_Y_M) / physics.rt
    at_6mm = {"m_A": physics.rest_force_n(0.005, 1.5 * m_hold, 1.013e5, theta0),
              "vented": -physics.rest_force_n(0.005, 0.7 * m_hold, 1.013e5, theta0),
              "theta": physics.rest_force_n(0.005, m_hold, 1.013e5, 0.3 * theta0),
              "p_B": -physics.rest_force_n(0.0045, m_hold, 2.5e5, theta0)}
    assert learned == "nothing" or at_6mm[learned] > 1000.0
    flagged = rise_flagged_at_mm(params, 0.03, learned)
    assert flagged is not None and 6.0 <= flagged <= 6.06


@pytest.mark.parametrize("bottom_mm", [4.0, 4.5])
def test_the_air_that_left_in_a_fall_is_off_the_coast_excuse(params: ParameterSet,
                                                             bottom_mm: float) -> None:
    """The supply's air settles at 8 mm; the exhaust takes the piston down at 50 mm/s with
    m̂_A falling to the air that holds 5 mm; at the bottom the piston turns and rises at
    30 mm/s (a supply that stuck open as the exhaust closed). The air the fall let out is
    off the excuse: flagged 1 mm past 5 mm, 6.0-6.06 mm, as after a settling at 5 mm (with
    the air of the settling kept, a review found such rises carried 3-4 mm further)."""
    from ecu.safety import NotFollowingMonitor

    physics = EcuCore(params).observer.physics
    theta0 = np.array(params.observer.theta0)
    air = {y: physics.holding_pressure_a(y, tuple(theta0)) * physics.volume_a(y) / physics.rt
           for y in (0.008, HOLD_Y_M)}
    monitor = NotFollowingMonitor(params.safety, 0.003, physics)
    monitor.commanded(0.0, supply=False, exhaust=True)
    t = 0.003 + params.safety.not_following_settle_s
    assert not monitor.check(t, 0.0, 0.008, air[0.008], 1.013e5, theta0)
    n_fall = round((8.0 - bottom_mm) / 0.05)
    for k in range(1, n_fall + 1):  # 0.05 mm a sample: 50 mm/s
        share = min(1.0, k / round(3.0 / 0.05))  # the air of 5 mm reached 3 mm down
        t += T
        assert not monitor.check(t, -0.05, 0.008 - k * 5e-5,
                                 air[0.008] + share * (air[HOLD_Y_M] - air[0.008]), 1.013e5,
                                 theta0)
    monitor.commanded(t, supply=False, exhaust=False)
    y, flagged = bottom_mm * 1e-3, None
    while y < 0.0075 and flagged is None:
        t, y = t + T, y + 0.03 * T
        if monitor.check(t, 0.03, y, air[HOLD_Y_M], 1.013e5, theta0):
            flagged = y * 1e3
    assert flagged is not None and 6.0 <= flagged <= 6.06


def test_a_rise_faster_than_the_coast_bound_is_flagged_after_1_mm_of_travel(
        params: ParameterSet) -> None:
    """At 60 mm/s, above ``not_following_coast_speed_m_s``, the air of the settling does
    not excuse the rise: it is flagged at 1 mm of travel since the settling, 5.0 mm (where
    the mean speed over the last 20 ms, from rest, reaches the bound too)."""
    flagged = rise_flagged_at_mm(params, 0.06)
    assert flagged is not None and 5.0 <= flagged <= 5.07


def test_a_stick_slip_jump_over_the_coast_bound_is_judged_by_the_air(
        params: ParameterSet) -> None:
    """A seal letting go past a 23 mm target (chamber B venting behind the piston) jumps
    0.4 mm at up to 54 mm/s and sticks again: over the coast bound for a few samples, not
    for a run. The mean speed over 20 ms stays below the bound, so the air of the settling
    judges it, and that air holds the piston far beyond (not flagged); the same jump kept
    up for 20 ms is flagged. (Judged on the filtered speed alone, such a jump latched 2 of
    1440 healthy long-stroke runs, both 0 -> 23 mm, 2026-12-22.)"""
    from ecu.safety import NotFollowingMonitor

    physics = EcuCore(params).observer.physics
    theta0 = np.array(params.observer.theta0)
    ambient = physics.p.ambient_pressure_pa
    y0 = 0.023
    m_far = 1.5 * physics.holding_pressure_a(y0, tuple(theta0)) * physics.volume_a(
        y0) / physics.rt  # the air after a long stroke: it could carry the piston on
    assert physics.rest_force_n(y0 + 0.002, m_far, ambient, theta0) > 0.0

    def run(jump_samples: int) -> bool:
        monitor = NotFollowingMonitor(params.safety, 0.003, physics)
        monitor.commanded(0.0, supply=False, exhaust=False)
        t, y = 0.003 + params.safety.not_following_settle_s, y0
        assert not monitor.check(t, 0.0, y, m_far, ambient, theta0)
        flagged = False
        for k in range(90):  # creep at 25 mm/s for 1.1 mm, the jump at 54 mm/s, creep again
            speed = 0.054 if 45 <= k < 45 + jump_samples else 0.025
            t, y = t + T, y + speed * T
            flagged = flagged or monitor.check(t, speed, y, m_far, ambient, theta0)
        return flagged

    assert not run(8)
    assert run(25)


@pytest.mark.parametrize(("missing", "waits"), [(1, 2), (2, 4), (4, 8), (5, 10), (40, 10),
                                               (None, 10)])
def test_after_a_gap_the_check_waits_two_samples_per_missing_one_at_most_ten(
        params: ParameterSet, missing: int | None, waits: int) -> None:
    """The velocity filter integrates over lost samples (ẋ from the position over the real
    time); it needs a sample or two per missing one to settle, not ten after a single lost
    frame (with 30 % of the position frames lost the check was off most of the time, and
    12 of 16 supplies stuck open went unflagged). After the watchdog (None) or a long gap:
    ten. A fast rise 1 mm past the settling is then flagged on the first sample that counts
    three too-fast samples after the wait."""
    from ecu.safety import NotFollowingMonitor

    monitor = NotFollowingMonitor(params.safety, 0.003, EcuCore(params).observer.physics)
    monitor.commanded(0.0, supply=False, exhaust=False)
    t0 = 0.003 + params.safety.not_following_settle_s
    assert not monitor.check(t0, 0.0, 0.004, 1e-4, 1.013e5, np.array(params.observer.theta0))
    monitor.gap(missing)
    k = 1
    while not monitor.check(t0 + k * T, 0.2, 0.0052 + k * 1e-5, 1e-4, 1.013e5,
                            np.array(params.observer.theta0)):
        k += 1
        assert k < 30
    assert k == waits + monitor.samples_needed


def test_a_slow_fall_is_not_following_only_once_the_piston_is_near_or_below_the_target(
        params: ParameterSet) -> None:
    """The exhaust has been closed past its settling and the piston falls from 20 mm. At
    30 mm/s towards a 12 mm target that is the fall the ECU vented for (the closed chamber
    carries it there): not flagged down to 1 mm above the target, flagged from there on.
    At 90 mm/s, faster than chamber A's own air carries it (the 50 mm/s coast bound, over
    20 ms too), or with no target (the ECU does not control), the fall is flagged after
    its 1 mm of travel, three samples too fast, as at a hold (the fast one once the 20 ms
    window shows its speed)."""
    from ecu.safety import NotFollowingMonitor

    theta = np.array(params.observer.theta0)

    def first_flag(speed_m_s: float, target_m: float | None) -> float:
        monitor = NotFollowingMonitor(params.safety, 0.003, EcuCore(params).observer.physics)
        monitor.commanded(0.0, supply=False, exhaust=False)
        t0 = 0.003 + params.safety.not_following_settle_s
        for k in range(400):
            y = 0.020 - speed_m_s * T * k
            if monitor.check(t0 + k * T, -speed_m_s, y, 1e-4, 1.013e5, theta, target_m):
                return round(y, 9)
        return math.nan

    assert first_flag(0.03, 0.012) == 0.01298  # the first sample below 13 mm
    assert first_flag(0.03, None) == 0.01898  # 1 mm below 20 mm
    assert first_flag(0.09, 0.012) == 0.0182  # once the 20 ms window holds the speed too


def test_a_lost_frame_soon_after_the_watchdog_does_not_cut_its_wait_short(
        params: ParameterSet) -> None:
    """The watchdog's gap, then 4 samples later a single lost frame: the check still waits
    out the watchdog's ten samples (found by review: the lost frame's two replaced them)."""
    from ecu.safety import NotFollowingMonitor

    monitor = NotFollowingMonitor(params.safety, 0.003, EcuCore(params).observer.physics)
    monitor.commanded(0.0, supply=False, exhaust=False)
    t0 = 0.003 + params.safety.not_following_settle_s
    theta = np.array(params.observer.theta0)
    assert not monitor.check(t0, 0.0, 0.004, 1e-4, 1.013e5, theta)
    monitor.gap(None)
    k = 1
    while True:
        if k == 5:
            monitor.gap(1)
        if monitor.check(t0 + k * T, 0.2, 0.0052 + k * 1e-5, 1e-4, 1.013e5, theta):
            break
        k += 1
        assert k < 30
    assert k == 10 + monitor.samples_needed


def test_a_supply_stuck_open_with_30_percent_of_the_position_frames_lost_is_flagged(
        ) -> None:
    """A supply stuck open at a 4.5 mm hold while 30 % of the position frames are lost (8
    trucks of the default fleet): NOT_FOLLOWING within 100 ms of the stick (measured, 16
    trucks: 21-71 ms; with ten samples' wait after every lost one, 4 of 16 in 1.1 s)."""
    from test_faults import fleet_truck

    for index in range(8):
        base = fleet_truck(3, index)
        scenario = dataclasses.replace(
            base, duration_s=1.0, expect=(),
            reference=(ReferencePoint(0.0, 0.0), ReferencePoint(0.1, 4.5)),
            faults=(FaultSpec(t_s=0.0, kind="drop", message="ClutchPosition", probability=0.3,
                              duration_s=1.0),
                    FaultSpec(t_s=0.5, kind="stuck_valve", valve="supply", state="open",
                              duration_s=0.5)))
        plant, ecu = scenario_parameters(scenario)
        result = run_cosimulation(scenario, plant, ecu)
        flagged = [t for t, _, f in result.driver.record.status if f & Fault.NOT_FOLLOWING]
        assert flagged and 0.5 < flagged[0] <= 0.6, (index, flagged[:1])


# --------------------------------------------------------------- AIR_LEAK
P0 = 1.013e5  # the parameter file's ambient pressure [Pa]


def test_a_hold_that_needs_the_supply_a_quarter_of_the_time_is_an_air_leak(
        params: ParameterSet) -> None:
    """Held at 4.5 mm with the supply opened every 4th sample and the exhaust never: flagged
    once the target has stood 100 ms and 200 samples of the hold are in (the share is 25 %),
    not before, and from then on while it lasts; every 5th sample (20 %) is never flagged."""
    from ecu.safety import AirLeakMonitor

    def flags(every: int) -> list[float]:
        monitor = AirLeakMonitor(params.safety, T, P0)
        return [k * T for k in range(600)
                if monitor.update(k * T, 0.0045, True, 0.0046, P0, k % every == 0, False)]

    raised = flags(4)
    assert raised[0] == pytest.approx(0.1 + 0.199) and len(raised) == 600 - 299
    assert flags(5) == []


@pytest.mark.parametrize("interruption", ["exhaust", "new target", "out of the band",
                                          "control off", "chamber B not vented"])
def test_an_air_leak_window_starts_afresh_when_the_hold_is_not_steady(
        params: ParameterSet, interruption: str) -> None:
    """The supply half of the time, but at 0.35 s one sample that is not a steady hold (the
    ECU lets air out, a new target, the piston 1 mm off, control not allowed, p̂_B 5 kPa
    from ambient: chamber B still relaxing after a stroke): the flag drops, and comes back
    only a full window after it (and, for a new target, its 100 ms of approach)."""
    from ecu.safety import AirLeakMonitor

    monitor = AirLeakMonitor(params.safety, T, P0)
    flagged = []
    for k in range(800):
        t, target, y, control, exhaust, p_b = k * T, 0.0045, 0.0045, True, False, P0
        if k == 350:
            exhaust = interruption == "exhaust"
            y = 0.0055 if interruption == "out of the band" else y
            control = interruption != "control off"
            p_b = P0 + 5e3 if interruption == "chamber B not vented" else P0
        if k >= 350 and interruption == "new target":
            target = y = 0.005
        if monitor.update(t, target, control, y, p_b, k % 2 == 0, exhaust):
            flagged.append(t)
    assert flagged[0] == pytest.approx(0.299)  # before the interruption
    after = [t for t in flagged if t >= 0.35]
    settle = 0.1 if interruption in ("new target", "control off") else 0.0
    assert after[0] == pytest.approx(0.351 + settle + 0.199, abs=1.5e-3)


def test_an_air_leak_hold_is_one_hold_through_rounding_and_a_wavering_share(
        params: ParameterSet) -> None:
    """A target resent rounded differently (4.500 / 4.501 / 4.499 mm, one DBC step) is the
    same hold; the flag, once raised at 30 %, stands while the share stays above half the
    limit (12.5 %) and drops below it: one raise for the hold, not one per wobble."""
    from ecu.safety import AirLeakMonitor

    monitor = AirLeakMonitor(params.safety, T, P0)
    raises, was = 0, False
    states = []
    for k in range(1200):
        target = 0.0045 + (k // 10 % 3 - 1) * 1e-6
        # 30 % for 0.5 s, then 15 % (above half the limit) for 0.4 s, then 10 %
        every = 10 / 3 if k < 500 else (20 / 3 if k < 900 else 10)
        supply = int(k / every) != int((k - 1) / every)
        now = monitor.update(k * T, target, True, 0.0045, P0, supply, False)
        raises += now and not was
        was = now
        states.append(now)
    assert raises == 1
    assert states[499] and states[890]  # through the 15 % stretch
    assert not any(states[1100:])  # the 10 % window: below half the limit


@pytest.mark.parametrize(("rise_mm", "flagged"), [(0.0, True), (0.5, True), (2.0, False)])
def test_supply_that_does_not_lift_a_piston_below_the_target_is_an_air_leak(
        params: ParameterSet, rise_mm: float, flagged: bool) -> None:
    """The piston 3 mm below a 6 mm target, the supply open 40 % of the time: if it rises
    less than 1 mm in 200 ms (a stuck-open exhaust takes that air; a healthy actuator
    would be lifted by millimetres) it is an air leak; rising 2 mm it is an approach."""
    from ecu.safety import AirLeakMonitor

    monitor = AirLeakMonitor(params.safety, T, P0)
    raised = False
    for k in range(320):  # the window is full from 0.299 s
        y = 0.003 + rise_mm * 1e-3 * k / 200  # rising rise_mm in each 200 ms
        raised |= monitor.update(k * T, 0.006, True, y, P0, k % 5 < 2, False)
    assert raised is flagged


# --------------------------------------------------------------- NO_RESPONSE
STROKE = 0.025  # the parameter file's stroke [m]


def response_run(params: ParameterSet, readings: list[float], estimates: list[float],
                 forces: list[float]) -> tuple[list[int], ResponseMonitor]:
    """The samples (indices) at which a fresh ``ResponseMonitor`` trips, and the monitor."""
    monitor = ResponseMonitor(params.safety, STROKE)
    trips = [k for k, (y, y_hat, force) in enumerate(zip(readings, estimates, forces, strict=True))
             if monitor.check(y, y_hat, force)]
    return trips, monitor


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_no_response_needs_the_estimate_to_leave_and_the_air_force_to_change_its_way(
        params: ParameterSet, direction: float) -> None:
    """The reading stands at 8 mm while ŷ walks off it by 0.021 mm and the estimated air
    force changes by 30 N a sample, both the same way (up: the ECU fills; down: it vents):
    tripped at the first sample where ŷ has gone 1 mm and the force 1.2 kN (48 samples
    in, the growth the later of the two); not when the force goes the other way, nor
    when ŷ stays within 1 mm or the force within 1.2 kN however long."""
    n = 120
    y = [0.008] * n
    y_hat = [0.008 + direction * 0.0002 + direction * 2.1e-5 * k for k in range(n)]
    force = [3000.0 + direction * 30.0 * k for k in range(n)]
    trips, monitor = response_run(params, y, y_hat, force)
    assert trips[0] == 48 and monitor.stuck_at_m == 0.008
    assert monitor.growth_m >= 0.001 and monitor.force_change_n >= 1200.0
    against = [3000.0 - direction * 30.0 * k for k in range(n)]
    assert response_run(params, y, y_hat, against)[0] == []
    short = [0.008 + direction * (0.0002 + min(2.1e-5 * k, 0.00095)) for k in range(n)]
    assert response_run(params, y, short, force)[0] == []
    weak = [3000.0 + direction * min(30.0 * k, 1150.0) for k in range(n)]
    assert response_run(params, y, y_hat, weak)[0] == []


def test_while_filling_no_response_counts_the_air_the_injection_hid(
        params: ParameterSet) -> None:
    """The reading stands at 8 mm while ŷ walks up off it by 0.021 mm a sample (the ECU
    fills) and the observer's air force rises only 12 N a sample to 600 N, because its
    output injection takes out 18 N a sample of the air the valves let in (a reading
    stuck below the piston): the valves' air trips at the 48th sample, where the
    observer's air alone never does. Venting (ŷ walking down, the force falling 12 N a
    sample to 600 N, the injection adding 18 N) the injection is not counted: no trip.
    Nor on the lower stop (0.5 mm), where the preload allowance of the observer's air
    holds."""
    n = 120
    injected = [-18.0] * n

    def run(y0: float, way: float, inject: list[float]) -> list[int]:
        monitor = ResponseMonitor(params.safety, STROKE)
        return [k for k in range(n)
                if monitor.check(y0, y0 + way * (0.0002 + 2.1e-5 * k),
                                 3000.0 + way * min(12.0 * k, 600.0), 0.0, way * inject[k])]

    assert run(0.008, 1.0, injected)[:1] == [48]
    assert run(0.008, 1.0, [0.0] * n) == []
    assert run(0.008, -1.0, injected) == []
    assert run(0.0005, 1.0, injected) == []


def test_no_response_starts_afresh_when_the_reading_moves_or_the_end_stop_is_near(
        params: ParameterSet) -> None:
    """A reading that moves by more than 0.05 mm is a piston that answered: the growth and
    the force change count from its new place, and the same walk-off never adds up to a
    trip. Within 1 mm of the stroke's end (25 mm) the end stop takes up any air: not
    judged. With the reading standing 2 mm short of it the same walk-off trips."""
    n = 200
    y_hat_rise = [2.1e-5 * k for k in range(n)]
    force = [3000.0 + 30.0 * k for k in range(n)]
    creeping = [0.008 + 6e-5 * (k // 30) for k in range(n)]  # a 0.06 mm step every 30 samples
    walk = [y + e for y, e in zip(creeping, y_hat_rise, strict=True)]
    assert response_run(params, creeping, walk, force)[0] == []
    at_stop = [0.0245] * n
    assert response_run(params, at_stop, [0.0245 + e for e in y_hat_rise], force)[0] == []
    # held by the stop at 24.02 mm for 150 samples while 4.5 kN vents and ŷ walks 3 mm
    # down, then the reading slips to 23.98 mm, still within 0.05 mm of where it stood: the
    # air vented while the stop may have held the piston is no evidence there (a review
    # found it tripped at once), the count starts afresh
    slipped = [0.02402] * 150 + [0.02398] * 30
    falling = [3000.0 - 30.0 * k for k in range(180)]
    assert response_run(params, slipped, [y - 0.0002 - e for y, e in
                                          zip(slipped, y_hat_rise[:180], strict=True)],
                        falling)[0] == []
    short = [0.023] * n
    assert response_run(params, short, [0.023 + e for e in y_hat_rise], force)[0][:1] == [48]


def test_an_estimate_that_diverged_off_a_standing_reading_marks_it_stuck(
        params: ParameterSet) -> None:
    """ESTIMATE_DIVERGED with ŷ far from the reading: the reading stood at 8 mm while ŷ
    walked off it 0.021 mm a sample on too little force for NO_RESPONSE (600 N). After 48
    samples ŷ has left it by 1 mm: the reading is marked stuck (no re-arming until it
    moves), as after NO_RESPONSE; after 30 (0.63 mm) not, nor for a reading that moved
    out of the band, nor with no anchor (disarmed: the monitor restarted)."""
    def walked(k_samples: int) -> ResponseMonitor:
        monitor = ResponseMonitor(params.safety, STROKE)
        for k in range(k_samples + 1):
            assert not monitor.check(0.008, 0.008 - 0.0002 - 2.1e-5 * k,
                                     3000.0 - min(30.0 * k, 600.0))
        return monitor

    monitor = walked(48)
    assert monitor.mark_stuck_if_standing(0.00802) and monitor.stuck_at_m == 0.00802
    assert not walked(30).mark_stuck_if_standing(0.008)
    assert not walked(48).mark_stuck_if_standing(0.0081)
    restarted = walked(48)
    restarted.restart()
    assert not restarted.mark_stuck_if_standing(0.008) and restarted.stuck_at_m is None


def test_a_reading_that_leaves_the_band_clears_the_stuck_mark(params: ParameterSet) -> None:
    """After a trip at 8 mm the mark stands while readings stay within 0.05 mm of it and
    clears at the first one beyond; ``restart`` (disarmed, observer reset) does not clear
    it: only a reading that moved does."""
    n = 60
    trips, monitor = response_run(params, [0.008] * n,
                                  [0.008 + 2.1e-5 * k for k in range(n)],
                                  [3000.0 + 30.0 * k for k in range(n)])
    assert trips[0] == 48
    monitor.restart()
    assert not monitor.moved(0.00804) and monitor.stuck_at_m == 0.008
    assert monitor.moved(0.00806) and monitor.stuck_at_m is None


def test_after_no_response_an_arming_edge_is_refused_until_the_reading_moves(
        bench: Bench) -> None:
    """Armed at 0 mm towards 10 mm, the reading never leaves 0 mm (a sensor stuck, or a
    supply valve that does not open): NO_RESPONSE within 100 ms, valves closed, Mode
    Disarmed. An Enable 0 -> 1 edge with the reading still at 0 mm opens nothing (filling
    the chamber again on that reading is filling it blind) and is counted; after a reading
    of 0.1 mm, out of the 0.05 mm band, the next edge arms and the supply opens."""
    bench.arm(10.0, 0.0)
    bench.run(0.0, 0.0, 0.15, request=(10.0, True))
    tripped = [t for t, _, f in bench.status if f & Fault.NO_RESPONSE]
    assert tripped and tripped[0] < 0.1
    assert bench.last_valves() == (0, 0) and bench.status[-1][1] == Mode.DISARMED
    bench.arm(10.0, 0.1501)
    bench.run(0.0, 0.151, 0.2, request=(10.0, True))
    assert not bench.opened_since(0.151) and bench.status[-1][1] == Mode.DISARMED
    assert bench.node.counters.refused_armings == 1
    bench.run(0.1, 0.2, 0.21, request=(10.0, True))
    bench.arm(10.0, 0.2101)
    bench.run(0.1, 0.211, 0.22, request=(10.0, True))
    assert bench.opened_since(0.211) and bench.last_valves() == (1, 0)


def test_no_response_starts_afresh_after_an_observer_reset(bench: Bench) -> None:
    """Armed towards 10 mm, the reading rises to 5 mm in 50 ms and stands there: the
    monitor settles at 5 mm with ŷ lagging 0.71 mm behind. An internal error (the core's
    step raises once) latches INTERNAL and resets the observer; the driver re-arms before
    the next sample. At that sample the observer starts afresh at the reading, and so
    must the monitor: NO_RESPONSE 38 ms after the re-arming (58 ms when it kept the
    anchor of the old estimate, whose 0.71 mm lag the new walk-off had to make up first)."""
    t = 0.0
    bench.arm(10.0, t)
    for k in range(50):  # 0.1 mm a sample
        bench.tick(t)
        if k % 10 == 0:
            bench.request(10.0, True, t + 0.0001)
        bench.position(0.1 * k, t + 0.0002)
        t += T
    t = bench.run(5.0, t, t + 0.01, request=(10.0, True))
    assert bench.node.response.base_error_m > 0.5e-3
    core = bench.node.core
    step = core.step

    def fails_once(*args: object, **kwargs: object) -> object:
        core.step = step  # type: ignore[method-assign]
        raise RuntimeError("injected")

    core.step = fails_once  # type: ignore[method-assign]
    bench.tick(t)
    bench.position(5.0, t + 0.0002)
    t += T
    assert bench.node.latched & Fault.INTERNAL and bench.node.reset_pending
    bench.arm(10.0, t)
    rearmed = t = t + T
    bench.run(5.0, t, t + 0.3, request=(10.0, True))
    tripped = [ts for ts, _, f in bench.status if f & Fault.NO_RESPONSE and ts > rearmed]
    assert tripped and 0.025 < tripped[0] - rearmed < 0.048, (tripped[:1], rearmed)


def test_no_response_starts_afresh_after_a_disarmed_spell(bench: Bench) -> None:
    """Armed at 0 mm towards 10 mm with the reading stuck at 0 mm, NO_RESPONSE comes 40 ms
    in. Disarmed after 30 ms (Enable 0 for 50 ms, valves closed) and re-armed, the check
    counts from the re-arming, not from the first arming: 39 ms after it (9 ms when the
    disarmed spell did not restart it, a trip on air let in before the driver's
    decision)."""
    bench.arm(10.0, 0.0)
    t = bench.run(0.0, 0.0, 0.03, request=(10.0, True))
    assert not any(f & Fault.NO_RESPONSE for _, _, f in bench.status)
    t = bench.run(0.0, t, t + 0.05, request=(10.0, False))
    bench.arm(10.0, t)
    rearmed = t
    bench.run(0.0, t + 0.001, t + 0.2, request=(10.0, True))
    tripped = [ts for ts, _, f in bench.status if f & Fault.NO_RESPONSE]
    assert tripped and 0.025 < tripped[0] - rearmed < 0.1, (tripped[:1], rearmed)
