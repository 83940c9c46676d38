"""The fulfilment centre's decisions (sans-I/O): what to advertise, and who won.

``FulfilmentCentre`` owns the order book and the queue. Drivers call :meth:`announce` at
each advertisement slot (one every ``advert_period_s``, on a fixed grid of sim time) and
:meth:`resolve` with the bids that came in. Both the fast simulator and the asyncio FC
drive this same object.

:func:`mission_bound_s` says how long a mission can last at most (the paper's energy
model and the order's distance, with a margin): the FC's deadline for a UAV that went
silent while holding an order.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import energy
from fleet_controller.core.auction import WinnerRule, select_winner
from fleet_controller.core.messages import Award, AwardKind, Bid, TaskAnnouncement
from fleet_controller.core.orders import Order, OrderQueue

__all__ = ["FulfilmentCentre", "OrderRecord", "OrderStatus", "mission_bound_s"]


class OrderStatus(StrEnum):
    """Where an order is in its life (the store keeps these strings)."""

    QUEUED = "queued"  #: unallocated, in the queue
    ALLOCATED = "allocated"  #: awarded to a UAV that flies it now
    RESERVED = "reserved"  #: awarded as a reservation (the UAV charges first)
    DELIVERED = "delivered"  #: at the customer


@dataclass(slots=True)
class OrderRecord:
    """What the FC knows about one order over its life.

    ``history`` holds ``(sim time, event, UAV)``: ``allocated`` (to the UAV), the
    reported outcomes ``delivered``, ``aborted``, ``returned``, ``released`` and ``lost``
    (by the reporting UAV, or -1), and the FC's own ``reclaimed``/``missing``.
    """

    order: Order
    status: OrderStatus = OrderStatus.QUEUED
    attempts: int = 0  #: aborted attempts so far
    uav_id: int | None = None
    delivered_s: float | None = None
    history: list[tuple[float, str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.status = OrderStatus(self.status)


def mission_bound_s(
    distance_m: float,
    soc_takeoff_percent: float = 100.0,
    *,
    params: energy.EnergyParams = energy.DEFAULT_PARAMS,
    factor: float = 1.5,
    extra_s: float = 300.0,
) -> float:
    """The longest a delivery mission can last (sim s), with a margin.

    A mission is over once the UAV has flown out and back at the nominal speed
    (``2 d / v``) or once its battery is empty, whichever comes first. The battery bound is
    taken at the slowest possible discharge (no payload, SoH 1) from ``soc_takeoff_percent``
    (100 when unknown), so it holds for any UAV. The result is ``factor`` times that, plus
    ``extra_s`` for take-off, landing and latency.
    """
    soc = soc_takeoff_percent if 0.0 < soc_takeoff_percent <= 100.0 else 100.0
    out_and_back_s = 2.0 * max(distance_m, 0.0) / params.speed_m_s
    battery_s = soc / float(energy.discharge_rate_pct_s(0.0, 1.0, params))
    return factor * min(out_and_back_s, battery_s) + extra_s


class FulfilmentCentre:
    """Order book, queue rules (i)-(iv) and the winner rule.

    Parameters
    ----------
    rule : WinnerRule
        How a winner is chosen among immediate bids.
    advert_period_s : float, default 2
        One task is advertised per period (Sec. 5: "every 2 s").
    """

    def __init__(self, rule: WinnerRule, *, advert_period_s: float = 2.0) -> None:
        if not (advert_period_s > 0 and math.isfinite(advert_period_s)):
            raise ValueError(f"advert_period_s must be > 0, got {advert_period_s!r}")
        self.rule = WinnerRule(rule)
        self.advert_period_s = float(advert_period_s)
        self.queue = OrderQueue()
        self.records: dict[int, OrderRecord] = {}
        self._next_task_id = 1

    @property
    def next_task_id(self) -> int:
        """The id the next announced task gets (ids only grow)."""
        return self._next_task_id

    @next_task_id.setter
    def next_task_id(self, value: int) -> None:
        if isinstance(value, bool) or not isinstance(value, int) or value < self._next_task_id:
            raise ValueError(f"next_task_id can only grow from {self._next_task_id}, got {value!r}")
        self._next_task_id = value

    # -- orders ---------------------------------------------------------------------------

    def add_order(self, order: Order) -> None:
        """A new order arrives (it joins the queue by arrival)."""
        if order.order_id in self.records:
            raise ValueError(f"duplicate order id {order.order_id}")
        self.records[order.order_id] = OrderRecord(order)
        self.queue.add(order.order_id)

    def delivered(self, order_id: int, now_s: float, uav_id: int) -> None:
        """The order reached its customer (taken out of the queue if it was back in it)."""
        rec = self.records[order_id]
        if order_id in self.queue:
            self.queue.remove(order_id)
        rec.status = OrderStatus.DELIVERED
        rec.uav_id = uav_id
        rec.delivered_s = now_s
        rec.history.append((now_s, "delivered", uav_id))

    def aborted(self, order_id: int, now_s: float, uav_id: int) -> None:
        """An attempt was aborted; the parcel is on its way back (re-queued on return)."""
        rec = self.records[order_id]
        rec.attempts += 1
        rec.history.append((now_s, "aborted", uav_id))

    def requeue(
        self, order_id: int, now_s: float, reason: str = "returned", uav_id: int = -1
    ) -> None:
        """Rule (iv): the order is unallocated again, in its original place.

        ``uav_id`` is who said so (-1: the FC itself), kept in the history.
        """
        rec = self.records[order_id]
        if rec.status == OrderStatus.DELIVERED or order_id in self.queue:
            return
        rec.status = OrderStatus.QUEUED
        rec.uav_id = None
        rec.history.append((now_s, reason, uav_id))
        self.queue.add(order_id)

    def pending_ids(self) -> list[int]:
        """Orders not delivered yet (queued, allocated or reserved)."""
        return [k for k, r in self.records.items() if r.status != OrderStatus.DELIVERED]

    # -- advertising ----------------------------------------------------------------------

    def slot_time(self, k: int) -> float:
        """Sim time of advertisement slot ``k`` (slots lie on a fixed grid from t = 0)."""
        return k * self.advert_period_s

    def first_slot_at_or_after(self, t_s: float) -> int:
        """Index of the first advertisement slot at or after ``t_s``."""
        return max(0, math.ceil(t_s / self.advert_period_s - 1e-12))

    def announce(self, now_s: float, uavs_at_fc: int) -> TaskAnnouncement | None:
        """The task to advertise now, or ``None`` (rule (i), or an empty queue)."""
        if uavs_at_fc <= 0:
            return None
        order_id = self.queue.peek()
        if order_id is None:
            return None
        o = self.records[order_id].order
        task = TaskAnnouncement(
            task_id=self._next_task_id,
            order_id=order_id,
            distance_m=o.distance_m,
            mass_kg=o.mass_kg,
            bearing_deg=o.bearing_deg,
            time_s=now_s,
        )
        self._next_task_id += 1
        return task

    def skip(self, n: int) -> None:
        """``n`` advertisements in a row that got no bid (the simulator's fast path)."""
        self.queue.skip(n)
        self._next_task_id += max(0, n)

    def resolve(self, task: TaskAnnouncement, bids: Sequence[Bid]) -> Award | None:
        """Rules (ii)/(iii): pick the winner among ``bids`` for ``task``, update the queue.

        An order that left the queue while its bids came in (its UAV, missing until then,
        reported it delivered) goes to nobody: ``None``.
        """
        if task.order_id not in self.queue:
            return None
        valid = [b for b in bids if b.task_id == task.task_id]
        winner = select_winner(valid, self.rule)
        if winner is None:
            self.queue.no_bid(task.order_id)
            return None
        self.queue.allocate(task.order_id)
        rec = self.records[task.order_id]
        reserved = winner.kind == "reservation"
        rec.status = OrderStatus.RESERVED if reserved else OrderStatus.ALLOCATED
        rec.uav_id = winner.uav_id
        rec.history.append((task.time_s, "allocated", winner.uav_id))
        return Award(
            task_id=task.task_id,
            order_id=task.order_id,
            uav_id=winner.uav_id,
            kind=AwardKind.RESERVATION if reserved else AwardKind.NOW,
            distance_m=task.distance_m,
            mass_kg=task.mass_kg,
            bearing_deg=task.bearing_deg,
        )
