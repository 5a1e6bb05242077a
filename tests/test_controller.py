"""The dual-mode switched controller on hand-computed states."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest

from ecu.controller import ControllerInput, Mode, SwitchedController
from ecu.core import EcuCore
from ecu.params import ParameterSet, load_parameters

THETA = (4.0, 5.0)
P0 = 101300.0
A_A, V_A0, M, D = 0.0123, 1.48e-4, 10.0, 2000.0


def load_n(y: float) -> float:
    return THETA[0] * 1000.0 * (1 - math.exp(-500.0 * y)) - THETA[1] * 4000.0 * y


def holding_air_j(y: float) -> float:
    """x3 that holds y at rest: V_A(y)·(φᵀθ + A_A·P_0)/A_A, p_B = P_0."""
    return (V_A0 + A_A * y) * (load_n(y) + A_A * P0) / A_A


def state(x1_mm: float, target_mm: float, x3: float | None = None, x2: float = 0.0,
          enabled: bool = True, committed_supply: float = 0.0) -> ControllerInput:
    x1 = x1_mm * 1e-3
    x3 = holding_air_j(x1) if x3 is None else x3
    return ControllerInput(
        target_m=target_mm * 1e-3, enabled=enabled, x1_m=x1, x2_m_s=x2, ydot_m_s=x2, x3_j=x3,
        p_a_pa=x3 / (V_A0 + A_A * x1), p_b_pa=P0, theta=THETA, d_n_s_per_m=D,
        committed_supply_j=committed_supply, committed_exhaust_j=0.0,
        supply_horizon_s=0.0025, exhaust_horizon_s=0.004)


def test_xi3_matches_a_hand_computation(params: ParameterSet) -> None:
    c = SwitchedController(params)
    x1, target = 4.5e-3, 4.0e-3
    k = c.gain_k(target, THETA, D, P0)
    xi1 = x1 - target
    xi2 = 0.0 + k * xi1
    force = load_n(x1) - D * k * xi1 + A_A * P0 - M * k * xi2
    by_hand = holding_air_j(x1) - (V_A0 + A_A * x1) / A_A * force
    assert c.xi3_j(x1, 0.0, holding_air_j(x1), target, THETA, D, P0, k) == pytest.approx(
        by_hand, rel=1e-12)
    assert c.x3_ref_j(target, THETA, P0) == pytest.approx(holding_air_j(target), rel=1e-12)


def test_gain_k_gives_the_asked_stiffness(params: ParameterSet) -> None:
    """D·k + M·k² = ratio · (dφᵀθ/dy + A_A²·p*/V_A) at the target (hand-differentiated load)."""
    c = SwitchedController(params)
    y = 4.0e-3
    slope = THETA[0] * 1000.0 * 500.0 * math.exp(-500.0 * y) - THETA[1] * 4000.0
    p_hold = (load_n(y) + A_A * P0) / A_A
    natural = slope + A_A**2 * p_hold / (V_A0 + A_A * y)
    assert c.natural_stiffness_n_per_m(y, THETA, P0) == pytest.approx(natural, rel=1e-5)
    k = c.gain_k(y, THETA, D, P0)
    assert D * k + M * k * k == pytest.approx(params.controller.stiffness_ratio * natural, rel=1e-5)
    # 0.2 mm off asks for more than the 100 N Coulomb friction
    assert (D * k + M * k * k) * 0.2e-3 > params.actuator.coulomb_friction_n


def test_near_and_above_the_target_w1_exhausts(params: ParameterSet) -> None:
    out = SwitchedController(params)(state(4.5, 4.0))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W1, False, True)


def test_near_and_below_the_target_w1_supplies(params: ParameterSet) -> None:
    out = SwitchedController(params)(state(3.5, 4.0))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W1, True, False)


def test_w1_inside_half_a_pulse_closes_both_valves(params: ParameterSet) -> None:
    c = SwitchedController(params)
    x1, target = 4.3e-3, 4.0e-3
    k = c.gain_k(target, THETA, D, P0)
    x3_zero = holding_air_j(x1) - c.xi3_j(x1, 0.0, holding_air_j(x1), target, THETA, D, P0, k)
    # ξ3 = 0.01 J; a 1 ms pulse moves ~0.4 (exhaust) to ~1 J (supply)
    out = c(state(4.3, 4.0, x3=x3_zero + 0.01))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W1, False, False)


def test_far_below_w2_supplies_and_far_above_w2_exhausts(params: ParameterSet) -> None:
    out = SwitchedController(params)(state(1.0, 5.0))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W2, True, False)
    out = SwitchedController(params)(state(10.0, 4.0))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W2, False, True)
    # far from the target but with the target's air already in: w2 does nothing
    c = SwitchedController(params)
    out = c(state(1.0, 5.0, x3=c.x3_ref_j(5e-3, THETA, P0)))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W2, False, False)


def test_a_piston_creeping_towards_the_target_with_its_air_in_gets_a_pulse(
        params: ParameterSet) -> None:
    """With the target's air in (ξ3 ~ 0), a piston 4 mm short that moves towards the
    target at 5 mm/s would still be 3.5 mm short after creep_horizon_s (0.1 s), outside
    Ω1's 3 mm: the model is off, and a supply pulse comes at once; at 40 mm/s (inside Ω1
    by then) and at rest (a frozen sensor reads one) none."""
    assert params.controller.creep_horizon_s == pytest.approx(0.1)
    x3 = SwitchedController(params).x3_ref_j(5e-3, THETA, P0)
    out = SwitchedController(params)(state(1.0, 5.0, x3=x3, x2=0.005))
    assert (out.supply, out.exhaust) == (True, False)
    out = SwitchedController(params)(state(1.0, 5.0, x3=x3, x2=0.04))
    assert (out.supply, out.exhaust) == (False, False)
    out = SwitchedController(params)(state(1.0, 5.0, x3=x3))
    assert (out.supply, out.exhaust) == (False, False)
    off = dataclasses.replace(params, controller=dataclasses.replace(
        params.controller, creep_horizon_s=0.0))
    out = SwitchedController(off)(state(1.0, 5.0, x3=x3, x2=0.005))
    assert (out.supply, out.exhaust) == (False, False)
    # w2 asking for an exhaust (30 % too much air) that the coasting gate vetoes, the
    # piston still 4 mm short: what a spring estimate far too low gives; a pulse too
    out = SwitchedController(params)(state(1.0, 5.0, x3=1.3 * x3, x2=0.005))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W2, True, False)
    out = SwitchedController(off)(state(1.0, 5.0, x3=1.3 * x3, x2=0.005))
    assert (out.supply, out.exhaust) == (False, False)


@pytest.mark.parametrize(("speed", "pulse"), ((-0.003, True), (-0.008, False)))
def test_in_omega1_a_piston_creeping_down_to_its_target_gets_an_exhaust_pulse(
        params: ParameterSet, speed: float, pulse: bool) -> None:
    """In Ω1, from above: 2 mm over the target, W1 content (ξ3 = 0). At 3 mm/s the
    piston would still be 1.7 mm over it after creep_horizon_s (0.1 s), more than half
    Ω1's radius (1.5 mm): an exhaust pulse; at 8 mm/s 1.2 mm, left to the nudges."""
    c = SwitchedController(params)
    x1, target = 7.0e-3, 5.0e-3
    k = c.gain_k(target, THETA, D, P0)
    x3 = holding_air_j(x1) - c.xi3_j(x1, speed, holding_air_j(x1), target, THETA, D, P0, k)
    out = c(state(7.0, 5.0, x3=x3, x2=speed))
    assert out.mode == Mode.W1
    assert (out.supply, out.exhaust) == (False, pulse)


