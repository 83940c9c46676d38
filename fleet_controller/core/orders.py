"""Orders and the FC's order queue with the advertising rules (i)-(iv) of Sec. 4.2.

The queue holds the *unallocated* orders sorted by arrival (order ids are given in arrival
order) and a cursor that says which one is advertised next:

(i)   no UAV at the FC: nothing is advertised and the cursor stays (the caller's check);
(ii)  a task got no bid: the cursor moves on to the next unallocated order, wrapping round
      to the oldest after the newest (round-robin, as in the authors' code);
(iii) a task got a bid: the order is allocated and the cursor goes back to the oldest;
(iv)  after an aborted attempt the order is unallocated again, in its original place.
"""

from __future__ import annotations

from bisect import bisect_left, insort
from dataclasses import dataclass

from fleet_controller.core.validation import check_int, check_number

__all__ = ["Order", "OrderQueue"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Order:
    """A customer order: a parcel of ``mass_kg`` to deliver ``distance_m`` from the FC."""

    order_id: int
    arrival_s: float
    distance_m: float
    mass_kg: float
    bearing_deg: float = 0.0

    def __post_init__(self) -> None:
        a, d, m, b = self.arrival_s, self.distance_m, self.mass_kg, self.bearing_deg
        if (  # the common case, checked at once (a trial makes thousands of orders)
            type(self.order_id) is int
            and 0 <= self.order_id <= 2**63 - 1
            and type(a) is float
            and 0.0 <= a <= 1e12
            and type(d) is float
            and 0.0 < d <= 1e9
            and type(m) is float
            and 0.0 <= m <= 1e6
            and type(b) is float
            and -1e6 <= b <= 1e6
        ):
            return
        check_int("order_id", self.order_id, hi=2**63 - 1)
        check_number("arrival_s", self.arrival_s, lo=0.0, hi=1e12)
        check_number("distance_m", self.distance_m, lo=0.0, lo_open=True, hi=1e9)
        check_number("mass_kg", self.mass_kg, lo=0.0, hi=1e6)
        check_number("bearing_deg", self.bearing_deg, lo=-1e6, hi=1e6)


class OrderQueue:
    """Unallocated order ids in arrival order, with the advertising cursor.

    The cursor is kept as an order id: the next advertised order is the first unallocated
    id at or after it, or the oldest when there is none.
    """

    __slots__ = ("_cursor", "_ids")

    def __init__(self) -> None:
        self._ids: list[int] = []
        self._cursor = 0

    def __len__(self) -> int:
        return len(self._ids)

    def __contains__(self, order_id: object) -> bool:
        i = bisect_left(self._ids, order_id)  # type: ignore[type-var]
        return i < len(self._ids) and self._ids[i] == order_id

    def __repr__(self) -> str:
        return f"OrderQueue(n={len(self._ids)}, next={self.peek()})"

    def ids(self) -> list[int]:
        """Unallocated order ids, oldest first."""
        return list(self._ids)

    def add(self, order_id: int) -> None:
        """A new order, or rule (iv): an aborted one back in its original place."""
        if order_id in self:
            raise ValueError(f"order {order_id} is already queued")
        insort(self._ids, order_id)

    def _next_index(self) -> int:
        i = bisect_left(self._ids, self._cursor)
        return 0 if i >= len(self._ids) else i

    def position(self, order_id: int) -> int:
        """Index of ``order_id`` in :meth:`ids` (where it would go if it is not queued)."""
        return bisect_left(self._ids, order_id)

    def next_position(self) -> int:
        """Index in :meth:`ids` of the order advertised next (0 for an empty queue)."""
        return self._next_index()

    def peek(self) -> int | None:
        """The order advertised next, or ``None`` if the queue is empty."""
        if not self._ids:
            return None
        return self._ids[self._next_index()]

    def no_bid(self, order_id: int) -> None:
        """Rule (ii): nobody bid for ``order_id``; move on to the next one."""
        self._cursor = order_id + 1

    def allocate(self, order_id: int) -> None:
        """Rule (iii): ``order_id`` was won; remove it and go back to the oldest."""
        i = bisect_left(self._ids, order_id)
        if i >= len(self._ids) or self._ids[i] != order_id:
            raise ValueError(f"order {order_id} is not queued")
        del self._ids[i]
        self._cursor = 0

    def remove(self, order_id: int) -> None:
        """Drop an order without touching the cursor (e.g. cancelled)."""
        i = bisect_left(self._ids, order_id)
        if i >= len(self._ids) or self._ids[i] != order_id:
            raise ValueError(f"order {order_id} is not queued")
        del self._ids[i]

    def upcoming(self, n: int) -> list[int]:
        """The next ``n`` advertisements if nobody bids (cycling round the queue)."""
        ids = self._ids
        if not ids or n <= 0:
            return []
        i = self._next_index()
        size = len(ids)
        if n <= size - i:
            return ids[i : i + n]
        out = ids[i:] + ids[:i]
        if n > size:
            out = out * (n // size) + out[: n % size]
        return out[:n]

    def skip(self, n: int) -> None:
        """``n`` advertisements in a row got no bid (rule (ii) ``n`` times, in O(log n))."""
        if n <= 0 or not self._ids:
            return
        i = (self._next_index() + n - 1) % len(self._ids)
        self._cursor = self._ids[i] + 1
