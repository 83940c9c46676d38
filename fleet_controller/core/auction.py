"""Bids evaluation (Sec. 3.2.2): who wins a task among the bids placed for it.

Every UAV can run this locally on the bids it heard (the paper's decentralised form); the
runtime lets the FC run it and announce the award, so a lost bid message cannot make two
UAVs take the same order.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import StrEnum

from fleet_controller.core.messages import Bid, BidKind

__all__ = ["WinnerRule", "best_immediate", "select_winner"]


class WinnerRule(StrEnum):
    """How the winner is chosen among immediate bids. Ties go to the highest UAV id."""

    LEAST_CONFIDENT = "least-confident"  #: lowest f(x)/||w|| wins (the paper's best)
    MOST_CONFIDENT = "most-confident"  #: highest f(x)/||w|| wins
    HIGHEST = "highest"  #: highest value wins (random bids, threshold SoC bids)


def select_winner(bids: Sequence[Bid], rule: WinnerRule) -> Bid | None:
    """The winning bid, or ``None`` when nobody bid.

    Immediate bids are ranked by ``rule``. Reservation bids (Sec. 5.4) count only when
    there is no immediate bid; then the shortest forecast wait wins. Ties go to the highest
    UAV id in every case.
    """
    now = [b for b in bids if b.kind is BidKind.NOW]
    if now:  # min/max by (value, -uav_id) / (value, uav_id), in one pass
        best = now[0]
        if rule is WinnerRule.LEAST_CONFIDENT:
            for b in now:
                if b.value < best.value or (b.value == best.value and b.uav_id > best.uav_id):
                    best = b
        else:
            for b in now:
                if b.value > best.value or (b.value == best.value and b.uav_id > best.uav_id):
                    best = b
        return best
    reservations = [b for b in bids if b.kind is BidKind.RESERVATION]
    if reservations:
        return min(reservations, key=lambda b: (b.value, -b.uav_id))
    return None


def best_immediate(bids: Sequence[tuple[float, int]], rule: WinnerRule) -> tuple[float, int]:
    """:func:`select_winner`'s choice among immediate bids given as ``(value, uav_id)``
    pairs (at least one, with finite values and distinct UAV ids): the same ranking, ties
    to the highest id.

    For a driver that computes its UAVs' bids itself and so need not build a validated
    :class:`Bid` message for each one (the fast simulator's auctions).
    """
    if rule is WinnerRule.LEAST_CONFIDENT:  # min by (value, -uav_id)
        value, neg_id = min([(v, -u) for v, u in bids])
        return value, -neg_id
    return max(bids)  # max by (value, uav_id)
