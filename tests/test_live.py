"""``fleet run`` end to end: embedded emulator over real UDP MAVLink, tlog, twin agreement.

Twin agreement (DESIGN.md): the same configuration and seeds run with ``fleet sim`` and
``fleet run`` must give statistically the same deliveries, aborts and delivery times. The
test below pools a few seeds on a short horizon and requires, for delivered and aborted
counts, ``|run - sim| <= 3 sqrt(run + sim) + 2`` (a Poisson-type 3-sigma bound on the
difference of two counts), and median delivery times within 35 % of each other.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import statistics
import subprocess
import sys
import time

import pytest

from fleet_controller.core.config import SimConfig
from fleet_controller.core.metrics import METRIC_KEYS
from fleet_controller.core.vehicle import FLIGHT_RATES_HZ
from fleet_controller.runtime.live import LiveConfig, run_live
from fleet_controller.sim import run_trial

pytestmark = pytest.mark.network

FLEET = [sys.executable, "-m", "fleet_controller.cli"]


def test_fleet_run_json_tlog_and_inspect(tmp_path) -> None:
    tlog = tmp_path / "run.tlog"
    out = subprocess.run(
        [
            *FLEET,
            "run",
            "--vehicles",
            "4",
            "--hours",
            "2",
            "--speedup",
            "600",  # a paced clock: a slow or loaded machine makes it longer, not lossy
            "--tau",
            "6",
            "--json",
            "--tlog",
            str(tlog),
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    m = json.loads(out.stdout)
    assert set(METRIC_KEYS) <= set(m)
    assert m["delivered"] > 0 and m["lost"] == 0 and m["airborne_at_end"] == []
    assert m["orders"] == m["delivered"] + m["pending"]
    sim = json.loads(
        subprocess.run(
            [*FLEET, "sim", "--weeks", "0.01", "--json"], capture_output=True, text=True, check=True
        ).stdout
    )
    assert set(sim) - {"decision_accuracy_by_week"} <= set(m)
    info = subprocess.run(
        [*FLEET, "inspect", str(tlog), "--json"], capture_output=True, text=True, timeout=60
    )
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert len(summary["systems"]) >= 4
    kinds = set().union(*(set(s) for s in summary["systems"].values()))
    assert {"HEARTBEAT", "BATTERY_STATUS", "COMMAND_LONG", "COMMAND_ACK"} <= kinds


def test_ctrl_c_stops_cleanly_and_prints_the_summary() -> None:
    """The ArduPilot personality (GUIDED before arming and take-off), stopped by Ctrl-C."""
    p = subprocess.Popen(
        [
            *FLEET,
            "run",
            "--vehicles",
            "3",
            "--hours",
            "100",
            "--speedup",
            "300",
            "--tau",
            "3",
            "--autopilot",
            "ardupilot",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        time.sleep(8.0)  # running, some vehicles in the air
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 130, err[-2000:]
    assert "delivered" in out and "stopped early" in out
    assert "STILL IN THE AIR" not in out
    assert "Traceback" not in err


@pytest.mark.asyncio
async def test_twin_agreement_with_the_fast_simulator() -> None:
    """Same seeds and configuration in both modes: statistically the same outcome."""
    seeds = (0, 1)
    cfgs = [SimConfig(uavs=6, tau_min=5.0, seed=s, xi=0.55, weeks=3.0 / 168) for s in seeds]
    sim_runs = [run_trial(cfg) for cfg in cfgs]
    # both live runs side by side; each on a paced clock, which holds back while the loop is
    # behind (unpaced, at 300-500x on a loaded machine, the medians drifted: 6.2 against
    # 11.4-20.9 min; paced at 400x beside two busy processes: 6.2 against 7.2)
    live_runs = await asyncio.wait_for(
        asyncio.gather(*(run_live(LiveConfig(sim=c, hours=3.0, speedup=400)) for c in cfgs)), 240
    )
    assert all(r["clock_held_s"] >= 0.0 for r in live_runs)
    for key in ("delivered", "aborted"):
        a = sum(r[key] for r in sim_runs)
        b = sum(r[key] for r in live_runs)
        assert abs(a - b) <= 3 * math.sqrt(a + b) + 2, (key, a, b)
    med_sim = statistics.median(r["delivery_time_median_min"] for r in sim_runs)
    med_live = statistics.median(r["delivery_time_median_min"] for r in live_runs)
    assert abs(med_live - med_sim) <= 0.35 * max(med_sim, med_live) + 1.0, (med_sim, med_live)
    assert sum(r["lost"] for r in live_runs) == 0


def test_examples_paper_toml_is_read_by_run(tmp_path) -> None:
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(here, "examples", "paper.toml")) as f:
        paper = f.read()
    small = paper.replace("uavs = 25", "uavs = 2").replace("tau_min = 20.0", "tau_min = 3.0")
    assert small.count("uavs = 2 ") == 1 and "tau_min = 3.0" in small
    toml = tmp_path / "small.toml"
    toml.write_text(small)
    bad = subprocess.run(
        [*FLEET, "run", "--config", os.path.join(here, "examples", "paper.toml"), "--hours", "-1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "hours" in bad.stderr
    out = subprocess.run(
        [*FLEET, "run", "--config", str(toml), "--hours", "0.05", "--speedup", "100", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    conf = json.loads(out.stdout)["config"]
    # values only the TOML sets (the flags' defaults differ), and the rest of Table 1 with them
    assert (conf["uavs"], conf["tau_min"]) == (2, 3.0)
    assert (conf["distance_min_m"], conf["distance_max_m"]) == (1000.0, 6000.0)
    assert len(conf["soh"]) == 2


@pytest.mark.asyncio
async def test_home_places_the_fc_and_the_emulated_vehicles() -> None:
    from fleet_controller.core.errors import ConfigError
    from fleet_controller.runtime.fleet import open_fleet

    sim = SimConfig(uavs=2, tau_min=30.0, seed=1)
    cfg = LiveConfig(sim=sim, hours=0.01, speedup=50.0, home=(47.397742, 8.545594, 488.0))
    async with open_fleet(cfg) as run:
        for s in run.agents:
            lat, lon, alt = s.vehicle.home
            assert (round(lat, 5), round(lon, 5), round(alt)) == (47.39774, 8.54559, 488)
    with pytest.raises(ConfigError, match="--connect"):
        LiveConfig(sim=sim, home=(47.0, 8.0), connect=("udpin:127.0.0.1:1",))
    with pytest.raises(ConfigError, match="home"):
        LiveConfig(sim=sim, home=(95.0, 8.0))


@pytest.mark.asyncio
async def test_the_embedded_emulator_and_the_controller_run_on_one_clock() -> None:
    """The vehicles boot on the run's clock; the controller reads it from the instant
    they were ready, so vehicle time minus controller time is that instant, always."""
    from fleet_controller.runtime.clock import ClockView
    from fleet_controller.runtime.fleet import open_fleet

    cfg = LiveConfig(sim=SimConfig(uavs=2, tau_min=30.0, seed=1), hours=0.05, speedup=100.0)
    async with open_fleet(cfg) as run:
        assert isinstance(run.clock, ClockView) and run.emulator is not None
        assert run.clock.epoch_s > 0  # the vehicles booted on it before the FC started
        gaps = []
        for _ in range(3):
            gaps.append(run.emulator.sim_time_s() - run.clock.now())
            await asyncio.sleep(0.1)
        assert gaps == pytest.approx([run.clock.epoch_s] * 3, abs=0.05)
        run.clock.shift(30.0)  # one clock: moving it moves the vehicles' time too
        assert run.emulator.sim_time_s() - run.clock.now() == pytest.approx(
            run.clock.epoch_s, abs=0.05
        )


@pytest.mark.asyncio
async def test_geojson_export_of_a_run(tmp_path) -> None:
    from fleet_controller.core.geo import ground_distance_m
    from fleet_controller.ui.geojson import GeoJsonExport

    sim = SimConfig(uavs=2, tau_min=3.0, seed=2, distance_min_m=500.0, distance_max_m=1500.0)
    out = tmp_path / "run.geojson"
    export = GeoJsonExport(out)
    try:
        m = await asyncio.wait_for(
            run_live(LiveConfig(sim=sim, hours=0.5, speedup=200.0), on_start=export.attach), 120
        )
    finally:
        await export.close()
    g = json.loads(out.read_text())
    assert g["type"] == "FeatureCollection"
    kinds: dict[str, list] = {}
    for f in g["features"]:
        kinds.setdefault(f["properties"]["kind"], []).append(f)
    (fc,) = kinds["fc"]
    lon0, lat0 = fc["geometry"]["coordinates"]
    customers = kinds["customer"]
    assert len(customers) == m["orders"]
    delivered = [c for c in customers if c["properties"]["status"] == "delivered"]
    assert len(delivered) == m["delivered"] > 0
    for c in customers:  # at the order's distance from the FC
        lon, lat = c["geometry"]["coordinates"]
        d = ground_distance_m(lat0, lon0, lat, lon)
        assert 500.0 - 1.0 <= d <= 1500.0 + 1.0
    tracks = kinds["track"]
    assert tracks and all(f["geometry"]["type"] == "LineString" for f in tracks)
    for c in delivered:  # each delivered customer was visited by its UAV's track
        lon, lat = c["geometry"]["coordinates"]
        (t,) = [f for f in tracks if f["properties"]["uav_id"] == c["properties"]["uav_id"]]
        near = min(ground_distance_m(lat, lon, y, x) for x, y in t["geometry"]["coordinates"])
        # a mission turns at the customer without stopping: the track's samples (20 Hz
        # wall at 200x, one per 10 sim s) pass within a sample's flight of it
        assert near < sim.energy.speed_m_s * 200.0 / FLIGHT_RATES_HZ[1], near
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="--geojson"):  # under a file: not a directory
        GeoJsonExport(tmp_path / "file" / "x.geojson")
