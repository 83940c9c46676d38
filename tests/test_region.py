"""Several fulfilment centres: the order draw and routing, the fast simulator, the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from fleet_controller.core.config import SimConfig, fc_grid
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.region import cell_configs, cell_seed, region_orders
from fleet_controller.core.scenario import order_schedule
from fleet_controller.sim import run_trial
from fleet_controller.sim.region import run_region

FLEET = [sys.executable, "-m", "fleet_controller.cli"]


def _without_wall(record: dict) -> dict:
    return {k: v for k, v in record.items() if k != "wall_s"}


@pytest.mark.parametrize("seed", [0, 1, 7])
@pytest.mark.parametrize("where", [(0.0, 0.0), (2500.0, -1200.0)])
def test_one_fc_is_the_papers_trial_record_for_record(seed: int, where) -> None:
    paper = SimConfig(tau_min=20.0, weeks=1.0, seed=seed)
    one = paper.replace(fcs=(where,))
    assert _without_wall(run_trial(one)) == _without_wall(run_trial(paper))
    assert _without_wall(run_region(one).metrics) == _without_wall(run_trial(paper))


def test_fc_grid_is_centred_square_and_row_by_row() -> None:
    assert fc_grid(1, 5000.0) == ((0.0, 0.0),)
    assert fc_grid(4, 6000.0) == (
        (-3000.0, -3000.0),
        (3000.0, -3000.0),
        (-3000.0, 3000.0),
        (3000.0, 3000.0),
    )
    ten = fc_grid(10, 1000.0)
    assert len(set(ten)) == 10 and max(abs(e) for e, _ in ten) == 1500.0
    assert SimConfig.from_mapping({"fcs": 4}).fcs == fc_grid(4, 6000.0)  # spacing: d_max
    assert SimConfig.from_mapping({"fcs": 2, "fc_spacing_m": 500}).fcs == (
        (-250.0, 0.0),
        (250.0, 0.0),
    )


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ({"fcs": 0}, "fcs must be a whole number >= 1, got 0"),
        ({"fcs": []}, r"at least one position, got \[\]"),
        ({"fcs": [[0, 0], [0, 0]]}, "position twice"),
        ({"fcs": [[0, 0, 1]]}, r"\(east_m, north_m\), got \[0, 0, 1\]"),
        ({"fcs": [[0, float("nan")]]}, "fcs position must be a finite number, got nan"),
        ({"fcs": [[0, True]]}, "fcs position must be a finite number, got True"),
        ({"fcs": "0,0"}, "fcs must list"),
        ({"fcs": [[0, 0]], "fc_spacing_m": 10}, "fc_spacing_m needs fcs = N"),
        ({"fcs": 2, "fc_spacing_m": -1}, "fc_spacing_m must be > 0, got -1"),
        ({"routing": "cheapest"}, "routing must be one of .*got 'cheapest'"),
        ({"fcs": 2, "soh": [0.9] * 25}, "each FC draws its own"),
    ],
)
def test_bad_regions_are_refused_naming_the_value(fields, match) -> None:
    with pytest.raises(ConfigError, match=match):
        SimConfig.from_mapping(fields)


def test_orders_go_to_the_nearest_fc_and_keep_their_draw_around_their_own() -> None:
    cfg = SimConfig.from_mapping({"fcs": 4, "weeks": 1.0, "seed": 3, "tau_min": 10.0})
    orders = region_orders(cfg)
    fcs = np.asarray(cfg.fcs)
    dist = np.hypot(orders.east_m[:, None] - fcs[:, 0], orders.north_m[:, None] - fcs[:, 1])
    rows = np.arange(orders.fc.size)
    np.testing.assert_allclose(orders.distance_m, dist.min(axis=1), rtol=1e-9, atol=1e-6)
    assert (dist[rows, orders.fc] <= dist.min(axis=1) + 1e-6).all()
    # Each FC's surroundings place one order per tau on average: 4 x a week / 10 min.
    assert orders.fc.size == pytest.approx(4 * 7 * 24 * 6, rel=0.05)
    assert sorted(set(orders.origin.tolist())) == [0, 1, 2, 3]
    assert sum(orders.placed_counts()) == orders.fc.size
    # The one-FC draw is the region's for the FC an order was drawn around.
    _, d, _, b = order_schedule(cfg.replace(fcs=None, tau_min=2.5))
    own = orders.fc == orders.origin
    assert own.mean() > 0.5
    np.testing.assert_array_equal(orders.distance_m[own], d[own])
    np.testing.assert_array_equal(orders.bearing_deg[own], b[own])
    # A moved order's bearing from its FC points at its position.
    moved = ~own
    j = orders.fc[moved]
    rad = np.radians(orders.bearing_deg[moved])
    np.testing.assert_allclose(
        fcs[j, 0] + orders.distance_m[moved] * np.sin(rad), orders.east_m[moved], atol=1e-6
    )
    for k in range(4):
        arrival = orders.schedule(k)[0]
        assert (np.diff(arrival) >= 0).all()


def test_cells_have_their_own_seeds_and_the_first_keeps_the_trials() -> None:
    cfg = SimConfig.from_mapping({"fcs": 3, "seed": 11})
    seeds = [c.seed for c in cell_configs(cfg)]
    assert seeds[0] == 11 and len(set(seeds)) == 3
    assert all(c.fcs is None for c in cell_configs(cfg))
    assert cell_seed(11, 2) == cell_seed(11, 2) != cell_seed(12, 2)


def test_several_fcs_at_the_matching_load_deliver_at_least_one_fcs_share() -> None:
    """Each FC with 25 UAVs and its own orders every 15 min is the paper's load; 4 of them
    side by side share the orders on their borders and deliver at least as large a
    share as one alone."""
    one = run_trial(SimConfig(tau_min=15.0, weeks=1.0, seed=1))
    region = run_trial(SimConfig.from_mapping({"fcs": 4, "tau_min": 15.0, "weeks": 1.0, "seed": 1}))
    assert region["delivered"] / region["orders"] >= one["delivered"] / one["orders"]
    per = region["fcs"]
    assert [f["fc"] for f in per] == [0, 1, 2, 3]
    for key in ("orders", "delivered", "aborted", "lost", "pending"):
        assert sum(f[key] for f in per) == region[key]
    assert sum(f["placed_here"] for f in per) == region["orders"]
    assert len(region["uavs"]) == 100 and {u["fc"] for u in region["uavs"]} == {0, 1, 2, 3}
    assert [u["uav_id"] for u in region["uavs"]] == list(range(100))
    assert region["config"]["fcs"] == [list(p) for p in fc_grid(4, 6000.0)]
    # The region's median is over every delivery, so it lies within the FCs' medians.
    medians = [f["delivery_time_median_min"] for f in per]
    assert min(medians) <= region["delivery_time_median_min"] <= max(medians)
    assert math.isfinite(region["delivery_time_mean_min"])


def test_fleet_sim_fcs_json_and_table() -> None:
    args = ["sim", "--fcs", "3", "--uavs", "5", "--tau", "30", "--weeks", "0.2", "--seed", "2"]
    out = subprocess.run([*FLEET, *args, "--json"], capture_output=True, text=True, check=True)
    record = json.loads(out.stdout)
    assert len(record["fcs"]) == 3 and record["config"]["routing"] == "nearest"
    table = subprocess.run([*FLEET, *args], capture_output=True, text=True, check=True).stdout
    assert "3 FCs x 5 UAVs" in table and "3 FCs, routing nearest" in table
    bad = subprocess.run(
        [*FLEET, *args, "--events", "x.jsonl"], capture_output=True, text=True, check=False
    )
    assert bad.returncode == 2 and "--events and --export-policies take one FC" in bad.stderr


def test_a_toml_file_lists_fc_positions(tmp_path) -> None:
    f = tmp_path / "two.toml"
    f.write_text('fcs = [[0, 0], [4000, 1500]]\nrouting = "nearest"\nuavs = 4\n')
    cfg = SimConfig.from_toml(f)
    assert cfg.fcs == ((0.0, 0.0), (4000.0, 1500.0)) and cfg.n_fcs == 2
    assert SimConfig.from_toml(f, overrides={"fcs": 3}).n_fcs == 3


@pytest.mark.network
@pytest.mark.asyncio
async def test_fleet_run_with_two_fcs_flies_each_fleet_from_its_own_fc(
    tmp_path, monkeypatch
) -> None:
    """Two FCs in the loop: each its own emulated fleet homed at its position, its own
    routed orders, all on one clock; the record merges them. A process that falls behind
    is told of the cores it leaves idle."""
    import os

    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    from energy.geo import offset_latlon
    from fleet_controller.runtime.clock import ClockView
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import open_region, region_metrics

    sim = SimConfig.from_mapping({"fcs": [[-2000, 0], [2000, 500]], "uavs": 2, "tau_min": 8.0})
    home = (47.397742, 8.545594, 488.0)
    cfg = LiveConfig(
        sim=sim,
        hours=0.3,
        speedup=100.0,
        home=home,
        tlog=str(tmp_path / "d.tlog"),
        store_path=str(tmp_path / "orders.sqlite"),
    )
    async with open_region(cfg) as region:
        assert len(region.runs) == 2
        assert "or --processes 2 (the FCs on 2 cores)" in region.clock.remedy
        for run, (east, north) in zip(region.runs, sim.fcs, strict=True):
            lat, lon = offset_latlon(home[0], home[1], north_m=north, east_m=east)
            for s in run.agents:
                assert s.vehicle.home[:2] == pytest.approx((lat, lon), abs=1e-6)
            assert isinstance(run.clock, ClockView) and run.clock.base is region.clock
        await region.wait()
    record = region_metrics(region)
    horizon = min(r.end_sim_s for r in region.runs)
    for j, f in enumerate(record["fcs"]):
        arrivals = region.orders.schedule(j)[0]
        assert f["orders"] == int(np.count_nonzero(arrivals < region.runs[j].end_sim_s))
        assert f["uavs"] == 2
    assert horizon > 0.29 * 3600
    assert record["orders"] == sum(f["orders"] for f in record["fcs"]) > 0
    assert record["lost"] == 0 and record["airborne_at_end"] == []
    assert (tmp_path / "d-fc0.tlog").stat().st_size > 0
    assert (tmp_path / "d-fc1.tlog").stat().st_size > 0
    from fleet_controller.transports.store import OrderStore

    for j, f in enumerate(record["fcs"]):  # one store per FC, with that FC's orders only
        with OrderStore(tmp_path / f"orders-fc{j}.sqlite") as store:
            stored = store.load()
        arrivals = region.orders.schedule(j)[0]
        assert len(stored) == f["orders"]
        assert sorted(s.order.arrival_s for s in stored) == pytest.approx(
            sorted(arrivals[arrivals < region.runs[j].end_sim_s])
        )
        assert sum(s.status == "delivered" for s in stored) == f["delivered"]


@pytest.mark.parametrize("shortcuts", [False, True], ids=["plain", "large-fleet"])
@pytest.mark.parametrize("strategy", ["least-confident", "reservation", "oracle"])
def test_feeding_orders_one_by_one_replays_the_trial_exactly(
    strategy: str, shortcuts: bool, monkeypatch
) -> None:
    """The auction's driver feeds each FC its orders as they arrive, asking for an offer
    first; fed the paper's own orders, a cell gives the paper's record (also with a large
    fleet's lists of earliest starts and screened auctions, forced here)."""
    from fleet_controller.sim import Simulation, engine

    if shortcuts:
        monkeypatch.setattr(engine, "_list_length", lambda uavs: 3)
        monkeypatch.setattr(engine, "_SCREEN_FROM", 1)
    cfg = SimConfig(tau_min=20.0, seed=4, weeks=0.5, strategy=strategy)
    t, d, m, b = order_schedule(cfg)
    sim = Simulation(cfg, schedule=tuple(x[:0] for x in (t, d, m, b)))
    for k in range(t.size):
        offer, windows = sim.offer(float(t[k]), float(d[k]), float(m[k]))
        assert offer >= t[k]
        sim.feed(float(t[k]), float(d[k]), float(m[k]), float(b[k]), windows=windows)
    fed = sim.finish().metrics
    assert _without_wall(fed) == _without_wall(Simulation(cfg).run().metrics)
    with pytest.raises(ValueError, match="arrives before sim time"):
        sim.feed(1.0, 2000.0, 1.0, 0.0)


@pytest.mark.parametrize("preset", ["paper", "authors"])
@pytest.mark.parametrize("strategy", ["least-confident", "reservation", "threshold-60", "oracle"])
def test_the_fleet_wide_windows_are_each_uavs_own(preset: str, strategy: str) -> None:
    """order_windows computes every waiting UAV's window at once; the per-UAV path (used
    for policies that are not linear) gives the same values, with SoC rounding too."""
    from fleet_controller.sim import Simulation

    cfg = SimConfig.from_mapping(
        {"tau_min": 15.0, "seed": 2, "weeks": 0.2, "strategy": strategy}, preset=preset
    )
    sim = Simulation(cfg)
    compared = 0
    for stop in np.linspace(0.01, 0.19, 10):
        sim.advance(stop * 7 * 24 * 3600)
        compared += len(sim._wait)  # the UAVs charging at the FC now
        for d, m in ((1200.0, 0.6), (4000.0, 2.5), (5900.0, 4.9)):
            for any_bid in (True, False):
                fast = sim.order_windows(sim._now, d, m, any_bid=any_bid)
                linear, sim._all_linear = sim._all_linear, False
                slow = sim.order_windows(sim._now, d, m, any_bid=any_bid)
                sim._all_linear = linear
                np.testing.assert_array_equal(fast[0], slow[0])
                np.testing.assert_array_equal(fast[1], slow[1])
    assert compared >= 10


def test_an_order_fed_at_a_bad_time_is_refused_and_changes_nothing() -> None:
    from fleet_controller.sim import Simulation

    cfg = SimConfig(tau_min=20.0, seed=1, weeks=0.1)
    sim = Simulation(cfg, schedule=tuple(np.empty(0) for _ in range(4)))
    sim.feed(100.0, 2000.0, 1.0, 0.0)
    for bad, match in (
        (float("nan"), "finite time in s, got nan"),
        (float("inf"), "finite time in s, got inf"),
        (50.0, "arrives before sim time 100.0 s"),
    ):
        with pytest.raises(ValueError, match=match):
            sim.feed(bad, 2000.0, 1.0, 0.0)
        with pytest.raises(ValueError, match=match):
            sim.offer(bad, 2000.0, 1.0)
    assert sim._now == 100.0  # nothing was played by the refused orders
    sim.feed(200.0, 2500.0, 1.5, 90.0)
    assert sim.finish().metrics["orders"] == 2


def test_an_auction_routes_every_order_within_reach() -> None:
    """Each order goes to an FC within ``distance_max_m``; it leaves its nearest FC only
    for one whose offer is earlier."""
    from fleet_controller.core.region import cell_configs
    from fleet_controller.sim.region import _auction

    cfg = SimConfig.from_mapping(
        {"fcs": 4, "uavs": 8, "tau_min": 10.0, "weeks": 0.3, "seed": 6, "routing": "auction"}
    )
    nearest = region_orders(cfg)
    routed, results = _auction(cfg, nearest, cell_configs(cfg), {})
    assert routed.fc.size == nearest.fc.size
    assert (routed.distance_m <= cfg.distance_max_m).all()
    moved = routed.fc != nearest.fc
    assert 0 < moved.mean() < 0.5  # most orders stay with their nearest FC
    for k in np.flatnonzero(moved)[:20]:
        dist = routed.distances_from_fcs(int(k))
        assert dist[routed.fc[k]] <= cfg.distance_max_m
        assert dist[routed.fc[k]] >= dist[nearest.fc[k]]  # it went further, for time
    assert [r.metrics["orders"] for r in results] == np.bincount(routed.fc, minlength=4).tolist()


@pytest.mark.parametrize("strategy", ["least-confident", "reservation"])
def test_an_auction_that_skips_fcs_that_cannot_win_routes_as_one_that_asks_all(
    strategy: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The FCs are asked in the order of a lower bound of their offers, and no more once
    none can win: every order goes where asking every FC within reach sends it."""
    from fleet_controller.core.region import cell_configs
    from fleet_controller.sim.engine import Simulation
    from fleet_controller.sim.region import _auction

    cfg = SimConfig.from_mapping(
        {"fcs": 9, "fc_spacing_m": 3000.0, "uavs": 6, "tau_min": 8.0, "weeks": 0.4,
         "seed": 2, "routing": "auction", "strategy": strategy}
    )  # fmt: skip
    asked = []
    offer = Simulation.offer

    def counted(self: Simulation, *a: object) -> object:
        asked.append(1)
        return offer(self, *a)  # type: ignore[arg-type]

    monkeypatch.setattr(Simulation, "offer", counted)
    routed, results = _auction(cfg, region_orders(cfg), cell_configs(cfg), {})
    pruned = len(asked)
    monkeypatch.setattr(Simulation, "offer_bound", lambda self, t, d: -math.inf)
    asked.clear()
    every, results_every = _auction(cfg, region_orders(cfg), cell_configs(cfg), {})
    assert pruned < len(asked)  # some FCs were not asked
    np.testing.assert_array_equal(routed.fc, every.fc)
    for r, e in zip(results, results_every, strict=True):
        assert _without_wall(r.metrics) == _without_wall(e.metrics)


def test_an_auction_is_deterministic_and_one_fc_is_the_paper() -> None:
    paper = SimConfig(tau_min=20.0, weeks=0.5, seed=3)
    one = paper.replace(fcs=((0.0, 0.0),), routing="auction")
    assert _without_wall(run_trial(one)) == _without_wall(run_trial(paper))
    cfg = SimConfig.from_mapping(
        {"fcs": 4, "uavs": 10, "tau_min": 20.0, "weeks": 0.5, "seed": 3, "routing": "auction"}
    )
    a, b = run_trial(cfg), run_trial(cfg)
    assert _without_wall(a) == _without_wall(b)  # deterministic
    nearest = run_trial(cfg.replace(routing="nearest"))
    assert a["orders"] == nearest["orders"]
    assert [f["orders"] for f in a["fcs"]] != [f["orders"] for f in nearest["fcs"]]
    for key in ("orders", "delivered", "aborted", "pending"):
        assert sum(f[key] for f in a["fcs"]) == a[key]
    from fleet_controller.sim.region import run_region

    result = run_region(cfg)
    assert len(result.policies) == 40 and result.auctions > 0


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--web", "127.0.0.1:0", "--processes", "2"], "--web with --processes 2"),
        (["--base-port", "FREE"], "--base-port takes one FC"),
    ],
)
def test_fleet_run_refuses_what_several_fcs_cannot_do_yet(extra, match) -> None:
    from fleet_controller.runtime.live import free_udp_base_port

    extra = [str(free_udp_base_port(1)) if x == "FREE" else x for x in extra]
    out = subprocess.run(
        [*FLEET, "run", "--fcs", "2", "--vehicles", "2", "--hours", "0.01", *extra],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 2 and match in out.stderr, out.stderr


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_region_in_two_processes_gives_one_record() -> None:
    """``processes=2``: each FC with its fleet in its own process, on one clock; the
    parent merges what each did into the region's record."""
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import run_region_live

    sim = SimConfig.from_mapping({"fcs": 2, "uavs": 2, "tau_min": 8.0, "seed": 5})
    cfg = LiveConfig(sim=sim, hours=0.3, speedup=100.0)
    record = await run_region_live(cfg, processes=2)
    orders = region_orders(cfg.sim)
    assert [f["fc"] for f in record["fcs"]] == [0, 1]
    for j, f in enumerate(record["fcs"]):
        arrivals = orders.schedule(j)[0]  # every order before the horizon, none after
        assert f["orders"] == int(np.count_nonzero(arrivals < 0.3 * 3600))
        assert f["uavs"] == 2
    assert record["orders"] == sum(f["orders"] for f in record["fcs"])
    assert len(record["uavs"]) == 4 and record["airborne_at_end"] == []
    assert record["stopped_early"] is False
    with pytest.raises(ConfigError, match="processes must be a whole number >= 1, got 0"):
        await run_region_live(cfg, processes=0)


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_region_whose_processes_fail_says_why() -> None:
    """Every worker refuses the run (one FC's option with several): the parent raises
    with each worker's reason instead of waiting or returning half a record."""
    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import run_region_live

    sim = SimConfig.from_mapping({"fcs": 2, "uavs": 1, "tau_min": 8.0, "seed": 5})
    from fleet_controller.runtime.live import free_udp_base_port

    # refused before anything binds; a free port all the same
    cfg = LiveConfig(sim=sim, hours=0.1, speedup=100.0, base_port=free_udp_base_port(1))
    with pytest.raises(RuntimeError, match=r"2 of 2 FCs did not finish: .*--base-port"):
        await run_region_live(cfg, processes=2)


@pytest.mark.network
def test_fleet_run_with_one_fc_is_the_papers_run() -> None:
    out = subprocess.run(
        [*FLEET, "run", "--fcs", "1", "--vehicles", "2", "--hours", "0.01", "--json"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    record = json.loads(out.stdout.strip().splitlines()[-1])
    assert "fcs" not in record and "fcs" not in record["config"], record["config"]
    bad = subprocess.run(
        [*FLEET, "run", "--fcs", "1", "--processes", "2", "--hours", "0.01"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2 and "needs --fcs N with N > 1" in bad.stderr, bad.stderr


def test_a_regions_events_name_the_regions_orders_and_uavs() -> None:
    from fleet_controller.sim.region import run_region

    cfg = SimConfig.from_mapping({"fcs": 3, "uavs": 4, "tau_min": 20.0, "weeks": 0.1, "seed": 8})
    result = run_region(cfg, record_events=True)
    orders = region_orders(cfg)
    placed = [e for e in result.events if e[1] == "order"]
    assert len(placed) == result.metrics["orders"] == orders.fc.size
    for t, _, _, k, *_ in placed:  # each order event at its order's arrival, once
        assert t == orders.arrival_s[k]
    assert sorted(e[3] for e in placed) == list(range(orders.fc.size))
    uavs = {e[2] for e in result.events if e[2] >= 0}
    assert uavs <= set(range(12)) and len(uavs) > 4  # ids across the region
    assert [e[0] for e in result.events] == sorted(e[0] for e in result.events)
