"""The real autopilots do what mav_sim's personalities do (the twins of
tests/mav_sim/test_personalities.py), against ArduCopter and PX4 SIH SITL started through
the launcher (``-m sitl``; skipped unless $ARDUCOPTER / $PX4_SITL are set).

One instance of each autopilot serves the whole module; every test leaves its copter
disarmed on the ground. Times are the copter's own sim time.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sitl_tools import (
    ACCEPTED,
    DENIED,
    FAILED,
    NAN,
    TEMP,
    UNSUPPORTED,
    Gcs,
    SitlThread,
    binary_or_skip,
    free_instances,
)

from energy.geo import offset_latlon
from fleet_controller.sitl import SitlConfig

pytestmark = [pytest.mark.sitl, pytest.mark.network, pytest.mark.slow]

FRAME_9 = 9  # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME


@pytest.fixture(scope="module")
def ardupilot() -> Iterator[SitlThread]:
    cfg = SitlConfig(
        autopilot="ardupilot", vehicles=1, speedup=10, binary=binary_or_skip("ardupilot"),
        first_instance=free_instances("ardupilot", 1), charger=False,
    )  # fmt: skip
    with SitlThread(cfg) as sitl:
        yield sitl


@pytest.fixture(scope="module")
def px4() -> Iterator[SitlThread]:
    cfg = SitlConfig(
        autopilot="px4", vehicles=1, speedup=4, binary=binary_or_skip("px4"),
        first_instance=free_instances("px4", 1), charger=False,
    )  # fmt: skip
    with SitlThread(cfg) as sitl:
        yield sitl


@pytest.fixture
def ap(ardupilot: SitlThread) -> Iterator[Gcs]:
    """The agent's link (SERIAL0) of the ArduPilot copter, streams on, armable."""
    inst = ardupilot.fleet.instances[0]
    gcs = Gcs(inst.url, inst.sysid)
    try:
        gcs.streams({33: 5.0, 2: 2.0, 245: 2.0, 1: 1.0, 24: 1.0, 193: 1.0})
        _ap_ready(gcs)
        yield gcs
        if gcs.armed():
            gcs.command(21)
            gcs.wait_disarmed(timeout=120)
    finally:
        gcs.close()


def _ap_ready(gcs: Gcs) -> None:
    ekf_good = 16 | 512
    ok = gcs.wait(
        "EKF_STATUS_REPORT", lambda e: e.flags & ekf_good == ekf_good and not e.flags & 128,
        timeout=120,
    )  # fmt: skip
    assert ok is not None
    assert gcs.wait("GPS_RAW_INT", lambda g: g.fix_type >= 3, timeout=60) is not None


@pytest.fixture
def p4(px4: SitlThread) -> Iterator[Gcs]:
    inst = px4.fleet.instances[0]
    gcs = Gcs(inst.url, inst.sysid)
    try:
        assert gcs.heartbeat() is not None
        gcs.quiet({33: 10.0, 245: 2.0, 2: 2.0, 242: 0.5})
        yield gcs
        if gcs.armed():
            gcs.command(21)
            gcs.wait_disarmed(timeout=120)
    finally:
        gcs.close()


def _home(gcs: Gcs) -> tuple[float, float, float]:
    h = gcs.last.get("HOME_POSITION")
    if h is None:
        gcs.command(512, 242)
        h = gcs.wait("HOME_POSITION", timeout=10)
    assert h is not None
    return h.latitude * 1e-7, h.longitude * 1e-7, h.altitude / 1000.0


def _goto(gcs: Gcs, frame: int, lat: float, lon: float, z: float, change_mode: int = 1):
    return gcs.command_int(192, frame, (-1, change_mode, 0, NAN), round(lat * 1e7),
                           round(lon * 1e7), z)  # fmt: skip


def _disarm_time(gcs: Gcs, timeout: float = 60.0) -> float:
    hb = gcs.wait_disarmed(timeout=timeout)
    assert hb is not None, "never disarmed"
    return gcs.t


# ---------------------------------------------------------------------------- ArduPilot


def test_real_ardupilot_streams_only_heartbeat_on_a_fresh_port(ardupilot: SitlThread) -> None:
    inst = ardupilot.fleet.instances[0]
    serial2 = inst.url.rsplit(":", 1)[0] + f":{5763 + 10 * inst.instance}"
    gcs = Gcs(serial2, inst.sysid)
    try:
        seen = set()
        gcs.wait([], timeout=0.1)
        for _ in range(60):
            msg = gcs.m.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_srcSystem() == inst.sysid:
                seen.add(msg.get_type())
    finally:
        gcs.close()
    assert "HEARTBEAT" in seen
    assert seen <= {"HEARTBEAT", "TIMESYNC", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}


