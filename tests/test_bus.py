"""The Bus conformance suite against both buses, and MQTT specifics against a real broker."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import math
import random
from collections.abc import Callable
from typing import TYPE_CHECKING

import aiomqtt
import pytest

from fleet_controller.core.errors import BusError, ConfigError
from fleet_controller.core.messages import (
    Award,
    Bid,
    DeliveryReport,
    InvalidMessage,
    Message,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.testing import check_bus
from fleet_controller.transports.bus import InProcessBus
from fleet_controller.transports.mqtt import (
    TAKEOVER_STREAK,
    Backoff,
    MqttBus,
    MqttUrl,
    parse_mqtt_url,
)

if TYPE_CHECKING:
    from conftest import Broker

_WAIT_S = 30.0  # generous; only there so that a failure cannot hang the run


async def _until(predicate: Callable[[], bool]) -> None:
    """Wait for a condition the bus reaches by itself (polled; no timing is asserted)."""
    async with asyncio.timeout(_WAIT_S):
        while not predicate():
            await asyncio.sleep(0.01)


async def _take(sub: object, n: int) -> list:
    got = []
    async with asyncio.timeout(_WAIT_S):
        async for msg in sub:  # type: ignore[attr-defined]
            got.append(msg)
            if len(got) == n:
                break
    return got


def _orders(start: int, stop: int) -> list[OrderRequest]:
    return [
        OrderRequest(distance_m=1000.0 + i, mass_kg=1.0, request_id=f"o{i}")
        for i in range(start, stop)
    ]


# -- the conformance suite --------------------------------------------------------------


@pytest.mark.asyncio
async def test_in_process_bus_conforms() -> None:
    await check_bus(InProcessBus)


@pytest.mark.asyncio
@pytest.mark.network
async def test_mqtt_bus_conforms(mqtt_broker: Broker) -> None:
    await check_bus(lambda: MqttBus(mqtt_broker.url))


class _DropsEveryTenth(InProcessBus):
    def __init__(self) -> None:
        super().__init__()
        self.seen = 0

    async def publish(self, msg: Message) -> None:
        self.seen += 1
        if self.seen % 10:
            await super().publish(msg)


class _Corrupts(InProcessBus):
    async def publish(self, msg: Message) -> None:
        if isinstance(msg, Bid):
            msg = dataclasses.replace(msg, soc_percent=50.0)
        await super().publish(msg)


@pytest.mark.asyncio
@pytest.mark.parametrize("bus", [_DropsEveryTenth, _Corrupts])
async def test_check_bus_catches_a_broken_bus(bus: type[InProcessBus]) -> None:
    with pytest.raises(AssertionError, match="check_bus round_trip"):
        await check_bus(bus, timeout_s=0.5)


# -- every message parsed, never trusted --------------------------------------------------


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: Award(task_id=1, order_id=0, uav_id=1, distance_m=math.nan), "distance_m"),
        (lambda: Award(task_id=1, order_id=0, uav_id=1, kind="decline"), "kind"),
        (lambda: Bid(task_id=True, uav_id=1, value=0.5), "task_id must be an integer"),
        (lambda: Bid(task_id=1, uav_id=-3, value=0.5), "uav_id must be >= 0"),
        (lambda: UavStatus(uav_id=0, state="charge", available=True), "state must be one of"),
        (lambda: UavStatus(uav_id=0, state="wait", available=1), "available"),
        (lambda: DeliveryReport(order_id=0, uav_id=0, outcome="delivered", time_s=1e30), "time_s"),
        (lambda: OrderRequest(distance_m=10**400, mass_kg=1), "distance_m must be <="),
        (lambda: OrderRequest(distance_m=1, mass_kg=1, request_id="\ud800"), "surrogates"),
        (lambda: OrderRequest(distance_m=1, mass_kg=1, request_id=7), "must be a string"),  # type: ignore[arg-type]
    ],
)
def test_an_invalid_message_cannot_be_built(build: Callable[[], Message], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build()


@pytest.mark.asyncio
async def test_the_in_process_bus_reads_raw_input_as_mqtt_does() -> None:
    async with InProcessBus() as bus, bus.subscribe(Bid, InvalidMessage) as sub:
        good = {"type": "bid", "task_id": 1, "uav_id": 2, "value": 0.5}
        await bus.publish(good)  # a dict is decoded like a payload
        await bus.publish(b"[" * 1000)
        await bus.publish_raw("fleet/uav/3/bid", json.dumps(good))  # UAV 2 on UAV 3's topic
        await bus.publish_raw("fleet/uav/2/bid", json.dumps({**good, "value": math.inf}))
        got = await _take(sub, 4)
    assert got[0] == Bid(task_id=1, uav_id=2, value=0.5)
    assert [g.code for g in got[1:]] == ["too_deep", "wrong_topic", "invalid"]
    assert all(isinstance(g, InvalidMessage) for g in got[1:])
    assert got[2].topic == "fleet/uav/3/bid"
    assert dict(bus.invalid) == {"too_deep": 1, "wrong_topic": 1, "invalid": 1}
    with pytest.raises(TypeError, match="not a bus message"):
        await bus.publish(42)  # type: ignore[arg-type]


@pytest.mark.asyncio
async def test_the_in_process_bus_routes_by_type_as_subscriptions_come_and_go() -> None:
    bid = Bid(task_id=1, uav_id=2, value=0.5)
    award = Award(task_id=1, order_id=1, uav_id=2)
    async with InProcessBus() as bus, bus.subscribe(Bid) as first:
        await bus.publish(bid)  # (Bid's subscribers are now known to the bus)
        async with bus.subscribe(Bid, Award) as late, bus.subscribe() as every:
            await bus.publish(bid)
            await bus.publish(award)
            assert await _take(late, 2) == [bid, award]
            assert await _take(every, 2) == [bid, award]
        await bus.publish(bid)  # the closed ones get nothing more
        assert await _take(first, 3) == [bid, bid, bid]
        assert late._queue.empty() and every._queue.empty()


@pytest.mark.asyncio
async def test_a_subscription_without_invalid_message_never_sees_bad_input() -> None:
    async with InProcessBus() as bus, bus.subscribe() as everything:
        await bus.publish(b"not json")
        marker = Award(task_id=1, order_id=1, uav_id=1)
        await bus.publish(marker)
        assert await _take(everything, 1) == [marker]


@pytest.mark.asyncio
@pytest.mark.network
async def test_a_forged_award_with_nan_never_reaches_an_agent(mqtt_broker: Broker) -> None:
    async with (
        MqttBus(mqtt_broker.url) as bus,
        bus.subscribe(Award) as agent_side,
        bus.subscribe(InvalidMessage) as bad,
        aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as raw,
    ):
        await raw.publish(
            "fleet/fc/award",
            b'{"type":"award","task_id":1,"order_id":0,"uav_id":1,"distance_m":NaN}',
            qos=1,
        )
        await raw.publish("fleet/fc/award", b"[" * 1000, qos=1)
        good = Award(task_id=2, order_id=0, uav_id=1, distance_m=1500.0, mass_kg=1.0)
        await bus.publish(good)
        assert await _take(agent_side, 1) == [good]
        got = await _take(bad, 2)
    assert [g.code for g in got] == ["invalid", "too_deep"]
    assert "distance_m must be finite" in got[0].reason
    assert bus.stats.invalid == {"invalid": 1, "too_deep": 1}


# -- URLs and configuration -------------------------------------------------------------


def test_parse_mqtt_url() -> None:
    assert parse_mqtt_url("mqtt://127.0.0.1") == MqttUrl(host="127.0.0.1")
    assert parse_mqtt_url("mqtt://f%40c@broker.local:1884/depot/north") == MqttUrl(
        host="broker.local", port=1884, username="f@c", prefix="depot/north"
    )
    assert parse_mqtt_url("mqtt://u@h:2000/").username == "u"
    assert parse_mqtt_url("mqtts://h") == MqttUrl(host="h", port=8883, tls=True)


@pytest.mark.parametrize(
    "url",
    [
        "http://127.0.0.1:1883",
        "mqtt://:1883",
        "mqtt://h:99999",
        "mqtt://h:abc",
        "mqtt://h/fleet/#",
        "mqtt://h/a//b",
        "mqtt://h/p?x=1",
    ],
)
def test_bad_mqtt_url_is_named(url: str) -> None:
    with pytest.raises(ConfigError, match="MQTT URL"):
        parse_mqtt_url(url)


@pytest.mark.parametrize(
    "url", ["ftp://fc:hunter2@h", "mqtt://fc:hunter2@h:abc", "mqtt://fc:hun/ter2@h/fleet"]
)
def test_bad_url_hides_the_password(url: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_mqtt_url(url)
    assert "hunter2" not in str(info.value)
    assert "ter2" not in str(info.value)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"qos": 2}, "qos"),
        ({"max_queued": 0}, "max_queued"),
        ({"persistent_session": True}, "client_id"),
        ({"port": 0}, "port"),
        ({"connect_timeout_s": -1}, "connect_timeout_s"),
    ],
)
def test_bad_config_is_named(kwargs: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        MqttBus("127.0.0.1", **kwargs)


def test_backoff_is_exponential_capped_and_jittered() -> None:
    exact = Backoff(initial_s=0.5, max_s=3.0, factor=2.0, jitter=0.0)
    rng = random.Random(1)
    assert [exact.delay_s(n, rng) for n in range(6)] == [0.5, 1.0, 2.0, 3.0, 3.0, 3.0]
    jittered = Backoff(initial_s=0.5, max_s=3.0, factor=2.0, jitter=0.5)
    for n in range(200):
        base = min(3.0, 0.5 * 2.0**n)
        assert base / 2 <= jittered.delay_s(n, rng) <= base
    with pytest.raises(ConfigError, match="max_s"):
        Backoff(initial_s=2.0, max_s=1.0)
    with pytest.raises(ConfigError, match="jitter"):
        Backoff(jitter=1.5)


# -- MQTT against a real broker ---------------------------------------------------------


@pytest.mark.asyncio
@pytest.mark.network
async def test_undecodable_messages_are_skipped(mqtt_broker: Broker) -> None:
    good = TaskAnnouncement(task_id=5, order_id=5, distance_m=5.0, mass_kg=0.5)
    async with (
        MqttBus(mqtt_broker.url) as bus,
        bus.subscribe(TaskAnnouncement) as sub,
        aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as raw,
    ):
        for payload in (
            b"\xff not json",
            b"[1, 2]",
            b'{"type": "task", "task_id": 1}',
            b'{"type": "task", "task_id": 1, "order_id": 1, "distance_m": -5, "mass_kg": 1}',
            b'{"type": "bid", "task_id": 1, "uav_id": 2, "value": 0.5}',  # wrong topic
            b'{"type": "nope"}',
        ):
            await raw.publish("fleet/fc/task", payload, qos=1)
        await bus.publish(good)
        assert await _take(sub, 1) == [good]
        assert bus.stats.decode_errors == 6
        assert bus.stats.invalid == {"not_utf8": 1, "not_object": 1, "invalid": 2, "wrong_type": 2}


@pytest.mark.asyncio
@pytest.mark.network
async def test_per_uav_topics_on_the_wire(mqtt_broker: Broker) -> None:
    async with (
        MqttBus(f"{mqtt_broker.url}/depot") as bus,
        aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as raw,
    ):
        await raw.subscribe("depot/uav/3/#", qos=1)
        await raw.subscribe("depot/fc/award", qos=1)
        await bus.publish(Bid(task_id=1, uav_id=4, value=0.1))
        await bus.publish(Bid(task_id=1, uav_id=3, value=0.2))
        await bus.publish(DeliveryReport(order_id=1, uav_id=3, outcome="delivered"))
        await bus.publish(Award(task_id=1, order_id=1, uav_id=3))
        got = []
        async with asyncio.timeout(_WAIT_S):
            async for m in raw.messages:
                got.append(m.topic.value)
                if len(got) == 3:
                    break
    assert got == ["depot/uav/3/bid", "depot/uav/3/report", "depot/fc/award"]


@pytest.mark.asyncio
@pytest.mark.network
async def test_credentials(make_mqtt_broker: Callable[..., Broker]) -> None:
    broker = make_mqtt_broker(users={"fc": "s3cret", "uav-1": "other"})
    async with (
        MqttBus(broker.url_for("fc"), password="s3cret") as fc,
        MqttBus(broker.url, username="uav-1", password="other") as uav,
        fc.subscribe(Bid) as bids,
    ):
        await uav.publish(Bid(task_id=1, uav_id=1, value=0.5))
        assert await _take(bids, 1) == [Bid(task_id=1, uav_id=1, value=0.5)]
    with pytest.raises(BusError, match=r"refused the credentials of user 'fc'") as info:
        async with MqttBus(broker.url_for("fc"), password="wrong"):
            pass  # pragma: no cover
    assert isinstance(info.value.__cause__, aiomqtt.MqttError)
    assert "wrong" not in str(info.value)
    with pytest.raises(BusError, match="refused the credentials of user None"):
        async with MqttBus(broker.url):
            pass  # pragma: no cover


@pytest.mark.asyncio
@pytest.mark.network
async def test_unreachable_broker_is_a_bus_error(mqtt_broker: Broker) -> None:
    mqtt_broker.stop()
    bus = MqttBus(mqtt_broker.url, connect_timeout_s=0.5, backoff=Backoff(initial_s=0.05))
    with pytest.raises(BusError, match=f"could not connect .*:{mqtt_broker.port}"):
        async with bus:
            pass  # pragma: no cover
    assert bus.stats.connect_failures >= 1
    with pytest.raises(BusError, match="not open"):
        await bus.publish(Bid(task_id=1, uav_id=1, value=0.5))


@pytest.mark.asyncio
@pytest.mark.network
async def test_reconnects_with_backoff_resubscribes_and_sends_its_queue(
    mqtt_broker: Broker,
) -> None:
    backoff = Backoff(initial_s=0.02, max_s=0.08, factor=2.0, jitter=0.0)
    bus = MqttBus(mqtt_broker.url, backoff=backoff, max_queued=5)
    async with bus, bus.subscribe(OrderRequest) as sub:
        await asyncio.to_thread(mqtt_broker.stop)
        await _until(lambda: not bus.connected and bus.stats.connect_failures >= 4)
        # exponential and capped (jitter 0): 0.02, 0.04, 0.08, 0.08, ...
        delays = list(bus.stats.backoff_s)
        assert delays[:4] == [0.02, 0.04, 0.08, 0.08]
        queued = _orders(0, 5)
        for msg in queued:
            await bus.publish(msg)
        with pytest.raises(BusError, match=r"outbox full.*max_queued=5"):
            await bus.publish(_orders(5, 6)[0])
        assert bus.queued == 5
        await asyncio.to_thread(mqtt_broker.start)
        await bus.wait_connected()
        await bus.flush(timeout_s=_WAIT_S)
        # the clean-session subscription was re-made by the bus after reconnecting
        assert await _take(sub, 5) == queued
    assert bus.stats.connects == 2
    assert bus.stats.disconnects == 1
    assert bus.stats.suspected_takeovers == 0  # the broker was away: not another client


@pytest.mark.asyncio
@pytest.mark.network
async def test_two_clients_with_one_client_id_are_told_another_has_it(
    mqtt_broker: Broker, caplog: pytest.LogCaptureFixture
) -> None:
    """The broker closes the older of two connections with one client id (in MQTT 3.1.1
    without a reason); each bus reconnects at once, closing the other's: connections lost
    again and again right after they were made. Both say so, and both keep working."""
    if mqtt_broker.kind != "mosquitto":  # amqtt closes the older once, then keeps both
        pytest.skip(f"{mqtt_broker.kind} does not close the older of two connections")
    backoff = Backoff(initial_s=0.05, max_s=0.2)

    def twin() -> MqttBus:
        return MqttBus(
            mqtt_broker.url, client_id="fleet-twin", persistent_session=True, backoff=backoff
        )

    with caplog.at_level(logging.ERROR, logger="fleet_controller.transports.mqtt"):
        async with twin() as a, twin() as b:
            await _until(lambda: min(a.stats.suspected_takeovers, b.stats.suspected_takeovers) > 0)
    for bus in (a, b):
        assert bus.stats.disconnects >= TAKEOVER_STREAK
    errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    said = "another client is probably connected with client id 'fleet-twin'"
    assert any(said in e for e in errors), errors


@pytest.mark.asyncio
@pytest.mark.network
async def test_a_subscription_made_as_the_connection_drops_waits_for_the_next_one(
    mqtt_broker: Broker,
) -> None:
    """A SUBSCRIBE on a connection the broker has just closed fails at once (paho: not
    connected) before the bus has noticed the drop. The subscription then waits for the
    next connection, which subscribes it, instead of trying the dead one again: that was a
    loop that never yielded, and two ``fleet fc`` with one client id left one of them
    spinning at 100 % CPU, never ready."""
    async with MqttBus(mqtt_broker.url, backoff=Backoff(initial_s=0.05, max_s=0.2)) as bus:
        dead = bus._client
        assert dead is not None
        calls = []

        async def refused(*args: object, **kwargs: object) -> None:
            calls.append(args)
            if len(calls) > 100:  # the old loop: give up spinning, so that the test fails
                return
            raise aiomqtt.MqttCodeError(aiomqtt.client.mqtt.MQTT_ERR_NO_CONN, "not connected")

        dead.subscribe = refused  # type: ignore[method-assign]
        dead._client.disconnect()  # paho's: the bus notices in a moment
        async with asyncio.timeout(_WAIT_S), bus.subscribe(OrderRequest) as sub:
            assert bus._client is not dead and bus.stats.connects == 2
            assert len(calls) == 1
            async with MqttBus(mqtt_broker.url, client_id="sender") as other:
                await other.publish(_orders(0, 1)[0])
                got = await _take(sub, 1)
    assert [m.request_id for m in got] == ["o0"]


@pytest.mark.asyncio
@pytest.mark.network
@pytest.mark.parametrize("broker_restarts", [False, True], ids=["fc-restart", "both-restart"])
async def test_persistent_session_gets_what_was_published_while_away(
    mqtt_broker: Broker, broker_restarts: bool
) -> None:
    if not mqtt_broker.queues_offline or (broker_restarts and not mqtt_broker.persistent):
        pytest.skip(f"{mqtt_broker.kind} does not keep this session's messages")

    def fc() -> MqttBus:
        return MqttBus(mqtt_broker.url, client_id="fc-main", persistent_session=True)

    async with fc() as bus, bus.subscribe(OrderRequest):
        pass  # the FC subscribes once, then goes away
    async with MqttBus(mqtt_broker.url) as submitter:
        for msg in _orders(0, 20):
            await submitter.publish(msg)
        await submitter.flush(timeout_s=_WAIT_S)
    if broker_restarts:
        await asyncio.to_thread(mqtt_broker.restart)
    async with fc() as bus:
        await _until(lambda: bus.stats.received == 20)  # before any subscription: held
        async with bus.subscribe(OrderRequest) as sub:
            assert await _take(sub, 20) == _orders(0, 20)


@pytest.mark.asyncio
@pytest.mark.network
async def test_broker_restart_mid_stream_loses_nothing(mqtt_broker: Broker) -> None:
    if not mqtt_broker.persistent:
        pytest.skip(f"{mqtt_broker.kind} keeps no sessions across a restart")
    backoff = Backoff(initial_s=0.02, max_s=0.2)
    total = 300
    want = {m.request_id for m in _orders(0, total)}
    async with (
        MqttBus(mqtt_broker.url, client_id="fc-restart", persistent_session=True) as fc,
        MqttBus(mqtt_broker.url, backoff=backoff) as submitter,
        fc.subscribe(OrderRequest) as sub,
    ):
        fc_backoff_check = fc.stats

        async def publish_stream() -> None:
            for i, msg in enumerate(_orders(0, total)):
                if i == 100:
                    await asyncio.to_thread(mqtt_broker.stop)
                if i == 200:
                    assert submitter.queued >= 100, "published while the broker was down"
                    await asyncio.to_thread(mqtt_broker.start)
                await submitter.publish(msg)
                if i % 10 == 0:
                    await asyncio.sleep(0)  # a stream, not one burst
            await submitter.flush(timeout_s=_WAIT_S)

        seen: list[str] = []
        async with asyncio.TaskGroup() as tg:
            tg.create_task(publish_stream(), name="test.publish_stream")
            async with asyncio.timeout(_WAIT_S):
                async for msg in sub:
                    seen.append(msg.request_id)  # type: ignore[attr-defined]
                    if set(seen) >= want:
                        break
    assert set(seen) == want
    firsts = list(dict.fromkeys(seen))
    assert firsts == sorted(firsts, key=lambda r: int(r[1:])), "per-publisher order"
    assert submitter.stats.connects == 2
    assert fc_backoff_check.connects == 2
    assert fc.stats.suspected_takeovers == submitter.stats.suspected_takeovers == 0
