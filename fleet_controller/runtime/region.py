"""Several fulfilment centres in the loop: one :func:`open_fleet` per FC, on one clock.

The region of ``config.sim.fcs`` (see :mod:`fleet_controller.sim.region`, which draws and
routes the orders for both drivers): FC ``j`` is at its position east and north of
``config.home`` (CMAC by default), runs its own FC service, bus and agents, and flies its
own emulated fleet, homed there, on its own MAVLink links (one UDP port per vehicle, so
sysids repeat from FC to FC and a region is not limited to 255 vehicles). Every emulator
and every FC share one :class:`~fleet_controller.runtime.clock.ScaledClock` (in several
processes, clocks with one origin on the wall clock); each FC reads it from the instant its
own vehicles were ready, as one FC alone does, so each FC has its own operation period.

The record is the region's (:func:`fleet_controller.core.metrics.summarize_region`): each
FC measured over its own period, the live keys summed (late slots, rejected orders) or
listed per FC.

``--routing auction``: the FCs share one sim time (every FC's vehicles are opened first,
then every FC starts at 0 together), and a router (:func:`route_by_auction`; over
processes, in the parent) holds the auction of
:mod:`fleet_controller.core.region` at each order's arrival. It asks each FC within reach
for an :class:`~fleet_controller.core.messages.Offer`
(:meth:`~fleet_controller.runtime.fc_service.FcService.offer`, from each of its agents'
:meth:`~fleet_controller.runtime.agent_service.AgentService.earliest_start_s`) and gives
the order to the winner (:meth:`~fleet_controller.runtime.fc_service.FcService.take_order`).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import multiprocessing
import os
import queue
import signal
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import AsyncExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from energy.geo import offset_latlon
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.messages import Offer, OfferRequest, parse_message
from fleet_controller.core.metrics import summarize_region
from fleet_controller.core.region import (
    RegionOrders,
    auction_winner,
    cell_configs,
    flight_out_s,
    offer_bound_s,
    region_orders,
)
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.runtime.fc_service import FcService
from fleet_controller.runtime.fleet import (
    LiveConfig,
    LiveRun,
    fleet_metrics,
    open_emulated_vehicles,
    open_fleet,
)
from mav_sim import DEFAULT_HOME

__all__ = [
    "FcOutcome",
    "RegionRun",
    "cell_live_config",
    "cell_live_configs",
    "merge_outcomes",
    "open_region",
    "region_metrics",
    "route_by_auction",
    "run_region_live",
]

log = logging.getLogger("fleet_controller.runtime.region")

#: What ``--routing auction`` needs, and what it says to a run that cannot give it.
_AUCTION_HERE = (
    "--routing auction needs every FC of the region in one process, where its router asks "
    "each FC for an offer when an order arrives: run them with fleet run --fcs N --routing "
    "auction (without --processes)"
)


def _suffixed(path: str | None, j: int) -> str | None:
    if path is None:
        return None
    p = Path(path)
    return str(p.with_name(f"{p.stem}-fc{j}{p.suffix}"))


def cell_live_config(
    config: LiveConfig, j: int, *, default_home: bool = True, routed_here: bool = False
) -> LiveConfig:
    """FC ``j``'s own :class:`LiveConfig`: its cell (seed, fleet) and its home, east and
    north of ``config.home`` by its position. Without ``config.home`` the positions are
    from CMAC (the emulator's home), or, with ``default_home=False`` (a split FC, whose
    vehicles are elsewhere), the FC's home stays unknown unless it is the origin.

    A split deployment runs ``fleet fc`` and the ``fleet agent`` processes of FC ``j``
    with it (``--fc-index j``). One FC at the origin is ``config`` as the paper runs it.
    ``routed_here``: the region's router runs with this FC (:func:`open_region`, one
    process); without it ``--routing auction`` is refused.
    """
    sim = config.sim
    if sim.fcs is None:
        if j != 0:
            raise ConfigError(f"--fc-index {j!r} needs --fcs (several FCs); one FC is index 0")
        return config
    if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < sim.n_fcs:
        raise ConfigError(f"--fc-index must be in 0..{sim.n_fcs - 1}, got {j!r}")
    if sim.n_fcs > 1 and sim.routing == "auction" and not routed_here:
        raise ConfigError(
            f"{_AUCTION_HERE}; a split FC (fleet fc --fc-index J) takes the orders of the "
            "nearest FC: use --routing nearest there"
        )
    if sim.n_fcs > 1 and sim.routing not in ("nearest", "auction"):
        raise ConfigError(f"--routing {sim.routing} runs in the fast simulator (fleet sim) only")
    east, north = sim.fcs[j]
    cell = cell_configs(sim)[j]
    if config.home is None and (not default_home or (east, north) == (0.0, 0.0)):
        return dataclasses.replace(config, sim=cell)  # at the origin, or not known here
    home = tuple(config.home) if config.home is not None else DEFAULT_HOME
    alt = home[2] if len(home) == 3 else DEFAULT_HOME[2]
    lat, lon = offset_latlon(home[0], home[1], north_m=north, east_m=east)
    return dataclasses.replace(config, sim=cell, home=(lat, lon, alt))


def cell_live_configs(config: LiveConfig) -> list[LiveConfig]:
    """One :class:`LiveConfig` per FC in one process: :func:`cell_live_config`, each with
    its own tlog (``NAME-fcJ.tlog``), order store (``NAME-fcJ.sqlite``) and state
    directory (``DIR/fcJ``)."""
    sim = config.sim
    if sim.fcs is None:
        return [config]
    for flag, name in (
        ("--connect", "connect"),
        ("--orders-file", "orders_file"),
    ):
        if getattr(config, name):
            raise ConfigError(f"{flag} ({name}) takes one FC; not supported with --fcs yet")
    if config.base_port is not None:
        raise ConfigError("--base-port takes one FC; with --fcs the ports are picked free")
    return [
        dataclasses.replace(
            cell_live_config(config, j, routed_here=True),
            tlog=_suffixed(config.tlog, j),
            store_path=_suffixed(config.store_path, j),
            state_dir=None if config.state_dir is None else f"{config.state_dir}/fc{j}",
        )
        for j in range(sim.n_fcs)
    ]


@dataclass
class RegionRun:
    """A running region: its FCs' runs (``runs[k]`` is FC ``indices[k]``) and the routed
    orders (with ``--routing auction``, routed up to ``orders_routed`` as they arrive)."""

    config: LiveConfig
    orders: RegionOrders
    runs: list[LiveRun] = field(default_factory=list)
    clock: ScaledClock | None = None
    indices: list[int] = field(default_factory=list)  #: the FC index of each run
    #: ``--routing auction``: the router's task, the orders routed so far (the first
    #: ``orders_routed`` of ``orders``) and how many offers it asked for
    router: asyncio.Task[None] | None = None
    orders_routed: int | None = None
    offers: int = 0
    _started_perf: float = field(default_factory=time.perf_counter)

    async def wait(self, stop: asyncio.Event | None = None) -> None:
        """Until every FC reached its horizon, or ``stop`` is set (a router that fails
        raises its error here)."""
        runs = asyncio.ensure_future(asyncio.gather(*(r.wait(stop) for r in self.runs)))
        try:
            if self.router is not None:
                await asyncio.wait([runs, self.router], return_when=asyncio.FIRST_COMPLETED)
                if self.router.done() and not self.router.cancelled():
                    self.router.result()  # its error, if it failed
            await runs
            if self.router is not None and not (stop is not None and stop.is_set()):
                # the FCs reached the horizon: the orders before it that the router has
                # not handed out yet (it ran late) are still placed, pending
                await self.router
        finally:
            if not runs.done():
                runs.cancel()
                await asyncio.gather(runs, return_exceptions=True)

    def placed(self) -> np.ndarray | None:
        """Which orders were handed to an FC (``--routing auction``), else None (all of
        them, each FC revealing its own up to its end)."""
        if self.orders_routed is None:
            return None
        return np.arange(self.orders.arrival_s.size) < self.orders_routed


@contextlib.asynccontextmanager
async def open_region(
    config: LiveConfig,
    *,
    fcs: Sequence[int] | None = None,
    clock: ScaledClock | None = None,
    on_fc_start: Callable[[int, LiveRun], None] | None = None,
    epoch: Callable[[], Awaitable[float]] | None = None,
    **kwargs: Any,
) -> AsyncIterator[RegionRun]:
    """Start the FCs of ``config.sim.fcs`` (each an :func:`open_fleet`) and yield them.

    ``fcs``: the indices of the FCs to run here (default all; the others run elsewhere,
    :func:`run_region_live` with ``processes``). ``clock``: the region's clock (default a
    new :class:`ScaledClock`). ``kwargs`` go to each :func:`open_fleet`. On exit every FC
    stops and brings its vehicles home, the last started first.

    ``on_fc_start(j, run)`` is called as soon as FC ``j`` runs (its bus subscribed, as
    ``run_live``'s ``on_start``), before the next FC opens: a view or a recorder attached
    there misses nothing of an FC that started before the others.

    With ``--routing auction`` the FCs share one sim time: every FC's vehicles are opened
    first, and then every FC starts at sim time 0 at once (the instant ``epoch`` returns,
    on ``clock``; default: when the last vehicle here is ready). With every FC here, the
    router runs here too (:func:`route_by_auction`), once every FC runs; with some
    elsewhere, ``epoch`` is needed (:func:`run_region_live` with ``processes``: the
    router is in the parent).
    """
    if config.sim.fcs is None:
        raise ConfigError("open_region needs sim.fcs (FC positions); one FC is open_fleet")
    for name in ("schedule", "vehicles", "bus", "mavlink_url", "mqtt_url", "client_id"):
        if name in kwargs:
            raise ConfigError(
                f"open_region picks {name} for each FC itself (one MQTT prefix per FC: run "
                "fleet fc --fc-index J for each)"
            )
    orders = region_orders(config.sim)
    # all here: one paced clock that holds sim time back while the process is behind
    paced = config.paced_clock() if clock is None else None
    cores = min(os.cpu_count() or 1, config.sim.n_fcs)
    if paced is not None and cores > 1:  # the other cores are idle: say how to use them
        paced.remedy = (
            f"a lower --speedup, or --processes {cores} (the FCs on {cores} cores), keeps up"
        )
    region = RegionRun(config, orders, clock=clock or paced)
    cells = cell_live_configs(config)
    wanted = list(range(len(cells)) if fcs is None else fcs)
    auction = config.sim.routing == "auction" and len(cells) > 1
    routed_here = wanted == list(range(len(cells)))
    if auction and not routed_here and epoch is None:
        raise ConfigError(_AUCTION_HERE)
    async with AsyncExitStack() as stack:
        if paced is not None:
            await stack.enter_async_context(paced.pacing())
        if not auction:
            for j in wanted:
                run = await stack.enter_async_context(
                    open_fleet(cells[j], clock=region.clock, schedule=orders.schedule(j), **kwargs)
                )
                region.runs.append(run)
                region.indices.append(j)
                if on_fc_start is not None:
                    on_fc_start(j, run)
            yield region
            return
        opened = [await open_emulated_vehicles(stack, cells[j], region.clock) for j in wanted]
        start = region.clock.now() if epoch is None else await epoch()
        shared = region.clock.since(start)
        empty = tuple(np.empty(0) for _ in range(4))
        for j, (vehicles, emulator) in zip(wanted, opened, strict=True):
            run = await stack.enter_async_context(
                open_fleet(cells[j], clock=shared, vehicles=vehicles, schedule=empty, **kwargs)
            )
            run.emulator = emulator
            region.runs.append(run)
            region.indices.append(j)
            if on_fc_start is not None:
                on_fc_start(j, run)
        if routed_here:
            region.orders_routed = 0
            region.router = asyncio.create_task(
                route_by_auction(region), name="fleet[region].router"
            )
            stack.push_async_callback(_cancelled, region.router)  # first, on the way out
        yield region


async def _cancelled(task: asyncio.Task[Any]) -> None:
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)


def fc_offer(run: LiveRun, request: OfferRequest, fc: int) -> Offer:
    """FC ``fc``'s :class:`~fleet_controller.core.messages.Offer` for ``request``, from
    the earliest starts of its agents (all in this process)."""
    assert run.fc is not None
    starts = {
        s.uav_id: s.earliest_start_s(request.distance_m, request.mass_kg, after_s=request.time_s)
        for s in run.agents
    }
    return run.fc.offer(request, starts, fc=fc)


#: ``decide(k, t, row, mass, within, nearest)``: the FC that takes order ``k`` (arriving
#: at ``t``, ``row[j]`` m from FC ``j``, FCs ``within`` in reach) and its offer.
Decide = Callable[[int, float, np.ndarray, float, list[int], int], Awaitable[tuple[int, float]]]
#: ``take(fc, arrival_s, distance_m, mass_kg, bearing_deg)``: hand an order to an FC.
Take = Callable[[int, float, float, float, float], None]


async def _route(region: RegionRun, clock: Any, decide: Decide, take: Take) -> None:
    """Route the region's orders as they arrive (see :func:`route_by_auction`)."""
    cfg = region.config
    nearest = region.orders
    fc = nearest.fc.copy()
    reach = cfg.sim.distance_max_m
    region.orders_routed = 0
    for k in range(nearest.arrival_s.size):
        t = float(nearest.arrival_s[k])
        if t >= cfg.horizon_s:
            break
        await clock.sleep_until(t)
        row = nearest.distances_from_fcs(k)
        mass = float(nearest.mass_kg[k])
        within = np.flatnonzero(row <= reach).tolist()
        j, value = await decide(k, t, row, mass, within, int(nearest.fc[k]))
        take(j, t, float(row[j]), mass, nearest.bearing_from(k, j))
        fc[k] = j
        region.orders = nearest.routed(fc)
        region.orders_routed = k + 1
        if not math.isfinite(value):
            log.info("order %d at %.0f s: no FC could offer; FC %d (nearest) takes it", k, t, j)


async def route_by_auction(region: RegionRun) -> None:
    """Route the region's orders as they arrive: the auction between FCs, in the loop.

    At each order's arrival ``t`` (on the FCs' shared clock; an order that arrived before
    the router started is routed at once, with its own arrival time), every FC within
    ``distance_max_m`` is asked for an offer (:func:`fc_offer`) in the order of its bound,
    as the fast simulator asks (:func:`~fleet_controller.core.region.auction_winner`);
    the winner takes the order. Orders from the horizon on are not placed.
    """
    sim = region.config.sim
    runs = dict(zip(region.indices, region.runs, strict=True))
    clock = region.runs[0].clock
    assert clock is not None

    def fc_of(j: int) -> FcService:
        service = runs[j].fc
        assert service is not None
        return service

    async def decide(
        k: int, t: float, row: np.ndarray, mass: float, within: list[int], nearest: int
    ) -> tuple[int, float]:
        def ask(j: int) -> float:
            region.offers += 1
            request = OfferRequest(order_id=k, distance_m=float(row[j]), mass_kg=mass, time_s=t)
            return fc_offer(runs[j], request, j).value

        out = [flight_out_s(row[j], sim.delivery_radius_m, sim.energy.speed_m_s) for j in within]
        candidates = [
            (offer_bound_s(t, fc_of(j).queued_orders(), sim.advert_period_s, o), float(row[j]), j)
            for j, o in zip(within, out, strict=True)
        ]
        return auction_winner(candidates, ask, nearest)

    def take(j: int, t: float, d: float, m: float, b: float) -> None:
        fc_of(j).take_order(t, d, m, b)

    await _route(region, clock, decide, take)


@dataclass(frozen=True, slots=True)
class FcOutcome:
    """What one FC of a region did: its record and raw times (picklable, for merging)."""

    fc: int
    metrics: dict[str, Any]
    delivery_times_s: list[float]
    pending_arrivals_s: list[float]

    @classmethod
    def of(cls, j: int, run: LiveRun) -> FcOutcome:
        """FC ``j``'s outcome from its finished run."""
        assert run.fc is not None
        return cls(j, fleet_metrics(run), run.fc.delivery_times_s(), run.fc.pending_arrivals())


def region_metrics(region: RegionRun) -> dict[str, Any]:
    """The region's record: every FC's ``fleet_metrics`` merged, and ``fcs`` per FC."""
    outcomes = [FcOutcome.of(j, r) for j, r in zip(region.indices, region.runs, strict=True)]
    return merge_outcomes(
        region.config,
        outcomes,
        region.orders,
        time.perf_counter() - region._started_perf,
        routed=region.placed(),
    )


def merge_outcomes(
    config: LiveConfig,
    outcomes: Sequence[FcOutcome],
    orders: RegionOrders,
    wall_s: float,
    *,
    routed: np.ndarray | None = None,
) -> dict[str, Any]:
    """The region's record from every FC's :class:`FcOutcome` (in any order).

    ``routed``: which orders were handed to an FC (``--routing auction``); default all.
    """
    sim = config.sim
    assert sim.fcs is not None
    outcomes = sorted(outcomes, key=lambda o: o.fc)
    if [o.fc for o in outcomes] != list(range(sim.n_fcs)):
        raise ValueError(f"outcomes of FCs {[o.fc for o in outcomes]}, not of all {sim.n_fcs}")
    cells = [o.metrics for o in outcomes]
    # The orders each FC's surroundings placed before the end of the FC that took them
    # (each FC in the loop ends its operation period at its own time).
    end_s = np.array([c["sim_hours"] * 3600.0 for c in cells])
    placed = orders.arrival_s < end_s[orders.fc]
    if routed is not None:
        placed &= routed
    conf = sim.to_dict()
    conf["speedup"] = config.speedup
    conf["autopilot"] = config.autopilot
    record = summarize_region(
        fcs=sim.fcs,
        cells=cells,
        delivery_times_s=[o.delivery_times_s for o in outcomes],
        pending_arrivals_s=[o.pending_arrivals_s for o in outcomes],
        placed_here=orders.placed_counts(placed),
        horizon_s=max(c["sim_hours"] for c in cells) * 3600.0,
        wall_s=wall_s,
        config=conf,
    )
    for key in ("late_slots", "rejected_orders"):
        record[key] = sum(int(c[key]) for c in cells)
    # one clock in a process: the most any FC's process was held back
    record["clock_held_s"] = max(float(c.get("clock_held_s", 0.0)) for c in cells)
    for key in ("airborne_at_end", "missing"):
        record[key] = [[j, u] for j, c in enumerate(cells) for u in c[key]]
    record["withdrawn"] = [[*w, j] for j, c in enumerate(cells) for w in c["withdrawn"]]
    record["stopped_early"] = any(c["stopped_early"] for c in cells)
    return record


async def run_region_live(
    config: LiveConfig,
    *,
    stop: asyncio.Event | None = None,
    processes: int = 1,
    **kwargs: Any,
) -> dict[str, Any]:
    """Run every FC of the region until its horizon (or ``stop``); the region's record.

    ``processes`` > 1 spreads the FCs over that many processes (FC ``j`` in process
    ``j % processes``), each with its FCs' emulators and services in one event loop, all
    on clocks with one origin on the wall clock: a large region uses every core. With
    ``--routing auction`` the router runs here, in the parent: at each order it asks the
    FCs within reach for their offers, each in its process, all at once (asking every FC
    picks the winner that asking in the order of the bounds picks), and hands the order
    to the winner's process; the FCs share one sim time, which starts once every
    process's vehicles are ready.
    """
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise ConfigError(f"processes must be a whole number >= 1, got {processes!r}")
    n = config.sim.n_fcs
    if processes == 1 or n == 1:
        async with open_region(config, **kwargs) as region:
            await region.wait(stop)
        return region_metrics(region)
    started = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    halt = ctx.Event()
    results = ctx.Queue()
    origin = time.time()
    groups = [list(range(k, n, processes)) for k in range(min(processes, n))]
    auction = config.sim.routing == "auction"
    inboxes = [ctx.Queue() if auction else None for _ in groups]
    # routed by auction: one sim time in every process, held back together (wall s)
    held = ctx.Value("d", 0.0) if auction else None
    workers = [
        ctx.Process(
            target=_region_worker,
            args=(config, group, origin, halt, results, kwargs, inboxes[k], held),
            name=f"fleet-region-{k}",
            daemon=True,
        )
        for k, group in enumerate(groups)
    ]
    for w in workers:
        w.start()
    router = _RemoteRouter(config, groups, inboxes, origin, held) if auction else None
    pacing = contextlib.AsyncExitStack()
    if router is not None:
        await pacing.enter_async_context(router.clock.pacing())
    outcomes: list[FcOutcome] = []
    errors: list[str] = []
    grace_s = config.land_timeout_s + 30.0  # for the others to land and report, once halted
    halted_at: float | None = None
    try:
        while len(outcomes) < n:
            if router is not None and (failed := router.failure()) is not None:
                errors.append(failed)
            if halted_at is None and (errors or (stop is not None and stop.is_set())):
                halt.set()  # one FC failed, or the run is stopped: every FC lands and reports
                halted_at = time.monotonic()
                if router is not None:
                    router.stop()
            got = await asyncio.to_thread(_get, results, 0.2)
            if isinstance(got, FcOutcome):
                outcomes.append(got)
                continue
            if isinstance(got, tuple):  # the auction's traffic
                if router is not None and halted_at is None:
                    router.handle(got)
                continue
            if got is not None:
                errors.append(got)
                continue
            for w in workers:  # a worker killed (OOM, SIGKILL) says nothing: notice it
                if w.exitcode not in (None, 0) and not any(e.startswith(w.name) for e in errors):
                    errors.append(f"{w.name}: exited with code {w.exitcode}")
            if not any(w.is_alive() for w in workers):
                break  # all gone: nothing more will come
            if halted_at is not None and time.monotonic() - halted_at > grace_s:
                errors.append(f"no answer {grace_s:.0f} s after the stop")
                break
    finally:
        halt.set()
        if router is not None:
            await router.close()
        await pacing.aclose()
        for w in workers:
            await asyncio.to_thread(w.join, grace_s)
            if w.is_alive():
                w.kill()
    if errors or len(outcomes) != n:
        raise RuntimeError(
            f"{n - len(outcomes)} of {n} FCs did not finish: "
            + "; ".join(errors or ["a process ended without a word"])
        )
    wall_s = time.perf_counter() - started
    if router is None:
        return merge_outcomes(config, outcomes, region_orders(config.sim), wall_s)
    region = router.region
    return merge_outcomes(config, outcomes, region.orders, wall_s, routed=region.placed())


#: Wall seconds the router waits for an FC's offer in another process (then: no offer).
OFFER_TIMEOUT_S = 2.0
#: Wall seconds a process whose FCs reached the horizon waits for the router's last orders.
ROUTER_END_WAIT_S = 10.0


class _RemoteRouter:
    """The auction's router in the parent of a region over processes (see
    :func:`run_region_live`). It talks to each worker through that worker's inbox
    (``("epoch", t)``, ``("ask", id, OfferRequest dict, fc)``, ``("take", fc, t, d, m,
    b)``); the workers answer on the shared results queue (``("vehicles", k)``,
    ``("ready", k)``, ``("offer", id, Offer dict)``), read by :meth:`handle`."""

    def __init__(
        self,
        config: LiveConfig,
        groups: list[list[int]],
        inboxes: list[Any],
        origin: float,
        held: Any = None,
    ) -> None:
        self.config = config
        #: the region's sim time, as every worker reads it (``held``: shared, see PacedClock)
        self.clock = config.paced_clock(origin=origin, time_fn=time.time, shared_held=held)
        self.groups = groups
        self.inboxes = inboxes
        self.where = {j: k for k, g in enumerate(groups) for j in g}
        self.region = RegionRun(config, region_orders(config.sim))
        self.epoch_s: float | None = None
        self.vehicles_ready: set[int] = set()
        self.ready: set[int] = set()
        self.task: asyncio.Task[None] | None = None
        self._pending: dict[int, asyncio.Future[Offer]] = {}
        self._next_id = 0

    def handle(self, item: tuple[Any, ...]) -> None:
        """One message of a worker: its vehicles are ready (once all are, every FC starts
        now: the epoch goes to every worker), its FCs are open (once all are, routing
        starts), or an offer."""
        kind = item[0]
        if kind == "vehicles":
            self.vehicles_ready.add(int(item[1]))
            if len(self.vehicles_ready) == len(self.groups) and self.epoch_s is None:
                self.epoch_s = self.clock.now()
                for inbox in self.inboxes:
                    inbox.put(("epoch", self.epoch_s))
        elif kind == "ready":
            self.ready.add(int(item[1]))
            if len(self.ready) == len(self.groups) and self.task is None:
                self.task = asyncio.create_task(self._run(), name="fleet[region].router")
        elif kind == "offer":
            fut = self._pending.pop(int(item[1]), None)
            offer = parse_message(item[2], expect=Offer)
            if fut is not None and not fut.done() and isinstance(offer, Offer):
                fut.set_result(offer)

    def failure(self) -> str | None:
        """Why the router stopped, if it failed."""
        t = self.task
        if t is None or not t.done() or t.cancelled() or t.exception() is None:
            return None
        return f"the auction's router: {t.exception()!r}"

    def stop(self) -> None:
        if self.task is not None:
            self.task.cancel()

    async def close(self) -> None:
        if self.task is not None:
            await _cancelled(self.task)

    async def _run(self) -> None:
        assert self.epoch_s is not None
        clock = self.clock
        region = self.region
        loop = asyncio.get_running_loop()

        async def decide(
            k: int, t: float, row: np.ndarray, mass: float, within: list[int], nearest: int
        ) -> tuple[int, float]:
            asked: dict[int, asyncio.Future[Offer]] = {}
            for j in within:
                rid = self._next_id
                self._next_id += 1
                asked[j] = self._pending[rid] = loop.create_future()
                request = OfferRequest(order_id=k, distance_m=float(row[j]), mass_kg=mass, time_s=t)
                self.inboxes[self.where[j]].put(("ask", rid, request.to_dict(), j))
            region.offers += len(asked)
            if asked:
                await asyncio.wait(asked.values(), timeout=OFFER_TIMEOUT_S)
            values = {}
            for j, fut in asked.items():
                if fut.done():
                    values[j] = fut.result().value
                else:
                    fut.cancel()
                    values[j] = math.inf
                    log.warning("order %d: FC %d did not offer within %g s", k, j, OFFER_TIMEOUT_S)
            self._pending = {r: f for r, f in self._pending.items() if not f.done()}
            # every FC was asked: no bound prunes any (the winner is the same)
            return auction_winner(
                [(-math.inf, float(row[j]), j) for j in within], values.__getitem__, nearest
            )

        def take(j: int, t: float, d: float, m: float, b: float) -> None:
            self.inboxes[self.where[j]].put(("take", j, t, d, m, b))

        await _route(region, clock.since(self.epoch_s), decide, take)
        for inbox in self.inboxes:  # every order before the horizon was handed out
            inbox.put(("end",))


def _get(q: Any, timeout_s: float) -> Any:
    try:
        return q.get(timeout=timeout_s)
    except queue.Empty:
        return None


def _region_worker(
    config: LiveConfig,
    fcs: list[int],
    origin: float,
    halt: Any,
    results: Any,
    kwargs: dict[str, Any],
    inbox: Any = None,
    held: Any = None,
) -> None:
    """One process of a region: FCs ``fcs``; each FC's outcome (or error text) to
    ``results``. The parent stops it with ``halt``, never with a signal. With ``inbox``
    (``--routing auction``) it also answers the parent's router (:class:`_RemoteRouter`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent asks, with ``halt``
    me = multiprocessing.current_process().name

    async def main() -> None:
        stop = asyncio.Event()
        routed = asyncio.Event()  # the parent's router handed out every order
        runs: dict[int, LiveRun] = {}
        epoch_at: asyncio.Future[float] = asyncio.get_running_loop().create_future()

        async def watch() -> None:
            while not halt.is_set():
                await asyncio.sleep(0.2)
            stop.set()

        async def serve() -> None:
            while True:
                item = await asyncio.to_thread(_get, inbox, 0.2)
                if item is None:
                    continue
                if item[0] == "epoch" and not epoch_at.done():
                    epoch_at.set_result(float(item[1]))
                elif item[0] == "ask":
                    _, rid, data, j = item
                    request = parse_message(data, expect=OfferRequest)
                    if isinstance(request, OfferRequest) and j in runs:
                        offer = fc_offer(runs[j], request, j)
                        results.put(("offer", rid, offer.to_dict()))
                elif item[0] == "take":
                    _, j, t, d, m, b = item
                    fc = runs[j].fc
                    assert fc is not None
                    fc.take_order(t, d, m, b)
                elif item[0] == "end":
                    routed.set()

        async def epoch() -> float:
            results.put(("vehicles", fcs[0]))  # process k runs FCs k, k + P, ...
            stopped = asyncio.create_task(stop.wait())
            try:
                await asyncio.wait([epoch_at, stopped], return_when=asyncio.FIRST_COMPLETED)
            finally:
                stopped.cancel()
            if not epoch_at.done():
                raise RuntimeError("stopped before the region started")
            return epoch_at.result()

        # Routed by auction, every process reads one sim time (one origin on the wall
        # clock), held back together while any of them is behind (``held``). Else each FC
        # here is on its own: the process's own paced clock (None).
        clock = None
        pacing = contextlib.AsyncExitStack()
        tasks = [asyncio.create_task(watch())]
        routing: dict[str, Any] = {}
        if inbox is not None:
            clock = config.paced_clock(origin=origin, time_fn=time.time, shared_held=held)
            await pacing.enter_async_context(clock.pacing())
            tasks.append(asyncio.create_task(serve()))
            routing = {"epoch": epoch}
        try:
            async with (
                pacing,
                open_region(config, fcs=fcs, clock=clock, **routing, **kwargs) as region,
            ):
                runs.update(zip(region.indices, region.runs, strict=True))
                if inbox is not None:
                    results.put(("ready", fcs[0]))
                await region.wait(stop)
                if inbox is not None and not stop.is_set():
                    # the orders the router still hands out before it ends (it ran late)
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(routed.wait(), ROUTER_END_WAIT_S)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        for j, run in zip(region.indices, region.runs, strict=True):
            results.put(FcOutcome.of(j, run))

    try:
        asyncio.run(main())
    except BaseException as exc:  # the parent reports it; nothing is lost silently
        results.put(f"{me}: FCs {fcs}: {exc!r}")
