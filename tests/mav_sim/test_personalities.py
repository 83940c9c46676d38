"""Each personality does what its real autopilot was measured to do (docs/autopilots.md).

Every test here has the real evidence in its docstring (ArduCopter V4.7.0-dev SITL, PX4
main SIH SITL) and, where a binary is around, a twin in tests/test_sitl_behaviours.py that
asserts the same of the real autopilot. Times are the emulator's exact sim times.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from mav_sim_helpers import free_tcp_port_block, wait_ready
from pymavlink.dialects.v20 import ardupilotmega as M

import mav_sim

pytestmark = [pytest.mark.asyncio, pytest.mark.network]

ACCEPTED, TEMP, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
FRAME_9 = 9  # MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME
GUIDED, LOITER, RTL = 4, 5, 6
PX4_LOITER, PX4_RTL, PX4_LAND, PX4_TAKEOFF = 0x03040000, 0x05040000, 0x06040000, 0x02040000
NAN = math.nan


async def _run(gcs_class, cfg, script, *, setup=None):
    """Start a fleet, run ``script(gcs, fleet)`` in a thread; return (result, fleet)."""
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        if setup is not None:
            setup(fleet)

        def body():
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                return script(gcs, fleet)
            finally:
                gcs.close()

        result = await asyncio.wait_for(asyncio.to_thread(body), 90)
        return result, fleet


def _ap(port, **kw):
    return mav_sim.EmulatorConfig(autopilot="ardupilot", port=port, speedup=50, **kw)


def _px4(port, **kw):
    return mav_sim.EmulatorConfig(autopilot="px4", port=port, speedup=50, **kw)


def _said(fleet, text):
    """Sim times at which vehicle 0 said ``text`` (STATUSTEXT ground truth)."""
    return [t for t, said in fleet.vehicles[0].history if said == text]


def _goto(gcs, frame, lat, lon, z, *, change_mode=1):
    return gcs.command_int(1, 192, frame, (-1, change_mode, 0, NAN), round(lat * 1e7),
                           round(lon * 1e7), z)  # fmt: skip


def _north(cfg, d):
    return mav_sim.offset_latlon(cfg.home_lat_deg, cfg.home_lon_deg, d, 0.0)


def _wait_alt(gcs, alt_m, timeout=30.0):
    assert gcs.command(1, 511, 33, 20_000) == ACCEPTED
    p = gcs.wait("GLOBAL_POSITION_INT", lambda p: p.relative_alt >= alt_m * 1000 - 20,
                 sysid=1, timeout=timeout)  # fmt: skip
    assert p is not None, f"never reached {alt_m} m"


def _wait_disarmed(gcs, timeout=30.0):
    hb = gcs.wait("HEARTBEAT", lambda h: not h.base_mode & 128, sysid=1, timeout=timeout)
    assert hb is not None, "never disarmed"
    return hb


# ---------------------------------------------------------------------------- ArduPilot


async def test_ardupilot_streams_only_heartbeat_until_asked(udp_ports, gcs_class) -> None:
    """Real: SERIAL0 sends HEARTBEAT (1 Hz sim), TIMESYNC and once HOME_POSITION and
    GPS_GLOBAL_ORIGIN; nothing else until SET_MESSAGE_INTERVAL (ap1: 53 HEARTBEAT in 5 s)."""

    def script(gcs, fleet):
        seen = set()
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            m = gcs.m.recv_match(blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == 1:
                seen.add(m.get_type())
        assert gcs.command(1, 511, 33, 100_000) == ACCEPTED
        return seen, gcs.wait("GLOBAL_POSITION_INT", sysid=1) is not None

    (seen, streamed), _ = await _run(gcs_class, _ap(udp_ports(1)), script)
    assert seen == {"HEARTBEAT"}
    assert streamed


async def test_ardupilot_arming_waits_for_boot_and_refuses_with_failed(
    udp_ports, gcs_class
) -> None:
    """Real: "Arm: System not initialised" / PreArm -> FAILED (4) until ~41.5 sim s (EKF3
    using GPS); takeoff while disarmed -> FAILED; after boot GUIDED + arm -> ACCEPTED."""

    def script(gcs, fleet):
        early = gcs.command(1, 400, 1)
        takeoff = gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 10)
        wait_ready(gcs, 1)
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        return early, takeoff, gcs.command(1, 400, 1), fleet.state(0).sim_time_s

    cfg = mav_sim.EmulatorConfig(autopilot="ardupilot", port=udp_ports(1), speedup=10)
    (early, takeoff, armed, t), _ = await _run(gcs_class, cfg, script)
    assert (early, takeoff, armed) == (FAILED, FAILED, ACCEPTED)
    assert t >= 41.5


async def test_ardupilot_disarms_10_s_after_arming_without_takeoff(udp_ports, gcs_class) -> None:
    """Real: "Arming motors" 41.83 -> "Disarming motors" 51.83 (DISARM_DELAY 10 s sim)."""

    def script(gcs, fleet):
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        _wait_disarmed(gcs)

    _, fleet = await _run(gcs_class, _ap(udp_ports(1), boot_s=0), script)
    (armed,), (disarmed,) = _said(fleet, "Arming motors"), _said(fleet, "Disarming motors")
    assert disarmed - armed == pytest.approx(10.0, abs=1e-6)


async def test_ardupilot_position_target_on_the_ground_does_not_take_off(
    udp_ports, gcs_class
) -> None:
    """Real: armed in GUIDED, DO_REPOSITION (ACCEPTED) and SET_POSITION_TARGET_GLOBAL_INT
    while landed: max altitude 0.00, disarmed 10 s after arming; even disarmed the
    DO_REPOSITION is ACCEPTED."""
    cfg = _ap(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 100.0)

    def script(gcs, fleet):
        assert _goto(gcs, 6, lat, lon, 15.0) == ACCEPTED  # disarmed
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert _goto(gcs, 6, lat, lon, 15.0) == ACCEPTED
        gcs.m.mav.set_position_target_global_int_send(
            0, 1, 1, 6, 0x0DF8, round(lat * 1e7), round(lon * 1e7), 15.0, 0, 0, 0, 0, 0, 0, 0, 0
        )
        assert gcs.command(1, 511, 33, 20_000) == ACCEPTED
        alts = []
        while (p := gcs.wait("GLOBAL_POSITION_INT", sysid=1, timeout=1)) is not None:
            alts.append(p.relative_alt)
            if not fleet.state(0).armed:
                break
        return max(alts)

    max_alt, fleet = await _run(gcs_class, cfg, script)
    assert max_alt == 0
    (armed,), (disarmed,) = _said(fleet, "Arming motors"), _said(fleet, "Disarming motors")
    assert disarmed - armed == pytest.approx(10.0, abs=1e-6)


async def test_ardupilot_goto_right_after_takeoff_cancels_the_takeoff(udp_ports, gcs_class) -> None:
    """Real (issue 8): NAV_TAKEOFF and DO_REPOSITION ACKed in the same millisecond; it never
    leaves the ground (ON_GROUND for the ~2.5 s motor spool-up, which the goto ends) and
    disarms 10.00 s after arming."""
    cfg = _ap(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 100.0)

    def script(gcs, fleet):
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        acks = gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 15), _goto(gcs, 0, lat, lon, 599.0)
        _wait_disarmed(gcs)
        return acks

    acks, fleet = await _run(gcs_class, cfg, script)
    assert acks == (ACCEPTED, ACCEPTED)
    truth = fleet.state(0)
    assert truth.relative_alt_m == 0.0 and truth.north_m == 0.0 and not truth.armed
    (armed,), (disarmed,) = _said(fleet, "Arming motors"), _said(fleet, "Disarming motors")
    assert disarmed - armed == pytest.approx(10.0, abs=1e-6)


async def test_ardupilot_goto_during_the_climb_is_flown(udp_ports, gcs_class) -> None:
    """Real: take-off to 15 m, DO_REPOSITION at 5 m: it goes on climbing and arrives at the
    target at 15 m (landed_state TAKEOFF -> IN_AIR at the goto)."""
    cfg = _ap(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 100.0)

    def script(gcs, fleet):
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 15) == ACCEPTED
        _wait_alt(gcs, 5.0)
        assert fleet.state(0).landed_state == M.MAV_LANDED_STATE_TAKEOFF
        assert _goto(gcs, 6, lat, lon, 15.0) == ACCEPTED
        x = round(lat * 1e7)
        far = gcs.wait("GLOBAL_POSITION_INT", lambda p: p.lat == x and p.relative_alt > 14_900,
                       sysid=1)  # fmt: skip
        return far is not None

    arrived, fleet = await _run(gcs_class, cfg, script)
    assert arrived
    assert fleet.state(0).landed_state == M.MAV_LANDED_STATE_IN_AIR


async def test_ardupilot_refusal_codes(udp_ports, gcs_class) -> None:
    """Real: COMMAND_LONG DO_REPOSITION UNSUPPORTED (3); COMMAND_INT frame 1 DENIED (2) with
    "Unknown mavlink coordinate frame 1"; frames 0, 3, 5, 6, 10, 11 ACCEPTED; DO_REPOSITION
    in LOITER without CHANGE_MODE DENIED, with it ACCEPTED -> GUIDED; unknown mode FAILED
    (4); disarm and NAV_TAKEOFF in the air FAILED; SET_MESSAGE_INTERVAL of an id it cannot
    send DENIED + "No ap_message for mavlink id (230)"; REQUEST_MESSAGE of one FAILED."""
    cfg = _ap(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 50.0)

    def script(gcs, fleet):
        home = cfg.home_alt_m
        got = {
            "long": gcs.command(1, 192, -1, 1, 0, 0, lat, lon, home + 10),
            "frame1": _goto(gcs, 1, lat, lon, 10.0),
            "frames": [_goto(gcs, f, lat, lon, 10.0) for f in (0, 3, 5, 6, 10, 11)],
            "mode99": gcs.command(1, 176, 1, 99),
            "interval230": gcs.command(1, 511, 230, 100_000),
            "request12345": gcs.command(1, 512, 12345),
            "request_heartbeat": gcs.command(1, 512, 0),
        }
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 10) == ACCEPTED
        _wait_alt(gcs, 10.0)
        got["disarm_air"] = gcs.command(1, 400, 0)
        got["takeoff_air"] = gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 20)
        assert gcs.command(1, 176, 1, LOITER) == ACCEPTED
        got["loiter_no_change"] = _goto(gcs, 6, lat, lon, 10.0, change_mode=0)
        got["loiter_change"] = _goto(gcs, 6, lat, lon, 10.0, change_mode=1)
        got["mode_after"] = fleet.state(0).mode
        return got

    got, fleet = await _run(gcs_class, cfg, script)
    assert got == {
        "long": UNSUPPORTED,
        "frame1": DENIED,
        "frames": [ACCEPTED] * 6,
        "mode99": FAILED,
        "interval230": DENIED,
        "request12345": FAILED,
        "request_heartbeat": ACCEPTED,
        "disarm_air": FAILED,
        "takeoff_air": FAILED,
        "loiter_no_change": DENIED,
        "loiter_change": ACCEPTED,
        "mode_after": "GUIDED",
    }
    assert _said(fleet, "Unknown mavlink coordinate frame 1")
    assert _said(fleet, "No ap_message for mavlink id (230)")


async def test_ardupilot_battery_reset_sets_the_remaining_charge_at_once(
    udp_ports, gcs_class
) -> None:
    """Real: MAV_CMD_BATTERY_RESET (42651) param1 mask 1, param2 40 -> ACCEPTED, remaining 40
    in the next BATTERY_STATUS (0.03 wall s), consumed 1979 of 3300 mAh; mask 2 (no such
    battery) ACCEPTED, nothing changes; it works while flying too."""

    def script(gcs, fleet):
        cap = fleet.vehicles[0].params["BATT_CAPACITY"]
        assert gcs.command(1, 511, 147, 20_000) == ACCEPTED
        acks = [gcs.command(1, 42651, 1, 40.0), gcs.command(1, 42651, 2, 90.0)]
        # (40 or 41: the emulated FC charger goes on charging a landed, disarmed vehicle)
        b = gcs.wait("BATTERY_STATUS", lambda b: b.battery_remaining in (40, 41), sysid=1)
        return acks, b.current_consumed, cap

    (acks, consumed, cap), fleet = await _run(gcs_class, _ap(udp_ports(1), boot_s=0), script)
    assert acks == [ACCEPTED, ACCEPTED]
    assert consumed == pytest.approx(0.6 * cap, rel=0.01)
    assert fleet.state(0).soc_percent == pytest.approx(40.0, abs=0.1)


async def test_ardupilot_low_battery_failsafe_switches_to_rtl(udp_ports, gcs_class) -> None:
    """Real: BATT_LOW_MAH 1000, BATT_FS_LOW_ACT 2: "Battery 1 is low 12.60V used 2300 mAh",
    "Battery Failsafe", mode RTL as soon as the remaining charge <= 1000 mAh; the GCS can
    then send GUIDED / a goto again (ACCEPTED, mode GUIDED)."""
    cfg = _ap(udp_ports(1), boot_s=0, soh=(0.5,))
    lat, lon = _north(cfg, 3000.0)

    def script(gcs, fleet):
        cap = fleet.vehicles[0].params["BATT_CAPACITY"]
        assert gcs.set_param(1, "BATT_LOW_MAH", 0.9 * cap) is not None
        assert gcs.set_param(1, "BATT_FS_LOW_ACT", 2) is not None
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 10) == ACCEPTED
        _wait_alt(gcs, 10.0)
        assert _goto(gcs, 6, lat, lon, 10.0) == ACCEPTED
        rtl = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == RTL, sysid=1, timeout=60)
        back = _goto(gcs, 6, lat, lon, 10.0)
        return rtl is not None, back, fleet.state(0).mode, cap

    (rtl, back, mode, cap), fleet = await _run(gcs_class, cfg, script)
    assert rtl and (back, mode) == (ACCEPTED, "GUIDED")
    (t_fs,) = _said(fleet, "Battery Failsafe")
    (low,) = [text for _, text in fleet.vehicles[0].history if text.startswith("Battery 1 is low")]
    assert int(low.split("used ")[1].split()[0]) == pytest.approx(0.1 * cap, abs=1)
    assert (t_fs, "RTL") in fleet.vehicles[0].mode_log


async def test_ardupilot_reports_critical_from_a_battery_failsafe_until_a_reset(
    udp_ports, gcs_class
) -> None:
    """Real (ArduCopter SITL 90700977, 1 % left): "Battery 1 is critical 12.60V used 9800
    mAh", "Battery Failsafe", LAND, and HEARTBEAT system_status MAV_STATE_CRITICAL (5) from
    then on, in the air and on the ground ("PreArm: Battery failsafe"); not EMERGENCY: the
    vehicle still navigates. MAV_CMD_BATTERY_RESET clears it."""
    cfg = _ap(udp_ports(1), boot_s=0, soh=(0.5,))

    def script(gcs, fleet):
        cap = fleet.vehicles[0].params["BATT_CAPACITY"]
        assert gcs.set_param(1, "BATT_CRT_MAH", 0.95 * cap) is not None
        assert gcs.set_param(1, "BATT_FS_CRT_ACT", 1) is not None  # LAND
        before = gcs.wait("HEARTBEAT", sysid=1)
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 10) == ACCEPTED
        critical = gcs.wait("HEARTBEAT", lambda h: h.system_status == 5, sysid=1, timeout=60)
        down = gcs.wait("HEARTBEAT", lambda h: not h.base_mode & 128, sysid=1, timeout=60)
        assert gcs.command(1, 42651, 1, 90.0) == ACCEPTED
        after = gcs.wait("HEARTBEAT", lambda h: h.system_status != 5, sysid=1, timeout=10)
        return before.system_status, critical, down, after

    (before, critical, down, after), fleet = await _run(gcs_class, cfg, script)
    assert before == 3  # STANDBY
    assert critical is not None and critical.custom_mode == 9  # LAND, and CRITICAL
    assert down is not None and down.system_status == 5  # still CRITICAL on the ground
    assert after is not None and after.system_status == 3 and not fleet.state(0).lost


async def test_ardupilot_rtl_climbs_to_rtl_alt_away_from_home(udp_ports, gcs_class) -> None:
    """Real: RTL from 150 m out at 8 m climbs to 15 m (RTL_ALT 1500) before returning; at
    home it does not climb (RTL_CONE_SLOPE); loiters RTL_LOIT_TIME 5 s, lands, disarms 2 s
    after touchdown and stays in RTL."""
    cfg = _ap(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 150.0)

    def script(gcs, fleet):
        assert gcs.command(1, 176, 1, GUIDED) == ACCEPTED
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 8) == ACCEPTED
        _wait_alt(gcs, 8.0)
        assert _goto(gcs, 6, lat, lon, 8.0) == ACCEPTED
        gcs.wait("GLOBAL_POSITION_INT", lambda p: p.lat == round(lat * 1e7), sysid=1)
        assert gcs.command(1, 20) == ACCEPTED
        alts = []
        while (p := gcs.wait("GLOBAL_POSITION_INT", sysid=1, timeout=1)) is not None:
            alts.append(p.relative_alt / 1000)
            if p.relative_alt < 100 and not fleet.state(0).armed:
                break
        return max(alts), _wait_disarmed(gcs).custom_mode

    (max_alt, mode), fleet = await _run(gcs_class, cfg, script)
    assert max_alt == pytest.approx(15.0, abs=0.05) and mode == RTL
    (touch,), (disarm,) = _said(fleet, "SIM Hit ground"), _said(fleet, "Disarming motors")[-1:]
    assert disarm - touch == pytest.approx(2.0, abs=1e-6)


async def test_ardupilot_tcp_serves_one_client_per_port(gcs_class) -> None:
    """Real: each TCP serial port serves one client; a second one is accepted by the kernel
    and gets no data (0 messages) until the first disconnects."""
    base = free_tcp_port_block(13)
    cfg = mav_sim.EmulatorConfig(autopilot="ardupilot", tcp_port=base, speedup=10)
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        assert fleet.endpoints[0].pymavlink_url == f"tcp:127.0.0.1:{base}"
        assert fleet.endpoints[0].serial1_url == f"tcp:127.0.0.1:{base + 2}"

        def script():
            first = gcs_class(f"tcp:127.0.0.1:{base}")
            second = gcs_class(f"tcp:127.0.0.1:{base}")
            serial1 = gcs_class(f"tcp:127.0.0.1:{base + 2}")
            try:
                got_first = first.wait("HEARTBEAT", sysid=1, timeout=5) is not None
                got_second = second.wait("HEARTBEAT", sysid=1, timeout=1.5) is not None
                got_serial1 = serial1.wait("HEARTBEAT", sysid=1, timeout=5) is not None
                first.close()
                after = second.wait("HEARTBEAT", sysid=1, timeout=5) is not None
                return got_first, got_second, got_serial1, after
            finally:
                second.close()
                serial1.close()

        got = await asyncio.wait_for(asyncio.to_thread(script), 60)
    assert got == (True, False, True, True)


# ---------------------------------------------------------------------------- PX4


async def test_px4_repositions_only_in_frame_global_int(udp_ports, gcs_class) -> None:
    """Real (main 02e73e3b): COMMAND_INT DO_REPOSITION frames 0, 1, 3, 6, 10, 11 -> result 9
    (COMMAND_UNSUPPORTED_MAV_FRAME), frame 5 -> ACCEPTED; COMMAND_LONG -> ACCEPTED."""
    cfg = _px4(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 50.0)

    def script(gcs, fleet):
        z = cfg.home_alt_m + 10
        bad = [_goto(gcs, f, lat, lon, z) for f in (0, 1, 3, 6, 10, 11)]
        return bad, _goto(gcs, 5, lat, lon, z), gcs.command(1, 192, -1, 1, 0, NAN, lat, lon, z)

    (bad, good, long_), _ = await _run(gcs_class, cfg, script)
    assert bad == [FRAME_9] * 6 and good == ACCEPTED and long_ == ACCEPTED


async def test_px4_refusal_codes(udp_ports, gcs_class) -> None:
    """Real: arm before the estimator is ready -> TEMPORARILY_REJECTED (1); disarm in the
    air -> 1; MAV_CMD_BATTERY_RESET -> UNSUPPORTED (3); SET_MESSAGE_INTERVAL of 193 or of a
    HEARTBEAT -> FAILED (4); REQUEST_MESSAGE 12345 -> DENIED (2); NAV_TAKEOFF while flying
    -> ACCEPTED."""
    cfg = mav_sim.EmulatorConfig(autopilot="px4", port=udp_ports(1), speedup=2)  # 4.5 s boot

    def script(gcs, fleet):
        got = {"early_arm": gcs.command(1, 400, 1)}
        got["battery_reset"] = gcs.command(1, 42651, 1, 50)
        got["interval193"] = gcs.command(1, 511, 193, 100_000)
        got["interval0"] = gcs.command(1, 511, 0, 500_000)
        got["request12345"] = gcs.command(1, 512, 12345)
        got["request_heartbeat"] = gcs.command(1, 512, 0)
        wait_ready(gcs, 1)
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, *[NAN] * 6, cfg.home_alt_m + 10) == ACCEPTED
        _wait_alt(gcs, 10.0)
        got["disarm_air"] = gcs.command(1, 400, 0)
        got["takeoff_air"] = gcs.command(1, 22, *[NAN] * 6, cfg.home_alt_m + 20)
        return got

    got, _ = await _run(gcs_class, cfg, script)
    assert got == {
        "early_arm": TEMP,
        "battery_reset": UNSUPPORTED,
        "interval193": FAILED,
        "interval0": FAILED,
        "request12345": DENIED,
        "request_heartbeat": ACCEPTED,
        "disarm_air": TEMP,
        "takeoff_air": ACCEPTED,
    }


async def test_px4_disarms_10_s_after_arming_without_takeoff(udp_ports, gcs_class) -> None:
    """Real: armed, no take-off: "Disarmed by auto preflight disarming" 10.02 s later
    (COM_DISARM_PRFLT 10)."""

    def script(gcs, fleet):
        assert gcs.command(1, 400, 1) == ACCEPTED
        _wait_disarmed(gcs)

    _, fleet = await _run(gcs_class, _px4(udp_ports(1), boot_s=0), script)
    (armed,) = _said(fleet, "Armed by external command")
    (disarmed,) = _said(fleet, "Disarmed by auto preflight disarming")
    assert disarmed - armed == pytest.approx(10.0, abs=1e-6)


async def test_px4_takeoff_then_an_immediate_reposition_drops_the_reposition(
    udp_ports, gcs_class
) -> None:
    """Real: NAV_TAKEOFF and DO_REPOSITION (frame 5) in the same millisecond: mode AUTO.LOITER,
    it climbs to the take-off altitude over the spot and stays there (seen at 5x; at 4x under
    load the reposition won instead: timing decides, the emulator keeps the harder case)."""
    cfg = _px4(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 100.0)

    def script(gcs, fleet):
        assert gcs.command(1, 400, 1) == ACCEPTED
        z = cfg.home_alt_m + 15
        acks = gcs.command(1, 22, *[NAN] * 6, z), _goto(gcs, 5, lat, lon, z)
        _wait_alt(gcs, 15.0)
        gcs.wait("HEARTBEAT", lambda h: False, sysid=1, timeout=1.0)  # 50 sim s pass
        return acks

    acks, fleet = await _run(gcs_class, cfg, script)
    truth = fleet.state(0)
    assert acks == (ACCEPTED, ACCEPTED)
    assert truth.mode == "AUTO.LOITER" and truth.armed
    assert truth.relative_alt_m == pytest.approx(15.0) and abs(truth.north_m) < 1e-6


async def test_px4_reposition_on_the_ground_takes_off(udp_ports, gcs_class) -> None:
    """Real: armed on the ground, DO_REPOSITION frame 5 -> ACCEPTED, AUTO.LOITER, "Takeoff
    detected", IN_AIR, flies towards the target; disarmed it is ACCEPTED and ignored."""
    cfg = _px4(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 100.0)

    def script(gcs, fleet):
        z = cfg.home_alt_m + 15
        assert _goto(gcs, 5, lat, lon, z) == ACCEPTED
        ignored = fleet.state(0).north_m == 0.0 and not fleet.state(0).armed
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert _goto(gcs, 5, lat, lon, z) == ACCEPTED
        assert gcs.command(1, 511, 33, 20_000) == ACCEPTED
        far = gcs.wait("GLOBAL_POSITION_INT", lambda p: p.lat == round(lat * 1e7), sysid=1)
        return ignored, far is not None

    (ignored, arrived), fleet = await _run(gcs_class, cfg, script)
    assert ignored and arrived
    assert fleet.state(0).landed_state == M.MAV_LANDED_STATE_IN_AIR
    assert _said(fleet, "Takeoff detected")


