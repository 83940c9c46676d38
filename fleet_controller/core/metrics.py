"""The paper's performance measures, computed the same way for every mode of running.

``summarize`` turns the raw outcome of a run (orders, deliveries, aborts, losses, learned
policies) into the flat record that ``fleet sim --json`` and ``fleet run --json`` print.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["FC_KEYS", "METRIC_KEYS", "backlog_age_h_by_week", "summarize", "summarize_region"]

WEEK_S = 7 * 24 * 3600.0

#: Keys of the summary record, in order (DESIGN.md "Outputs").
METRIC_KEYS = (
    "orders",
    "delivered",
    "aborted",
    "lost",
    "delivery_time_median_min",
    "delivery_time_mean_min",
    "backlog_age_h_by_week",
    "pending",
    "decision_accuracy_by_week",
    "sim_hours",
    "wall_s",
    "config",
)


def n_weeks(horizon_s: float) -> int:
    """Number of (possibly partial) weeks in the horizon."""
    return max(1, math.ceil(horizon_s / WEEK_S - 1e-9))


def backlog_age_h_by_week(pending_arrivals_s: Sequence[float], horizon_s: float) -> list[float]:
    """Cumulative age (h) at the end of the run of the orders still pending, by arrival week."""
    out = [0.0] * n_weeks(horizon_s)
    for a in pending_arrivals_s:
        w = min(int(a // WEEK_S), len(out) - 1)
        out[w] += (horizon_s - a) / 3600.0
    return out


def summarize(
    *,
    arrivals_s: Sequence[float],
    delivery_times_s: Sequence[float],
    pending_arrivals_s: Sequence[float],
    aborted: int,
    lost: int,
    horizon_s: float,
    accuracy_by_week: Sequence[float] | None,
    wall_s: float,
    config: dict[str, Any],
) -> dict[str, Any]:
    """The flat summary record (keys :data:`METRIC_KEYS`)."""
    dt = np.asarray(delivery_times_s, dtype=float) / 60.0
    return {
        "orders": len(arrivals_s),
        "delivered": int(dt.size),
        "aborted": int(aborted),
        "lost": int(lost),
        "delivery_time_median_min": float(np.median(dt)) if dt.size else None,
        "delivery_time_mean_min": float(np.mean(dt)) if dt.size else None,
        "backlog_age_h_by_week": backlog_age_h_by_week(pending_arrivals_s, horizon_s),
        "pending": len(pending_arrivals_s),
        "decision_accuracy_by_week": (
            [float(a) for a in accuracy_by_week] if accuracy_by_week is not None else None
        ),
        "sim_hours": horizon_s / 3600.0,
        "wall_s": float(wall_s),
        "config": config,
    }


#: Per-FC keys of a region's record (``fcs``), besides the FC's position and fleet: the
#: summary record's measures.
FC_KEYS = tuple(k for k in METRIC_KEYS if k not in ("sim_hours", "wall_s", "config"))


def summarize_region(
    *,
    fcs: Sequence[tuple[float, float]],
    cells: Sequence[Mapping[str, Any]],
    delivery_times_s: Sequence[Sequence[float]],
    pending_arrivals_s: Sequence[Sequence[float]],
    placed_here: Sequence[int],
    horizon_s: float,
    wall_s: float,
    config: dict[str, Any],
) -> dict[str, Any]:
    """The record of several FCs: the region's measures over every order, plus ``fcs``
    (each FC's position, fleet and measures, :data:`FC_KEYS`) and every UAV in ``uavs``
    with its ``fc`` (and ids numbered across the region, FC by FC).

    ``cells`` are the FCs' own records (as :func:`summarize` makes them, with ``uavs``);
    ``delivery_times_s`` and ``pending_arrivals_s`` their raw times, FC by FC.
    """
    acc = [c.get("decision_accuracy_by_week") for c in cells]
    accuracy = (
        None
        if any(a is None for a in acc)
        else [float(np.mean(w)) for w in zip(*acc, strict=False)]  # type: ignore[arg-type]
    )
    arrivals = int(sum(c["orders"] for c in cells))
    weeks = max(len(c["backlog_age_h_by_week"]) for c in cells)
    backlog = [
        float(
            sum(c["backlog_age_h_by_week"][w] for c in cells if w < len(c["backlog_age_h_by_week"]))
        )
        for w in range(weeks)
    ]
    record = summarize(
        arrivals_s=range(arrivals),  # only their number counts here
        delivery_times_s=[t for ts in delivery_times_s for t in ts],
        pending_arrivals_s=[t for ts in pending_arrivals_s for t in ts],
        aborted=sum(int(c["aborted"]) for c in cells),
        lost=sum(int(c["lost"]) for c in cells),
        horizon_s=horizon_s,
        accuracy_by_week=accuracy,
        wall_s=wall_s,
        config=config,
    )
    # Each FC's backlog at its own end (FCs in the loop start and stop at their own times)
    record["backlog_age_h_by_week"] = backlog
    uavs: list[dict[str, Any]] = []
    per_fc: list[dict[str, Any]] = []
    for j, c in enumerate(cells):
        fleet = list(c.get("uavs") or [])
        base = len(uavs)
        uavs.extend({**u, "uav_id": base + int(u["uav_id"]), "fc": j} for u in fleet)
        per_fc.append(
            {
                "fc": j,
                "east_m": float(fcs[j][0]),
                "north_m": float(fcs[j][1]),
                "uavs": len(fleet),
                "placed_here": int(placed_here[j]),
                **{k: c.get(k) for k in FC_KEYS},
                "seed": c["config"]["seed"],
            }
        )
    record["uavs"] = uavs
    record["fcs"] = per_fc
    return record
