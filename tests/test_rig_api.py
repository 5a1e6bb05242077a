"""A test engineer's clutch sequences, written only against ``ClutchRig`` and the
``clutch_rig`` fixture of the plugin. The same tests run against the processes on a bus
when given ``--clutch-bus`` (``tests/test_processes.py`` starts the hub, a plant and an ECU
and runs this file so)."""

from __future__ import annotations

import pytest

from sim_bus.rig import ClutchRig

OBSERVER_PERTURBED = {"theta": [5.0, 9.0], "D": 4500.0}


def test_virtual_rig_arms_on_the_edge_and_meets_the_requirement_in_the_area() -> None:
    with ClutchRig.virtual(seed=1, observer_initial=OBSERVER_PERTURBED) as rig:
        rig.run_for(0.05)  # the driver's requests carry Enable = 0: Off, valves closed
        assert rig.valves() == (False, False) and rig.status()["Mode"] == 0
        assert not any(v["SupplyValve"] or v["ExhaustValve"] for _, v in rig.frames("ValveCommand"))
        t_armed = rig.arm()
        assert rig.status()["Mode"] in (1, 2, 3) and t_armed < 0.1
        rig.request(4.5)
        rig.run_for(0.4)
        first = rig.settle_time(band_mm=0.5)
        assert first is not None and first < 0.3  # a relaxed step from 0 into the area
        for target in (6.0, 3.0, 5.0):  # strict steps inside the 3-6 mm area
            rig.request(target)
            rig.run_for(0.3)
            settle = rig.settle_time(band_mm=0.2)
            assert settle is not None and settle < 0.1, (target, settle)
            assert abs(rig.position_mm() - target) < 0.2
        report = rig.report()
        assert [s["target_mm"] for s in report["steps"]][-3:] == [6.0, 3.0, 5.0]
        assert all(s["passed"] for s in report["steps"] if s["judged"]), report["steps"]


def test_an_enabled_first_request_of_a_fresh_rig_is_the_arming_edge() -> None:
    """The driver's first request carries Enable = 0 even when the test's first call is an
    enabled request (it takes effect from the next request), so the ECU sees the edge."""
    with ClutchRig.virtual(seed=2) as rig:
        t = rig.request(4.5)
        assert t == pytest.approx(rig.request_period_s)
        rig.run_for(0.3)
        assert rig.status()["Mode"] in (1, 2, 3), rig.status()
        assert abs(rig.position_mm() - 4.5) < 0.2
        enables = [int(v["Enable"]) for _, v in rig.frames("PositionRequest")]
        assert enables[0] == 0 and all(enables[1:])


@pytest.mark.clutch_rig(observer_initial=OBSERVER_PERTURBED)
def test_a_lost_position_closes_the_valves_and_reports_the_timeout(clutch_rig: ClutchRig) -> None:
    rig = clutch_rig
    rig.arm()
    rig.request(4.5)
    rig.run_for(0.3)
    rig.request(5.5)  # moving, so that a valve is open now and then
    rig.run_for(0.005)
    t = rig.now()
    rig.inject({"kind": "drop", "message": "ClutchPosition", "duration_s": 0.02})
    rig.run_for(0.015)
    after = [v for tv, v in rig.frames("ValveCommand") if tv > t + 0.005]
    assert after and not any(v["SupplyValve"] or v["ExhaustValve"] for v in after)
    assert rig.valves() == (False, False)
    status = rig.status()
    assert status is not None and status["Mode"] == 4 and status["FaultFlags"] & 1
    rig.run_for(0.3)  # the samples are back: control resumes, the fault is gone
    assert rig.status()["Mode"] in (1, 2, 3)
    assert abs(rig.position_mm() - 5.5) < 0.5


def test_bad_rig_input_is_an_error_naming_the_key() -> None:
    from ecu.params import ParameterError
    from sim_bus.rig import RigError

    with pytest.raises(ParameterError, match="observer_initial"):
        ClutchRig.virtual(observer_initial={"theta": [5.0]})
    with pytest.raises(ParameterError, match=r"plant: actuator\.mass_kg"):
        ClutchRig.virtual(plant={"actuator": {"mass_kg": "heavy"}})
    with ClutchRig.virtual(seed=2) as rig:
        with pytest.raises(RigError, match=r"TargetPosition carries 0\.\.25"):
            rig.request(30.0)
        with pytest.raises(ParameterError, match=r"fault\.message"):
            rig.inject({"kind": "drop", "message": "NoSuchMessage"})
        with pytest.raises(RigError, match=r"no message .Valve."):
            rig.frames("Valve")
        with pytest.raises(RigError, match=r"inject\('drop'\): a fault is a mapping"):
            rig.inject("drop")  # type: ignore[arg-type]
    # the rig's own keys are named, and a target is held to the strokes as in a scenario file
    with pytest.raises(ParameterError, match=r"initial_position_mm: 30.0 mm is beyond"):
        ClutchRig.virtual(initial_position_mm=30.0)
    with ClutchRig.virtual(seed=2, plant={"actuator": {"stroke_m": 0.010}}) as rig:
        with pytest.raises(RigError, match=r"request\(12.0\): the plant's stroke is 0\.\.10 mm"):
            rig.request(12.0)
        rig.request(9.5)


