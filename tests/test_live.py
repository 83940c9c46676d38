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
import subprocess
import sys
import time

import pytest

from fleet_controller.config import SimConfig
from fleet_controller.live import LiveConfig, run_live
from fleet_controller.metrics import METRIC_KEYS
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
            "500",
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
    sim_runs, live_runs = [], []
    for seed in seeds:
        cfg = SimConfig(uavs=6, tau_min=5.0, seed=seed, xi=0.55, weeks=3.0 / 168)
        sim_runs.append(run_trial(cfg))
        live_runs.append(
            await asyncio.wait_for(run_live(LiveConfig(sim=cfg, hours=3.0, speedup=500)), 120)
        )
    for key in ("delivered", "aborted"):
        a = sum(r[key] for r in sim_runs)
        b = sum(r[key] for r in live_runs)
        assert abs(a - b) <= 3 * math.sqrt(a + b) + 2, (key, a, b)
    med_sim = sorted(r["delivery_time_median_min"] for r in sim_runs)[0]
    med_live = sorted(r["delivery_time_median_min"] for r in live_runs)[0]
    assert abs(med_live - med_sim) <= 0.35 * max(med_sim, med_live) + 1.0, (med_sim, med_live)
    assert sum(r["lost"] for r in live_runs) == 0


def test_examples_paper_toml_is_accepted_by_run() -> None:
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(
        [*FLEET, "run", "--config", os.path.join(here, "examples", "paper.toml"), "--hours", "-1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "hours" in out.stderr
