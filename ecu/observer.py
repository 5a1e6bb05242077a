"""The adaptive nonlinear observer of the paper, eq. (8)-(10), and the velocity filter it uses.

Pure: state in the object, measurements and the valve commands passed in, no I/O, no clock.

Equations, physical sign of the load (see ``ecu.physics``); y is the measured position
(held over the 1 ms sample), ẏ its filtered velocity, ṽ = ẏ - v̂::

    dŷ/dt   = v̂ + l_y·(y - ŷ)                                                   (8a)
    M·dv̂/dt = -φ(ŷ)ᵀθ̂ - D̂·v̂ - F·ẑ + A_A·R·T0/V_A(y)·m̂_A
              - A_B·R·T0/V_B(y)·m̂_B - A_0·P_0 + l_v·ṽ                          (8b)
    (F/K_z)·dẑ/dt = v̂ - |ẏ|·ẑ                                                  (8c)
    dm̂_A/dt = w_v(p̂_A, u(t - τ)) + l_m/V_A(y)·ṽ                               (8d)
    dm̂_B/dt = w_r(p̂_B)                                                        (8e)
    dD̂/dt   = -γ_D·v̂·ṽ                                                        (9)
    dθ̂/dt   = -Γ(y)·φ(y)·ṽ,  Γ = γ·I, 30·γ·I while y is in the 3-6 mm area       (10)

with p̂_A = m̂_A·R·T0/V_A(y), p̂_B = m̂_B·R·T0/V_B(y). The signs of (9)-(10) follow from
the Lyapunov function ½·M·ṽ² + ½·θ̃ᵀΓ⁻¹θ̃ + D̃²/(2γ_D) with the minus sign of the load.

Departures from the paper, each with its reason:

* ẏ comes from an alpha-beta filter of the 1 ms position samples (no lag on a ramp,
  ~0.75 mm/s of noise at σ_y = 1.3 µm), held over the sample.
* The adaptation (9)-(10) is frozen while |ẏ| < ``adaptation_min_speed_m_s``: without
  excitation the estimates drift.
* (8c) is advanced by its exact solution for v̂, |ẏ| held over the 0.1 ms step and ẑ is
  kept in [-1, 1]: standing still, (8c) integrates v̂ with no decay and tiny velocity
  errors would walk ẑ (and the friction force F·ẑ) without bound.
* ŷ is kept within the end stops [0, stroke], v̂ into a stop zeroed there (the plant's
  inelastic stop, ``ecu.kernels.end_stop``): held against the stroke's end by ~2 kN of
  air, (8b) without the stop took v̂ to ~F/l_v ≈ 0.1 m/s and ŷ ~v̂/l_y ≈ 10 mm past the
  stroke, and the divergence check latched a fault with the clutch held open.
* D̂ is kept in [d_min, d_max] and each θ̂_i in ``theta_bounds`` (projection), so the
  estimates stay physical and cannot walk off under noise that opens the gate.
* Time is the receive time of each sample, in whole integration ticks: the state is
  integrated over the real time between samples (a late or lost sample does not shift the
  observer's clock against the actuator's), and the velocity filter takes the number of
  sample periods between samples from the alive counter.
* u(t - τ): the command the ECU sent, delayed by the valve delay plus the bus latency
  (``transport_delay_s``) through the same ``ValveDelayLine`` the plant uses.
"""

from __future__ import annotations

import numpy as np

from ecu import kernels as k
from ecu.params import ParameterSet
from ecu.physics import ActuatorPhysics
from ecu.valves import ValveDelayLine

#: a position this close to 0 [m] is on the lower stop, where the observer starts vented
ON_STOP_M = 1e-4


class AlphaBetaFilter:
    """Position / velocity from position samples every T seconds (steady-state Kalman form).

    x⁻ = x + T·v;  r = y - x⁻;  x = x⁻ + α·r;  v = v + (β/T)·r.
    A ramp is tracked without lag. The velocity noise is σ_v = σ_y/T·sqrt(2β²/(α(4 - 2α - β))):
    with the defaults α = 0.8, β = 0.5, 0.57·σ_y/T ≈ 0.75 mm/s, settling within ~3 samples
    after a valve pulse (α = 0.5, β = 0.167 is quieter, 0.12·σ_y/T, but lags a pulse's
    acceleration by ~10 samples, and the closed loop then misses the 0.1 s requirement on
    some steps).
    """

    def __init__(self, alpha: float, beta: float, period_s: float, y0: float = 0.0,
                 state: np.ndarray | None = None) -> None:
        self.alpha = alpha
        self.beta_over_t = beta / period_s
        self.period_s = period_s
        #: [position, velocity]; a view into the observer's scalar state when it owns one
        self.state = np.zeros(2) if state is None else state
        self.reset(y0)

    @property
    def position(self) -> float:
        """The filtered position [m]."""
        return float(self.state[0])

    @property
    def velocity(self) -> float:
        """The velocity estimate [m/s]."""
        return float(self.state[1])

    def reset(self, y0: float) -> None:
        self.state[0] = y0
        self.state[1] = 0.0

    def update(self, y: float, slots: int = 1) -> float:
        """Take one sample [m], ``slots`` sample periods after the previous one (more than 1
        after lost samples); return the velocity estimate [m/s] (``ecu.kernels``)."""
        return float(k.alpha_beta_update(self.state, self.alpha, self.beta_over_t,
                                         self.period_s, y, slots))


