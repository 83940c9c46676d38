"""The FC's SQLite order store: durability under SIGKILL, restore, idempotence, validation."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fleet_controller.core.auction import WinnerRule
from fleet_controller.core.errors import FleetError
from fleet_controller.core.fc import FulfilmentCentre, OrderRecord
from fleet_controller.core.messages import Bid, BidKind, OrderRequest
from fleet_controller.core.orders import Order
from fleet_controller.transports.store import (
    OrderStore,
    StoredOrder,
    StoreError,
    validate_order_request,
)

_WAIT_S = 30.0  # generous; only there so that a broken child cannot hang the run


def _order(i: int) -> Order:
    return Order(
        order_id=i,
        arrival_s=60.0 * i + 0.125,
        distance_m=1000.0 + 37.5 * i,
        mass_kg=0.5 + (i % 9) / 2,
        bearing_deg=(29.0 * i) % 360,
    )


@pytest.fixture
def store(tmp_path: Path):
    with OrderStore(tmp_path / "orders.db") as s:
        yield s


def test_add_get_load(store: OrderStore) -> None:
    assert store.add(_order(0)) is True
    assert store.add(_order(1), "submitted", request_id="web-1") is True
    assert len(store) == 2
    assert store.get(1) == StoredOrder(
        order=_order(1), status="queued", source="submitted", request_id="web-1"
    )
    assert store.get(5) is None
    assert [s.order for s in store.load()] == [_order(0), _order(1)]


def test_re_adding_is_idempotent_and_a_conflict_names_the_id(store: OrderStore) -> None:
    store.add(_order(3))
    store.set_status(3, "allocated", uav_id=2)
    assert store.add(_order(3)) is False  # a retried add after a crash: no-op
    assert store.get(3).status == "allocated"  # type: ignore[union-attr]
    other = Order(order_id=3, arrival_s=1.0, distance_m=2000.0, mass_kg=1.0)
    with pytest.raises(StoreError, match=r"order 3 is already stored with different") as info:
        store.add(other)
    assert info.value.order_id == 3
    assert isinstance(info.value, FleetError)
    with pytest.raises(StoreError, match="order 3"):
        store.add(_order(3), "submitted")
    assert len(store) == 1


def test_set_status_keeps_what_it_is_not_given(store: OrderStore) -> None:
    store.add(_order(4))
    store.set_status(4, "allocated", uav_id=7)
    store.set_status(4, "allocated", attempts=1)  # aborted, on its way back with UAV 7
    assert (store.get(4).uav_id, store.get(4).attempts) == (7, 1)  # type: ignore[union-attr]
    store.set_status(4, "queued")
    assert store.get(4).uav_id is None  # type: ignore[union-attr]
    store.set_status(4, "delivered", uav_id=2, delivered_s=1234.5)
    got = store.get(4)
    assert (got.status, got.uav_id, got.attempts, got.delivered_s) == ("delivered", 2, 1, 1234.5)  # type: ignore[union-attr]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"order_id": 99, "status": "queued"}, "no order 99"),
        ({"order_id": 4, "status": "lost"}, "status must be one of"),
        ({"order_id": 4, "status": "allocated"}, "needs a uav_id"),
        ({"order_id": 4, "status": "delivered"}, "delivered_s"),
        ({"order_id": 4, "status": "queued", "attempts": -1}, "attempts"),
    ],
)
def test_bad_status_changes(store: OrderStore, kwargs: dict, match: str) -> None:
    store.add(_order(4))
    with pytest.raises((StoreError, ValueError), match=match):
        store.set_status(**kwargs)
    assert store.get(4).status == "queued"  # type: ignore[union-attr]


def test_meta(store: OrderStore, tmp_path: Path) -> None:
    assert store.get_meta("seed") is None
    assert store.get_meta("seed", 7) == 7
    store.set_meta("run", {"start_wall": 1.7e9, "speedup": 200.0, "config_hash": "ab12"})
    store.add(_order(0), meta={"next_generated": 1})
    with pytest.raises(ValueError, match="not JSON-able"):
        store.set_meta("bad", math.nan)
    store.close()
    with OrderStore(tmp_path / "orders.db") as again:
        assert again.meta() == {
            "next_generated": 1,
            "run": {"start_wall": 1.7e9, "speedup": 200.0, "config_hash": "ab12"},
        }


def test_add_and_meta_roll_back_together(store: OrderStore) -> None:
    store.add(_order(0))
    with pytest.raises(StoreError):
        store.add(Order(order_id=0, arrival_s=9, distance_m=9, mass_kg=9), meta={"n": 1})
    assert store.get_meta("n") is None


def test_not_an_order_store(tmp_path: Path) -> None:
    bad = tmp_path / "junk.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError, match=r"junk\.db"):
        OrderStore(bad)


# -- restore ----------------------------------------------------------------------------


def _run_fc(store: OrderStore) -> FulfilmentCentre:
    """An FC that allocates, aborts (and requeues), reserves and delivers, saving as it goes."""
    fc = FulfilmentCentre(WinnerRule.HIGHEST)
    for i in range(12):
        fc.add_order(_order(i))
        store.add(_order(i))
    t = 0.0

    def auction(uav: int, kind: BidKind = BidKind.NOW) -> int:
        nonlocal t
        t += 2.0
        task = fc.announce(t, uavs_at_fc=3)
        assert task is not None
        fc.resolve(task, [Bid(task_id=task.task_id, uav_id=uav, value=1.0, kind=kind)])
        store.save(fc.records[task.order_id])
        return task.order_id

    a = auction(1)
    b = auction(2)
    c = auction(3, BidKind.RESERVATION)
    fc.delivered(a, 900.0, 1)
    store.save(fc.records[a])
    fc.aborted(b, 700.0, 2)  # aborted: still with UAV 2 on its way back
    store.save(fc.records[b])
    d = auction(4)
    fc.aborted(d, 800.0, 4)
    fc.requeue(d, 950.0)  # back in the queue, in its original place
    store.save(fc.records[d])
    e = auction(5)
    fc.delivered(e, 1500.0, 5)
    store.save(fc.records[e])
    statuses = {r.status for r in fc.records.values()}
    assert statuses == {"queued", "allocated", "reserved", "delivered"}, statuses
    assert c in fc.records
    return fc


def test_restore_into_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "fc.db"
    with OrderStore(path) as store:
        before = _run_fc(store)
    with OrderStore(path) as store:
        after = FulfilmentCentre(WinnerRule.HIGHEST)
        assert store.restore_into(after) == 12
        assert after.records == before.records
        assert after.queue.ids() == before.queue.ids()
        assert store.restore_into(after) == 0  # twice: nothing duplicated
        assert after.records == before.records
        assert after.queue.ids() == before.queue.ids()
        assert after.pending_ids() == before.pending_ids()
        # the restored FC goes on advertising its oldest queued order
        task = after.announce(10_000.0, uavs_at_fc=1)
        assert task is not None and task.order_id == before.queue.ids()[0]


def test_restore_into_refuses_a_different_order(tmp_path: Path) -> None:
    with OrderStore(tmp_path / "fc.db") as store:
        store.add(_order(0))
        fc = FulfilmentCentre(WinnerRule.HIGHEST)
        fc.add_order(Order(order_id=0, arrival_s=5.0, distance_m=5.0, mass_kg=5.0))
        with pytest.raises(StoreError, match="order 0"):
            store.restore_into(fc)


# -- SIGKILL ----------------------------------------------------------------------------

_WRITER = textwrap.dedent(
    """
    import sys
    from fleet_controller.core.orders import Order
    from fleet_controller.transports.store import OrderStore

    path, total = sys.argv[1], int(sys.argv[2])
    with OrderStore(path) as store:
        i = store.get_meta("next_generated", 0)
        if i > 0:  # the order in flight when we were killed may or may not be there
            i -= 1
        for i in range(i, total):
            o = Order(order_id=i, arrival_s=60.0 * i + 0.125, distance_m=1000.0 + 37.5 * i,
                      mass_kg=0.5 + (i % 9) / 2, bearing_deg=(29.0 * i) % 360)
            store.add(o, "generated", meta={"next_generated": i + 1})
            if i % 3 == 0:
                store.set_status(i, "allocated", uav_id=i % 5)
            print("ack", i, flush=True)
    print("done", flush=True)
    """
)


def _writer(path: Path, total: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path), str(total)],
        stdout=subprocess.PIPE,
        text=True,
    )


def test_sigkill_loses_no_acknowledged_order(tmp_path: Path) -> None:
    path = tmp_path / "killed.db"
    total = 400
    child = _writer(path, total)
    acked: list[int] = []
    try:
        assert child.stdout is not None
        for line in child.stdout:
            acked.append(int(line.split()[1]))
            if len(acked) == 60:
                child.send_signal(signal.SIGKILL)  # mid-way, between or inside commits
                break
        rest, _ = child.communicate(timeout=_WAIT_S)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=_WAIT_S)
    assert child.returncode == -signal.SIGKILL
    acked += [int(x.split()[1]) for x in rest.splitlines() if x.startswith("ack")]
    with OrderStore(path) as store:
        stored = {s.order.order_id: s for s in store.load()}
        for i in acked:
            assert stored[i].order == _order(i), f"acknowledged order {i}"
            if i % 3 == 0:
                assert (stored[i].status, stored[i].uav_id) == ("allocated", i % 5)
        assert set(stored) - set(acked) <= {max(acked) + 1}  # at most the one in flight
        assert store.get_meta("next_generated") in (max(acked) + 1, max(acked) + 2)
    # a restarted writer resumes, re-adding the one in flight idempotently
    again = _writer(path, total)
    out, _ = again.communicate(timeout=_WAIT_S)
    assert again.returncode == 0 and out.endswith("done\n")
    with OrderStore(path) as store:
        rows = store.load()
        assert [s.order for s in rows] == [_order(i) for i in range(total)]  # each once
        assert store.get_meta("next_generated") == total


# -- submitted orders -------------------------------------------------------------------


def test_valid_order_requests() -> None:
    assert validate_order_request({"distance_m": 1500, "mass_kg": 2.5}) == OrderRequest(
        distance_m=1500.0, mass_kg=2.5
    )
    line = json.dumps(
        {"type": "order", "distance_m": 2e3, "mass_kg": 0, "bearing_deg": 90, "request_id": "x"}
    )
    assert validate_order_request(line) == OrderRequest(
        distance_m=2000.0, mass_kg=0.0, bearing_deg=90.0, request_id="x"
    )
    assert isinstance(
        validate_order_request(
            b'{"distance_m": 6000, "mass_kg": 5}',
            distance_range_m=(1000, 6000),
            mass_range_kg=(0.5, 5),
        ),
        OrderRequest,
    )


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        ("{not json", "not valid JSON"),
        (b"\xff\xfe", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        (None, "JSON object"),
        ({"mass_kg": 1}, "missing field 'distance_m'"),
        ({"distance_m": 1000}, "missing field 'mass_kg'"),
        ({"distance_m": "1000", "mass_kg": 1}, "distance_m must be a number, got '1000'"),
        ({"distance_m": True, "mass_kg": 1}, "distance_m must be a number, got True"),
        ({"distance_m": None, "mass_kg": 1}, "distance_m must be a number"),
        ({"distance_m": [1], "mass_kg": 1}, "distance_m must be a number"),
        ({"distance_m": 1000, "mass_kg": {"kg": 1}}, "mass_kg must be a number"),
        ('{"distance_m": NaN, "mass_kg": 1}', "distance_m must be finite, got nan"),
        ('{"distance_m": 1000, "mass_kg": Infinity}', "mass_kg must be finite, got inf"),
        ({"distance_m": 1000, "mass_kg": 1, "bearing_deg": -math.inf}, "bearing_deg"),
        ({"distance_m": -5, "mass_kg": 1}, "distance_m must be > 0, got -5"),
        ({"distance_m": 0, "mass_kg": 1}, "distance_m must be > 0"),
        ({"distance_m": 1000, "mass_kg": -0.1}, "mass_kg must be >= 0, got -0.1"),
        ({"distance_m": 1000, "mass_kg": 1, "request_id": 7}, "request_id must be a string"),
        ({"distance_m": 1000, "mass_kg": 1, "colour": "red"}, "unknown fields ['colour']"),
        ({"type": "bid", "distance_m": 1000, "mass_kg": 1}, "type must be 'order'"),
        ({"distance_m": 9000, "mass_kg": 1}, "distance_m=9000 is outside the range [1000, 6000]"),
        ({"distance_m": 2000, "mass_kg": 0.1}, "mass_kg=0.1 is outside the range [0.5, 5]"),
    ],
)
def test_invalid_order_requests_give_a_reason(data: object, reason: str) -> None:
    got = validate_order_request(data, distance_range_m=(1000, 6000), mass_range_kg=(0.5, 5))
    assert isinstance(got, str)
    assert reason in got


def test_save_and_write_meta_commit_meta_with_the_order(store: OrderStore) -> None:
    fc = FulfilmentCentre(WinnerRule.HIGHEST)
    fc.add_order(_order(0))
    store.add(_order(0))
    task = fc.announce(2.0, uavs_at_fc=1)
    assert task is not None
    fc.resolve(task, [Bid(task_id=task.task_id, uav_id=3, value=1.0)])
    store.save(fc.records[0], meta={"awards": 1, "dropped": {"duplicate": 2}})
    store.write_meta({"a": 1, "b": [1, 2]})
    assert store.meta() == {"awards": 1, "dropped": {"duplicate": 2}, "a": 1, "b": [1, 2]}
    with pytest.raises(StoreError):  # an unknown order: neither the row nor the meta
        store.save(_record(9), meta={"x": 1})
    assert store.get_meta("x") is None


def _record(i: int) -> OrderRecord:
    return OrderRecord(order=_order(i))


def test_nothing_unvalidated_reaches_sqlite(store: OrderStore) -> None:
    with pytest.raises(ValueError, match="not valid Unicode"):
        store.add(_order(0), "submitted", request_id="\ud800")
    assert len(store) == 0
    with pytest.raises(ValueError):
        Order(order_id=1, arrival_s=0.0, distance_m=10**400, mass_kg=1.0)
    with pytest.raises(ValueError):
        Order(order_id=1, arrival_s=math.nan, distance_m=1000.0, mass_kg=1.0)


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        ("[" * 500 + "]" * 500, "nested deeper"),
        ("[" * 100_000 + "]" * 100_000, "too large"),
        ('{"distance_m": 1' + "0" * 400 + ', "mass_kg": 1}', "an integer of 401 digits"),
        ({"distance_m": 10**400, "mass_kg": 1}, "distance_m must be <="),
        ('{"distance_m": 1e400, "mass_kg": 1}', "distance_m must be finite, got inf"),
        ('{"distance_m": 2000, "mass_kg": 1, "request_id": "\\ud800"}', "lone surrogates"),
        ('{"distance_m": 2000, "mass_kg": 1, "mass_kg": 2}', "duplicate key"),
        ({"distance_m": 2000, "mass_kg": 1, "request_id": "x" * 129}, "at most 128"),
    ],
)
def test_hostile_order_requests_give_a_bounded_reason(data: object, reason: str) -> None:
    got = validate_order_request(data)
    assert isinstance(got, str)
    assert reason in got
    assert len(got) < 300
