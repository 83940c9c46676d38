"""The asyncio runtime with in-memory vehicles: missions, aborts, faults, persistence."""

from __future__ import annotations

import asyncio
import contextlib
import io
import itertools
import json
from contextlib import AsyncExitStack

import pytest

from fleet_controller.core.agent import UavState
from fleet_controller.core.config import SimConfig
from fleet_controller.core.messages import Award, Bid, BidKind, DeliveryReport, Message, UavStatus
from fleet_controller.runtime import AgentService
from fleet_controller.runtime.clock import ScaledClock, VirtualClock
from fleet_controller.runtime.live import LiveConfig, LiveRun, run_live
from fleet_controller.sim import build_agents, fleet_soh
from fleet_controller.testing import FakeVehicle
from fleet_controller.transports.bus import InProcessBus

pytestmark = pytest.mark.asyncio


class TapBus(InProcessBus):
    """The in-process bus, recording every message; optionally dropping some bids."""

    def __init__(self, drop_bid_every: int = 0) -> None:
        super().__init__()
        self.log: list[Message] = []
        self.drop_bid_every = drop_bid_every
        self._bids = 0
        self.dropped = 0

    async def publish(self, msg: Message) -> None:
        if isinstance(msg, Bid) and msg.kind is not BidKind.DECLINE and self.drop_bid_every:
            self._bids += 1
            if self._bids % self.drop_bid_every == 0:
                self.dropped += 1
                return  # lost on the way
        self.log.append(msg)
        await super().publish(msg)


async def fake_run(
    sim: SimConfig,
    *,
    hours: float,
    speedup: float = 1500.0,
    bus: InProcessBus | None = None,
    prepare=None,
    on_start=None,
    clock: ScaledClock | VirtualClock | None = None,
    **live,
) -> tuple[dict, list[FakeVehicle]]:
    clock = clock or ScaledClock(speedup)
    soh = fleet_soh(sim)
    async with AsyncExitStack() as stack:
        vs = [
            await stack.enter_async_context(
                FakeVehicle(
                    uav_id=i,
                    clock=clock,
                    soh=float(soh[i]),
                    energy=sim.energy,
                    telemetry_period_s=0.004,
                )
            )
            for i in range(sim.uavs)
        ]
        if prepare is not None:
            prepare(vs)
        cfg = LiveConfig(sim=sim, hours=hours, speedup=speedup, **live)
        m = await _within(run_live(cfg, vehicles=vs, clock=clock, bus=bus, on_start=on_start))
    return m, vs


async def _within(coro, timeout_s: float = 120.0):
    """``coro``'s result, or a failure naming where every task was at ``timeout_s``. (Not
    ``wait_for``: it waits for the cancelled run to finish, and once, in a loaded CI run,
    a run here was still waiting after four minutes, with no trace of where.)"""
    task = asyncio.ensure_future(coro)
    done, _ = await asyncio.wait({task}, timeout=timeout_s)
    if done:
        return task.result()
    stacks = []
    for t in asyncio.all_tasks():
        out = io.StringIO()
        t.print_stack(limit=8, file=out)
        stacks.append(out.getvalue())
    task.cancel()
    raise AssertionError(f"no result in {timeout_s:g} s; the tasks:\n" + "\n".join(stacks))


def _accounted(m: dict) -> None:
    assert m["orders"] == m["delivered"] + m["pending"]


async def test_fleet_delivers_and_aborts_at_the_right_soc() -> None:
    """Aborts happen when the true SoC is at the threshold, not a sample later.

    The threshold is ``xi * SoC_takeoff`` plus the landing reserve (a few seconds of flight).
    On the virtual clock: the latency measured is the design's, not a busy machine's (on a
    real clock at 600x a 16 ms stall under CI load made one abort 1.1 % late).
    """
    clock = VirtualClock(600.0)  # its own event loop, so in a thread of its own
    await asyncio.to_thread(clock.run, _aborts_at_the_right_soc(clock))


