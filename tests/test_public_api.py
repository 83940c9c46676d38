"""The public API: pinned names, cheap to import, and every dotted name in docs exists."""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

import energy
import fleet_controller
import mav_sim

ROOT = Path(__file__).resolve().parents[1]

FLEET_CONTROLLER = [
    "AgentService", "Award", "Bid", "BidKind", "BusError", "Clock", "ClockView",
    "CommandRejected",
    "ConfigError", "DeliveryReport", "FcService", "FleetError", "FulfilmentCentre",
    "InProcessBus", "InvalidTransition", "LandedState", "LinearSvmPolicy", "LinkError",
    "LinkTimeout", "LiveConfig", "MavlinkLink", "MavlinkVehicle", "MqttBus", "NotFittedError",
    "Order", "OrderRejected", "OrderRequest", "OrderStore", "ScaledClock", "SimConfig",
    "SimResult", "Simulation", "TaskAnnouncement", "ThresholdPolicy", "UavAgent", "UavState",
    "UavStatus", "Vehicle", "VirtualClock", "run_live", "run_trial",
]  # fmt: skip
ENERGY = [
    "DEFAULT_PARAMS", "Battery", "EnergyParams", "FlightRates", "LocalFrame", "Motion",
    "abort_soc", "can_deliver", "charging_time_s", "destination", "discharge_rate_pct_s",
    "draw", "endurance_s", "flight_time_s", "ground_distance_m", "leg_times_s",
    "min_takeoff_soc", "move", "offset_latlon", "power_w", "soc_after_charging",
    "soc_after_flight",
]  # fmt: skip
MAV_SIM = [
    "AUTOPILOTS", "DEFAULT_HOME", "INJECTIONS", "EmulatedFleet", "EmulatedVehicle",
    "EmulatorConfig", "Endpoint", "LocalFrame", "SimClock", "TelemetryRates", "VehicleState",
    "offset_latlon",
]  # fmt: skip


@pytest.mark.parametrize(
    "module,names",
    [(fleet_controller, FLEET_CONTROLLER), (energy, ENERGY), (mav_sim, MAV_SIM)],
    ids=["fleet_controller", "energy", "mav_sim"],
)
def test_exported_names_are_pinned_and_resolve(module, names) -> None:
    assert sorted(module.__all__) == sorted(names), (
        "the public API changed: update the pinned list (and the changelog) on purpose"
    )
    for name in names:
        assert getattr(module, name) is not None, name


def test_importing_the_package_is_cheap() -> None:
    code = (
        "import sys, fleet_controller; "
        "heavy = [m for m in ('numpy', 'pymavlink', 'aiomqtt', 'matplotlib', 'mavsdk') "
        "if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="no_such_thing"):
        fleet_controller.no_such_thing  # noqa: B018


_REF = re.compile(r"(?<![\w./-])((?:fleet_controller|mav_sim|energy)(?:\.[A-Za-z_]\w*)+)")


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def _docstrings(path: Path) -> str:
    tree = ast.parse(path.read_text())
    nodes = [tree, *(n for n in ast.walk(tree) if isinstance(n, _DOCUMENTED))]
    return "\n".join(ast.get_docstring(n) or "" for n in nodes)


_DOCUMENTED = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)


def _references() -> list[tuple[str, str]]:
    texts = [
        (p, p.read_text())
        for p in [
            *ROOT.glob("*.md"),
            *(ROOT / "docs").glob("*.md"),
            *(ROOT / "examples").glob("*.md"),
        ]
    ]
    for pkg in ("energy", "mav_sim", "fleet_controller"):
        texts.extend((p, _docstrings(p)) for p in (ROOT / pkg).rglob("*.py"))
    refs = set()
    for path, text in texts:
        for m in _REF.finditer(text):
            ref = m.group(1).rstrip(".")
            if ref.endswith((".py", ".md", ".toml", ".json")):
                continue
            refs.add((str(path.relative_to(ROOT)), ref))
    return sorted(refs)


def test_every_dotted_name_in_docs_and_docstrings_exists() -> None:
    missing = [f"{where}: {ref}" for where, ref in _references() if not _resolves(ref)]
    assert not missing, "\n".join(missing)
