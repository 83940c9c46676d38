"""The mission watcher (core, no asyncio): every phase ends, and says how."""

from __future__ import annotations

import math

import pytest

from fleet_controller.core.agent import UavAgent, UavState
from fleet_controller.core.geo import destination
from fleet_controller.core.messages import Award
from fleet_controller.core.mission import MissionLimits, Phase, PhaseWatcher
from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.core.vehicle import LandedState, PositionSample, VehicleStatus

HOME = (-35.363261, 149.165230, 584.0)
LIM = MissionLimits(stall_s=20.0, slack_s=10.0)


def st(
    armed: bool = True,
    mode: str = "GUIDED",
    landed: LandedState = LandedState.IN_AIR,
    emergency: bool = False,
) -> VehicleStatus:
    return VehicleStatus(armed=armed, mode=mode, landed=landed, connected=True, emergency=emergency)


def pos(alt: float, north_m: float = 0.0, t: float = 0.0, speed: float = 0.0) -> PositionSample:
    lat, lon = destination(HOME, 0.0, north_m) if north_m else HOME[:2]
    return PositionSample(
        lat_deg=lat,
        lon_deg=lon,
        alt_amsl_m=HOME[2] + alt,
        relative_alt_m=alt,
        time_s=t,
        ground_speed_m_s=speed,
    )


def takeoff(autopilot: str = "ardupilot") -> PhaseWatcher:
    return PhaseWatcher(
        Phase.TAKEOFF, 0.0, autopilot=autopilot, position=pos(0.0), target_alt_m=10.0, limits=LIM
    )


def outbound(autopilot: str = "ardupilot", north_m: float = 300.0) -> PhaseWatcher:
    target = destination(HOME, 0.0, north_m)
    return PhaseWatcher(
        Phase.OUTBOUND, 0.0, autopilot=autopilot, position=pos(10.0), target=target, limits=LIM
    )


# -- take-off ---------------------------------------------------------------------------


def test_takeoff_is_done_near_its_altitude_and_not_before() -> None:
    w = takeoff()
    assert w.observe(1.0, st(landed=LandedState.TAKEOFF), pos(3.0)) is None
    assert w.observe(2.0, st(landed=LandedState.TAKEOFF), pos(8.9)) is None
    ev = w.observe(3.0, st(landed=LandedState.IN_AIR), pos(9.2))
    assert ev is not None and (ev.kind, ev.reason, ev.phase) == ("done", "reached", Phase.TAKEOFF)


def test_takeoff_that_never_leaves_the_ground_fails_when_the_autopilot_disarms() -> None:
    """Real ArduPilot and PX4: armed and never taking off, they disarm after 10 s."""
    w = takeoff()
    ground = LandedState.ON_GROUND
    assert w.observe(1.0, st(landed=ground), pos(0.0)) is None
    ev = w.observe(10.0, st(armed=False, landed=ground), pos(0.0))
    assert ev is not None and ev.kind == "failed" and ev.code == "takeoff:disarmed"


def test_takeoff_that_does_not_climb_fails_after_the_stall_window() -> None:
    w = takeoff()
    ground = LandedState.ON_GROUND
    assert w.observe(5.0, st(landed=ground), pos(0.0)) is None
    assert w.wake_s() == pytest.approx(LIM.stall_s)
    assert w.observe(19.9, st(landed=ground), pos(0.1)) is None
    ev = w.observe(20.0, st(landed=ground), pos(0.1))
    assert ev is not None and ev.code == "takeoff:no_climb"


def test_takeoff_climbing_too_slowly_fails_at_its_deadline() -> None:
    w = takeoff()
    # 10 m at 0.5 m/s is 20 s; x1.5 + 10 s slack = 40 s
    assert w.deadline_s == pytest.approx(40.0)
    alt, t = 0.0, 0.0
    ev = None
    while ev is None:
        t += 1.0
        alt += 0.1 if t % 2 else 0.3  # progress, but slow
        ev = w.observe(t, st(landed=LandedState.TAKEOFF), pos(alt))
    assert ev.code == "takeoff:timeout" and t == pytest.approx(40.0)


