"""``fleet run``: the FC and the agents in the loop with MAVLink vehicles, all in one process.

By default the vehicles are the embedded emulator (:mod:`mav_sim`, real UDP MAVLink on
127.0.0.1, battery from :mod:`energy`); ``connect=[url, ...]`` flies existing vehicles
(PX4/ArduPilot SITL or hardware) instead. The orders, SoH and initial policies come from
the same seed streams as the fast simulator, so the two modes can be compared run for run.
The run itself is :func:`fleet_controller.runtime.fleet.open_fleet`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import Any

from fleet_controller.core.vehicle import Vehicle
from fleet_controller.runtime.clock import ClockView, ScaledClock
from fleet_controller.runtime.fleet import (
    LIVE_DEFAULT_XI,
    LiveConfig,
    LiveRun,
    fleet_metrics,
    free_udp_base_port,
    open_fleet,
)
from fleet_controller.transports.bus import Bus

__all__ = ["LIVE_DEFAULT_XI", "LiveConfig", "LiveRun", "free_udp_base_port", "run_live"]


async def run_live(
    config: LiveConfig,
    *,
    stop: asyncio.Event | None = None,
    on_start: Callable[[LiveRun], None] | None = None,
    bus: Bus | None = None,
    vehicles: Sequence[Vehicle] | None = None,
    clock: ScaledClock | ClockView | None = None,
) -> dict[str, Any]:
    """Run the FC and the agents until the horizon (or ``stop``); return the metrics record.

    ``vehicles`` (entered and ready, one per UAV, e.g. ``FakeVehicle``\\ s sharing
    ``clock``) replace the emulator and ``connect`` URLs; ``bus`` replaces the in-process
    bus.
    """
    async with open_fleet(config, bus=bus, vehicles=vehicles, clock=clock) as run:
        if on_start is not None:
            on_start(run)
        await run.wait(stop)
    return fleet_metrics(run)
