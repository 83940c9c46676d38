"""The mission protocol against the emulator, from a plain pymavlink ground station and from
the controller's link: upload (lost requests, repeats, items out of order, fences refused),
download, AUTO / AUTO.MISSION flying the legs and landing at the end, a jump to a later leg,
and the mission modes refused without a mission."""

from __future__ import annotations

import asyncio
import math

import pytest

import mav_sim
from fleet_controller.core.errors import CommandRejected
from fleet_controller.core.geo import destination
from fleet_controller.core.vehicle import Waypoint
from fleet_controller.transports.mavlink import MavlinkVehicle

pytestmark = [pytest.mark.asyncio, pytest.mark.network]

ACCEPTED, DENIED = 0, 2
MISSION_ACCEPTED, MISSION_UNSUPPORTED, MISSION_INVALID_SEQUENCE = 0, 3, 13
WAYPOINT, LAND, FRAME_REL = 16, 21, 6


def _vehicle(fleet: mav_sim.EmulatedFleet) -> MavlinkVehicle:
    return MavlinkVehicle.from_url(fleet.endpoints[0].pymavlink_url)


async def _in_thread(fn, *args):
    return await asyncio.wait_for(asyncio.to_thread(fn, *args), 60)


def _item(gcs, seq: int, lat: float, lon: float, alt: float, command: int = WAYPOINT):
    gcs.m.mav.mission_item_int_send(
        1, 1, seq, FRAME_REL, command, 0, 1, 0, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), alt
    )


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_upload_survives_repeats_and_refuses_bad_input(
    udp_ports, gcs_class, autopilot: str
) -> None:
    cfg = mav_sim.EmulatorConfig(autopilot=autopilot, port=udp_ports(1), boot_s=0.0)
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        url = fleet.endpoints[0].pymavlink_url
        lat, lon = cfg.home_lat_deg, cfg.home_lon_deg

        def script():
            gcs = gcs_class(url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                out = {}
                # a fence is not stored
                gcs.m.mav.mission_count_send(1, 1, 2, 1)
                out["fence"] = gcs.wait("MISSION_ACK", sysid=1).type
                gcs.m.mav.mission_count_send(1, 1, 3)
                out["first"] = gcs.wait("MISSION_REQUEST_INT", sysid=1).seq
                gcs.m.mav.mission_count_send(1, 1, 3)  # a repeated COUNT starts over
                out["again"] = gcs.wait("MISSION_REQUEST_INT", sysid=1).seq
                _item(gcs, 0, lat, lon, 20)
                out["next"] = gcs.wait("MISSION_REQUEST_INT", sysid=1).seq
                _item(gcs, 0, lat, lon, 20)  # a repeat: item 1 is asked for again
                out["repeat"] = gcs.wait("MISSION_REQUEST_INT", sysid=1).seq
                _item(gcs, 1, lat + 1e-3, lon, 20)
                gcs.wait("MISSION_REQUEST_INT", sysid=1)
                _item(gcs, 2, lat, lon, 0, LAND)
                out["ack"] = gcs.wait("MISSION_ACK", sysid=1).type
                # a download gives the items back
                gcs.m.mav.mission_request_list_send(1, 1)
                out["count"] = gcs.wait("MISSION_COUNT", sysid=1).count
                gcs.m.mav.mission_request_int_send(1, 1, 2)
                out["item2"] = gcs.wait("MISSION_ITEM_INT", sysid=1).command
                # an item from the future ends an upload with INVALID_SEQUENCE
                gcs.m.mav.mission_count_send(1, 1, 2)
                gcs.wait("MISSION_REQUEST_INT", sysid=1)
                _item(gcs, 1, lat, lon, 20)
                out["future"] = gcs.wait("MISSION_ACK", sysid=1).type
                return out
            finally:
                gcs.close()

        out = await _in_thread(script)
        assert out == {
            "fence": MISSION_UNSUPPORTED,
            "first": 0,
            "again": 0,
            "next": 1,
            "repeat": 1,
            "ack": MISSION_ACCEPTED,
            "count": 3,
            "item2": LAND,
            "future": MISSION_INVALID_SEQUENCE,
        }
        v = fleet.vehicles[0]
        assert [it.command for it in v.mission] == [WAYPOINT, WAYPOINT, LAND]  # the good one


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_link_flies_a_mission_that_lands_by_itself(udp_ports, autopilot: str) -> None:
    """Upload, take off, start: the vehicle flies to the customer, home and lands with no
    further command; a jump to the home leg turns it at once (an abort)."""
    cfg = mav_sim.EmulatorConfig(autopilot=autopilot, speedup=100.0, boot_s=0.0, port=udp_ports(1))
    async with mav_sim.EmulatedFleet(cfg) as fleet, _vehicle(fleet) as v:
        await v.wait_ready()
        with pytest.raises(CommandRejected):  # no mission yet: the mode is refused
            await v.start_mission()
        home = v.home
        far = destination(home, 90.0, 600.0)
        legs = [
            Waypoint(*far, 20.0),
            Waypoint(home[0], home[1], 5.0),
            Waypoint(home[0], home[1], 0.0, land=True),
        ]
        await v.upload_mission(legs)
        assert await v.refresh_mission_index() == 0  # the upload made leg 0 current
        await v.arm()
        await v.takeoff(20.0)
        while v.position is None or v.position.relative_alt_m < 19.0:
            await asyncio.sleep(0.02)
        await v.start_mission()
        farthest, turned_at = 0.0, None
        seen_legs = []
        while True:
            st = fleet.state(0)
            d = math.hypot(st.north_m, st.east_m)
            farthest = max(farthest, d)
            if v.mission_index is not None and v.mission_index not in seen_legs:
                seen_legs.append(v.mission_index)
            if turned_at is None and d > 300.0:
                await v.set_mission_index(1)  # abort: home now
                turned_at = d
            if not st.armed and st.relative_alt_m < 0.01 and 2 in seen_legs:
                break
            await asyncio.sleep(0.01)
        assert st.mode == fleet.vehicles[0].profile.mission_mode
        assert math.hypot(st.north_m, st.east_m) < 0.5  # landed at home
        assert farthest < 340.0  # turned at once, far short of the customer
        assert seen_legs == [0, 1, 2]
        reached = [t for _, t in fleet.vehicles[0].history if "Landing" in t or "Hit" in t]
        assert reached


async def test_a_mission_finishes_alone_after_its_ground_station_goes(udp_ports) -> None:
    """The point of flying missions: nobody commands anything after the start."""
    cfg = mav_sim.EmulatorConfig(autopilot="px4", speedup=200.0, boot_s=0.0, port=udp_ports(1))
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        async with MavlinkVehicle.from_url(fleet.endpoints[0].pymavlink_url) as v:
            await v.wait_ready()
            home = v.home
            far = destination(home, 0.0, 900.0)
            await v.upload_mission(
                [Waypoint(*far, 15.0), Waypoint(home[0], home[1], 0.0, land=True)]
            )
            await v.arm()
            await v.takeoff(15.0)
            while v.position is None or v.position.relative_alt_m < 14.0:
                await asyncio.sleep(0.02)
            await v.start_mission()
        # the link is closed: the vehicle flies on
        for _ in range(3000):
            st = fleet.state(0)
            if not st.armed and st.relative_alt_m < 0.01:
                break
            await asyncio.sleep(0.01)
        assert not st.armed and not st.lost
        assert math.hypot(st.north_m, st.east_m) < 0.5
        assert any(h[1] == "Landing detected" for h in fleet.vehicles[0].history)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_the_sitl_mission_script_sees_what_real_autopilots_say(
    udp_ports, autopilot: str
) -> None:
    """The script of the SITL mission tests (``tests/test_sitl_vehicles.py``) against the
    personality: the same MISSION_CURRENT, modes and legs as real PX4 and ArduPilot."""
    from sitl_tools import check_mission, fly_mission

    cfg = mav_sim.EmulatorConfig(autopilot=autopilot, speedup=10.0, boot_s=0.0, port=udp_ports(1))
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        seen = await fly_mission(fleet.endpoints[0].pymavlink_url, 10.0)
    check_mission(autopilot, seen)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_a_mission_replaced_in_flight_turns_at_its_new_first_leg(
    udp_ports, autopilot: str
) -> None:
    """The SITL script of ``test_*_takes_a_new_mission_in_flight``, against the personality."""
    from sitl_tools import check_replan, replan_in_flight

    cfg = mav_sim.EmulatorConfig(autopilot=autopilot, speedup=10.0, boot_s=0.0, port=udp_ports(1))
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        seen = await replan_in_flight(fleet.endpoints[0].pymavlink_url, 10.0)
    check_replan(seen)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_a_delivery_mission_flies_its_way_home_after_the_release(
    udp_ports, autopilot: str
) -> None:
    """Real (ArduCopter SITL, ``test_arducopter_flies_every_leg_of_a_delivery``): after the
    release at the customer the copter flies the home leg, descending to its 2 m, and lands
    from there. The emulator released the parcel (a parameter change that advances the
    vehicle's clock) inside its own integration step, went past the home leg and landed from
    the cruise altitude."""
    from sitl_tools import check_delivery, fly_delivery

    cfg = mav_sim.EmulatorConfig(autopilot=autopilot, speedup=10.0, boot_s=0.0, port=udp_ports(1))
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        seen = await fly_delivery(fleet.endpoints[0].pymavlink_url, 10.0)
    check_delivery(seen)