def test_a_disarmed_status_before_the_arm_shows_is_not_a_failure() -> None:
    """The first heartbeat after ARM may still say disarmed: only a disarm after armed counts."""
    w = takeoff()
    assert w.observe(0.1, st(armed=False, landed=LandedState.ON_GROUND), pos(0.0)) is None
    assert w.observe(0.5, st(armed=True, landed=LandedState.TAKEOFF), pos(0.5)) is None


# -- modes ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("autopilot", "ours", "theirs"),
    [
        ("ardupilot", "GUIDED", "RTL"),
        ("ardupilot", "GUIDED", "LAND"),
        ("px4", "AUTO.LOITER", "AUTO.RTL"),
        ("px4", "AUTO.LOITER", "POSCTL"),
    ],
)
def test_a_mode_switched_by_someone_else_ends_the_outbound_flight(
    autopilot: str, ours: str, theirs: str
) -> None:
    w = outbound(autopilot)
    assert w.observe(1.0, st(mode=ours), pos(10.0, 5.0)) is None
    ev = w.observe(2.0, st(mode=theirs), pos(10.0, 10.0))
    assert ev is not None and ev.code == "outbound:mode_changed" and theirs in ev.detail


def test_a_stale_mode_before_ours_shows_is_not_a_take_over() -> None:
    """PX4 reports AUTO.TAKEOFF, then AUTO.LOITER; an older heartbeat may say POSCTL."""
    w = PhaseWatcher(
        Phase.TAKEOFF, 0.0, autopilot="px4", position=pos(0.0), target_alt_m=10.0, limits=LIM
    )
    assert w.observe(0.5, st(mode="POSCTL", landed=LandedState.TAKEOFF), pos(0.5)) is None
    assert w.observe(1.0, st(mode="AUTO.TAKEOFF", landed=LandedState.TAKEOFF), pos(1.5)) is None
    ev = w.observe(2.0, st(mode="POSCTL", landed=LandedState.TAKEOFF), pos(3.0))
    assert ev is not None and ev.code == "takeoff:mode_changed"


def test_modes_are_not_checked_for_an_unknown_autopilot_or_when_told_not_to() -> None:
    for w in (
        outbound("fake"),
        PhaseWatcher(
            Phase.OUTBOUND,
            0.0,
            autopilot="ardupilot",
            position=pos(10.0),
            target=destination(HOME, 0.0, 300.0),
            check_modes=False,
        ),
    ):
        assert w.observe(1.0, st(mode="GUIDED"), pos(10.0, 5.0)) is None
        assert w.observe(2.0, st(mode="RTL"), pos(10.0, 10.0)) is None


# -- on the way -------------------------------------------------------------------------


def test_outbound_fails_when_the_vehicle_lands_on_its_way() -> None:
    w = outbound()
    assert w.observe(1.0, st(), pos(10.0, 5.0)) is None
    ev = w.observe(2.0, st(landed=LandedState.ON_GROUND), pos(0.0, 6.0))
    assert ev is not None and ev.code == "outbound:landed"


def test_a_disarm_in_the_air_is_a_lost_vehicle() -> None:
    w = outbound()
    assert w.observe(1.0, st(), pos(10.0, 5.0)) is None
    ev = w.observe(2.0, st(armed=False), pos(9.0, 6.0))
    assert ev is not None and (ev.kind, ev.reason) == ("lost", "disarmed_in_air")


def test_an_emergency_is_a_lost_vehicle() -> None:
    ev = outbound().observe(1.0, st(emergency=True), pos(10.0, 5.0))
    assert ev is not None and ev.code == "outbound:emergency" and ev.kind == "lost"


