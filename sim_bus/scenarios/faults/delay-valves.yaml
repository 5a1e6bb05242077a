name: delay-valves
description: "ValveCommand frames reach the actuator 2 ms late for 50 ms (a congested bus) during a step: the step still settles and the clutch does not overshoot the band by much."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.6, duration_s: 0.05, kind: delay, message: ValveCommand, delay_s: 0.002}
expect:
  - {from_s: 0.6, to_s: 1.0, position_mm: [3.0, 4.8]}
  - {from_s: 0.75, to_s: 1.0, position_mm: [3.3, 3.7]}