async def test_px4_rtl_climbs_to_30_m_lands_disarms_and_holds(udp_ports, gcs_class) -> None:
    """Real: AUTO.RTL climbs 15 -> 30 m (RTL_RETURN_ALT) before returning, LANDING, touchdown,
    "Disarmed by landing" (COM_DISARM_LAND 2 s), then mode AUTO.LOITER."""
    cfg = _px4(udp_ports(1), boot_s=0)
    lat, lon = _north(cfg, 100.0)

    def script(gcs, fleet):
        z = cfg.home_alt_m + 15
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, *[NAN] * 6, z) == ACCEPTED
        _wait_alt(gcs, 15.0)
        assert _goto(gcs, 5, lat, lon, z) == ACCEPTED
        gcs.wait("GLOBAL_POSITION_INT", lambda p: p.lat == round(lat * 1e7), sysid=1)
        assert gcs.command(1, 20) == ACCEPTED
        alts = []
        while (p := gcs.wait("GLOBAL_POSITION_INT", sysid=1, timeout=1)) is not None:
            alts.append(p.relative_alt / 1000)
            if p.relative_alt < 100 and not fleet.state(0).armed:
                break
        return max(alts), _wait_disarmed(gcs).custom_mode

    (max_alt, mode), fleet = await _run(gcs_class, cfg, script)
    assert max_alt == pytest.approx(30.0, abs=0.05) and mode == PX4_LOITER
    (touch,), (disarm,) = _said(fleet, "Landing detected"), _said(fleet, "Disarmed by landing")
    assert disarm - touch == pytest.approx(2.0, abs=1e-6)


