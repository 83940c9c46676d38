"""The UAV controller of Sec. 3.1 as a sans-I/O finite-state machine.

::

    WAIT --announcement--> Bid? --no bid--> WAIT
                            |bid
                            v
                          Won? --lost the auction--> WAIT
                            |won (records SoC_takeoff)             reservation won
                            v                                        v
    WAIT <--landed-- RETURN <--delivered / aborted-- DELIVER <--ready-- PREPARE
                      |                                  |               |deadline passed
                      +-------------- LOST <-- SoC = 0 --+               +--> WAIT (order released)

``Bid?`` and ``Won?`` take no time, so they are method calls rather than states. The agent
never sees the true SoH or the energy model: drivers feed it the SoC it measures and the
events its vehicle reports (destination reached, abort condition met, landed at the FC).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import energy
from fleet_controller.core.errors import InvalidTransition
from fleet_controller.core.messages import Award, Bid, BidKind, TaskAnnouncement, UavState
from fleet_controller.core.policy import BiddingPolicy, soc_window_times

__all__ = ["Attempt", "LinearTrend", "UavAgent", "UavState"]


@dataclass(slots=True)
class Attempt:
    """One delivery attempt, from take-off to landing."""

    order_id: int
    distance_m: float
    mass_kg: float
    bearing_deg: float
    soc_takeoff_percent: float = math.nan
    takeoff_s: float = math.nan
    outcome: str | None = None  # "delivered" | "aborted"


class UavAgent:
    """Bidding agent of one UAV.

    Parameters
    ----------
    uav_id : int
        Unique id; ties in auctions go to the highest id.
    policy : BiddingPolicy
        Decides whether to bid, and learns from each finished attempt.
    xi : float, default 0.5
        Abort as soon as ``SoC <= xi * SoC_takeoff``.
    random_bids : numpy Generator, optional
        If given, the bid value is drawn from U(0, 1) (the paper's *random* rule, whose
        winner is the highest draw).
    reservations : bool, default False
        Place reservation bids (Sec. 5.4) when the policy says "not now" but charging to the
        SoC it needs is possible.
    charger : EnergyParams
        What the agent knows about charging (the charge curve in SoC terms does not depend
        on SoH, so an operator can know it); used only to forecast reservation waits.
    reservation_grace_s : float, default 60
        A reserved task is released back to the FC if the policy still says "not yet" this
        long after the forecast: a UAV never holds a parcel forever.
    """

    def __init__(
        self,
        uav_id: int,
        policy: BiddingPolicy,
        *,
        xi: float = 0.5,
        random_bids: np.random.Generator | None = None,
        reservations: bool = False,
        charger: energy.EnergyParams = energy.DEFAULT_PARAMS,
        reservation_grace_s: float = 60.0,
    ) -> None:
        if not 0.0 <= xi < 1.0:
            raise ValueError(f"xi must be in [0, 1), got {xi!r}")
        self.uav_id = uav_id
        self.policy = policy
        self.xi = float(xi)
        self.random_bids = random_bids
        self.reservations = reservations
        self.charger = charger
        self.reservation_grace_s = reservation_grace_s
        self.state = UavState.WAIT
        self.attempt: Attempt | None = None
        self.reserved_until_s = math.inf
        self.delivered_count = 0
        self.aborted_count = 0
        #: missions that failed for another reason than energy (nothing was learned)
        self.failed_count = 0

    def __repr__(self) -> str:
        return f"UavAgent({self.uav_id}, {self.state.value})"

    def _require(self, event: str, *states: UavState) -> None:
        if self.state not in states:
            raise InvalidTransition(self.uav_id, self.state.value, event)

    # -- auction ---------------------------------------------------------------------------

    def consider(self, task: TaskAnnouncement, soc_percent: float) -> Bid | None:
        """``Bid?``: a bid for ``task`` at the measured ``soc_percent``, or ``None``."""
        if self.state is not UavState.WAIT:
            self._require("consider", UavState.WAIT)
        decision = self.policy.bid(task.distance_m, task.mass_kg, soc_percent)
        if decision is not None:
            value = decision.value
            if self.random_bids is not None:
                value = float(self.random_bids.random())
            return Bid(
                task_id=task.task_id, uav_id=self.uav_id, value=value, soc_percent=soc_percent
            )
        if self.reservations:
            need = self._required_soc(task)
            if need is not None and soc_percent < need <= 100.0:
                wait_s = float(energy.charging_time_s(soc_percent, need, self.charger))
                if math.isfinite(wait_s):
                    return Bid(
                        task_id=task.task_id,
                        uav_id=self.uav_id,
                        value=wait_s,
                        kind=BidKind.RESERVATION,
                        soc_percent=soc_percent,
                    )
        return None

    def start_window_s(
        self, distance_m: float, mass_kg: float, soc_percent: float, now_s: float
    ) -> tuple[float, float]:
        """When this UAV, charging at the FC from ``soc_percent`` at ``now_s``, is inside
        its policy's own bid window for a task ``(distance_m, mass_kg)``: ``(ta, tb)``
        (:func:`~fleet_controller.core.policy.soc_window_times`; a UAV that would place a
        reservation bid starts when it would bid to go). The charge curve is
        :attr:`charger`'s."""
        lo, hi = self.policy.soc_window(np.array([float(distance_m)]), np.array([float(mass_kg)]))
        ta, tb = soc_window_times(
            lo, hi, float(soc_percent), float(now_s), self.charger.charge_time_constant_s
        )
        return float(ta[0]), float(tb[0])

    def earliest_start_s(
        self,
        distance_m: float,
        mass_kg: float,
        soc_percent: float,
        now_s: float,
        *,
        after_s: float | None = None,
    ) -> float:
        """The earliest time, not before ``after_s`` (default ``now_s``), at which this
        waiting UAV would bid to go for the task (its answer to an FC's quote for an order
        that is not in its queue yet); ``inf`` if charging never brings it there, or it is
        not waiting."""
        if self.state is not UavState.WAIT or not math.isfinite(soc_percent):
            return math.inf
        ta, tb = self.start_window_s(distance_m, mass_kg, soc_percent, now_s)
        start = max(ta, now_s if after_s is None else after_s)
        return start if start <= tb else math.inf

    def _required_soc(self, task: TaskAnnouncement) -> float | None:
        required = getattr(self.policy, "required_soc", None)
        return None if required is None else required(task.distance_m, task.mass_kg)

    def won(self, award: Award, soc_percent: float, now_s: float, *, wait_s: float = 0.0) -> None:
        """``Won?`` said yes: take off now, or charge for a reserved task first."""
        self._require("won", UavState.WAIT)
        self.attempt = Attempt(
            order_id=award.order_id,
            distance_m=award.distance_m,
            mass_kg=award.mass_kg,
            bearing_deg=award.bearing_deg,
        )
        if award.kind == BidKind.RESERVATION.value:
            self.state = UavState.PREPARE
            self.reserved_until_s = now_s + wait_s + self.reservation_grace_s
        else:
            self._take_off(soc_percent, now_s)

    def _take_off(self, soc_percent: float, now_s: float) -> None:
        assert self.attempt is not None
        self.attempt.soc_takeoff_percent = soc_percent
        self.attempt.takeoff_s = now_s
        self.state = UavState.DELIVER

    def check_reservation(self, soc_percent: float, now_s: float) -> str:
        """In PREPARE: ``"go"`` (took off), ``"release"`` (gave the order back) or ``"wait"``."""
        self._require("check_reservation", UavState.PREPARE)
        assert self.attempt is not None
        a = self.attempt
        if self.policy.bid(a.distance_m, a.mass_kg, soc_percent) is not None:
            self._take_off(soc_percent, now_s)
            return "go"
        if now_s >= self.reserved_until_s:
            self.attempt = None
            self.state = UavState.WAIT
            return "release"
        return "wait"

    # -- flight ------------------------------------------------------------------------------

    @property
    def abort_soc_percent(self) -> float:
        """``xi * SoC_takeoff`` of the current attempt (``-inf`` when not delivering)."""
        if self.state is not UavState.DELIVER or self.attempt is None:
            return -math.inf
        return self.xi * self.attempt.soc_takeoff_percent

    def should_abort(self, soc_percent: float) -> bool:
        """The abort condition ``SoC <= xi * SoC_takeoff`` (only while delivering)."""
        return self.state is UavState.DELIVER and soc_percent <= self.abort_soc_percent

    def _finish(self, outcome: str, now_s: float) -> Attempt:
        self._require(outcome, UavState.DELIVER)
        a = self.attempt
        assert a is not None
        a.outcome = outcome
        delivered = outcome == "delivered"
        self.policy.learn(a.distance_m, a.mass_kg, a.soc_takeoff_percent, delivered)
        if delivered:
            self.delivered_count += 1
        else:
            self.aborted_count += 1
        self.state = UavState.RETURN
        return a

    def delivered(self, now_s: float) -> Attempt:
        """The destination was reached: learn ``(x_takeoff, 1)`` and return."""
        return self._finish("delivered", now_s)

    def aborted(self, now_s: float) -> Attempt:
        """The abort condition was met: learn ``(x_takeoff, 0)`` and return with the parcel."""
        return self._finish("aborted", now_s)

    def failed(self, now_s: float) -> Attempt:
        """The flight failed on its way, not for lack of energy (the vehicle was taken over,
        disarmed, landed, or did not approach its target): nothing is learned, the parcel
        comes back."""
        self._require("failed", UavState.DELIVER)
        a = self.attempt
        assert a is not None
        a.outcome = "failed"
        self.failed_count += 1
        self.state = UavState.RETURN
        return a

    def landed(self, now_s: float) -> int | None:
        """Back at the FC: the id of an order to re-queue (after an abort or a failure),
        else ``None``."""
        self._require("landed", UavState.RETURN)
        a = self.attempt
        self.attempt = None
        self.state = UavState.WAIT
        if a is not None and a.outcome in ("aborted", "failed"):
            return a.order_id
        return None

    def resume(self, attempt: Attempt | None, state: UavState) -> None:
        """After a restart: take up the mission the agent's journal recorded, ``DELIVER``
        (on the way out: ``attempt`` is needed) or ``RETURN`` (``attempt`` None: a vehicle
        found in the air with nothing on record, brought home)."""
        self._require("resume", UavState.WAIT)
        if state not in (UavState.DELIVER, UavState.RETURN):
            raise ValueError(f"a mission resumes in deliver or return, not {state.value!r}")
        if state is UavState.DELIVER and attempt is None:
            raise ValueError("resuming a delivery needs its attempt")
        self.attempt = attempt
        self.state = state

    def scrub(self, now_s: float) -> int:
        """The take-off failed on the ground (e.g. a command was never acknowledged).

        No attempt was made, so nothing is learned; the order goes back to the FC.
        """
        self._require("scrub", UavState.DELIVER, UavState.PREPARE)
        a = self.attempt
        assert a is not None
        self.attempt = None
        self.state = UavState.WAIT
        return a.order_id

    def lost(self, now_s: float) -> int | None:
        """SoC reached 0 in the air. Returns the id of a parcel that went down with it."""
        self._require("lost", UavState.DELIVER, UavState.RETURN)
        a = self.attempt
        carrying = a is not None and (
            self.state is UavState.DELIVER or a.outcome in ("aborted", "failed")
        )
        self.state = UavState.LOST
        return a.order_id if (a is not None and carrying) else None