def test_air_in_flight_is_counted(params: ParameterSet) -> None:
    c = SwitchedController(params)
    target = 4.0e-3
    x1 = 3.9e-3
    k = c.gain_k(target, THETA, D, P0)
    x3_zero = holding_air_j(x1) - c.xi3_j(x1, 0.0, holding_air_j(x1), target, THETA, D, P0, k)
    short = 0.8  # J: more than half a supply pulse (~1.06 J at 3.8 bar) short -> supply
    assert c(state(3.9, 4.0, x3=x3_zero - short)).supply
    # the same shortfall already on its way through a sent command: no new supply
    out = SwitchedController(params)(state(3.9, 4.0, x3=x3_zero - short, committed_supply=short))
    assert not out.supply and not out.exhaust


def test_hold_band_switches_off_and_on_again(params: ParameterSet) -> None:
    c = SwitchedController(params)
    enter_mm = params.controller.hold_enter_m * 1e3
    exit_mm = params.controller.hold_exit_m * 1e3
    out = c(state(4.0 + 0.5 * enter_mm, 4.0))
    assert (out.mode, out.supply, out.exhaust) == (Mode.HOLD, False, False)
    out = c(state(4.0 + 0.5 * (enter_mm + exit_mm), 4.0))  # between enter and exit: stays off
    assert out.mode == Mode.HOLD and not out.supply and not out.exhaust
    out = c(state(4.0 + 1.2 * exit_mm, 4.0))  # beyond the exit band: control again
    assert out.mode == Mode.W1
    c(state(4.0 + 0.5 * enter_mm, 4.0))
    assert c.mode == Mode.HOLD
    out = c(state(4.0 + 0.5 * enter_mm, 4.0 + 0.5 * enter_mm + 0.12))  # a new request
    assert out.mode == Mode.W1
    # moving through the band is not "at rest": no hold
    out = SwitchedController(params)(state(4.0, 4.0, x2=0.05))
    assert out.mode != Mode.HOLD