async def _aborts_at_the_right_soc(clock: VirtualClock) -> None:
    sim = SimConfig(uavs=5, tau_min=6.0, seed=3, xi=0.55)
    bus = TapBus()
    holder: dict[str, LiveRun] = {}
    gaps: list[float] = []
    reserves: list[float | None] = []  # threshold used minus the paper's, per abort

    async def watch() -> None:
        while "run" not in holder:
            await asyncio.sleep(0.01)
        run = holder["run"]
        async with bus.subscribe(DeliveryReport) as sub:
            async for r in sub:
                if r.outcome == "aborted":
                    s = run.agents[r.uav_id]
                    truth = s.vehicle.battery_model.soc_percent
                    paper = s.agent.xi * s.agent.attempt.soc_takeoff_percent
                    used = s.abort_threshold_percent
                    reserves.append(None if used is None else used - paper)
                    gaps.append(truth - (paper if used is None else used))

    task = asyncio.create_task(watch())
    # 600x: at higher speedups a few ms of event-loop latency on a busy machine are many sim
    # seconds of hovering, more than a low-SoC flight's margin.
    m, vs = await fake_run(
        sim, hours=2.0, bus=bus, on_start=lambda r: holder.update(run=r), clock=clock
    )
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task  # an error inside the watcher fails the test here
    assert m["delivered"] > 3 and m["lost"] == 0
    _accounted(m)
    assert gaps, "no abort happened"
    assert all(r is not None and 0.0 <= r < 1.5 for r in reserves), reserves  # landing reserve
    # the abort is acted on within ~1 s of sim time of the crossing (0.12 %/s at worst)
    assert max(abs(g) for g in gaps) < 0.15, gaps
    assert all(not v.lost for v in vs)


async def test_flying_vehicles_stream_fast_and_slow_down_back_at_the_fc() -> None:
    """Telemetry at the flight rates from take-off to the landing, then at the ground
    rates: a fleet that charges does not stream as if it flew (500 vehicles at 50 Hz
    battery each are 25,000 messages per wall second)."""
    clock = VirtualClock(300.0)
    await asyncio.to_thread(clock.run, _rates_follow_the_flight(clock))


async def _rates_follow_the_flight(clock: VirtualClock) -> None:
    sim = SimConfig(uavs=3, tau_min=10.0, seed=2)
    seen: list[tuple[int, str, float]] = []

    def spy(vs: list[FakeVehicle]) -> None:
        for v in vs:
            real = v.set_telemetry_rate

            async def record(kind: str, rate_hz: float, v=v, real=real) -> None:
                seen.append((v.uav_id, kind, rate_hz))
                await real(kind, rate_hz)

            v.set_telemetry_rate = record  # type: ignore[method-assign]

    m, vs = await fake_run(
        sim, hours=1.0, clock=clock, speedup=300.0, prepare=spy, flight_rates_hz=(40.0, 8.0)
    )
    assert m["delivered"] >= 1
    # 300x: back at the FC a battery sample per 30 sim s is 10 Hz; position, status 1 Hz
    landed = 0
    for v in vs:
        asked = {
            kind: [r for u, k, r in seen if u == v.uav_id and k == kind]
            for kind in ("battery", "position", "status")
        }
        flights = len(asked["battery"][::2])
        for kind, (fast, slow) in {
            "battery": (40.0, 10.0),
            "position": (8.0, 1.0),
            "status": (8.0, 1.0),
        }.items():
            # each take-off asks for the flight rate, each landing for the ground rate
            assert asked[kind] == [fast, slow] * (len(asked[kind]) // 2) + [fast] * (
                len(asked[kind]) % 2
            ), (kind, asked)
            assert len(asked[kind][::2]) == flights, asked
        landed += len(asked["battery"][1::2])
    assert landed >= 1, seen  # a flight ended at the FC during the run


