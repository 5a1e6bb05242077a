# Electropneumatic clutch actuator: the default parameter set.
# Sources: [K] Kluever, Dynamic Systems (2015),
# problems 4.20/6.28; [P] the paper; [D] derived; [G] engineering guess, tunable.
# Every key carries its unit in its name. Pressures are absolute.

actuator:
  mass_kg: 10.0                        # [K] piston + rod + reflected release mass
  area_a_m2: 0.0123                    # [K] chamber A, about 125 mm bore
  area_b_m2: 0.0115                    # [K] chamber B (rod side); A_0 = A_A - A_B
  volume_a0_m3: 1.48e-4                # [K] chamber A at y = 0
  volume_b0_m3: 3.175e-4               # [G] A_B * stroke + 3e-5, so V_B > 0 over the stroke
  stroke_m: 0.025                      # [G] end stops at 0 and 25 mm
  damping_n_s_per_m: 2000.0            # [K] true D
  coulomb_friction_n: 100.0            # [G]
  presliding_stiffness_n_per_m: 5.0e6  # [G] F/K_z = 20 um pre-sliding deflection
  supply_pressure_pa: 9.5e5            # [K] about 8.5 bar gauge
  ambient_pressure_pa: 1.013e5         # [K]
  temperature_k: 293.0                 # [K]
  gas_constant_j_per_kg_k: 287.0       # [K]
  heat_capacity_ratio: 1.4             # air, for the orifice flow
  supply_valve_cda_m2: 5.6e-6          # [K] 0.8 * 7e-6
  exhaust_valve_cda_m2: 5.6e-6         # [K] 0.8 * 7e-6
  vent_cda_m2: 2.4e-6                  # [G] 0.8 * 3e-6, chamber B vent, both ways
  supply_delay_s: 0.002                # [P] average solenoid response
  exhaust_delay_s: 0.0035              # [P]
  command_timeout_s: 0.003             # [G] the actuator's own watchdog: no valid ValveCommand
                                       # for this long closes both valves

# Clutch load F(y) = phi(y)^T theta [N], pushing towards y = 0 (engaged).
# phi = [1000 (1 - exp(-500 y)), -4000 y] with theta* = [4, 5] reproduces Kluever's
# F_L(y) = 4000 (1 - exp(-500 y)) - 20000 y [G basis, K curve].
load:
  basis:
    - {kind: saturating_exp, gain_n: 1000.0, rate_per_m: 500.0}
    - {kind: linear, gain_n_per_m: -4000.0}
  theta: [4.0, 5.0]

sensor:
  position_noise_variance_m2: 1.7e-12  # [P] sigma ~ 1.3 um
  pressure_noise_variance_pa2: 10.0    # [P] read as a variance, sigma ~ 3.2 Pa
  sample_period_s: 0.001               # [P] 1 ms sample-and-hold

simulation:
  integration_step_s: 1.0e-4           # [P] explicit Euler, 0.1 ms

# The ECU's adaptive observer, eq. (8)-(10). Gains l_y, Gamma, gamma_D from the paper.
# l_v is 10x the paper's 2000: with l_v/M = 2000 1/s the velocity estimate follows the
# measured velocity within ~0.5 ms whatever the model gets wrong. With the paper's gain it
# lagged ~5 ms behind an actuator whose friction sticks and slips and whose air is not
# isothermal: a quarter of the closed chamber's ~28 ms period, so the controller's damping
# term acted a quarter period late and fed a limit cycle (0.5 mm around the target).
# l_m (the paper gives none): a chamber-A mass error is removed at
# lambda ~ l_m A_A R T0 / (V_A^2 l_v) ~ 5 1/s. The air estimate rests on the integrated
# valve flow, not on the force balance that friction and load errors corrupt (10x this l_m
# failed 29 of 540 steps against the plant effects, this one 5).
observer:
  l_y_per_s: 10.0
  l_v_n_s_per_m: 20000.0
  l_m_kg_m2: 4.0e-6
  gamma_theta: 0.1
  gamma_theta_area_factor: 30.0        # Gamma 30x in the 3-6 mm area
  gamma_area_m: [0.003, 0.006]
  gamma_d: 1.0e+6
  adaptation_min_speed_m_s: 0.003      # 4x the filtered-velocity noise (0.75 mm/s)
  theta0: [3.0, 6.0]                   # nominal initial estimates [P]
  d0_n_s_per_m: 2500.0
  d_min_n_s_per_m: 100.0               # projection: D estimate kept physical
  d_max_n_s_per_m: 8000.0
  velocity_filter_alpha: 0.8           # alpha-beta filter: settles in ~3 samples after a
  velocity_filter_beta: 0.5            # valve pulse; velocity noise ~0.57 sigma_y / T
  transport_delay_s: 0.0005            # position frame + valve frame on the bus, rounded up
  theta_bounds: [-20.0, 20.0]          # projection of each theta estimate (the DBC's range)

