"""The dual-mode switched controller of the paper, eq. (11)-(14), on the design model (7).

Pure: one small callable object; its mode (the only memory it has) is exposed.

Design model (7), physical sign of the load, x3 = p_A·V_A(x1) = m_A·R·T0 [J]::

    dx1/dt = x2,   M·dx2/dt = -φ(x1)ᵀθ - D·x2 + A_A·x3/V_A(x1) - A_A·P_0,   dx3/dt = R·T0·w_c

Reference point x* = [x1*, 0, x3*] with x3* the air that holds x1* against the load:
A_A·x3*/V_A(x1*) = φ(x1*)ᵀθ̂ + A_B·p̂_B + A_0·P_0.

Departure from (7): chamber B is not taken at ambient pressure but at the observer's p̂_B
(A_A·P_0 becomes A_B·p̂_B + A_0·P_0). After a stroke p_B lags P_0 by several kPa
(the vent is small), ~45 N at 4 kPa, which would otherwise stop the piston ~0.1 mm short.

Backstepping coordinates (14), with the physical sign::

    ξ1 = x1 - x1*,   ξ2 = x2 + k·ξ1,
    ξ3 = x3 - V_A(x1)/A_A·(φ(x1)ᵀθ̂ - D̂·k·ξ1 + A_B·p̂_B + A_0·P_0 - M·k·ξ2)

On ξ3 = 0 the design model is ξ̇1 = ξ2 - k·ξ1, M·ξ̇2 = -D·ξ2 - M·k²·ξ1 (Lyapunov function
½·M·k²·ξ1² + ½·M·ξ2² decreases as -M·k³·ξ1² - D·ξ2²): a position stiffness of D·k + M·k²
[N/m]. k is chosen per target so that this stiffness is ``stiffness_ratio`` (2) times the
actuator's own stiffness there with the valves closed (load slope + closed-chamber air
spring, 3.5e5 N/m at 6 mm to 7e5 N/m at 3 mm): k ≈ 190-290 1/s, and a 0.2 mm error asks for
140-280 N, more than the 100 N Coulomb friction. (A k sized for the design model alone,
~40 1/s, asks for 10 N and the piston sticks short of the target; the paper leaves k
open. A fixed k over-corrects where the actuator is soft, near
6 mm, and under-corrects where it is stiff; ratios 1.7-2.4 did equally well over a campaign
of random sequences and parameter sets, 1.0 failed 5x more steps.)

Laws::

    w1 = -U_max·sgn(ξ3)                                                 (12)
    w2 = -U_max·sgn(s),  s = λ2·(x3 - x3*) - (α2/M)·ln(V_A(x1)/V_A(x1*))  (13)
    w_c = w1 inside Ω1, w2 outside                                       (11)

U_max is "supply fully open" / "exhaust fully open" (the valves are on/off); its size
enters only through one 1 ms pulse's air, R·T0·q(p̂_A)·1 ms, at the present pressure.
Choices the paper leaves open, and why:

* Ω1 (the stability region of w1) = {|ξ1| < omega1_position_m, |x2| < omega1_velocity_m_s}:
  near the target, where the backstepping law's linear position stiffness is valid; fast
  enough (0.2 m/s) that a lightly damped actuator swinging through the target stays with
  w1, whose velocity term damps it (w2's x3 -> x3* has none).
* w2's surface with α2 = 0 is x3 = x3*: put the final air in at once and let the air mass
  place the piston (the paper's α2 is not given), the fastest the valves allow. With
  α2/(λ2·M) ≈ x3* it would be, to first order in ln(V_A/V_A*), "hold p_A at the target's
  equilibrium pressure p_A*", which stalls the piston where the load curve is flat or falls
  (beyond its peak near 9 mm a 12 mm target is never reached that way).
* sgn on the 1 ms grid: |ξ3| (and |s|) below ``pulse_deadband_fraction`` of one pulse's
  air counts as 0 ("0 if ξ3 = 0" in (12)), otherwise the valves would chatter every cycle.
* The commands in flight: a supply command acts 2 ms (+ bus latency) later, an exhaust
  command 3.5 ms later. x3 and x1 are predicted to the moment the new command can act, with
  the air the commands already sent will still move (a Smith-predictor correction); the
  predicted x1 is kept within the end stops.
* A valve that drives the piston on towards the target opens only while the piston,
  coasting freely for anticipation_s (x1 + ẏ·t), falls short of the target by more than
  the hold band; a valve that brakes it (against its motion) only while it would pass the
  target by more than the exit band even slowed by its Coulomb friction (x1 + ẏ·t -
  sgn(ẏ)·F_c/M·t²/2, or x1 + sgn(ẏ)·ẏ²·M/(2·F_c) when it stops before t). At rest both are
  x1 and the hold band applies. A valve that would move the piston away from where it is
  heading relative to the target (an exhaust while it rests or coasts short of it) comes
  from the model's error (θ̂ far off before the adaptation has converged, friction or air
  that is not the design model's), not from a control need. (Before, a command was let
  through while the coasting position was merely inside the wider exit band, on the
  target's far side: against a stick-slip seal the exhaust then dropped a piston that
  rested 0.27 mm short of a 12 mm target and the cycle repeated. And while a brake needed
  only the frictionless coast past the hold band, a piston slipping off a stick-slip seal
  at 30-40 mm/s 0.1-0.3 mm from the target got a supply brake of ~60 N a pulse; the
  friction stopped it within 0.05 mm and the brake's air, still in flight, pushed it back
  through the band. The friction coast for the driving valve too failed more steps of
  worn and cold trucks: it drives a seal whose friction is not the nominal on for longer.)
  For a target outside the precise area a brake is judged on the free coast x1 + ẏ·t:
  after a long stroke chamber B, compressed by it to 2-2.5 bar, vents and pushes the
  piston on at 20-40 mm/s with the supply closed, driven rather than slowed by its
  friction, and judged against the friction the exhaust opened only once the piston stood
  0.4 mm past the target (the paper's actuator overshot a 22 mm target by 0.83 mm). 0 ->
  18, 20, 22 mm, 8 trucks of each of seeds 1-5 of the default fleet, settled within
  0.3 s / 0.5 mm: 26, 5, 0 of 40 before, 36, 29, 16 after; campaign seed 1 (targets
  0-15 mm) strict 8 -> 7 and relaxed 81 -> 82 failed of 2076 and 5924.
* Detuning: a lightly damped or heavy actuator can fall into a limit cycle, supply and
  exhaust pulses alternating around the target at its mechanical period (~30 ms). Every
  ``detune_reversals`` reversals of the valve direction since the last new target multiply
  k by ``detune_factor``; a new target restores it, and so does settling (entering HOLD:
  the cycle is over; before, each disturbance of one long hold detuned k further, to 1/32
  after five 4 ms valve kicks, for as long as the target stood). 1 reversal, half a period of a cycle:
  against a stick-slip seal with adiabatic air a cycle with 6 used up a third of the 100 ms
  before its first detuning, and with 2 a hot, heavy truck with adiabatic air still swung
  for 4-8 reversals (the figures are in the parameter file). Factor 0.5: hot
  trucks (thin grease, D ~1000-1800 N·s/m, hot polytropic air) swung ±0.4 mm around targets
  for 100 ms and more with 0.7 (k·τ ~ 0.7-1 with τ the 3-4 ms of valve delay and lag: the
  loop's phase margin is gone when the actuator adds little damping of its own).
* Nudge: with ξ3 inside the dead band while the piston's coasting position x1 +
  ẏ·anticipation_s is outside the band (a wrong load model before the adaptation has
  converged, an air estimate off because the valves are not the model's, friction holding
  or slowing the piston), one 1 ms pulse towards the coasting position's side of the target
  every ``nudge_interval_s``: position feedback with small pulses, whatever the model says.
  In Ω1, and at rest anywhere: a load estimate far too low (θ̂1 = 0) made w2 content with
  a piston resting 4 mm short of a 4 mm target, the exhaust it asked for vetoed, and the
  adaptation, gated by speed, never saw it move (1.6 s to arrive; with θ̂1 ≤ -2 never). The
  pulses move it, and its motion lets θ̂ adapt (0.43 s, then every step met; 300 runs of
  the default fleet, seed 2: 32 of 2400 settle times changed, no verdict).
  (Only at rest, as before, a worn actuator whose air estimate was 50 kPa high crept towards
  a 12.9 mm target at 25 mm/s on chamber B's venting and took 380 ms to arrive; 200 runs of
  the default fleet: strict steps failed 7 before, 4 after. A nudge that doubled while the
  piston stayed stuck failed 7: the longer pulses overshoot once the seal lets go.)
  At rest (|ẏ| below rest_speed_m_s) the nudges also come as often as
  ``stuck_load_rate_n_per_s`` allows, a pulse's force A_A·Δx3/V_A(x1) per interval, without
  waiting for the last to act: a stick-slip seal holding the piston just outside the band
  needs its static friction plus up to the Coulomb friction the stop left in the air
  balance, 60-400 N, and exhaust pulses are 15-30 N (supply pulses 60-70 N in the area:
  at 8 kN/s those keep one per action; 40-45 N at 12-15 mm: one per 5-6 ms). One per
  action (7 ms) spent 20-50 ms of the 100 ms there. Each pulse only loads the seal until
  it lets go; then the pulses in flight, a valve delay's worth of the rate (~30 N), add to
  the slip, and the piston, moving, is back to one pulse per action. (Seed 1 of the
  default fleet, its 16 runs with a failed strict step: 18 failed before, 5 with exhaust
  nudges every 3 ms at rest; 6, 8, 11 with every 2, 4, 5 ms. Every 3 ms for supply
  nudges too broke the all-effects robustness test: a 60 N pulse in flight as the seal
  lets go carries the piston through the band.)
  A piston that creeps (``creep_horizon_s`` > 0, 100 ms in the parameter file) gets a
  pulse every sample: one that moves towards the target at rest_speed_m_s or faster, but
  so slowly that in that time it would still be short of the target by more than half Ω1's
  radius (in Ω1; by Ω1's radius outside it), with no valve left after the coasting gate
  (the model content, or its exhaust vetoed because the piston is still short of the
  target, which is what a spring estimate far too low gives): an approach whose time
  constant distance/speed is longer than the horizon comes from the model's error. From a
  spring estimate far too low (θ̂ = [1.14, 8.31], D̂ = 5972, the paper's actuator, 0 ->
  5.72 mm) w2, then W1, asked for exhaust (vetoed) or nothing while the piston crept at
  6-15 mm/s, faster than "at rest", so the nudges came one per 7 ms: 393 ms to arrive,
  266 ms with this (from [0.5, 6.0], 2500 to 4 mm: 382 -> 295 ms). The last 1.5 mm are
  left to the nudges: with pulses every sample down to the hold-exit band a worn truck's
  approach overshot to 0.14 mm past a 4.5 mm target, where its seal held it and W1 pulsed
  every 200-400 ms for as long as the hold lasted, and seed 1 of the default fleet failed
  8 / 2076 strict steps (12 with a 50 ms horizon); as it is 7 / 2076 and 82 / 5924
  relaxed, as without it. Not at rest: a frozen sensor reads a piston at rest, and a pulse
  every sample on it drove the piston to 13 mm before ESTIMATE_DIVERGED (9.5 mm with the
  rate-limited nudges).
* Switch-off: valves closed (mode HOLD) once |x1 - x1*| < hold_enter_m with the piston at
  rest (|ẏ| of the measured position below rest_speed_m_s); control resumes when the error
  exceeds hold_exit_m or a new target arrives. In HOLD outside the precise area and off the
  0 mm stop (``hold_tracks_back_pressure``), 1 ms pulses keep the net air force A_A·p_A -
  A_B·p̂_B where it was on entering HOLD, while chamber B, compressed (or expanded) by a long
  stroke, relaxes through its vent: without them the piston slid past the band on the
  relaxing p_B and stuck there against a worn seal for hundreds of ms. They follow p̂_B
  only as far as it has relaxed towards P_0: a p̂_B moving away from P_0 again is the
  piston's own motion, and a supply stuck open at a 21 mm hold, compressing B, got a
  supply pulse that hid it from NOT_FOLLOWING on 3 of 16 trucks (16 of 16 flagged in
  31-41 ms after); an exhaust stuck open at a 9 mm hold was flagged after 171/231 ms
  (median/max of 16 trucks), now 31/51 ms. For
  targets outside ``precise_area_m`` (where the requirement is relaxed and one pulse moves
  the piston about as far as the fine band) the wider relaxed bands apply.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np

from ecu import kernels as kn
from ecu.jit import njit
from ecu.params import ParameterSet
from ecu.physics import ActuatorPhysics


class Mode(IntEnum):
    """Mode, as in the ClutchECUStatus frame (FAULT and DISARMED are set by ``ecu.node``)."""

    OFF = 0
    HOLD = 1
    W1 = 2
    W2 = 3
    FAULT = 4
    DISARMED = 5


@dataclass(frozen=True)
class ControllerInput:
    """What the controller is fed each 1 ms sample (SI units)."""

    target_m: float
    enabled: bool
    x1_m: float          # measured position
    x2_m_s: float        # estimated velocity
    ydot_m_s: float      # filtered measured velocity (for "at rest")
    x3_j: float          # accumulated air p_A·V_A
    p_a_pa: float        # chamber A pressure (for the pulse size)
    p_b_pa: float        # chamber B pressure (estimated)
    theta: tuple[float, ...] | np.ndarray
    d_n_s_per_m: float
    committed_supply_j: float   # air the sent commands move before a new supply acts
    committed_exhaust_j: float  # ... before a new exhaust acts
    supply_horizon_s: float
    exhaust_horizon_s: float


class ControllerOutput(NamedTuple):
    supply: bool
    exhaust: bool
    mode: Mode
    xi3_j: float     # ξ3 at the supply horizon (debugging)
    x3_ref_j: float  # x3*


# The controller's settings vector (``cc``), from ``ControllerParams``:
PRECISE_LO, PRECISE_HI, HOLD_ENTER, HOLD_EXIT, RELAXED_HOLD_ENTER, RELAXED_HOLD_EXIT = range(6)
OMEGA1_POSITION, OMEGA1_VELOCITY, REST_SPEED, DEADBAND, ANTICIPATION, NUDGE_SAMPLES = range(6, 12)
DETUNE_FACTOR, DETUNE_REVERSALS, STIFFNESS_RATIO, ALPHA2, LAMBDA2, HOLD_TRACKS = range(12, 18)
PULSE_S, STUCK_LOAD_RATE, CREEP_HORIZON = 18, 19, 20
N_SETTINGS = 21
# ... and its memory (``cs``): the mode, whether there is a last target and its value, the
# samples since the last pulse, the last valve direction (+1 supply, -1 exhaust), the
# reversals since the last new target, and HOLD's A_B·p̂_B + A_0·P_0 at entry, the air its
# pulses moved since, and how far towards ambient that back force has relaxed since
MODE, HAS_TARGET, LAST_TARGET, SINCE_PULSE, LAST_DIRECTION, REVERSALS = range(6)
HOLD_BACK_FORCE, HOLD_AIR, HOLD_RELAXED = 6, 7, 8
N_MEMORY = 9
# the modes as plain numbers for the compiled code
_OFF, _HOLD, _W1, _W2 = int(Mode.OFF), int(Mode.HOLD), int(Mode.W1), int(Mode.W2)


@njit
def detune_scale(cc: np.ndarray, cs: np.ndarray) -> float:
    """detune_factor^⌊reversals / detune_reversals⌋: k's factor after the valve direction
    reversed ``reversals`` times since the last new target (a float power: the same bits
    compiled and as Python)."""
    return cc[DETUNE_FACTOR] ** float(math.floor(cs[REVERSALS] / cc[DETUNE_REVERSALS]))


@njit
def x3_reference(c: np.ndarray, kinds: np.ndarray, gains: np.ndarray, rates: np.ndarray,
                 theta: np.ndarray, target: float, p_b: float) -> float:
    """x3* = V_A(x1*)·(φ(x1*)ᵀθ̂ + A_B·p̂_B + A_0·P_0)/A_A [J]."""
    force = kn.load_force(kinds, gains, rates, theta, target) + kn.back_force(c, p_b)
    return kn.volume_a(c, target) * force / c[kn.AREA_A]


@njit
def natural_stiffness(c: np.ndarray, kinds: np.ndarray, gains: np.ndarray, rates: np.ndarray,
                      theta: np.ndarray, target: float, p_b: float) -> float:
    """The actuator's own stiffness at the target with the valves closed [N/m]:
    d(φᵀθ̂)/dy + A_A²·p_A*/V_A(x1*) (load slope plus the closed chamber's isothermal air
    spring, p_A* the pressure that holds the target)."""
    dy = 1e-5
    slope = (kn.load_force(kinds, gains, rates, theta, target + dy)
             - kn.load_force(kinds, gains, rates, theta, target - dy)) / (2 * dy)
    p_hold = (kn.load_force(kinds, gains, rates, theta, target) + kn.back_force(c, p_b)) / c[kn.AREA_A]
    return slope + c[kn.AREA_A] * c[kn.AREA_A] * p_hold / kn.volume_a(c, target)


@njit
def backstepping_gain(c: np.ndarray, cc: np.ndarray, kinds: np.ndarray, gains: np.ndarray,
                      rates: np.ndarray, theta: np.ndarray, target: float, d: float,
                      p_b: float) -> float:
    """k [1/s] with D̂·k + M·k² = stiffness_ratio · natural stiffness at the target."""
    m = c[kn.MASS]
    stiffness = cc[STIFFNESS_RATIO] * max(
        natural_stiffness(c, kinds, gains, rates, theta, target, p_b), 1e3)
    return (-d + math.sqrt(d * d + 4.0 * m * stiffness)) / (2.0 * m)


@njit
def xi3(c: np.ndarray, kinds: np.ndarray, gains: np.ndarray, rates: np.ndarray,
        theta: np.ndarray, x1: float, x2: float, x3: float, target: float, d: float,
        p_b: float, k: float) -> float:
    """ξ3 of eq. (14c), physical sign, chamber B at p̂_B, backstepping gain k [J]."""
    xi1 = x1 - target
    xi2 = x2 + k * xi1
    force = (kn.load_force(kinds, gains, rates, theta, x1) - d * k * xi1 + kn.back_force(c, p_b)
             - c[kn.MASS] * k * xi2)
    return x3 - kn.volume_a(c, x1) / c[kn.AREA_A] * force


@njit
def supply_pulse(c: np.ndarray, cc: np.ndarray, p_a: float) -> float:
    """The air one supply pulse moves into chamber A at p_A: R·T0·q(P_S, p_A)·T [J]."""
    return c[kn.RT] * kn.orifice_flow(c, kn.SUPPLY, c[kn.P_S], p_a) * cc[PULSE_S]


@njit
def exhaust_pulse(c: np.ndarray, cc: np.ndarray, p_a: float) -> float:
    """The air one exhaust pulse moves out of chamber A at p_A: R·T0·q(p_A, P_0)·T [J]."""
    return c[kn.RT] * kn.orifice_flow(c, kn.EXHAUST, p_a, c[kn.P_0]) * cc[PULSE_S]


@njit
def coasting_position(c: np.ndarray, cc: np.ndarray, x1: float, ydot: float) -> float:
    """Where the piston coasts to within anticipation_s, slowed by its Coulomb friction
    alone (a = F_c/M): x1 + v·t - sgn(v)·a·t²/2, or x1 + sgn(v)·v²/(2a) when it stops
    before t [m]. The air and the load are ξ3's part; the friction is what stops a slow
    approach short of where a frictionless one would coast."""
    t = cc[ANTICIPATION]
    decel = c[kn.FRICTION] / c[kn.MASS]
    speed = abs(ydot)
    if speed < decel * t:
        distance = speed * speed / (2.0 * decel)
    else:
        distance = speed * t - 0.5 * decel * t * t
    return x1 + distance if ydot >= 0.0 else x1 - distance


@njit
def _hold(c: np.ndarray, cc: np.ndarray, cs: np.ndarray, target: float, x1: float,
          p_b: float, pulse_in: float, pulse_out: float,
          x3_ref: float) -> tuple[bool, bool, int, float, float]:
    """HOLD: valves closed, but for the pulses that keep the net air force where it was
    on entering HOLD while chamber B relaxes through its vent (``hold_tracks_back_pressure``):
    Δx3 = V_A(x1)·Δ(A_B·p̂_B)/A_A is the air chamber A must gain (lose, as p_B falls
    after a rising stroke) to keep A_A·p_A - A_B·p_B; one 1 ms pulse whenever the air
    still due (counted when commanded) is a whole pulse or more. Only for targets outside
    the precise area, where the long strokes end and chamber B has most to relax, and
    where one pulse (~0.2 mm at 12 mm) is well inside the relaxed 0.5 mm band; inside the
    area a pulse moves the piston by a good part of the 0.2 mm band. Not at the 0 mm stop
    (a release to 0 mm: B recovering from below P_0 would ask for supply). At the far stop
    the stop holds the piston whatever the balance, but the air a relaxing B leaves behind
    it would wait for the exhaust at the next release: from 25 mm the piston left the stop
    ~200 ms after the request, ~40 ms with the tracking."""
    supply = exhaust = False
    precise = cc[PRECISE_LO] <= target <= cc[PRECISE_HI]
    # at the 0 mm stop nothing to keep in balance (B recovering from below P_0 would ask for
    # supply); at the far stop the stop holds the piston too, but the air a relaxing B
    # leaves behind it would have to be exhausted before a release
    off_zero = cc[RELAXED_HOLD_EXIT] < target
    if cc[HOLD_TRACKS] != 0.0 and not precise and off_zero:
        # B relaxes from its entry value towards ambient, and the tracking follows it only
        # as far as it has come that way: a p̂_B going back (or past ambient) is the
        # piston's own motion compressing or expanding chamber B, and to follow that would
        # feed the motion (a supply stuck open at a hold drives the piston up and
        # compresses B; the supply pulse that answered it restarted NOT_FOLLOWING's
        # settling time, and on 3 of 16 trucks at 21 mm the monitor then saw the piston
        # only at the end stop)
        at_ambient = kn.back_force(c, c[kn.P_0])
        entry, now = cs[HOLD_BACK_FORCE], kn.back_force(c, p_b)
        if entry >= at_ambient:
            cs[HOLD_RELAXED] = max(min(cs[HOLD_RELAXED], now), at_ambient)
        else:
            cs[HOLD_RELAXED] = min(max(cs[HOLD_RELAXED], now), at_ambient)
        due = kn.volume_a(c, x1) / c[kn.AREA_A] * (cs[HOLD_RELAXED] - entry)
        pending = due - cs[HOLD_AIR]
        if pending < -cc[DEADBAND] * pulse_out * 2:
            exhaust = True
            cs[HOLD_AIR] -= pulse_out
        elif pending > cc[DEADBAND] * pulse_in * 2:
            supply = True
            cs[HOLD_AIR] += pulse_in
    return supply, exhaust, _HOLD, 0.0, x3_ref


@njit
def decide(c: np.ndarray, cc: np.ndarray, cs: np.ndarray, kinds: np.ndarray,
           gains: np.ndarray, rates: np.ndarray, theta: np.ndarray, target: float,
           enabled: bool, x1: float, x2: float, ydot: float, x3: float, p_a: float,
           p_b: float, d: float, committed_supply: float, committed_exhaust: float,
           supply_horizon_s: float, exhaust_horizon_s: float
           ) -> tuple[bool, bool, int, float, float]:
    """One decision of eq. (11)-(14) with the choices of the module docstring:
    (supply, exhaust, mode, ξ3 at the supply horizon, x3*). c: the actuator's constants
    (``ecu.kernels``), cc the settings, cs the memory (updated), φ's basis and θ̂; the
    inputs as ``ControllerInput``, SI units."""
    x3_ref = x3_reference(c, kinds, gains, rates, theta, target, p_b)
    if not enabled:
        cs[MODE] = _OFF
        cs[HAS_TARGET] = 0.0
        return False, False, _OFF, 0.0, x3_ref
    new_target = cs[HAS_TARGET] == 0.0 or abs(target - cs[LAST_TARGET]) > 1e-7
    cs[HAS_TARGET] = 1.0
    cs[LAST_TARGET] = target
    if new_target:
        cs[REVERSALS] = 0.0
        cs[LAST_DIRECTION] = 0.0
    error = abs(x1 - target)
    precise = cc[PRECISE_LO] <= target <= cc[PRECISE_HI]
    if precise:
        hold_enter, hold_exit = cc[HOLD_ENTER], cc[HOLD_EXIT]
    else:
        hold_enter, hold_exit = cc[RELAXED_HOLD_ENTER], cc[RELAXED_HOLD_EXIT]
    pulse_in = supply_pulse(c, cc, p_a)
    pulse_out = exhaust_pulse(c, cc, p_a)
    if cs[MODE] == _HOLD and not new_target and error <= hold_exit:
        return _hold(c, cc, cs, target, x1, p_b, pulse_in, pulse_out, x3_ref)
    at_rest = abs(ydot) < cc[REST_SPEED]
    if error < hold_enter and at_rest:
        cs[MODE] = _HOLD
        cs[HOLD_BACK_FORCE] = cs[HOLD_RELAXED] = kn.back_force(c, p_b)
        cs[HOLD_AIR] = 0.0
        # settled: whatever cycle detuned k has ended; the next disturbance starts afresh
        cs[REVERSALS] = 0.0
        cs[LAST_DIRECTION] = 0.0
        return False, False, _HOLD, 0.0, x3_ref

    x3_s = x3 + committed_supply
    x3_e = x3 + committed_exhaust
    # the predicted positions stay within the end stops (a piston cannot pass them)
    stroke = c[kn.STROKE]
    x1_s = min(max(x1 + x2 * supply_horizon_s, 0.0), stroke)
    x1_e = min(max(x1 + x2 * exhaust_horizon_s, 0.0), stroke)
    in_omega1 = abs(x1 - target) < cc[OMEGA1_POSITION] and abs(x2) < cc[OMEGA1_VELOCITY]
    if in_omega1:
        cs[MODE] = _W1
        # k, detuned by detune_factor after every detune_reversals reversals
        k = (backstepping_gain(c, cc, kinds, gains, rates, theta, target, d, p_b)
             * detune_scale(cc, cs))
        xi3_s = xi3(c, kinds, gains, rates, theta, x1_s, x2, x3_s, target, d, p_b, k)
        xi3_e = xi3(c, kinds, gains, rates, theta, x1_e, x2, x3_e, target, d, p_b, k)
    else:
        cs[MODE] = _W2
        log_ratio_s = math.log(kn.volume_a(c, x1_s) / kn.volume_a(c, target))
        log_ratio_e = math.log(kn.volume_a(c, x1_e) / kn.volume_a(c, target))
        alpha_over_m = cc[ALPHA2] / c[kn.MASS]
        xi3_s = (cc[LAMBDA2] * (x3_s - x3_ref) - alpha_over_m * log_ratio_s) / cc[LAMBDA2]
        xi3_e = (cc[LAMBDA2] * (x3_e - x3_ref) - alpha_over_m * log_ratio_e) / cc[LAMBDA2]
    supply = xi3_s < -cc[DEADBAND] * pulse_in
    exhaust = not supply and xi3_e > cc[DEADBAND] * pulse_out
    # A valve that moves the piston away from the target is only right when the piston
    # would otherwise overshoot it: with the coasting position still short of the band,
    # such a command comes from the load model's error, not from a control need. A valve
    # that drives the piston on must find it falling short of the hold band coasting
    # freely; one that brakes it (against its motion, before or after it passed the
    # target) must find it ending beyond the exit band even against its friction: a brake's
    # pulse, 60 N of supply, pushes a piston the friction has stopped back by more than it
    # saves (with the brake for a piston moving away from the target judged like the
    # driving valve, 3 steps of tests/test_robustness.py failed so).
    coast = x1 + ydot * cc[ANTICIPATION]
    # where a brake is judged: for a target in the precise area against the piston's
    # friction; for the others (the ends of long strokes) on the free coast, since there a
    # piston that chamber B, compressed by the stroke and venting, pushes on is driven,
    # not slowed by its friction (the module doc)
    if precise:
        brake_coast = coasting_position(c, cc, x1, ydot)
    else:
        brake_coast = coast
    # moving down, supply brakes (and the friction coast is the higher of the two); moving
    # up, exhaust brakes (the friction coast is the lower)
    supply_band = hold_exit if ydot < -cc[REST_SPEED] else hold_enter
    exhaust_band = hold_exit if ydot > cc[REST_SPEED] else hold_enter
    supply = supply and max(coast, brake_coast) < target - supply_band
    exhaust = exhaust and min(coast, brake_coast) > target + exhaust_band
    # samples from the last pulse to this one (SINCE_PULSE counts those without a pulse)
    since = cs[SINCE_PULSE] + 1.0
    nudge_due = (since >= cc[NUDGE_SAMPLES]  # the last pulse has acted
                 and committed_supply == 0.0 and committed_exhaust == 0.0)
    if at_rest and not nudge_due and cc[STUCK_LOAD_RATE] > 0.0:
        # a seal may hold it: the pulses load it at stuck_load_rate until it lets go,
        # the last one in flight or not (a pulse that moves no air, an exhaust at
        # p_A <= P_0, loads nothing: never)
        pulse_force = c[kn.AREA_A] * (pulse_in if coast < target else pulse_out) / kn.volume_a(c, x1)
        nudge_due = pulse_force > 0.0 and since * cc[PULSE_S] * cc[STUCK_LOAD_RATE] >= pulse_force
    # a piston that moves towards the target, but so slowly that in creep_horizon_s it
    # would still be more than half Ω1's radius short of it (in Ω1; Ω1's radius outside),
    # with no valve left after the gate (ξ3 ~ 0, or an exhaust vetoed as the piston is
    # short): the model is off as for a piston at rest (a spring estimate far too low),
    # and it gets a pulse every sample until it moves as it should.
    # Not for a piston at rest (the rate-limited nudges above): a frozen sensor reads one.
    horizon = cc[CREEP_HORIZON]
    far_off = cc[OMEGA1_POSITION]
    towards = ydot if x1 < target else -ydot
    creeping = (horizon > 0.0 and towards >= cc[REST_SPEED]
                and towards * horizon < abs(target - x1) - (0.5 if in_omega1 else 1.0) * far_off)
    if ((in_omega1 or at_rest or creeping) and not supply and not exhaust
            and abs(coast - target) > hold_exit and (nudge_due or creeping)):
        # not going to reach the band although ξ3 ~ 0: the model is off (or friction
        # holds the piston); position feedback with one small pulse towards the target (at
        # rest outside Ω1 too: a load estimate far too low leaves w2 content short of it)
        supply = coast < target
        exhaust = not supply
    cs[SINCE_PULSE] = 0.0 if (supply or exhaust) else cs[SINCE_PULSE] + 1.0
    direction = 1.0 if supply else -1.0 if exhaust else 0.0
    if direction != 0.0 and cs[LAST_DIRECTION] != 0.0 and direction != cs[LAST_DIRECTION]:
        cs[REVERSALS] += 1.0
    if direction != 0.0:
        cs[LAST_DIRECTION] = direction
    return supply, exhaust, int(cs[MODE]), xi3_s, x3_ref


class SwitchedController:
    """Eq. (11)-(14) with the choices listed in the module docstring (``decide``; this
    object holds its settings and memory)."""

    def __init__(self, params: ParameterSet) -> None:
        self.c = params.controller
        self.physics = ActuatorPhysics(params.actuator, params.load)
        self.pulse_s = params.sensor.sample_period_s
        c = self.c
        cc = np.zeros(N_SETTINGS)
        cc[PRECISE_LO], cc[PRECISE_HI] = c.precise_area_m
        cc[HOLD_ENTER], cc[HOLD_EXIT] = c.hold_enter_m, c.hold_exit_m
        cc[RELAXED_HOLD_ENTER], cc[RELAXED_HOLD_EXIT] = c.relaxed_hold_enter_m, c.relaxed_hold_exit_m
        cc[OMEGA1_POSITION], cc[OMEGA1_VELOCITY] = c.omega1_position_m, c.omega1_velocity_m_s
        cc[REST_SPEED], cc[DEADBAND] = c.rest_speed_m_s, c.pulse_deadband_fraction
        cc[ANTICIPATION] = c.anticipation_s
        cc[NUDGE_SAMPLES] = max(1, round(c.nudge_interval_s / self.pulse_s))
        cc[DETUNE_FACTOR], cc[DETUNE_REVERSALS] = c.detune_factor, c.detune_reversals
        cc[STIFFNESS_RATIO], cc[ALPHA2], cc[LAMBDA2] = c.stiffness_ratio, c.alpha2_j_kg, c.lambda2
        cc[HOLD_TRACKS], cc[PULSE_S] = float(c.hold_tracks_back_pressure), self.pulse_s
        cc[STUCK_LOAD_RATE] = c.stuck_load_rate_n_per_s
        cc[CREEP_HORIZON] = c.creep_horizon_s
        self.settings = cc
        self.memory = np.zeros(N_MEMORY)
        self.reset()

    def reset(self) -> None:
        m = self.memory
        m[MODE], m[HAS_TARGET], m[SINCE_PULSE] = _OFF, 0.0, 0.0
        m[LAST_DIRECTION] = m[REVERSALS] = 0.0

    @property
    def mode(self) -> Mode:
        return Mode(int(self.memory[MODE]))

    @property
    def gain_scale(self) -> float:
        """k is multiplied by detune_factor after every detune_reversals supply <-> exhaust
        reversals since the last new target (a limit cycle lowers its own loop gain)."""
        return float(detune_scale(self.settings, self.memory))

    def _basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """φ's basis for the kernels: kinds, gains, rates."""
        return self.physics.load.kernel_basis

    def x3_ref_j(self, target_m: float, theta: tuple[float, ...] | np.ndarray, p_b_pa: float) -> float:
        """x3* [J] (``x3_reference``)."""
        return float(x3_reference(self.physics.constants, *self._basis(),
                                  np.asarray(theta, dtype=float), target_m, p_b_pa))

    def natural_stiffness_n_per_m(self, target_m: float, theta: tuple[float, ...] | np.ndarray,
                                  p_b_pa: float) -> float:
        """The actuator's own stiffness at the target with the valves closed [N/m]."""
        return float(natural_stiffness(self.physics.constants, *self._basis(),
                                       np.asarray(theta, dtype=float), target_m, p_b_pa))

    def exhaust_pulse_j(self, p_a_pa: float) -> float:
        """The air one 1 ms exhaust pulse moves out of chamber A at p_A [J]."""
        return float(exhaust_pulse(self.physics.constants, self.settings, p_a_pa))

    def gain_k(self, target_m: float, theta: tuple[float, ...] | np.ndarray, d: float,
               p_b_pa: float) -> float:
        """k [1/s] (``backstepping_gain``)."""
        return float(backstepping_gain(self.physics.constants, self.settings, *self._basis(),
                                       np.asarray(theta, dtype=float), target_m, d, p_b_pa))

    def xi3_j(self, x1: float, x2: float, x3: float, target_m: float,
              theta: tuple[float, ...] | np.ndarray, d: float, p_b_pa: float, k: float) -> float:
        """ξ3 [J] (``xi3``)."""
        return float(xi3(self.physics.constants, *self._basis(), np.asarray(theta, dtype=float),
                         x1, x2, x3, target_m, d, p_b_pa, k))

    def decide(self, target_m: float, enabled: bool, x1_m: float, x2_m_s: float,
               ydot_m_s: float, x3_j: float, p_a_pa: float, p_b_pa: float, theta: np.ndarray,
               d_n_s_per_m: float, committed_supply_j: float, committed_exhaust_j: float,
               supply_horizon_s: float, exhaust_horizon_s: float) -> ControllerOutput:
        """One decision (``decide``), the inputs as ``ControllerInput``; θ̂ a float array."""
        b = self.physics.load.kernel_basis
        supply, exhaust, mode, xi3_s, x3_ref = decide(
            self.physics.constants, self.settings, self.memory, b.kinds, b.gains, b.rates, theta,
            target_m, enabled, x1_m, x2_m_s, ydot_m_s, x3_j, p_a_pa, p_b_pa, d_n_s_per_m,
            committed_supply_j, committed_exhaust_j, supply_horizon_s, exhaust_horizon_s)
        return ControllerOutput(bool(supply), bool(exhaust), Mode(mode), float(xi3_s),
                                float(x3_ref))

    def __call__(self, u: ControllerInput) -> ControllerOutput:
        return self.decide(u.target_m, u.enabled, u.x1_m, u.x2_m_s, u.ydot_m_s, u.x3_j,
                           u.p_a_pa, u.p_b_pa, np.asarray(u.theta, dtype=float),
                           u.d_n_s_per_m, u.committed_supply_j, u.committed_exhaust_j,
                           u.supply_horizon_s, u.exhaust_horizon_s)