async def test_px4_low_battery_holds_then_returns_then_lands(udp_ports, gcs_class) -> None:
    """Real (COM_LOW_BAT_ACT 3, the SITL default): "Low battery" at 15 %, "Critical battery",
    "Failsafe activated: entering Hold for 5 seconds", then RTL; at the emergency level
    (5 %) it lands where it is."""
    cfg = _px4(udp_ports(1), boot_s=0, soh=(0.5,), initial_soc_percent=16.0)
    lat, lon = _north(cfg, 5000.0)

    def script(gcs, fleet):
        z = cfg.home_alt_m + 10
        assert gcs.command(1, 400, 1) == ACCEPTED
        assert gcs.command(1, 22, *[NAN] * 6, z) == ACCEPTED
        _wait_alt(gcs, 10.0)
        assert _goto(gcs, 5, lat, lon, z) == ACCEPTED
        land = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == PX4_LAND, sysid=1, timeout=60)
        return land is not None

    landed, fleet = await _run(gcs_class, cfg, script)
    assert landed
    low, crit = _said(fleet, "Low battery"), _said(fleet, "Critical battery")
    (hold,) = _said(fleet, "Failsafe activated: entering Hold for 5 seconds")
    assert low and crit and hold == crit[0]
    modes = [mode for _, mode in fleet.vehicles[0].mode_log]
    assert modes[-3:] == ["AUTO.LOITER", "AUTO.RTL", "AUTO.LAND"]


