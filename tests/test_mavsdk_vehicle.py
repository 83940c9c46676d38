"""The MAVSDK-backed Vehicle (native ``mavsdk`` 4.x) against mav_sim: the same conformance
suite as the pymavlink vehicle (PX4 personality, port per vehicle and one shared port), the
delivery flown as a mission (both personalities: the SITL mission script, the items as
uploaded), ``fleet run --vehicle-backend mavsdk`` flying a short run with missions, and the
refusal to sign."""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
from typing import Any

import pytest

mavsdk = pytest.importorskip("mavsdk")

from sitl_tools import check_mission, fly_mission_on  # noqa: E402

import mav_sim  # noqa: E402
from fleet_controller.core.config import SimConfig  # noqa: E402
from fleet_controller.core.errors import ConfigError  # noqa: E402
from fleet_controller.runtime.fleet import LiveRun  # noqa: E402
from fleet_controller.runtime.live import LiveConfig, run_live  # noqa: E402
from fleet_controller.testing import check_vehicle  # noqa: E402
from fleet_controller.transports.mavsdk import MavsdkNetwork, mavsdk_url  # noqa: E402

pytestmark = pytest.mark.network
SPEEDUP = 100.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Rig:
    """An emulated fleet that a test can stop in the middle (to silence its vehicles)."""

    def __init__(self, *, speedup: float = SPEEDUP, **config: Any) -> None:
        self.fleet = mav_sim.EmulatedFleet(mav_sim.EmulatorConfig(speedup=speedup, **config))
        self._open = False

    async def __aenter__(self) -> Rig:
        await self.fleet.__aenter__()
        self._open = True
        return self

    async def stop(self, *_: object) -> None:
        if self._open:
            self._open = False
            await self.fleet.__aexit__(None, None, None)

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


def test_urls_in_mavsdk_spelling() -> None:
    assert mavsdk_url("udpin:127.0.0.1:14540") == "udpin://127.0.0.1:14540"
    assert mavsdk_url("tcp:127.0.0.1:5760") == "tcpout://127.0.0.1:5760"
    with pytest.raises(ConfigError):
        mavsdk_url("serial:/dev/ttyUSB0")


@pytest.mark.asyncio
async def test_mavsdk_vehicle_conforms_px4() -> None:
    async with Rig(autopilot="px4", base_port=free_udp_port()) as rig:
        url = rig.fleet.endpoints[0].pymavlink_url
        async with MavsdkNetwork([url], speedup=SPEEDUP) as net:

            @contextlib.asynccontextmanager
            async def make():  # type: ignore[no-untyped-def]
                async with await net.vehicle(uav_id=0) as v:
                    yield v

            report = await check_vehicle(make, silence=rig.stop)
        truth = rig.fleet.state(0)
    assert report.soc_before_flight == pytest.approx(100.0)
    assert report.soc_at_target > report.soc_landed
    assert truth.payload_kg == 0.0  # loaded through Param, released through Gripper


@pytest.mark.asyncio
async def test_two_mavsdk_vehicles_on_one_shared_port() -> None:
    async with (
        Rig(n_vehicles=2, autopilot="px4", port=free_udp_port()) as rig,
        MavsdkNetwork([rig.fleet.endpoints[0].pymavlink_url], speedup=SPEEDUP) as net,
    ):
        assert await net.discover(2) == [1, 2]

        def maker(sysid: int):  # type: ignore[no-untyped-def]
            @contextlib.asynccontextmanager
            async def make():  # type: ignore[no-untyped-def]
                async with await net.vehicle(sysid) as v:
                    yield v

            return make

        async with asyncio.TaskGroup() as tg:
            for sysid in (1, 2):
                tg.create_task(check_vehicle(maker(sysid)))
        with pytest.raises(Exception, match="found 2 of 3 vehicles"):
            await net.discover(3, timeout_s=0.5)


@pytest.mark.asyncio
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavsdk_vehicle_flies_the_delivery_as_a_mission(autopilot: str) -> None:
    """The SITL mission script (upload customer, home, land; take off; start; turn home
    half way with ``set_mission_index(1)``; land by itself) through MAVSDK: the legs go
    0, then 1, 2, and the modes and MISSION_CURRENT are what real PX4 / ArduPilot said."""
    speedup = 10.0  # the script polls at 0.1 s wall: the turn comes half way out
    async with (
        Rig(autopilot=autopilot, port=free_udp_port(), speedup=speedup, boot_s=0.0) as rig,
        MavsdkNetwork([rig.fleet.endpoints[0].pymavlink_url], speedup=speedup) as net,
    ):
        async with await net.vehicle(uav_id=0) as v:
            seen = await fly_mission_on(v)
        uploaded = rig.fleet.vehicles[0].mission
        truth = rig.fleet.state(0)
    check_mission(autopilot, seen)
    assert seen["legs_out"] == [0] and seen["legs_home"] == [1, 2], seen
    assert not truth.armed and math.hypot(truth.north_m, truth.east_m) < 5.0
    # the items are the pymavlink vehicle's: ArduPilot's home item 0 (AMSL), the legs
    # above home, the yaw unset (PX4 NaN, ArduPilot 0)
    legs = uploaded[1:] if autopilot == "ardupilot" else uploaded
    assert [(it.command, it.frame) for it in legs] == [(16, 6), (16, 6), (21, 6)]
    assert [it.seq for it in uploaded] == list(range(len(uploaded)))
    assert [it.z for it in legs] == [12.0, 3.0, 0.0]
    if autopilot == "ardupilot":
        assert len(uploaded) == 4 and (uploaded[0].command, uploaded[0].frame) == (16, 0)
        assert uploaded[0].z == pytest.approx(rig.fleet.config.home_alt_m)
        assert all(it.param4 == 0.0 for it in legs)
    else:
        assert len(uploaded) == 3 and all(math.isnan(it.param4) for it in legs)


@pytest.mark.asyncio
@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_fleet_run_flies_missions_with_the_mavsdk_backend(autopilot: str) -> None:
    sim = SimConfig(uavs=2, tau_min=5.0, seed=4, xi=0.55, weeks=0.5 / 168)
    cfg = LiveConfig(
        sim=sim, hours=0.5, speedup=100.0, vehicle_backend="mavsdk", autopilot=autopilot
    )
    runs: list[LiveRun] = []
    metrics = await asyncio.wait_for(run_live(cfg, on_start=runs.append), 180)
    assert metrics["delivered"] > 0, metrics
    assert metrics["airborne_at_end"] == [] and metrics["lost"] == 0
    (run,) = runs
    assert all(a.fly_missions for a in run.agents)  # MavsdkVehicle flies missions
    assert not any(a.mission_failures for a in run.agents), [a.mission_failures for a in run.agents]
    # the three legs and the DO_GRIPPER at the customer (ArduPilot: home first); a turn
    # point replaces the customer leg and its gripper
    items = 5 if autopilot == "ardupilot" else 4
    flown = [v for v in run.emulator.vehicles if v.mission]
    assert flown and all(len(v.mission) in (items, items - 1) for v in flown)


def test_mavsdk_backend_refuses_a_signing_key() -> None:
    sim = SimConfig(uavs=1, seed=1)
    with pytest.raises(ConfigError, match="MAVSDK has no MAVLink 2 signing"):
        LiveConfig(sim=sim, vehicle_backend="mavsdk", signing_key=b"k" * 32)
