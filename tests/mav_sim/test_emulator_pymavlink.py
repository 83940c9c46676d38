"""A plain pymavlink script flies the ArduPilot personality as one flies ArduPilot SITL:
streams requested, pre-arm checks awaited, GUIDED, NAV_TAKEOFF, DO_REPOSITION once at
altitude, RTL; the reported SoC matches the closed form of ``energy/``."""

from __future__ import annotations

import asyncio
import math

import pytest

import energy
import mav_sim

pytestmark = [pytest.mark.asyncio, pytest.mark.network]

GUIDED = 4
TOLERANCE_PP = 0.5


def _soc(gcs, sysid: int) -> float:
    msg = gcs.wait("NAMED_VALUE_FLOAT", lambda m: m.name == "BATT_SOC", sysid=sysid)
    assert msg is not None
    return float(msg.value)


def fly_out_and_back(gcs, cfg, sysid, *, distance_m, alt_m, payload_kg, release, timeout_s):
    """The script: returns (soc_takeoff, soc_far, soc_landed, battery_remaining_landed)."""
    assert gcs.wait("HEARTBEAT", sysid=sysid) is not None
    assert gcs.command(sysid, 511, 33, 20_000) == 0  # GLOBAL_POSITION_INT at 50 Hz
    assert gcs.command(sysid, 511, 147, 50_000) == 0  # BATTERY_STATUS at 20 Hz
    assert gcs.set_param(sysid, "SIM_PAYLOAD_KG", payload_kg).param_value == payload_kg
    assert gcs.set_param(sysid, "RTL_ALT", 0.0).param_value == 0.0  # return at cruise alt
    assert gcs.set_param(sysid, "RTL_LOIT_TIME", 0.0).param_value == 0.0  # no loiter at home
    assert gcs.command(sysid, 511, 1, 100_000) == 0  # SYS_STATUS: the pre-arm health bit
    prearm = 0x10000000
    ready = gcs.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & prearm, sysid=sysid)
    assert ready is not None
    soc0 = _soc(gcs, sysid)
    assert gcs.command(sysid, 176, 1, GUIDED) == 0
    assert gcs.command(sysid, 400, 1) == 0
    assert gcs.command(sysid, 22, 0, 0, 0, 0, 0, 0, alt_m) == 0
    up = gcs.wait(  # a goto before the take-off altitude would cancel the take-off
        "GLOBAL_POSITION_INT", lambda p: p.relative_alt >= alt_m * 1000 - 5, sysid=sysid
    )
    assert up is not None
    lat, lon = mav_sim.offset_latlon(cfg.home_lat_deg, cfg.home_lon_deg, distance_m, 0.0)
    x, y = round(lat * 1e7), round(lon * 1e7)
    assert gcs.command_int(sysid, 192, 6, (-1, 1, 0, math.nan), x, y, alt_m) == 0
    far = gcs.wait(
        "GLOBAL_POSITION_INT",
        lambda p: p.lat == x and p.lon == y and abs(p.relative_alt - alt_m * 1000) < 5,
        sysid=sysid,
        timeout=timeout_s,
    )
    assert far is not None
    if release:
        assert gcs.command(sysid, 211, 1, 0) == 0  # MAV_CMD_DO_GRIPPER release
    assert gcs.command(sysid, 20) == 0  # NAV_RETURN_TO_LAUNCH
    soc_far = _soc(gcs, sysid)
    landed = gcs.wait("HEARTBEAT", lambda h: not h.base_mode & 128, sysid=sysid, timeout=timeout_s)
    assert landed is not None and landed.custom_mode == 6  # still RTL, disarmed
    battery = gcs.wait("BATTERY_STATUS", sysid=sysid)
    return soc0, soc_far, _soc(gcs, sysid), battery.battery_remaining


def closed_form(cfg, soh, soc0, *, distance_m, alt_m, payload_kg, release):
    """SoC after the script: climb and out with the parcel, back, descend."""
    v = cfg.energy.speed_m_s
    t_out = alt_m / cfg.climb_rate_m_s + distance_m / v
    t_back = distance_m / v + alt_m / cfg.descent_rate_m_s
    soc = energy.soc_after_flight(soc0, t_out, payload_kg, soh)
    return energy.soc_after_flight(soc, t_back, 0.0 if release else payload_kg, soh)


async def _run(gcs_class, cfg, flights, timeout_s):
    async with mav_sim.EmulatedFleet(cfg) as fleet:

        def script():
            url = fleet.endpoints[0].pymavlink_url
            gcs = gcs_class(url)
            try:
                return [
                    fly_out_and_back(gcs, cfg, sysid, timeout_s=timeout_s, **kw)
                    for sysid, kw in flights
                ]
            finally:
                gcs.close()

        results = await asyncio.wait_for(asyncio.to_thread(script), 120)
        truths = [fleet.state(i) for i in range(cfg.n_vehicles)]
    return results, truths


@pytest.mark.parametrize("speedup", [100.0, 1.0])
async def test_pymavlink_ardupilot_flight_soc_matches_closed_form(
    udp_ports, gcs_class, speedup
) -> None:
    if speedup == 1.0:  # short: 2 x 50 m at 5 m
        flights = [(1, dict(distance_m=50.0, alt_m=5.0, payload_kg=5.0, release=False))]
    else:  # 1 km out with a parcel and back, for each vehicle (one shared link)
        flights = [
            (1, dict(distance_m=1000.0, alt_m=20.0, payload_kg=2.0, release=False)),
            (2, dict(distance_m=1000.0, alt_m=30.0, payload_kg=5.0, release=True)),
        ]
    cfg = mav_sim.EmulatorConfig(
        n_vehicles=len(flights),
        autopilot="ardupilot",
        port=udp_ports(1),
        speedup=speedup,
        soh=(0.5, 0.8)[: len(flights)],
        seed=1,
        boot_s=None if speedup > 1 else 0.0,  # 41.5 sim s of ArduPilot boot, not at 1x
    )
    results, truths = await _run(gcs_class, cfg, flights, timeout_s=60.0)
    for (sysid, kw), (soc0, soc_far, soc_end, remaining), truth in zip(
        flights, results, truths, strict=True
    ):
        expected = closed_form(cfg, truth.soh, soc0, **kw)
        assert soc0 == pytest.approx(100.0)
        assert soc0 > soc_far > soc_end
        # the script's own latency can only add hover time (a lower SoC): at 100x on a
        # loaded 2-core machine 0.1 s of it is 10 sim s, about 1 pp with a parcel
        late_pp = TOLERANCE_PP + (2.0 if speedup > 1 else 0.0)
        assert expected - late_pp <= soc_end <= expected + 0.05, (sysid, speedup, expected)
        assert remaining == math.ceil(soc_end)  # whole percent, rounded up
        assert not truth.armed and not truth.lost and truth.relative_alt_m == 0.0
        assert truth.payload_kg == (0.0 if kw["release"] else kw["payload_kg"])
