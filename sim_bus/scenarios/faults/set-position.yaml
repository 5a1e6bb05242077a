name: set-position
description: "A CRC-valid ClutchPosition of 20 mm for 50 ms (a sensor fault behind a healthy E2E layer): rejected as implausible, valves closed, Mode Fault; control resumes with plausible samples."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.05, kind: set, message: ClutchPosition, signal: PistonPosition, value: 20.0}
expect:
  - {t_s: 0.3, within_s: 0.002, valves: closed}
  - {from_s: 0.3015, to_s: 0.35, valves: closed}
  - {t_s: 0.3, within_s: 0.015, fault: IMPLAUSIBLE_POSITION}
  - {t_s: 0.3, within_s: 0.015, mode: Fault}
  - {from_s: 0.3, to_s: 0.6, position_mm: [4.2, 4.8]}
