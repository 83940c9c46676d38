"""The record of one run (``fleet run --record``, ``fleet sim --events``) and its plots."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
from contextlib import AsyncExitStack

import pytest

import energy
from fleet_controller.cli import main
from fleet_controller.core.config import SimConfig
from fleet_controller.experiments.run_report import (
    Simplifier,
    load_run_record,
    perpendicular_deviation,
)
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.runtime.live import LiveConfig, run_live
from fleet_controller.sim import Simulation, fleet_soh
from fleet_controller.testing import FakeVehicle
from fleet_controller.ui.recorder import RunRecorder

PNG = b"\x89PNG\r\n\x1a\n"


def test_simplifier_keeps_a_curve_within_its_tolerance() -> None:
    tau = 3000.0
    pts = [(t, 100.0 - 80.0 * math.exp(-t / tau)) for t in range(0, 20000, 5)]
    simp = Simplifier(0.2)
    kept = [q for p in pts for q in simp.add(p)] + simp.flush()
    assert kept[0] == pts[0] and kept[-1] == pts[-1]
    assert len(kept) < len(pts) / 40
    for t, v in pts:  # every sample within about 0.2 % SoC of the kept polyline
        k = max(i for i, (tk, _) in enumerate(kept) if tk <= t)
        if k + 1 < len(kept):
            (t0, v0), (t1, v1) = kept[k], kept[k + 1]
            assert abs(v - (v0 + (v1 - v0) * (t - t0) / (t1 - t0))) <= 0.2 * 1.1
    line = Simplifier(1.0, deviation=perpendicular_deviation)
    out = [q for x in range(1000) for q in line.add((float(x), 2.0 * x))] + line.flush()
    assert out == [(0.0, 0.0), (999.0, 1998.0)]  # a straight line is its two ends


def test_fleet_sim_events_is_a_record_of_the_same_trial(tmp_path, capsys) -> None:
    path = tmp_path / "sim.jsonl"
    argv = ["sim", "--weeks", "0.05", "--uavs", "5", "--seed", "2", "--json"]
    assert main([*argv, "--events", str(path)]) == 0
    m = json.loads(capsys.readouterr().out)
    assert main(argv) == 0  # the record changes nothing in the result
    plain = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in m.items() if k != "wall_s"} == {
        k: v for k, v in plain.items() if k != "wall_s"
    }
    rec = load_run_record(path)
    assert rec.meta["source"] == "fleet sim" and rec.summary is not None
    assert rec.summary["delivered"] == m["delivered"]
    kinds = [e["event"] for e in rec.events]
    assert kinds.count("delivered") == m["delivered"] and kinds.count("aborted") == m["aborted"]
    assert len(rec.orders) == m["orders"]
    soh = m["config"]["soh"]
    cfg = SimConfig.from_mapping({"weeks": 0.05, "uavs": 5, "seed": 2})
    mass = {o["order_id"]: o["mass_kg"] for o in rec.orders}
    for i in range(5):  # in flight the SoC falls at the model's rate for the payload
        mine = [e for e in rec.events if e["uav_id"] == i]
        for a, b in itertools.pairwise(mine):
            if a["event"] == "takeoff" and b["event"] in ("delivered", "aborted"):
                rate = energy.discharge_rate_pct_s(mass[a["order_id"]], soh[i], cfg.energy)
                want = a["soc_percent"] - rate * (b["t_s"] - a["t_s"])
                assert b["soc_percent"] == pytest.approx(want, abs=2e-3)
        series = rec.soc_series(i)
        assert series[0] == (0.0, 100.0)
        assert all(0.0 <= v <= 100.0 for _, v in series)
    # the simulator's own landing SoCs are in the record
    sim = Simulation(cfg, record_events=True).run()
    landed = [round(r[4], 3) for r in sim.events if r[1] == "landed"]
    assert landed == [e["soc_percent"] for e in rec.events if e["event"] == "landed"]


def test_fleet_report_on_records(tmp_path, capsys) -> None:
    events = tmp_path / "sim.jsonl"
    summary = tmp_path / "sim.json"
    assert main(["sim", "--weeks", "0.05", "--uavs", "4", "--json", "--events", str(events)]) == 0
    summary.write_text(capsys.readouterr().out)
    out = tmp_path / "plots"
    assert main(["report", str(events), "--out", str(out), "--format", "png,svg"]) == 0
    assert "4 figure files" in capsys.readouterr().out
    for name in ("soc.png", "soh.png"):
        assert (out / name).read_bytes().startswith(PNG)
    assert (out / "soc.svg").read_text().lstrip().startswith("<?xml")
    # a --json record has per-UAV counts but no time series: SoH plot only, and why
    out2 = tmp_path / "plots2"
    assert main(["report", str(summary), "--out", str(out2), "--format", "png"]) == 0
    text = capsys.readouterr().out
    assert "1 figure files" in text and "skipped soc" in text and "--record" in text
    assert (out2 / "soh.png").exists() and not (out2 / "soc.png").exists()


def test_a_bad_record_is_named(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"type": "meta", "uavs": 1}\n{"type": "event", "event": "teleported"}\n')
    assert main(["report", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.jsonl" in err and "line 2" in err


@pytest.mark.asyncio
async def test_fleet_run_record_from_the_runtime(tmp_path) -> None:
    """RunRecorder on a run with in-memory vehicles: events in order, SoC falling in
    flight and rising on the ground, counts equal to the run's record."""
    sim = SimConfig(uavs=3, tau_min=3.0, xi=0.55)
    clock = ScaledClock(1500.0)
    soh = fleet_soh(sim)
    path = tmp_path / "run.jsonl"
    recorder = RunRecorder(path)
    async with AsyncExitStack() as stack:
        vs = [
            await stack.enter_async_context(
                FakeVehicle(uav_id=i, clock=clock, soh=float(soh[i]), energy=sim.energy)
            )
            for i in range(sim.uavs)
        ]
        cfg = LiveConfig(sim=sim, hours=1.5, speedup=1500.0)
        metrics = await asyncio.wait_for(
            run_live(cfg, vehicles=vs, clock=clock, on_start=recorder.attach), timeout=60
        )
        await recorder.close(metrics)
    rec = load_run_record(path)
    assert rec.meta["source"] == "fleet run" and rec.meta["uavs"] == 3
    assert rec.meta["soh"] == pytest.approx([float(x) for x in soh])
    assert rec.summary is not None and rec.summary["delivered"] == metrics["delivered"]
    assert len(rec.orders) == metrics["orders"]
    for u in metrics["uavs"]:
        mine = [e for e in rec.events if e["uav_id"] == u["uav_id"]]
        kinds = [e["event"] for e in mine]
        assert kinds.count("delivered") == u["delivered"]
        assert kinds.count("aborted") == u["aborted"]
        flights = [e for e in mine if e["event"] in ("takeoff", "delivered", "aborted", "landed")]
        for a, b in itertools.pairwise(flights):
            assert a["t_s"] <= b["t_s"]
            if a["event"] == "takeoff" and b["event"] != "takeoff":
                assert b["soc_percent"] < a["soc_percent"]  # flying drains the battery
        samples = rec.soc.get(u["uav_id"], [])
        assert len(samples) >= 2
    assert metrics["delivered"] > 0
    assert sum(1 for e in rec.events if e["event"] == "takeoff") >= metrics["delivered"]
