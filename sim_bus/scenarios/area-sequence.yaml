# Fine positioning in the 3-6 mm engage/disengage area, as a launch and a slow clutch
# modulation ask for it: to the touch point, then small and large steps up and down inside
# the area, with the strict requirement (0.1 s, 0.2 mm) on every step from 3.5 mm on.
# Observer started from the perturbed estimates of the paper's Fig. 5-6.
name: area-sequence
description: steps of 0.3-3 mm up and down inside the 3-6 mm area, perturbed observer start
duration_s: 2.6
seed: 1
reference:
  - {t_s: 0.0, position_mm: 0.0}
  - {t_s: 0.1, position_mm: 3.5}
  - {t_s: 0.5, position_mm: 5.8}
  - {t_s: 0.8, position_mm: 5.5}
  - {t_s: 1.1, position_mm: 3.2}
  - {t_s: 1.4, position_mm: 4.0}
  - {t_s: 1.7, position_mm: 4.3}
  - {t_s: 2.0, position_mm: 6.0}
  - {t_s: 2.3, position_mm: 3.0}
observer_initial: {theta: [5.0, 9.0], D: 4500.0}
