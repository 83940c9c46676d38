"""The auction between FCs (``--routing auction``): one offer arithmetic for the fast
simulator and the loop, and the loop's router (``fleet run --fcs N --routing auction``)."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.messages import (
    InvalidMessage,
    Offer,
    OfferRequest,
    UavStatus,
    parse_message,
)
from fleet_controller.core.policy import soc_window_times
from fleet_controller.core.region import (
    auction_winner,
    earliest_starts,
    flight_out_s,
    offer_bound_s,
    offer_s,
    region_orders,
)
from fleet_controller.core.scenario import order_schedule

FLEET = [sys.executable, "-m", "fleet_controller.cli"]


# -- the offer arithmetic, against Simulation.offer ------------------------------------------


@pytest.mark.parametrize(
    "strategy", ["least-confident", "reservation", "threshold-60", "oracle", "most-confident"]
)
def test_the_agents_starts_and_the_fcs_offer_are_the_simulators(strategy: str) -> None:
    """For every order of a trial fed one by one, the offer computed as the loop does it
    (each waiting UAV's own earliest start from its policy and its charge, the FC's
    minimum, its queue and the flight out) is the simulator's ``Simulation.offer``, to
    the bit from the UAVs' charge anchors and to 1e-9 from their SoC at the order's
    arrival (what a live agent measures)."""
    from fleet_controller.sim import Simulation

    cfg = SimConfig(tau_min=10.0, seed=5, weeks=0.4, uavs=6, strategy=strategy)
    t, d, m, b = order_schedule(cfg)
    sim = Simulation(cfg, schedule=tuple(x[:0] for x in (t, d, m, b)))
    p = cfg.energy
    compared = finite = 0
    for k in range(t.size):
        tk, dk, mk = float(t[k]), float(d[k]), float(m[k])
        value, windows = sim.offer(tk, dk, mk)
        out = flight_out_s(dk, cfg.delivery_radius_m, p.speed_m_s)
        queued = len(sim.fc.queue)
        anchored = [
            sim.agents[i].earliest_start_s(dk, mk, sim._soc0[i], sim._t0[i], after_s=tk)
            for i in sim._wait
        ]
        assert offer_s(tk, anchored, queued, cfg.advert_period_s, out) == value
        now = [sim.agents[i].earliest_start_s(dk, mk, sim._soc_at_fc(i, tk), tk) for i in sim._wait]
        got = offer_s(tk, now, queued, cfg.advert_period_s, out)
        assert got == pytest.approx(value, rel=1e-9, abs=1e-6) or got == value == math.inf
        assert offer_bound_s(tk, queued, cfg.advert_period_s, out) == sim.offer_bound(tk, dk)
        assert offer_bound_s(tk, queued, cfg.advert_period_s, out) <= value
        compared += 1
        finite += math.isfinite(value)
        sim.feed(tk, dk, mk, float(b[k]), windows=windows)
    assert compared > 100 and finite > 10


def test_soc_window_times_follow_the_charge_curve() -> None:
    tau = 30315.8
    ta, tb = soc_window_times(
        np.array([40.0, 80.0, 100.0, -np.inf, 60.0]),
        np.array([np.inf, np.inf, np.inf, 30.0, 90.0]),
        50.0,
        1000.0,
        tau,
    )
    assert ta[0] == -np.inf and tb[0] == np.inf  # above lo already, never leaves
    assert ta[1] == pytest.approx(1000.0 + tau * math.log(50.0 / 20.0))
    assert ta[2] == np.inf  # 100 % is never reached
    assert tb[3] == -np.inf  # above hi already: the window has closed
    assert tb[4] == pytest.approx(1000.0 + tau * math.log(50.0 / 10.0))
    starts = earliest_starts(2000.0, ta, tb)
    assert starts.tolist() == [2000.0, ta[1], np.inf, np.inf, max(2000.0, ta[4])]
    assert offer_s(2000.0, [], 3, 2.0, 100.0) == math.inf
    assert offer_s(2000.0, starts, 0, 2.0, 100.0) == 2100.0
    assert offer_s(2000.0, starts, 3, 2.0, 100.0) == 2106.0  # its queue advertised first
    assert offer_s(2000.0, [2010.0], 3, 2.0, 100.0) == 2110.0


def test_the_winner_is_the_earliest_offer_then_the_shorter_flight_then_the_lower_fc() -> None:
    offers = {0: 500.0, 1: 400.0, 2: 400.0, 3: math.inf}
    asked: list[int] = []

    def ask(j: int) -> float:
        asked.append(j)
        return offers[j]

    cands = [(300.0, 2000.0, 0), (100.0, 3000.0, 1), (100.0, 2500.0, 2), (450.0, 1000.0, 3)]
    assert auction_winner(cands, ask, nearest=3) == (2, 400.0)
    assert asked == [2, 1, 0]  # FC 3's bound (450) is later than the best offer: not asked
    assert auction_winner([(0.0, 900.0, 3)], lambda j: math.inf, nearest=0) == (3, math.inf)
    assert auction_winner([], ask, nearest=1) == (1, math.inf)


def test_offer_messages_are_validated_at_the_edge() -> None:
    req = OfferRequest(order_id=7, distance_m=2500.0, mass_kg=1.5, time_s=60.0)
    assert parse_message(req.to_dict()) == req
    none = Offer(order_id=7, fc=1, time_s=60.0)
    assert none.to_dict()["value_s"] is None and none.value == math.inf
    back = parse_message(none.to_dict())
    assert isinstance(back, Offer) and back.value == math.inf
    assert Offer(order_id=7, fc=1, time_s=60.0, value_s=400).value == 400.0
    for bad in (
        {"type": "offer", "order_id": 7, "fc": 1, "time_s": 60.0, "value_s": 1e400},
        {"type": "offer", "order_id": 7, "fc": -1, "time_s": 60.0},
        {"type": "offer_request", "order_id": 7, "distance_m": -1, "mass_kg": 1, "time_s": 0},
        {"type": "offer_request", "order_id": 7, "distance_m": 1, "mass_kg": 1},
    ):
        assert parse_message(bad).code in ("invalid", "wrong_type"), bad


_ANY = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20),
    st.lists(st.integers(), max_size=3),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(["offer", "offer_request"]),
    st.dictionaries(
        st.sampled_from(
            ["order_id", "fc", "time_s", "value_s", "queued", "distance_m", "mass_kg", "x"]
        ),
        _ANY,
        max_size=8,
    ),
)
def test_hostile_offer_messages_never_raise(kind: str, body: dict) -> None:
    got = parse_message({"type": kind, **body})
    assert isinstance(got, InvalidMessage | Offer | OfferRequest)
    if not isinstance(got, InvalidMessage):
        assert parse_message(got.to_dict()) == got or (
            isinstance(got, Offer) and math.isnan(got.value_s)
        )


def test_an_fc_offers_from_its_waiting_uavs_and_takes_the_orders_it_won() -> None:
    """``FcService.offer``: the earliest start of the UAVs it counts as waiting (not a
    withdrawn one), after its queue (orders not revealed yet count), plus the flight."""
    from fleet_controller.core.auction import WinnerRule
    from fleet_controller.core.fc import FulfilmentCentre
    from fleet_controller.runtime.clock import ScaledClock
    from fleet_controller.runtime.fc_service import FcService
    from fleet_controller.transports.bus import InProcessBus

    clock = ScaledClock(1.0)
    fc = FcService(
        FulfilmentCentre(WinnerRule.LEAST_CONFIDENT),
        InProcessBus(),
        clock,
        schedule=tuple(np.empty(0) for _ in range(4)),
        horizon_s=1e6,
        roster=range(3),
        delivery_radius_m=50.0,
    )
    for u in range(3):
        fc._on_status(
            UavStatus(uav_id=u, state="wait", available=u != 2, soc_percent=60.0, time_s=0.0)
        )
    assert fc.take_order(0.0, 2000.0, 1.0, 10.0) == 0
    assert fc.take_order(0.5, 3000.0, 2.0, 20.0) == 1
    assert fc.queued_orders() == 2  # not revealed yet: they count all the same
    with pytest.raises(ValueError, match="before the last"):
        fc.take_order(0.2, 3000.0, 2.0, 20.0)
    req = OfferRequest(order_id=9, distance_m=1050.0, mass_kg=1.0, time_s=1.0)
    offer = fc.offer(req, {0: 500.0, 1: 100.0, 2: 0.0}, fc=3)
    assert (offer.fc, offer.order_id, offer.queued) == (3, 9, 2)
    assert offer.value == 100.0 + 1000.0 / fc.energy_params.speed_m_s  # UAV 2 is withdrawn
    assert fc.offer(req, {0: math.inf, 2: 0.0}).value == math.inf
    fc._reveal_arrivals(1.0)
    assert sorted(fc.fc.records) == [0, 1] and fc.queued_orders() == 2
    late = OfferRequest(order_id=9, distance_m=1050.0, mass_kg=1.0, time_s=2e6)
    assert fc.offer(late, {1: 0.0}).value == math.inf  # past the horizon
    fc.done.set()  # the last slot is past: an order the router hands out late is placed
    assert fc.offer(req, {1: 0.0}).value == math.inf
    assert fc.take_order(5.0, 2500.0, 1.0, 30.0) == 2 and 2 in fc.fc.records


# -- refused --------------------------------------------------------------------------------


def test_fleet_fc_refuses_an_auction_naming_the_flag() -> None:
    split = subprocess.run(
        [*FLEET, "fc", "--fcs", "2", "--fc-index", "1", "--routing", "auction",
         "--mqtt", "mqtt://127.0.0.1:1/x", "--hours", "0.01"],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    assert split.returncode == 2, split.stderr
    assert "--routing auction needs every FC of the region in one process" in split.stderr
    assert "use --routing nearest there" in split.stderr


@pytest.mark.asyncio
async def test_a_region_routed_by_auction_opens_only_with_its_router() -> None:
    """Some FCs of an auction elsewhere and nothing to tell when the region starts (what
    ``run_region_live`` gives its processes): refused before anything starts."""
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import open_region

    sim = SimConfig.from_mapping({"fcs": 2, "uavs": 1, "routing": "auction"})
    cfg = LiveConfig(sim=sim, hours=0.01, speedup=100.0)
    with pytest.raises(ConfigError, match="--routing auction needs every FC"):
        async with open_region(cfg, fcs=[1]):
            pass


# -- in the loop ----------------------------------------------------------------------------

LOOP = {"fcs": 2, "fc_spacing_m": 3000.0, "uavs": 3, "xi": 0.55, "routing": "auction"}


@pytest.mark.network
@pytest.mark.asyncio
async def test_fleet_run_routes_each_order_by_auction_to_exactly_one_fc(tmp_path) -> None:
    """Two FCs in the loop with ``--routing auction``: each order of the region before the
    horizon is routed when it arrives, to one FC within reach, and is that FC's (in its
    store and its record) and no other's."""
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import open_region, region_metrics
    from fleet_controller.transports.store import OrderStore

    sim = SimConfig.from_mapping({**LOOP, "tau_min": 4.0, "seed": 3})
    hours = 0.75
    cfg = LiveConfig(
        sim=sim, hours=hours, speedup=300.0, store_path=str(tmp_path / "orders.sqlite")
    )
    async with open_region(cfg) as region:
        shared = region.runs[0].clock
        assert all(r.clock is shared for r in region.runs)  # one sim time for the auction
        # every FC opened once every vehicle was ready, one after the other from sim 0
        assert all(r.fc is not None and r.fc._started_s >= 0.0 for r in region.runs)
        await asyncio.wait_for(region.wait(), 60)
    record = region_metrics(region)
    drawn = region_orders(sim)
    n = int(np.count_nonzero(drawn.arrival_s < hours * 3600))
    assert n > 10 and region.orders_routed == n
    assert region.offers >= n
    routed = region.orders
    assert (routed.distance_m[:n] <= sim.distance_max_m).all()
    assert record["config"]["routing"] == "auction"
    assert record["orders"] == n == sum(f["orders"] for f in record["fcs"])
    seen = []
    for j, f in enumerate(record["fcs"]):
        with OrderStore(tmp_path / f"orders-fc{j}.sqlite") as store:
            stored = store.load()
        mine = np.flatnonzero(routed.fc[:n] == j)
        assert f["orders"] == len(stored) == mine.size
        assert sorted(s.order.arrival_s for s in stored) == pytest.approx(
            routed.arrival_s[mine].tolist()
        )
        assert sorted(s.order.distance_m for s in stored) == pytest.approx(
            sorted(routed.distance_m[mine].tolist())
        )
        seen.extend(routed.arrival_s[mine].tolist())
    assert sorted(seen) == pytest.approx(drawn.arrival_s[:n].tolist())  # each order once
    assert record["lost"] == 0 and record["airborne_at_end"] == []


