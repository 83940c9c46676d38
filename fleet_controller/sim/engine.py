"""Fast event-driven simulator of the paper's experiments (Sec. 4-5).

The simulator drives the sans-I/O core (:class:`~fleet_controller.core.fc.FulfilmentCentre`,
:class:`~fleet_controller.core.agent.UavAgent` and the bidding policies) with exact event times:

- order arrivals (drawn up front from the seed);
- arrival at the destination, the abort instant ``SoC = xi * SoC_takeoff`` and the landing
  back at the FC, all in closed form from :mod:`energy` at take-off;
- advertisement slots, one every ``advert_period_s`` on a fixed grid of sim time. A slot
  only matters if some UAV at the FC bids for the task advertised in it. Between two events
  the queue is fixed and every UAV at the FC is charging along a known curve, so each
  policy's SoC window (:meth:`~fleet_controller.core.policy.LinearSvmPolicy.soc_window`), mapped
  through the inverse charge curve, says exactly when each UAV starts (or stops) bidding
  for each order. The simulator jumps straight to the first slot where somebody bids and
  moves the round-robin cursor over the skipped slots in O(1).

The slot search reads an index kept up to date as things change, not every UAV's windows:
for each queued order, in queue order, the earliest time a waiting UAV is inside a window
of it that stays open (``_qa``). Windows open now that close later (a policy that prefers
low SoC) count by their ends, read from the few UAVs that have them; a threshold's window
is the same for every task and counts once, not once per order. A UAV that lands can only
lower ``_qa``; one that leaves makes it recompute the orders it was the earliest for. The
first candidate slot is cached until the queue, the waiting UAVs or their windows change,
and the FC cursor is moved over skipped slots only when the queue is next read or changed.
A search is a few vector operations over the queue, and a landing computes the UAV's
windows for the whole queue at once: no Python loop over the queue, and none over the
fleet but the one that asks the UAVs inside their windows at an auction.

A large fleet (``_LISTS_FROM`` UAVs) also keeps, for each queued order whose earliest UAV
left once, a short list of its earliest starts (``_kv``): the next departures take their
UAV off the lists instead of reducing the whole fleet's windows again for every order they
were the earliest for. Its auctions (``_SCREEN_FROM`` UAVs asked) score the learned
policies' bids as vectors first and do the exact arithmetic below only for the UAVs that
may win or are near the edge of a decision (:meth:`Simulation._screened_bids`).

At an auction the simulator computes the bid of each UAV with a learned policy itself, with
:meth:`~fleet_controller.core.policy.LinearSvmPolicy.bid`'s arithmetic in the same order
(so the same floats), picks the best immediate bid by the FC's rule
(:func:`~fleet_controller.core.auction.best_immediate`) and hands the FC that bid alone:
it builds one validated :class:`~fleet_controller.core.messages.Bid` an auction instead of
one for every UAV asked. Other policies, and reservation bids, go through
:meth:`~fleet_controller.core.agent.UavAgent.consider` as in the runtime.

``Simulation(config, skip_idle=False)`` is the plain reference: it visits every slot and
asks every UAV at the FC, as a 2-s tick loop would. Both modes produce identical event
logs (a test checks this), and candidate slots found by the fast path are always confirmed
by the UAVs' own bid rule (asking the agents, or their learned policies' arithmetic as
above), so the shortcut can only skip slots where nobody bids.
"""

from __future__ import annotations

import bisect
import heapq
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import energy
from fleet_controller.core.agent import UavAgent
from fleet_controller.core.auction import WinnerRule, best_immediate
from fleet_controller.core.config import WEEK_S, SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.fc import FulfilmentCentre
from fleet_controller.core.messages import Bid, BidKind
from fleet_controller.core.metrics import n_weeks, summarize
from fleet_controller.core.orders import Order
from fleet_controller.core.policy import (
    SOC_WINDOW_EPS,
    LinearSvmPolicy,
    ThresholdPolicy,
    soc_window_times,
)
from fleet_controller.core.region import earliest_starts, flight_out_s, offer_bound_s, offer_s
from fleet_controller.core.scenario import build_agents, fleet_soh, order_schedule, streams
from fleet_controller.sim.artefacts import FleetPolicies

__all__ = [
    "SimResult",
    "Simulation",
    "build_agents",
    "fleet_soh",
    "order_schedule",
    "run_trial",
]

# Event priorities at equal times: arrivals and flight events first, then reservation
# checks (they happen "at the slot"), then end-of-week measurements.
_P_FLIGHT = 0
_P_PREPARE = 1
_P_WEEK = 2

#: Safety margin (in % SoC) that widens each bid window before it is mapped to time, so
#: that rounding can only make the fast path try a slot early (and be corrected by the
#: agents' own answer), never skip a slot where a UAV would bid.
_SOC_EPS = SOC_WINDOW_EPS

#: The largest SoC a battery that is not full can show.
_BELOW_FULL = math.nextafter(100.0, 0.0)

#: Bid windows are computed ahead for this many future orders.
_CHUNK = 64


