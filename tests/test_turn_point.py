"""A flight whose abort is due before the customer carries its own turn: the way out of
its mission ends a little past the predicted abort, so a vehicle whose agent stops
watching (killed, frozen) turns there by itself, flies home and lands. The whole loop
runs: FC, agents, MAVLink, the embedded emulator."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest

from fleet_controller.core.config import SimConfig
from fleet_controller.core.geo import ground_distance_m
from fleet_controller.runtime.agent_service import AgentService
from fleet_controller.runtime.fleet import LiveConfig, fleet_metrics, open_fleet

pytestmark = [pytest.mark.network, pytest.mark.asyncio, pytest.mark.slow]


async def test_a_vehicle_left_alone_turns_at_its_turn_point(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    # weak batteries and far customers: aborts on the way out
    sim = SimConfig(
        uavs=2, tau_min=2.0, seed=3, distance_min_m=3500.0, distance_max_m=4500.0,
        soh_min=0.5, soh_max=0.55,
    )  # fmt: skip
    cfg = LiveConfig(sim=sim, hours=6.0, speedup=50.0, state_dir=str(tmp_path))
    planned: list[tuple[int, tuple[float, float]]] = []
    frozen: set[int] = set()
    real_plan = AgentService._plan_turn
    real_wait = AgentService._next_sample_or

    async def plan(self: AgentService, *args: Any) -> bool:
        done = await real_plan(self, *args)
        if done and not planned:
            assert self._turn is not None
            planned.append((self.uav_id, self._turn))
            frozen.add(self.uav_id)  # from now on this agent watches nothing
        return done

    async def wait(self: AgentService, t_s: float) -> None:
        if self.uav_id in frozen:
            await asyncio.Event().wait()
        await real_wait(self, t_s)

    monkeypatch.setattr(AgentService, "_plan_turn", plan)
    monkeypatch.setattr(AgentService, "_next_sample_or", wait)
    async with open_fleet(cfg) as run:
        async with asyncio.timeout(300):
            while not planned:
                await asyncio.sleep(0.02)
        uav, turn = planned[0]
        s = run.agents[uav]
        journal = s.read_journal()
        assert journal is not None and journal["turn"] == list(turn)
        home = s.vehicle.home
        customer = s._target
        farthest = 0.0
        samples: list[tuple[float, float]] = []  # (sim s, distance from home)
        async with asyncio.timeout(300):
            while True:
                st = run.emulator.state(uav)
                if st.lost:
                    v = run.emulator.vehicles[uav]
                    print(
                        "turn",
                        ground_distance_m(home[0], home[1], *turn),
                        "customer",
                        ground_distance_m(home[0], home[1], *customer),
                        "farthest",
                        farthest,
                    )
                    print(list(v.history)[-12:], list(v.mode_log)[-6:])
                assert not st.lost, st
                samples.append(
                    (st.sim_time_s, ground_distance_m(home[0], home[1], st.lat_deg, st.lon_deg))
                )
                farthest = max(farthest, samples[-1][1])
                if not st.armed and st.relative_alt_m < 0.01:
                    break
                await asyncio.sleep(0.01)
        d_turn = ground_distance_m(home[0], home[1], *turn)
        d_customer = ground_distance_m(home[0], home[1], *customer)
        assert d_turn < d_customer
        # the samples are some sim seconds apart (more on a loaded machine): the farthest
        # one is short of the vehicle's farthest point by what it flies in the gaps around it
        k = max(range(len(samples)), key=lambda j: samples[j][1])
        around = [samples[j][0] for j in (k - 1, k, k + 1) if 0 <= j < len(samples)]
        short_m = 5.0 + sim.energy.speed_m_s * (max(around) - min(around))
        assert d_turn - short_m <= farthest <= d_turn + 5.0, (farthest, d_turn, short_m)
        assert ground_distance_m(home[0], home[1], st.lat_deg, st.lon_deg) < 1.0
        frozen.clear()
        run.stopped_early = True
    assert fleet_metrics(run)["lost"] == 0