# The dual-mode switched controller, eq. (11)-(14). Choices and reasons in ecu/controller.py.
controller:
  stiffness_ratio: 2.0                 # k from D k + M k^2 = ratio x the actuator's own
                                       # stiffness at the target (3.5e5 - 7e5 N/m)
  lambda2: 1.0
  alpha2_j_kg: 0.0                     # w2 surface = x3 -> x3*: the final air in one shot
  omega1_position_m: 0.003             # Omega1: within 3 mm of the target ...
  # ... and slower than 0.2 m/s. A lightly damped heavy actuator (D 1000 N s/m, 13 kg,
  # adiabatic air) rings at ~40 Hz: swinging through the target at 0.1-0.2 m/s took the loop
  # to w2 (x3 -> x3*, no velocity term), which let it swing +-0.8 mm for 50-100 ms. w1's
  # backstepping damps it. (0.1 m/s before; 0.2 and 0.3 gave the same: the fleet-edge
  # trucks of an independent probe failed 36 of its 309 steps instead of 64.)
  omega1_velocity_m_s: 0.2
  pulse_deadband_fraction: 0.5         # |xi3| < half a 1 ms pulse of air counts as 0
  hold_enter_m: 0.0001                 # valves closed within 0.1 mm, at rest
  hold_exit_m: 0.00016                 # control resumes beyond 0.16 mm (the band is 0.2)
  rest_speed_m_s: 0.002
  # Not going to reach the band with xi3 ~ 0 (a wrong load or air model, friction): one
  # 1 ms pulse towards the target per interval, once the last pulse has acted (valve delay
  # up to 4 ms + opening lag; the piston answers within ~1/omega ~ 5 ms). 9 ms before;
  # 7 ms: 200 runs of the default fleet failed 3 strict steps instead of 4, and no step of
  # tests/test_robustness.py (9 ms: one, 116 ms). (Those were called 8 and 6 ms: until
  # 2026-12-14 a pulse came one sample after the interval.)
  nudge_interval_s: 0.007
  # At rest outside the band (a stick-slip seal holding the piston): nudges as often as this
  # rate of air force allows, the last in flight or not; each loads the seal until it lets
  # go (60-400 N). An exhaust pulse is 15-30 N: one per 2-4 ms; a supply pulse 60-70 N in
  # the area: one per action, as when moving (40-45 N at 12-15 mm: one per 5-6 ms).
  # (A fixed 3 ms for both broke the all-effects test: a 60 N supply pulse in flight as
  # the seal lets go carries the piston through the band.)
  stuck_load_rate_n_per_s: 8000.0
  # A piston that moves towards the target but after 100 ms at its speed would still
  # be more than 1.5 mm short (3 mm outside Omega1) gets a pulse every sample (a spring
  # estimate far too low left it creeping at 6-15 mm/s, 393 ms to a 5.72 mm target;
  # 266 ms with this). 50 ms, or pulses down to the band, overshot on worn trucks.
  creep_horizon_s: 0.1
  # A limit cycle around the target lowers its own gain: every supply <-> exhaust reversal
  # since the last new target (half a period of a cycle, ~12-15 ms), k x 0.5.
  # With 6 (an earlier value) a cycle lost a third of the 100 ms budget before the first
  # detuning: against stick-slip friction with adiabatic air 12 of 360 steps failed, with 2
  # none. With 2 (until 2026-12-15) a hot, heavy truck with adiabatic air (see
  # omega1_velocity_m_s) still swung for 4-8 reversals: the probe's fleet-edge trucks failed
  # 36 of 309 steps with 2, 22 with 1. x 0.7 before 0.5: hot
  # trucks (D 1000-1800 N s/m, hot polytropic air) swung +-0.4 mm for 100 ms and more.
  detune_reversals: 1
  detune_factor: 0.5
  # Push away from the target only when the piston would coast past it within this time
  # (~2/omega of the closed chamber).
  anticipation_s: 0.01
  # Outside the engage/disengage area the requirement is relaxed (0.5 mm) and the load curve
  # is flat: one 1 ms pulse moves the piston ~0.2 mm at 12 mm, as much as the fine band, and
  # the valves would chatter. There the hold band is wider.
  precise_area_m: [0.003, 0.006]
  relaxed_hold_enter_m: 0.00025
  relaxed_hold_exit_m: 0.0004
  # After a long stroke chamber B, compressed by it, relaxes through its small vent for a
  # few hundred ms (A_B ~ A_A: 10 kPa is ~115 N); with the valves closed in HOLD the piston
  # then slid past the band and stuck there against a worn seal. In HOLD (targets outside
  # the area, off the 0 mm stop) pulses keep A_A p_A - A_B p_B as it was on entering HOLD.
  # Campaign of 1000 runs (seed 1, default fleet): relaxed steps failed 156 -> 78, strict
  # 19 -> 18; long rising strokes that failed 84 -> 8.
  hold_tracks_back_pressure: true

