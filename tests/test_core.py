"""Auction rules, the FC queue rules (i)-(iv) and the UAV state machine (sans-I/O core)."""

import numpy as np
import pytest

from fleet_controller.core.agent import UavAgent, UavState
from fleet_controller.core.auction import WinnerRule, best_immediate, select_winner
from fleet_controller.core.errors import InvalidTransition
from fleet_controller.core.fc import FulfilmentCentre
from fleet_controller.core.messages import (
    Award,
    Bid,
    BidKind,
    DeliveryReport,
    TaskAnnouncement,
    message_from_dict,
)
from fleet_controller.core.orders import Order, OrderQueue
from fleet_controller.core.policy import LinearSvmPolicy, ThresholdPolicy


def bids(*values: float) -> list[Bid]:
    return [Bid(task_id=1, uav_id=i, value=v) for i, v in enumerate(values)]


def test_least_confident_lowest_wins_ties_to_highest_id() -> None:
    assert select_winner(bids(0.5, 0.2, 0.9), WinnerRule.LEAST_CONFIDENT).uav_id == 1
    assert select_winner(bids(0.2, 0.5, 0.2), WinnerRule.LEAST_CONFIDENT).uav_id == 2


def test_most_confident_and_highest() -> None:
    assert select_winner(bids(0.5, 0.2, 0.9), WinnerRule.MOST_CONFIDENT).uav_id == 2
    assert select_winner(bids(0.9, 0.2, 0.9), WinnerRule.MOST_CONFIDENT).uav_id == 2
    assert select_winner(bids(80, 95, 95), WinnerRule.HIGHEST).uav_id == 2
    assert select_winner([], WinnerRule.HIGHEST) is None


def test_best_immediate_ranks_pairs_as_select_winner_ranks_bids() -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        n = int(rng.integers(1, 8))
        ids = rng.permutation(12)[:n].tolist()
        # few distinct values, so that ties (and 0.0 against -0.0) are common
        values = rng.choice([-0.0, 0.0, 0.25, 0.5, 1.0], n).tolist()
        msgs = [Bid(task_id=1, uav_id=u, value=v) for u, v in zip(ids, values, strict=True)]
        for rule in WinnerRule:
            won = select_winner(msgs, rule)
            assert won is not None
            value, uav = best_immediate(list(zip(values, ids, strict=True)), rule)
            assert uav == won.uav_id
            assert repr(value) == repr(won.value)


def test_reservations_only_win_without_immediate_bids() -> None:
    r = [
        Bid(task_id=1, uav_id=i, value=v, kind=BidKind.RESERVATION)
        for i, v in ((0, 300.0), (1, 100.0), (2, 100.0))
    ]
    assert select_winner(r, WinnerRule.LEAST_CONFIDENT).uav_id == 2
    now = Bid(task_id=1, uav_id=0, value=5.0)
    assert select_winner([*r, now], WinnerRule.LEAST_CONFIDENT) is now


def test_messages_round_trip_and_validate() -> None:
    msgs = [
        TaskAnnouncement(task_id=1, order_id=2, distance_m=3000.0, mass_kg=1.5),
        Bid(task_id=1, uav_id=3, value=0.25, kind=BidKind.RESERVATION),
        Award(task_id=1, order_id=2, uav_id=3),
        DeliveryReport(order_id=2, uav_id=3, outcome="delivered", time_s=10.0),
    ]
    for m in msgs:
        assert message_from_dict(m.to_dict()) == m
    with pytest.raises(ValueError, match="distance_m"):
        TaskAnnouncement(task_id=1, order_id=2, distance_m=-1.0, mass_kg=1.0)
    with pytest.raises(ValueError, match="outcome"):
        DeliveryReport(order_id=1, uav_id=1, outcome="teleported")
    with pytest.raises(ValueError, match="unknown message type"):
        message_from_dict({"type": "nope"})


def test_order_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="mass_kg"):
        Order(order_id=1, arrival_s=0.0, distance_m=100.0, mass_kg=-2.0)
    with pytest.raises(ValueError, match="distance_m"):
        Order(order_id=1, arrival_s=0.0, distance_m=float("nan"), mass_kg=1.0)


def test_queue_round_robin_and_back_to_front() -> None:
    q = OrderQueue()
    for k in range(5):
        q.add(k)
    assert q.peek() == 0
    q.no_bid(0)  # rule (ii): next one
    assert q.peek() == 1
    q.no_bid(1)
    q.allocate(2)  # rule (iii): won -> back to the oldest
    assert q.peek() == 0 and 2 not in q
    for k in (0, 1, 3):
        q.no_bid(k)
    assert q.peek() == 4
    q.no_bid(4)
    assert q.peek() == 0  # wraps round
    q.add(2)  # rule (iv): back in its original place
    assert q.ids() == [0, 1, 2, 3, 4]
    q.no_bid(1)
    assert q.peek() == 2


@pytest.mark.parametrize("n", [1, 2, 7, 13, 40])
def test_skip_is_n_no_bids(n: int) -> None:
    rng = np.random.default_rng(n)
    a, b = OrderQueue(), OrderQueue()
    for k in rng.choice(100, 9, replace=False):
        a.add(int(k))
        b.add(int(k))
    a.no_bid(a.ids()[3])
    b.no_bid(b.ids()[3])
    expected = a.upcoming(n)
    for k in expected:
        assert a.peek() == k
        a.no_bid(k)
    b.skip(n)
    assert a.peek() == b.peek()


