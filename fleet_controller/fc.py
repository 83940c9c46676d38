"""The fulfilment centre's decisions (sans-I/O): what to advertise, and who won.

``FulfilmentCentre`` owns the order book and the queue. Drivers call :meth:`announce` at
each advertisement slot (one every ``advert_period_s``, on a fixed grid of sim time) and
:meth:`resolve` with the bids that came in. Both the fast simulator and the asyncio FC
drive this same object.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from fleet_controller.auction import WinnerRule, select_winner
from fleet_controller.messages import Award, Bid, TaskAnnouncement
from fleet_controller.orders import Order, OrderQueue

__all__ = ["FulfilmentCentre", "OrderRecord"]


@dataclass(slots=True)
class OrderRecord:
    """What the FC knows about one order over its life."""

    order: Order
    status: str = "queued"  # queued | allocated | reserved | delivered
    attempts: int = 0  #: aborted attempts so far
    uav_id: int | None = None
    delivered_s: float | None = None
    history: list[tuple[float, str, int]] = field(default_factory=list)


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

    # -- orders ---------------------------------------------------------------------------

    def add_order(self, order: Order) -> None:
        """A new order arrives (it joins the queue by arrival)."""
        if order.order_id in self.records:
            raise ValueError(f"duplicate order id {order.order_id}")
        self.records[order.order_id] = OrderRecord(order)
        self.queue.add(order.order_id)

    def delivered(self, order_id: int, now_s: float, uav_id: int) -> None:
        """The order reached its customer."""
        rec = self.records[order_id]
        rec.status = "delivered"
        rec.delivered_s = now_s
        rec.history.append((now_s, "delivered", uav_id))

    def aborted(self, order_id: int, now_s: float, uav_id: int) -> None:
        """An attempt was aborted; the parcel is on its way back (re-queued on return)."""
        rec = self.records[order_id]
        rec.attempts += 1
        rec.history.append((now_s, "aborted", uav_id))

    def requeue(self, order_id: int, now_s: float, reason: str = "returned") -> None:
        """Rule (iv): the order is unallocated again, in its original place."""
        rec = self.records[order_id]
        if rec.status == "delivered" or order_id in self.queue:
            return
        rec.status = "queued"
        rec.uav_id = None
        rec.history.append((now_s, reason, -1))
        self.queue.add(order_id)

    def pending_ids(self) -> list[int]:
        """Orders not delivered yet (queued, allocated or reserved)."""
        return [k for k, r in self.records.items() if r.status != "delivered"]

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
        """Rules (ii)/(iii): pick the winner among ``bids`` for ``task``, update the queue."""
        valid = [b for b in bids if b.task_id == task.task_id]
        winner = select_winner(valid, self.rule)
        if winner is None:
            self.queue.no_bid(task.order_id)
            return None
        self.queue.allocate(task.order_id)
        rec = self.records[task.order_id]
        rec.status = "reserved" if winner.kind == "reservation" else "allocated"
        rec.uav_id = winner.uav_id
        rec.history.append((task.time_s, "allocated", winner.uav_id))
        return Award(
            task_id=task.task_id,
            order_id=task.order_id,
            uav_id=winner.uav_id,
            kind=str(winner.kind),
            distance_m=task.distance_m,
            mass_kg=task.mass_kg,
            bearing_deg=task.bearing_deg,
        )
