name: set-request-out-of-range
description: "A CRC-valid PositionRequest of 60 mm for 50 ms (beyond the DBC range and the stroke): rejected and flagged, the last valid target is held."
duration_s: 1.0
seed: 3
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 4.5}
  - {t_s: 0.6, position_mm: 3.5}
faults:
  - {t_s: 0.3, duration_s: 0.05, kind: set, message: PositionRequest, signal: TargetPosition, value: 60.0}
expect:
  - {t_s: 0.3, within_s: 0.02, fault: REQUEST_INVALID}
  - {from_s: 0.3, to_s: 0.6, position_mm: [4.2, 4.8]}
