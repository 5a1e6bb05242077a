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
  near the target, where the backstepping law's linear position stiffness is valid.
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
* The supply opens only while the piston's coasting position x1 + ẏ·anticipation_s is
  short of the target by more than the hold band, the exhaust only while it is beyond the
  target by more than that: a valve that would move the piston away from where it is
  heading relative to the target (an exhaust while it rests or coasts short of it) comes
  from the model's error (θ̂ far off before the adaptation has converged, friction or air
  that is not the design model's), not from a control need. (Before, a command was let
  through while the coasting position was merely inside the wider exit band, on the
  target's far side: against a stick-slip seal the exhaust then dropped a piston that
  rested 0.27 mm short of a 12 mm target and the cycle repeated.)
* Detuning: a lightly damped or heavy actuator can fall into a limit cycle, supply and
  exhaust pulses alternating around the target at its mechanical period (~30 ms). Every
  ``detune_reversals`` reversals of the valve direction since the last new target multiply
  k by ``detune_factor``; a new target restores it. 2 reversals, one period of a cycle:
  against a stick-slip seal with adiabatic air a cycle with 6 used up a third of the 100 ms
  before its first detuning (the figures are in the parameter file).
* Nudge: with ξ3 inside the dead band while the piston's coasting position x1 +
  ẏ·anticipation_s is outside the band (a wrong load model before the adaptation has
  converged, an air estimate off because the valves are not the model's, friction holding
  or slowing the piston), one 1 ms pulse towards the coasting position's side of the target
  every ``nudge_interval_s``: position feedback with small pulses, whatever the model says.
  (Only at rest, as before, a worn actuator whose air estimate was 50 kPa high crept towards
  a 12.9 mm target at 25 mm/s on chamber B's venting and took 380 ms to arrive; 200 runs of
  the default fleet: strict steps failed 7 before, 4 after. A nudge that doubled while the
  piston stayed stuck failed 7: the longer pulses overshoot once the seal lets go.)
* Switch-off: valves closed (mode HOLD) once |x1 - x1*| < hold_enter_m with the piston at
  rest (|ẏ| of the measured position below rest_speed_m_s); control resumes when the error
  exceeds hold_exit_m or a new target arrives. In HOLD outside the precise area and off the
  end stops (``hold_tracks_back_pressure``), 1 ms pulses keep the net air force A_A·p_A -
  A_B·p̂_B where it was on entering HOLD, while chamber B, compressed (or expanded) by a long
  stroke, relaxes through its vent: without them the piston slid past the band on the
  relaxing p_B and stuck there against a worn seal for hundreds of ms. For
  targets outside ``precise_area_m`` (where the requirement is relaxed and one pulse moves
  the piston about as far as the fine band) the wider relaxed bands apply.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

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


@dataclass(frozen=True)
class ControllerOutput:
    supply: bool
    exhaust: bool
    mode: Mode
    xi3_j: float     # ξ3 at the supply horizon (debugging)
    x3_ref_j: float  # x3*


