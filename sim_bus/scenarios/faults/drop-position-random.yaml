name: drop-position-random
description: "5 % of the ClutchPosition frames lost at random (seeded) for 0.4 s: the lost samples are counted and integrated over; the clutch holds and steps as required."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.4, kind: drop, message: ClutchPosition, probability: 0.05}
expect:
  - {from_s: 0.3, to_s: 0.6, position_mm: [4.0, 5.0]}  # the relaxed band of the step from 0 mm
  - {from_s: 0.7, to_s: 1.0, position_mm: [3.3, 3.7]}
