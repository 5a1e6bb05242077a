name: corrupt-request
description: "PositionRequest frames with a wrong CRC for 150 ms: they are counted and never refresh the request timeout, so after 100 ms the valves close and the ECU disarms; the driver re-arms it once requests are good again."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
arm: rearm                 # the driver re-arms the ECU after the latched request timeout
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.15, kind: corrupt, message: PositionRequest}
expect:
  - {t_s: 0.3, within_s: 0.02, fault: REQUEST_E2E}
  - {t_s: 0.39, within_s: 0.03, fault: REQUEST_TIMEOUT}
  - {from_s: 0.42, to_s: 0.45, valves: closed}
  - {t_s: 0.45, within_s: 0.05, mode: Disarmed}