class ObserverState:
    """The observer's estimates, SI units: named views of the kernel's arrays
    x = [ŷ, v̂, ẑ, m̂_A, m̂_B, D̂] and θ̂."""

    def __init__(self, y_m: float, v_m_s: float, z: float, m_a_kg: float, m_b_kg: float,
                 theta: list[float] | tuple[float, ...], d_n_s_per_m: float) -> None:
        self.x = np.array([y_m, v_m_s, z, m_a_kg, m_b_kg, d_n_s_per_m], dtype=float)
        self.theta = np.array(theta, dtype=float)

    @property
    def y_m(self) -> float:
        return float(self.x[0])

    @y_m.setter
    def y_m(self, v: float) -> None:
        self.x[0] = v

    @property
    def v_m_s(self) -> float:
        return float(self.x[1])

    @v_m_s.setter
    def v_m_s(self, v: float) -> None:
        self.x[1] = v

    @property
    def z(self) -> float:
        return float(self.x[2])

    @z.setter
    def z(self, v: float) -> None:
        self.x[2] = v

    @property
    def m_a_kg(self) -> float:
        return float(self.x[3])

    @m_a_kg.setter
    def m_a_kg(self, v: float) -> None:
        self.x[3] = v

    @property
    def m_b_kg(self) -> float:
        return float(self.x[4])

    @m_b_kg.setter
    def m_b_kg(self, v: float) -> None:
        self.x[4] = v

    @property
    def d_n_s_per_m(self) -> float:
        return float(self.x[5])

    @d_n_s_per_m.setter
    def d_n_s_per_m(self, v: float) -> None:
        self.x[5] = v