# The ECU's fault detection and reactions (ecu/safety.py). Every key has this default.
safety:
  watchdog_s: 0.003                    # no accepted position sample for 3 ms: valves closed
  request_timeout_s: 0.1               # no accepted PositionRequest for 100 ms: REQUEST_TIMEOUT
  request_timeout_action: close        # close (valves closed, disarmed) or keep (last target)
  position_margin_m: 0.0005            # a sample more than 0.5 mm beyond the stroke: implausible
  max_position_rate_m_s: 0.5           # 0.5 mm per 1 ms sample: twice the fastest piston
                                       # (0.24 m/s over 200 trucks of the default fleet;
                                       # 1.0 let a 1.08 mm spike latch NOT_FOLLOWING)
  position_jump_margin_m: 0.0002       # noise allowance on top (150 sigma of the sensor)
  max_position_jump_m: 0.003           # after a long gap, no jump above 3 mm is accepted ...
  position_resync_s: 0.1               # ... until the samples keep steady elsewhere for 100 ms:
                                       # then they are the reference (latched, disarmed)
  pressure_expiry_samples: 2           # a pressure reading is used for two sample periods
  pressure_min_pa: 5.0e4               # plausible absolute chamber pressure
  pressure_max_pa: 1.2e6              # chamber A cannot hold more than the supply (9.5e5);
                                       # 1.5e6 was above what PressureA carries (1310.7 kPa)
  max_estimated_speed_m_s: 5.0         # beyond these an estimate has diverged
  max_estimated_pressure_pa: 3.0e6
  estimate_margin_m: 0.005
  max_position_error_m: 0.005          # y_hat 5 mm from the measured position: diverged
                                       # (a stroke against a wrong model lags ~3 mm)
  not_following_settle_s: 0.05         # a valve off 50 ms after its delay: its air has settled ...
  not_following_speed_m_s: 0.02        # ... rising (supply off) or falling (exhaust off) faster
                                       # than 20 mm/s ...
  not_following_travel_m: 0.001        # ... and over 1 mm: NOT_FOLLOWING (a stick-slip jump
                                       # is ~0.5 mm and stops)
  not_following_coast_speed_m_s: 0.05  # a rise chamber A's own air could carry is excused
                                       # only below 50 mm/s (a coast on it: 25-35 mm/s)
  air_leak_window_s: 0.2               # AIR_LEAK: at a hold (target standing 100 ms within
  air_leak_settle_s: 0.1               # 0.05 mm, piston not 1 mm above it nor lifted 1 mm
                                       # in the window, p_B^ within 5 kPa
  air_leak_target_tolerance_m: 5.0e-5  # of ambient) the supply opened in 25 % of the samples
  air_leak_band_m: 0.001               # of 200 ms, the exhaust never: air leaves chamber A
  air_leak_back_pressure_pa: 5000.0    # (an exhaust stuck open while the ECU holds: 35-67 %)
  air_leak_supply_fraction: 0.25
  no_response_band_m: 5.0e-5          # NO_RESPONSE: the reading stays within 0.05 mm of where
  no_response_force_n: 1200.0          # it settled while the estimated air force on the piston
  no_response_growth_m: 0.001          # changes 1.2 kN and |y_hat - y| grows 1 mm the same way:
  no_response_end_margin_m: 0.001      # the air did not move it (judged up to 1 mm short of
                                       # the stroke's end, whose stop takes up any air)