async def test_rate_requests_unanswered_on_every_try_are_sent_again(monkeypatch) -> None:
    """A flight whose rate requests were all lost would fly at the ground's rates; the
    agent asks again until the vehicle answers, and only for the rates wanted last."""
    import fleet_controller.runtime.agent_service as agent_service

    monkeypatch.setattr(agent_service, "RATE_RETRY_S", 0.05)
    sim = SimConfig(uavs=1, seed=0)
    clock = ScaledClock(1.0)
    async with FakeVehicle(uav_id=0, clock=clock) as v:
        svc = AgentService(build_agents(sim, fleet_soh(sim))[0], v, InProcessBus(), clock)
        v.never_ack("set_telemetry_rate")
        async with asyncio.TaskGroup() as tg:
            svc._tg = tg
            await svc._rates((40.0, 8.0))  # the take-off's: every try lost
            assert v.rates_hz.get("battery") != 40.0
            await svc._rates((10.0, 1.0))  # landed before any was answered
            v.heal()
            async with asyncio.timeout(30):  # only against a hang
                while v.rates_hz != {"battery": 10.0, "position": 1.0, "status": 1.0}:
                    await asyncio.sleep(0.01)
            await asyncio.sleep(0.2)  # the take-off's rates are not sent after the landing's
            assert v.rates_hz == {"battery": 10.0, "position": 1.0, "status": 1.0}
            sent = [args for _, name, args in v.commands if name == "set_telemetry_rate"]
            assert sent[-3:] == [("battery", 10.0), ("position", 1.0), ("status", 1.0)]


async def test_a_lost_bid_never_makes_two_uavs_take_one_order() -> None:
    sim = SimConfig(uavs=6, tau_min=4.0, seed=5, xi=0.55)
    bus = TapBus(drop_bid_every=3)
    m, _ = await fake_run(sim, hours=2.0, bus=bus)
    assert bus.dropped > 5
    holder: dict[int, int] = {}  # order -> UAV holding it
    for msg in bus.log:
        if isinstance(msg, Award):
            assert msg.order_id not in holder, f"order {msg.order_id} awarded twice"
            holder[msg.order_id] = msg.uav_id
        elif (
            isinstance(msg, DeliveryReport)
            and msg.outcome
            in (
                "delivered",
                "returned",
                "released",
                "lost",
            )
            and (msg.outcome == "delivered" or holder.get(msg.order_id) == msg.uav_id)
        ):
            holder.pop(msg.order_id, None)
    assert m["delivered"] > 0
    _accounted(m)


async def test_vehicle_whose_heartbeats_stop_is_withdrawn() -> None:
    sim = SimConfig(uavs=3, tau_min=5.0, seed=1, xi=0.55)
    bus = TapBus()
    m, _ = await fake_run(sim, hours=1.0, bus=bus, prepare=lambda vs: vs[0].stop_heartbeats())
    assert any(w[1] == 0 for w in m["withdrawn"]), m["withdrawn"]
    assert not any(isinstance(x, Award) and x.uav_id == 0 for x in bus.log)
    statuses = [x for x in bus.log if isinstance(x, UavStatus) and x.uav_id == 0]
    assert statuses and not any(s.available for s in statuses)
    assert "heartbeat" in statuses[-1].reason
    assert m["delivered"] > 0


async def test_command_never_acked_fails_cleanly_and_the_order_goes_back() -> None:
    sim = SimConfig(uavs=2, tau_min=5.0, seed=2, xi=0.55)
    bus = TapBus()
    m, vs = await fake_run(sim, hours=1.5, bus=bus, prepare=lambda vs: vs[1].never_ack("arm"))
    released = [x for x in bus.log if isinstance(x, DeliveryReport) and x.outcome == "released"]
    assert released and all(r.uav_id == 1 for r in released)
    assert not vs[1].armed
    # the order UAV 1 gave back went to UAV 0, and UAV 1 stood down (no second award)
    given_back = released[0].order_id
    awards = [x for x in bus.log if isinstance(x, Award)]
    assert any(a.order_id == given_back and a.uav_id == 0 for a in awards)
    # UAV 1 stood down for its fault cooldown (1800 s) before it could win again
    assert sum(a.uav_id == 1 for a in awards) == len(released)
    assert all(b.time_s - a.time_s >= 1800.0 for a, b in itertools.pairwise(released))
    assert m["delivered"] + m["aborted"] > 0
    _accounted(m)


async def test_policy_is_saved_after_every_update_and_resumed(tmp_path) -> None:
    sim = SimConfig(uavs=3, tau_min=5.0, seed=4, xi=0.55)
    m, _ = await fake_run(sim, hours=1.5, state_dir=str(tmp_path))
    files = sorted(tmp_path.glob("uav-*.json"))
    assert files and m["delivered"] + m["aborted"] > 0
    state = json.loads(files[0].read_text())
    uid = int(files[0].stem.split("-")[1])
    agent = build_agents(sim, fleet_soh(sim))[uid]
    svc = AgentService(
        agent, FakeVehicle(uav_id=uid), InProcessBus(), ScaledClock(1), state_path=files[0]
    )
    assert svc.agent.policy.get_state() == state
    assert state["n_updates"] >= 1


