name: repeat-counter
description: "ClutchPosition frames repeat their alive counter for 20 ms (a stuck sender): every one is dropped as stale, the watchdog closes the valves."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.02, kind: repeat_counter, message: ClutchPosition}
expect:
  - {t_s: 0.3, within_s: 0.015, fault: POSITION_E2E}
  - {t_s: 0.3, within_s: 0.005, valves: closed}
  - {t_s: 0.3, within_s: 0.015, fault: POSITION_TIMEOUT}
  - {from_s: 0.3, to_s: 0.6, position_mm: [4.2, 4.8]}
