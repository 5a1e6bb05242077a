name: stall-ecu
description: "The ECU process processes nothing for 20 ms (descheduled): its last command is cut off by the actuator's command timeout after 3 ms; the ECU resumes with the waiting frames."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.12, duration_s: 0.02, kind: stall, node: ecu}
expect:
  - {from_s: 0.3, to_s: 0.6, position_mm: [4.0, 5.0]}  # the relaxed band of the step from 0 mm