def test_outbound_that_does_not_approach_its_target_fails() -> None:
    w = outbound()
    t = 0.0
    ev = None
    while ev is None and t < 1000:
        t += 1.0
        ev = w.observe(t, st(), pos(10.0, 5.0 + 0.01 * t))  # hovering, drifting
    assert ev is not None and ev.code == "outbound:no_approach"
    assert t == pytest.approx(LIM.stall_s + 1.0, abs=1.0)


def test_outbound_deadline_follows_the_distance_measured_at_its_start() -> None:
    near, far = outbound(north_m=100.0), outbound(north_m=1000.0)
    assert far.deadline_s - near.deadline_s == pytest.approx(LIM.margin * 900.0 / LIM.min_speed_m_s)


def test_a_steady_flight_is_never_interrupted() -> None:
    w = outbound(north_m=300.0)
    for k in range(1, 30):
        assert w.observe(float(k), st(), pos(10.0, 10.0 * k, speed=10.0)) is None


# -- landing ----------------------------------------------------------------------------


def test_landing_is_done_on_the_ground_or_disarmed() -> None:
    w = PhaseWatcher(Phase.LANDING, 0.0, autopilot="px4", position=pos(2.0), limits=LIM)
    assert w.observe(1.0, st(mode="AUTO.LAND", landed=LandedState.LANDING), pos(1.0)) is None
    ev = w.observe(2.0, st(mode="AUTO.LAND", landed=LandedState.ON_GROUND), pos(0.0))
    assert ev is not None and (ev.kind, ev.reason) == ("done", "on_ground")
    w = PhaseWatcher(Phase.LANDING, 0.0, autopilot="px4", position=pos(2.0), limits=LIM)
    # the position can lag the heartbeat: a disarm while landing is the landing's end
    ev = w.observe(2.0, st(armed=False, landed=LandedState.LANDING), pos(2.0))
    assert ev is not None and ev.kind == "done"


def test_a_landing_that_never_ends_times_out() -> None:
    w = PhaseWatcher(Phase.LANDING, 0.0, autopilot="ardupilot", position=pos(2.0), limits=LIM)
    assert w.wake_s() == w.deadline_s
    assert w.observe(w.deadline_s - 0.1, st(mode="LAND"), pos(2.0)) is None
    ev = w.observe(w.deadline_s, st(mode="LAND"), pos(2.0))
    assert ev is not None and ev.code == "landing:timeout"


# -- limits and arguments ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "value"),
    [("stall_s", 0.0), ("margin", math.nan), ("min_speed_m_s", -1.0), ("progress_m", True)],
)
def test_bad_limits_name_the_value(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=f"{name} must be a finite number > 0, got {value!r}"):
        MissionLimits(**{name: value})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="slack_s"):
        MissionLimits(slack_s=-1.0)


def test_a_phase_without_what_it_needs_is_refused() -> None:
    with pytest.raises(ValueError, match="target_alt_m > 0, got None"):
        PhaseWatcher(Phase.TAKEOFF, 0.0, autopilot="px4", position=None)
    with pytest.raises(ValueError, match="return phase needs a target"):
        PhaseWatcher(Phase.RETURN, 0.0, autopilot="px4", position=None)


# -- the agent learns nothing from a failed flight ------------------------------------


def test_a_failed_flight_teaches_nothing_and_gives_the_order_back() -> None:
    policy = LinearSvmPolicy(random_state=0)
    agent = UavAgent(0, policy)
    before = policy.get_state()
    agent.won(
        Award(task_id=0, order_id=7, uav_id=0, distance_m=500.0, mass_kg=1.0, bearing_deg=0.0),
        90.0,
        0.0,
    )
    assert agent.state is UavState.DELIVER
    agent.failed(30.0)
    assert agent.state is UavState.RETURN
    assert (agent.failed_count, agent.aborted_count, agent.delivered_count) == (1, 0, 0)
    assert agent.landed(90.0) == 7  # back in the queue
    assert policy.get_state() == before
