"""Issue 13 against a real autopilot (``-m sitl``; each case skipped unless $ARDUCOPTER
points at ArduCopter's SITL binary, or $PX4_SITL at PX4's ``px4`` (SIH)): ``fleet fc`` and
one ``fleet agent`` per copter over a private broker, the copters SITL started by the
launcher (ArduCopter: agents on SERIAL0, the charger on SERIAL1; PX4: agents on the
offboard link's UDP 14540 + N, the charger on the GCS link). Agents are SIGKILLed in flight
and restarted 0.3 s later with the same ``--state-dir``, as ``tests/test_split.py`` does
against the emulator.

What ArduCopter adds: a TCP serial port serves one client at a time, so the restarted
agent's link is served only once SITL has seen the old connection close; streams asked for
on SERIAL0 by the old agent go on; the mission the old agent uploaded is the copter's (AUTO
flies it alone); a landed copter disarms itself and stays in AUTO.
"""

from __future__ import annotations

import asyncio
import fcntl
import json
import random
import signal
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio
from sitl_tools import binary_or_skip, free_instances
from test_split import Observer, Procs, fc_result

from energy.geo import ground_distance_m
from fleet_controller.core.messages import Award, DeliveryReport, UavState, UavStatus
from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.sitl import SitlConfig, SitlFleet
from fleet_controller.transports.store import OrderStore

pytestmark = [pytest.mark.sitl, pytest.mark.network, pytest.mark.slow]

VEHICLES = 2
#: PX4 SIH at 5x, as the other PX4 SITL tests (ArduCopter runs at 10x)
SPEEDUPS = {"ardupilot": 10.0, "px4": 5.0}
HOURS = 0.12  # 432 sim s: 43 wall s at 10x after the copters are ready
KILLS = 3
#: short deliveries (SITL cruises at ~10 m/s): 40-80 sim s a flight, an order per 30 sim s
EXPERIMENT = ["--uavs", str(VEHICLES), "--seed", "3", "--tau", "0.5", "--distance-range",
              "200,400"]  # fmt: skip
ON_GROUND = 1  # MAV_LANDED_STATE_ON_GROUND
#: IN_AIR, TAKEOFF (not LANDING: a restarted agent would find that copter on the ground)
FLYING = (2, 3)
HANG_S = 60.0  # only against hangs
#: wall seconds each agent has at SIGTERM to bring its copter down (its own limit is 60 s).
#: PX4 flies RTL at 30 m and ~5 m/s: from a customer 357 m out it landed 151 sim s after
#: the RTL, 30 s wall at 5x, and an agent SIGKILLed at 30 s printed no counts
STOP_S = {"ardupilot": 30.0, "px4": 60.0}