def _list_length(uavs: int) -> int:
    """How many of the earliest starts of each queued order are kept (``Simulation._kv``):
    a longer list is emptied by departures less often, and costs more to keep. ``0``: no
    lists, only the earliest start (``_qa``), computed again over the fleet for the orders
    a departing UAV was the earliest for: cheaper for a small fleet."""
    return 0 if uavs < _LISTS_FROM else max(2, min(16, uavs // 16))


#: The smallest fleet whose queue keeps lists of its earliest starts (_list_length).
_LISTS_FROM = 256

#: From how many UAVs asked an auction screens their bids as vectors (_screened_bids), and
#: how near a score, or a measured SoC to a rounding step, counts as at the edge there.
_SCREEN_FROM = 64
_EDGE = 1e-9
_vexp = np.exp  # (a platform's vector exp may differ from math.exp in the last bit)

_NO_EVENT = (math.inf, 0, -1, 0)
_RESERVATION = BidKind.RESERVATION.value

#: A learned policy as the auction computes its bids (Simulation._score_terms):
#: (mu_d, sigma_d, w_d, mu_m, sigma_m, w_m, mu_soc, sigma_soc, w_soc, intercept, ||w||).
_ScoreTerms = tuple[float, float, float, float, float, float, float, float, float, float, float]


class _SparseRows:
    """A (UAVs, orders) array of which only some rows ever hold anything but ``fill``:
    those rows alone (a window's end, which many policies never have), in one block."""

    __slots__ = ("_block", "_ids", "_m", "_pos", "fill", "n", "width")

    def __init__(self, n: int, width: int, fill: float) -> None:
        self.n = n
        self.width = width
        self.fill = fill
        self._pos: dict[int, int] = {}  # UAV -> its row in the block
        self._ids = np.empty(0, dtype=np.intp)  # the UAV of each row
        self._block = np.empty((0, width))
        self._m = 0  # rows in use

    def __contains__(self, i: int) -> bool:
        return i in self._pos

    def __bool__(self) -> bool:
        return self._m > 0

    def __getitem__(self, where: tuple[int, int]) -> float:
        i, k = where
        r = self._pos.get(i)
        return self.fill if r is None else float(self._block[r, k])

    def row(self, i: int) -> np.ndarray:
        """UAV ``i``'s row (from now on held): a view, to use at once (adding a row or
        widening makes a new block)."""
        r = self._pos.get(i)
        if r is None:
            r = self._add(i)
        return self._block[r]

    def _add(self, i: int) -> int:
        r = self._m
        if r == self._block.shape[0]:
            cap = min(self.n, max(4, 2 * r))
            block = np.full((cap, self.width), self.fill)
            block[:r] = self._block[:r]
            ids = np.zeros(cap, dtype=np.intp)
            ids[:r] = self._ids[:r]
            self._block, self._ids = block, ids
        # (rows past the used ones are never written: they hold ``fill`` already)
        self._ids[r] = i
        self._pos[i] = r
        self._m = r + 1
        return r

    def column(self, k: int) -> np.ndarray:
        out = np.full(self.n, self.fill)
        m = self._m
        if m:
            out[self._ids[:m]] = self._block[:m, k]
        return out

    def set_column(self, k: int, values: np.ndarray) -> None:
        for i in (values != self.fill).nonzero()[0].tolist():
            if i not in self._pos:
                self._add(i)
        m = self._m
        if m:
            self._block[:m, k] = values[self._ids[:m]]

    def close(self, starts: np.ndarray, cols: np.ndarray) -> None:
        """Set ``starts`` (a row per UAV, a column per order of ``cols``) to +inf where this
        array (a window's end) is not ``fill``: the window closes again."""
        m = self._m
        if m:
            ids = self._ids[:m]
            rows = starts[ids]
            np.putmask(rows, self._block[:m][:, cols] != self.fill, np.inf)
            starts[ids] = rows

    def close_column(self, starts: np.ndarray, k: int) -> np.ndarray:
        """:meth:`close` of one order's column ``starts`` (a copy, changed)."""
        starts = starts.copy()
        m = self._m
        if m:
            ids = self._ids[:m]
            starts[ids] = np.where(self._block[:m, k] != self.fill, np.inf, starts[ids])
        return starts

    def widen(self, width: int) -> None:
        wide = np.full((self._block.shape[0], width), self.fill)
        wide[:, : self.width] = self._block
        self._block = wide
        self.width = width


@dataclass(slots=True)
class SimResult:
    """Outcome of one trial."""

    metrics: dict[str, Any]
    events: list[tuple[Any, ...]] = field(default_factory=list)
    policies: list[dict[str, Any] | None] = field(default_factory=list)
    auctions: int = 0
    #: Each delivered order's delivery time (s), and the arrival time of each order not
    #: delivered by the end, from which a region merges its FCs' records.
    delivery_times_s: list[float] = field(default_factory=list)
    pending_arrivals_s: list[float] = field(default_factory=list)

    def fleet_policies(self) -> FleetPolicies:
        """The learned policies and SoH of the fleet at the end, for a later run."""
        c = self.metrics["config"]
        return FleetPolicies(
            soh=tuple(c["soh"]),
            policies=tuple(self.policies),
            meta={k: c[k] for k in ("strategy", "tau_min", "weeks", "seed", "preset")},
        )


class Simulation:
    """One trial of the paper's experiment.

    Parameters
    ----------
    config : SimConfig
        The experiment; ``config.seed`` determines everything (orders, SoH, initial fits,
        random bids, accuracy samples), each from its own stream.
    skip_idle : bool, default True
        Jump over advertisement slots where nobody bids (the fast path). ``False`` visits
        every slot: the plain 2-s reference.
    record_events : bool, default False
        Keep a log of ``(time_s, event, uav_id, order_id, detail)`` tuples.
    schedule : (arrival_s, distance_m, mass_kg, bearing_deg) arrays, optional
        This FC's orders (e.g. those a region routed to it, see
        :mod:`fleet_controller.sim.region`); default: the paper's draw from the seed.
    """

    def __init__(
        self,
        config: SimConfig,
        *,
        skip_idle: bool = True,
        record_events: bool = False,
        schedule: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        if config.fcs is not None:
            raise ConfigError(
                f"a Simulation is one FC; fcs={config.fcs!r} is a region: use run_region"
            )
        self.cfg = config
        self.skip_idle = skip_idle
        self.record_events = record_events
        self.events: list[tuple[Any, ...]] = []
        self.strategy = config.parsed_strategy
        p = config.energy
        self.params = p
        self._period = config.advert_period_s
        self._tau_c = p.charge_time_constant_s
        self._q = config.soc_resolution_percent
        self._inv_q = round(1.0 / self._q) if 0 < self._q < 1 else 0

        seeds = streams(config.seed)
        sched = order_schedule(config) if schedule is None else schedule
        self._arrival, self._dist, self._mass, self._bearing = sched
        self._n_orders = n_orders = sched[0].size
        # (each column as Python floats at once: the values float(column[k]) gives)
        arrival, dist, mass, bearing = (np.asarray(c, dtype=float).tolist() for c in sched)
        self._orders = [
            Order(
                order_id=k,
                arrival_s=arrival[k],
                distance_m=dist[k],
                mass_kg=mass[k],
                bearing_deg=bearing[k],
            )
            for k in range(n_orders)
        ]
        n = config.uavs
        start = FleetPolicies.load(config.policies) if config.policies else None
        if start is not None and len(start.soh) != n:
            raise ConfigError(
                f"policy file {config.policies!r} has {len(start.soh)} UAVs, uavs={n}"
            )
        self.soh = np.asarray(start.soh, dtype=float) if start is not None else fleet_soh(config)
        self._soh = [float(v) for v in self.soh]
        # each UAV's discharge rate flying empty (every return after a delivery), once known
        self._rate_empty: list[float | None] = [None] * n
        self.agents = build_agents(config, self.soh, start=start)
        self._acc_rng = np.random.default_rng(seeds[5])

        self.fc = FulfilmentCentre(self.strategy.rule, advert_period_s=self._period)
        # Physics of each UAV: charging from soc0 at t0 while at the FC; the pending flight
        # event (time, kind) and what it leads to while flying.
        self._soc0 = [100.0] * n
        self._t0 = [0.0] * n
        self._flight: list[tuple[Any, ...] | None] = [None] * n
        self._heap: list[tuple[float, int, int, int]] = []
        self._token = [0] * n
        self._arrival_s = [o.arrival_s for o in self._orders]
        # Bid windows [ta, tb] in time, per UAV and order; only the rows of waiting UAVs are
        # current. "ea" is the start of each window that stays open (``tb`` is +inf, the
        # usual case: charging only brings a UAV closer to bidding), +inf for the others: not
        # stored, but read from ``_ta`` and the few rows of ``_tb`` (_ea_rows, _ea_row).
        # ``_eb`` is the end of each window open from the start (``ta`` is -inf) that closes
        # (a policy that prefers low SoC), -inf for the others; ``_closers`` are the waiting
        # UAVs with such windows. The other windows that close again (none of the policies
        # here has them) are listed in ``_closing``. A UAV whose window is the same for
        # every task (a threshold) is "uniform": its start is in ``_uniform`` while it
        # waits, and its "ea" row is never read (_wfloor hides it).
        self._ta = np.full((n, self._n_orders), np.inf)
        self._tb = _SparseRows(n, self._n_orders, np.inf)  # (rows of the UAVs below +inf)
        self._eb = _SparseRows(n, self._n_orders, -np.inf)  # (those that may be finite)
        self._closers: set[int] = set()
        self._closing: dict[int, list[tuple[int, float, float]]] = {}  # UAV -> (order, ta, tb)
        self._uniform: dict[int, float] = {}
        self._win_end = [0] * n  # windows of UAV i are valid for order ids < _win_end[i]
        # (_win_end[i], i) of the waiting UAVs, a heap (entries of UAVs that left are stale);
        # a UAV's windows are extended by ever longer chunks while it waits
        self._ends: list[tuple[int, int]] = []
        self._chunk = [_CHUNK] * n
        self._wait: list[int] = []  # UAVs in WAIT, by id (all of them, from _start)
        self._wmask = np.zeros(n, dtype=bool)  # the same as a mask
        # -inf for the waiting UAVs that are not uniform, +inf for the others; how many
        self._wfloor = np.full(n, np.inf)
        self._n_general = 0
        self._offsets = np.arange(self._n_orders + 1) * self._period
        # The queue's order ids in queue order, and for each the earliest time a waiting UAV
        # is in an open window for it (min of the "ea" starts over the waiting UAVs): the
        # slot search reads only these. _hit caches the first candidate slot (None: not known), or
        # only a lower bound of it (_hit_exact False).
        self._qids = np.zeros(self._n_orders + 1, dtype=np.intp)
        self._qa = np.zeros(self._n_orders + 1)
        # and the latest end of a window open now that closes (max of _eb over _closers)
        self._qb = np.full(self._n_orders + 1, -np.inf)
        # For each queued order (by id), the K earliest of those starts in ascending order:
        # _kv the times, _ki the UAVs (-1: none), _kc how many are listed. Every waiting UAV
        # that is not listed starts no earlier than the last one listed; _kall: those all
        # start never (inf). _qa is _kv[0] in queue order. A UAV that leaves is taken off
        # the lists it is on, and a list it empties is computed again from the starts: a leave
        # costs the lists, not the fleet times the queue.
        self._K = _list_length(n)
        self._kv = np.full((self._K, self._n_orders), np.inf)
        self._ki = np.full((self._K, self._n_orders), -1, dtype=np.intp)
        self._kc = np.full(self._n_orders, -1, dtype=np.intp)
        self._kall = np.ones(self._n_orders, dtype=bool)
        self._rows = np.arange(self._K)[:, None]
        self._n_q = 0  # the queue's length, as of the last _queued or _dequeued
        self._out: set[int] = set()  # orders awarded and not delivered nor queued again
        # Slots the FC cursor still has to skip: applied before the queue is next read or
        # changed (skipping a then b slots of the same queue is skipping a + b).
        self._skip_due = 0
        # (distance, mass) of every order scaled by a learned policy's (mean, scale)
        self._scaled: dict[tuple[float, ...], tuple[np.ndarray, np.ndarray]] = {}
        self._hit: float | None = None
        self._hit_exact = False
        self._next_tick = 0
        self._next_order = 0
        # Every UAV's linear policy in rows, and its charge (soc0, t0) as arrays, for the bid
        # windows of one task for the whole fleet at once (order_windows).
        self._lines = np.full((n, 10), np.nan)
        self._all_linear = all(isinstance(a.policy, LinearSvmPolicy) for a in self.agents)
        self._reserves = np.array([bool(a.reservations) for a in self.agents], dtype=bool)
        self._soc0_arr = np.full(n, 100.0)
        self._t0_arr = np.zeros(n)
        self._stale_lines: set[int] = set()  # rows to reread (a refresh: landed, or start)
        # What an auction needs to compute the bid of each UAV with a learned policy itself
        # (_score_terms), instead of asking its agent for a validated Bid message; None:
        # ask the agent. Read again whenever the UAV starts waiting (it learns in flight).
        self._terms: list[_ScoreTerms | None] = [None] * n
        self._terms_arr = np.full((n, 11), np.nan)  # the same in rows (NaN: None)
        self._n_uavs = n
        self._started: float | None = None
        self._week_ends: list[float] = []
        self._wk = 0
        self._now = 0.0  # played up to here (advance)
        self.delivery_times_s: list[float] = []
        self.aborted = 0
        self.lost = 0
        self.auctions = 0
        self.accuracy: list[float] = []

    # -- set-up ------------------------------------------------------------------------------

    # -- observations ------------------------------------------------------------------------

    def _observe(self, soc: float) -> float:
        """The SoC the UAV measures (rounded to the configured resolution)."""
        q = self._q
        if q <= 0:
            return soc
        if self._inv_q:
            return math.floor(soc * self._inv_q + 0.5) / self._inv_q
        return math.floor(soc / q + 0.5) * q

    def _soc_at_fc(self, i: int, t: float) -> float:
        """True SoC of UAV ``i`` charging at the FC at time ``t``.

        The charge curve only approaches 100 %: a battery that is not full never reads
        100.0 (in floats it would, some 300 h after landing, as an artefact).
        """
        head = 100.0 - self._soc0[i]
        soc = 100.0 - head * math.exp(-(t - self._t0[i]) / self._tau_c)
        return _BELOW_FULL if head > 0.0 and soc >= 100.0 else soc

    def _log(self, *row: Any) -> None:
        if self.record_events:
            self.events.append(row)

    # -- bid windows ---------------------------------------------------------------------

    def _obs_window_to_true(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Measured-SoC window -> true-SoC window (undoing the rounding, if any)."""
        q = self._q
        if q > 0:
            with np.errstate(invalid="ignore"):
                lo = (np.ceil(lo / q - 1e-9) - 0.5) * q
                hi = (np.floor(hi / q + 1e-9) + 0.5) * q
        return lo, hi

    def _soc_window_to_time(
        self, i: int, lo: np.ndarray, hi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Times at which UAV ``i``, charging from now on, is inside ``[lo, hi]`` (true SoC).

        The window is widened by ``_SOC_EPS`` first, so rounding can only make a slot a
        candidate early; a lower bound of 100 % or more is never reached unless full.
        """
        s0, t0, tau = self._soc0[i], self._t0[i], self._tau_c
        head = 100.0 - s0
        hi_w = hi + _SOC_EPS
        with np.errstate(divide="ignore", invalid="ignore"):
            tb = t0 + tau * np.log(head / (100.0 - hi_w))
        tb = np.where(hi_w < s0, -np.inf, np.where(hi_w >= 100.0, np.inf, tb))
        return self._time_reaching(i, lo), tb

    def _time_reaching(self, i: int, lo: np.ndarray) -> np.ndarray:
        """The lower ends of :meth:`_soc_window_to_time`'s windows alone (the same values,
        computed in place)."""
        s0, t0, tau = self._soc0[i], self._t0[i], self._tau_c
        lo_w = lo - _SOC_EPS
        never = lo >= 100.0
        now = lo_w <= s0
        ta = np.subtract(100.0, lo_w, out=lo_w)  # (lo_w is not needed any more)
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(100.0 - s0, ta, out=ta)
            np.log(ta, out=ta)
        ta *= tau
        ta += t0
        np.putmask(ta, never, np.inf)
        np.putmask(ta, now, -np.inf)
        return ta

    def _time_reaching_one(self, i: int, lo: float) -> float:
        """:meth:`_time_reaching` of one value."""
        s0 = self._soc0[i]
        lo_w = lo - _SOC_EPS
        if lo_w <= s0:
            return -math.inf
        if lo >= 100.0:
            return math.inf
        return float(self._t0[i] + self._tau_c * np.log((100.0 - s0) / (100.0 - lo_w)))

    def _rising_lo(self, agent: UavAgent, ids: np.ndarray) -> np.ndarray | None:
        """The lower ends (true SoC) of the windows of a learned policy whose score rises
        with SoC, which are ``[lo, inf)``: :meth:`_policy_window`'s values, from features
        scaled once per trial. ``None`` for other policies."""
        pol = agent.policy
        if not isinstance(pol, LinearSvmPolicy):
            return None
        w0, w1, w2 = pol.weights
        if not w2 > 0:
            return None
        (mu0, mu1, mu2), (sg0, sg1, sg2) = pol.scaler
        scaled = self._scaled.get((mu0, sg0, mu1, sg1))
        if scaled is None:
            scaled = (self._dist - mu0) / sg0, (self._mass - mu1) / sg1
            self._scaled[(mu0, sg0, mu1, sg1)] = scaled
        # LinearSvmPolicy.soc_window, mu2 - (d~ w0 + m~ w1 + b) * sg2 / w2, in place
        a = scaled[0][ids]
        a *= w0
        m = scaled[1][ids]
        m *= w1
        a += m
        a += pol.intercept_
        a *= sg2
        a /= w2
        lo = np.subtract(mu2, a, out=a)
        if agent.reservations:
            np.putmask(lo, lo < 100.0, -np.inf)
        q = self._q
        if q > 0:  # _obs_window_to_true
            lo /= q
            lo -= 1e-9
            np.ceil(lo, out=lo)
            lo -= 0.5
            lo *= q
        return lo

    def _policy_window(self, agent: UavAgent, d: np.ndarray, m: np.ndarray, *, any_bid: bool):
        lo, hi = agent.policy.soc_window(d, m)
        if any_bid and agent.reservations:
            # A reservation bid is placed whenever the SoC the policy needs is reachable.
            lo = np.where(lo < 100.0, -np.inf, lo)
        return self._obs_window_to_true(lo, hi)

    def _windows_for(self, i: int, ids: np.ndarray) -> np.ndarray:
        """Store UAV ``i``'s bid windows for orders ``ids``; returns their "ea" starts
        (:meth:`_ea_rows`)."""
        if not ids.size:
            return np.empty(0)
        lo = self._rising_lo(self.agents[i], ids)
        if lo is None:
            lo, hi = self._policy_window(
                self.agents[i], self._dist[ids], self._mass[ids], any_bid=True
            )
            if hi.min() < np.inf:
                return self._closing_windows_for(i, ids, lo, hi)
        # bids at any SoC above lo: every window stays open
        ta = self._time_reaching(i, lo)
        self._ta[i][ids] = ta
        if i in self._tb:
            self._tb.row(i)[ids] = np.inf
        if i in self._eb:
            self._eb.row(i)[ids] = -np.inf
        return ta

    def _closing_windows_for(
        self, i: int, ids: np.ndarray, lo: np.ndarray, hi: np.ndarray
    ) -> np.ndarray:
        ta, tb = self._soc_window_to_time(i, lo, hi)
        self._ta[i][ids] = ta
        self._tb.row(i)[ids] = tb
        ea = np.where(tb == np.inf, ta, np.inf)
        closes = np.isfinite(tb)
        now = closes & (ta == -np.inf)
        if now.any():
            self._eb.row(i)
            self._closers.add(i)
        if i in self._eb:
            self._eb.row(i)[ids] = np.where(now, tb, -np.inf)
        later = (closes & (ta > -np.inf) & (tb >= ta)).nonzero()[0]
        if later.size:
            self._closing.setdefault(i, []).extend(
                zip(ids[later].tolist(), ta[later].tolist(), tb[later].tolist(), strict=True)
            )
        return ea

    def _ea_rows(self, oids: np.ndarray) -> np.ndarray:
        """The start of each window that stays open, for every UAV (rows) and the orders
        ``oids`` (columns): ``_ta``, +inf where the window closes again."""
        starts = self._ta.take(oids, axis=1)
        if self._tb._m:
            self._tb.close(starts, oids)
        return starts

    def _ea_column(self, oid: int) -> np.ndarray:
        """:meth:`_ea_rows` of order ``oid`` alone (a row per UAV)."""
        col = self._ta[:, oid]
        return self._tb.close_column(col, oid) if self._tb._m else col

    def _ea_row(self, i: int, oids: np.ndarray) -> np.ndarray:
        """:meth:`_ea_rows` of UAV ``i`` alone."""
        starts = self._ta[i][oids]
        if i in self._tb:
            np.putmask(starts, self._tb.row(i)[oids] != np.inf, np.inf)
        return starts

    def _refresh_windows(self, i: int) -> float | np.ndarray:
        """Bid windows of UAV ``i`` (just landed or started) for every order it may see.

        That is every unfinished order (queued, or in flight and maybe re-queued later) and
        the next ``_CHUNK`` arrivals; :meth:`_on_arrival` extends the range as orders come.
        Returns the queued orders' "ea" starts, in queue order. A threshold's window does not
        depend on the task: then it is stored for every order and its start returned (the
        UAV is uniform).
        """
        self._stale_lines.add(i)  # its policy may have learned: order_windows rereads it
        terms = self._terms[i] = self._score_terms(i)
        if self._n_uavs >= _SCREEN_FROM:  # what _screened_bids reads
            self._terms_arr[i] = np.nan if terms is None else terms
            self._soc0_arr[i] = self._soc0[i]
            self._t0_arr[i] = self._t0[i]
        self._closing.pop(i, None)
        self._closers.discard(i)
        agent = self.agents[i]
        if isinstance(agent.policy, ThresholdPolicy):  # [threshold, inf) for every task
            lo = agent.policy.threshold_percent
            if agent.reservations and lo < 100.0:
                lo = -math.inf
            elif self._q > 0:  # _obs_window_to_true
                lo = (math.ceil(lo / self._q - 1e-9) - 0.5) * self._q
            start = self._time_reaching_one(i, lo)
            self._ta[i].fill(start)
            if i in self._tb:
                self._tb.row(i).fill(np.inf)
            self._win_end[i] = sys.maxsize
            return start
        end = min(self._n_orders, self._next_order + _CHUNK)
        self._chunk[i] = _CHUNK
        n = self._n_q
        parts = [self._qids[:n]]
        if self._out:
            parts.append(np.fromiter(self._out, dtype=np.intp, count=len(self._out)))
        if end > self._next_order:
            parts.append(np.arange(self._next_order, end))
        ea = self._windows_for(i, np.concatenate(parts))
        self._win_end[i] = end
        return ea[:n]

    def _on_arrival(self, k: int) -> None:
        ends = self._ends
        while ends and ends[0][0] <= k:
            end, i = heapq.heappop(ends)
            if not self._wmask[i] or self._win_end[i] != end:
                continue  # left, or extended by feed()
            new = min(self._n_orders, k + self._chunk[i])
            self._chunk[i] *= 2
            self._windows_for(i, np.arange(end, new))
            self._win_end[i] = new
            heapq.heappush(ends, (new, i))

    # -- event queue ---------------------------------------------------------------------

    def _schedule(self, i: int, t: float, kind: str, *data: Any, prio: int = _P_FLIGHT) -> None:
        self._token[i] += 1
        self._flight[i] = (kind, *data)
        heapq.heappush(self._heap, (t, prio, i, self._token[i]))

    # -- the slot search (the fast path) -------------------------------------------------

    def _join(self, i: int) -> None:
        """UAV ``i`` waits at the FC from now on (landed, started, or released an order)."""
        ea = self._refresh_windows(i)
        if isinstance(ea, float):
            self._uniform[i] = ea
            if self._hit is not None:
                self._hit = min(self._hit, self._uniform_first(self._next_tick, ea))
        else:
            if ea.size:
                qa = self._qa[: ea.size]
                sooner = ea < qa
                # rare: a UAV that lands has less charge than those waiting
                if np.count_nonzero(sooner):
                    qa[sooner] = ea[sooner]
                    self._hit = None
                if self._K:
                    self._enlist(i, ea)
            if i in self._closers:
                n = self._n_q
                qb = self._qb[:n]
                np.maximum(qb, self._eb.row(i)[self._qids[:n]], out=qb)
                self._hit = None
            elif i in self._closing:
                self._hit = None
            self._wfloor[i] = -np.inf
            self._n_general += 1
        bisect.insort(self._wait, i)
        self._wmask[i] = True
        if self._win_end[i] < sys.maxsize:
            heapq.heappush(self._ends, (self._win_end[i], i))

    def _leave(self, i: int) -> None:
        """UAV ``i`` stops waiting (it won a task): the queue's earliest starts without it."""
        self._wait.remove(i)
        self._wmask[i] = False
        self._closing.pop(i, None)
        closer = i in self._closers
        self._closers.discard(i)
        self._hit = None
        if self._uniform.pop(i, None) is not None:
            return
        self._wfloor[i] = np.inf
        self._n_general -= 1
        n = self._n_q
        qids = self._qids[:n]
        if closer:  # the window ends it had the latest of, from the others
            qb = self._qb[:n]
            redo = self._eb.row(i)[qids] == qb
            redo &= qb > -np.inf
            redo = redo.nonzero()[0]
            if redo.size:
                qb[redo] = self._latest_end(qids[redo])
        if not n:
            return
        if not self._K:  # the orders i was the earliest for, from the other waiting UAVs
            qa = self._qa[:n]
            redo = self._ea_row(i, qids) == qa
            redo &= qa < np.inf
            redo = redo.nonzero()[0]
            if not redo.size:
                return
            if self._n_general:
                starts = self._ea_rows(qids[redo])
                np.maximum(starts, self._wfloor[:, None], out=starts)
                qa[redo] = np.minimum.reduce(starts, axis=0)  # (starts.min(axis=0))
            else:
                qa[redo] = np.inf
            return
        qa = self._qa[:n]
        kc = self._kc[qids]
        made = kc >= 0
        # the orders whose list is not made yet and whose earliest UAV was i: make it
        redo = self._ea_row(i, qids) == qa
        redo &= qa < np.inf
        redo &= ~made
        redo = redo.nonzero()[0]
        if redo.size:
            qa[redo] = self._relist(qids[redo])
        on = self._ki.take(qids, axis=1) == i  # (K, queue)
        on &= made
        cols = np.flatnonzero(on.any(axis=0))
        if not cols.size:
            return
        oids = qids[cols]
        at = on[:, cols].argmax(axis=0)  # where i is on each list (once)
        src = self._rows + (self._rows >= at)  # the entries after it move up one
        last = src == self._K
        src[last] = 0
        kv = self._kv[src, oids]
        ki = self._ki[src, oids]
        kv[last] = np.inf
        ki[last] = -1
        self._kv[:, oids] = kv
        self._ki[:, oids] = ki
        kc = kc[cols] - 1
        self._kc[oids] = kc
        empty = (kc == 0) & ~self._kall[oids]
        if empty.any():  # computed again from the other waiting UAVs
            kv[0, empty] = self._relist(oids[empty])
        self._qa[cols] = kv[0]

    def _latest_end(self, oids: np.ndarray) -> np.ndarray:
        """The latest end of a window open now that closes, over ``_closers``, for each of
        the orders ``oids``."""
        if not self._closers:
            return np.full(oids.size, -np.inf)
        return np.maximum.reduce([self._eb.row(i)[oids] for i in self._closers], axis=0)

    def _relist(self, oids: np.ndarray) -> np.ndarray:
        """Compute the lists of orders ``oids`` from the waiting UAVs' windows (:meth:`_ea_rows`);
        their earliest starts."""
        K = self._K
        starts = self._ea_rows(oids)  # (UAVs, orders)
        np.maximum(starts, self._wfloor[:, None], out=starts)
        n = starts.shape[0]
        cols = np.arange(oids.size)
        if n > K:
            idx = np.argpartition(starts, K - 1, axis=0)[:K] if K > 1 else starts.argmin(0)[None]
            vals = starts[idx, cols]
            if K > 1:
                order = np.argsort(vals, axis=0, kind="stable")
                idx = idx[order, cols]
                vals = vals[order, cols]
            m = K
        else:
            idx = np.argsort(starts, axis=0, kind="stable")
            vals = starts[idx, cols]
            m = n
        listed = vals < np.inf
        count = np.count_nonzero(listed, axis=0)
        if m < K:
            self._kv[m:, oids] = np.inf
            self._ki[m:, oids] = -1
        self._kv[:m, oids] = vals
        np.putmask(idx, ~listed, -1)
        self._ki[:m, oids] = idx
        self._kc[oids] = count
        self._kall[oids] = (count < K) | (n <= K)
        return vals[0]

    def _enlist(self, i: int, ea: np.ndarray) -> None:
        """Put UAV ``i``, just waiting, on the lists its starts ``ea`` (queue order) belong
        to."""
        n = ea.size
        qids = self._qids[:n]
        kc = self._kc[qids]
        # a start before the last listed one goes on; after it only if nobody else starts
        last = self._kv[kc - 1, qids]  # (kc = 0: row K-1, inf)
        go = ea < last
        go |= self._kall[qids] & (ea < np.inf)
        go &= kc >= 0  # (a list not made yet is made from the starts, with i's starts, if needed)
        pos = np.flatnonzero(go)
        if not pos.size:
            return
        oids = qids[pos]
        v = ea[pos]
        at = np.count_nonzero(self._kv[:, oids] <= v, axis=0)  # after the equal ones
        off = at == self._K
        if off.any():  # a full list of all the UAVs that start, and i starts after them
            self._kall[oids[off]] = False
            keep = ~off
            pos, oids, v, at = pos[keep], oids[keep], v[keep], at[keep]
            if not pos.size:
                return
        rows = self._rows
        src = rows - (rows > at)  # the entries from there move down one
        new_kv = self._kv[src, oids]
        new_ki = self._ki[src, oids]
        cols = np.arange(oids.size)
        new_kv[at, cols] = v
        new_ki[at, cols] = i
        self._kv[:, oids] = new_kv
        self._ki[:, oids] = new_ki
        kc = kc[pos]
        full = kc == self._K  # the last one drops off: it starts some time
        self._kall[oids[full]] = False
        self._kc[oids] = np.minimum(kc + 1, self._K)

    def _queued(self, oid: int) -> None:
        """``oid`` just joined the FC's queue (arrived, or back): index it."""
        queue = self.fc.queue
        q = queue.position(oid)
        n = self._n_q = len(queue)
        if n > self._qids.size:
            self._qids = np.concatenate((self._qids, np.zeros(n, dtype=np.intp)))
            self._qa = np.concatenate((self._qa, np.zeros(n)))
            self._qb = np.concatenate((self._qb, np.full(n, -np.inf)))
        if q < n - 1:
            self._qids[q + 1 : n] = self._qids[q : n - 1]
            self._qa[q + 1 : n] = self._qa[q : n - 1]
            self._qb[q + 1 : n] = self._qb[q : n - 1]
        self._qids[q] = oid
        if self._closers:
            self._qb[q] = self._latest_end(self._qids[q : q + 1])[0]
        else:
            self._qb[q] = -np.inf
        # (np.minimum.reduce is .min() without its Python wrapper: this runs per order)
        self._qa[q] = (
            np.minimum.reduce(np.maximum(self._ea_column(oid), self._wfloor))
            if self._n_general
            else np.inf
        )
        if self._K:
            self._kc[oid] = -1  # its list is made when its earliest UAV leaves
        if self._hit is None:
            return
        if self._closers or self._closing:
            self._hit = None
        elif not self._hit_exact:  # the new order may lower the bound
            self._hit = min(self._hit, self._uniform_first(self._next_tick, self._qa[q]))
        elif not (q == n - 1 and self._hit - self._next_tick < n - 1 - queue.next_position()):
            # (an order appended at the end of the queue is advertised only after the wrap:
            # a candidate slot found before the wrap stays the first one)
            self._hit = None

    def _dequeued(self, q: int) -> None:
        """The order at position ``q`` of the queue just left it."""
        n = self._n_q = len(self.fc.queue)
        self._qids[q:n] = self._qids[q + 1 : n + 1]
        self._qa[q:n] = self._qa[q + 1 : n + 1]
        self._qb[q:n] = self._qb[q + 1 : n + 1]
        self._hit = None

    def _skip(self) -> None:
        self.fc.skip(self._skip_due)
        self._skip_due = 0

    def _requeue(self, oid: int, t: float, **kw: Any) -> None:
        self._out.discard(oid)
        if self._skip_due:
            self._skip()
        queue = self.fc.queue
        before = len(queue)
        self.fc.requeue(oid, t, **kw)
        if len(queue) > before:
            self._queued(oid)

    def _first_candidate(self, k0: int, n: int) -> float:
        """The first slot from ``k0`` at which a waiting UAV may bid for the order advertised
        then, as long as nothing changes (``inf``: none)."""
        period = self._period
        if self._skip_due:
            self._skip()
        p0 = self.fc.queue.next_position()
        best: float = math.inf
        if self._uniform:  # a threshold bids for whatever is advertised
            best = self._uniform_first(k0, min(self._uniform.values()))
            if best == k0:
                return k0
        if self._n_general:
            qa = self._qa[:n]
            if p0:  # in the order of advertisement from slot k0
                qa = np.concatenate((qa[p0:], qa[:p0]))
            times = k0 * period + self._offsets[:n]
            hits = qa <= times
            if self._closers:  # or in a window that is still open then
                ends = self._qb[:n]
                if p0:
                    ends = np.concatenate((ends[p0:], ends[:p0]))
                hits |= times <= ends
            j = int(hits.argmax())
            if hits[j]:  # in the first round of the queue
                best = min(best, k0 + j)
            else:  # later: the order at j is advertised again every n slots
                late = qa - times
                lead = float(late.min())
                if lead < math.inf:  # the first round r in which some start has passed
                    span = n * period
                    r = math.ceil(lead / span)
                    if lead > r * span:  # (the quotient was rounded down)
                        r += 1
                    j = int((late <= r * span).argmax())
                    best = min(best, k0 + j + r * n)
        return self._closing_first(k0, n, p0, best) if self._closing else best

    def _earliest_slot(self, k0: int, n: int) -> float:
        """A lower bound of :meth:`_first_candidate` in one pass: the first slot at which
        some waiting UAV is inside a window of some queued order."""
        if self._closers or self._closing:
            return k0
        start = min(self._uniform.values()) if self._uniform else math.inf
        if self._n_general:
            start = min(start, float(np.minimum.reduce(self._qa[:n])))
        return self._uniform_first(k0, start)

    def _uniform_first(self, k0: int, start: float) -> float:
        """The first slot from ``k0`` at or after ``start``."""
        if start <= k0 * self._period:
            return k0
        return math.ceil(start / self._period) if start < math.inf else math.inf

    def _closing_first(self, k0: int, n: int, p0: int, best: float) -> float:
        """:meth:`_first_candidate` with the windows that close again (rare)."""
        period = self._period
        queue = self.fc.queue
        for windows in self._closing.values():
            for oid, ta, tb in windows:
                if oid in queue:
                    j = (queue.position(oid) - p0) % n
                    t = (k0 + j) * period
                    if t < ta:
                        j += n * math.ceil((ta - t) / (n * period))
                    if k0 + j < best and (k0 + j) * period <= tb:
                        best = k0 + j
        return best

    def _next_bid_slot(self, t_event: float) -> int | None:
        """First slot before ``t_event`` where somebody may bid; skips the others.

        Returns the slot index with the FC cursor moved to it, or ``None`` after moving the
        cursor over every slot before ``t_event``.
        """
        period = self._period
        k0 = self._next_tick
        k_end = math.ceil(t_event / period) if math.isfinite(t_event) else k0
        m = k_end - k0
        if m <= 0:
            return None
        waiting = self._wait
        n = self._n_q
        if not waiting or n == 0:  # rule (i) or nothing to advertise: the cursor stays
            self._next_tick = k_end
            return None
        if not self.skip_idle:
            return k0
        hit = self._hit
        if hit is None or (hit < k_end and not self._hit_exact):
            if hit is None:
                hit = self._hit = self._earliest_slot(k0, n)
                self._hit_exact = False
            if hit < k_end:  # somebody may be ready before the event: find when exactly
                hit = self._hit = self._first_candidate(k0, n)
                self._hit_exact = True
        if hit < k_end:
            k = int(hit)
            self._skip_due += k - k0
            self._next_tick = k
            return k
        self._skip_due += m
        self._next_tick = k_end
        return None

    # -- auctions and flights --------------------------------------------------------------

    def _auction(self, k: int) -> None:
        t = k * self._period
        self._next_tick = k + 1
        self._hit = None
        waiting = self._wait
        if self._skip_due:
            self._skip()
        task = self.fc.announce(t, len(waiting))
        if task is None:
            return
        if len(waiting) >= _SCREEN_FROM:  # (the same UAVs, as an array)
            pool = self._wmask.copy()
            if self.skip_idle:
                pool &= self._ta[:, task.order_id] <= t
                if self._tb:
                    pool &= self._tb.column(task.order_id) >= t
            waiting = np.flatnonzero(pool)
            if waiting.size < _SCREEN_FROM:  # (few inside their windows: one by one)
                waiting = waiting.tolist()
        elif self.skip_idle:  # a UAV outside its (widened) window cannot bid: don't ask it
            ta = self._ta[:, task.order_id].tolist()
            if self._tb:  # (the rows of windows that close)
                k, ends = task.order_id, self._tb
                waiting = [i for i in waiting if ta[i] <= t and t <= ends[i, k]]
            else:  # every window stays open
                waiting = [i for i in waiting if ta[i] <= t]
        # The immediate bids as (value, UAV) pairs, and the other bids (reservations) as
        # the agents place them; the FC gets the winning bid alone (the others cannot win).
        now: list[tuple[float, int]] = []
        later: list[Bid] = []
        socs: dict[int, float] = {}
        if isinstance(waiting, np.ndarray):
            n_now = self._screened_bids(task, t, waiting, now, later, socs)
        else:
            self._bids(task, t, waiting, now, later, socs)
            n_now = len(now)
        if now:  # select_winner: the immediate bids first, by the FC's rule
            value, w = best_immediate(now, self.fc.rule)
            winner = Bid(task_id=task.task_id, uav_id=w, value=value, soc_percent=socs[w])
            bids = [winner]
        else:
            bids = later
        award = self.fc.resolve(task, bids)
        if award is None:
            return
        self._dequeued(self.fc.queue.position(award.order_id))
        self._out.add(award.order_id)
        self.auctions += 1
        w = award.uav_id
        winner = bids[0] if len(bids) == 1 else next(b for b in bids if b.uav_id == w)
        agent = self.agents[w]
        if self.record_events:
            n_bids = n_now + len(later)
            self._log(t, "award", w, award.order_id, (n_bids, round(winner.value, 12)))
        self._leave(w)
        if award.kind == _RESERVATION:
            agent.won(award, socs[w], t, wait_s=winner.value)
            self._schedule_reservation_check(w, t)
        else:
            agent.won(award, socs[w], t)
            self._take_off(w, t)

    def _bids(
        self,
        task: Any,
        t: float,
        uavs: list[int],
        now: list[tuple[float, int]],
        later: list[Bid],
        socs: dict[int, float],
    ) -> None:
        """The bids of ``uavs`` (waiting) for ``task`` at ``t``: immediate ones to ``now`` as
        ``(value, UAV)``, the others to ``later``; each UAV's measured SoC to ``socs``."""
        observe = self._observe if self._q > 0 else None
        agents, soc0, t0, tau, exp = self.agents, self._soc0, self._t0, self._tau_c, math.exp
        terms_of = self._terms
        d, m = task.distance_m, task.mass_kg
        for i in uavs:
            head = 100.0 - soc0[i]  # _soc_at_fc(i, t), inline
            soc = 100.0 - head * exp(-(t - t0[i]) / tau)
            if head > 0.0 and soc >= 100.0:
                soc = _BELOW_FULL
            if observe is not None:
                soc = observe(soc)
            socs[i] = soc
            agent = agents[i]
            terms = terms_of[i]
            if terms is not None:
                # UavAgent.consider for a LinearSvmPolicy, inline: LinearSvmPolicy.bid's
                # arithmetic in the same order (the same floats), without building a
                # BidDecision and a Bid for each of the tens of thousands of bids a trial.
                # (every UAV in _wait is in WAIT, where consider would check it)
                mu0, sg0, w0, mu1, sg1, w1, mu2, sg2, w2, b, norm = terms
                f = (d - mu0) / sg0 * w0 + (m - mu1) / sg1 * w1 + (soc - mu2) / sg2 * w2 + b
                if not f < 0.0:
                    rng = agent.random_bids
                    now.append((f / norm if rng is None else float(rng.random()), i))
                    continue
                if not agent.reservations:
                    continue
            bid = agent.consider(task, soc)  # the general case (and reservation bids)
            if bid is not None:
                if bid.kind is BidKind.NOW:
                    now.append((bid.value, i))
                else:
                    later.append(bid)

    def _screened_bids(
        self,
        task: Any,
        t: float,
        pool: np.ndarray,
        now: list[tuple[float, int]],
        later: list[Bid],
        socs: dict[int, float],
    ) -> int:
        """:meth:`_bids` for a large pool: the learned policies' scores for the whole pool
        at once, then :meth:`_bids` itself for the UAVs that may win and those near a bid's
        edge (a score or a measured SoC close to a step, where the vector arithmetic might
        round otherwise); so the winner and every UAV's decision are :meth:`_bids`'s.
        Returns how many immediate bids there are (``now`` holds the ones that may win)."""
        terms = self._terms_arr[pool]
        linear = ~np.isnan(terms[:, 0]) & ~self._reserves[pool]
        rest = pool[~linear]
        if rest.size:
            self._bids(task, t, rest.tolist(), now, later, socs)
        n_rest = len(now)
        pool = pool[linear]
        if not pool.size:
            return n_rest
        head = 100.0 - self._soc0_arr[pool]
        soc = 100.0 - head * _vexp(-(t - self._t0_arr[pool]) / self._tau_c)
        np.putmask(soc, (head > 0.0) & (soc >= 100.0), _BELOW_FULL)
        edge = np.zeros(pool.size, dtype=bool)
        q = self._q
        if q > 0:  # _observe, and how near each value is to a rounding step
            x = soc * self._inv_q + 0.5 if self._inv_q else soc / q + 0.5
            steps = np.floor(x)
            frac = x - steps
            edge |= (frac < _EDGE) | (frac > 1.0 - _EDGE)
            soc = steps / self._inv_q if self._inv_q else steps * q
        mu0, sg0, w0, mu1, sg1, w1, mu2, sg2, w2, b, norm = terms[linear].T
        d, m = task.distance_m, task.mass_kg
        f = (d - mu0) / sg0 * w0 + (m - mu1) / sg1 * w1 + (soc - mu2) / sg2 * w2 + b
        edge |= np.abs(f) <= _EDGE
        sure = (f > 0.0) & ~edge
        n_sure = int(np.count_nonzero(sure))
        ask = pool[edge].tolist()
        if n_sure:
            bidders = pool[sure]
            if self.strategy.rule is WinnerRule.HIGHEST:  # random bids: every bidder draws
                ask.extend(bidders.tolist())
                n_sure = 0
            else:
                value = f[sure] / norm[sure]
                if self.strategy.rule is WinnerRule.LEAST_CONFIDENT:
                    best = float(value.min())
                    near = value <= best + _EDGE * max(1.0, abs(best))
                else:
                    best = float(value.max())
                    near = value >= best - _EDGE * max(1.0, abs(best))
                ask.extend(bidders[near].tolist())
                n_sure -= int(np.count_nonzero(near))
        self._bids(task, t, ask, now, later, socs)
        return len(now) + n_sure

    def _score_terms(self, i: int) -> _ScoreTerms | None:
        """What :meth:`_auction` needs to compute UAV ``i``'s bid itself: its learned
        policy's scaler, weights, intercept and norm (``None``: another policy)."""
        pol = self.agents[i].policy
        if type(pol) is not LinearSvmPolicy:  # (a subclass may bid otherwise)
            return None
        (mu0, mu1, mu2), (sg0, sg1, sg2) = pol.scaler
        w0, w1, w2 = pol.weights
        return (mu0, sg0, w0, mu1, sg1, w1, mu2, sg2, w2, pol.intercept_, pol.weight_norm)

    def _schedule_reservation_check(self, i: int, t: float) -> None:
        period = self._period
        if not self.skip_idle:
            k = math.floor(t / period) + 1
        else:
            agent = self.agents[i]
            a = agent.attempt
            assert a is not None
            lo = None
            if isinstance(agent.policy, LinearSvmPolicy):  # [lo, inf), or None
                lo = agent.policy.required_soc(a.distance_m, a.mass_kg)
            if lo is not None:  # _policy_window of one task, in floats
                q = self._q
                if q > 0 and math.isfinite(lo):
                    lo = (math.ceil(lo / q - 1e-9) - 0.5) * q
                ta = self._time_reaching_one(i, lo)
            else:
                lo_a, hi_a = self._policy_window(
                    agent, np.array([a.distance_m]), np.array([a.mass_kg]), any_bid=False
                )
                ta = float(self._soc_window_to_time(i, lo_a, hi_a)[0][0])
            start = min(max(ta, t), agent.reserved_until_s)
            k = max(math.floor(t / period) + 1, math.ceil(start / period))
        self._schedule(i, k * period, "prepare", prio=_P_PREPARE)

    def _take_off(self, i: int, t: float) -> None:
        """UAV ``i`` leaves with its parcel at ``t``: compute how the attempt ends."""
        agent = self.agents[i]
        a = agent.attempt
        assert a is not None
        cfg, p = self.cfg, self.params
        s0 = self._soc_at_fc(i, t)
        rate_m = float(energy.discharge_rate_pct_s(a.mass_kg, self._soh[i], p))
        t_arrive = max(a.distance_m - cfg.delivery_radius_m, 0.0) / p.speed_m_s
        thr = agent.abort_soc_percent  # in measured SoC
        if self._q > 0:  # the measured value first drops to thr when the truth passes:
            thr = (math.floor(thr / self._q + 1e-9) + 0.5) * self._q
        t_abort = max(s0 - thr, 0.0) / rate_m
        if self.record_events:
            self._log(t, "takeoff", i, a.order_id, round(a.soc_takeoff_percent, 9))
        if t_arrive <= t_abort:
            soc = s0 - rate_m * t_arrive
            self._schedule(i, t + t_arrive, "delivered", soc, t_arrive * p.speed_m_s, 0.0)
        else:
            soc = s0 - rate_m * t_abort
            self._schedule(i, t + t_abort, "aborted", soc, t_abort * p.speed_m_s, a.mass_kg)

    def _leg_home(self, i: int, t: float, soc: float, dist_m: float, payload_kg: float) -> None:
        p = self.params
        back = max(dist_m - self.cfg.fc_radius_m, 0.0)
        empty = payload_kg == 0.0
        rate = self._rate_empty[i] if empty else None
        if rate is None:
            rate = float(energy.discharge_rate_pct_s(payload_kg, self._soh[i], p))
            if empty:
                self._rate_empty[i] = rate
        dt = back / p.speed_m_s
        soc_end = soc - rate * dt
        # With xi = 0.5 and no FC radius an abort return lands with exactly 0 %: the
        # paper's "equal energy for the return journey". Only running dry *before* landing
        # (beyond rounding) loses the UAV.
        if soc_end < -_SOC_EPS or (soc <= 0.0 and back > 0):
            self._schedule(i, t + max(soc, 0.0) / rate, "lost")
        else:
            self._schedule(i, t + dt, "landed", max(soc_end, 0.0))

    def _on_uav_event(self, i: int, t: float) -> None:
        ev = self._flight[i]
        assert ev is not None
        kind = ev[0]
        agent = self.agents[i]
        self._flight[i] = None
        if kind == "delivered":
            _, soc, dist, payload = ev
            a = agent.delivered(t)
            if a.order_id in self.fc.queue:  # back in the queue meanwhile (not here)
                if self._skip_due:
                    self._skip()
                q = self.fc.queue.position(a.order_id)
                self.fc.delivered(a.order_id, t, i)
                self._dequeued(q)
            else:
                self.fc.delivered(a.order_id, t, i)
            self._out.discard(a.order_id)
            self.delivery_times_s.append(t - float(self._arrival[a.order_id]))
            self._log(t, "delivered", i, a.order_id, None)
            self._leg_home(i, t, soc, dist, payload)
        elif kind == "aborted":
            _, soc, dist, payload = ev
            a = agent.aborted(t)
            self.fc.aborted(a.order_id, t, i)
            self.aborted += 1
            self._log(t, "aborted", i, a.order_id, None)
            self._leg_home(i, t, soc, dist, payload)
        elif kind == "landed":
            requeue = agent.landed(t)
            self._soc0[i] = ev[1]
            self._t0[i] = t
            if self.record_events:
                self._log(t, "landed", i, requeue, round(ev[1], 9))
            if requeue is not None:
                self._requeue(requeue, t)
            self._join(i)
        elif kind == "lost":
            order = agent.lost(t)
            self.lost += 1
            self._log(t, "lost", i, order, None)
            if order is not None:  # the FC sends a replacement parcel later
                self._requeue(order, t, reason="lost")
        elif kind == "prepare":
            soc = self._observe(self._soc_at_fc(i, t))
            assert agent.attempt is not None
            oid = agent.attempt.order_id
            outcome = agent.check_reservation(soc, t)
            if outcome == "go":
                self._take_off(i, t)
            elif outcome == "release":  # the order goes back to the queue
                self._log(t, "released", i, oid, None)
                self._requeue(oid, t, reason="released")
                self._join(i)
            else:
                self._schedule(i, t + self._period, "prepare", prio=_P_PREPARE)

    # -- measurements ------------------------------------------------------------------------

    def _accuracy_setup(self) -> None:
        cfg = self.cfg
        n = cfg.accuracy_samples
        rng = self._acc_rng
        d = rng.uniform(cfg.distance_min_m, cfg.distance_max_m, n)
        m = rng.uniform(cfg.mass_min_kg, cfg.mass_max_kg, n)
        s = rng.uniform(0.0, 100.0, n)
        self._acc_x = np.column_stack([d, m, s])
        self._acc_truth = [
            energy.can_deliver(
                d,
                m,
                s,
                float(self.soh[i]),
                xi=cfg.xi,
                delivery_radius_m=cfg.delivery_radius_m,
                params=self.params,
            )
            for i in range(cfg.uavs)
        ]

    def _measure_accuracy(self) -> None:
        if self.cfg.accuracy_samples == 0:
            return
        acc = [
            float(np.mean(a.policy.decide_many(self._acc_x) == truth))
            for a, truth in zip(self.agents, self._acc_truth, strict=True)
        ]
        self.accuracy.append(float(np.mean(acc)))

    # -- main loop -----------------------------------------------------------------------------

    def run(self) -> SimResult:
        """Run the trial to the end of the horizon and return its metrics."""
        self.advance(math.inf)
        return self.finish()

    def _start(self) -> None:
        if self._started is not None:
            return
        self._started = time.perf_counter()
        cfg = self.cfg
        if cfg.accuracy_samples:
            self._accuracy_setup()
        for i in range(cfg.uavs):  # every UAV waits, the queue is empty
            self._join(i)
        horizon = cfg.horizon_s
        self._week_ends = [k * WEEK_S for k in range(1, n_weeks(horizon)) if k * WEEK_S < horizon]

    def advance(self, t_stop: float) -> None:
        """Play every event and advertisement slot before ``t_stop`` (and the horizon).

        Orders :meth:`feed` gives later must arrive at ``t_stop`` or after. ``advance(inf)``
        plays the whole trial, as :meth:`run` does.
        """
        if t_stop != t_stop:  # NaN: every comparison is False, it would play everything
            raise ValueError(f"advance wants a time in seconds, got {t_stop!r}")
        self._start()
        horizon = self.cfg.horizon_s
        week_ends = self._week_ends
        arrivals = self._arrival_s
        heap, token = self._heap, self._token
        while True:
            k = self._next_order
            t_arr = arrivals[k] if k < self._n_orders else math.inf
            while heap and heap[0][3] != token[heap[0][2]]:  # superseded
                heapq.heappop(heap)
            t_uav, prio, i, _ = heap[0] if heap else _NO_EVENT
            t_week = week_ends[self._wk] if self._wk < len(week_ends) else math.inf
            t_evt = min(t_arr, t_uav, t_week, horizon)
            slot = self._next_bid_slot(t_evt if t_evt < t_stop else t_stop)
            if slot is not None:
                self._auction(slot)
                continue
            if t_evt >= horizon or t_evt >= t_stop:
                break
            if t_arr == t_evt:
                self._on_arrival(k)
                if self._skip_due:
                    self._skip()
                self.fc.add_order(self._orders[k])
                self._queued(k)
                self._log(t_arr, "order", -1, k, None)
                self._next_order += 1
            elif t_uav == t_evt and prio < _P_WEEK:
                heapq.heappop(self._heap)
                self._on_uav_event(i, t_uav)
            else:
                self._measure_accuracy()
                self._wk += 1
        if self._skip_due:
            self._skip()
        self._now = max(self._now, min(t_stop, horizon))

    def finish(self) -> SimResult:
        """Play the rest of the trial and return its result."""
        self.advance(math.inf)
        self._measure_accuracy()
        assert self._started is not None
        return self._result(time.perf_counter() - self._started)

    # -- orders fed one by one (a region's auction, fleet_controller.sim.region) -----------

    def _grow(self, need: int) -> None:
        cap = self._ta.shape[1]
        if need <= cap:
            return
        new = max(need, 2 * cap, 64)

        def grown(a: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((new, *a.shape[1:]), fill)
            out[: a.shape[0]] = a
            return out

        self._arrival = grown(self._arrival, math.inf)
        self._dist = grown(self._dist, 0.0)
        self._mass = grown(self._mass, 0.0)
        self._bearing = grown(self._bearing, 0.0)

        def wider(a: np.ndarray, fill: float) -> np.ndarray:
            out = np.full((a.shape[0], new), fill)
            out[:, : a.shape[1]] = a
            return out

        self._scaled.clear()
        self._ta = wider(self._ta, math.inf)  # (UAVs, orders): columns grow, rows stay
        self._tb.widen(new)
        self._eb.widen(new)
        self._offsets = np.arange(new + 1) * self._period
        self._kv = wider(self._kv, math.inf)
        self._ki = wider(self._ki, -1).astype(np.intp)
        self._kc = grown(self._kc, -1).astype(np.intp)
        self._kall = grown(self._kall, 1).astype(bool)

    def _line(self, i: int) -> None:
        """UAV ``i``'s linear policy as a row of :attr:`_lines` (after it learned)."""
        pol = self.agents[i].policy
        if isinstance(pol, LinearSvmPolicy):
            (mu0, mu1, mu2), (sg0, sg1, sg2) = pol.scaler
            w = pol.coef_
            self._lines[i] = (mu0, sg0, w[0], mu1, sg1, w[1], pol.intercept_, w[2], mu2, sg2)

    def order_windows(
        self, t: float, distance_m: float, mass_kg: float, *, any_bid: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Each waiting UAV's bid window in time ``(ta, tb)`` for a task ``(distance_m,
        mass_kg)`` (as :meth:`_windows_for` computes them, for every UAV at once);
        ``any_bid=False``: for bids to go now only (not reservations)."""
        n = self.cfg.uavs
        ta = np.full(n, np.inf)
        tb = np.full(n, -np.inf)
        if not self._wait:
            return ta, tb
        if not self._all_linear:
            d = np.array([float(distance_m)])
            m = np.array([float(mass_kg)])
            for i in self._wait:
                lo, hi = self._policy_window(self.agents[i], d, m, any_bid=any_bid)
                a, b = self._soc_window_to_time(i, lo, hi)
                ta[i], tb[i] = a[0], b[0]
            return ta, tb
        for i in self._stale_lines:
            self._line(i)
            self._soc0_arr[i] = self._soc0[i]
            self._t0_arr[i] = self._t0[i]
        self._stale_lines.clear()
        idx = np.fromiter(self._wait, dtype=np.intp, count=len(self._wait))
        mu0, sg0, w0, mu1, sg1, w1, b, w2, mu2, sg2 = self._lines[idx].T
        a = (distance_m - mu0) / sg0 * w0 + (mass_kg - mu1) / sg1 * w1 + b
        with np.errstate(divide="ignore", invalid="ignore"):
            s_star = mu2 - a * sg2 / w2
        flat = w2 == 0
        never = flat & (a < 0)  # SoC does not count and the task is refused: never bids
        lo = np.where(w2 > 0, s_star, -np.inf)
        lo = np.where(never, np.inf, lo)
        hi = np.where(w2 < 0, s_star, np.inf)
        hi = np.where(never, -np.inf, hi)
        if any_bid:
            lo = np.where(self._reserves[idx] & (lo < 100.0), -np.inf, lo)
        lo, hi = self._obs_window_to_true(lo, hi)
        ta[idx], tb[idx] = soc_window_times(
            lo, hi, self._soc0_arr[idx], self._t0_arr[idx], self._tau_c, eps=_SOC_EPS
        )
        return ta, tb

    def _check_arrival(self, t: float) -> None:
        """An order fed (or asked about) at ``t`` keeps time moving forward."""
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise ValueError(f"an order's arrival must be a finite time in s, got {t!r}")
        if t < self._now:
            raise ValueError(f"order at {t!r} s arrives before sim time {self._now!r} s")
        if self._n_orders and t < float(self._arrival[self._n_orders - 1]):
            last = float(self._arrival[self._n_orders - 1])
            raise ValueError(f"order at {t!r} s arrives before the last order, at {last!r} s")

    def offer(self, t: float, distance_m: float, mass_kg: float) -> tuple[float, Any]:
        """When this FC could deliver a new task ``(distance_m, mass_kg)`` arriving at
        ``t``: it starts once a waiting UAV is inside its bid window and every order queued
        now was advertised once before it, and flies ``distance_m`` (``inf``: none of its
        waiting UAVs would ever bid). Returns the offer and the windows, for :meth:`feed`."""
        self._check_arrival(t)
        self.advance(t)
        windows = self.order_windows(t, distance_m, mass_kg)
        # A reservation bid (the widened window) waits for its charge: the offer is when
        # the UAV would bid to go, its policy's own window.
        ta, tb = (
            self.order_windows(t, distance_m, mass_kg, any_bid=False)
            if self._reserves.any()
            else windows
        )
        starts = earliest_starts(t, ta, tb)
        return offer_s(
            t, starts, len(self.fc.queue), self._period, self._out_s(distance_m)
        ), windows

    def offer_bound(self, t: float, distance_m: float) -> float:
        """A lower bound of :meth:`offer`'s value at ``t`` for an order ``distance_m`` away
        (its queue advertised once, then the flight out), without the bid windows: an FC
        whose bound is later than another's offer cannot win the order."""
        self._check_arrival(t)
        self.advance(t)
        return offer_bound_s(t, len(self.fc.queue), self._period, self._out_s(distance_m))

    def _out_s(self, distance_m: float) -> float:
        return flight_out_s(distance_m, self.cfg.delivery_radius_m, self.params.speed_m_s)

    def feed(
        self,
        arrival_s: float,
        distance_m: float,
        mass_kg: float,
        bearing_deg: float,
        windows: Any = None,
    ) -> int:
        """Add an order arriving at ``arrival_s`` (not before what was played); its id.

        ``windows`` from :meth:`offer` at the same instant saves computing them again.
        """
        self._check_arrival(arrival_s)
        self.advance(arrival_s)
        k = self._n_orders
        self._grow(k + 1)
        self._arrival[k] = arrival_s
        self._dist[k] = distance_m
        self._mass[k] = mass_kg
        self._bearing[k] = bearing_deg
        for (mu0, sg0, mu1, sg1), (dn, mn) in self._scaled.items():
            dn[k] = (self._dist[k] - mu0) / sg0
            mn[k] = (self._mass[k] - mu1) / sg1
        self._orders.append(
            Order(
                order_id=k,
                arrival_s=float(arrival_s),
                distance_m=float(distance_m),
                mass_kg=float(mass_kg),
                bearing_deg=float(bearing_deg),
            )
        )
        self._arrival_s.append(float(arrival_s))
        self._n_orders = k + 1
        ta, tb = (
            windows if windows is not None else self.order_windows(arrival_s, distance_m, mass_kg)
        )
        self._ta[:, k] = ta
        self._tb.set_column(k, tb)
        closes = np.isfinite(tb) & self._wmask
        now = closes & (ta == -np.inf)
        self._eb.set_column(k, np.where(now, tb, -np.inf))
        self._closers.update(now.nonzero()[0].tolist())
        for i in (closes & (ta > -np.inf) & (tb >= ta)).nonzero()[0].tolist():
            self._closing.setdefault(i, []).append((k, float(ta[i]), float(tb[i])))
        for i in self._wait:
            if self._win_end[i] == k:
                self._win_end[i] = k + 1
        return k

    def _result(self, wall_s: float) -> SimResult:
        cfg = self.cfg
        pending = [r.order.arrival_s for r in self.fc.records.values() if r.status != "delivered"]
        conf = cfg.to_dict()
        conf["soh"] = [float(v) for v in self.soh]
        metrics = summarize(
            arrivals_s=self._arrival[: self._next_order],
            delivery_times_s=self.delivery_times_s,
            pending_arrivals_s=pending,
            aborted=self.aborted,
            lost=self.lost,
            horizon_s=cfg.horizon_s,
            accuracy_by_week=self.accuracy if cfg.accuracy_samples else None,
            wall_s=wall_s,
            config=conf,
        )
        metrics["uavs"] = [
            {
                "uav_id": a.uav_id,
                "soh": float(self.soh[a.uav_id]),
                "delivered": a.delivered_count,
                "aborted": a.aborted_count,
                "state": a.state.value,
            }
            for a in self.agents
        ]
        policies = [
            a.policy.get_state() if isinstance(a.policy, LinearSvmPolicy) else None
            for a in self.agents
        ]
        return SimResult(
            metrics=metrics,
            events=self.events,
            policies=policies,
            auctions=self.auctions,
            delivery_times_s=list(self.delivery_times_s),
            pending_arrivals_s=pending,
        )


def run_trial(config: SimConfig, **kwargs: Any) -> dict[str, Any]:
    """Run one trial and return its metrics record (see :data:`metrics.METRIC_KEYS`).

    With several FCs (``config.fcs``) the trial is a region
    (:func:`fleet_controller.sim.region.run_region`).
    """
    if config.fcs is not None:
        from fleet_controller.sim.region import run_region

        return run_region(config, **kwargs).metrics
    return Simulation(config, **kwargs).run().metrics
