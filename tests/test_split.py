"""The split deployment against real parts: a private broker, ``fleet fc`` and ``fleet agent``
subprocesses, the mav_sim emulator over UDP and the FC's SQLite store.

Timeouts here only stop a hang; no assertion depends on how fast something happened.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import pytest_asyncio

import mav_sim
from fleet_controller.core.config import SimConfig
from fleet_controller.core.messages import (
    Award,
    DeliveryReport,
    OrderRejected,
    OrderRequest,
    UavState,
    UavStatus,
)
from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.runtime.fleet import EMULATOR_PARAMS
from fleet_controller.runtime.live import free_udp_base_port
from fleet_controller.sim import fleet_soh, order_schedule
from fleet_controller.transports.mqtt import MqttBus
from fleet_controller.transports.store import OrderStore

pytestmark = pytest.mark.network

UAVS = 3
SPEEDUP = 400.0
HOURS = 2.0
SEED = 7
TAU_MIN = 6.0
HANG_S = 120.0  # only against hangs


def _sim(hours: float = HOURS, tau_min: float = TAU_MIN) -> SimConfig:
    return SimConfig.from_mapping(
        {"uavs": UAVS, "seed": SEED, "tau_min": tau_min, "weeks": max(hours, HOURS) / 168.0}
    )


def _experiment(tau_min: float = TAU_MIN) -> list[str]:
    return ["--uavs", str(UAVS), "--seed", str(SEED), "--tau", str(tau_min)]


class Procs:
    """Child processes of one test; all are stopped (SIGTERM, then SIGKILL) at the end."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.procs: list[subprocess.Popen[bytes]] = []

    def spawn(self, name: str, *argv: str) -> subprocess.Popen[bytes]:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with (
            (self.workdir / f"{name}.out").open("ab") as out,
            (self.workdir / f"{name}.err").open("ab") as err,
        ):
            p = subprocess.Popen(
                [sys.executable, "-m", "fleet_controller.cli", *argv],
                stdout=out,
                stderr=err,
                env=env,
            )
        self.procs.append(p)
        return p

    def log(self, name: str) -> str:
        return "".join(
            (self.workdir / f"{name}.{ext}").read_text(errors="replace")[-3000:]
            for ext in ("out", "err")
            if (self.workdir / f"{name}.{ext}").exists()
        )

    async def wait(self, p: subprocess.Popen[bytes], timeout_s: float = HANG_S) -> int:
        deadline = time.monotonic() + timeout_s
        while p.poll() is None:
            if time.monotonic() > deadline:
                raise AssertionError(f"process {p.args} did not exit (hang)")
            await asyncio.sleep(0.1)
        return p.returncode

    async def wait_ready(self, name: str, timeout_s: float = HANG_S) -> None:
        """Wait for the "ready" line of ``fleet fc``/``fleet agent`` (subscribed at the broker)."""
        deadline = time.monotonic() + timeout_s
        err = self.workdir / f"{name}.err"
        while not err.exists() or ": ready on " not in err.read_text(errors="replace"):
            if time.monotonic() > deadline:
                raise AssertionError(f"hang: {name} never got ready: {self.log(name)}")
            await asyncio.sleep(0.1)

    async def stop_all(self, grace_s: float = 30.0) -> None:
        """SIGTERM every process still running; SIGKILL what is left after ``grace_s``."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            while p.poll() is None and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)


@pytest_asyncio.fixture
async def procs(tmp_path: Path) -> AsyncIterator[Procs]:
    ps = Procs(tmp_path)
    try:
        yield ps
    finally:
        await ps.stop_all()


@contextlib.asynccontextmanager
async def emulated_fleet(
    n: int = UAVS, speedup: float = SPEEDUP
) -> AsyncIterator[mav_sim.EmulatedFleet]:
    sim = _sim()
    cfg = mav_sim.EmulatorConfig(
        n_vehicles=n,
        base_port=free_udp_base_port(n),
        speedup=speedup,
        seed=SEED,
        soh=tuple(float(s) for s in fleet_soh(sim)[:n]),
        energy=sim.energy,
        params=EMULATOR_PARAMS["px4"],  # as `fleet emulate` and `fleet run` set them
    )
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        yield fleet


def start_agents(
    procs: Procs,
    fleet: mav_sim.EmulatedFleet,
    url: str,
    state: Path,
    speedup: float = SPEEDUP,
    tau_min: float = TAU_MIN,
    hours: float = HOURS,
) -> None:
    """One ``fleet agent`` per vehicle, with the FC's ``--hours`` (so that its counts, as
    the FC's, leave out what comes after the horizon)."""
    for i, ep in enumerate(fleet.endpoints):
        procs.spawn(
            f"agent{i}",
            "agent",
            "--uav-id",
            str(i),
            "--mavlink",
            ep.pymavlink_url,
            "--mqtt",
            url,
            "--speedup",
            str(speedup),
            "--state-dir",
            str(state),
            "--hours",
            str(hours),
            *_experiment(tau_min),
        )


