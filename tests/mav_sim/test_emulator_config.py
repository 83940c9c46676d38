"""EmulatorConfig validation: errors name the bad value."""

from __future__ import annotations

import os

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
    ],
)
def test_config_errors_name_the_bad_value(kwargs, needle) -> None:
    with pytest.raises(ValueError) as info:
        mav_sim.EmulatorConfig(**kwargs)
    assert needle in str(info.value)


def test_mavlink20_is_set() -> None:
    assert os.environ.get("MAVLINK20") == "1"


def test_sysids_and_geo_round_trip() -> None:
    cfg = mav_sim.EmulatorConfig(n_vehicles=3, port=14550, sysid_base=10)
    assert [cfg.sysid(i) for i in range(3)] == [10, 11, 12]
    frame = mav_sim.LocalFrame(cfg.home_lat_deg, cfg.home_lon_deg)
    lat, lon = mav_sim.offset_latlon(cfg.home_lat_deg, cfg.home_lon_deg, 1000.0, -250.0)
    assert frame.to_local(lat, lon) == pytest.approx((1000.0, -250.0))