def test_disabled_means_off_and_valves_closed(params: ParameterSet) -> None:
    out = SwitchedController(params)(state(1.0, 5.0, enabled=False))
    assert (out.mode, out.supply, out.exhaust) == (Mode.OFF, False, False)


def test_chamber_b_pressure_enters_the_reference_air(params: ParameterSet) -> None:
    """x3* = V_A(x1*)·(φᵀθ̂ + A_B·p̂_B + A_0·P_0)/A_A: 4 kPa less in chamber B, less air."""
    c = SwitchedController(params)
    a = params.actuator
    d = c.x3_ref_j(4e-3, THETA, P0) - c.x3_ref_j(4e-3, THETA, P0 - 4000.0)
    assert d == pytest.approx((V_A0 + A_A * 4e-3) * a.area_b_m2 * 4000.0 / A_A, rel=1e-9)


def test_outside_the_area_the_hold_band_is_the_relaxed_one(params: ParameterSet) -> None:
    """At 12 mm one pulse moves ~0.2 mm: 0.2 mm off is held there, but not at 4 mm."""
    c = params.controller
    off_mm = 0.5 * (c.hold_exit_m + c.relaxed_hold_enter_m) * 1e3
    assert SwitchedController(params)(state(12.0 - off_mm, 12.0)).mode == Mode.HOLD
    assert SwitchedController(params)(state(4.0 - off_mm, 4.0)).mode == Mode.W1


def speed_to_coast(params: ParameterSet, distance_m: float) -> float:
    """The speed [m/s] at which a piston slowed by its Coulomb friction alone (a = F_c/M)
    covers ``distance_m`` within anticipation_s: d = v·t - a·t²/2 (it is still moving)."""
    t = params.controller.anticipation_s
    decel = params.actuator.coulomb_friction_n / params.actuator.mass_kg
    assert distance_m > decel * t * t / 2  # still moving at t
    return (distance_m + decel * t * t / 2) / t


def test_no_valve_pushes_a_resting_piston_away_from_the_target(params: ParameterSet) -> None:
    """0.9 mm short, at rest, with air that the (wrong) load model calls too much: no
    exhaust; a nudge towards the target instead. Moving so fast towards it that it coasts,
    against its Coulomb friction, past it by more than the exit band (to 4.3 mm within
    anticipation_s: 0.17 m/s, in W1), an exhaust brake is right; coasting only up to it
    (4.0 mm), it is not. The gate is the same in W2 (above omega1_velocity: to 5.6 mm)."""
    too_much = holding_air_j(4.0e-3) + 3.0
    out = SwitchedController(params)(state(3.1, 4.0, x3=too_much))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W1, True, False)
    fast = speed_to_coast(params, 1.2e-3)
    assert fast < params.controller.omega1_velocity_m_s
    out = SwitchedController(params)(state(3.1, 4.0, x3=too_much, x2=fast))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W1, False, True)
    faster = speed_to_coast(params, 2.5e-3)
    assert faster > params.controller.omega1_velocity_m_s
    out = SwitchedController(params)(state(3.1, 4.0, x3=too_much, x2=faster))
    assert (out.mode, out.supply, out.exhaust) == (Mode.W2, False, True)
    out = SwitchedController(params)(state(3.1, 4.0, x3=too_much, x2=speed_to_coast(params, 0.9e-3)))
    assert not out.exhaust


