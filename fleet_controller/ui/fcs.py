"""Several fulfilment centres in one view (``fleet run --fcs N``, one process).

The views of a run (the web page, the dashboard, the record, the GeoJSON export) follow
one :class:`~fleet_controller.runtime.live.LiveRun`; with several FCs they follow each
FC's run, attached one by one as the FCs open
(:func:`~fleet_controller.runtime.region.open_region`'s ``on_fc_start``). UAV ids and
order ids repeat from FC to FC, so a vehicle is ``(fc, uav_id)`` and an order
``(fc, order_id)``. This module holds what those views share; nothing here does I/O.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fleet_controller.runtime.live import LiveRun

__all__ = ["STATES", "fc_home", "region_counters", "state_counts", "uav_base"]

#: UAV states in the order a summary lists them.
STATES = ("wait", "prepare", "deliver", "return", "lost")


def fc_home(run: LiveRun) -> tuple[float, float, float] | None:
    """Where FC ``run`` is: its vehicles' home (the configured one before they report)."""
    if run.agents:
        h = run.agents[0].vehicle.home
        return (float(h[0]), float(h[1]), float(h[2]) if len(h) > 2 else 0.0)
    home = run.config.home
    if home is None:
        return None
    return (float(home[0]), float(home[1]), float(home[2]) if len(home) > 2 else 0.0)


def uav_base(j: int, uavs_per_fc: int) -> int:
    """The region-wide id of FC ``j``'s UAV 0: FC ``j``'s UAV ``i`` is ``base + i``, as
    in the region's ``--json`` record (``uavs``, each with its ``fc``)."""
    return j * uavs_per_fc


def state_counts(run: LiveRun) -> dict[str, int]:
    """How many of ``run``'s UAVs are in each state (every state of :data:`STATES`)."""
    seen = Counter(s.agent.state.value for s in run.agents)
    return {k: int(seen.get(k, 0)) for k in STATES}


def region_counters(counters: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """The FCs' counters summed (every FC's keys; ``withdrawn`` counts UAVs, which are
    each FC's own, so the sum counts each ``(fc, uav)`` once)."""
    out: dict[str, int] = {}
    for c in counters:
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v or 0)
    return out
