name: stuck-supply
description: "The supply valve sticks open for 0.4 s while the ECU holds 4.5 mm: the piston rises with the supply commanded closed, the ECU reports NOT_FOLLOWING and closes the valves. (A stuck-open supply drives the piston to its end stop whatever the ECU does.)"
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.4, kind: stuck_valve, valve: supply, state: open}
expect:
  - {t_s: 0.3, within_s: 0.1, fault: NOT_FOLLOWING}
  - {t_s: 0.3, within_s: 0.1, mode: Fault}