def test_friction_stops_a_slow_approach_short_of_a_frictionless_coast(
        params: ParameterSet) -> None:
    """0.15 mm beyond the target at 40 mm/s towards it, with air ξ3 calls short: a
    frictionless coast (x1 + ẏ·anticipation_s) would pass the target by 0.25 mm, beyond the
    exit band; against the Coulomb friction the piston stops v²/(2·F_c/M) = 0.08 mm on,
    still beyond the target: no supply brake, whose air would push it back once it stops.
    Moving away from the target instead, the supply drives it back: the free coast decides."""
    c = params.controller
    short = holding_air_j(4.15e-3) - 3.0
    out = SwitchedController(params)(state(4.15, 4.0, x3=short, x2=-0.04))
    assert not out.supply
    decel = params.actuator.coulomb_friction_n / params.actuator.mass_kg
    assert 0.04**2 / (2 * decel) < 0.15e-3
    assert 4.15e-3 - 0.04 * c.anticipation_s < 4.0e-3 - c.hold_exit_m
    # 0.15 mm short, moving away at 30 mm/s: the supply brakes it too, and even against the
    # friction it would stop 0.195 mm short, beyond the exit band: supply
    out = SwitchedController(params)(state(3.85, 4.0, x3=short, x2=-0.03))
    assert out.supply


def test_a_brake_needs_the_exit_band_and_a_drive_the_free_coast(params: ParameterSet) -> None:
    """Coming down from 0.2 mm above at 81 mm/s, the friction stops the piston 0.13 mm
    past the target: between the hold band (0.1 mm) and the exit band (0.16 mm), so no
    supply brake. Rising 0.35 mm short at 40 mm/s, it coasts freely past the target (the
    friction would stop it 0.27 mm short): no more supply, the drive is judged without the
    friction, which may be less than the nominal."""
    c = params.controller
    decel = params.actuator.coulomb_friction_n / params.actuator.mass_kg
    v = math.sqrt(2 * decel * 0.33e-3)  # stops 0.33 mm on: at 3.87 mm
    assert v < decel * c.anticipation_s and c.hold_enter_m < 0.13e-3 < c.hold_exit_m
    short = holding_air_j(4.2e-3) - 3.0
    assert not SwitchedController(params)(state(4.2, 4.0, x3=short, x2=-v)).supply
    assert SwitchedController(params)(state(4.2, 4.0, x3=short, x2=-1.5 * v)).supply
    rising = holding_air_j(3.65e-3) - 3.0
    assert not SwitchedController(params)(state(3.65, 4.0, x3=rising, x2=0.04)).supply
    assert SwitchedController(params)(state(3.65, 4.0, x3=rising, x2=0.02)).supply