def fc_argv(
    url: str,
    store: Path,
    *extra: str,
    speedup: float = SPEEDUP,
    hours: float = HOURS,
    tau_min: float = TAU_MIN,
) -> list[str]:
    return [
        "fc",
        "--mqtt",
        url,
        "--store",
        str(store),
        "--speedup",
        str(speedup),
        "--hours",
        str(hours),
        "--json",
        *_experiment(tau_min),
        *extra,
    ]


class Observer:
    """A persistent-session MQTT client that records reports, awards and rejections."""

    def __init__(self, url: str) -> None:
        self.bus = MqttBus(url, client_id="test-observer", persistent_session=True)
        self.messages: list[Any] = []
        self._task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> Observer:
        await self.bus.__aenter__()
        ready = asyncio.Event()

        async def listen() -> None:
            async with self.bus.subscribe() as sub:
                ready.set()
                async for msg in sub:
                    self.messages.append(msg)

        self._task = asyncio.create_task(listen())
        await ready.wait()
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        await self.bus.__aexit__(None, None, None)

    def of(self, kind: type) -> list[Any]:
        return [m for m in self.messages if isinstance(m, kind)]

    async def wait_for(self, pred: Any, what: str, timeout_s: float = HANG_S) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise AssertionError(f"hang: waiting for {what}")
            await asyncio.sleep(0.1)


def check_store(
    store_path: Path, horizon_s: float, stopped: bool = False, tau_min: float = TAU_MIN
) -> list[Any]:
    """Every seeded order up to the horizon is stored once; histories are consistent.

    ``stopped``: the FC was stopped before its horizon, between two advertisement slots,
    so an order that arrived in the last slot's 2 s may not have been taken in yet.
    """
    with OrderStore(store_path) as store:
        orders = store.load()
    arrival = order_schedule(_sim(horizon_s / 3600.0, tau_min))[0]
    expected = set(np.flatnonzero(arrival <= horizon_s).tolist())
    generated = [s.order.order_id for s in orders if s.source == "generated"]
    assert len(generated) == len(set(generated))
    if stopped:
        slot_s = _sim().advert_period_s
        surely = set(np.flatnonzero(arrival <= horizon_s - 2 * slot_s).tolist())
        assert surely <= set(generated) <= expected, "lost or duplicated seeded orders"
    else:
        assert set(generated) == expected, "lost or duplicated seeded orders"
    for s in orders:
        holder: int | None = None
        delivered = 0
        for _, event, uav in s.history:
            if event == "allocated":
                assert holder is None, f"order {s.order.order_id} awarded twice: {s.history}"
                assert delivered == 0
                holder = uav
            elif event in ("returned", "released", "lost", "reclaimed", "missing"):
                holder = None
            elif event == "delivered":
                delivered += 1
                holder = None
        assert delivered <= 1, s.history
        assert (s.status == "delivered") == (delivered == 1), s
        if s.status in ("allocated", "reserved"):
            assert s.uav_id is not None
    counts = {st: sum(1 for s in orders if s.status == st) for st in ("queued", "delivered")}
    in_flight = sum(1 for s in orders if s.status in ("allocated", "reserved"))
    assert counts["queued"] + counts["delivered"] + in_flight == len(orders)
    return orders


