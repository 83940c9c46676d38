"""``fleet run``: the FC and the agents in the loop with MAVLink vehicles, all in one process.

By default the vehicles are the embedded emulator (:mod:`mav_sim`, real UDP MAVLink on
127.0.0.1, battery from :mod:`energy`); ``connect=[url, ...]`` flies existing vehicles
(PX4/ArduPilot SITL or hardware) instead. The orders, SoH and initial policies come from
the same seed streams as the fast simulator, so the two modes can be compared run for run.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import time
from collections.abc import Callable, Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet_controller._exceptions import ConfigError, LinkError
from fleet_controller.agent import UavState
from fleet_controller.bus import Bus, InProcessBus
from fleet_controller.clock import ScaledClock
from fleet_controller.config import SimConfig
from fleet_controller.fc import FulfilmentCentre
from fleet_controller.metrics import summarize
from fleet_controller.runtime import AgentService, FcService
from fleet_controller.sim import build_agents, fleet_soh, order_schedule
from fleet_controller.vehicles import LandedState, Vehicle

__all__ = ["LiveConfig", "LiveRun", "free_udp_base_port", "run_live"]

log = logging.getLogger("fleet_controller.live")

#: ``fleet run`` aborts at 0.55 x SoC_takeoff unless told otherwise: with the paper's 0.5
#: an aborted vehicle reaches home with exactly 0 %, and a real vehicle's descent and
#: command latency would make it fall short (Sec. 5.3 studies 0.55-0.7 as safety margins).
LIVE_DEFAULT_XI = 0.55


@dataclass(frozen=True, slots=True, kw_only=True)
class LiveConfig:
    """A run in the loop. ``sim`` is the experiment (its ``weeks`` is set from ``hours``)."""

    sim: SimConfig
    hours: float = 24.0
    speedup: float = 200.0
    autopilot: str = "px4"
    tlog: str | None = None
    base_port: int | None = None  # None: pick free ports
    connect: tuple[str, ...] = ()
    cruise_alt_m: float = 10.0
    bid_window_s: float = 0.5
    state_dir: str | None = None
    orders_file: str | None = None
    store_path: str | None = None
    signing_key: bytes | None = None
    land_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        for name in ("hours", "speedup", "cruise_alt_m", "bid_window_s", "land_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if self.autopilot not in ("px4", "ardupilot"):
            raise ConfigError(f"autopilot must be 'px4' or 'ardupilot', got {self.autopilot!r}")
        if self.connect and len(self.connect) not in (1, self.sim.uavs):
            raise ConfigError(
                f"--connect gave {len(self.connect)} URLs for {self.sim.uavs} vehicles "
                "(give one shared URL or one per vehicle)"
            )
        object.__setattr__(self, "sim", self.sim.replace(weeks=self.hours / 168.0))

    @property
    def horizon_s(self) -> float:
        """Length of the run in sim seconds."""
        return self.hours * 3600.0


def free_udp_base_port(n: int, *, lo: int = 20000, hi: int = 60000) -> int:
    """A base port ``P`` with ``P .. P+n-1`` free for UDP on 127.0.0.1."""
    import random

    for _ in range(200):
        base = random.randrange(lo, hi - n)
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no block of {n} free UDP ports found")


@dataclass(slots=True)
class LiveRun:
    """What a run is made of (the dashboard reads it while it runs)."""

    config: LiveConfig
    clock: ScaledClock | None = None
    fc: FcService | None = None
    agents: list[AgentService] = field(default_factory=list)
    emulator: Any = None
    bus: Bus | None = None
    started_wall: float = field(default_factory=time.monotonic)
    stopped_early: bool = False
    airborne_at_end: list[int] = field(default_factory=list)

    def sim_time_s(self) -> float:
        """Sim seconds since the start of the operation period."""
        return 0.0 if self.clock is None else self.clock.now()


async def _watch_orders_file(path: Path, fc: FcService) -> None:
    """Tail a JSON lines file of orders (``{"distance_m": ..., "mass_kg": ...}``)."""
    import json

    pos = 0
    while True:
        if path.exists():
            with path.open() as f:
                f.seek(pos)
                while True:
                    line = f.readline()
                    if not line or not line.endswith("\n"):
                        break
                    pos = f.tell()
                    if not line.strip():
                        continue
                    try:
                        raw = json.loads(line)
                    except json.JSONDecodeError as exc:
                        raw = {"line": line.strip(), "error": f"not JSON: {exc.msg}"}
                    if not isinstance(raw, dict):
                        raw = {"value": raw}
                    await fc.submit(raw)
        await asyncio.sleep(0.2)


async def run_live(
    config: LiveConfig,
    *,
    stop: asyncio.Event | None = None,
    on_start: Callable[[LiveRun], None] | None = None,
    bus: Bus | None = None,
    vehicles: Sequence[Vehicle] | None = None,
    clock: ScaledClock | None = None,
) -> dict[str, Any]:
    """Run the FC and the agents until the horizon (or ``stop``); return the metrics record.

    ``vehicles`` (entered and ready, one per UAV, e.g. ``FakeVehicle``s sharing ``clock``)
    replace the emulator and ``connect`` URLs; ``bus`` replaces the in-process bus.
    """
    sim = config.sim
    stop = stop or asyncio.Event()
    run = LiveRun(config)
    schedule = order_schedule(sim)
    soh = fleet_soh(sim)
    agents = build_agents(sim, soh)
    wall0 = time.perf_counter()
    async with AsyncExitStack() as stack:
        if vehicles is None:
            vehicles = await _open_vehicles(stack, config, soh, run)
        run.bus = bus or await stack.enter_async_context(InProcessBus())
        clock = clock or ScaledClock(config.speedup)
        run.clock = clock
        store = None
        if config.store_path:
            from fleet_controller.store import OrderStore

            store = OrderStore(config.store_path)
            stack.callback(store.close)
        fc_core = FulfilmentCentre(sim.parsed_strategy.rule, advert_period_s=sim.advert_period_s)
        if store is not None:
            store.restore_into(fc_core)
        run.fc = FcService(
            fc_core,
            run.bus,
            clock,
            schedule=schedule,
            horizon_s=config.horizon_s,
            store=store,
            bid_window_s=config.bid_window_s,
            mass_range_kg=(sim.mass_min_kg, sim.mass_max_kg),
        )
        state_dir = Path(config.state_dir) if config.state_dir else None
        run.agents = [
            AgentService(
                a,
                v,
                run.bus,
                clock,
                cruise_alt_m=config.cruise_alt_m,
                delivery_radius_m=sim.delivery_radius_m,
                state_path=None if state_dir is None else state_dir / f"uav-{a.uav_id:02d}.json",
            )
            for a, v in zip(agents, vehicles, strict=True)
        ]
        if on_start is not None:
            on_start(run)
        async with asyncio.TaskGroup() as tg:
            agent_tasks = [
                tg.create_task(s.run(), name=f"fleet[uav-{s.uav_id:02d}].agent") for s in run.agents
            ]
            await asyncio.sleep(0.05)  # first statuses reach the FC before slot 0
            fc_task = tg.create_task(run.fc.run(), name="fleet[fc].service")
            extra = []
            if config.orders_file:
                extra.append(
                    tg.create_task(
                        _watch_orders_file(Path(config.orders_file), run.fc),
                        name="fleet[fc].orders_file",
                    )
                )
            stopper = tg.create_task(stop.wait(), name="fleet[run].stop")
            await asyncio.wait([fc_task, stopper], return_when=asyncio.FIRST_COMPLETED)
            end_sim = min(clock.now(), config.horizon_s)
            run.stopped_early = not fc_task.done()
            fc_task.cancel()
            stopper.cancel()
            for t in extra:
                t.cancel()
            metrics = _metrics(run, end_sim, time.perf_counter() - wall0)
            for t in agent_tasks:  # missions stop with their agents; then bring them home
                t.cancel()
            await asyncio.gather(*agent_tasks, return_exceptions=True)
            await _bring_home(run)
    metrics["airborne_at_end"] = run.airborne_at_end
    metrics["stopped_early"] = run.stopped_early
    return metrics


async def _open_vehicles(
    stack: AsyncExitStack, config: LiveConfig, soh: Any, run: LiveRun
) -> list[Vehicle]:
    """The embedded emulator's vehicles, or those at ``config.connect``, entered and ready."""
    from fleet_controller.mavlink import MavlinkLink

    sim = config.sim
    if config.connect:
        urls = list(config.connect)
    else:
        import mav_sim

        base = config.base_port or free_udp_base_port(sim.uavs)
        emu = mav_sim.EmulatorConfig(
            n_vehicles=sim.uavs,
            autopilot=config.autopilot,
            base_port=base,
            speedup=config.speedup,
            seed=sim.seed,
            soh=tuple(float(s) for s in soh),
            tlog_path=config.tlog,
            signing_key=config.signing_key,
            energy=sim.energy,
            auto_disarm_s=0.5,
        )
        run.emulator = await stack.enter_async_context(mav_sim.EmulatedFleet(emu))
        urls = [e.pymavlink_url for e in run.emulator.endpoints]
    shared = len(urls) == 1 and sim.uavs > 1
    links = [await stack.enter_async_context(MavlinkLink(url)) for url in urls]
    vehicles: list[Vehicle] = []
    for i in range(sim.uavs):
        link = links[0] if shared else links[i]
        v = await link.vehicle(None, timeout_s=15.0, uav_id=i)
        vehicles.append(await stack.enter_async_context(v))
    await asyncio.gather(*(v.wait_ready(timeout_s=120.0) for v in vehicles))
    return vehicles


