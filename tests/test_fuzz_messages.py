"""Every message parsed, never trusted: fuzzing of every topic and every field, and a corpus
of malformed and forged messages against a real FC over the in-process bus and real MQTT.

What must hold whatever arrives: parsing never raises; what parses is valid (it round-trips
and SQLite takes it); the FC keeps running; every order is accounted for once; what a UAV
did is what the FC recorded; and a restart from the store is clean.
"""

from __future__ import annotations

import asyncio
import json
import math
import tempfile
from contextlib import AsyncExitStack
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from fleet_controller.core.config import SimConfig
from fleet_controller.core.fc import OrderStatus
from fleet_controller.core.messages import (
    MESSAGE_TYPES,
    InvalidMessage,
    Message,
    parse_message,
)
from fleet_controller.core.validation import MAX_PAYLOAD_BYTES, json_depth
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.runtime.fleet import LiveConfig, fleet_metrics, open_fleet
from fleet_controller.sim import fleet_soh
from fleet_controller.testing import FakeVehicle, sample_messages
from fleet_controller.transports.bus import InProcessBus, decode, topic_for
from fleet_controller.transports.store import OrderStore

CORPUS = Path(__file__).parent / "data" / "hostile_messages.jsonl"
TOPICS = [
    "fleet/fc/task",
    "fleet/fc/award",
    "fleet/orders/submit",
    "fleet/orders/rejected",
    *(f"fleet/uav/{u}/{k}" for u in (0, 1, 2, 7, 99) for k in ("bid", "report", "status")),
    "fleet/uav/x/status",
    "fleet/uav/0",
    "other/fc/task",
]
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# -- strategies -------------------------------------------------------------------------

