"""The ECU core: one position sample in, one valve command out; observer and controller inside.

Driven the same way by the real-time service loop and by the virtual-time co-simulation.
No frames here (``ecu.node`` maps frames to this), no clock (time is the sample count).

Timing of one sample k (t_k = k·T, T = 1 ms, h = 0.1 ms, integration tick = t/h):

1. the observer takes y(t_k) and integrates [t_k, t_k + T) with y held (sample-and-hold);
2. the controller decides u_k from the estimates at t_k + T and the air the commands already
   sent will still move before u_k can act (u_k acts at t_k + delay + bus latency);
3. u_k is recorded in the observer's valve delay line and returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from ecu.controller import ControllerInput, ControllerOutput, Mode, SwitchedController
from ecu.observer import AdaptiveObserver
from ecu.params import ParameterSet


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


class EcuCore:
    """Observer + controller, advanced one position sample at a time."""

    def __init__(self, params: ParameterSet, theta0: tuple[float, ...] | None = None,
                 d0: float | None = None, feedback: Feedback = Feedback.OBSERVER) -> None:
        self.params = params
        self.feedback = Feedback(feedback)
        self.theta0 = tuple(params.observer.theta0 if theta0 is None else theta0)
        self.d0 = params.observer.d0_n_s_per_m if d0 is None else d0
        self.observer = AdaptiveObserver(params, 0.0, self.theta0, self.d0)
        self.controller = SwitchedController(params)
        self.sample_ticks = self.observer.sample_ticks
        self.sample_period_s = params.sensor.sample_period_s
        h = params.simulation.integration_step_s
        self._supply_horizon_ticks = self.observer.valves.supply_delay_ticks - self.sample_ticks
        self._exhaust_horizon_ticks = self.observer.valves.exhaust_delay_ticks - self.sample_ticks
        self._supply_horizon_s = self.observer.valves.supply_delay_ticks * h
        self._exhaust_horizon_s = self.observer.valves.exhaust_delay_ticks * h
        self.sample_index = 0
        self.started = False
        self.target_m = 0.0
        self.enabled = False
        self.last = ControllerOutput(False, False, Mode.OFF, 0.0, 0.0)

    def set_request(self, target_m: float, enabled: bool) -> None:
        self.target_m = target_m
        self.enabled = enabled

    def step(self, y_measured_m: float, p_a_measured_pa: float | None = None) -> ControllerOutput:
        """Take one position sample [m] (and, in the pressure-sensor variant, p_A [Pa]).

        The pressure-sensor variant falls back to the observer's estimates for a sample
        without a pressure reading (before the first one, or while the sensor is faulty).
        """
        obs = self.observer
        if not self.started:
            obs.state = obs.initial_state(y_measured_m, list(self.theta0), self.d0)
            obs.velocity_filter.reset(y_measured_m)
            self.started = True
        tick = self.sample_index * self.sample_ticks
        obs.update(y_measured_m, tick)
        now = tick + self.sample_ticks
        if self.feedback is Feedback.PRESSURE_SENSOR and p_a_measured_pa is not None:
            p_a = p_a_measured_pa
            x2 = obs.ydot_m_s
            x3 = p_a * obs.physics.volume_a(y_measured_m)
            theta, d = self.theta0, self.d0
        else:
            p_a = obs.p_a_pa
            x2 = obs.state.v_m_s
            x3 = obs.x3_j
            theta, d = tuple(obs.state.theta), obs.state.d_n_s_per_m
        out = self.controller(ControllerInput(
            target_m=self.target_m, enabled=self.enabled, x1_m=y_measured_m, x2_m_s=x2,
            ydot_m_s=obs.ydot_m_s,
            x3_j=x3, p_a_pa=p_a, p_b_pa=obs.p_b_pa, theta=theta, d_n_s_per_m=d,
            committed_supply_j=obs.committed_air_j(now, self._supply_horizon_ticks),
            committed_exhaust_j=obs.committed_air_j(now, self._exhaust_horizon_ticks),
            supply_horizon_s=self._supply_horizon_s, exhaust_horizon_s=self._exhaust_horizon_s,
        ))
        obs.command(tick, out.supply, out.exhaust)
        self.sample_index += 1
        self.last = out
        return out

    def skip_samples(self, n: int) -> None:
        """``n`` position samples were lost on the bus (their alive counters never came):
        keep the sample clock, and so the valve delay line, aligned with the actuator's.
        The observer is not integrated over the gap; it resumes from its last state."""
        self.sample_index += n

    def estimates(self) -> EcuEstimates:
        s = self.observer.state
        return EcuEstimates(mode=self.last.mode, y_m=s.y_m, v_m_s=s.v_m_s,
                            p_a_pa=self.observer.p_a_pa, p_b_pa=self.observer.p_b_pa,
                            theta=tuple(s.theta), d_n_s_per_m=s.d_n_s_per_m)
