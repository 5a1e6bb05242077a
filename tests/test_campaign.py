"""The robustness campaign: reproducible draws, every step judged, failures listed."""

from __future__ import annotations

import itertools

from sim_bus.campaign import draw_run, run_campaign


def test_draws_are_reproducible_and_hold_longer_than_the_relaxed_settle_time() -> None:
    a, b = draw_run(7, None), draw_run(7, None)
    assert a == b and a != draw_run(8, None)
    times = [p.t_s for p in a.reference]
    holds = [t1 - t0 for t0, t1 in itertools.pairwise(times[1:])]
    assert min(holds) >= 0.4 and a.duration_s - times[-1] >= 0.4
    assert all(abs(t * 100 - round(t * 100)) < 1e-9 for t in times)  # the 10 ms request grid


def test_the_ecu_keeps_the_nominal_file_unless_calibrated() -> None:
    drawn = next(draw_run(s, None) for s in range(20) if draw_run(s, None).plant)
    assert drawn.plant and drawn.ecu == {}  # an honest campaign: the plant differs, the ECU not
    calibrated = draw_run(drawn.seed, None, calibrated=True)
    assert calibrated.ecu == calibrated.plant == drawn.plant


def test_a_small_campaign_judges_every_step_and_lists_what_failed() -> None:
    c = run_campaign(runs=2, seed=11, jobs=1, params_file=None)
    assert c["steps"] == 2 * 8 and not c["errors"]  # the resting start is not counted
    assert c["failed"] == len(c["failures"])
    assert c["strict_steps"] >= 1
    for f in c["failures"]:
        assert not f["passed"] and f["seed"] in (11, 12)
    again = run_campaign(runs=1, seed=12, jobs=1, params_file=None)
    assert [s for s in c["failures"] if s["seed"] == 12] == again["failures"]
