"""energy.geo and energy.flight: the one geography and the one flight physics that mav_sim,
the fakes and the runtime share (fleet_controller.core.geo re-exports energy.geo)."""

from __future__ import annotations

import math

import pytest

import energy
import mav_sim
from energy import FlightRates, LocalFrame, destination, ground_distance_m, leg_times_s, move
from fleet_controller.core import geo as core_geo
from fleet_controller.testing import FakeVehicle

HOME = (-35.363261, 149.165230, 584.0)
RATES = FlightRates(speed_m_s=10.0, climb_m_s=2.5, descent_m_s=1.5)


def test_one_geography_everywhere() -> None:
    assert core_geo.destination is destination and core_geo.ground_distance_m is ground_distance_m
    assert mav_sim.LocalFrame is LocalFrame and mav_sim.offset_latlon is energy.offset_latlon
    lat, lon = destination(HOME, 30.0, 750.0)
    assert ground_distance_m(HOME[0], HOME[1], lat, lon) == pytest.approx(750.0, abs=1e-6)
    n, e = LocalFrame(HOME[0], HOME[1]).to_local(lat, lon)
    assert (n, e) == pytest.approx((750 * math.cos(math.radians(30)), 375.0), abs=1e-6)
    assert LocalFrame(HOME[0], HOME[1]).to_global(n, e) == pytest.approx((lat, lon), abs=1e-12)


def test_leg_times_and_moves_are_exact_and_stop_at_the_target() -> None:
    th, tv = leg_times_s((0.0, 0.0, 0.0), (300.0, 400.0, 10.0), RATES)
    assert (th, tv) == pytest.approx((50.0, 4.0))
    m = move((0.0, 0.0, 0.0), (300.0, 400.0, 10.0), 2.0, RATES)
    assert m.position == pytest.approx((12.0, 16.0, 5.0))
    assert m.velocity == pytest.approx((6.0, 8.0, 2.5))
    assert not m.horizontal_done and not m.vertical_done
    m = move((0.0, 0.0, 0.0), (300.0, 400.0, 10.0), 60.0, RATES)
    assert m.position == (300.0, 400.0, 10.0) and m.horizontal_done and m.vertical_done
    down = move((0.0, 0.0, 10.0), (0.0, 0.0, 0.0), 2.0, RATES)
    assert down.position[2] == pytest.approx(7.0) and down.velocity[2] == -1.5
    with pytest.raises(ValueError, match="-1"):
        move((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), -1.0, RATES)
    with pytest.raises(ValueError, match="speed_m_s"):
        FlightRates(speed_m_s=0.0, climb_m_s=1.0, descent_m_s=1.0)


def test_draw_is_the_paper_s_hover_power_and_rate() -> None:
    p, rate = energy.draw(5.0, 0.5)
    assert p == pytest.approx(energy.power_w(5.0))
    assert rate == pytest.approx(energy.discharge_rate_pct_s(5.0, 0.5))


@pytest.mark.asyncio
async def test_the_fake_vehicle_flies_the_same_physics(monkeypatch) -> None:
    class Clock:
        speedup = 1.0
        t = 0.0

        def now(self) -> float:
            return self.t

    clock = Clock()
    v = FakeVehicle(clock=clock, soh=0.8)
    async with v:
        await v.arm()
        await v.takeoff(10.0)
        clock.t = 10.0  # 4 s climb, then hold
        v.advance()
        assert v.u == pytest.approx(10.0)
        lat, lon = destination(HOME, 90.0, 500.0)
        await v.goto(lat, lon, 10.0)
        clock.t = 35.0
        v.advance()
        assert (v.n, v.e) == pytest.approx((0.0, 250.0), abs=1e-9)
        expected = 100.0 - energy.discharge_rate_pct_s(0.0, 0.8) * 35.0
        assert v.battery_model.soc_percent == pytest.approx(expected)
