"""The fast simulator: identical to the 2-s reference, deterministic, and the paper's results."""

import json

import numpy as np
import pytest

from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.metrics import METRIC_KEYS
from fleet_controller.sim import Simulation, engine, run_trial

DAY = 1 / 7

STRATEGIES = [
    "least-confident",
    "most-confident",
    "random",
    "threshold-60",
    "reservation",
    "oracle",
]


@pytest.mark.parametrize("preset", ["paper", "authors"])
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_event_driven_equals_two_second_reference(strategy: str, preset: str) -> None:
    """Jumping over idle slots gives exactly the event log of visiting every slot."""
    for seed in (0, 1):
        cfg = SimConfig.from_mapping(
            {"strategy": strategy, "seed": seed, "weeks": 0.8 * DAY, "tau_min": 8.0, "uavs": 8},
            preset=preset,
        )
        fast = Simulation(cfg, record_events=True).run()
        slow = Simulation(cfg, skip_idle=False, record_events=True).run()
        assert len(fast.events) > 100
        assert fast.events == slow.events
        fm, sm = dict(fast.metrics), dict(slow.metrics)
        fm.pop("wall_s"), sm.pop("wall_s")
        assert fm == sm


@pytest.mark.parametrize("preset", ["paper", "authors"])
@pytest.mark.parametrize("strategy", ["least-confident", "most-confident", "random", "reservation"])
def test_auctions_bid_as_the_agents_would(strategy: str, preset: str) -> None:
    """An auction that computes the learned policies' bids itself runs exactly as one that
    asks every agent (UavAgent.consider) for a Bid message."""
    cfg = SimConfig.from_mapping(
        {"strategy": strategy, "seed": 3, "weeks": 2 * DAY, "tau_min": 10.0, "uavs": 10},
        preset=preset,
    )
    fast = Simulation(cfg, record_events=True)
    asks = Simulation(cfg, record_events=True)
    asks._score_terms = lambda i: None  # type: ignore[method-assign]
    fr, ar = fast.run(), asks.run()
    assert sum(e[1] == "award" for e in fr.events) > 50
    assert fr.events == ar.events
    assert fr.policies == ar.policies
    fm, am = dict(fr.metrics), dict(ar.metrics)
    fm.pop("wall_s"), am.pop("wall_s")
    assert fm == am


def test_reference_agrees_under_a_growing_backlog() -> None:
    """High load: long queues, whole cycles without bids, UAVs charging for hours."""
    cfg = SimConfig(strategy="least-confident", seed=5, weeks=1.5 * DAY, tau_min=3.0, uavs=10)
    fast = Simulation(cfg, record_events=True).run()
    slow = Simulation(cfg, skip_idle=False, record_events=True).run()
    assert fast.metrics["pending"] > 100
    assert fast.events == slow.events


def test_same_seed_same_run_other_seed_other_run() -> None:
    cfg = SimConfig(weeks=DAY * 2, seed=11)
    a, b = run_trial(cfg), run_trial(cfg)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b
    c = run_trial(cfg.replace(seed=12))
    assert c["config"]["soh"] != a["config"]["soh"]


def test_streams_are_independent_of_strategy_and_horizon() -> None:
    """SoH draws do not depend on the strategy; orders of a short run prefix a long one."""
    a = Simulation(SimConfig(weeks=DAY, strategy="threshold-80", seed=3))
    b = Simulation(SimConfig(weeks=3 * DAY, strategy="random", seed=3))
    np.testing.assert_array_equal(a.soh, b.soh)
    n = a._n_orders
    np.testing.assert_array_equal(a._arrival, b._arrival[:n])
    np.testing.assert_array_equal(a._dist, b._dist[:n])
    np.testing.assert_array_equal(a._mass, b._mass[:n])
    np.testing.assert_array_equal(a._bearing, b._bearing[:n])  # where a live run flies


def test_metrics_record_and_conservation() -> None:
    m = run_trial(SimConfig(weeks=2 * DAY, seed=2))
    assert set(METRIC_KEYS) <= set(m)
    assert m["orders"] == m["delivered"] + m["pending"]
    assert len(m["config"]["soh"]) == 25
    assert len(m["backlog_age_h_by_week"]) == 1 and len(m["decision_accuracy_by_week"]) == 1
    assert m["sim_hours"] == pytest.approx(48)
    assert m["lost"] == 0


