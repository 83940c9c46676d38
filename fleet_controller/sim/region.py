"""Several fulfilment centres in the fast simulator: one :class:`Simulation` per FC.

The orders and their routing are :mod:`fleet_controller.core.region`'s (the same for
``fleet run``); each FC is a cell, a paper trial with the orders routed to it. With
``nearest`` routing the cells are independent and run one after the other; an
``auction`` plays them side by side, order by order.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from fleet_controller.core.config import SimConfig
from fleet_controller.core.metrics import summarize_region
from fleet_controller.core.region import RegionOrders, auction_winner, cell_configs, region_orders
from fleet_controller.sim.engine import SimResult, Simulation

__all__ = ["run_region"]


def run_region(config: SimConfig, **kwargs: Any) -> SimResult:
    """Run every FC of the region and merge their records.

    One FC gives exactly the paper trial's :class:`SimResult`. With several, the metrics
    are the region's (every order, delivery and abort), plus ``fcs``: one record per FC
    (its position, its UAVs, and the same measures for its orders), and each UAV in
    ``uavs`` carries its ``fc``.
    """
    started = time.perf_counter()
    orders = region_orders(config)
    cells = cell_configs(config)
    if config.routing == "auction" and len(cells) > 1:
        orders, results = _auction(config, orders, cells, kwargs)
    else:
        results = [
            Simulation(c, schedule=orders.schedule(j), **kwargs).run() for j, c in enumerate(cells)
        ]
    if len(cells) == 1:
        return results[0]
    return _merge(config, orders, cells, results, time.perf_counter() - started)


def _auction(
    config: SimConfig, orders: RegionOrders, cells: list[SimConfig], kwargs: dict[str, Any]
) -> tuple[RegionOrders, list[SimResult]]:
    """Every order to the FC (within reach) that offers the earliest start when it arrives.

    The FCs play side by side, each up to the arrival of the next order it is asked about;
    an FC out of reach of an order does not need to know about it, so it is only brought
    up to date when it is asked.
    """
    empty = tuple(np.empty(0) for _ in range(4))
    sims = [Simulation(c, schedule=empty, **kwargs) for c in cells]  # type: ignore[arg-type]
    reach = config.distance_max_m
    nearest = orders.fc
    fc = np.empty_like(nearest)
    for k in range(orders.arrival_s.size):
        t = float(orders.arrival_s[k])
        mass = float(orders.mass_kg[k])
        row = orders.distances_from_fcs(k)
        # The earliest offer wins, then the shorter flight, then the lower FC index. An
        # FC whose bound (its queue and its flight out) is later than the best offer so
        # far cannot win: the FCs are asked in the order of their bounds until then.
        windows: dict[int, Any] = {}

        def ask(j: int) -> float:
            value, windows[j] = sims[j].offer(t, float(row[j]), mass)  # noqa: B023
            return value

        j, value = auction_winner(
            (
                (sims[j].offer_bound(t, float(row[j])), float(row[j]), j)
                for j in np.flatnonzero(row <= reach).tolist()
            ),
            ask,
            int(nearest[k]),
        )
        fc[k] = j
        w = windows.get(j) if math.isfinite(value) else None
        sims[j].feed(t, float(row[j]), mass, orders.bearing_from(k, j), windows=w)
    return orders.routed(fc), [s.finish() for s in sims]


def _merge(
    config: SimConfig,
    orders: RegionOrders,
    cells: list[SimConfig],
    results: list[SimResult],
    wall_s: float,
) -> SimResult:
    assert config.fcs is not None
    events: list[tuple[Any, ...]] = []
    for j, (c, r) in enumerate(zip(cells, results, strict=True)):
        ids = np.flatnonzero(orders.fc == j)
        events.extend(
            (e[0], e[1], j * c.uavs + e[2] if e[2] >= 0 else e[2], _global(ids, e[3]), *e[4:])
            for e in r.events
        )
    metrics = summarize_region(
        fcs=config.fcs,
        cells=[r.metrics for r in results],
        delivery_times_s=[r.delivery_times_s for r in results],
        pending_arrivals_s=[r.pending_arrivals_s for r in results],
        placed_here=orders.placed_counts(),
        horizon_s=config.horizon_s,
        wall_s=wall_s,
        config=config.to_dict(),
    )
    return SimResult(
        metrics=metrics,
        events=sorted(events, key=lambda e: e[0]),
        policies=[p for r in results for p in r.policies],
        auctions=sum(r.auctions for r in results),
    )


def _global(ids: np.ndarray, order_id: Any) -> Any:
    """A cell's order id as the region's (its index in :class:`RegionOrders`)."""
    if isinstance(order_id, int) and 0 <= order_id < ids.size:
        return int(ids[order_id])
    return order_id