def check_reports(obs: Observer) -> None:
    """No order is delivered by two UAVs (or twice)."""
    by_order: dict[int, set[int]] = {}
    for r in obs.of(DeliveryReport):
        if r.outcome == "delivered":
            by_order.setdefault(r.order_id, set()).add(r.uav_id)
    assert all(len(u) == 1 for u in by_order.values()), by_order


def _http_get(url: str) -> str:
    import urllib.request

    with urllib.request.urlopen(url, timeout=10) as resp:
        return resp.read().decode()


def fc_result(procs: Procs, name: str) -> dict[str, Any]:
    lines = (procs.workdir / f"{name}.out").read_text().strip().splitlines()
    assert lines, procs.log(name)
    return json.loads(lines[-1])


# ----------------------------------------------------------------------------- tests


@pytest.mark.slow
@pytest.mark.parametrize("broker_restart", [False, True], ids=["steady", "broker-restart"])
@pytest.mark.asyncio
async def test_fc_and_agents_over_mqtt(
    mqtt_broker: Any, procs: Procs, tmp_path: Path, broker_restart: bool
) -> None:
    store = tmp_path / "fc.sqlite"
    web = () if broker_restart else ("--web", "127.0.0.1:0")  # fleet fc --web, steady run
    async with emulated_fleet() as fleet, Observer(mqtt_broker.url) as obs:
        start_agents(procs, fleet, mqtt_broker.url, tmp_path / "state")
        fc = procs.spawn("fc", *fc_argv(mqtt_broker.url, store, *web))
        delivered_before = 0
        frame: dict[str, Any] = {}
        if web:  # the FC's live view: every UAV as the FC hears it, the run's counters
            await procs.wait_ready("fc")
            url = procs.log("fc").split("web view at ", 1)[1].split()[0]
            await obs.wait_for(lambda: any(isinstance(m, Award) for m in obs.messages), "award")
            # every UAV as the FC hears it: an agent that came up last may not have been
            # heard at the first award (a status per wall second), so read the view until
            # each one is known (or 30 s; the assertions below then tell)
            for _ in range(60):
                frame = json.loads(await asyncio.to_thread(_http_get, url + "frame.json"))
                if all(u["state"] != "unknown" for u in frame["uavs"]):
                    break
                await asyncio.sleep(0.5)
        if broker_restart:
            await obs.wait_for(
                lambda: any(r.outcome == "delivered" for r in obs.of(DeliveryReport)),
                "a first delivery",
            )
            await asyncio.to_thread(mqtt_broker.restart)
            delivered_before = sum(1 for r in obs.of(DeliveryReport) if r.outcome == "delivered")
        rc = await procs.wait(fc)
        assert rc == 0, procs.log("fc")
        await procs.stop_all()  # SIGTERM: each agent lands and prints its counts
    m = fc_result(procs, "fc")
    assert m["stopped_early"] is False
    if web:
        assert [u["id"] for u in frame["uavs"]] == list(range(UAVS)), frame
        assert all(u["state"] != "unknown" for u in frame["uavs"]), frame
        assert frame["counters"]["orders"] >= 1, frame
    for u in m["uavs"]:  # what each agent did is what the FC recorded
        agent = fc_result(procs, f"agent{u['uav_id']}")
        assert (agent["delivered"], agent["aborted"]) == (u["delivered"], u["aborted"])
        assert agent["airborne_at_end"] == []
    assert m["delivered"] > 0
    assert m["orders"] == m["delivered"] + m["pending"]
    orders = check_store(store, HOURS * 3600)
    assert m["orders"] == len(orders)
    assert sum(u["delivered"] for u in m["uavs"]) == m["delivered"]
    check_reports(obs)
    if broker_restart:
        after = sum(1 for r in obs.of(DeliveryReport) if r.outcome == "delivered")
        assert after > delivered_before, "no delivery after the broker restart"
        with OrderStore(store) as st:
            assert st.get_meta("origin_wall") is not None


