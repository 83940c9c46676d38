"""What real autopilots do on their own, injected in mav_sim, ends a mission cleanly.

Each test runs the whole loop (FC, agents, MAVLink vehicles, the embedded emulator) and
injects one behaviour into the first UAV that takes an order: the mission ends as a
failure the FC hears about, the order is re-awarded and delivered by another UAV, and no
agent hangs.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fleet_controller.core.agent import UavState
from fleet_controller.core.config import SimConfig
from fleet_controller.core.fc import OrderStatus
from fleet_controller.core.geo import ground_distance_m
from fleet_controller.runtime.fleet import LiveConfig, LiveRun, fleet_metrics, open_fleet

pytestmark = [pytest.mark.network, pytest.mark.asyncio, pytest.mark.slow]


def config(autopilot: str) -> LiveConfig:
    sim = SimConfig(
        uavs=3, tau_min=1.0, seed=5, distance_min_m=300.0, distance_max_m=600.0, soh_min=0.9
    )
    return LiveConfig(sim=sim, hours=3.0, speedup=25.0, autopilot=autopilot)


async def first_flight(run: LiveRun) -> tuple[int, int]:
    """(UAV, order) of the first mission, once it is 150 m out."""
    while True:
        for s in run.agents:
            p = s.vehicle.position
            h = s.vehicle.home
            up = p is not None and ground_distance_m(h[0], h[1], p.lat_deg, p.lon_deg) > 150.0
            flying = s.agent.state is UavState.DELIVER and s.current_order is not None
            if flying and up:
                assert s.current_order is not None
                return s.uav_id, s.current_order
        await asyncio.sleep(0.01)


async def delivered_by_another(run: LiveRun, uav: int, order: int) -> None:
    fc = run.fc
    assert fc is not None
    while True:
        rec = fc.fc.records[order]
        if rec.status is OrderStatus.DELIVERED:
            assert rec.uav_id != uav, rec.history
            return
        await asyncio.sleep(0.05)


async def settled(run: LiveRun, uav: int) -> None:
    """The failed UAV's agent is done with the mission (waiting again or out of service)."""
    s = run.agents[uav]
    while s.agent.state in (UavState.DELIVER, UavState.RETURN, UavState.PREPARE):
        await asyncio.sleep(0.05)


async def run_with(
    autopilot: str, inject: tuple[Any, ...], kwargs: dict[str, Any], *, airborne: bool
) -> tuple[dict[str, Any], int, int, LiveRun]:
    async with open_fleet(config(autopilot)) as run:
        if airborne:
            uav, order = await asyncio.wait_for(first_flight(run), 120)
            run.emulator.inject(uav, *inject, **kwargs)
        else:  # at the award, before the agent sends its first command
            won: list[tuple[int, int]] = []

            def on_change(s: Any) -> None:
                if not won and s.agent.state is UavState.DELIVER and s.current_order is not None:
                    won.append((s.uav_id, s.current_order))
                    run.emulator.inject(s.uav_id, *inject, **kwargs)

            for s in run.agents:
                s.on_change = on_change

            async def awarded() -> None:
                while not won:
                    await asyncio.sleep(0.01)

            await asyncio.wait_for(awarded(), 120)
            uav, order = won[0]
        await asyncio.wait_for(delivered_by_another(run, uav, order), 240)
        await asyncio.wait_for(settled(run, uav), 120)
    return fleet_metrics(run), uav, order, run


CASES = [
    # (autopilot, injection, kwargs, in the air?, the FC's failure code, the UAV's end state)
    ("ardupilot", ("mode", "RTL"), {}, True, "outbound:mode_changed", "wait"),
    ("px4", ("mode", "AUTO.RTL"), {}, True, "outbound:mode_changed", "wait"),
    ("px4", ("battery_failsafe",), {"action": "RTL"}, True, "outbound:mode_changed", "wait"),
    # (LAND at 25x is down in well under a wall second: a loaded agent may see the vehicle
    # landed before it sees the mode that took it there; either way the mission ended)
    (
        "ardupilot",
        ("gcs_loss",),
        {"action": "LAND"},
        True,
        "outbound:mode_changed|outbound:landed",
        "lost",
    ),
    # a disarmed vehicle falls: mav_sim, as the real ones, says EMERGENCY at once
    ("px4", ("disarm",), {}, True, "outbound:emergency|outbound:disarmed_in_air", "lost"),
    (
        "ardupilot",
        ("ack", mavlink2.MAV_RESULT_DENIED, mavlink2.MAV_CMD_NAV_TAKEOFF),
        {},
        False,
        "takeoff:command|takeoff:disarmed",
        "wait",
    ),
    (
        "px4",
        ("ack", mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, mavlink2.MAV_CMD_NAV_TAKEOFF),
        {"count": 1000},  # more than the link's retries
        False,
        "takeoff:command|takeoff:disarmed",
        "wait",
    ),
]


@pytest.mark.parametrize(
    ("autopilot", "inject", "kwargs", "airborne", "code", "end_state"),
    CASES,
    ids=[f"{c[0]}-{c[1][0]}-{c[4]}" for c in CASES],
)
async def test_an_injected_behaviour_ends_the_mission_and_another_uav_delivers(
    autopilot: str,
    inject: tuple[Any, ...],
    kwargs: dict[str, Any],
    airborne: bool,
    code: str,
    end_state: str,
) -> None:
    m, uav, order, run = await run_with(autopilot, inject, kwargs, airborne=airborne)
    codes = code.split("|")
    assert any(m["mission_failures"].get(c, 0) >= 1 for c in codes), m["mission_failures"]
    assert m["airborne_at_end"] == []
    failed = run.agents[uav]
    assert failed.agent.state.value == end_state, failed.last_reason
    assert any(failed.mission_failures[c] >= 1 for c in codes), failed.mission_failures
    if airborne and end_state == "wait":  # counted as a failure, not as a lesson
        assert failed.agent.failed_count >= 1
    rec = run.fc.fc.records[order]  # type: ignore[union-attr]
    events = [e for _, e, u in rec.history if u == uav]
    assert events[0] == "allocated" and events[1] in ("released", "aborted", "lost"), rec.history
