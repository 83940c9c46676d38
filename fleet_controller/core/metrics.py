"""The paper's performance measures, computed the same way for every mode of running.

``summarize`` turns the raw outcome of a run (orders, deliveries, aborts, losses, learned
policies) into the flat record that ``fleet sim --json`` and ``fleet run --json`` print.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["METRIC_KEYS", "backlog_age_h_by_week", "summarize"]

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