class AdaptiveObserver:
    """Eq. (8)-(10): one call of ``update`` integrates one sample interval at 0.1 ms
    (``ecu.kernels.observer_update``; the loop is ``ecu.kernels.observer_steps``)."""

    def __init__(self, params: ParameterSet, y0_m: float = 0.0,
                 theta0: tuple[float, ...] | None = None, d0: float | None = None) -> None:
        self.params = params
        o = params.observer
        a = params.actuator
        self.o = o
        self.physics = ActuatorPhysics(a, params.load)
        self.dt = params.simulation.integration_step_s
        self.sample_ticks = round(params.sensor.sample_period_s / self.dt)
        self.valves = ValveDelayLine(
            round((a.supply_delay_s + o.transport_delay_s) / self.dt),
            round((a.exhaust_delay_s + o.transport_delay_s) / self.dt),
        )
        #: the scalar state (layout ``ecu.kernels.S_*``): y, ẏ, adapting, tick, filter
        self.scalars = np.zeros(k.N_OBSERVER_SCALARS)
        self.velocity_filter = AlphaBetaFilter(
            o.velocity_filter_alpha, o.velocity_filter_beta, params.sensor.sample_period_s, y0_m,
            state=self.scalars[k.S_FILTER_POSITION:k.S_FILTER_VELOCITY + 1])
        cfg = np.zeros(k.N_OBSERVER_SETTINGS)
        cfg[k.CFG_ALPHA] = self.velocity_filter.alpha
        cfg[k.CFG_BETA_OVER_T] = self.velocity_filter.beta_over_t
        cfg[k.CFG_PERIOD] = params.sensor.sample_period_s
        cfg[k.CFG_MIN_SPEED] = o.adaptation_min_speed_m_s
        cfg[k.CFG_AREA_LO], cfg[k.CFG_AREA_HI] = o.gamma_area_m
        cfg[k.CFG_SAMPLE_TICKS], cfg[k.CFG_DT] = self.sample_ticks, self.dt
        self.settings = cfg
        gains = np.zeros(k.N_GAINS)
        gains[k.L_Y], gains[k.L_V], gains[k.L_M] = o.l_y_per_s, o.l_v_n_s_per_m, o.l_m_kg_m2
        gains[k.GAMMA_D], gains[k.D_MIN], gains[k.D_MAX] = (
            o.gamma_d, o.d_min_n_s_per_m, o.d_max_n_s_per_m)
        gains[k.GAMMA_THETA] = o.gamma_theta
        gains[k.THETA_MIN], gains[k.THETA_MAX] = o.theta_bounds
        self.gains = gains
        self.gains_area = gains.copy()
        self.gains_area[k.GAMMA_THETA] = o.gamma_theta * o.gamma_theta_area_factor
        self.phi = np.zeros(self.physics.load.size)
        self.y_measured_m = y0_m
        theta = list(o.theta0 if theta0 is None else theta0)
        self.state = self.initial_state(y0_m, theta, o.d0_n_s_per_m if d0 is None else d0)

    # named views of the scalar state the compiled update writes
    @property
    def y_measured_m(self) -> float:
        """The last position sample [m]."""
        return float(self.scalars[k.S_Y_MEASURED])

    @y_measured_m.setter
    def y_measured_m(self, value: float) -> None:
        self.scalars[k.S_Y_MEASURED] = value

    @property
    def ydot_m_s(self) -> float:
        """ẏ, the filtered velocity of the position samples [m/s]."""
        return float(self.scalars[k.S_YDOT])

    @ydot_m_s.setter
    def ydot_m_s(self, value: float) -> None:
        self.scalars[k.S_YDOT] = value

    @property
    def adapting(self) -> bool:
        """The adaptation (9)-(10) ran in the last update (|ẏ| above its gate)."""
        return bool(self.scalars[k.S_ADAPTING])

    @property
    def tick(self) -> int:
        """The integration tick the state stands at."""
        return int(self.scalars[k.S_TICK])

    @tick.setter
    def tick(self, value: int) -> None:
        self.scalars[k.S_TICK] = value

    def initial_state(self, y_m: float, theta: list[float], d: float) -> ObserverState:
        """At rest at the measured position, p̂_B = P_0, p̂_A holding the estimated load;
        on the lower stop (y within ``ON_STOP_M`` of 0) p̂_A = P_0, vented: the stop
        carries the load there, so chamber A may hold anything from ambient to the
        holding pressure, and a truck at key-on has it vented."""
        ph = self.physics
        p_a = (ph.p.ambient_pressure_pa if y_m <= ON_STOP_M
               else max(ph.holding_pressure_a(y_m, tuple(theta)), ph.p.ambient_pressure_pa))
        return ObserverState(
            y_m=y_m, v_m_s=0.0, z=0.0, m_a_kg=p_a * ph.volume_a(y_m) / ph.rt,
            m_b_kg=ph.p.ambient_pressure_pa * ph.volume_b(y_m) / ph.rt,
            theta=theta, d_n_s_per_m=d,
        )

    # -------------------------------------------------------------- inputs
    def command(self, tick: int, supply: bool, exhaust: bool) -> None:
        """Record the valve command the ECU sent at integration tick ``tick``."""
        self.valves.command(tick, supply, exhaust)

    def reset(self, y_m: float, tick: int, theta: list[float], d: float) -> None:
        """Start afresh at rest at ``y_m`` at integration tick ``tick``."""
        if len(theta) != self.state.theta.size:
            raise ValueError(f"observer reset: {len(theta)} θ values for a load basis of "
                             f"{self.state.theta.size} terms")
        fresh = self.initial_state(y_m, theta, d)
        self.state.x[:] = fresh.x  # in place: the arrays may be part of a packed workspace
        self.state.theta[:] = fresh.theta
        self.velocity_filter.reset(y_m)
        self.y_measured_m = y_m
        self.ydot_m_s = 0.0
        self.tick = tick

    def update(self, y_measured_m: float, tick: int, slots: int = 1) -> None:
        """Take the position sample received at integration tick ``tick`` (``slots`` sample
        periods after the previous one) and integrate from where the state stands to one
        sample period after ``tick``, y held: over the real time between samples, so a late
        or lost sample is integrated over, an early one shortens the step."""
        q = self.valves.queue
        b = self.physics.load.kernel_basis
        k.observer_update(self.state.x, self.state.theta, self.scalars, self.settings,
                          self.physics.constants, self.gains, self.gains_area, b.kinds,
                          b.gains, b.rates, self.phi, q.due, q.value, q.state,
                          y_measured_m, tick, slots)

    # -------------------------------------------------------------- outputs
    @property
    def p_a_pa(self) -> float:
        """p̂_A = m̂_A·R·T0/V_A(y) [Pa]."""
        return float(k.pressure_a(self.state.x, self.physics.constants, self.y_measured_m))

    @property
    def p_b_pa(self) -> float:
        """p̂_B = m̂_B·R·T0/V_B(y) [Pa]."""
        return float(k.pressure_b(self.state.x, self.physics.constants, self.y_measured_m))

    @property
    def x3_j(self) -> float:
        """Accumulated air x3 = p̂_A·V_A = m̂_A·R·T0 [J] (eq. 7)."""
        return self.state.m_a_kg * self.physics.rt

    def load_and_friction_force_n(self, y_m: float) -> float:
        """Estimated load + damping + friction force φ(y)ᵀθ̂ + D̂·v̂ + F·ẑ [N]."""
        b = self.physics.load.kernel_basis
        return float(k.load_and_friction(b.kinds, b.gains, b.rates, self.state.theta,
                                         self.state.x, y_m,
                                         self.params.actuator.coulomb_friction_n))

    def committed_air_j(self, tick: int, horizon_ticks: int) -> float:
        """Air [J of x3] the commands already sent will move into chamber A over
        [tick, tick + horizon): R·T0·Σ w_v(p̂_A, u(t - τ))·h at the present p̂_A
        (``ecu.kernels.committed_air``)."""
        q = self.valves.queue
        return float(k.committed_air(self.p_a_pa, self.physics.constants, q.due, q.value,
                                     q.state, tick, horizon_ticks, self.dt))