@pytest.fixture(params=["ardupilot", "px4"])
def autopilot(request: pytest.FixtureRequest) -> Iterator[tuple[str, str]]:
    """The autopilot and its binary (skips that case without one, before any broker is
    started). One case at a time over all xdist workers (a file lock): run side by side on
    2 cores, both failed (PX4 left DO_SET_MODE unacknowledged for 20 tries; a restarted
    ArduCopter agent was up 9.6 s after its spawn and found its copter landed)."""
    binary = binary_or_skip(request.param)
    with open(Path(tempfile.gettempdir()) / "fleet-tests-sitl-kill.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield request.param, binary


@pytest_asyncio.fixture
async def procs(tmp_path: Path) -> Any:
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        await ps.stop_all()


def _agent_argv(i: int, sitl: SitlFleet, mqtt_url: str, state: Path) -> list[str]:
    return [
        "agent", "--uav-id", str(i), "--mavlink", sitl.instances[i].url, "--mqtt", mqtt_url,
        "--speedup", str(sitl.config.speedup), "--state-dir", str(state), "--hours", str(HOURS),
        "--cruise-alt", "15", *EXPERIMENT,
    ]  # fmt: skip


@pytest.mark.asyncio
async def test_agents_killed_in_flight_and_restarted_bring_their_copters_through(
    autopilot: tuple[str, str], mqtt_broker: Any, procs: Procs, tmp_path: Path
) -> None:
    """Each kill hits a copter in the air whose agent's latest life is up; the restarted
    agent finds it in the air (ArduCopter: on SERIAL0, after the dead client's connection
    closed; PX4: on the offboard port the dead agent listened on),
    resumes the mission or watches it home, and reports the order once. At the end: every
    copter landed at home and disarmed, no order lost or delivered twice, the FC's counts
    add up, and each restarted agent came back into service."""
    name, binary = autopilot
    speedup = SPEEDUPS[name]
    cfg = SitlConfig(
        autopilot=name, vehicles=VEHICLES, speedup=speedup,
        binary=binary, first_instance=free_instances(name, VEHICLES),
        seed=3, workdir=str(tmp_path / "sitl"),
    )  # fmt: skip
    store, state = tmp_path / "fc.sqlite", tmp_path / "state"
    rng = random.Random(13)
    kills: list[dict[str, Any]] = []
    async with SitlFleet(cfg) as sitl, Observer(mqtt_broker.url) as obs:
        charger = sitl.charger
        assert charger is not None
        agents = {
            i: procs.spawn(f"agent{i}", *_agent_argv(i, sitl, mqtt_broker.url, state))
            for i in range(VEHICLES)
        }
        lives = dict.fromkeys(range(VEHICLES), 1)
        fc = procs.spawn(
            "fc", "fc", "--mqtt", mqtt_broker.url, "--store", str(store), "--speedup",
            str(speedup), "--hours", str(HOURS), "--json", *EXPERIMENT,
        )  # fmt: skip

        def up(i: int) -> bool:  # its latest life is up and has taken over the copter
            err = (tmp_path / f"agent{i}.err").read_text(errors="replace")
            return err.count(": ready on ") >= lives[i] and err.count("starting with") >= (
                lives[i] - 1
            )

        def flying() -> int | None:
            for i in rng.sample(range(VEHICLES), VEHICLES):
                st = charger.status[i]
                if st.armed and st.landed_state in FLYING and up(i):
                    return i
            return None

        while len(kills) < KILLS and fc.poll() is None:
            await obs.wait_for(lambda: flying() is not None or fc.poll() is not None, "a flight")
            await asyncio.sleep(rng.uniform(0.0, 1.5))  # somewhere in its mission
            uid = flying()
            if uid is None or fc.poll() is not None:
                continue
            st = charger.status[uid]
            home = sitl.instances[uid].home
            held = [m for m in obs.of(Award) if m.uav_id == uid][-1].order_id
            agents[uid].kill()
            assert await procs.wait(agents[uid]) == -signal.SIGKILL
            kills.append({"uav": uid, "order": held, "landed_state": st.landed_state,
                          "from_home_m": round(ground_distance_m(home[0], home[1], st.lat_deg,
                                                                 st.lon_deg))})  # fmt: skip
            await asyncio.sleep(0.3)
            lives[uid] += 1
            respawn = time.monotonic()
            agents[uid] = procs.spawn(
                f"agent{uid}", *_agent_argv(uid, sitl, mqtt_broker.url, state)
            )
            await obs.wait_for(lambda uid=uid: up(uid), f"agent {uid} restarted", HANG_S)
            kills[-1]["resumed_after_s"] = round(time.monotonic() - respawn, 2)
            err = (tmp_path / f"agent{uid}.err").read_text(errors="replace")
            kills[-1]["found"] = err.rsplit("starting with the vehicle ", 1)[1].split(";")[0]
        rc = await procs.wait(fc, HOURS * 3600 / speedup + HANG_S)
        assert rc == 0, procs.log("fc")
        # SIGTERM: each agent brings its copter down and prints counts
        await procs.stop_all(STOP_S[name])
        down = await _all_down(sitl)
    sitl_logs = [
        (Path(inst.workdir) / f"{name}.log").read_text(errors="replace") for inst in sitl.instances
    ]
    m = fc_result(procs, "fc")
    print(f"{name} kills: {kills}; FC: {m['orders']} orders, {m['delivered']} delivered, "
          f"{m['aborted']} aborted, {m['lost']} lost, {m['pending']} pending")  # fmt: skip
    assert len(kills) == KILLS, kills
    assert sum(k["found"].startswith("in the air") for k in kills) >= KILLS - 1, kills
    assert down == [True] * VEHICLES, [charger.status[i] for i in range(VEHICLES)]
    # the FC: nothing lost, every order once
    assert m["lost"] == 0 and m["missing"] == [], (kills, m)
    assert m["orders"] == m["delivered"] + m["pending"]
    with OrderStore(store) as st_:
        orders = {s.order.order_id: s for s in st_.load()}
    for s in orders.values():
        events = [e for _, e, _ in s.history]
        assert events.count("delivered") <= 1, s.history
        assert (s.status == "delivered") == ("delivered" in events), s
    reports = [r for r in obs.of(DeliveryReport) if r.outcome == "delivered"]
    assert all(len({r.uav_id for r in reports if r.order_id == o}) <= 1 for o in orders)
    for k in kills:  # the order held at the kill: delivered once, or back in the queue
        s = orders[k["order"]]
        assert s.status in ("delivered", "queued") or s.history[-1][1] == "allocated", (k, s)
    # the restarted agents: they took over the copter in the air, came back into service
    for uid in {k["uav"] for k in kills}:
        log = procs.log(f"agent{uid}")
        assert "Traceback" not in log, log
        assert fc_result(procs, f"agent{uid}")["airborne_at_end"] == [], log
        LinearSvmPolicy.from_state(json.loads((state / f"uav-{uid:02d}.json").read_text()))
        assert not (state / f"uav-{uid:02d}.mission.json.bad").exists()
        last_kill = max(j for j, k in enumerate(kills) if k["uav"] == uid)
        assert _back_in_service(obs, uid, after_kill=last_kill, kills=kills), kills
        if name == "ardupilot":  # SERIAL0 served every life (the launcher's probe, then one each)
            log = sitl_logs[uid]
            assert log.count("New connection on SERIAL0") >= 1 + lives[uid], log


async def _all_down(sitl: SitlFleet) -> list[bool]:
    """Each copter landed at its home and disarmed, as its charger link sees it (a few wall
    seconds for the last samples)."""
    assert sitl.charger is not None

    def down(i: int) -> bool:
        st, home = sitl.charger.status[i], sitl.instances[i].home  # type: ignore[union-attr]
        near = ground_distance_m(home[0], home[1], st.lat_deg, st.lon_deg) < 25.0
        return st.armed is False and st.landed_state == ON_GROUND and near

    deadline = time.monotonic() + 10.0
    while not all(down(i) for i in range(len(sitl.instances))) and time.monotonic() < deadline:
        await asyncio.sleep(0.2)
    return [down(i) for i in range(len(sitl.instances))]


def _back_in_service(obs: Observer, uid: int, *, after_kill: int, kills: list[Any]) -> bool:
    """After its last kill, UAV ``uid`` said it was waiting at the FC and available."""
    # statuses are in arrival order; find the report that settled the killed order first
    order = kills[after_kill]["order"]
    settled = False
    for msg in obs.messages:
        if isinstance(msg, DeliveryReport) and msg.uav_id == uid and msg.order_id == order:
            settled = True
        elif settled and isinstance(msg, UavStatus) and msg.uav_id == uid and msg.available:
            return msg.state is UavState.WAIT
    return False