class SwitchedController:
    """Eq. (11)-(14) with the choices listed in the module docstring."""

    def __init__(self, params: ParameterSet) -> None:
        self.c = params.controller
        self.physics = ActuatorPhysics(params.actuator, params.load)
        self.pulse_s = params.sensor.sample_period_s
        self.mode = Mode.OFF
        self._target_m: float | None = None
        self._samples_since_pulse = 0
        self._nudge_samples = max(1, round(self.c.nudge_interval_s / self.pulse_s))
        self._last_direction = 0
        self._reversals = 0
        self._hold_back_force_n = 0.0   # A_B·p̂_B + A_0·P_0 when HOLD was entered
        self._hold_air_sent_j = 0.0     # air the HOLD pulses moved since (+ in, - out)

    def reset(self) -> None:
        self.mode = Mode.OFF
        self._target_m = None
        self._samples_since_pulse = 0
        self._last_direction = 0
        self._reversals = 0

    @property
    def gain_scale(self) -> float:
        """k is multiplied by detune_factor after every detune_reversals supply <-> exhaust
        reversals since the last new target (a limit cycle lowers its own loop gain)."""
        return float(self.c.detune_factor ** (self._reversals // self.c.detune_reversals))

    def back_force_n(self, p_b_pa: float) -> float:
        """Force of chamber B and the rod side: A_B·p_B + A_0·P_0 [N] (= A_A·P_0 at p_B = P_0)."""
        a = self.physics.p
        return a.area_b_m2 * p_b_pa + a.area_rod_m2 * a.ambient_pressure_pa

    def x3_ref_j(self, target_m: float, theta: tuple[float, ...] | np.ndarray, p_b_pa: float) -> float:
        """x3* = V_A(x1*)·(φ(x1*)ᵀθ̂ + A_B·p̂_B + A_0·P_0)/A_A [J]."""
        ph = self.physics
        force = ph.load.force(target_m, theta) + self.back_force_n(p_b_pa)
        return ph.volume_a(target_m) * force / ph.p.area_a_m2

    def natural_stiffness_n_per_m(self, target_m: float, theta: tuple[float, ...] | np.ndarray,
                                  p_b_pa: float) -> float:
        """The actuator's own stiffness at the target with the valves closed [N/m]:
        d(φᵀθ̂)/dy + A_A²·p_A*/V_A(x1*) (load slope plus the closed chamber's isothermal air
        spring, p_A* the pressure that holds the target)."""
        ph = self.physics
        a = ph.p
        dy = 1e-5
        slope = (ph.load.force(target_m + dy, theta) - ph.load.force(target_m - dy, theta)) / (2 * dy)
        p_hold = (ph.load.force(target_m, theta) + self.back_force_n(p_b_pa)) / a.area_a_m2
        return slope + a.area_a_m2**2 * p_hold / ph.volume_a(target_m)

    def gain_k(self, target_m: float, theta: tuple[float, ...] | np.ndarray, d: float,
               p_b_pa: float) -> float:
        """k [1/s] with D̂·k + M·k² = stiffness_ratio · natural stiffness at the target."""
        m = self.physics.p.mass_kg
        stiffness = self.c.stiffness_ratio * max(
            self.natural_stiffness_n_per_m(target_m, theta, p_b_pa), 1e3)
        return (-d + math.sqrt(d * d + 4.0 * m * stiffness)) / (2.0 * m)

    def xi3_j(self, x1: float, x2: float, x3: float, target_m: float,
              theta: tuple[float, ...] | np.ndarray, d: float, p_b_pa: float, k: float) -> float:
        """ξ3 of eq. (14c), physical sign, chamber B at p̂_B, backstepping gain k [J]."""
        ph = self.physics
        a = ph.p
        xi1 = x1 - target_m
        xi2 = x2 + k * xi1
        force = (ph.load.force(x1, theta) - d * k * xi1 + self.back_force_n(p_b_pa)
                 - a.mass_kg * k * xi2)
        return x3 - ph.volume_a(x1) / a.area_a_m2 * force

    def _hold(self, u: ControllerInput, pulse_in: float, pulse_out: float,
              x3_ref: float) -> ControllerOutput:
        """HOLD: valves closed, but for the pulses that keep the net air force where it was
        on entering HOLD while chamber B relaxes through its vent (``hold_tracks_back_pressure``):
        Δx3 = V_A(x1)·Δ(A_B·p̂_B)/A_A is the air chamber A must gain (lose, as p_B falls
        after a rising stroke) to keep A_A·p_A - A_B·p_B; one 1 ms pulse whenever the air
        still due (counted when commanded) is a whole pulse or more. Only for targets outside
        the precise area, where the long strokes end and chamber B has most to relax, and
        where one pulse (~0.2 mm at 12 mm) is well inside the relaxed 0.5 mm band; inside the
        area a pulse moves the piston by a good part of the 0.2 mm band. Not at an end stop
        (a release to 0 mm: B recovering from below P_0 would ask for supply)."""
        c, ph = self.c, self.physics
        supply = exhaust = False
        precise = c.precise_area_m[0] <= u.target_m <= c.precise_area_m[1]
        # at an end stop the stop holds the piston: nothing to keep in balance
        free = c.relaxed_hold_exit_m < u.target_m < ph.p.stroke_m - c.relaxed_hold_exit_m
        if c.hold_tracks_back_pressure and not precise and free:
            due = (ph.volume_a(u.x1_m) / ph.p.area_a_m2
                   * (self.back_force_n(u.p_b_pa) - self._hold_back_force_n))
            pending = due - self._hold_air_sent_j
            if pending < -c.pulse_deadband_fraction * pulse_out * 2:
                exhaust = True
                self._hold_air_sent_j -= pulse_out
            elif pending > c.pulse_deadband_fraction * pulse_in * 2:
                supply = True
                self._hold_air_sent_j += pulse_in
        return ControllerOutput(supply, exhaust, Mode.HOLD, 0.0, x3_ref)

    def __call__(self, u: ControllerInput) -> ControllerOutput:
        c, ph = self.c, self.physics
        theta = np.asarray(u.theta, dtype=float)  # once: every load evaluation below uses it
        x3_ref = self.x3_ref_j(u.target_m, theta, u.p_b_pa)
        if not u.enabled:
            self.mode = Mode.OFF
            self._target_m = None
            return ControllerOutput(False, False, Mode.OFF, 0.0, x3_ref)
        new_target = self._target_m is None or abs(u.target_m - self._target_m) > 1e-7
        self._target_m = u.target_m
        if new_target:
            self._reversals = 0
            self._last_direction = 0
        error = abs(u.x1_m - u.target_m)
        if c.precise_area_m[0] <= u.target_m <= c.precise_area_m[1]:
            hold_enter, hold_exit = c.hold_enter_m, c.hold_exit_m
        else:
            hold_enter, hold_exit = c.relaxed_hold_enter_m, c.relaxed_hold_exit_m
        a = ph.p
        pulse_in = ph.rt * ph.supply(a.supply_pressure_pa, u.p_a_pa) * self.pulse_s
        pulse_out = ph.rt * ph.exhaust(u.p_a_pa, a.ambient_pressure_pa) * self.pulse_s
        if self.mode == Mode.HOLD and not new_target and error <= hold_exit:
            return self._hold(u, pulse_in, pulse_out, x3_ref)
        at_rest = abs(u.ydot_m_s) < c.rest_speed_m_s
        if error < hold_enter and at_rest:
            self.mode = Mode.HOLD
            self._hold_back_force_n = self.back_force_n(u.p_b_pa)
            self._hold_air_sent_j = 0.0
            return ControllerOutput(False, False, Mode.HOLD, 0.0, x3_ref)

        x3_s = u.x3_j + u.committed_supply_j
        x3_e = u.x3_j + u.committed_exhaust_j
        # the predicted positions stay within the end stops (a piston cannot pass them)
        stroke = a.stroke_m
        x1_s = min(max(u.x1_m + u.x2_m_s * u.supply_horizon_s, 0.0), stroke)
        x1_e = min(max(u.x1_m + u.x2_m_s * u.exhaust_horizon_s, 0.0), stroke)
        in_omega1 = (abs(u.x1_m - u.target_m) < c.omega1_position_m
                     and abs(u.x2_m_s) < c.omega1_velocity_m_s)
        if in_omega1:
            self.mode = Mode.W1
            k = self.gain_k(u.target_m, theta, u.d_n_s_per_m, u.p_b_pa) * self.gain_scale
            xi3_s = self.xi3_j(x1_s, u.x2_m_s, x3_s, u.target_m, theta, u.d_n_s_per_m,
                               u.p_b_pa, k)
            xi3_e = self.xi3_j(x1_e, u.x2_m_s, x3_e, u.target_m, theta, u.d_n_s_per_m,
                               u.p_b_pa, k)
        else:
            self.mode = Mode.W2
            log_ratio_s = math.log(ph.volume_a(x1_s) / ph.volume_a(u.target_m))
            log_ratio_e = math.log(ph.volume_a(x1_e) / ph.volume_a(u.target_m))
            alpha_over_m = c.alpha2_j_kg / a.mass_kg
            xi3_s = (c.lambda2 * (x3_s - x3_ref) - alpha_over_m * log_ratio_s) / c.lambda2
            xi3_e = (c.lambda2 * (x3_e - x3_ref) - alpha_over_m * log_ratio_e) / c.lambda2
        supply = xi3_s < -c.pulse_deadband_fraction * pulse_in
        exhaust = not supply and xi3_e > c.pulse_deadband_fraction * pulse_out
        # a valve that moves the piston away from the target is only right when the piston
        # would otherwise overshoot it: with the coasting position still short of the band,
        # such a command comes from the load model's error, not from a control need
        coast_m = u.x1_m + u.ydot_m_s * c.anticipation_s
        supply = supply and coast_m < u.target_m - hold_enter
        exhaust = exhaust and coast_m > u.target_m + hold_enter
        if (in_omega1 and not supply and not exhaust and abs(coast_m - u.target_m) > hold_exit
                and self._samples_since_pulse >= self._nudge_samples
                and u.committed_supply_j == 0.0 and u.committed_exhaust_j == 0.0):
            # not going to reach the band although ξ3 ~ 0: the model is off (or friction
            # holds the piston); position feedback with one small pulse towards the target
            supply = coast_m < u.target_m
            exhaust = not supply
        self._samples_since_pulse = 0 if (supply or exhaust) else self._samples_since_pulse + 1
        direction = 1 if supply else -1 if exhaust else 0
        if direction and self._last_direction and direction != self._last_direction:
            self._reversals += 1
        if direction:
            self._last_direction = direction
        return ControllerOutput(supply, exhaust, self.mode, xi3_s, x3_ref)
