name: silence-driver
description: "The transmission stops sending requests: after the 100 ms request timeout the valves close and stay closed, the ECU disarms and says why."
duration_s: 0.9
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, kind: silence, node: driver}
expect:
  - {t_s: 0.39, within_s: 0.03, fault: REQUEST_TIMEOUT}
  - {from_s: 0.42, to_s: 0.9, valves: closed}
  - {from_s: 0.41, to_s: 0.9, mode: Fault}