async def test_px4_gcs_loss_failsafe_when_enabled(udp_ports, gcs_class) -> None:
    """Real: NAV_DLL_ACT 2 (default 0: off): COM_DL_LOSS_T (10 x speed factor in SITL) after
    the last GCS HEARTBEAT "Failsafe activated", Hold 5 s, RTL; "GCS connection regained"
    when heartbeats return, the mode stays RTL."""
    cfg = _px4(udp_ports(1), boot_s=0)

    def script(gcs, fleet):
        assert gcs.set_param(1, "NAV_DLL_ACT", 2) is not None
        assert gcs.set_param(1, "COM_DL_LOSS_T", 20) is not None
        gcs.m.mav.heartbeat_send(6, 8, 0, 0, 4)
        assert gcs.command(1, 400, 1) == ACCEPTED
        seen = fleet.vehicles[0].gcs_last_t
        assert gcs.command(1, 22, *[NAN] * 6, cfg.home_alt_m + 10) == ACCEPTED
        rtl = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == PX4_RTL, sysid=1, timeout=20)
        gcs.m.mav.heartbeat_send(6, 8, 0, 0, 4)
        regained = gcs.wait("STATUSTEXT", lambda t: "regained" in t.text, sysid=1)
        return rtl is not None, regained is not None, seen

    (rtl, regained, seen), fleet = await _run(gcs_class, cfg, script)
    assert rtl and regained
    (hold,) = _said(fleet, "Failsafe activated: entering Hold for 5 seconds")
    assert hold - seen == pytest.approx(20.0, abs=1e-6)
    assert (hold + 5.0, "AUTO.RTL") in fleet.vehicles[0].mode_log


