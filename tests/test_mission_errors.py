"""An unexpected error in the agent's mission code, at any phase, leaves the vehicle safe.

The error is raised from inside the agent (its wait for the next sample), once, in the
phase under test; the whole loop runs (FC, agents, MAVLink, the embedded emulator). The
vehicle is brought home and down, the order goes back and another flight delivers it, and
the agent takes orders again.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from fleet_controller.core.agent import UavState
from fleet_controller.core.config import SimConfig
from fleet_controller.core.fc import OrderStatus
from fleet_controller.core.mission import Phase
from fleet_controller.runtime.agent_service import AgentService
from fleet_controller.runtime.fleet import LiveConfig, fleet_metrics, open_fleet

pytestmark = [pytest.mark.network, pytest.mark.asyncio, pytest.mark.slow]


class Boom(RuntimeError):
    """The injected bug."""


@pytest.mark.parametrize("phase", list(Phase), ids=[p.value for p in Phase])
async def test_an_error_in_any_phase_brings_the_vehicle_home(
    phase: Phase, monkeypatch: pytest.MonkeyPatch
) -> None:
    sim = SimConfig(
        uavs=2, tau_min=1.0, seed=5, distance_min_m=300.0, distance_max_m=600.0, soh_min=0.9
    )
    cfg = LiveConfig(sim=sim, hours=3.0, speedup=25.0)
    hit: list[tuple[int, int]] = []
    real = AgentService._next_sample_or

    async def buggy(self: AgentService, t_s: float) -> None:
        if not hit and self.phase is phase and self.current_order is not None:
            hit.append((self.uav_id, self.current_order))
            raise Boom(f"injected in {phase.value}")
        await real(self, t_s)

    monkeypatch.setattr(AgentService, "_next_sample_or", buggy)

    async def until(pred: Any, what: str, timeout_s: float = 180.0) -> None:
        async with asyncio.timeout(timeout_s):
            while not pred():
                await asyncio.sleep(0.02)

    async with open_fleet(cfg) as run:
        await until(lambda: hit, f"an error in {phase.value}")
        uav, order = hit[0]
        s = run.agents[uav]
        fc = run.fc
        assert fc is not None
        # the vehicle comes down at the FC and the agent is ready again
        await until(lambda: s.agent.state is UavState.WAIT and s.current_order is None, "safe")
        await until(lambda: not s.vehicle.status.armed, "disarmed")
        # the order is not lost: delivered (by this flight, if the error came after the
        # release, or by a later one)
        await until(lambda: fc.fc.records[order].status is OrderStatus.DELIVERED, "delivered")
        # and the agent flies again
        done = s.agent.delivered_count + s.agent.aborted_count + s.agent.failed_count
        await until(
            lambda: s.agent.delivered_count + s.agent.aborted_count + s.agent.failed_count > done,
            "another mission",
            300.0,
        )
    m = fleet_metrics(run)
    assert m["lost"] == 0 and m["airborne_at_end"] == []
    assert "Boom" in s.last_reason or s.last_reason == "" or s.agent.delivered_count > 0
    if phase in (Phase.TAKEOFF, Phase.OUTBOUND):
        assert s.mission_failures[f"{phase.value}:error"] == 1, s.mission_failures
        events = [e for _, e, u in fc.fc.records[order].history if u == uav]
        assert events[:2] in (["allocated", "aborted"], ["allocated", "released"]), events
    else:  # after the report: the delivery (or abort) stands, the vehicle still comes home
        assert s.mission_failures[f"{phase.value}:error"] == 1, s.mission_failures