@pytest.mark.slow
@pytest.mark.asyncio
async def test_fc_killed_and_restarted_resumes(
    mqtt_broker: Any, procs: Procs, tmp_path: Path
) -> None:
    store = tmp_path / "fc.sqlite"
    async with emulated_fleet() as fleet, Observer(mqtt_broker.url) as obs:
        start_agents(procs, fleet, mqtt_broker.url, tmp_path / "state")
        fc = procs.spawn("fc", *fc_argv(mqtt_broker.url, store))
        await obs.wait_for(
            lambda: any(r.outcome == "delivered" for r in obs.of(DeliveryReport)),
            "a first delivery",
        )
        fc.kill()
        assert await procs.wait(fc) == -signal.SIGKILL
        with OrderStore(store) as st:
            before = {s.order.order_id: s for s in st.load()}
            origin = st.get_meta("origin_wall")
        killed_at_s = (time.time() - origin) * SPEEDUP
        await asyncio.sleep(1.0)  # reports published meanwhile wait in the FC's session
        fc2 = procs.spawn("fc2", *fc_argv(mqtt_broker.url, store))
        rc = await procs.wait(fc2)
        assert rc == 0, procs.log("fc2")
    m = fc_result(procs, "fc2")
    orders = check_store(store, HOURS * 3600)
    after = {s.order.order_id: s for s in orders}
    assert set(before) <= set(after)
    for oid, s in before.items():  # nothing delivered before the kill was forgotten
        if s.status == "delivered":
            assert after[oid].status == "delivered"
            assert after[oid].delivered_s == s.delivered_s
    assert m["orders"] == len(orders)
    assert m["orders"] == m["delivered"] + m["pending"]
    late_awards = [
        t for s in orders for t, event, _ in s.history if event == "allocated" and t > killed_at_s
    ]
    assert late_awards, "no award after the restart"
    check_reports(obs)


@pytest.mark.slow
@pytest.mark.asyncio
async def test_an_agent_killed_for_good_loses_its_order_to_another_uav(
    mqtt_broker: Any, procs: Procs, tmp_path: Path
) -> None:
    """Issue 13.2: SIGKILL an agent in mid-mission and never restart it."""
    store = tmp_path / "fc.sqlite"
    # The order goes back to the queue at its mission deadline (about 2,000 s after the
    # award) and then waits for a UAV with the charge to bid for it: a 100 W charger takes
    # hours to refill a battery, and in the paper's queue the first order advertised after
    # a UAV's charge crosses its threshold is the one it takes, not always the oldest. With
    # an order every 6 min the backlog grows to dozens and the order may wait all day, so
    # here orders come every 30 min; the FC runs until the order is delivered again (at
    # most 12 h) and is then stopped as an operator would; the UAV killed is never the one
    # with the healthiest battery.
    hours, tau = 12.0, 30.0
    healthiest = int(np.argmax(fleet_soh(_sim())))
    async with emulated_fleet() as fleet, Observer(mqtt_broker.url) as obs:
        start_agents(procs, fleet, mqtt_broker.url, tmp_path / "state", tau_min=tau, hours=hours)
        fc = procs.spawn("fc", *fc_argv(mqtt_broker.url, store, hours=hours, tau_min=tau))

        def in_flight() -> tuple[int, int] | None:
            """A UAV flying an easy order (so another UAV will deliver it)."""
            awards: dict[int, Award] = {}
            for msg in list(obs.messages):
                if isinstance(msg, Award):
                    awards[msg.uav_id] = msg
                elif (
                    isinstance(msg, UavStatus)
                    and msg.state is UavState.DELIVER
                    and msg.uav_id != healthiest
                ):
                    a = awards.get(msg.uav_id)  # its status after its latest award
                    if a is not None and a.distance_m < 3500 and a.mass_kg < 3.0:
                        return msg.uav_id, a.order_id
            return None

        await obs.wait_for(lambda: in_flight() is not None, "a UAV flying an easy order")
        picked = in_flight()
        assert picked is not None
        uid, order_id = picked
        procs.procs[uid].kill()  # agents were spawned first, in UAV order
        assert await procs.wait(procs.procs[uid]) == -signal.SIGKILL

        def delivered_by() -> set[int]:
            return {
                r.uav_id
                for r in obs.of(DeliveryReport)
                if r.order_id == order_id and r.outcome == "delivered"
            }

        delivered_before_kill = uid in delivered_by()
        run_s = hours * 3600.0 / SPEEDUP + HANG_S
        await obs.wait_for(
            lambda: bool(delivered_by()) or fc.poll() is not None,
            f"order {order_id} delivered again",
            timeout_s=run_s,
        )
        stopped = fc.poll() is None
        if stopped:
            fc.send_signal(signal.SIGTERM)
        rc = await procs.wait(fc)
        assert rc == (130 if stopped else 0), procs.log("fc")  # 130: stopped early
        # the agents too, while their vehicles are there to land (else each waits for its
        # vanished vehicle until it is killed)
        await procs.stop_all()
    m = fc_result(procs, "fc")
    assert m.get("stopped_early", False) == stopped
    assert uid in m["missing"]
    stored = check_store(store, m["sim_hours"] * 3600, stopped=stopped, tau_min=tau)
    orders = {s.order.order_id: s for s in stored}
    history = orders[order_id].history
    events = [e for _, e, _ in history]
    if delivered_before_kill:  # lost the race on a loaded machine: it had just delivered
        assert events.count("delivered") == 1 and orders[order_id].uav_id == uid, history
        assert m["orders"] == m["delivered"] + m["pending"]
        check_reports(obs)
        return
    assert "missing" in events, history
    later = [u for _, e, u in history[events.index("missing") :] if e == "allocated"]
    assert later and uid not in later, history  # flown again, by another UAV
    assert orders[order_id].status == "delivered" and orders[order_id].uav_id != uid, history
    assert m["orders"] == m["delivered"] + m["pending"]
    check_reports(obs)


