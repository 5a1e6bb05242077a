# The paper's Fig. 7 comparison: the same Fig. 3 sequence and controller, fed by a measured
# chamber-A pressure (PressureSensor frame, noise variance 10 Pa^2) and the filtered velocity
# instead of the observer's estimates. With a pressure sensor there is no estimate to absorb
# a wrong load model, so the load parameters are the true ones (held fixed).
name: fig3-pressure-sensor
description: Fig. 3 sequence, controller fed by a pressure sensor and a filtered velocity (Fig. 7)
duration_s: 1.9
seed: 1
feedback: pressure_sensor
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 12.0}
  - {t_s: 0.6, position_mm: 6.0}
  - {t_s: 0.9, position_mm: 4.5}
  - {t_s: 1.2, position_mm: 3.0}
  - {t_s: 1.5, position_mm: 0.0}
observer_initial: {theta: [4.0, 5.0], D: 2000.0}