def test_first_order_arrives_at_zero_and_distances_follow_the_setting() -> None:
    paper = Simulation(SimConfig(weeks=4.0, seed=0))
    authors = Simulation(SimConfig.from_mapping({"weeks": 4.0, "seed": 0}, preset="authors"))
    assert paper._arrival[0] == 0.0
    assert paper._dist.mean() == pytest.approx(3500, rel=0.02)
    assert authors._dist.mean() == pytest.approx(4095, rel=0.02)
    gaps = np.diff(paper._arrival)
    assert gaps.mean() == pytest.approx(1200, rel=0.03)


def test_low_xi_loses_uavs_and_replaces_their_parcels() -> None:
    m = run_trial(SimConfig(weeks=3 * DAY, xi=0.3, seed=1))
    assert m["lost"] > 0
    assert m["orders"] == m["delivered"] + m["pending"]


def _median(values: list[float]) -> float:
    return float(np.median(values))


@pytest.mark.slow
def test_reproduces_the_papers_findings() -> None:
    """Sec. 5.1 and 5.3 at tau = 20 min, 8 weeks, 25 UAVs, over 3 seeds."""
    runs = {
        s: [run_trial(SimConfig(strategy=s, tau_min=20.0, seed=k)) for k in range(3)]
        for s in ("least-confident", "most-confident", "threshold-80")
    }
    lc, mc, th = runs["least-confident"], runs["most-confident"], runs["threshold-80"]
    assert 3240 <= _median([r["delivered"] for r in lc]) <= 3960  # paper ~3600
    assert _median([r["delivery_time_median_min"] for r in lc]) < 40  # paper ~17
    assert sum(r["lost"] for r in lc + mc + th) == 0
    assert _median([r["delivered"] for r in th]) < _median([r["delivered"] for r in lc]) - 400
    assert _median([r["delivery_time_median_min"] for r in th]) > 1000  # paper > 6500
    for a, b in zip(lc, mc, strict=True):
        assert b["delivered"] < a["delivered"]


@pytest.mark.slow
def test_decision_accuracy_at_tau_15() -> None:
    """Sec. 5.2: least confident reaches ~0.97 by week 8, above most confident."""
    acc = {
        s: [
            run_trial(SimConfig(strategy=s, tau_min=15.0, seed=k))["decision_accuracy_by_week"]
            for k in range(3)
        ]
        for s in ("least-confident", "most-confident")
    }
    lc8 = _median([a[-1] for a in acc["least-confident"]])
    mc8 = _median([a[-1] for a in acc["most-confident"]])
    assert lc8 >= 0.95
    assert lc8 > mc8
    assert _median([a[0] for a in acc["least-confident"]]) < lc8  # it learns


def test_export_policies_and_start_from_them(tmp_path) -> None:
    """Sec. 5.4 set-up: train, export, continue with the same fleet and its policies."""
    first = Simulation(SimConfig(weeks=DAY, seed=4)).run()
    path = tmp_path / "fleet.json"
    first.fleet_policies().save(path)
    second = Simulation(SimConfig(weeks=DAY, seed=8, policies=str(path)))
    np.testing.assert_array_equal(second.soh, first.metrics["config"]["soh"])
    for agent, state in zip(second.agents, first.policies, strict=True):
        assert agent.policy.get_state() == state
    assert second.run().metrics["decision_accuracy_by_week"][0] > 0.5
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(ValueError, match="not a fleet-policy file"):
        Simulation(SimConfig(weeks=DAY, policies=str(bad)))
    with pytest.raises(ValueError, match="has 25 UAVs, uavs=3"):
        Simulation(SimConfig(weeks=DAY, uavs=3, policies=str(path)))
    data = json.loads(path.read_text())
    for soh, why in ((1.7, "<= 1"), (float("nan"), "finite"), ("0.7", "number"), (0, "> 0")):
        data["uavs"][3]["soh"] = soh
        bad.write_text(json.dumps(data))  # NaN as JSON's NaN, which Python reads
        with pytest.raises(ConfigError, match=rf"uavs\[3\]\.soh.*{why}"):
            Simulation(SimConfig(weeks=DAY, policies=str(bad)))
    data["uavs"][3] = 0.7
    bad.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"uavs\[3\] must be an object"):
        Simulation(SimConfig(weeks=DAY, policies=str(bad)))