@pytest.mark.slow
@pytest.mark.asyncio
async def test_agents_killed_in_flight_and_restarted_lose_nothing(
    mqtt_broker: Any, procs: Procs, tmp_path: Path
) -> None:
    """Issue 13: SIGKILL agents at random instants of their missions, restart each 0.3 s
    later with the same state directory: no vehicle lost, every order accounted for once,
    the policy intact, the restarted agents flying on."""
    store, state = tmp_path / "fc.sqlite", tmp_path / "state"
    # A restart takes the agent about a wall second (Python, the MQTT session, the link's
    # readiness): 400 sim s at 400x, hovering leaderless; 100x keeps it realistic. The
    # issue's own scenario (300x, 10 kills) runs with FLEET_TEST_KILLS=10
    # FLEET_TEST_KILL_SPEEDUP=300 FLEET_TEST_KILL_HOURS=4.
    kills_wanted = int(os.environ.get("FLEET_TEST_KILLS", "6"))
    speedup = float(os.environ.get("FLEET_TEST_KILL_SPEEDUP", "100"))
    hours = float(os.environ.get("FLEET_TEST_KILL_HOURS", "1"))
    rng = random.Random(int(os.environ.get("FLEET_TEST_KILL_SEED", "13")))
    kills: list[tuple[int, str]] = []
    async with emulated_fleet(speedup=speedup) as fleet, Observer(mqtt_broker.url) as obs:
        start_agents(procs, fleet, mqtt_broker.url, state, speedup, hours=hours)
        agents = {i: procs.procs[i] for i in range(UAVS)}
        lives = dict.fromkeys(range(UAVS), 1)
        fc = procs.spawn("fc", *fc_argv(mqtt_broker.url, store, speedup=speedup, hours=hours))
        for _ in range(kills_wanted):

            def ready(i: int) -> bool:  # its latest life is up (and has resumed)
                err = tmp_path / f"agent{i}.err"
                return err.read_text(errors="replace").count(": ready on ") >= lives[i]

            def flying() -> int | None:
                for i in range(UAVS):
                    st = fleet.state(i)
                    if st.armed and st.relative_alt_m > 1.0 and ready(i):
                        return i
                return None

            try:
                await obs.wait_for(lambda: flying() is not None, "a vehicle in the air", 60)
            except AssertionError:
                break  # the run is over
            await asyncio.sleep(rng.uniform(0.0, 0.6))  # somewhere in its mission
            uid = flying()
            if uid is None or fc.poll() is not None:
                continue
            before = fleet.state(uid)
            agents[uid].kill()
            assert await procs.wait(agents[uid]) == -signal.SIGKILL
            kills.append(
                (uid, f"{before.relative_alt_m:.0f} m, {before.mode}, {before.soc_percent:.0f} %")
            )
            await asyncio.sleep(0.3)
            lives[uid] += 1
            agents[uid] = procs.spawn(
                f"agent{uid}",
                "agent", "--uav-id", str(uid), "--mavlink", fleet.endpoints[uid].pymavlink_url,
                "--mqtt", mqtt_broker.url, "--speedup", str(speedup), "--state-dir", str(state),
                *_experiment(),
            )  # fmt: skip
        rc = await procs.wait(fc)
        assert rc == 0, procs.log("fc")
        await procs.stop_all()
        states = [fleet.state(i) for i in range(UAVS)]
        lost = {
            i: (list(fleet.vehicles[i].history)[-12:], list(fleet.vehicles[i].mode_log)[-8:])
            for i, st in enumerate(states)
            if st.lost
        }
    assert len(kills) >= 2, kills
    assert not lost, (kills, lost)
    m = fc_result(procs, "fc")
    print(f"{len(kills)} kills: {kills}; FC: {m['orders']} orders, {m['delivered']} delivered, "
          f"{m['aborted']} aborted, {m['lost']} lost, {m['pending']} pending")  # fmt: skip
    assert m["lost"] == 0, (kills, m)
    assert m["orders"] == m["delivered"] + m["pending"]
    check_store(store, hours * 3600)
    check_reports(obs)
    for uid, _ in kills:
        agent = fc_result(procs, f"agent{uid}")  # the restarted agent's own summary
        assert agent["airborne_at_end"] == [], procs.log(f"agent{uid}")
        assert "Traceback" not in procs.log(f"agent{uid}")
        LinearSvmPolicy.from_state(json.loads((state / f"uav-{uid:02d}.json").read_text()))
        assert not (state / f"uav-{uid:02d}.mission.json.bad").exists()