class LinearTrend:
    """Least-squares line through the recent ``(time_s, value)`` samples of one flight phase.

    In flight the SoC falls linearly (constant power for a given payload), so two samples
    predict exactly when it will cross the abort threshold; the runtime uses this to abort
    at the right SoC however coarse the telemetry is at high speedups.
    """

    __slots__ = ("_pts", "keep")

    def __init__(self, keep: int = 6) -> None:
        self.keep = keep
        self._pts: list[tuple[float, float]] = []

    def clear(self) -> None:
        """Forget every sample (a new flight phase starts)."""
        self._pts.clear()

    def add(self, t: float, v: float) -> None:
        """Add a sample (samples at an already-seen time replace it)."""
        if self._pts and t <= self._pts[-1][0]:
            if t == self._pts[-1][0]:
                self._pts[-1] = (t, v)
            return
        self._pts.append((t, v))
        if len(self._pts) > self.keep:
            del self._pts[0]

    def __len__(self) -> int:
        return len(self._pts)

    def slope(self) -> float | None:
        """Value change per second, or ``None`` with fewer than two samples."""
        n = len(self._pts)
        if n < 2:
            return None
        mt = sum(p[0] for p in self._pts) / n
        mv = sum(p[1] for p in self._pts) / n
        den = sum((p[0] - mt) ** 2 for p in self._pts)
        if den <= 0:
            return None
        return sum((p[0] - mt) * (p[1] - mv) for p in self._pts) / den

    def time_at(self, value: float) -> float | None:
        """When the line reaches ``value`` (``None`` if it does not head there)."""
        s = self.slope()
        if s is None or s == 0:
            return None
        t_last, v_last = self._pts[-1]
        t = t_last + (value - v_last) / s
        return t if t >= t_last or (value - v_last) * s >= 0 else None
