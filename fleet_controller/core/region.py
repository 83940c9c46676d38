"""Several fulfilment centres in one service area: where orders come from and which FC
takes each (beyond the paper, its future work). Shared by both drivers.

A region is ``config.fcs``: FC positions ``(east_m, north_m)``. Each FC has its own fleet of
``config.uavs`` UAVs, its own queue and advertisement clock, and is a *cell*: a paper trial
of its own with the orders routed to it (:func:`cell_configs`).

Orders come from every FC's surroundings: each FC's area places one order every
``tau_min`` on average, with the paper's distance, bearing and mass draws around that FC
(so the whole area places ``len(fcs)`` times as many). A routing strategy then hands each
order to an FC:

- ``nearest``: the FC closest to the order's position (the FC it was drawn around on a
  tie). Cells are then independent, and each runs exactly as a one-FC trial would.
- ``auction``: when the order arrives, every FC within ``distance_max_m`` of it offers
  when it could deliver it: the start (a UAV of its fleet inside its bid window for the
  order, and the orders queued before it advertised once) plus the flight out. The
  earliest offer wins; the nearest FC on a tie or when no FC can offer a time.

With one FC the region is the paper's trial, the same record for the same seed: the order
draw, the cell's seed and every stream are the one-FC ones.

Random inputs: the orders come from the region's seed as for one FC (at ``tau / K``), the
FC each order is drawn around from its own stream, and cell ``j``'s SoH, initial fits and
accuracy samples from :func:`cell_seed` ``(seed, j)`` (cell 0: the seed itself).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from fleet_controller.core.config import SimConfig
from fleet_controller.core.scenario import order_schedule

__all__ = [
    "RegionOrders",
    "Schedule",
    "auction_winner",
    "cell_configs",
    "cell_seed",
    "earliest_starts",
    "flight_out_s",
    "offer_bound_s",
    "offer_s",
    "region_orders",
]

Schedule = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

#: Spawn key of the stream that picks which FC's surroundings place each order.
_ORIGIN_STREAM = 0x0F0C


def cell_seed(seed: int, j: int) -> int:
    """The seed of cell ``j`` (cell 0 keeps ``seed``: one FC is the paper's trial)."""
    if j == 0:
        return seed
    state = np.random.SeedSequence(seed, spawn_key=(_ORIGIN_STREAM, j)).generate_state(2)
    return int(state[0]) << 32 | int(state[1])


def cell_configs(config: SimConfig) -> list[SimConfig]:
    """One paper trial's configuration per FC (its own seed, no region fields)."""
    return [config.replace(fcs=None, seed=cell_seed(config.seed, j)) for j in range(config.n_fcs)]


@dataclass(frozen=True, slots=True)
class RegionOrders:
    """Every order of the region with where it is and where it went."""

    arrival_s: np.ndarray
    mass_kg: np.ndarray
    origin: np.ndarray  #: the FC whose surroundings placed it
    east_m: np.ndarray
    north_m: np.ndarray
    fc: np.ndarray  #: the FC it was routed to
    distance_m: np.ndarray  #: from that FC
    bearing_deg: np.ndarray  #: from that FC
    n_fcs: int
    drawn_distance_m: np.ndarray  #: from its origin FC, as drawn
    drawn_bearing_deg: np.ndarray  #: from its origin FC, as drawn
    fc_positions: np.ndarray  #: (east_m, north_m) of every FC

    def placed_counts(self, placed: np.ndarray | None = None) -> list[int]:
        """How many orders each FC's surroundings placed (of those ``placed`` selects)."""
        origin = self.origin if placed is None else self.origin[placed]
        return [int(x) for x in np.bincount(origin, minlength=self.n_fcs)]

    def schedule(self, j: int) -> Schedule:
        """FC ``j``'s orders, in arrival order, as :class:`Simulation` takes them."""
        k = self.fc == j
        return (self.arrival_s[k], self.distance_m[k], self.mass_kg[k], self.bearing_deg[k])

    def distances_from_fcs(self, k: int) -> np.ndarray:
        """Distance (m) of order ``k`` from every FC (from its origin FC, the drawn one)."""
        pos = self.fc_positions
        dist = np.hypot(self.east_m[k] - pos[:, 0], self.north_m[k] - pos[:, 1])
        dist[self.origin[k]] = self.drawn_distance_m[k]
        return dist

    def bearing_from(self, k: int, j: int) -> float:
        """Bearing (deg) of order ``k`` from FC ``j`` (the drawn one from its origin)."""
        if j == self.origin[k]:
            return float(self.drawn_bearing_deg[k])
        e, n = self.fc_positions[j]
        return float(np.degrees(np.arctan2(self.east_m[k] - e, self.north_m[k] - n)) % 360.0)

    def routed(self, fc: np.ndarray) -> RegionOrders:
        """The same orders routed to ``fc`` (one FC index per order)."""
        fc = np.asarray(fc, dtype=np.intp)
        pos = self.fc_positions
        own = fc == self.origin
        de = self.east_m - pos[fc, 0]
        dn = self.north_m - pos[fc, 1]
        return dataclasses.replace(
            self,
            fc=fc,
            distance_m=np.where(own, self.drawn_distance_m, np.hypot(de, dn)),
            bearing_deg=np.where(
                own, self.drawn_bearing_deg, np.degrees(np.arctan2(de, dn)) % 360.0
            ),
        )


#: Orders whose distances to every FC are computed at once when routing (bounds memory).
_CHUNK = 65536


def _nearest(
    east: np.ndarray, north: np.ndarray, d: np.ndarray, origin: np.ndarray, fcs: np.ndarray
) -> np.ndarray:
    """The nearest FC of each order (its origin FC on a tie), chunk by chunk."""
    out = np.empty(east.size, dtype=np.intp)
    for a in range(0, east.size, _CHUNK):
        z = slice(a, a + _CHUNK)
        dist = np.hypot(east[z, None] - fcs[None, :, 0], north[z, None] - fcs[None, :, 1])
        rows = np.arange(dist.shape[0])
        dist[rows, origin[z]] = d[z]
        out[z] = np.where(d[z] <= dist.min(axis=1), origin[z], dist.argmin(axis=1))
    return out


def region_orders(config: SimConfig) -> RegionOrders:
    """Draw the region's orders and route them to the nearest FC.

    ``nearest`` routing is final; an ``auction`` is held when each order arrives, by the
    driver that knows the FCs' state (:mod:`fleet_controller.sim.region`), and falls back
    on the nearest FC.
    """
    fcs = np.asarray(config.fcs if config.fcs is not None else ((0.0, 0.0),), dtype=float)
    n_fcs = len(fcs)
    t, d, m, b = order_schedule(config.replace(fcs=None, tau_min=config.tau_min / n_fcs))
    if n_fcs == 1:
        origin = np.zeros(t.size, dtype=np.intp)
    else:
        ss = np.random.SeedSequence(config.seed, spawn_key=(_ORIGIN_STREAM,))
        origin = np.random.default_rng(ss).integers(0, n_fcs, t.size)
    rad = np.radians(b)
    east = fcs[origin, 0] + d * np.sin(rad)
    north = fcs[origin, 1] + d * np.cos(rad)
    drawn = RegionOrders(
        arrival_s=t,
        mass_kg=m,
        origin=origin,
        east_m=east,
        north_m=north,
        fc=origin,
        distance_m=d,
        bearing_deg=b,
        n_fcs=n_fcs,
        drawn_distance_m=d,
        drawn_bearing_deg=b,
        fc_positions=fcs,
    )
    return drawn.routed(_nearest(east, north, d, origin, fcs))


# -- the auction between FCs: one arithmetic for both drivers -------------------------------
#
# An FC's offer for an order arriving at ``t`` is ``begin + out_s``: ``begin`` is the
# earliest start of any of its waiting UAVs (each from its own policy's bid window for the
# order and its SoC now, charging along the paper's curve: UavAgent.earliest_start_s, or
# earliest_starts over the simulator's windows), but not before every order queued there
# now was advertised once (``t + queued * advert_period_s``); ``out_s`` is the flight out.


def flight_out_s(distance_m: float, delivery_radius_m: float, speed_m_s: float) -> float:
    """The flight out to an order ``distance_m`` away (delivered ``delivery_radius_m`` short
    of it, at the cruise speed)."""
    return max(float(distance_m) - delivery_radius_m, 0.0) / speed_m_s


def earliest_starts(t_s: float, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """Each UAV's earliest start at or after ``t_s`` inside its bid window ``[ta, tb]``
    (:func:`~fleet_controller.core.policy.soc_window_times`), ``inf`` where there is none:
    :meth:`~fleet_controller.core.agent.UavAgent.earliest_start_s` for many UAVs."""
    start = np.maximum(ta, t_s)
    return np.where(start <= tb, start, np.inf)


def offer_bound_s(t_s: float, queued: int, advert_period_s: float, out_s: float) -> float:
    """A lower bound of :func:`offer_s` that needs no UAV: the queue, then the flight."""
    return t_s + queued * advert_period_s + out_s


def offer_s(
    t_s: float,
    starts: Iterable[float] | np.ndarray,
    queued: int,
    advert_period_s: float,
    out_s: float,
) -> float:
    """An FC's offer for an order arriving at ``t_s``: the earliest of its waiting UAVs'
    ``starts``, not before its ``queued`` orders were each advertised once, plus the flight
    out ``out_s``; ``inf`` when none of them would ever bid."""
    best = float(np.min(np.asarray(starts, dtype=float), initial=math.inf))
    if not best < math.inf:
        return math.inf
    return max(best, t_s + queued * advert_period_s) + out_s


def auction_winner(
    candidates: Iterable[tuple[float, float, int]],
    ask: Callable[[int], float],
    nearest: int,
) -> tuple[int, float]:
    """The FC that takes an order, and its offer (``inf``: nobody offered; the nearest).

    ``candidates`` are ``(bound, distance_m, fc)`` of every FC within reach, ``bound`` a
    lower bound of its offer (:func:`offer_bound_s`); ``ask(fc)`` is its offer. The
    earliest offer wins, then the shorter flight, then the lower FC index. The FCs are asked
    in the order of their bounds, and no more once a bound is later than the best offer.
    """
    best = (math.inf, math.inf, int(nearest))
    for bound, d, j in sorted(candidates):
        if (bound, d, j) > best:
            break
        value = ask(j)
        if (value, d, j) < best:
            best = (value, d, j)
    return best[2], best[0]
