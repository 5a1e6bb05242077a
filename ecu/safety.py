"""The ECU's fault flags and the plausibility checks of its inputs: pure, clock-free rules.

Each check takes values and times in and returns a verdict; ``ecu.node`` applies them to
every frame and tick and owns the reactions. Like a vehicle's safety module, every input is
checked for checksum and counter (``ecu.contract``), range and rate before it can move a
valve, and any failure drops "control allowed".

Fault flags (ClutchECUStatus.FaultFlags, 16 bits). A flag is set in a status frame while its
condition lasts, and a flag raised in between is carried by at least the next status frame.
*Latched* faults disarm the ECU: valves stay closed until a PositionRequest with Enable = 0
and then one with Enable = 1 arrive (a rising edge); their flags stay set until then.

======================  =====  ======================================================  =======
flag                    bit    condition                                               latched
======================  =====  ======================================================  =======
POSITION_TIMEOUT        0      no accepted position sample for ``watchdog_s``         no
POSITION_E2E            1      ClutchPosition with a bad CRC, length or counter        no
REQUEST_TIMEOUT         2      no accepted PositionRequest for ``request_timeout_s``   yes [1]
REQUEST_E2E             3      PositionRequest with a bad CRC, length or counter       no
IMPLAUSIBLE_POSITION    4      position outside the stroke or faster than possible     no [2]
SENSOR_STATUS           5      position sensor reports a status other than OK          no
ESTIMATE_DIVERGED       6      an estimate non-finite or beyond physical bounds        yes
INTERNAL                7      an exception inside the ECU                             yes
NOT_FOLLOWING           8      the piston rises with the supply off (beyond the reach  yes
                               of chamber A's air), or falls with the exhaust off
                               (after their delays and settling)
REQUEST_INVALID         9      a PositionRequest signal outside its range              no
PRESSURE_SENSOR         10     pressure reading bad, implausible or expired            no
TRANSMIT                11     a frame could not be sent (counted by the runner)       no
ADDRESS_LOST            12     the J1939 address was lost to a lower NAME: nothing     yes [3]
                               is transmitted any more (``ecu.j1939``)
AIR_LEAK                13     at a steady hold the ECU keeps adding air with the      no [4]
                               exhaust closed: air leaves chamber A (a stuck-open
                               exhaust valve, a leaking line or seal)
NO_RESPONSE             14     the reading stays put while the air the ECU moved       yes [5]
                               should have moved the piston (``ResponseMonitor``):
                               sensor stuck at a plausible value, piston jammed, a
                               valve that does not open
======================  =====  ======================================================  =======

[1] with ``request_timeout_action: close`` (the default); with ``keep`` the last target is
kept and the flag only reports.
[2] latched when the ECU re-synchronises to a new steady track (``position_resync_s``).
[3] for good: the node never transmits again; restart it with a free address.
[4] a warning (DTC, amber lamp): the ECU still holds the position, so control goes on.
[5] and an arming edge does not re-arm the ECU while every accepted reading since has stayed
within ``no_response_band_m`` of the one it was raised on (``ResponseMonitor``): the reading
must move first, or the ECU restart.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import Enum, IntFlag

import numpy as np

from ecu.params import SafetyParams
from ecu.physics import ActuatorPhysics


class Fault(IntFlag):
    POSITION_TIMEOUT = 1 << 0
    POSITION_E2E = 1 << 1
    REQUEST_TIMEOUT = 1 << 2
    REQUEST_E2E = 1 << 3
    IMPLAUSIBLE_POSITION = 1 << 4
    SENSOR_STATUS = 1 << 5
    ESTIMATE_DIVERGED = 1 << 6
    INTERNAL = 1 << 7
    NOT_FOLLOWING = 1 << 8
    REQUEST_INVALID = 1 << 9
    PRESSURE_SENSOR = 1 << 10
    TRANSMIT = 1 << 11
    ADDRESS_LOST = 1 << 12
    AIR_LEAK = 1 << 13
    NO_RESPONSE = 1 << 14


#: The faults the ECU latches (``EcuNode._latch``: disarmed until the next arming edge;
#: after NO_RESPONSE, the next one after the reading has moved).
#: IMPLAUSIBLE_POSITION and REQUEST_TIMEOUT are also raised without latching (a rejected
#: sample; a timeout with ``request_timeout_action: keep``).
LATCHING_FAULTS = (Fault.IMPLAUSIBLE_POSITION | Fault.ESTIMATE_DIVERGED | Fault.NOT_FOLLOWING
                   | Fault.REQUEST_TIMEOUT | Fault.ADDRESS_LOST | Fault.INTERNAL
                   | Fault.NO_RESPONSE)


def fault_names(flags: int | np.integer) -> list[str]:
    """The names of the set bits, lowest first (``flags`` a Python or numpy integer)."""
    bits = int(flags)
    return [f.name for f in Fault if bits & f and f.name]


def parse_fault(name: str) -> Fault:
    """A fault flag by name (``"POSITION_TIMEOUT"``); ValueError naming the known ones."""
    try:
        return Fault[name]
    except KeyError:
        known = ", ".join(f.name for f in Fault if f.name)
        raise ValueError(f"unknown fault {name!r} (known: {known})") from None


class Verdict(Enum):
    """What ``PositionPlausibility.check`` says of a sample."""

    ACCEPT = "accept"
    REJECT = "reject"
    RESYNC = "resync"  # implausible against the old reference, but a steady new track


@dataclass
class PositionPlausibility:
    """Range and rate of the position samples.

    A sample y is plausible when it lies in [-margin, stroke + margin] and within
    ``max_position_rate_m_s · n·T + position_jump_margin_m`` (capped at
    ``max_position_jump_m``) of the last accepted sample, n·T being the sample periods since
    then (lost and rejected samples included). The first sample, and the first after
    ``resync``, sets the reference. Rejected samples that keep to the rate limit among
    themselves for ``position_resync_s`` (the piston moved during a sensor fault or a gap
    and is now read steadily elsewhere) re-synchronise the reference: ``RESYNC``, which the
    node treats as a latched fault.
    """

    limits: SafetyParams
    stroke_m: float
    period_s: float
    reference_m: float | None = None
    slots_since_reference: int = 0
    why: str = ""
    _track_m: float | None = None
    _track_slots: int = 0

    def _allowed(self, slots: int) -> float:
        lim = self.limits
        return min(lim.max_position_rate_m_s * slots * self.period_s
                   + lim.position_jump_margin_m, lim.max_position_jump_m)

    def check(self, y_m: float, slots: int) -> Verdict:
        """The verdict on ``y_m`` (``why`` says what was wrong)."""
        lim = self.limits
        self.slots_since_reference += slots
        if not -lim.position_margin_m <= y_m <= self.stroke_m + lim.position_margin_m:
            self.why = f"{y_m * 1e3:.3f} mm is outside the stroke [0, {self.stroke_m * 1e3:g}] mm"
            self._track_m = None
            return Verdict.REJECT
        if self.reference_m is not None:
            jump = abs(y_m - self.reference_m)
            allowed = self._allowed(self.slots_since_reference)
            if jump > allowed:
                self.why = (f"{y_m * 1e3:.3f} mm jumps {jump * 1e3:.3f} mm from the last "
                            f"accepted sample ({allowed * 1e3:.3f} mm allowed)")
                steady = (self._track_m is not None
                          and abs(y_m - self._track_m) <= self._allowed(slots))
                self._track_slots = self._track_slots + slots if steady else slots
                self._track_m = y_m
                if self._track_slots * self.period_s < lim.position_resync_s:
                    return Verdict.REJECT
                self._accept(y_m)
                return Verdict.RESYNC
        self._accept(y_m)
        return Verdict.ACCEPT

    def _accept(self, y_m: float) -> None:
        self.reference_m = y_m
        self.slots_since_reference = 0
        self._track_m = None
        self._track_slots = 0

    def resync(self) -> None:
        self.reference_m = None
        self.slots_since_reference = 0
        self._track_m = None


@dataclass
class NotFollowingMonitor:
    """The piston must not move where no commanded air can push it.

    For each valve, ``*_off_since_s`` is when its last open command stopped acting (the
    command's time plus the longest valve delay and the bus latency). Once the supply has
    been off for ``not_following_settle_s`` longer, the piston must not rise faster than
    ``not_following_speed_m_s``; once the exhaust has, it must not fall faster. A speed
    beyond that on ``samples_needed`` consecutive samples, with the piston also
    ``not_following_travel_m`` beyond where it stood when that valve's air had settled (the
    lowest position since, for a rise; the highest, for a fall), means air is flowing that
    the ECU did not command (a valve stuck open, a burst line): the actuator is not
    following. The travel condition tells it from a stick-slip jump: a seal that sticks and
    slips releases the force difference between static and Coulomb friction, 2·(F_s -
    F_c)/k ≈ 0.5 mm at the closed chamber's stiffness k, and stops again; a stuck-open valve
    drives the piston to its end stop. The travel counts from the valve's settling, not from
    the start of a fast run: against an exhaust stuck open in the area the ECU's supply
    pulses slowed the fall below the speed limit now and then, and a 3 mm fall in runs of
    0.6 mm went unseen.

    A rise with the supply closed is not a fault while the air already in chamber A can
    push the piston there: after a long stroke chamber B, compressed by it, relaxes through
    its vent for a few hundred ms, and past ~9 mm the clutch spring's force falls with y
    (the nominal curve), so the closed chamber carries the piston on at 25-35 mm/s, to the
    stroke's end if the ECU does not stop it (until 2026-12-15, 44 of 280 runs of long
    strokes by 40 healthy trucks of the default fleet latched NOT_FOLLOWING). So a rise is
    flagged only once the piston stands ``not_following_travel_m`` beyond the reach of that
    air: where, even that far back, the air of chamber A, with chamber B vented to ambient
    (or lower, if p̂_B is), could not hold it against the load the observer estimated when
    the supply's air settled, with no friction (``ActuatorPhysics.rest_force_n`` ≤ 0).
    Against a stiff spring (the 3-6 mm area) that is ~0.5 mm above a hold; a supply stuck
    open pushes on from there. That air is m̂_A at the settling, less what left while the
    piston fell (faster than ``not_following_speed_m_s``): the least m̂_A of those samples.
    What the observer's l_m learns from a stuck valve cannot raise it; air the ECU's exhaust
    pulses are reckoned to let out while the piston does not fall is not taken off: on a
    truck that is not the design model that reckoning is the least certain part (worn
    trucks with a weak spring, past 20 mm: p̂_A 10-23 % above p_A, each short pulse's air
    overestimated, so m̂_A fell 12-15 % where p_A fell 12-16 % and chamber B relaxing
    carried the piston on; counting it, 4 of 960 long-stroke runs of 160 healthy trucks
    latched NOT_FOLLOWING, 2026-12-22). A fall shows its air left: a supply that sticks
    open during a fall from 21 mm turns the piston round below the air of the settling,
    and without the fall's air taken off it went on 3-4 mm further (an independent
    review: ESTIMATE_DIVERGED 131-181 ms after the stick instead of NOT_FOLLOWING at
    51-61 ms, 2 of 6 trucks). The
    excuse holds only below ``not_following_coast_speed_m_s`` (50 mm/s): after a long, fast
    stroke that air could carry the piston to the stroke's end, and a supply stuck open
    during the stroke (100-160 mm/s in the shipped stuck-supply scenario) went unflagged to
    the end stop without this bound (an independent review: 0 of 88 such runs at 21 mm
    flagged, all of them before the excuse). The bound holds for the filtered speed and for
    the mean speed over the last ``coast_window_s`` (20 ms) of positions: a seal letting go
    past a 23 mm target, chamber B venting behind the piston, jumps 0.4 mm at up to 54 mm/s
    and sticks again, a few samples over the bound, and is then judged by the air (which
    held it there); on the filtered speed alone 2 of 1440 healthy long-stroke runs of 240
    trucks latched, both 0 -> 23 mm (2026-12-22). A stuck supply's run passes both;
    positions with their times are not disturbed by lost frames (a run that restarted at
    each lost frame missed 8 of 16 supplies stuck at 21 mm with 30 % of the frames lost).

    A fall with the exhaust closed slower than ``not_following_coast_speed_m_s`` (filtered,
    and over the last ``coast_window_s``) is flagged only once the piston is also within
    ``not_following_travel_m`` above the ECU's target or below it (when it controls):
    higher up the fall is the one the ECU vented for. It closes the exhaust before a long
    release arrives (from the 25 mm stop towards 12 mm) and the closed chamber's piston
    falls on under the spring to the target; with pressure-sensor feedback the ECU closed
    it earlier, and 2 of 160 long-stroke runs of healthy trucks latched NOT_FOLLOWING at
    ~16.5 mm on the way, falling at 23 mm/s (2026-12-22). An exhaust stuck open during a
    release drops the piston faster (~90 mm/s): flagged on the way as before (without the
    speed bound, an independent review found it caught 150-170 ms later or not at all on
    2 of 14 trucks). At a hold the target is where the piston stood: as before.
    """

    limits: SafetyParams
    act_delay_s: float
    physics: ActuatorPhysics
    samples_needed: int = 3
    holdoff_samples: int = 10   # after the watchdog (3 samples missing), or a longer gap
    holdoff_per_lost: int = 2   # after a shorter gap: this many samples per sample missing
    supply_off_since_s: float | None = None
    exhaust_off_since_s: float | None = None
    count: int = 0
    holdoff: int = 0
    direction: int = 0
    lowest_m: float | None = None   # since the supply's air settled
    highest_m: float | None = None  # since the exhaust's air settled
    air_a_kg: float = 0.0           # m̂_A at the settling, less what left in falls
    theta_settled: np.ndarray | None = None  # θ̂ when the supply's air settled
    coast_window_s: float = 0.02    # the coast bound holds for the mean speed over this
    recent: deque[tuple[float, float]] = field(default_factory=deque)  # (t, y) of that span

    def gap(self, missing: int | None = None) -> None:
        """``missing`` samples were lost or rejected (None: none came for longer than the
        watchdog's time): the velocity filter needs a few samples to settle again, so the
        check waits ``holdoff_per_lost`` samples per missing one, at most
        ``holdoff_samples``; a wait under way is not cut short (a single lost frame soon
        after the watchdog's gap)."""
        self.count = 0
        wait = (self.holdoff_samples if missing is None
                else min(self.holdoff_samples, self.holdoff_per_lost * missing))
        self.holdoff = max(self.holdoff, wait)

    def commanded(self, t_s: float, supply: bool, exhaust: bool) -> None:
        off_at = t_s + self.act_delay_s
        if supply:
            self.supply_off_since_s = None
        elif self.supply_off_since_s is None:
            self.supply_off_since_s = off_at
        if exhaust:
            self.exhaust_off_since_s = None
        elif self.exhaust_off_since_s is None:
            self.exhaust_off_since_s = off_at

    def _settled(self, off_since_s: float | None, t_s: float) -> bool:
        return off_since_s is not None and t_s - off_since_s >= self.limits.not_following_settle_s

    def check(self, t_s: float, speed_m_s: float, position_m: float, air_a_kg: float,
              p_b_pa: float, theta: np.ndarray, target_m: float | None = None) -> bool:
        """True while the piston has not followed the commands: ``samples_needed``
        consecutive samples too fast, ``not_following_travel_m`` travelled since the valve's
        air settled, and, rising, that far beyond the reach of chamber A's air, falling,
        also within that far above the target or below it unless faster than the coast
        bound (measured position [m], filtered speed [m/s]; the
        observer's m̂_A [kg], p̂_B [Pa] and θ̂; the target [m] while the ECU controls,
        else None)."""
        supply_settled = self._settled(self.supply_off_since_s, t_s)
        exhaust_settled = self._settled(self.exhaust_off_since_s, t_s)
        if not supply_settled:
            self.lowest_m = self.theta_settled = None
        elif self.lowest_m is None:  # the supply's air has just settled
            self.lowest_m, self.air_a_kg, self.theta_settled = position_m, air_a_kg, theta.copy()
        else:
            self.lowest_m = min(self.lowest_m, position_m)
            if speed_m_s < -self.limits.not_following_speed_m_s:  # the venting took it down
                self.air_a_kg = min(self.air_a_kg, air_a_kg)
        self.highest_m = (None if not exhaust_settled else position_m if self.highest_m is None
                          else max(self.highest_m, position_m))
        recent = self.recent
        recent.append((t_s, position_m))
        while len(recent) > 1 and t_s - recent[1][0] >= self.coast_window_s - 1e-9:
            recent.popleft()  # keep one sample at least the window old
        if self.holdoff > 0:
            self.holdoff -= 1
            return False
        limit = self.limits.not_following_speed_m_s
        rising = speed_m_s > limit and supply_settled
        falling = speed_m_s < -limit and exhaust_settled
        if not (rising or falling):
            self.count = 0
            return False
        direction = 1 if rising else -1
        if direction != self.direction:
            self.count = 0
        self.direction = direction
        self.count += 1
        margin = self.limits.not_following_travel_m
        if rising:
            assert self.lowest_m is not None
            travel = position_m - self.lowest_m
        else:
            assert self.highest_m is not None
            travel = self.highest_m - position_m
        if self.count < self.samples_needed or travel < margin:
            return False
        coast_bound = self.limits.not_following_coast_speed_m_s
        t_then, y_then = recent[0]
        if (abs(speed_m_s) >= coast_bound and t_s - t_then >= self.coast_window_s - 1e-9
                and direction * (position_m - y_then) >= coast_bound * (t_s - t_then)):
            return True  # faster than chamber A's own air carries the piston
        if falling:  # slower: not the fall the ECU vented for
            return target_m is None or position_m < target_m + margin
        assert self.theta_settled is not None
        p_b = min(p_b_pa, self.physics.p.ambient_pressure_pa)
        return self.physics.rest_force_n(position_m - margin, self.air_a_kg, p_b,
                                         self.theta_settled) <= 0.0


@dataclass
class AirLeakMonitor:
    """At a steady hold, with chamber B at ambient pressure, chamber A's air needs no
    topping up: it leaves only through the exhaust valve. A piston held near an unchanged
    target while the ECU opens the supply in ``air_leak_supply_fraction`` of the samples of
    ``air_leak_window_s``, and never the exhaust, is losing air that no command let out: an
    exhaust valve stuck open, or a leak of a like size (``Fault.AIR_LEAK``). A smaller leak
    is not seen: one of half an exhaust valve's flow needs the supply 16-24 % of the time.

    A sample counts once the target has stood ``air_leak_settle_s`` (the approach is over;
    the target may move by ``air_leak_target_tolerance_m``, a transmission controller's
    rounding), with the piston not ``air_leak_band_m`` or more above it and the observer's
    p̂_B within ``air_leak_back_pressure_pa`` of ambient; the flag needs the piston not to
    have risen by ``air_leak_band_m`` over the window (air that moves the piston towards the
    target is an approach, not a leak). So a piston the ECU holds below the target with the
    supply open a quarter of the time and more is flagged too: on a healthy actuator that
    air, 50 ms of an open supply in 200 ms, lifts it by millimetres. Chamber B, compressed
    or expanded by a stroke, relaxes through its vent for a few hundred ms, and while it
    does the hold needs air (after a fall from 25 mm the supply opened in up to 18 % of a
    window, 21 % with half the valve frames lost, before this condition). An exhaust
    command, a new target, control not allowed, the piston above the band or chamber B away
    from ambient start the window afresh. Once raised, the flag stands until the window
    starts afresh or the supply's share falls below half the limit (so one hold raises it
    once).

    Measured 2026-12-15 (an independent review's run sets, fleet seeds 1-12): healthy
    trucks need at most 8 % of a window (1536 runs: holds at 25 mm and falls from there to
    4.5-24 mm, with the observer, with the pressure sensor, calibrated; before the
    chamber B condition, 18 %), 18 % with half the ValveCommand frames lost (216 runs), and
    none was flagged in 600 more (random full-stroke sequences, holds at 0.3-25 mm); an
    exhaust stuck open while the ECU still holds the piston within 1 mm, 35-67 %, flagged
    91-181 ms after it stuck. Of 320 runs of an exhaust stuck open at 3-21 mm holds (40
    trucks) 39 were flagged AIR_LEAK (91-331 ms), the others fell and were flagged
    NOT_FOLLOWING or ESTIMATE_DIVERGED, and 1 by no flag (3 before a piston held below the
    band counted; with 30 % of the position frames lost too, 7 of 24, 14 before).
    """

    limits: SafetyParams
    period_s: float
    ambient_pressure_pa: float
    hold_target_m: float | None = None
    target_since_s: float = 0.0
    window: deque[bool] = field(default_factory=deque)     # the supply commands
    positions: deque[float] = field(default_factory=deque)  # the positions [m], alongside
    supply_samples: int = 0
    raised: bool = False
    size: int = field(init=False)  # the samples of a window

    def __post_init__(self) -> None:
        self.size = max(1, round(self.limits.air_leak_window_s / self.period_s))

    def _restart(self) -> None:
        self.window.clear()
        self.positions.clear()
        self.supply_samples = 0
        self.raised = False

    def update(self, t_s: float, target_m: float, control: bool, position_m: float,
               p_b_pa: float, supply: bool, exhaust: bool) -> bool:
        """One accepted sample at ``t_s`` [s]: the target [m], whether control is allowed, the
        measured position [m], the observer's p̂_B [Pa] and this sample's valve commands.
        True while the flag stands (see the class doc)."""
        lim = self.limits
        if (not control or self.hold_target_m is None
                or abs(target_m - self.hold_target_m) > lim.air_leak_target_tolerance_m):
            self.hold_target_m = target_m if control else None
            self.target_since_s = t_s
            self._restart()
            return False
        if (exhaust or position_m - target_m >= lim.air_leak_band_m
                or abs(p_b_pa - self.ambient_pressure_pa) >= lim.air_leak_back_pressure_pa
                or t_s - self.target_since_s < lim.air_leak_settle_s - 1e-9):
            self._restart()
            return False
        self.window.append(supply)
        self.positions.append(position_m)
        self.supply_samples += supply
        if len(self.window) > self.size:
            self.supply_samples -= self.window.popleft()
            self.positions.popleft()
        if len(self.window) < self.size:
            return False
        share = self.supply_samples / self.size
        limit = lim.air_leak_supply_fraction
        rising = position_m - self.positions[0] >= lim.air_leak_band_m  # the air moved it
        self.raised = not rising and (share >= limit or (self.raised and share >= limit / 2))
        return self.raised


@dataclass
class ResponseMonitor:
    """The reading must move where the air the ECU moved must move the piston.

    While the reading y stays within ``no_response_band_m`` of where it settled (the
    anchor), the piston is at rest, so its load is what it was at the anchor and the air's
    net force on it (``ActuatorPhysics.air_force_n`` of the observer's m̂_A and p̂_B) can
    have changed only by what the seal's static friction holds: less than twice its
    break-away force. The observer's ŷ, driven by that air through its model, which has no
    static friction, leaves the reading meanwhile. Both at once mean the air the ECU moved
    did not move the reading: the estimated air force changed by ``no_response_force_n``
    or more in the direction ŷ went, and |ŷ - y| grew by ``no_response_growth_m`` or more
    since the anchor (``Fault.NO_RESPONSE``): the sensor reads a plausible value that is not
    the piston's (stuck), the piston is jammed, or a valve does not open. Either alone is
    not enough: at holds in the 3-6 mm area a seal that holds through an exhaust lets the
    air force change by ~1 kN while the model's stiff spring keeps ŷ near y; past ~20 mm
    the model's spring is soft and ŷ walks off a piston the seal holds, on half that force.

    Within ``no_response_end_margin_m`` of the stroke's end the check does not trip: the
    end stop takes up any excess of air (a piston pressed against it at 25 mm while the
    ECU vents towards 24.5 mm stays there until 2 kN of air have left; a stroke drawn as
    short as 24.1 mm, or a reading drifted, reads a pressed piston that far short of
    25 mm, so 0.2 mm latched healthy trucks). The anchor and ŷ's growth are still followed
    there, for ``mark_stuck_if_standing``; the first reading below the band starts afresh
    (the air vented while the stop may have held the piston is no evidence). At y = 0 the stop
    carries the clutch's preload φ(0)ᵀθ̂, and chamber A may hold anything from ambient
    (vented, a truck at key-on, as the observer starts there) up to the pressure that
    balances it (after a hold or an observer reset): settled within
    ``no_response_end_margin_m`` of 0 the force limit is raised by that preload, so the
    air let in has lifted a healthy piston before the limit is reached, whatever the
    chamber held (with no preload, as the parameter file's load, nothing changes: air let
    in must lift the piston). Not enough where the model's flow far exceeds the real: a
    3-5 kN preload with valves at 0.8 x on a 7 bar supply (the model's 9.5 bar) latches.

    A reading stuck *below* the piston hides the air the ECU lets in: it fills towards
    the target, the piston rises, and the observer's output injection (eq. (8d),
    l_m/V_A·(ẏ - v̂)) takes out of m̂_A the air the reading does not show, so its force
    changed only ~600 N while ŷ walked 3 mm off (2 mm under a 4.5 mm hold, the piston
    ran to 12.4-15.8 mm before ESTIMATE_DIVERGED). So while the ECU fills (ŷ above y)
    away from the lower stop, the air judged is the one the valves moved by the ECU's
    model, m̂_A less that injection since the anchor (``injected_n``, as force). Only
    filling: venting, on a truck whose seal holds an overshot piston, the model's vented
    air was 2.5 x the real one's (a worn truck latched when it was judged both ways); and
    not at the lower stop, where the preload allowance holds (the model's flow from a weak
    valve on a low supply, ~1.4 x the real, latched a preloaded clutch on its stop).

    The check runs while the ECU controls; disarmed, after an observer reset or at the first
    sample it starts afresh. When it trips, ``stuck_at_m`` keeps the reading: until a later
    accepted reading leaves the band around it, the node does not re-arm (re-arming on a
    reading that has not moved would vent or fill the chamber again, blind).
    """

    limits: SafetyParams
    stroke_m: float
    anchor_m: float | None = None   # the reading where it settled [m]
    base_error_m: float = 0.0       # |ŷ - y| there [m]
    base_force_n: float = 0.0       # the estimated air force there [N]
    growth_m: float = 0.0           # |ŷ - y| less base_error_m at the last check [m]
    force_change_n: float = 0.0     # the air force's change the way ŷ went [N]
    stuck_at_m: float | None = None  # the reading the monitor tripped on, until it moves
    injected_n: float = 0.0         # the observer's injection since the anchor, as force [N]
    in_end_band: bool = False       # the last reading was within the end margin of the stroke

    def restart(self) -> None:
        """Start afresh at the next check (disarmed, observer reset)."""
        self.anchor_m = None
        self.growth_m = self.force_change_n = self.injected_n = 0.0
        self.in_end_band = False

    def check(self, y_m: float, y_hat_m: float, air_force_n: float,
              stop_load_n: float = 0.0, injected_force_n: float = 0.0) -> bool:
        """One accepted sample while the ECU controls: the reading y and the observer's ŷ
        [m], its estimate of the air's net force on the piston [N, positive towards the
        stroke's end], the load the lower end stop carries at y = 0, φ(0)ᵀθ̂ [N], and what
        the observer's output injection added to m̂_A in this sample's step, as force at y
        [N]. True when the air moved and the model's expectation both passed their limits
        while the reading stayed in its band (see the class doc)."""
        lim = self.limits
        error = y_hat_m - y_m
        near_end = y_m >= self.stroke_m - lim.no_response_end_margin_m
        # a reading that leaves the end band starts afresh: air vented while the stop may
        # have held the piston is no evidence
        left_end_band, self.in_end_band = self.in_end_band and not near_end, near_end
        if (self.anchor_m is None or abs(y_m - self.anchor_m) > lim.no_response_band_m
                or left_end_band):
            self.anchor_m, self.base_error_m, self.base_force_n = y_m, abs(error), air_force_n
            self.growth_m = self.force_change_n = self.injected_n = 0.0
            return False
        self.growth_m = abs(error) - self.base_error_m
        self.injected_n += injected_force_n
        if near_end:
            return False  # the end stop takes up any air: not judged (the growth is kept)
        at_stop = self.at_lower_stop(self.anchor_m)
        # filling away from the stop: the valves' air, which the injection hides
        hidden_n = self.injected_n if error > 0.0 and not at_stop else 0.0
        change = air_force_n - hidden_n - self.base_force_n
        self.force_change_n = change if error > 0.0 else -change
        force_limit_n = lim.no_response_force_n
        if at_stop:
            force_limit_n += max(stop_load_n, 0.0)  # the stop may carry it, chamber vented
        if self.growth_m < lim.no_response_growth_m or self.force_change_n < force_limit_n:
            return False
        self.stuck_at_m = y_m
        return True

    def at_lower_stop(self, y_m: float) -> bool:
        """y [m] is within ``no_response_end_margin_m`` of 0 mm, where the stop's preload is
        added to the force limit."""
        return y_m <= self.limits.no_response_end_margin_m

    def mark_stuck_if_standing(self, y_m: float) -> bool:
        """ESTIMATE_DIVERGED with ŷ far from the reading y [m]: True, and ``stuck_at_m``
        set, when the reading has stood within ``no_response_band_m`` of where it settled
        while ŷ left it by ``no_response_growth_m`` or more, as the ECU controlled (the
        evidence NO_RESPONSE judges, before its force criterion was met): re-arming on it
        would vent or fill blind as after NO_RESPONSE."""
        lim = self.limits
        if (self.anchor_m is None or abs(y_m - self.anchor_m) > lim.no_response_band_m
                or self.growth_m < lim.no_response_growth_m):
            return False
        self.stuck_at_m = y_m
        return True

    def moved(self, y_m: float) -> bool:
        """An accepted reading (armed or not): True once the reading has left the band
        around the one the monitor tripped on (which clears it); True when it never
        tripped."""
        if self.stuck_at_m is not None and abs(y_m - self.stuck_at_m) > self.limits.no_response_band_m:
            self.stuck_at_m = None
        return self.stuck_at_m is None
