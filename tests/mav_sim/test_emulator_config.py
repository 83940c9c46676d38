"""EmulatorConfig validation: errors name the bad value."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

import mav_sim


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"autopilot": "inav"}, "'inav'"),
        ({"speedup": 0.0}, "speedup"),
        ({"soh_range": (0.9, 0.2)}, "(0.9, 0.2)"),
        ({"n_vehicles": 300, "port": 14550}, "n_vehicles=300"),
        ({"signing_key": b"short"}, "b'short'"),
        ({"soh": (0.5,), "n_vehicles": 2}, "(0.5,)"),
        ({"params": (("COM_LOW_BAT_ACT", float("nan")),)}, "nan"),
        ({"params": (("COM_LOW_BAT_ACT",),)}, "('COM_LOW_BAT_ACT',)"),
    ],
)
def test_config_errors_name_the_bad_value(kwargs, needle) -> None:
    with pytest.raises(ValueError) as info:
        mav_sim.EmulatorConfig(**kwargs)
    assert needle in str(info.value)


@pytest.mark.asyncio
async def test_params_set_what_a_defaults_file_would_and_unknown_names_are_refused(
    udp_ports,
) -> None:
    c = mav_sim.EmulatorConfig(port=udp_ports(1), params={"COM_LOW_BAT_ACT": 0.0})
    assert c.params == (("COM_LOW_BAT_ACT", 0.0),)
    async with mav_sim.EmulatedFleet(c) as fleet:
        assert fleet.vehicles[0].params["COM_LOW_BAT_ACT"] == 0.0
    bad = mav_sim.EmulatorConfig(
        port=udp_ports(1), autopilot="ardupilot", params={"COM_LOW_BAT_ACT": 0}
    )
    with pytest.raises(ValueError, match="'COM_LOW_BAT_ACT' is not a parameter of the ardupilot"):
        async with mav_sim.EmulatedFleet(bad):
            pass


def test_importing_mav_sim_changes_no_environment_variable() -> None:
    """mav_sim uses pymavlink.dialects.v20 directly: no MAVLINK20 at import time."""
    code = (
        "import os; before = dict(os.environ); import mav_sim, mav_sim._link; "
        "print(sorted(set(os.environ.items()) ^ set(before.items())))"
    )
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_sysids_and_geo_round_trip() -> None:
    cfg = mav_sim.EmulatorConfig(n_vehicles=3, port=14550, sysid_base=10)
    assert [cfg.sysid(i) for i in range(3)] == [10, 11, 12]
    frame = mav_sim.LocalFrame(cfg.home_lat_deg, cfg.home_lon_deg)
    lat, lon = mav_sim.offset_latlon(cfg.home_lat_deg, cfg.home_lon_deg, 1000.0, -250.0)
    assert frame.to_local(lat, lon) == pytest.approx((1000.0, -250.0))
