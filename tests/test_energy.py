"""The energy models against the paper's formulas and numbers (Sec. 4.1, Sec. 5)."""

import math
import subprocess
import sys

import numpy as np
import pytest

import energy
from energy import EnergyParams


def test_table1_flight_time_at_max_payload_is_28_75_min() -> None:
    assert energy.endurance_s(5.0, 1.0) / 60 == pytest.approx(28.75, abs=1e-3)


def test_charge_time_constant_is_505_min() -> None:
    assert EnergyParams().charge_time_constant_s / 60 == pytest.approx(505.26, abs=0.01)


def test_dorling_power_matches_formula() -> None:
    p = EnergyParams()
    for m in (0.0, 0.5, 2.75, 5.0):
        expected = (p.gravity_m_s2 * (p.frame_mass_kg + p.battery_mass_kg + m)) ** 1.5 / math.sqrt(
            2 * p.n_rotors * p.air_density_kg_m3 * p.rotor_disc_area_m2
        )
        assert energy.power_w(m) == pytest.approx(expected, rel=1e-12)
    assert energy.power_w(0.0) == pytest.approx(1194.6, abs=0.1)
    assert energy.power_w(5.0) == pytest.approx(1669.6, abs=0.1)


def test_discharge_rate_is_lambda_delivery() -> None:
    # lambda = 100 C_ps / (C SoH), C_ps = P / 3600 Wh per second
    for soh in (0.5, 0.77, 1.0):
        rate = energy.discharge_rate_pct_s(2.0, soh)
        assert rate == pytest.approx(100 * energy.power_w(2.0) / 3600 / (800 * soh), rel=1e-12)
        # the scalar fast path and the array path agree
        arr = energy.discharge_rate_pct_s(np.array([2.0]), np.array([soh]))
        assert arr[0] == pytest.approx(rate, rel=1e-15)


def test_charging_closed_form_solves_the_ode() -> None:
    """Integrate dSoC/dt = (100 - SoC)/3600 * gamma P / C with RK4 and compare."""
    p = EnergyParams()
    k = p.charger_efficiency * p.charger_power_w / p.capacity_wh / 3600.0

    def f(s: float) -> float:
        return (100.0 - s) * k

    s, h = 12.5, 10.0
    for _ in range(3600):  # 10 hours
        k1 = f(s)
        k2 = f(s + h / 2 * k1)
        k3 = f(s + h / 2 * k2)
        k4 = f(s + h * k3)
        s += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert energy.soc_after_charging(12.5, 36000.0) == pytest.approx(s, abs=1e-9)


def test_charging_time_inverts_the_charge_curve() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 99, 500)
    b = a + rng.uniform(0, 100 - a)
    t = energy.charging_time_s(a, b)
    np.testing.assert_allclose(energy.soc_after_charging(a, t), b, atol=1e-9)
    assert energy.charging_time_s(50.0, 80.0) / 3600 == pytest.approx(7.716, abs=1e-3)
    assert energy.charging_time_s(80.0, 50.0) == 0.0
    assert math.isinf(energy.charging_time_s(99.0, 100.0))


def test_flight_time_inverts_discharge() -> None:
    t = energy.flight_time_s(90.0, 30.0, 3.0, 0.8)
    assert energy.soc_after_flight(90.0, t, 3.0, 0.8) == pytest.approx(30.0, abs=1e-12)


def test_can_deliver_matches_a_step_by_step_flight() -> None:
    """Fly the Battery forward in 1 s steps and check the abort-vs-arrival outcome."""
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(200):
        d, m, soc, soh = (
            rng.uniform(1000, 6000),
            rng.uniform(0.5, 5),
            rng.uniform(1, 100),
            rng.uniform(0.5, 1),
        )
        if abs(energy.min_takeoff_soc(d, m, soh, xi=0.5) - soc) < 0.2:
            continue  # too close to the boundary for 1 s steps
        b = energy.Battery(soh, soc)
        flown, delivered = 0.0, False
        while True:
            if flown >= d:
                delivered = True
                break
            if b.soc_percent <= 0.5 * soc:
                break
            b.discharge(1.0, m)
            flown += 10.0
        assert energy.can_deliver(d, m, soc, soh, xi=0.5) == delivered, (d, m, soc, soh)
        checked += 1
    assert checked > 150


def test_can_deliver_vectorises_and_honours_delivery_radius() -> None:
    d = np.array([1000.0, 6000.0, 6000.0])
    ok = energy.can_deliver(d, 5.0, 30.0, 1.0, xi=0.5)
    assert ok.dtype == bool and ok.shape == (3,)
    need = energy.min_takeoff_soc(6000.0, 5.0, 1.0, xi=0.5)
    need_r = energy.min_takeoff_soc(6000.0, 5.0, 1.0, xi=0.5, delivery_radius_m=80.0)
    assert need_r == pytest.approx(need * 5920 / 6000)


def test_battery_tracks_energy() -> None:
    b = energy.Battery(0.8)
    b.discharge(600.0, 2.0)
    assert b.soc_percent == pytest.approx(100 - 600 * energy.discharge_rate_pct_s(2.0, 0.8))
    assert b.consumed_wh == pytest.approx(energy.power_w(2.0) * 600 / 3600)
    soc = b.soc_percent
    t = b.time_to_charge_to(90.0)
    b.charge(t)
    assert b.soc_percent == pytest.approx(90.0)
    assert b.time_to_discharge_to(soc, 2.0) > 0


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"capacity_wh": -1.0}, "capacity_wh"),
        ({"charger_efficiency": 1.5}, "charger_efficiency"),
        ({"n_rotors": 0}, "n_rotors"),
        ({"speed_m_s": float("nan")}, "speed_m_s"),
    ],
)
def test_params_validation_names_the_value(kwargs: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        EnergyParams(**kwargs)


def test_bad_soh_is_rejected() -> None:
    with pytest.raises(ValueError, match="soh"):
        energy.discharge_rate_pct_s(1.0, 1.5)
    with pytest.raises(ValueError, match="soh"):
        energy.Battery(0.0)


def test_energy_is_pure() -> None:
    """energy/ imports neither the controller, the emulator nor asyncio."""
    code = (
        "import sys, energy; "
        "mods = ('asyncio', 'fleet_controller', 'mav_sim', 'socket'); "
        "bad = [m for m in mods if m in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout
