"""Real SITL through the launcher (``-m sitl``; skipped unless $ARDUCOPTER / $PX4_SITL
point at binaries): heartbeats, the parameters applied at boot, the ground charger lifting a
landed copter's SoC along the paper's curve, and SoH-scaled batteries giving the paper's
hover endurance at the copter's own current draw.

The copter's own clock (``time_boot_ms``) is the time base; nothing asserts on wall time.
"""

from __future__ import annotations

import math

import pytest
from sitl_tools import ACCEPTED, NAN, Gcs, SitlThread, binary_or_skip, free_instances

from energy import discharge_rate_pct_s, endurance_s, soc_after_charging
from fleet_controller.sitl import SitlConfig

pytestmark = [pytest.mark.sitl, pytest.mark.network, pytest.mark.slow]


def _soc_from_consumed(gcs: Gcs, capacity_mah: float) -> tuple[float, float]:
    """(sim time, SoC %) from the next BATTERY_STATUS (ArduPilot counts against capacity)."""
    b = gcs.wait("BATTERY_STATUS", lambda b: b.current_consumed >= 0)
    assert b is not None
    return gcs.t, 100.0 * (1.0 - b.current_consumed / capacity_mah)


def _snapshot(status) -> tuple[float, float]:
    """(sim time, SoC) of the charger's battery, set together by the charger."""
    assert status.soc_sample is not None
    return status.soc_sample


def test_ardupilot_fleet_heartbeats_parameters_and_the_charger_curve() -> None:
    """Two copters: each answers on SERIAL0 and SERIAL1, BATT_CAPACITY / BATT_CRT_MAH /
    FS_GCS_ENABLE are the SoH-scaled values, and a landed copter at 40 % charges along
    ``energy.soc_after_charging`` (read from the agent's link, in the copter's sim time)."""
    binary = binary_or_skip("ardupilot")
    cfg = SitlConfig(
        autopilot="ardupilot", vehicles=2, speedup=10, binary=binary,
        first_instance=free_instances("ardupilot", 2), seed=3, initial_soc_percent=40.0,
    )  # fmt: skip
    with SitlThread(cfg) as sitl:
        fleet = sitl.fleet
        assert fleet is not None
        params = {}
        for inst in fleet.instances:
            names = ("BATT_CAPACITY", "BATT_CRT_MAH", "BATT_FS_CRT_ACT", "FS_GCS_ENABLE")
            params[inst.index] = {
                n: sitl.call(lambda f, n=n, k=inst.index: f.charger.param(k, n)) for n in names
            }
        inst = fleet.instances[1]
        gcs = Gcs(inst.url, inst.sysid)
        try:
            assert gcs.heartbeat().autopilot == 3
            gcs.streams({147: 2.0, 2: 1.0})
            cap = params[1]["BATT_CAPACITY"]
            t0, soc0 = _soc_from_consumed(gcs, cap)
            gcs.until_sim(300.0)
            t1, soc1 = _soc_from_consumed(gcs, cap)
        finally:
            gcs.close()
    for k, inst in enumerate(fleet.instances):
        cap = cfg.capacity_mah(inst.soh)
        assert params[k]["BATT_CAPACITY"] == round(cap)
        assert params[k]["BATT_CRT_MAH"] == round(0.02 * cap)
        assert (params[k]["BATT_FS_CRT_ACT"], params[k]["FS_GCS_ENABLE"]) == (1.0, 0.0)
    assert soc0 == pytest.approx(40.0, abs=0.3)
    expected = float(soc_after_charging(soc0, t1 - t0))
    one_mah = 100.0 / cap
    assert soc1 > soc0 + 0.2  # it charged: ~0.58 pp in 300 sim s
    assert soc1 == pytest.approx(expected, abs=0.03 + one_mah)


