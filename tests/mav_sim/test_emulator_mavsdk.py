"""MAVSDK 4.x (native) flies every emulated vehicle 1 km out and back (PX4 personality).

Like real PX4 (main, 2026), the personality refuses DO_REPOSITION in any COMMAND_INT frame
but MAV_FRAME_GLOBAL_INT with result 9, so MAVSDK 4.1's ``goto_location`` (frame 0) fails
against it as against PX4 SITL (and MAVSDK 4.1 sometimes aborts on that ACK, "future_error:
No associated state"; tests/mav_sim/test_personalities.py checks the refusal with pymavlink).
The goto is sent in frame 5 from a second pymavlink GCS socket instead (the vehicle answers
every address that talks to it, like PX4 SITL's UDP links).
"""

from __future__ import annotations

import asyncio
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

import energy
import mav_sim

pytestmark = [pytest.mark.asyncio, pytest.mark.network]

SPEEDUP = 100.0
DISTANCE_M = 1000.0
ALT_M = 20.0


async def _wait_for(predicate, stream, timeout_s: float):
    async def scan():
        async for item in stream:
            if predicate(item):
                return item
        return None

    return await asyncio.wait_for(scan(), timeout_s)


def _goto_frame5(port: int, sysid: int, lat: float, lon: float, alt_amsl: float) -> int | None:
    """COMMAND_INT DO_REPOSITION in MAV_FRAME_GLOBAL_INT from a second GCS; its ACK result."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(0.2)
        mav = mavlink2.MAVLink(None, srcSystem=246, srcComponent=190)
        frame = mav.command_int_encode(
            sysid, 1, mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0,
            -1.0, 1.0, 0.0, 0.0, round(lat * 1e7), round(lon * 1e7), alt_amsl,
        ).pack(mav)  # fmt: skip
        parser = mavlink2.MAVLink(None)
        for _ in range(50):
            s.sendto(frame, ("127.0.0.1", port))
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_ACK" and msg.command == 192:
                    return int(msg.result)
    return None


async def _fly(system, fleet: mav_sim.EmulatedFleet, index: int) -> list[float]:
    cfg = fleet.config
    action = ActionAsync(system)
    telemetry = TelemetryAsync(system)
    await _wait_for(lambda h: h.is_home_position_ok, telemetry.subscribe_health(), 20)
    battery_start = (
        await _wait_for(lambda b: True, telemetry.subscribe_battery(), 10)
    ).remaining_percent
    await action.set_takeoff_altitude(ALT_M)
    await action.arm()
    await action.takeoff()
    await _wait_for(
        lambda p: p.relative_altitude_m > ALT_M - 0.5, telemetry.subscribe_position(), 20
    )
    lat, lon = mav_sim.offset_latlon(cfg.home_lat_deg, cfg.home_lon_deg, DISTANCE_M, 0.0)
    port = fleet.links[index].local_port
    result = await asyncio.to_thread(
        _goto_frame5, port, index + 1, lat, lon, cfg.home_alt_m + ALT_M
    )
    assert result == mavlink2.MAV_RESULT_ACCEPTED
    far = await _wait_for(
        lambda p: abs(p.latitude_deg - lat) < 2e-5 and abs(p.longitude_deg - lon) < 2e-5,
        telemetry.subscribe_position(),
        30,
    )
    assert far.relative_altitude_m == pytest.approx(ALT_M, abs=0.5)
    battery_far = (
        await _wait_for(lambda b: True, telemetry.subscribe_battery(), 10)
    ).remaining_percent
    await action.return_to_launch()
    await _wait_for(lambda a: a, telemetry.subscribe_in_air(), 10)
    await _wait_for(lambda a: not a, telemetry.subscribe_in_air(), 60)
    battery_end = (
        await _wait_for(lambda b: True, telemetry.subscribe_battery(), 10)
    ).remaining_percent
    truth = fleet.state(index)
    assert not truth.armed and not truth.lost
    assert abs(truth.north_m) < 1.0 and abs(truth.east_m) < 1.0
    return [battery_start, battery_far, battery_end, truth.soh, truth.soc_percent]


async def test_mavsdk_flies_each_vehicle_1km_and_back(udp_ports) -> None:
    n = 2
    base = udp_ports(n)
    cfg = mav_sim.EmulatorConfig(
        n_vehicles=n, autopilot="px4", base_port=base, speedup=SPEEDUP, soh=(1.0, 0.6), seed=3
    )
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(config) as drone_kit:
            for endpoint in fleet.endpoints:
                await drone_kit.add_any_connection(endpoint.mavsdk_url)
            systems = {}
            for _ in range(200):
                for s in await drone_kit.get_systems():
                    if await s.has_autopilot():
                        systems[await s.get_system_id()] = s
                if len(systems) == n:
                    break
                await asyncio.sleep(0.05)
            assert sorted(systems) == [1, 2]
            results = await asyncio.wait_for(
                asyncio.gather(*(_fly(systems[i + 1], fleet, i) for i in range(n))), 90
            )
    p_w = energy.power_w(0.0)
    for start, far, end, soh, soc_true in results:
        assert start == 100.0
        assert start > far > end
        # at least the 2 km cruise at hover power, as the energy model says
        min_drop = 2 * DISTANCE_M / 10.0 * p_w / 3600.0 / (800.0 * soh) * 100.0
        assert 100.0 - soc_true >= min_drop
        assert end == pytest.approx(soc_true, abs=1.0)
    # the weaker battery (SoH 0.6) loses more charge for the same flight
    assert results[1][4] < results[0][4]