# ---------------------------------------------------------------------------- injections


async def test_injections_at_chosen_times(udp_ports, gcs_class) -> None:
    """``fleet.inject``: a mode change by someone else, a battery failsafe, a disarm in the
    air and a GCS-loss failsafe, each at its sim time, on the chosen vehicle only."""
    cfg = mav_sim.EmulatorConfig(
        n_vehicles=3, autopilot="ardupilot", port=udp_ports(1), speedup=50, boot_s=0
    )

    def setup(fleet):
        t = fleet.sim_time_s()
        fleet.inject(0, "mode", "RTL", at_s=t + 60)
        fleet.inject(1, "battery_failsafe", at_s=t + 60)
        fleet.inject(2, "disarm", at_s=t + 60)

    def script(gcs, fleet):
        for sysid in (1, 2, 3):
            assert gcs.command(sysid, 176, 1, GUIDED) == ACCEPTED
            assert gcs.command(sysid, 400, 1) == ACCEPTED
            assert gcs.command(sysid, 22, 0, 0, 0, 0, 0, 0, 10) == ACCEPTED
        rtl = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == RTL, sysid=1, timeout=10)
        lost = gcs.wait("HEARTBEAT", lambda h: h.system_status == 6, sysid=3, timeout=10)
        return rtl is not None, lost is not None, fleet.sim_time_s()

    (rtl, lost, _), fleet = await _run(gcs_class, cfg, script, setup=setup)
    assert rtl and lost
    t0 = fleet.vehicles[0].mode_log[-1][0]
    assert fleet.vehicles[0].mode_log[-1][1] == "RTL"
    assert [t for t, text in fleet.vehicles[1].history if text == "Battery Failsafe"] == [t0]
    assert any(text.startswith("EMERGENCY") for _, text in fleet.vehicles[2].history)
    assert fleet.state(1).mode == "RTL" and fleet.state(2).lost and not fleet.state(0).lost
    with pytest.raises(ValueError, match="unknown injection 'melt'"):
        fleet.inject(0, "melt")
    with pytest.raises(ValueError, match="'WARP'"):
        fleet.inject(0, "mode", "WARP")