hostile_text = st.one_of(
    st.text(max_size=40),
    st.text(alphabet=st.characters(min_codepoint=0xD800, max_codepoint=0xDFFF), max_size=3),
    st.sampled_from(["", "wait", "now", "delivered", "order", "\x00", "\ud800", "x" * 600]),
)
hostile_number = st.one_of(
    st.integers(),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1, 2**31, 2**63, 1e30, -1e30, 1e-320, -0.0]),
)
scalars = st.one_of(st.none(), st.booleans(), hostile_number, hostile_text)
json_values = st.recursive(
    scalars,
    lambda kids: st.one_of(
        st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=12,
)
FIELDS = sorted({k for m in sample_messages() for k in m.to_dict()} | {"request_id", "reason"})


def _samples() -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for m in sample_messages():
        out.setdefault(m.TYPE, m.to_dict())
    return out


SAMPLES = _samples()


def _canon(v: Any) -> Any:
    return json.loads(json.dumps(v, default=str).replace("NaN", "null"))


def _valid(msg: Message) -> None:
    """A parsed message is as good as a constructed one: it round-trips and stores."""
    again = parse_message(json.dumps(msg.to_dict()).encode())
    assert not isinstance(again, InvalidMessage), again
    assert _canon(again.to_dict()) == _canon(msg.to_dict())
    json.dumps(msg.to_dict(), allow_nan=False)  # None for "not measured", never NaN
    for k, v in msg.to_dict().items():
        if isinstance(v, str):
            v.encode("utf-8")  # SQLite and every log can take it
        if isinstance(v, float):
            assert math.isfinite(v) and abs(v) <= 1e10, (k, v)


# -- parsing never raises, and what parses is valid -----------------------------------


@FUZZ
@given(st.binary(max_size=600))
def test_any_bytes(data: bytes) -> None:
    got = parse_message(data)
    if not isinstance(got, InvalidMessage):
        _valid(got)


@FUZZ
@given(json_values)
def test_any_json_value_as_text_and_as_a_decoded_value(value: Any) -> None:
    text = json.dumps(value, default=str)  # lone surrogates become \\udxxx escapes
    for got in (parse_message(text), parse_message(text.encode()), parse_message(value)):
        if isinstance(got, InvalidMessage):
            assert got.code and got.reason
            assert len(json.dumps(got.echo)) <= 300
        else:
            _valid(got)


@FUZZ
@given(st.sampled_from(sorted(SAMPLES)), st.sampled_from(FIELDS), json_values)
@example("rejected", "request", {"": 10**24})  # found by CI: 25 digits made, not read back
def test_every_field_of_every_type(kind: str, name: str, value: Any) -> None:
    data = dict(SAMPLES[kind])
    data[name] = value
    for got in (parse_message(data), parse_message(json.dumps(data, default=str))):
        if isinstance(got, InvalidMessage):  # it says what it was, unless unreadable
            assert got.type == kind or name == "type" or got.code in ("not_json", "too_deep")
        else:
            _valid(got)


@FUZZ
@given(st.sampled_from(TOPICS), st.sampled_from(sorted(SAMPLES)), st.sampled_from(FIELDS),
       json_values)  # fmt: skip
def test_every_topic(topic: str, kind: str, name: str, value: Any) -> None:
    data = dict(SAMPLES[kind])
    data[name] = value
    got = decode(json.dumps(data, default=str).encode(), topic=topic)
    if not isinstance(got, InvalidMessage):
        assert topic_for(got) == topic  # a message only ever arrives on its own topic
        _valid(got)


@pytest.mark.parametrize(
    "payload",
    [b"[" * 100_000, b"{" * 100_000, b'{"a":' * 5000, b"[" * 9 + b"]" * 9, b"x" * 5_000_000],
    ids=["100k-brackets", "100k-braces", "5k-objects", "9-deep", "5MB"],
)
def test_deep_or_huge_payloads_are_refused_without_recursion(payload: bytes) -> None:
    got = parse_message(payload)
    assert isinstance(got, InvalidMessage)
    assert got.code in ("too_deep", "too_large")


def test_the_depth_check_skips_strings() -> None:
    assert json_depth('{"a": "[[[[[[[[[[[[", "b": ["\\"[[["]}') == 2
    assert len(b"x" * MAX_PAYLOAD_BYTES) == MAX_PAYLOAD_BYTES


def test_every_message_type_is_fuzzed() -> None:
    assert set(SAMPLES) == {m.TYPE for m in MESSAGE_TYPES}


# -- the FC under fuzz ----------------------------------------------------------------------


def _fc(store: OrderStore) -> Any:
    import numpy as np

    from fleet_controller.core.auction import WinnerRule
    from fleet_controller.core.fc import FulfilmentCentre
    from fleet_controller.runtime import FcService

    class Clock:
        speedup = 1.0

        def now(self) -> float:
            return 100.0

        async def sleep_until(self, t: float) -> None:  # pragma: no cover - not awaited
            await asyncio.sleep(0)

    empty = np.zeros(0)
    return FcService(
        FulfilmentCentre(WinnerRule.HIGHEST),
        InProcessBus(),
        Clock(),
        schedule=(empty, empty, empty, empty),
        horizon_s=1e6,
        store=store,
        roster=range(3),
        distance_range_m=(1000.0, 6000.0),
        mass_range_kg=(0.0, 5.0),
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(
        st.tuples(
            st.sampled_from(TOPICS),
            st.sampled_from(sorted(SAMPLES)),
            st.sampled_from(FIELDS),
            json_values,
        ),
        min_size=1,
        max_size=25,
    )
)
def test_the_fc_takes_anything_and_restarts_clean(inputs: list[tuple[str, str, str, Any]]) -> None:
    async def feed(store: OrderStore) -> Any:
        fc = _fc(store)
        await fc.submit({"distance_m": 2000, "mass_kg": 1, "request_id": "seed"})
        for topic, kind, name, value in inputs:
            data = dict(SAMPLES[kind])
            data[name] = value
            for item in (
                decode(json.dumps(data, default=str).encode(), topic=topic),
                decode(data, topic=topic),
            ):
                await fc.handle(item)  # never raises
        assert fc.stats.dropped["internal_error"] == 0
        fc.save_counters()
        return fc

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fc.sqlite"
        with OrderStore(path) as store:
            fc = asyncio.run(feed(store))
        with OrderStore(path) as store:
            again = _fc(store)
        assert again.fc.records == fc.fc.records
        assert again.stats.rejected_orders == fc.stats.rejected_orders
        assert again.stats.dropped == fc.stats.dropped
        for rec in again.fc.records.values():
            assert (rec.status is OrderStatus.QUEUED) == (rec.order.order_id in again.fc.queue)


# -- the corpus, against a real FC in the loop ------------------------------------------------


def corpus() -> list[tuple[str, bytes, str, bool]]:
    """(topic after the prefix, payload, note, parses): the file plus ones too big for it."""
    out = []
    for line in CORPUS.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        e = json.loads(line)
        payload = bytes.fromhex(e["payload_hex"]) if "payload_hex" in e else e["payload"].encode()
        out.append((e["topic"], payload, e["note"], e["parses"]))
    big = b'{"distance_m": 2000, "mass_kg": 1, "note": "' + b"x" * 5_000_000 + b'"}'
    out += [
        ("orders/submit", b"[" * 100_000 + b"]" * 100_000, "100,000-deep brackets", False),
        ("orders/submit", big, "a 5 MB order", False),
        ("uav/0/report", b"{" * 100_000, "100,000 braces on a report topic", False),
    ]
    return out


def test_the_corpus_holds_issue_9_and_more() -> None:
    entries = corpus()
    assert sum("issue 9" in note for _, _, note, _ in entries) >= 12
    assert len(entries) >= 80
    for topic, payload, note, parses in entries:
        got = decode(payload, topic=f"fleet/{topic}")
        assert isinstance(got, InvalidMessage) is not parses, (note, got)
        if isinstance(got, InvalidMessage):
            assert len(json.dumps(got.echo)) <= 300 and len(got.reason) <= 512


async def _run_with_attacker(tmp_path: Path, *, mqtt: Any = None) -> None:
    sim = SimConfig(uavs=3, tau_min=5.0, seed=11, xi=0.55)
    speedup = 600.0 if mqtt is not None else 1500.0
    hours = 1.5
    clock = ScaledClock(speedup)
    store_path = tmp_path / "fc.sqlite"
    cfg = LiveConfig(sim=sim, hours=hours, speedup=speedup, store_path=str(store_path))
    soh = fleet_soh(sim)
    entries = corpus()
    async with AsyncExitStack() as stack:
        vehicles = [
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
        bus = None if mqtt is not None else InProcessBus()
        raw = None
        if mqtt is not None:
            import aiomqtt

            raw = await stack.enter_async_context(aiomqtt.Client(mqtt.host, mqtt.port))
        async with open_fleet(
            cfg,
            bus=bus,
            mqtt_url=None if mqtt is None else mqtt.url,
            vehicles=vehicles,
            clock=clock,
        ) as run:
            fc = run.fc
            assert fc is not None

            async def attack() -> None:
                for round_ in range(3):
                    for topic, payload, _, _ in entries:
                        if raw is not None:
                            await raw.publish(f"fleet/{topic}", payload, qos=1)
                        else:
                            assert isinstance(bus, InProcessBus)
                            await bus.publish_raw(f"fleet/{topic}", payload)
                        await asyncio.sleep(0.002 * (round_ + 1))

            attacker = asyncio.create_task(attack(), name="test.attacker")
            await asyncio.wait_for(run.wait(), 180)
            await attacker
        m = fleet_metrics(run)
    assert m["stopped_early"] is False  # the FC ran to its horizon
    assert fc.stats.dropped["internal_error"] == 0
    assert m["orders"] == m["delivered"] + m["pending"]
    assert m["delivered"] > 0
    for u in m["uavs"]:  # what each agent did is what the FC recorded: nothing forged counted
        counts = fc.uav_counts([u["uav_id"]])[u["uav_id"]]
        assert (u["delivered"], u["aborted"]) == (counts["delivered"], counts["aborted"]), u
    assert (
        sum(1 for r in fc.fc.records.values() if r.status is OrderStatus.DELIVERED)
        == (m["delivered"])
    )
    submitted = [r for r in fc.request_ids if r == "corpus-ok"]
    assert submitted == ["corpus-ok"]  # taken once, however often it came
    assert m["rejected_orders"] >= 3 * 30
    assert m["dropped"]["unknown_uav"] >= 3
    with OrderStore(store_path) as store:  # a restart from the store is clean
        again = _fc(store)
        assert again.fc.records == fc.fc.records
        assert (again.stats.aborted, again.stats.lost, again.stats.rejected_orders) == (
            fc.stats.aborted,
            fc.stats.lost,
            fc.stats.rejected_orders,
        )


@pytest.mark.asyncio
async def test_corpus_against_the_fc_in_process(tmp_path: Path) -> None:
    await _run_with_attacker(tmp_path)


@pytest.mark.asyncio
@pytest.mark.network
async def test_corpus_against_the_fc_over_mqtt(tmp_path: Path, mqtt_broker: Any) -> None:
    await _run_with_attacker(tmp_path, mqtt=mqtt_broker)
