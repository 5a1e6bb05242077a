name: freeze-position
description: "ClutchPosition stuck at its last value for 50 ms during a step: the ECU acts on what it sees, the actuator's own limits hold; once the sensor moves again the step settles."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.05, kind: freeze, message: ClutchPosition, signal: PistonPosition}
expect:
  - {from_s: 0.3, to_s: 0.6, position_mm: [4.2, 4.8]}