def test_real_ardupilot_serves_one_client_per_tcp_port(ap: Gcs, ardupilot: SitlThread) -> None:
    inst = ardupilot.fleet.instances[0]
    second = Gcs(inst.url, inst.sysid, source_system=251)
    try:
        assert second.wait("HEARTBEAT", timeout=2.0) is None
    finally:
        second.close()
    assert ap.wait("HEARTBEAT", timeout=5) is not None


def test_real_ardupilot_disarms_10_s_after_arming_without_takeoff(ap: Gcs) -> None:
    t_arm = ap.arm_when_ready(guided=True)
    t_off = _disarm_time(ap)
    assert t_off - t_arm == pytest.approx(10.0, abs=1.5)  # heartbeat at 1 Hz sim


def test_real_ardupilot_position_target_on_the_ground_does_not_take_off(ap: Gcs) -> None:
    lat, lon, _ = _home(ap)
    tlat, tlon = offset_latlon(lat, lon, 100.0, 0.0)
    assert _goto(ap, 6, tlat, tlon, 15.0) == ACCEPTED  # disarmed: accepted too
    t_arm = ap.arm_when_ready(guided=True)
    assert _goto(ap, 6, tlat, tlon, 15.0) == ACCEPTED
    ap.m.mav.set_position_target_global_int_send(
        0, ap.sysid, 1, 6, 0x0DF8, round(tlat * 1e7), round(tlon * 1e7), 15.0, 0, 0, 0, 0, 0,
        0, 0, 0,
    )  # fmt: skip
    max_alt = 0.0
    while ap.armed():
        ap.wait("GLOBAL_POSITION_INT", timeout=2)
        max_alt = max(max_alt, ap.rel_alt_m())
        assert ap.t - t_arm < 30, "still armed"
    assert max_alt < 0.5
    assert ap.t - t_arm == pytest.approx(10.0, abs=1.5)


def test_real_ardupilot_goto_right_after_takeoff_cancels_the_takeoff(ap: Gcs) -> None:
    lat, lon, alt = _home(ap)
    tlat, tlon = offset_latlon(lat, lon, 100.0, 0.0)
    t_arm = ap.arm_when_ready(guided=True)
    acks = ap.command(22, 0, 0, 0, 0, 0, 0, 15.0), _goto(ap, 0, tlat, tlon, alt + 15.0)
    assert acks == (ACCEPTED, ACCEPTED)
    max_alt = 0.0
    while ap.armed():
        ap.wait("GLOBAL_POSITION_INT", timeout=2)
        max_alt = max(max_alt, ap.rel_alt_m())
        assert ap.t - t_arm < 30, "still armed"
    assert max_alt < 0.5
    assert ap.t - t_arm == pytest.approx(10.0, abs=1.5)


def test_real_ardupilot_refusal_codes(ap: Gcs) -> None:
    lat, lon, alt = _home(ap)
    tlat, tlon = offset_latlon(lat, lon, 50.0, 0.0)
    got = {
        "long": ap.command(192, -1, 1, 0, 0, tlat, tlon, alt + 10),
        "frame1": _goto(ap, 1, tlat, tlon, 10.0),
        "frames": [_goto(ap, f, tlat, tlon, 10.0) for f in (0, 3, 5, 6, 10, 11)],
        "mode99": ap.command(176, 1, 99),
        "interval230": ap.command(511, 230, 100_000),
        "request12345": ap.command(512, 12345),
        "request_heartbeat": ap.command(512, 0),
        "takeoff_disarmed": ap.command(22, 0, 0, 0, 0, 0, 0, 10),
    }
    ap.arm_when_ready(guided=True)
    assert ap.command(22, 0, 0, 0, 0, 0, 0, 5.0) == ACCEPTED
    assert ap.wait("GLOBAL_POSITION_INT", lambda p: p.relative_alt > 4_800, timeout=30)
    got["disarm_air"] = ap.command(400, 0)
    got["takeoff_air"] = ap.command(22, 0, 0, 0, 0, 0, 0, 20)
    assert ap.command(176, 1, 5) == ACCEPTED  # LOITER
    got["loiter_no_change"] = _goto(ap, 6, lat, lon, 5.0, change_mode=0)
    got["loiter_change"] = _goto(ap, 6, lat, lon, 5.0, change_mode=1)
    hb = ap.wait("HEARTBEAT", lambda h: h.custom_mode == 4, timeout=5)
    assert ap.command(21) == ACCEPTED
    assert ap.wait_disarmed(timeout=60) is not None
    assert got == {
        "long": UNSUPPORTED,
        "frame1": DENIED,
        "frames": [ACCEPTED] * 6,
        "mode99": FAILED,
        "interval230": DENIED,
        "request12345": FAILED,
        "request_heartbeat": ACCEPTED,
        "takeoff_disarmed": FAILED,
        "disarm_air": FAILED,
        "takeoff_air": FAILED,
        "loiter_no_change": DENIED,
        "loiter_change": ACCEPTED,
    }
    assert hb is not None  # GUIDED after the CHANGE_MODE reposition
    texts = [t for _, t in ap.texts]
    assert "Unknown mavlink coordinate frame 1" in texts
    assert "No ap_message for mavlink id (230)" in texts