async def test_injected_acks_and_silence(udp_ports, gcs_class) -> None:
    """``inject("ack", ...)``: the next command gets TEMPORARILY_REJECTED and is not executed;
    IN_PROGRESS comes before the final ACK; ``inject("silence", s)`` stops every answer."""
    cfg = _ap(udp_ports(1), boot_s=0)

    def setup(fleet):
        fleet.inject(0, "ack", M.MAV_RESULT_TEMPORARILY_REJECTED, 400)
        fleet.inject(0, "ack", M.MAV_RESULT_IN_PROGRESS, 176)

    def script(gcs, fleet):
        rejected = gcs.command(1, 400, 1)
        armed_after_reject = fleet.state(0).armed
        gcs.m.mav.command_long_send(1, 1, 176, 0, 1, GUIDED, 0, 0, 0, 0, 0)
        acks = []
        while a := gcs.wait("COMMAND_ACK", lambda a: a.command == 176, sysid=1, timeout=1):
            acks.append(a.result)
        fleet.inject(0, "silence", 100.0)
        silent = gcs.command(1, 400, 1, timeout=0.5)
        return rejected, armed_after_reject, acks, silent

    (rejected, armed, acks, silent), _ = await _run(gcs_class, cfg, script, setup=setup)
    assert rejected == TEMP and not armed
    assert acks == [M.MAV_RESULT_IN_PROGRESS, ACCEPTED]
    assert silent is None


async def test_emulator_runs_on_a_shared_clock(udp_ports) -> None:
    """``EmulatedFleet(config, clock=...)``: vehicle time is the given clock's ``now()``."""

    class Clock:
        speedup = 10.0

        def __init__(self) -> None:
            self.t0 = time.monotonic()

        def now(self) -> float:
            return 1000.0 + (time.monotonic() - self.t0) * self.speedup

    clock = Clock()
    cfg = _px4(udp_ports(1), boot_s=0)
    async with mav_sim.EmulatedFleet(cfg, clock=clock) as fleet:
        await asyncio.sleep(0.2)
        t_vehicle = fleet.state(0).sim_time_s
        t_clock = clock.now()
    assert t_vehicle == pytest.approx(t_clock, abs=0.5) and t_vehicle > 1000.0
    with pytest.raises(TypeError, match="clock"):
        mav_sim.EmulatedFleet(cfg, clock=object())
