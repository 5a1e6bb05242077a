# Electropneumatic clutch actuator: the default parameter set.
# Sources (see shared reference/parameters.md): [K] Kluever, Dynamic Systems (2015),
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
