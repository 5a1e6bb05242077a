# The default fleet of a robustness campaign (python -m sim_bus campaign): the trucks one
# nominal ECU parameter file must serve. Format: sim_bus/spread.py. Each run draws one class
# (in proportion to its weight), then `common`; every key is a parameter or an effect of the
# emulated actuator (ecu/data/actuator.yaml, ecu/params.py: PlantEffects). The ECU is told
# none of it (with --calibrated: the parameters, never the effects).
description: >
  a fleet of heavy trucks: new, worn, cold, hot and with a low air supply; every actuator's
  chamber air between isothermal and adiabatic, valves with lag and delay jitter, and some
  clutch springs that are not the design model's curve

classes:
  new:
    weight: 0.3
    description: fresh seals (little stick-slip), the nominal spring, a full tank
    draw:
      actuator.coulomb_friction_n: {uniform: [70.0, 110.0]}
      effects.friction.model: {choice: [presliding, stick_slip]}
      effects.friction.static_friction_n: {times: actuator.coulomb_friction_n, uniform: [1.1, 1.3]}
      actuator.damping_n_s_per_m: {uniform: [1500.0, 2500.0]}
      actuator.temperature_k: {uniform: [283.0, 303.0]}
      actuator.supply_pressure_pa: {uniform: [9.0e5, 10.0e5]}
  worn:
    weight: 0.25
    description: dry seals that stick and slip, dirty valves, a tired spring
    draw:
      actuator.coulomb_friction_n: {uniform: [110.0, 170.0]}
      effects.friction.model: stick_slip
      effects.friction.static_friction_n: {times: actuator.coulomb_friction_n, uniform: [1.3, 1.6]}
      effects.friction.stribeck_velocity_m_s: {uniform: [0.005, 0.02]}
      actuator.damping_n_s_per_m: {uniform: [1200.0, 2500.0]}
      actuator.supply_valve_cda_m2: {scale: [0.8, 0.95]}
      actuator.exhaust_valve_cda_m2: {scale: [0.8, 0.95]}
      actuator.temperature_k: {uniform: [283.0, 303.0]}
      actuator.supply_pressure_pa: {uniform: [8.5e5, 10.0e5]}
      # a worn diaphragm spring: a linear-segment curve 8-12 % below the design model's,
      # weaker still by up to 15 %
      effects.load.table:
        probability: 0.7
        scale: [0.85, 1.0]
        of: [[0.0, 0.0], [2.0, 2100.0], [4.0, 3000.0], [6.0, 3400.0], [8.0, 3500.0],
             [12.0, 3300.0], [25.0, 2600.0]]
  cold:
    weight: 0.15
    description: -25 to -5 C, stiff seals and grease
    draw:
      actuator.temperature_k: {uniform: [248.0, 268.0]}
      actuator.coulomb_friction_n: {uniform: [130.0, 190.0]}
      effects.friction.model: stick_slip
      effects.friction.static_friction_n: {times: actuator.coulomb_friction_n, uniform: [1.3, 1.7]}
      actuator.damping_n_s_per_m: {uniform: [2500.0, 4000.0]}
      actuator.supply_pressure_pa: {uniform: [8.5e5, 10.0e5]}
  hot:
    weight: 0.15
    description: 45 to 75 C next to the gearbox, thin grease
    draw:
      actuator.temperature_k: {uniform: [318.0, 348.0]}
      actuator.coulomb_friction_n: {uniform: [60.0, 100.0]}
      actuator.damping_n_s_per_m: {uniform: [1000.0, 1800.0]}
      actuator.supply_pressure_pa: {uniform: [8.5e5, 10.0e5]}
  low_supply:
    weight: 0.15
    description: a compressor that lags, a long supply line that sags while the valve is open
    draw:
      actuator.supply_pressure_pa: {uniform: [7.0e5, 8.0e5]}
      effects.supply.line_volume_m3: {uniform: [3.0e-4, 1.0e-3]}
      effects.supply.feed_cda_m2: {uniform: [0.6e-5, 1.2e-5]}
      actuator.coulomb_friction_n: {uniform: [80.0, 140.0]}

common:
  actuator.mass_kg: {uniform: [8.0, 13.0]}
  load.theta: {probability: 0.5, scale: [0.9, 1.1]}
  # each effect below is left out of some trucks, so that the campaign's table of causes
  # can compare trucks with and without it
  effects.air.polytropic_exponent: {probability: 0.8, uniform: [1.0, 1.4]}
  actuator.supply_delay_s: {choice: [0.0015, 0.002, 0.0025]}
  actuator.exhaust_delay_s: {choice: [0.003, 0.0035, 0.004]}
  effects.valves.supply_lag_s: {probability: 0.7, uniform: [0.0003, 0.0012]}
  effects.valves.exhaust_lag_s: {probability: 0.7, uniform: [0.0003, 0.0012]}
  effects.valves.delay_jitter_s: {choice: [0.0, 0.0001, 0.0002, 0.0003, 0.0004, 0.0005]}
  effects.sensor.resolution_m: {choice: [0.0, 6.1e-6]}   # 12 bits over 25 mm
  effects.sensor.drift_m_per_s: {probability: 0.5, uniform: [-5.0e-6, 5.0e-6]}