def test_real_ardupilot_battery_reset_sets_the_remaining_charge_at_once(ap: Gcs) -> None:
    ap.streams({147: 5.0})
    assert ap.command(42651, 1, 40.0) == ACCEPTED
    b = ap.wait("BATTERY_STATUS", lambda b: b.battery_remaining == 40, timeout=5)
    assert b is not None
    assert ap.command(42651, 2, 90.0) == ACCEPTED  # no battery 2: nothing changes
    assert ap.wait("BATTERY_STATUS", timeout=5).battery_remaining == 40
    assert ap.command(42651, 1, 100.0) == ACCEPTED


# ---------------------------------------------------------------------------- PX4


def test_real_px4_repositions_only_in_frame_global_int(p4: Gcs) -> None:
    lat, lon, alt = _home(p4)
    tlat, tlon = offset_latlon(lat, lon, 50.0, 0.0)
    bad = [_goto(p4, f, tlat, tlon, alt + 10) for f in (0, 1, 3, 6, 10, 11)]
    good = _goto(p4, 5, tlat, tlon, alt + 10)
    long_ = p4.command(192, -1, 1, 0, NAN, tlat, tlon, alt + 10)
    assert bad == [FRAME_9] * 6 and good == ACCEPTED and long_ == ACCEPTED


def test_real_px4_refusal_codes(p4: Gcs) -> None:
    alt = _home(p4)[2]
    got = {
        "battery_reset": p4.command(42651, 1, 50),
        "interval193": p4.command(511, 193, 100_000),
        "interval0": p4.command(511, 0, 500_000),
        "request12345": p4.command(512, 12345),
        "request_heartbeat": p4.command(512, 0),
    }
    p4.arm_when_ready(guided=False)
    assert p4.command(22, *[NAN] * 6, alt + 10) == ACCEPTED
    hold = p4.wait("HEARTBEAT", lambda h: h.custom_mode == 0x03040000 and p4.rel_alt_m() > 9,
                   timeout=60)  # fmt: skip
    assert hold is not None, "never in Hold at the take-off altitude"
    got["disarm_air"] = p4.command(400, 0)
    got["takeoff_air"] = p4.command(22, *[NAN] * 6, alt + 20)
    assert p4.command(21) == ACCEPTED
    assert p4.wait_disarmed(timeout=120) is not None
    assert got == {
        "battery_reset": UNSUPPORTED,
        "interval193": FAILED,
        "interval0": FAILED,
        "request12345": DENIED,
        "request_heartbeat": ACCEPTED,
        "disarm_air": TEMP,
        "takeoff_air": ACCEPTED,
    }


def test_real_px4_disarms_10_s_after_arming_without_takeoff(p4: Gcs) -> None:
    p4.streams({2: 2.0})
    t_arm = p4.arm_when_ready(guided=False)
    assert _disarm_time(p4) - t_arm == pytest.approx(10.0, abs=1.5)  # 1 Hz heartbeat


def test_real_px4_takeoff_and_an_immediate_reposition_are_both_accepted(p4: Gcs) -> None:
    """Both ACCEPTED and the mode is AUTO.LOITER; what follows depends on timing. Seen: (a)
    at 5x it climbed to the take-off altitude over the spot and dropped the reposition; (b)
    at 4x under load it flew the reposition, climbing slowly; (c) under load, and in issue
    8's run, it never left the ground and "Disarmed by auto preflight disarming". The
    emulator does (a); a controller must not goto before the take-off altitude."""
    lat, lon, alt = _home(p4)
    tlat, tlon = offset_latlon(lat, lon, 100.0, 0.0)
    p4.arm_when_ready(guided=False)
    p4.m.mav.command_long_send(p4.sysid, 1, 22, 0, NAN, NAN, NAN, NAN, NAN, NAN, alt + 15)
    p4.m.mav.command_int_send(p4.sysid, 1, 5, 192, 0, 0, -1, 1, 0, NAN,
                              round(tlat * 1e7), round(tlon * 1e7), alt + 15)  # fmt: skip
    acks = []
    while len(acks) < 2 and (a := p4.wait("COMMAND_ACK", timeout=5)) is not None:
        acks.append((a.command, a.result))
    assert sorted(acks) == [(22, ACCEPTED), (192, ACCEPTED)]
    assert p4.wait("HEARTBEAT", lambda h: h.custom_mode == 0x03040000, timeout=10)  # Hold
    outcome = p4.wait(
        ["EXTENDED_SYS_STATE", "HEARTBEAT"],
        lambda m: getattr(m, "landed_state", 1) in (2, 3) or (m.get_type() == "HEARTBEAT"
                                                               and not m.base_mode & 128),
        timeout=60,
    )  # fmt: skip
    assert outcome is not None  # it took off (TAKEOFF or IN_AIR), or it disarmed on the ground