def test_a_piston_held_by_its_seal_gets_pulses_at_the_stuck_load_rate(
        params: ParameterSet) -> None:
    """0.25 mm beyond the target, at rest, with the air ξ3 calls right: a stick-slip seal
    holds it. Each exhaust nudge only loads the seal, so at rest they come as often as
    stuck_load_rate_n_per_s allows (a pulse's force A_A·Δx3/V_A(x1) per interval) although
    the last one is still in flight; the same piston moving (3 mm/s, still coasting outside
    the band) waits for each pulse to act: none while one is in flight, then one per
    nudge_interval_s."""
    c = params.controller
    ctl = SwitchedController(params)
    target, x1 = 4.0e-3, 4.25e-3

    def balanced(x2: float, committed_exhaust_j: float) -> ControllerInput:
        k = ctl.gain_k(target, THETA, D, P0)
        x3 = holding_air_j(x1)
        x3 -= ctl.xi3_j(x1, x2, x3, target, THETA, D, P0, k)  # ξ3 = 0
        return dataclasses.replace(state(4.25, 4.0, x3=x3, x2=x2),
                                   committed_exhaust_j=committed_exhaust_j)

    in_flight = -0.05  # J, the tail of the last exhaust pulse (one is ~0.4 J)
    u = balanced(0.0, in_flight)
    pulse_j = ctl.exhaust_pulse_j(u.p_a_pa)
    force_n = A_A * pulse_j / (V_A0 + A_A * x1)
    interval = math.ceil(force_n / (c.stuck_load_rate_n_per_s * 1e-3))
    assert 1 < interval < round(c.nudge_interval_s / 1e-3)
    stuck = [ctl(u) for _ in range(30)]
    assert not any(o.supply for o in stuck) and {o.mode for o in stuck} == {Mode.W1}
    pulses = [i for i, o in enumerate(stuck) if o.exhaust]
    assert {b - a for a, b in itertools.pairwise(pulses)} == {interval}

    ctl = SwitchedController(params)
    moving = [ctl(balanced(-0.003, in_flight)).exhaust for _ in range(30)]
    assert not any(moving)  # a pulse still to act: wait
    moving = [ctl(balanced(-0.003, 0.0)).exhaust for _ in range(30)]
    pulses = [i for i, e in enumerate(moving) if e]
    assert {b - a for a, b in itertools.pairwise(pulses)} == {round(c.nudge_interval_s / 1e-3)}


@pytest.mark.parametrize("tracking", [True, False])
def test_hold_keeps_the_net_air_force_while_chamber_b_relaxes(
        params: ParameterSet, tracking: bool) -> None:
    """In HOLD at 13 mm (outside the area, off the end stops) after a rising stroke, p̂_B
    falls 10 kPa back to P_0 through the vent. To keep A_A·p_A - A_B·p̂_B, chamber A must
    lose V_A(x1)·A_B·10 kPa/A_A of air: the exhaust pulses HOLD sends add up to that within
    one pulse, and none while p̂_B is steady; with hold_tracks_back_pressure off, none."""
    settings = dataclasses.replace(params.controller, hold_tracks_back_pressure=tracking)
    ctl = SwitchedController(dataclasses.replace(params, controller=settings))
    held = state(13.0, 13.0)
    p_b = [P0 + 10e3 - 10e3 * min(i / 200, 1.0) for i in range(300)]
    outs = [ctl(dataclasses.replace(held, p_b_pa=pb)) for pb in p_b]
    assert {o.mode for o in outs} == {Mode.HOLD} and not any(o.supply for o in outs)
    pulses = [i for i, o in enumerate(outs) if o.exhaust]
    if not tracking:
        assert pulses == []
        return
    due_j = (V_A0 + A_A * 13e-3) * params.actuator.area_b_m2 * 10e3 / A_A
    pulse_j = ctl.exhaust_pulse_j(held.p_a_pa)
    assert abs(len(pulses) * pulse_j - due_j) <= pulse_j
    assert all(i <= 201 for i in pulses)  # p̂_B steady from sample 200: nothing more due


def test_hold_follows_chamber_b_only_as_it_relaxes_towards_ambient(
        params: ParameterSet) -> None:
    """HOLD at 13 mm entered with p̂_B 20 kPa above P_0: it vents 10 kPa, is compressed back
    up by 20 kPa (the piston's own motion, as when a supply stuck open drives it up), falls
    to where it had vented to, then on to 10 kPa below P_0. Only the relaxation towards P_0
    is tracked, 20 kPa in all: exhaust pulses worth that, none while p̂_B is above where it
    had come to, and no supply pulse ever (once the tracking answered the compression with
    supply, which restarted NOT_FOLLOWING's settling time)."""
    ctl = SwitchedController(params)
    held = state(13.0, 13.0)
    ramp = [i / 100 for i in range(1, 101)]
    p_b = ([P0 + 20e3] + [P0 + 20e3 - 10e3 * r for r in ramp]    # vents to +10 kPa
           + [P0 + 10e3 + 20e3 * r for r in ramp]                # compressed to +30 kPa
           + [P0 + 30e3 - 20e3 * r for r in ramp]                # back to +10 kPa
           + [P0 + 10e3 - 20e3 * r for r in ramp] + [P0 - 10e3] * 20)  # to -10 kPa
    outs = [ctl(dataclasses.replace(held, p_b_pa=pb)) for pb in p_b]
    assert {o.mode for o in outs} == {Mode.HOLD}
    assert not any(o.supply for o in outs)
    pulses = [i for i, o in enumerate(outs) if o.exhaust]
    assert not [i for i in pulses if 102 < i <= 301], pulses  # while above +10 kPa
    due_j = (V_A0 + A_A * 13e-3) * params.actuator.area_b_m2 * 20e3 / A_A
    pulse_j = ctl.exhaust_pulse_j(held.p_a_pa)
    assert abs(len(pulses) * pulse_j - due_j) <= pulse_j


