"""The ECU core: one position sample in, one valve command out; observer and controller inside.

Driven the same way in real time and in virtual time. No frames here (``ecu.node`` maps
frames to this) and no clock: time comes in with each sample, as the integration tick n of
its receive time (h = 0.1 ms).

Timing of one sample received at tick n (T = 1 ms, the sample period):

1. the observer takes y and integrates from where it stands to n + T with y held
   (sample-and-hold), so the real time between samples is integrated over;
2. the controller decides u from the estimates at n + T and the air the commands already
   sent will still move before u can act (u acts at n + delay + bus latency);
3. u is recorded in the observer's valve delay line at n and returned.

Every other valve state the ECU puts on the bus (valves closed by a fault, the watchdog,
a rejected sample, disarming) is recorded too (``command_closed``), so the observer
integrates the air that really flows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from ecu import kernels
from ecu.controller import ControllerOutput, Mode, SwitchedController, decide
from ecu.jit import njit
from ecu.observer import AdaptiveObserver
from ecu.params import ParameterSet, SafetyParams, check_ecu_parameters
from ecu.valves import ValveQueue, queue_command


class Feedback(StrEnum):
    """What the controller is fed: the observer (production) or a pressure sensor (Fig. 7)."""

    OBSERVER = "observer"
    PRESSURE_SENSOR = "pressure_sensor"


@dataclass(frozen=True)
class EcuEstimates:
    """What the status and estimate frames carry, SI units."""

    mode: Mode
    y_m: float
    v_m_s: float
    p_a_pa: float
    p_b_pa: float
    theta: tuple[float, ...]
    d_n_s_per_m: float


# the arrays of the sample step, packed by ``kernels.pack_arrays`` in this order
(F_X, F_THETA, F_SCALARS, F_SETTINGS, F_CONSTANTS, F_GAINS, F_GAINS_AREA, F_LOAD_GAINS,
 F_LOAD_RATES, F_PHI, F_CONTROLLER_SETTINGS, F_CONTROLLER_MEMORY, F_THETA0, F_HORIZONS,
 F_LIMITS) = range(15)
N_FLOAT_PARTS = F_LIMITS + 1
MODES = {int(mode): mode for mode in Mode}  # by value: Mode(n) costs a microsecond
I_LOAD_KINDS, I_QUEUE_DUE, I_QUEUE_VALUE, I_QUEUE_STATE = range(4)


@njit
def sample_step(floats: np.ndarray, ints: np.ndarray, d0: float, y: float, tick: int,
                slots: int, command_tick: int, target: float, enabled: bool,
                use_pressure: bool, p_a_measured: float
                ) -> tuple[bool, bool, int, float, float, float, int]:
    """Steps 1-3 of the module docstring in one compiled call: the observer's update
    (``kernels.observer_update``), the controller's decision (``controller.decide``) with
    the air the sent commands still move over each valve's horizon, and the decision into
    the observer's valve delay line at ``command_tick``. Returns the decision (supply,
    exhaust, mode, ξ3, x3*), the observer's p̂_B [Pa] at the sample, and
    ``kernels.estimates_check``'s verdict on the estimates then, with the F_LIMITS part
    (margin, max position error, max speed, max pressure; ``EcuCore.set_limits``).
    ``floats`` and ``ints`` are the observer's and the controller's arrays (the F_* and
    I_* parts); horizons = [supply ticks, exhaust ticks, supply s, exhaust s]."""
    x = kernels.float_part(floats, ints, F_X)
    theta = kernels.float_part(floats, ints, F_THETA)
    s = kernels.float_part(floats, ints, F_SCALARS)
    cfg = kernels.float_part(floats, ints, F_SETTINGS)
    c = kernels.float_part(floats, ints, F_CONSTANTS)
    gains = kernels.float_part(floats, ints, F_LOAD_GAINS)
    rates = kernels.float_part(floats, ints, F_LOAD_RATES)
    horizons = kernels.float_part(floats, ints, F_HORIZONS)
    kinds = kernels.int_part(ints, N_FLOAT_PARTS, I_LOAD_KINDS)
    q_due = kernels.int_part(ints, N_FLOAT_PARTS, I_QUEUE_DUE)
    q_value = kernels.int_part(ints, N_FLOAT_PARTS, I_QUEUE_VALUE)
    q_state = kernels.int_part(ints, N_FLOAT_PARTS, I_QUEUE_STATE)
    kernels.observer_update(x, theta, s, cfg, c, kernels.float_part(floats, ints, F_GAINS),
                            kernels.float_part(floats, ints, F_GAINS_AREA), kinds, gains,
                            rates, kernels.float_part(floats, ints, F_PHI), q_due, q_value,
                            q_state, y, tick, slots)
    now = tick + int(cfg[kernels.CFG_SAMPLE_TICKS])
    dt = cfg[kernels.CFG_DT]
    p_b = kernels.pressure_b(x, c, y)
    p_a_hat = kernels.pressure_a(x, c, y)  # the air in flight moves at the estimated p̂_A
    if use_pressure:
        th = kernels.float_part(floats, ints, F_THETA0)
        p_a, x2, x3 = p_a_measured, s[kernels.S_YDOT], p_a_measured * kernels.volume_a(c, y)
        d = d0
    else:
        th = theta
        p_a, x2, x3, d = p_a_hat, x[1], x[3] * c[kernels.RT], x[5]
    committed_supply = kernels.committed_air(p_a_hat, c, q_due, q_value, q_state, now,
                                             int(horizons[0]), dt)
    committed_exhaust = kernels.committed_air(p_a_hat, c, q_due, q_value, q_state, now,
                                              int(horizons[1]), dt)
    out = decide(c, kernels.float_part(floats, ints, F_CONTROLLER_SETTINGS),
                 kernels.float_part(floats, ints, F_CONTROLLER_MEMORY), kinds, gains, rates, th,
                 target, enabled, y, x2, s[kernels.S_YDOT], x3, p_a, p_b, d, committed_supply,
                 committed_exhaust, horizons[2], horizons[3])
    queue_command(q_due, q_value, q_state, command_tick, out[0], out[1], 0, 0)
    lim = kernels.float_part(floats, ints, F_LIMITS)
    verdict = kernels.estimates_check(x, theta, s, c, lim[0], lim[1], lim[2], lim[3])
    return out[0], out[1], out[2], out[3], out[4], p_b, verdict


class EcuCore:
    """Observer + controller, advanced one position sample at a time."""

    def __init__(self, params: ParameterSet, theta0: tuple[float, ...] | None = None,
                 d0: float | None = None, feedback: Feedback = Feedback.OBSERVER) -> None:
        check_ecu_parameters(params)
        self.params = params
        self.feedback = Feedback(feedback)
        self.theta0 = tuple(params.observer.theta0 if theta0 is None else theta0)
        self.d0 = float(params.observer.d0_n_s_per_m if d0 is None else d0)
        self._theta0_array = np.array(self.theta0, dtype=float)
        self.observer = AdaptiveObserver(params, 0.0, self.theta0, self.d0)
        self.controller = SwitchedController(params)
        self.sample_ticks = self.observer.sample_ticks
        self.sample_period_s = params.sensor.sample_period_s
        h = params.simulation.integration_step_s
        # each valve's horizon: from one sample period on (when a new command is decided for)
        # to when it can act, [ticks, ticks, s, s]
        line = self.observer.valves
        self._horizons = np.array([line.supply_delay_ticks - self.sample_ticks,
                                   line.exhaust_delay_ticks - self.sample_ticks,
                                   line.supply_delay_ticks * h, line.exhaust_delay_ticks * h],
                                  dtype=float)
        self._limits = np.zeros(4)  # the estimates' bounds (set_limits), F_LIMITS
        #: the arrays of ``sample_step`` packed (the F_* and I_* parts), as the compiled
        #: functions take them
        self.packed_floats, self.packed_ints = self._pack()
        self.started = False
        self.target_m = 0.0
        self.enabled = False
        self.last = ControllerOutput(False, False, Mode.OFF, 0.0, 0.0)
        #: p̂_B [Pa] as the last ``step`` left it (the observer's ``p_b_pa`` then), from the
        #: same compiled call
        self.sample_p_b_pa = math.nan
        #: ``kernels.estimates_check``'s verdict on the estimates the last ``step`` left,
        #: with the limits of ``set_limits`` (``step_divergence`` words it)
        self.sample_verdict = kernels.CREDIBLE
        self.set_limits(params.safety)

    def set_limits(self, limits: SafetyParams) -> None:
        """The bounds each ``step`` checks the estimates against (``sample_verdict``)."""
        self._limits[:] = (limits.estimate_margin_m, limits.max_position_error_m,
                           limits.max_estimated_speed_m_s, limits.max_estimated_pressure_pa)

    def _pack(self) -> tuple[np.ndarray, np.ndarray]:
        """The observer's and the controller's arrays packed for ``sample_step`` (two
        arguments instead of 18); each owner works on its part of the packed memory."""
        obs, ctrl = self.observer, self.controller
        basis, q = obs.physics.load.kernel_basis, obs.valves.queue
        floats, ints, f, i = kernels.pack_arrays(
            [obs.state.x, obs.state.theta, obs.scalars, obs.settings, obs.physics.constants,
             obs.gains, obs.gains_area, basis.gains, basis.rates, obs.phi, ctrl.settings,
             ctrl.memory, self._theta0_array, self._horizons, self._limits],
            [basis.kinds, q.due, q.value, q.state])
        (obs.state.x, obs.state.theta, obs.scalars, obs.settings, obs.physics.constants,
         obs.gains, obs.gains_area, load_gains, load_rates, obs.phi, ctrl.settings,
         ctrl.memory, self._theta0_array, self._horizons, self._limits) = f
        obs.velocity_filter.state = obs.scalars[kernels.S_FILTER_POSITION:
                                                kernels.S_FILTER_VELOCITY + 1]
        obs.physics.load.kernel_basis = kernels.LoadBasis(i[I_LOAD_KINDS], load_gains, load_rates)
        obs.valves.queue = ValveQueue(i[I_QUEUE_DUE], i[I_QUEUE_VALUE], i[I_QUEUE_STATE])
        return floats, ints

    def set_request(self, target_m: float, enabled: bool) -> None:
        """The target [m] and whether control is enabled; a non-finite target is an error
        (the node range-checks every request before it gets here)."""
        if not math.isfinite(target_m):
            raise ValueError(f"target position {target_m!r} m is not a finite number")
        self.target_m = float(target_m)  # one compiled signature of sample_step
        self.enabled = bool(enabled)

    def reset(self) -> None:
        """Forget the estimates: the next sample starts the observer afresh (at rest there,
        with the initial θ̂0 and D̂0), and the controller starts from mode OFF."""
        self.started = False
        self.controller.reset()

    def step(self, y_measured_m: float, tick: int, p_a_measured_pa: float | None = None,
             slots: int = 1, command_tick: int | None = None) -> ControllerOutput:
        """Take one position sample [m] received at integration tick ``tick``, ``slots``
        sample periods after the previous one (and, in the pressure-sensor variant, p_A [Pa]);
        the command goes out at ``command_tick`` (default ``tick``; later when the sample
        waited before it was handled).

        The pressure-sensor variant falls back to the observer's estimates for a sample
        without a pressure reading (before the first one, or while the sensor is faulty).
        """
        obs = self.observer
        if not self.started:
            obs.reset(y_measured_m, tick, list(self.theta0), self.d0)
            self.started = True
            slots = 1
        use_pressure = self.feedback is Feedback.PRESSURE_SENSOR and p_a_measured_pa is not None
        supply, exhaust, mode, xi3_s, x3_ref, p_b, verdict = sample_step(  # as typed:
            self.packed_floats, self.packed_ints, self.d0, float(y_measured_m), int(tick),
            int(slots), int(tick if command_tick is None else command_tick), self.target_m,
            self.enabled, use_pressure,
            0.0 if p_a_measured_pa is None else float(p_a_measured_pa))
        out = ControllerOutput(bool(supply), bool(exhaust), MODES[mode], float(xi3_s),
                               float(x3_ref))
        self.last = out
        self.sample_p_b_pa = float(p_b)
        self.sample_verdict = int(verdict)
        return out

    def command_closed(self, tick: int, mode: Mode) -> None:
        """The ECU put both valves closed on the bus at ``tick`` (not the controller's
        decision): the observer's delay line hears it, the controller starts afresh."""
        self.observer.command(tick, False, False)
        self.controller.reset()
        self.last = ControllerOutput(False, False, mode, 0.0, 0.0)

    def diverged(self, limits: SafetyParams) -> str | None:
        """Why the estimates are not credible (non-finite or beyond physical bounds), or None."""
        obs = self.observer
        s = obs.state
        return self._why(kernels.estimates_check(
            s.x, s.theta, obs.scalars, obs.physics.constants, limits.estimate_margin_m,
            limits.max_position_error_m, limits.max_estimated_speed_m_s,
            limits.max_estimated_pressure_pa))

    def step_divergence(self) -> str | None:
        """``diverged`` for the estimates the last ``step`` left, with ``set_limits``'s bounds,
        from the verdict the step's compiled call reached (one call less per sample)."""
        return self._why(self.sample_verdict)

    def step_left_the_reading(self) -> bool:
        """The last ``step``'s estimates are not credible because ŷ is too far from the
        measured position (``kernels.FAR_FROM_MEASURED``)."""
        return self.sample_verdict == kernels.FAR_FROM_MEASURED

    def _why(self, verdict: int) -> str | None:
        """``estimates_check``'s verdict in words (None: credible)."""
        obs = self.observer
        s = obs.state
        if verdict == kernels.CREDIBLE:
            return None
        if verdict == kernels.NOT_FINITE:
            values = {"y_hat": s.y_m, "v_hat": s.v_m_s, "z_hat": s.z, "m_a_hat": s.m_a_kg,
                      "m_b_hat": s.m_b_kg, "D_hat": s.d_n_s_per_m, "ydot": obs.ydot_m_s}
            for i, th in enumerate(s.theta):
                values[f"theta_hat[{i}]"] = float(th)
            name, value = next((n, v) for n, v in values.items() if not math.isfinite(v))
            return f"{name} = {value}"
        if verdict == kernels.BEYOND_STROKE:
            return f"y_hat = {s.y_m * 1e3:.2f} mm is beyond the stroke"
        if verdict == kernels.FAR_FROM_MEASURED:
            return (f"y_hat = {s.y_m * 1e3:.2f} mm is {abs(s.y_m - obs.y_measured_m) * 1e3:.2f} "
                    f"mm from the measured position")
        if verdict == kernels.TOO_FAST:
            return f"v_hat = {s.v_m_s:.2f} m/s"
        if verdict == kernels.PRESSURE_A_OUT:
            return f"p_a_hat = {obs.p_a_pa:.0f} Pa"
        return f"p_b_hat = {obs.p_b_pa:.0f} Pa"

    def estimates(self) -> EcuEstimates:
        s = self.observer.state
        return EcuEstimates(mode=self.last.mode, y_m=s.y_m, v_m_s=s.v_m_s,
                            p_a_pa=self.observer.p_a_pa, p_b_pa=self.observer.p_b_pa,
                            theta=tuple(s.theta), d_n_s_per_m=s.d_n_s_per_m)


def warm_up(params: ParameterSet, feedback: Feedback = Feedback.OBSERVER) -> None:
    """Run every numerical path of the observer and the controller once on a throw-away
    core (W2 towards a far target, W1 and HOLD near one), so that the just-in-time compiled
    kernels are compiled (or loaded from numba's cache) before the real-time loop starts,
    not in its first cycles: in a fresh installation that is hundreds of milliseconds."""
    core = EcuCore(params, feedback=feedback)
    stroke = params.actuator.stroke_m
    tick = 0
    for target, y in ((0.5 * stroke, 0.0), (0.2 * stroke, 0.19 * stroke),
                      (0.2 * stroke, 0.2 * stroke)):
        core.set_request(target, True)
        for _ in range(5):
            core.step(y, tick, 3e5 if feedback is Feedback.PRESSURE_SENSOR else None)
            tick += core.sample_ticks
        core.estimates()
        core.observer.load_and_friction_force_n(y)