def _metrics(run: LiveRun, end_sim_s: float, wall_s: float) -> dict[str, Any]:
    fc = run.fc
    assert fc is not None
    conf = run.config.sim.to_dict()
    conf["soh"] = [float(v) for v in fleet_soh(run.config.sim)]
    conf["speedup"] = run.config.speedup
    conf["autopilot"] = run.config.autopilot
    arrivals = [r.order.arrival_s for r in fc.fc.records.values()]
    m = summarize(
        arrivals_s=arrivals,
        delivery_times_s=fc.delivery_times_s(),
        pending_arrivals_s=fc.pending_arrivals(),
        aborted=fc.stats.aborted,
        lost=fc.stats.lost,
        horizon_s=max(end_sim_s, 1e-9),
        accuracy_by_week=None,
        wall_s=wall_s,
        config=conf,
    )
    m["uavs"] = [
        {
            "uav_id": s.uav_id,
            "soh": conf["soh"][s.uav_id],
            "delivered": s.agent.delivered_count,
            "aborted": s.agent.aborted_count,
            "state": s.agent.state.value,
        }
        for s in run.agents
    ]
    m["withdrawn"] = [list(w) for w in fc.stats.withdrawn]
    m["late_slots"] = fc.stats.late_slots
    m["rejected_orders"] = fc.stats.rejected_orders
    return m


async def _bring_home(run: LiveRun) -> None:
    """Nothing is left mid-air silently: RTL every airborne vehicle and wait for it."""
    flying = [
        s
        for s in run.agents
        if s.agent.state in (UavState.DELIVER, UavState.RETURN)
        or s.vehicle.status.landed is not LandedState.ON_GROUND
    ]
    for s in flying:
        with contextlib.suppress(LinkError):
            await s.vehicle.return_to_launch()
    deadline = time.monotonic() + run.config.land_timeout_s
    while flying and time.monotonic() < deadline:
        flying = [
            s
            for s in flying
            if s.vehicle.status.landed is not LandedState.ON_GROUND
            and not s.vehicle.status.emergency
        ]
        await asyncio.sleep(0.1)
    run.airborne_at_end = [s.uav_id for s in flying]
    if flying:
        log.error("vehicles still in the air at the end: %s", run.airborne_at_end)