def test_a_limit_cycle_detunes_the_gain_and_a_new_target_or_settling_restores_it(
        params: ParameterSet) -> None:
    """Reversals detune k; a new target restores it, and so does settling into HOLD (a
    long hold's disturbances each detuned k further, to 1/32 after five, until the next
    target)."""
    c = SwitchedController(params)
    n = params.controller.detune_reversals
    assert c.gain_scale == 1.0
    for i in range(2 * n + 1):  # alternately short of and beyond the target: reversals
        c(state(3.7 if i % 2 == 0 else 4.3, 4.0))
    assert c.gain_scale == pytest.approx(params.controller.detune_factor ** 2)
    c(state(3.7, 4.5))  # a new target
    assert c.gain_scale == 1.0
    for i in range(2 * n + 1):
        c(state(4.2 if i % 2 == 0 else 4.8, 4.5))
    assert c.gain_scale < 1.0
    assert c(state(4.5, 4.5)).mode == Mode.HOLD  # settled: at the target, at rest
    assert c.gain_scale == 1.0
    c(state(4.8, 4.5))  # a disturbance: control resumes with the full gain
    assert c.gain_scale == 1.0


def test_a_non_finite_target_is_refused_before_the_controller() -> None:
    """A NaN or infinite target never reaches the decision (the node range-checks the
    request frames; a direct caller of the core gets an error naming the value)."""
    core = EcuCore(load_parameters())
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="not a finite number"):
            core.set_request(bad, True)
    assert core.target_m == 0.0 and not core.enabled


def test_the_sample_steps_p_b_is_the_observers(params: ParameterSet) -> None:
    """The ECU node's safety checks take p̂_B from the compiled sample step (one call less
    per sample): it must be the observer's own ``p_b_pa`` after the step, exactly, through
    a stroke, a hold and a fall (chamber B compressed and relaxing)."""
    core = EcuCore(params)
    tick, y = 0, 0.0
    for k in range(400):
        target = 0.012 if k < 200 else 0.003
        core.set_request(target, True)
        core.step(y, tick)
        assert core.sample_p_b_pa == core.observer.p_b_pa, k
        y += min(max(target - y, -2e-4), 2e-4)  # a piston that follows, roughly
        tick += core.sample_ticks


def test_the_sample_steps_verdict_on_the_estimates_is_diverged(params: ParameterSet) -> None:
    """The ECU node takes the estimates' check from the compiled sample step: after every
    step ``step_divergence()`` must say what ``diverged(limits)`` says, credible samples and
    a position that jumps 8 mm (ŷ far from the measured position) alike, with the node's
    own (tighter) bounds too."""
    tight = dataclasses.replace(params.safety, max_position_error_m=0.002)
    for limits in (params.safety, tight):
        core = EcuCore(params)
        core.set_limits(limits)
        core.set_request(0.004, True)
        tick, said = 0, []
        for k in range(60):
            y = 0.004 if k < 30 else 0.012  # the sensor jumps: not what the observer expects
            core.step(y, tick)
            assert core.step_divergence() == core.diverged(limits), k
            said.append(core.step_divergence())
            tick += core.sample_ticks
        assert said[0] is None and any(why and "from the measured position" in why
                                       for why in said)