@pytest.mark.parametrize("lists", [0, 3], ids=["min", "lists"])
@pytest.mark.parametrize(
    ("strategy", "preset"),
    [("least-confident", "paper"), ("most-confident", "authors"), ("threshold-60", "paper"),
     ("reservation", "paper"), ("oracle", "authors")],
)  # fmt: skip
def test_the_slot_search_index_follows_the_queue_and_the_waiting_uavs(
    strategy, preset, lists, monkeypatch
) -> None:
    """The queue in queue order and each order's earliest start over the waiting UAVs, as
    the slot search reads them, stay what they are by definition at every step; so do the
    lists of the earliest starts a large fleet keeps (here forced on a small one)."""
    monkeypatch.setattr(engine, "_list_length", lambda uavs: lists)
    cfg = SimConfig.from_mapping(
        {"strategy": strategy, "seed": 3, "weeks": 0.5, "tau_min": 15.0, "uavs": 25},
        preset=preset,
    )
    sim = Simulation(cfg)
    made = 0
    checked = 0
    closers: set[int] = set()

    def ea(i: int, oid: int) -> float:  # the start of a window that stays open, by definition
        return sim._ta[i, oid] if sim._tb[i, oid] == np.inf else np.inf

    for stop in np.linspace(0.01, 0.5, 40) * 7 * 24 * 3600:
        sim.advance(stop)
        ids = sim.fc.queue.ids()
        n = len(ids)
        assert sim._qids[:n].tolist() == ids
        general = [i for i in sim._wait if i not in sim._uniform]
        assert sim._n_general == len(general)
        assert sorted(sim._uniform) == [i for i in sim._wait if i in sim._uniform]
        for q, oid in enumerate(ids):
            want = min((ea(i, oid) for i in general), default=np.inf)
            assert sim._qa[q] == want
            listed = sim._kc[oid] if lists else -1
            if listed >= 0:  # the `listed` earliest starts, in order, and who they are
                made += 1
                starts = sorted(ea(i, oid) for i in general)
                kv, ki = sim._kv[:, oid], sim._ki[:, oid]
                assert kv[:listed].tolist() == starts[:listed]
                assert [ea(i, oid) for i in ki[:listed]] == starts[:listed]
                assert set(ki[:listed].tolist()) <= set(general)
                others = [ea(i, oid) for i in general if i not in ki[:listed]]
                if listed:
                    assert all(v >= kv[listed - 1] for v in others)
                if sim._kall[oid]:
                    assert all(v == np.inf for v in others)
                assert listed or sim._kall[oid]
            # windows open now that close later: every one is seen through _closers
            ends = [sim._tb[i, oid] for i in general if sim._ta[i, oid] == -np.inf]
            want = max((e for e in ends if np.isfinite(e)), default=-np.inf)
            assert max((sim._eb[i, oid] for i in sim._closers), default=-np.inf) == want
            assert sim._qb[q] == want
        assert sim._closers <= set(general)
        closers |= sim._closers
        checked += n
    assert checked > 100
    assert closers or strategy != "most-confident"
    assert made > 100 or not lists or strategy == "threshold-60"


def _events(cfg: SimConfig) -> tuple[list, list]:
    r = Simulation(cfg, record_events=True).run()
    return r.events, r.policies


@pytest.mark.parametrize("preset", ["paper", "authors"])
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_large_fleet_shortcuts_change_nothing(strategy: str, preset: str, monkeypatch) -> None:
    """Lists of each order's earliest starts and auctions screened as vectors (what a large
    fleet uses, forced here on a small one) give exactly the plain event log, and so does
    screening with a vector exp that is off by far more than a last bit."""
    cfg = SimConfig.from_mapping(
        {"strategy": strategy, "seed": 1, "weeks": 0.3, "tau_min": 6.0, "uavs": 12},
        preset=preset,
    )
    monkeypatch.setattr(engine, "_list_length", lambda uavs: 0)
    monkeypatch.setattr(engine, "_SCREEN_FROM", 10**9)
    plain = _events(cfg)
    assert sum(e[1] == "award" for e in plain[0]) > 100
    monkeypatch.setattr(engine, "_list_length", lambda uavs: 2)
    monkeypatch.setattr(engine, "_SCREEN_FROM", 1)
    assert _events(cfg) == plain
    flip = iter(np.random.default_rng(0).choice([-1.0, 1.0], 10**7) * 1e-12)
    monkeypatch.setattr(engine, "_vexp", lambda x: np.exp(x) * (1.0 + next(flip)))
    assert _events(cfg) == plain


def test_a_large_fleet_takes_the_shortcuts_and_the_same_decisions(monkeypatch) -> None:
    """300 UAVs under a backlog use both shortcuts by default, with the plain results."""
    cfg = SimConfig(strategy="least-confident", seed=2, weeks=0.04, tau_min=0.5, uavs=300)
    sim = Simulation(cfg, record_events=True)
    assert sim._K > 0 and engine._SCREEN_FROM < 300
    fast = sim.run()
    assert fast.metrics["pending"] > 50
    monkeypatch.setattr(engine, "_list_length", lambda uavs: 0)
    monkeypatch.setattr(engine, "_SCREEN_FROM", 10**9)
    assert _events(cfg) == (fast.events, fast.policies)