@pytest.mark.asyncio
async def test_orders_submitted_over_mqtt_and_file(
    mqtt_broker: Any, procs: Procs, tmp_path: Path
) -> None:
    import aiomqtt

    store = tmp_path / "fc.sqlite"
    orders_file = tmp_path / "orders.jsonl"
    initial = (
        json.dumps({"distance_m": 1500, "mass_kg": 1.0, "request_id": "file-ok"})
        + "\n"
        + "this is not json\n"
        + json.dumps({"distance_m": 1500, "mass_kg": -2, "request_id": "file-bad"})
        + "\n"
    )
    orders_file.write_text(initial)
    async with Observer(mqtt_broker.url) as obs:
        fc = procs.spawn(
            "fc",
            "fc",
            "--mqtt",
            mqtt_broker.url,
            "--store",
            str(store),
            "--orders-file",
            str(orders_file),
            "--speedup",
            "20",
            "--hours",
            "24",
            "--json",
            *_experiment(),
        )
        await procs.wait_ready("fc")
        await obs.bus.publish(OrderRequest(distance_m=2000, mass_kg=1.5, request_id="mq-ok"))
        await obs.bus.publish(OrderRequest(distance_m=2000, mass_kg=1.5, request_id="mq-ok"))
        await obs.bus.publish(OrderRequest(distance_m=99_999, mass_kg=1.0, request_id="mq-far"))
        async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as raw:
            await raw.publish("fleet/orders/submit", b'{"distance_m": -1, "mass_kg": 1}', qos=1)
            await raw.publish("fleet/orders/submit", b"{broken", qos=1)
            await raw.publish("fleet/orders/submit", b'{"mass_kg": 1, "colour": "red"}', qos=1)
        with orders_file.open("a") as f:  # appended while running; a partial line waits
            f.write(json.dumps({"distance_m": 3000, "mass_kg": 2.0}) + "\n")
            f.write('{"distance_m": 2500, "mass_kg"')
        await obs.wait_for(lambda: len(obs.of(OrderRejected)) >= 6, "six rejections")

        def submitted() -> list[Any]:
            with OrderStore(store) as st:
                return [s for s in st.load() if s.source == "submitted"]

        await obs.wait_for(lambda: len(submitted()) >= 3, "three submitted orders")
        await asyncio.sleep(1.0)  # time for a wrong duplicate to show up
        assert fc.poll() is None, procs.log("fc")
        fc.send_signal(signal.SIGINT)
        assert await procs.wait(fc) == 130, procs.log("fc")
    rejected = obs.of(OrderRejected)
    reasons = " | ".join(r.reason for r in rejected)
    assert len(rejected) == 6, reasons
    assert "not valid JSON" in reasons
    assert "mass_kg must be >= 0" in reasons
    assert "distance_m=99999" in reasons
    assert "distance_m must be > 0" in reasons
    assert "unknown fields ['colour']" in reasons
    assert {r.request_id for r in rejected} >= {"file-bad", "mq-far"}
    subs = submitted()
    # the duplicate "mq-ok" is taken once; a line without an id is named by its offset
    assert sorted(s.request_id for s in subs) == sorted(
        ["file-ok", "mq-ok", f"file:{len(initial.encode())}"]
    )
    m = fc_result(procs, "fc")
    assert m["stopped_early"] is True
    assert m["rejected_orders"] == 6


