"""Split deployment over MQTT: the FC on one host, one agent per companion computer.

:func:`run_fc` (``fleet fc``) runs the fulfilment centre over an :class:`MqttBus` with a
persistent session and keeps its orders in SQLite (:class:`OrderStore`); :func:`run_agent`
(``fleet agent``) runs one UAV's bidding agent over MQTT with its vehicle over MAVLink.
Both are :func:`~fleet_controller.runtime.fleet.open_fleet`, like ``fleet run``.

What a restarted FC resumes from its store (see ``docs/deployment.md``):

- the sim clock: the wall-clock origin (``time.time`` at sim time 0) and the speedup are
  kept in the store's meta, so sim time keeps running while the FC is down and a restart
  continues on the same time line as the agents;
- every order (records, queue, allocations, history), the index of the next seeded order
  (orders that arrived while it was down are revealed at once, none twice), the next id
  of a submitted order, the request ids already taken, the read position in the orders
  file and the counters;
- task ids: a new incarnation numbers its tasks above every id the old one may have used,
  so a stale bid held by the broker never counts in a new auction.

What keeps the FC's books right under at-least-once delivery, restarts and forged input
(duplicate reports, reports from a UAV that does not hold the order, awards that were
never taken, UAVs that went silent) is in :class:`~fleet_controller.runtime.FcService`
itself.

Time base: reports carry the agent's ``time_s``. Each agent aligns its clock with the FC's
sim time from the announcements it hears (a task's ``time_s`` is the FC's sim time when it
was sent, so ``task.time_s - local now`` bounds the offset from below; the largest bound
seen is kept), so reports published while the FC was down keep the moment they happened.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
from collections import Counter, deque
from typing import Any

from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.messages import DeliveryReport, TaskAnnouncement, UavState
from fleet_controller.runtime import AgentService
from fleet_controller.runtime.clock import ClockView, ScaledClock
from fleet_controller.runtime.fleet import (
    LiveConfig,
    LiveRun,
    agent_client_id,
    fc_client_id,
    fleet_metrics,
    open_fleet,
)
from fleet_controller.transports.mqtt import MqttTls

__all__ = [
    "SplitAgentService",
    "agent_client_id",
    "fc_client_id",
    "live_config",
    "run_agent",
    "run_fc",
]

log = logging.getLogger("fleet_controller.runtime.split")


# =============================================================================== the FC


async def run_fc(
    config: LiveConfig,
    *,
    mqtt_url: str,
    mqtt_password: str | None = None,
    mqtt_tls: MqttTls | None = None,
    speedup: float | None = None,
    client_id: str | None = None,
    stop: asyncio.Event | None = None,
    uav_timeout_s: float = 5.0,
    on_start: Any = None,
    schedule: Any = None,
) -> dict[str, Any]:
    """Run the FC over MQTT until the horizon (or ``stop``); return the run's metrics.

    ``config.store_path`` and ``config.orders_file`` are used as in ``fleet run``;
    ``speedup`` None means the stored run's (or 1 for a new one). ``mqtt_password`` and
    ``mqtt_tls`` are :class:`MqttBus`'s ``password`` and ``tls``. ``schedule``: the FC's
    orders when it is one FC of a region (see :func:`open_fleet`).
    """
    async with open_fleet(
        config,
        fc=True,
        agents=(),
        mqtt_url=mqtt_url,
        mqtt_options={"password": mqtt_password, "tls": mqtt_tls},
        client_id=client_id,
        speedup=speedup,
        uav_timeout_s=uav_timeout_s,
        schedule=schedule,
    ) as run:
        if on_start is not None:
            on_start(run)  # subscribed: from here on the broker keeps what is sent to the FC
        await run.wait(stop)
    return fleet_metrics(run)


# =============================================================================== agents


class SplitAgentService(AgentService):
    """:class:`AgentService` whose clock follows the FC's sim time (see the module doc)."""

    def __init__(self, *args: Any, resync_wall_s: float = 30.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.resync_wall_s = resync_wall_s
        self.synced = False
        self.recent_reports: deque[DeliveryReport] = deque(maxlen=8)
        self._last_task_id: int | None = None
        #: the FC's horizon (sim s): outcomes stamped from then on are not the run's
        self.horizon_s = math.inf
        #: deliveries and aborts reported at or after the horizon (the FC drops them)
        self.after_horizon: Counter[str] = Counter()

    def sync_clock(self, fc_time_s: float) -> None:
        """Align the clock with an FC sim time seen now (only while waiting at the FC)."""
        if self.agent.state is not UavState.WAIT:
            return
        if not isinstance(self.clock, ScaledClock | ClockView):
            return
        delta = fc_time_s - self.clock.now()
        if self.synced and -self.resync_wall_s * self.clock.speedup < delta <= 0:
            return  # the latency: the FC's clock is not behind ours
        self.clock.offset_s += delta
        self.shift_vehicle_offset(delta)  # the vehicle-time mapping moves with the clock
        self.synced = True

    def _resume_clock(self, journal: dict[str, Any]) -> None:
        """A restarted agent resumes its mission on the clock it flew it by (it cannot sync
        with the FC before the mission is over): the journal's sim time, moved on by the
        wall time since, at our speedup."""
        if self.synced or not isinstance(self.clock, ScaledClock | ClockView):
            return
        then = journal["sim_s"] + (time.time() - journal["wall_s"]) * self.clock.speedup
        delta = then - self.clock.now()
        self.clock.offset_s += delta
        self.shift_vehicle_offset(delta)

    async def _report(self, order_id: int, outcome: str, t: float, reason: str = "") -> None:
        if t >= self.horizon_s and outcome in ("delivered", "aborted"):
            self.after_horizon[outcome] += 1
        self.recent_reports.append(
            DeliveryReport(
                order_id=order_id, uav_id=self.uav_id, outcome=outcome, time_s=t, reason=reason
            )
        )
        await super()._report(order_id, outcome, t, reason)

    async def _answer(self, task: TaskAnnouncement) -> None:
        # A gap in the task ids means a new FC incarnation or messages lost with a broker:
        # the FC may have missed our last reports (received but not yet processed when it
        # was killed). Sending them again before the answer lets it see them before the
        # bid that would make it take back an order we did fly; it drops duplicates.
        if self._last_task_id is None or task.task_id != self._last_task_id + 1:
            for r in self.recent_reports:
                await self.bus.publish(r)
        self._last_task_id = task.task_id
        self.sync_clock(task.time_s)
        await super()._answer(task)


async def _report_unfinished(service: AgentService) -> None:
    """After a stop: hand back an order the UAV holds and has not reported."""
    agent, order = service.agent, service.current_order
    if order is None:
        return
    a = agent.attempt
    if agent.state is UavState.PREPARE:
        outcome = "released"
    elif agent.state is UavState.DELIVER or (a is not None and a.outcome == "aborted"):
        outcome = "returned"
    else:
        return
    await service._report(order, outcome, service.clock.now())


async def run_agent(
    config: LiveConfig,
    *,
    uav_id: int,
    mavlink_url: str,
    mqtt_url: str,
    mqtt_password: str | None = None,
    mqtt_tls: MqttTls | None = None,
    sysid: int | None = None,
    client_id: str | None = None,
    stop: asyncio.Event | None = None,
    on_start: Any = None,
) -> dict[str, Any]:
    """Run UAV ``uav_id``'s agent until ``stop``; bring the vehicle home; return counts.

    ``mqtt_password`` and ``mqtt_tls`` are :class:`MqttBus`'s ``password`` and ``tls``.
    """
    sim = config.sim
    if isinstance(uav_id, bool) or not isinstance(uav_id, int) or not 0 <= uav_id < sim.uavs:
        raise ConfigError(f"--uav-id must be in 0..{sim.uavs - 1} (--uavs {sim.uavs}), "
                          f"got {uav_id!r}")  # fmt: skip

    async def hand_back(run: LiveRun) -> None:  # the vehicle is home; the bus is still open
        await _report_unfinished(run.agents[0])

    async with open_fleet(
        config,
        fc=False,
        agents=(uav_id,),
        mqtt_url=mqtt_url,
        mqtt_options={"password": mqtt_password, "tls": mqtt_tls},
        client_id=client_id,
        mavlink_url=mavlink_url,
        sysid=sysid,
        agent_class=SplitAgentService,
        before_close=hand_back,
    ) as run:
        service = run.agents[0]
        assert isinstance(service, SplitAgentService)
        service.horizon_s = config.horizon_s
        if on_start is not None:
            on_start(run)
        await run.wait(stop)
    agent, late = service.agent, service.after_horizon
    return {
        "uav_id": uav_id,
        # as the FC counts them: the outcomes stamped before the horizon (``--hours``),
        # every attempt that turned back an abort; ``failed`` of those, the ones that
        # failed (not for lack of energy); ``after_horizon``, what came later
        "delivered": agent.delivered_count - late["delivered"],
        "aborted": agent.aborted_count + agent.failed_count - late["aborted"],
        "after_horizon": {"delivered": late["delivered"], "aborted": late["aborted"]},
        "failed": agent.failed_count,
        "state": agent.state.value,
        "airborne_at_end": run.airborne_at_end,
    }


def live_config(sim: SimConfig, **kw: Any) -> LiveConfig:
    """A :class:`LiveConfig` from the split commands' options (``None`` = default)."""
    fields = {f.name for f in dataclasses.fields(LiveConfig)}
    return LiveConfig(sim=sim, **{k: v for k, v in kw.items() if k in fields and v is not None})
