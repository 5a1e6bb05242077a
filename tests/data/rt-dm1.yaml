name: rt-dm1
description: "Position frames lost for 20 ms while holding 4.5 mm, then 3 s of normal running: the ECU's DM1 carries the position timeout (SPN 520192, FMI 9) at once, and is empty again a second after the samples return."
duration_s: 3.5
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
faults:
  - {t_s: 0.5, duration_s: 0.02, kind: drop, message: ClutchPosition}
expect:
  - {t_s: 0.5, within_s: 0.015, fault: POSITION_TIMEOUT}