@pytest.mark.network
@pytest.mark.asyncio
async def test_an_auction_in_the_loop_agrees_with_the_fast_simulator() -> None:
    """The twin rule of ``test_live`` for a region routed by auction: the same orders,
    and, pooled over two seeds, ``|run - sim| <= 3 sqrt(run + sim) + 2`` for delivered
    and aborted. (Not ``test_live``'s medians: with about 10 deliveries a run, the
    median of two runs' medians was seen at 9.0 min in the loop against 4.9 in the
    simulator on a loaded machine, and so it is with nearest routing.)"""
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import run_region_live
    from fleet_controller.sim import run_trial

    hours = 2.0
    cfgs = [
        SimConfig.from_mapping({**LOOP, "tau_min": 8.0, "seed": s, "weeks": hours / 168})
        for s in (0, 1)
    ]
    sim_runs = [run_trial(c) for c in cfgs]
    # two regions of 2 FCs in one loop: at 500x with the default 2 s bound a fresh-clone CI
    # lost a vehicle (it disarmed outbound); 0.5 s keeps each hop's latency small
    live_runs = await asyncio.wait_for(
        asyncio.gather(
            *(
                run_region_live(LiveConfig(sim=c, hours=hours, speedup=400.0, max_clock_jump_s=0.5))
                for c in cfgs
            )
        ),
        120,
    )
    for s, r in zip(sim_runs, live_runs, strict=True):
        assert r["orders"] == s["orders"] > 0
        assert r["config"]["routing"] == s["config"]["routing"] == "auction"
    for key in ("delivered", "aborted"):
        a = sum(r[key] for r in sim_runs)
        b = sum(r[key] for r in live_runs)
        assert abs(a - b) <= 3 * math.sqrt(a + b) + 2, (key, a, b)
    assert all(math.isfinite(r["delivery_time_median_min"]) for r in live_runs)
    assert sum(r["lost"] for r in live_runs) == 0