async def test_bad_submitted_orders_are_rejected_with_a_reason(tmp_path) -> None:
    orders = tmp_path / "orders.jsonl"
    orders.write_text(
        "\n".join(
            [
                json.dumps({"distance_m": 2000, "mass_kg": 1.0, "request_id": "ok"}),
                json.dumps({"distance_m": -5, "mass_kg": 1.0, "request_id": "neg"}),
                json.dumps({"distance_m": 2000, "mass_kg": 99, "request_id": "heavy"}),
                "this is not json",
                json.dumps({"mass_kg": 1.0}),
            ]
        )
        + "\n"
    )
    sim = SimConfig(uavs=2, tau_min=30.0, seed=0, xi=0.55)
    bus = TapBus()
    m, _ = await fake_run(sim, hours=0.5, bus=bus, orders_file=str(orders))
    rejected = [x for x in bus.log if x.TYPE == "rejected"]
    assert m["rejected_orders"] == 4 == len(rejected)
    reasons = " ".join(r.reason for r in rejected)
    assert "distance_m" in reasons and "mass_kg" in reasons
    assert m["orders"] >= 2  # the generated one at t = 0 and the good submitted one


async def test_reservations_fly_in_the_loop_and_never_hold_a_parcel_forever() -> None:
    """Sec. 5.4 in the runtime: reservation awards, then take-off or release, never stuck."""
    sim = SimConfig(uavs=4, tau_min=3.0, seed=7, xi=0.55, strategy="reservation")
    bus = TapBus()
    holder: dict[str, LiveRun] = {}
    m, _ = await fake_run(sim, hours=2.0, bus=bus, on_start=lambda r: holder.update(run=r))
    reserved = [x for x in bus.log if isinstance(x, Award) and x.kind == "reservation"]
    assert reserved, "no reservation was won"
    run = holder["run"]
    end_s = m["sim_hours"] * 3600.0
    flown = {x.order_id for x in bus.log if isinstance(x, DeliveryReport)}
    assert any(a.order_id in flown for a in reserved)  # reserved parcels do get flown
    for s in run.agents:  # nobody still waits for a reservation past its deadline
        if s.agent.state is UavState.PREPARE:
            assert s.agent.reserved_until_s >= end_s - 120.0
    _accounted(m)


@pytest.mark.asyncio
async def test_vehicle_clocks_off_the_speedup_are_named(caplog: pytest.LogCaptureFixture) -> None:
    import dataclasses

    from fleet_controller.core.vehicle import PositionSample
    from fleet_controller.runtime.fleet import check_vehicle_clocks

    @dataclasses.dataclass
    class Ticking:  # a vehicle whose clock runs at ``rate`` times the wall clock
        uav_id: int
        rate: float
        position: PositionSample | None = None

        async def tick(self) -> None:
            loop = asyncio.get_running_loop()
            t0 = loop.time()
            while True:
                t = (loop.time() - t0) * self.rate
                self.position = PositionSample(
                    lat_deg=-35.0, lon_deg=149.0, alt_amsl_m=0.0, relative_alt_m=0.0, time_s=t
                )
                await asyncio.sleep(0.02)

    vehicles = [Ticking(0, 10.0), Ticking(1, 200.0)]
    tasks = [asyncio.create_task(v.tick()) for v in vehicles]
    try:
        with caplog.at_level("WARNING"):
            rates = await check_vehicle_clocks(vehicles, 200.0)  # type: ignore[arg-type]
    finally:
        for t in tasks:
            t.cancel()
    assert rates[0] == pytest.approx(10.0, rel=0.3) and rates[1] == pytest.approx(200.0, rel=0.3)
    warned = [r.getMessage() for r in caplog.records if "its clock runs at" in r.getMessage()]
    assert len(warned) == 1 and warned[0].startswith("UAV 0:") and "--speedup 200" in warned[0]
