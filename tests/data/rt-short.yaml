# A short sequence for the real-time process tests: into the area, a strict step inside it,
# and back to engaged.
name: rt-short
duration_s: 1.3
seed: 4
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.05, position_mm: 5.0}
  - {t_s: 0.45, position_mm: 3.5}
  - {t_s: 0.85, position_mm: 0.0}
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