@pytest.mark.clutch_bus
def test_on_a_bus_the_rig_arms_steps_and_sees_the_safe_state(clutch_rig: ClutchRig) -> None:
    """The same sequence against processes: function and the safe state, not the timing
    (the requirement is judged in virtual time)."""
    rig = clutch_rig
    rig.arm(timeout_s=2.0)
    rig.request(4.5)
    rig.run_for(0.6)
    assert abs(rig.position_mm() - 4.5) < 0.5
    rig.inject({"kind": "silence", "node": "driver", "duration_s": 0.3})
    rig.run_for(0.25)  # no request for 100 ms: the ECU closes and disarms
    status = rig.status()
    assert status is not None and status["FaultFlags"] & 4  # REQUEST_TIMEOUT
    assert rig.valves() == (False, False)
    rig.run_for(0.1)
    rig.arm(timeout_s=2.0)  # and an edge re-arms it
    assert rig.report()["steps"]


def test_frames_seen_so_far_grow_by_the_new_ones_only() -> None:
    """frames() after more bus time is the earlier answer followed by the new frames, and
    equals decoding the recorded bus from scratch; status() and valves() are the last
    frames of their messages (the rig keeps its index as frames come, so polling it in a
    loop does not decode the whole run each time)."""
    with ClutchRig.virtual(seed=2) as rig:
        rig.arm()
        rig.request(5.0)
        rig.run_for(0.03)
        before = rig.frames("ValveCommand")
        rig.run_for(0.05)
        after = rig.frames("ValveCommand")
        assert len(after) > len(before) + 40 and after[:len(before)] == before
        codec = rig.contract["ValveCommand"]
        scratch = [(t, codec.decode(d)) for t, _, i, d in rig.sim.frames
                   if i == codec.frame_id]
        assert after == scratch
        assert rig.valves() == (bool(after[-1][1]["SupplyValve"]),
                                bool(after[-1][1]["ExhaustValve"]))
        status = rig.frames("ClutchECUStatus")[-1][1]
        assert rig.status() == status


def test_a_closed_rig_drives_nothing_but_its_record_stays_readable() -> None:
    """After its with-block a rig refuses run_for, request, arm and inject with an error
    saying it is closed (a test that kept using it would otherwise go on in silence), while
    what it recorded (frames, trace, report) can still be read."""
    from sim_bus.rig import RigError

    with ClutchRig.virtual(seed=3) as rig:
        rig.arm()
        rig.request(4.0)
        rig.run_for(0.05)
    t_closed = rig.now()
    for call in (lambda: rig.run_for(0.01), lambda: rig.request(5.0), lambda: rig.arm(),
                 lambda: rig.inject({"kind": "drop", "message": "ClutchPosition",
                                     "duration_s": 0.01})):
        with pytest.raises(RigError, match="the rig is closed"):
            call()
    assert rig.now() == t_closed
    assert rig.points[-1].position_mm == 4.0
    assert rig.frames("ValveCommand") and len(rig.trace["t_s"]) > 40
    assert rig.report()["steps"]


def test_a_report_that_judged_nothing_does_not_pass() -> None:
    """0.2 s into a 12 mm step the relaxed 0.3 s limit has not come: the step is not judged,
    and a report with nothing judged must not say PASSED (it did, though the piston might
    never have moved)."""
    from sim_bus.report import format_table

    with ClutchRig.virtual(seed=4) as rig:
        rig.arm()
        rig.request(12.0)
        rig.run_for(0.2)
        report = rig.report()
        assert report["judged"] == 0 and not report["passed"]
        assert "nothing was judged" in format_table(report)
        rig.run_for(0.2)  # past the limit: judged, and met
        later = rig.report()
        assert later["judged"] >= 1 and later["passed"], later["steps"]
