"""Several fulfilment centres in the loop: one :func:`open_fleet` per FC, on one clock.

The region of ``config.sim.fcs`` (see :mod:`fleet_controller.sim.region`, which draws and
routes the orders for both drivers): FC ``j`` is at its position east and north of
``config.home`` (CMAC by default), runs its own FC service, bus and agents, and flies its
own emulated fleet, homed there, on its own MAVLink links (one UDP port per vehicle, so
sysids repeat from FC to FC and a region is not limited to 255 vehicles). Every emulator
and every FC share one :class:`~fleet_controller.runtime.clock.ScaledClock`; each FC reads
it from the instant its vehicles were ready, as one FC alone does.

The record is the region's (:func:`fleet_controller.core.metrics.summarize_region`), with
the live keys of each FC summed (late slots, rejected orders) or listed per FC.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import time
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from energy.geo import offset_latlon
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.metrics import summarize_region
from fleet_controller.core.region import RegionOrders, cell_configs, region_orders
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.runtime.fleet import LiveConfig, LiveRun, fleet_metrics, open_fleet

__all__ = [
    "RegionRun",
    "cell_live_config",
    "cell_live_configs",
    "open_region",
    "region_metrics",
    "run_region_live",
]

#: CMAC, ArduPilot SITL's home and the emulator's default.
_DEFAULT_HOME = (-35.363262, 149.165237, 584.0)


def _suffixed(path: str | None, j: int) -> str | None:
    if path is None:
        return None
    p = Path(path)
    return str(p.with_name(f"{p.stem}-fc{j}{p.suffix}"))


def cell_live_config(config: LiveConfig, j: int) -> LiveConfig:
    """FC ``j``'s own :class:`LiveConfig`: its cell (seed, fleet) and its home, east and
    north of ``config.home`` (CMAC by default) by its position. A split deployment runs
    ``fleet fc`` and the ``fleet agent``\ s of FC ``j`` with it (``--fc-index j``)."""
    sim = config.sim
    if sim.fcs is None:
        if j != 0:
            raise ConfigError(f"fc index {j!r} needs several fcs; there is one FC (index 0)")
        return config
    if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < sim.n_fcs:
        raise ConfigError(f"fc index must be in 0..{sim.n_fcs - 1}, got {j!r}")
    if sim.routing != "nearest":
        raise ConfigError(
            f"routing {sim.routing!r} runs in the fast simulator (fleet sim); in the loop "
            "orders go to the nearest FC (routing nearest)"
        )
    home = tuple(config.home) if config.home is not None else _DEFAULT_HOME
    alt = home[2] if len(home) == 3 else _DEFAULT_HOME[2]
    east, north = sim.fcs[j]
    lat, lon = offset_latlon(home[0], home[1], north_m=north, east_m=east)
    return dataclasses.replace(config, sim=cell_configs(sim)[j], home=(lat, lon, alt))


def cell_live_configs(config: LiveConfig) -> list[LiveConfig]:
    """One :class:`LiveConfig` per FC in one process: :func:`cell_live_config`, each with
    its own tlog (``NAME-fcJ.tlog``) and state directory (``DIR/fcJ``)."""
    sim = config.sim
    if sim.fcs is None:
        return [config]
    for name in ("connect", "orders_file", "store_path"):
        if getattr(config, name):
            raise ConfigError(f"{name} takes one FC; it is not supported with several fcs yet")
    if config.base_port is not None:
        raise ConfigError("base_port takes one FC; with several fcs ports are picked free")
    return [
        dataclasses.replace(
            cell_live_config(config, j),
            tlog=_suffixed(config.tlog, j),
            state_dir=None if config.state_dir is None else f"{config.state_dir}/fc{j}",
        )
        for j in range(sim.n_fcs)
    ]


@dataclass
class RegionRun:
    """A running region: its FCs' runs (``runs[j]`` is FC ``j``) and the routed orders."""

    config: LiveConfig
    orders: RegionOrders
    runs: list[LiveRun] = field(default_factory=list)
    clock: ScaledClock | None = None
    _started_perf: float = field(default_factory=time.perf_counter)

    async def wait(self, stop: asyncio.Event | None = None) -> None:
        """Until every FC reached its horizon, or ``stop`` is set."""
        await asyncio.gather(*(r.wait(stop) for r in self.runs))


@contextlib.asynccontextmanager
async def open_region(config: LiveConfig, **kwargs: Any) -> AsyncIterator[RegionRun]:
    """Start every FC of ``config.sim.fcs`` (each an :func:`open_fleet`) and yield them.

    ``kwargs`` go to each :func:`open_fleet` (not ``clock``, ``schedule``: the region's).
    On exit every FC stops and brings its vehicles home, the last started first.
    """
    if config.sim.fcs is None:
        raise ConfigError("open_region needs sim.fcs (FC positions); one FC is open_fleet")
    for name in ("clock", "schedule", "vehicles", "bus", "mavlink_url"):
        if name in kwargs:
            raise ConfigError(f"open_region picks {name} for each FC itself")
    orders = region_orders(config.sim)
    region = RegionRun(config, orders, clock=ScaledClock(config.speedup))
    async with AsyncExitStack() as stack:
        for j, cell in enumerate(cell_live_configs(config)):
            run = await stack.enter_async_context(
                open_fleet(cell, clock=region.clock, schedule=orders.schedule(j), **kwargs)
            )
            region.runs.append(run)
        yield region


def region_metrics(region: RegionRun) -> dict[str, Any]:
    """The region's record: every FC's ``fleet_metrics`` merged, and ``fcs`` per FC."""
    sim = region.config.sim
    assert sim.fcs is not None
    cells = [fleet_metrics(r) for r in region.runs]
    conf = sim.to_dict()
    conf["speedup"] = region.config.speedup
    conf["autopilot"] = region.config.autopilot
    record = summarize_region(
        fcs=sim.fcs,
        cells=cells,
        delivery_times_s=[r.fc.delivery_times_s() for r in region.runs if r.fc is not None],
        pending_arrivals_s=[r.fc.pending_arrivals() for r in region.runs if r.fc is not None],
        placed_here=region.orders.placed_counts(),
        horizon_s=max(c["sim_hours"] for c in cells) * 3600.0,
        wall_s=time.perf_counter() - region._started_perf,
        config=conf,
    )
    for key in ("late_slots", "rejected_orders"):
        record[key] = sum(int(c[key]) for c in cells)
    for key in ("airborne_at_end", "missing"):
        record[key] = [[j, u] for j, c in enumerate(cells) for u in c[key]]
    record["withdrawn"] = [[*w, j] for j, c in enumerate(cells) for w in c["withdrawn"]]
    record["stopped_early"] = any(c["stopped_early"] for c in cells)
    return record


async def run_region_live(
    config: LiveConfig, *, stop: asyncio.Event | None = None, **kwargs: Any
) -> dict[str, Any]:
    """Run every FC of the region until its horizon (or ``stop``); the region's record."""
    async with open_region(config, **kwargs) as region:
        await region.wait(stop)
    return region_metrics(region)
