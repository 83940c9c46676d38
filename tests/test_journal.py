"""The agent's mission journal: written atomically at each phase, read back validated."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from fleet_controller.core.agent import Attempt, UavState
from fleet_controller.core.config import SimConfig
from fleet_controller.core.mission import Phase, coming_down
from fleet_controller.runtime.agent_service import AgentService
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.sim import build_agents, fleet_soh
from fleet_controller.testing import FakeVehicle
from fleet_controller.transports.bus import InProcessBus


def service(tmp_path: Path, uid: int = 1) -> AgentService:
    sim = SimConfig(uavs=3, seed=1)
    agent = build_agents(sim, fleet_soh(sim))[uid]
    return AgentService(
        agent,
        FakeVehicle(uav_id=uid),
        InProcessBus(),
        ScaledClock(10.0),
        state_path=tmp_path / f"uav-{uid:02d}.json",
    )


def flying(svc: AgentService) -> None:
    svc.agent.resume(
        Attempt(order_id=7, distance_m=1500.0, mass_kg=2.0, bearing_deg=90.0,
                soc_takeoff_percent=88.0, takeoff_s=12.0),
        UavState.DELIVER,
    )  # fmt: skip
    svc._target = (-35.36, 149.17)
    svc.phase = Phase.OUTBOUND


def test_a_journal_round_trips_and_goes_when_the_mission_ends(tmp_path: Path) -> None:
    svc = service(tmp_path)
    assert svc.journal_path == tmp_path / "uav-01.mission.json"
    svc._write_journal()  # waiting: no mission, no journal
    assert svc.read_journal() is None and not svc.journal_path.exists()
    flying(svc)
    svc._write_journal()
    j = svc.read_journal()
    assert j is not None
    assert (j["order_id"], j["soc_takeoff_percent"], j["phase"]) == (7, 88.0, "outbound")
    assert j["outcome"] is None and j["reported"] is False and j["turn"] is None
    assert not list(tmp_path.glob("*.tmp"))  # written through a temporary file, replaced
    svc._clear_journal()
    assert svc.read_journal() is None


@pytest.mark.parametrize(
    "change",
    [
        {"version": 99},
        {"uav_id": 2},  # another UAV's
        {"order_id": -1},
        {"order_id": True},
        {"distance_m": "far"},
        {"mass_kg": math.inf},
        {"outcome": "exploded"},
        {"reported": "yes"},
        {"phase": "cruise"},
        {"target": [91.0, 0.0]},
        {"target": [1.0]},
        {"turn": [1.0, 200.0]},
        {"turn": "here"},
        {"sim_s": None},
    ],
    ids=lambda c: next(iter(c)),
)
def test_a_bad_journal_is_set_aside_not_trusted(tmp_path: Path, change: dict) -> None:
    svc = service(tmp_path)
    flying(svc)
    svc._write_journal()
    data = json.loads(svc.journal_path.read_text())  # type: ignore[union-attr]
    data.update(change)
    svc.journal_path.write_text(json.dumps(data))  # type: ignore[union-attr]
    assert svc.read_journal() is None
    assert (tmp_path / "uav-01.mission.json.bad").exists()
    assert not svc.journal_path.exists()  # type: ignore[union-attr]


def test_a_journal_that_is_not_json_is_set_aside(tmp_path: Path) -> None:
    svc = service(tmp_path)
    svc.journal_path.write_text("{not json")  # type: ignore[union-attr]
    assert svc.read_journal() is None
    assert (tmp_path / "uav-01.mission.json.bad").exists()


def test_without_a_state_dir_there_is_no_journal() -> None:
    sim = SimConfig(uavs=1, seed=1)
    agent = build_agents(sim, fleet_soh(sim))[0]
    svc = AgentService(agent, FakeVehicle(uav_id=0), InProcessBus(), ScaledClock(1.0))
    assert svc.journal_path is None and svc.read_journal() is None


def test_the_autopilots_own_ways_down() -> None:
    assert coming_down("px4", "AUTO.LAND") and coming_down("px4", "AUTO.RTL")
    assert not coming_down("px4", "AUTO.LOITER")
    assert coming_down("ardupilot", "RTL") and not coming_down("ardupilot", "GUIDED")
    assert not coming_down("unknown", "LAND")


def test_resume_needs_an_attempt_to_deliver(tmp_path: Path) -> None:
    svc = service(tmp_path)
    with pytest.raises(ValueError, match="attempt"):
        svc.agent.resume(None, UavState.DELIVER)
    with pytest.raises(ValueError, match="wait"):
        svc.agent.resume(None, UavState.WAIT)


def test_a_vehicle_in_failsafe_does_not_bid(tmp_path: Path, monkeypatch) -> None:
    from fleet_controller.core.vehicle import LandedState, VehicleStatus

    svc = service(tmp_path)
    monkeypatch.setattr(
        FakeVehicle,
        "status",
        property(
            lambda self: VehicleStatus(
                armed=False, mode="GUIDED", landed=LandedState.ON_GROUND, connected=True,
                failsafe=True,
            )
        ),
    )  # fmt: skip
    ok, why = svc.available()
    assert not ok and "failsafe" in why