@pytest.mark.network
@pytest.mark.asyncio
async def test_an_auction_over_two_processes_routes_each_order_once(tmp_path) -> None:
    """``--processes 2 --routing auction``: the router in the parent asks each process
    for its FC's offers and hands every order before the horizon to exactly one FC."""
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import run_region_live
    from fleet_controller.transports.store import OrderStore

    sim = SimConfig.from_mapping({**LOOP, "tau_min": 4.0, "seed": 3})
    hours = 0.5
    cfg = LiveConfig(sim=sim, hours=hours, speedup=300.0, store_path=str(tmp_path / "o.sqlite"))
    record = await asyncio.wait_for(run_region_live(cfg, processes=2), 90)
    drawn = region_orders(sim)
    n = int(np.count_nonzero(drawn.arrival_s < hours * 3600))
    assert record["config"]["routing"] == "auction" and n > 5
    assert record["orders"] == n == sum(f["orders"] for f in record["fcs"])
    arrivals = []
    for j, f in enumerate(record["fcs"]):
        with OrderStore(tmp_path / f"o-fc{j}.sqlite") as store:
            stored = [s.order.arrival_s for s in store.load()]
        assert len(stored) == f["orders"]
        arrivals.extend(stored)
    assert sorted(arrivals) == pytest.approx(drawn.arrival_s[:n].tolist())  # each order once
    assert record["lost"] == 0 and record["airborne_at_end"] == []