def test_ardupilot_hover_endurance_matches_the_paper_at_its_own_current() -> None:
    """BATT_CAPACITY = I_hover x endurance_s(0, SoH) / 3.6: hovering, the SoC falls at the
    paper's rate 100 / endurance_s(0, SoH) % per sim second (within 3 %)."""
    binary = binary_or_skip("ardupilot")
    soh = 0.6
    cfg = SitlConfig(
        autopilot="ardupilot", vehicles=1, speedup=10, binary=binary,
        first_instance=free_instances("ardupilot", 1), soh=(soh,),
    )  # fmt: skip
    with SitlThread(cfg) as sitl:
        inst = sitl.fleet.instances[0]
        cap = float(inst.params["BATT_CAPACITY"])
        gcs = Gcs(inst.url, inst.sysid)
        try:
            gcs.streams({33: 4.0, 147: 2.0, 2: 1.0, 24: 1.0, 193: 1.0})
            gcs.arm_when_ready(guided=True)
            assert gcs.command(22, 0, 0, 0, 0, 0, 0, 10.0) == ACCEPTED
            up = gcs.wait("GLOBAL_POSITION_INT", lambda p: p.relative_alt > 9_800, timeout=60)
            assert up is not None
            gcs.until_sim(5.0)  # settled in hover
            t0, soc0 = _soc_from_consumed(gcs, cap)
            gcs.until_sim(60.0)
            t1, soc1 = _soc_from_consumed(gcs, cap)
            current_a = gcs.last["BATTERY_STATUS"].current_battery / 100.0
            assert gcs.command(21) == ACCEPTED  # land again
            assert gcs.wait_disarmed(timeout=60) is not None
        finally:
            gcs.close()
    rate = (soc0 - soc1) / (t1 - t0)
    paper = 100.0 / float(endurance_s(0.0, soh))
    assert rate == pytest.approx(paper, rel=0.03), (rate, paper, current_a)
    assert current_a == pytest.approx(cfg.hover_current_a, rel=0.05)


def test_px4_fleet_battery_is_the_charger_s_on_the_ground_and_in_the_air() -> None:
    """PX4 with SIM_BAT_ENABLE 0: the agent's link reports the charger's battery; on the
    ground at the FC it charges along the paper's curve; airborne it falls at the paper's
    hover rate for the hidden SoH; after landing it does not jump back to 100 %."""
    binary = binary_or_skip("px4")
    soh = 0.6
    cfg = SitlConfig(
        autopilot="px4", vehicles=1, speedup=5, binary=binary,
        first_instance=free_instances("px4", 1), soh=(soh,), initial_soc_percent=60.0,
    )  # fmt: skip
    with SitlThread(cfg) as sitl:
        inst = sitl.fleet.instances[0]
        status = sitl.fleet.charger.status[0]
        enable = sitl.call(lambda f: f.charger.param(0, "SIM_BAT_ENABLE"))
        gcs = Gcs(inst.url, inst.sysid)
        try:
            b = gcs.wait("BATTERY_STATUS", lambda b: b.battery_remaining >= 0, timeout=30)
            reported_ground = b.battery_remaining
            t0, soc0 = _snapshot(status)
            gcs.until_sim(100.0)
            t1, soc1 = _snapshot(status)
            home = gcs.wait("HOME_POSITION", timeout=30)
            gcs.arm_when_ready(guided=False)
            assert gcs.command(22, *[NAN] * 6, home.altitude / 1000.0 + 10.0) == ACCEPTED
            air = gcs.wait("EXTENDED_SYS_STATE", lambda e: e.landed_state == 2, timeout=60)
            assert air is not None
            gcs.until_sim(5.0)
            t2, soc2 = _snapshot(status)
            gcs.until_sim(60.0)
            t3, soc3 = _snapshot(status)
            b_air = gcs.wait("BATTERY_STATUS", timeout=10)
            assert gcs.command(21) == ACCEPTED
            assert gcs.wait_disarmed(timeout=90) is not None
            gcs.until_sim(10.0)
            b_after = gcs.wait("BATTERY_STATUS", timeout=10)
        finally:
            gcs.close()
    assert enable == 0
    assert reported_ground == math.floor(60.0)
    # the charger applies the curve while PX4 reports it landed at home (its land detector
    # may blink for a moment): within 0.01 pp of the closed form over the 0.13 pp rise
    assert soc1 == pytest.approx(float(soc_after_charging(soc0, t1 - t0)), abs=0.01)
    assert soc1 > soc0 + 0.1
    rate = float(discharge_rate_pct_s(0.0, soh))
    assert (soc2 - soc3) / (t3 - t2) == pytest.approx(rate, rel=0.02)
    assert abs(b_air.battery_remaining - soc3) <= 2
    assert b_after.battery_remaining < 60  # no reset to 100 % at disarm