def test_fc_advertises_only_with_uavs_present_and_resolves() -> None:
    fc = FulfilmentCentre(WinnerRule.LEAST_CONFIDENT)
    for k in range(3):
        fc.add_order(Order(order_id=k, arrival_s=float(k), distance_m=2000.0 + k, mass_kg=1.0))
    assert fc.announce(0.0, uavs_at_fc=0) is None  # rule (i)
    t = fc.announce(0.0, uavs_at_fc=2)
    assert t.order_id == 0
    assert fc.resolve(t, []) is None  # rule (ii)
    t2 = fc.announce(2.0, uavs_at_fc=2)
    assert t2.order_id == 1 and t2.task_id == t.task_id + 1
    stale = Bid(task_id=t.task_id, uav_id=9, value=0.1)  # a late bid for an old task
    award = fc.resolve(t2, [stale, Bid(task_id=t2.task_id, uav_id=4, value=0.3)])
    assert award.uav_id == 4 and award.order_id == 1
    assert fc.announce(4.0, uavs_at_fc=1).order_id == 0  # rule (iii)
    fc.aborted(1, 10.0, 4)
    fc.requeue(1, 20.0)  # rule (iv)
    assert fc.queue.ids() == [0, 1, 2] and fc.records[1].attempts == 1


def test_an_order_that_leaves_the_queue_during_its_auction_goes_to_nobody() -> None:
    """Its UAV, missing until then, reports it delivered while its bids come in (seen in
    a split run under load, where resolve raised and stopped the FC): no award, and the
    FC goes on with the next order."""
    fc = FulfilmentCentre(WinnerRule.LEAST_CONFIDENT)
    for k in range(2):
        fc.add_order(Order(order_id=k, arrival_s=float(k), distance_m=2000.0, mass_kg=1.0))
    t = fc.announce(0.0, uavs_at_fc=2)
    fc.delivered(t.order_id, 1.0, 3)
    assert t.order_id not in fc.queue
    assert fc.resolve(t, [Bid(task_id=t.task_id, uav_id=4, value=0.3)]) is None
    t2 = fc.announce(2.0, uavs_at_fc=2)
    assert t2.order_id == 1
    assert fc.resolve(t2, [Bid(task_id=t2.task_id, uav_id=4, value=0.3)]).order_id == 1


def test_fc_slot_grid() -> None:
    fc = FulfilmentCentre(WinnerRule.HIGHEST, advert_period_s=2.0)
    assert fc.first_slot_at_or_after(0.0) == 0
    assert fc.first_slot_at_or_after(3.1) == 2
    assert fc.slot_time(5) == 10.0
    with pytest.raises(ValueError, match="advert_period_s"):
        FulfilmentCentre(WinnerRule.HIGHEST, advert_period_s=0)


def _task(d: float = 2000.0, m: float = 1.0) -> TaskAnnouncement:
    return TaskAnnouncement(task_id=1, order_id=7, distance_m=d, mass_kg=m)


def _award(kind: str = "now", d: float = 2000.0, m: float = 1.0) -> Award:
    return Award(task_id=1, order_id=7, uav_id=3, kind=kind, distance_m=d, mass_kg=m)


def test_agent_delivers_and_learns_from_takeoff_soc() -> None:
    policy = LinearSvmPolicy()
    agent = UavAgent(3, policy, xi=0.5)
    bid = agent.consider(_task(), 80.0)
    assert bid is not None and bid.uav_id == 3
    agent.won(_award(), 79.5, 10.0)
    assert agent.state is UavState.DELIVER
    assert agent.abort_soc_percent == pytest.approx(39.75)
    assert not agent.should_abort(40.0) and agent.should_abort(39.75)
    before = policy.coef_.copy()
    ref = LinearSvmPolicy()
    ref.learn(2000.0, 1.0, 79.5, True)
    agent.delivered(100.0)
    np.testing.assert_array_equal(policy.coef_, ref.coef_)
    assert not np.array_equal(before, policy.coef_)
    assert agent.state is UavState.RETURN
    assert agent.landed(200.0) is None
    assert agent.state is UavState.WAIT and agent.delivered_count == 1


def test_agent_abort_requeues_on_landing() -> None:
    agent = UavAgent(3, ThresholdPolicy(50), xi=0.5)
    agent.won(_award(), 60.0, 0.0)
    agent.aborted(5.0)
    assert agent.landed(9.0) == 7 and agent.aborted_count == 1


def test_agent_rejects_invalid_transitions() -> None:
    agent = UavAgent(1, ThresholdPolicy(50))
    with pytest.raises(InvalidTransition, match=r"'delivered'.*'wait'"):
        agent.delivered(0.0)
    agent.won(_award(), 60.0, 0.0)
    with pytest.raises(InvalidTransition):
        agent.consider(_task(), 60.0)


def test_reservation_bid_and_release_never_holds_forever() -> None:
    policy = LinearSvmPolicy()
    agent = UavAgent(3, policy, reservations=True, reservation_grace_s=60.0)
    task = _task(4000.0, 3.0)
    need = policy.required_soc(4000.0, 3.0)
    assert need is not None and 0 < need < 100
    bid = agent.consider(task, need - 10)
    assert bid.kind is BidKind.RESERVATION and bid.value > 0
    agent.won(_award("reservation", 4000.0, 3.0), need - 10, 0.0, wait_s=bid.value)
    assert agent.state is UavState.PREPARE
    assert agent.check_reservation(need - 5, bid.value / 2) == "wait"
    assert agent.check_reservation(need - 5, bid.value + 61) == "release"
    assert agent.state is UavState.WAIT and agent.attempt is None
    agent.won(_award("reservation", 4000.0, 3.0), need - 10, 0.0, wait_s=bid.value)
    assert agent.check_reservation(need + 0.01, bid.value) == "go"
    assert agent.state is UavState.DELIVER
