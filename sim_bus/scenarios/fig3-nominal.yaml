# The paper's Fig. 3 gear shift, reconstructed from its plot: engaged, fast
# disengage, hold during the shift, to the touch point, through the slip band, engaged.
# Observer started from the paper's nominal estimates.
name: fig3-nominal
description: Fig. 3 gear-shift sequence, observer from nominal theta0 = [3, 6], D0 = 2500
duration_s: 1.9
seed: 1
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 12.0}
  - {t_s: 0.6, position_mm: 6.0}
  - {t_s: 0.9, position_mm: 4.5}
  - {t_s: 1.2, position_mm: 3.0}
  - {t_s: 1.5, position_mm: 0.0}
observer_initial: {theta: [3.0, 6.0], D: 2500.0}