def test_bad_flags_exit_2(tmp_path: Path) -> None:
    from fleet_controller.cli import main

    assert main(["fc", "--mqtt", "http://127.0.0.1:1"]) == 2
    assert main(["fc", "--mqtt", "mqtt://127.0.0.1:1", "--speedup", "-3"]) == 2
    argv = ["agent", "--mqtt", "mqtt://127.0.0.1:1", "--mavlink", "udpin:127.0.0.1:1"]
    assert main([*argv, "--uav-id", "9", "--uavs", "3"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["agent", "--mqtt", "mqtt://127.0.0.1:1", "--mavlink", "udpin:127.0.0.1:1"])
    assert exc.value.code == 2


@pytest.mark.slow
@pytest.mark.asyncio
@pytest.mark.parametrize("client_ids", ["default", "own"])
async def test_a_second_fc_on_the_same_prefix_is_noticed_by_both(
    mqtt_broker: Any, procs: Procs, tmp_path: Path, client_ids: str
) -> None:
    """The operator's mistake: a second ``fleet fc`` on a prefix that already has one. With
    its own client id, each FC hears the other's task announcements (ids it never issued)
    and counts them (``dropped.other_fc``). With the same default client id the two take
    the broker session from each other (each then hears only its own announcements): each
    sees its connection lost again and again right after it was made
    (``mqtt.suspected_takeovers``). Either way both say so in their logs and their counts,
    and both run to their horizon."""
    hours = 0.6
    async with emulated_fleet() as fleet:
        start_agents(procs, fleet, mqtt_broker.url, tmp_path / "state", hours=hours)
        fcs = []
        for j in range(2):
            extra = ("--client-id", f"fc-test-{j}") if client_ids == "own" else ()
            argv = fc_argv(mqtt_broker.url, tmp_path / f"fc{j}.sqlite", *extra, hours=hours)
            fcs.append(procs.spawn(f"fc{j}", *argv))
        for j, fc in enumerate(fcs):
            assert await procs.wait(fc) == 0, procs.log(f"fc{j}")
        # the agents go while their vehicles are still there, so that they land them (after
        # the fleet, an agent still flying waited out the teardown's 30 s grace)
        await procs.stop_all()
    for j in range(2):
        m = fc_result(procs, f"fc{j}")
        err = (tmp_path / f"fc{j}.err").read_text(errors="replace")
        if client_ids == "own":
            assert m["dropped"].get("other_fc", 0) > 0, (m["dropped"], procs.log(f"fc{j}"))
            assert "announced by another FC on this bus" in err and "own prefix" in err
            assert m["mqtt"]["suspected_takeovers"] == 0, m["mqtt"]
        else:
            assert m["mqtt"]["suspected_takeovers"] > 0, (m["mqtt"], procs.log(f"fc{j}"))
            assert "another client is probably connected with client id 'fleet-fc'" in err


@pytest.mark.slow
@pytest.mark.asyncio
async def test_two_fcs_each_with_its_fleet_on_its_own_prefix(
    mqtt_broker: Any, procs: Procs, tmp_path: Path
) -> None:
    """A split region: one ``fleet fc --fcs 2 --fc-index J`` per centre on its own MQTT
    prefix, its agents with the same flags, its vehicles homed at its position; each FC
    takes the orders routed to it and nothing else."""
    from energy.geo import offset_latlon
    from fleet_controller.core.region import cell_configs, region_orders

    region = ["--fcs", "2", "--fc-spacing", "5000"]
    sim = _sim().replace(fcs=((-2500.0, 0.0), (2500.0, 0.0)))
    cells = cell_configs(sim)
    home = mav_sim.DEFAULT_HOME  # CMAC, where --home is not given
    async with contextlib.AsyncExitStack() as stack:
        fcs = []
        agents: list[list[subprocess.Popen[bytes]]] = []
        for j, (east, north) in enumerate(sim.fcs):
            lat, lon = offset_latlon(home[0], home[1], north_m=north, east_m=east)
            fleet = await stack.enter_async_context(
                mav_sim.EmulatedFleet(
                    mav_sim.EmulatorConfig(
                        n_vehicles=UAVS,
                        base_port=free_udp_base_port(UAVS),
                        speedup=SPEEDUP,
                        seed=SEED + j,
                        soh=tuple(float(s) for s in fleet_soh(cells[j])),
                        energy=sim.energy,
                        params=EMULATOR_PARAMS["px4"],
                        home_lat_deg=lat,
                        home_lon_deg=lon,
                    )
                )
            )
            url = f"mqtt://{mqtt_broker.host}:{mqtt_broker.port}/fleet-fc{j}"
            agents.append([])
            for i, ep in enumerate(fleet.endpoints):
                agents[j].append(
                    procs.spawn(
                        f"fc{j}-agent{i}",
                        "agent",
                        *("--uav-id", str(i), "--mavlink", ep.pymavlink_url, "--mqtt", url),
                        *("--speedup", str(SPEEDUP), "--state-dir", str(tmp_path / f"s{j}")),
                        *("--hours", str(HOURS)),
                        *_experiment(),
                        *region,
                        *("--fc-index", str(j)),
                    )
                )
            store = tmp_path / f"fc{j}.sqlite"
            fcs.append(procs.spawn(f"fc{j}", *fc_argv(url, store, *region, "--fc-index", str(j))))
        # As an operator would: once an FC is done, its agents land at once (an agent left
        # running would fly a mission its FC never hears of).
        deadline = time.monotonic() + HANG_S
        running = set(range(len(fcs)))
        while running:
            for j in sorted(running):
                if fcs[j].poll() is not None:
                    for p in agents[j]:
                        p.send_signal(signal.SIGTERM)
                    running.discard(j)
            assert time.monotonic() < deadline, "hang: an FC did not reach its horizon"
            await asyncio.sleep(0.02)
        for j, fc in enumerate(fcs):
            assert fc.returncode == 0, procs.log(f"fc{j}")
            for p in agents[j]:
                await procs.wait(p)
        await procs.stop_all()
    orders = region_orders(sim)
    for j in range(2):
        m = fc_result(procs, f"fc{j}")
        arrivals, distances, masses, _ = orders.schedule(j)
        taken = arrivals < HOURS * 3600
        assert m["orders"] == int(np.count_nonzero(taken)), m
        with OrderStore(tmp_path / f"fc{j}.sqlite") as store:  # its very orders, none other
            stored = sorted(
                (s.order.arrival_s, s.order.distance_m, s.order.mass_kg) for s in store.load()
            )
        np.testing.assert_allclose(
            np.array(stored), np.column_stack([arrivals, distances, masses])[taken]
        )
        assert m["config"]["seed"] == cells[j].seed
        for u in m["uavs"]:
            agent = fc_result(procs, f"fc{j}-agent{u['uav_id']}")
            assert (agent["delivered"], agent["aborted"]) == (u["delivered"], u["aborted"])
    assert sum(fc_result(procs, f"fc{j}")["delivered"] for j in range(2)) > 0
