"""The FC's durable order book on SQLite: :class:`OrderStore`.

Every change is committed (WAL journal, ``synchronous=FULL``) before the method returns,
so an FC killed with SIGKILL loses nothing it has acknowledged, and a restarted FC
rebuilds its records and queue with :meth:`OrderStore.restore_into` without losing or
duplicating an order.

Schema (``PRAGMA user_version`` = 1)::

    orders(id INTEGER PRIMARY KEY, arrival_s, distance_m, mass_kg, bearing_deg,
           status  queued|allocated|reserved|delivered, attempts, uav_id, delivered_s,
           source  generated|submitted, request_id, history JSON)
    meta(key TEXT PRIMARY KEY, value JSON)

``meta`` holds what a restart needs besides the orders (run start wall time, speedup,
seed, next generated order index, config hash, ...).

Only validated values reach SQLite: orders are :class:`~fleet_controller.core.orders.Order`
objects, statuses :class:`~fleet_controller.core.fc.OrderStatus` values, request ids text
that UTF-8 can encode (checked when an ``OrderRequest`` is built), and meta values JSON
without NaN. ``meta=`` on :meth:`OrderStore.add` and :meth:`OrderStore.save` commits meta
entries (counters, a file position) in the same transaction as the order.

:func:`validate_order_request` checks an order submitted by a user (an MQTT payload or a
JSON line) and returns the :class:`~fleet_controller.core.messages.OrderRequest` or the reason
it was refused, never raising for bad input
(:func:`~fleet_controller.core.messages.parse_order_request` with the reason as text).
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from os import PathLike
from typing import Any, Final

from fleet_controller.core.errors import FleetError
from fleet_controller.core.fc import FulfilmentCentre, OrderRecord, OrderStatus
from fleet_controller.core.messages import InvalidMessage, OrderRequest, parse_order_request
from fleet_controller.core.orders import Order

__all__ = [
    "SOURCES",
    "STATUSES",
    "OrderStore",
    "StoreError",
    "StoredOrder",
    "validate_order_request",
]

STATUSES: Final = frozenset(s.value for s in OrderStatus)
SOURCES: Final = frozenset({"generated", "submitted"})
_SCHEMA_VERSION: Final = 1
_SCHEMA: Final = """
CREATE TABLE IF NOT EXISTS orders (
    id          INTEGER PRIMARY KEY,
    arrival_s   REAL    NOT NULL,
    distance_m  REAL    NOT NULL,
    mass_kg     REAL    NOT NULL,
    bearing_deg REAL    NOT NULL,
    status      TEXT    NOT NULL
                CHECK (status IN ('queued', 'allocated', 'reserved', 'delivered')),
    attempts    INTEGER NOT NULL DEFAULT 0 CHECK (attempts >= 0),
    uav_id      INTEGER,
    delivered_s REAL,
    source      TEXT    NOT NULL CHECK (source IN ('generated', 'submitted')),
    request_id  TEXT    NOT NULL DEFAULT '',
    history     TEXT    NOT NULL DEFAULT '[]'
);
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
"""
_COLUMNS: Final = (
    "id, arrival_s, distance_m, mass_kg, bearing_deg, status, attempts, uav_id, "
    "delivered_s, source, request_id, history"
)
_KEEP: Final[Any] = object()  # "leave this column as it is"


class StoreError(FleetError):
    """The order store failed or was asked for something inconsistent.

    ``order_id`` names the order concerned, when there is one.
    """

    def __init__(self, message: str, *, order_id: int | None = None) -> None:
        super().__init__(message)
        self.order_id = order_id


@dataclass(frozen=True, slots=True, kw_only=True)
class StoredOrder:
    """One row of the order table."""

    order: Order
    status: OrderStatus
    attempts: int = 0
    uav_id: int | None = None
    delivered_s: float | None = None
    source: str = "generated"
    request_id: str = ""
    history: tuple[tuple[float, str, int], ...] = ()

    def to_record(self) -> OrderRecord:
        """The FC's record of this order."""
        return OrderRecord(
            order=self.order,
            status=self.status,
            attempts=self.attempts,
            uav_id=self.uav_id,
            delivered_s=self.delivered_s,
            history=[tuple(h) for h in self.history],  # type: ignore[misc]
        )


def _check_status(status: str) -> None:
    if status not in STATUSES:
        raise ValueError(f"status must be one of {sorted(STATUSES)}, got {status!r}")


def _check_source(source: str) -> None:
    if source not in SOURCES:
        raise ValueError(f"source must be one of {sorted(SOURCES)}, got {source!r}")


class OrderStore:
    """Orders and run metadata in one SQLite file (a sync context manager).

    Args:
        path: The database file (created if missing), or ``":memory:"``.
        synchronous: SQLite's ``synchronous`` pragma: ``FULL`` (the default) survives
            power loss as well as a killed process; ``NORMAL`` only the latter.

    Raises:
        StoreError: the file cannot be opened or is not an order store.
    """

    def __init__(self, path: str | PathLike[str], *, synchronous: str = "FULL") -> None:
        if synchronous not in ("FULL", "NORMAL", "EXTRA"):
            raise ValueError(f"synchronous must be FULL, NORMAL or EXTRA, got {synchronous!r}")
        self.path = path
        try:
            self._db = sqlite3.connect(path, isolation_level=None, timeout=30.0)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open order store {str(path)!r}: {exc}") from exc
        try:
            with self._errors("open"):
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute(f"PRAGMA synchronous={synchronous}")
                version = self._db.execute("PRAGMA user_version").fetchone()[0]
                if version not in (0, _SCHEMA_VERSION):
                    raise StoreError(
                        f"order store {str(path)!r} has schema version {version}, "
                        f"this code reads version {_SCHEMA_VERSION}"
                    )
                with self._transaction():
                    for stmt in _SCHEMA.split(";"):
                        if stmt.strip():
                            self._db.execute(stmt)
                    self._db.execute(f"PRAGMA user_version={_SCHEMA_VERSION}")
        except BaseException:
            self._db.close()
            raise

    def __repr__(self) -> str:
        return f"OrderStore({str(self.path)!r})"

    def __enter__(self) -> OrderStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the database (everything is already committed)."""
        self._db.close()

    @contextmanager
    def _errors(self, what: str, order_id: int | None = None) -> Iterator[None]:
        try:
            yield
        except sqlite3.Error as exc:
            raise StoreError(f"{self!r}: {what} failed: {exc}", order_id=order_id) from exc

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            yield db
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")

    # -- orders -------------------------------------------------------------------------

    def add(
        self,
        order: Order,
        source: str = "generated",
        *,
        request_id: str = "",
        meta: Mapping[str, Any] | None = None,
    ) -> bool:
        """Record a new (queued) order, and optionally ``meta`` entries, in one commit.

        Adding an order that is already stored with the same content is a no-op (the
        ``meta`` entries are still written), so a retried add after a crash is safe.

        Returns:
            Whether the order was new.

        Raises:
            StoreError: an order with this id is stored with different content.
        """
        if not isinstance(order, Order):
            raise TypeError(f"add() needs an Order, got {order!r}")
        _check_source(source)
        if not isinstance(request_id, str):
            raise TypeError(f"request_id must be a string, got {request_id!r}")
        try:
            request_id.encode("utf-8")
        except UnicodeEncodeError:
            raise ValueError(f"request_id {request_id!r} is not valid Unicode text") from None
        row = (
            order.order_id,
            float(order.arrival_s),
            float(order.distance_m),
            float(order.mass_kg),
            float(order.bearing_deg),
            source,
            request_id,
        )
        with self._errors(f"add order {order.order_id}", order.order_id), self._transaction():
            cur = self._db.execute(
                "INSERT INTO orders (id, arrival_s, distance_m, mass_kg, bearing_deg, status,"
                " source, request_id) VALUES (?, ?, ?, ?, ?, 'queued', ?, ?)"
                " ON CONFLICT (id) DO NOTHING",
                row,
            )
            new = cur.rowcount == 1
            if not new:
                old = self._db.execute(
                    "SELECT id, arrival_s, distance_m, mass_kg, bearing_deg, source, request_id"
                    " FROM orders WHERE id = ?",
                    (order.order_id,),
                ).fetchone()
                if tuple(old) != row:
                    raise StoreError(
                        f"order {order.order_id} is already stored with different content: "
                        f"stored {_describe(old)}, new {_describe(row)}",
                        order_id=order.order_id,
                    )
            self._write_meta(meta or {})
        return new

    def set_status(
        self,
        order_id: int,
        status: str,
        *,
        uav_id: int | None = _KEEP,
        attempts: int | None = _KEEP,
        delivered_s: float | None = _KEEP,
    ) -> None:
        """Change an order's status; the other columns stay unless given.

        ``queued`` clears ``uav_id``; ``allocated`` and ``reserved`` need a UAV (given or
        stored); ``delivered`` needs ``delivered_s``.

        Raises:
            StoreError: no order ``order_id``, or the change is inconsistent.
        """
        _check_status(status)
        with self._errors(f"update order {order_id}", order_id), self._transaction():
            row = self._db.execute(
                "SELECT uav_id, attempts, delivered_s FROM orders WHERE id = ?", (order_id,)
            ).fetchone()
            if row is None:
                raise StoreError(f"no order {order_id!r} in {self!r}", order_id=order_id)
            new_uav = row[0] if uav_id is _KEEP else uav_id
            if status == "queued":
                new_uav = None
            new_attempts = row[1] if attempts is _KEEP else attempts
            new_delivered = row[2] if delivered_s is _KEEP else delivered_s
            self._check_row(order_id, status, new_uav, new_attempts, new_delivered)
            self._db.execute(
                "UPDATE orders SET status = ?, uav_id = ?, attempts = ?, delivered_s = ?"
                " WHERE id = ?",
                (status, new_uav, new_attempts, new_delivered, order_id),
            )

    def save(self, record: OrderRecord, *, meta: Mapping[str, Any] | None = None) -> None:
        """Write an FC record's status, attempts, UAV, delivery time and history.

        The order must have been :meth:`add`-ed; its content is checked, not rewritten.
        ``meta`` entries are written in the same commit.

        Raises:
            StoreError: the order is not stored, or is stored with different content.
        """
        o = record.order
        self._check_row(
            o.order_id, record.status, record.uav_id, record.attempts, record.delivered_s
        )
        history = json.dumps([list(h) for h in record.history])
        with self._errors(f"save order {o.order_id}", o.order_id), self._transaction():
            old = self._db.execute(
                "SELECT id, arrival_s, distance_m, mass_kg, bearing_deg FROM orders WHERE id = ?",
                (o.order_id,),
            ).fetchone()
            new = (o.order_id, o.arrival_s, o.distance_m, o.mass_kg, o.bearing_deg)
            if old is None:
                raise StoreError(f"no order {o.order_id} in {self!r}", order_id=o.order_id)
            if tuple(old) != new:
                raise StoreError(
                    f"order {o.order_id} is stored with different content: stored "
                    f"{_describe(old)}, record {_describe(new)}",
                    order_id=o.order_id,
                )
            self._db.execute(
                "UPDATE orders SET status = ?, uav_id = ?, attempts = ?, delivered_s = ?,"
                " history = ? WHERE id = ?",
                (str(record.status), record.uav_id, record.attempts, record.delivered_s,
                 history, o.order_id),
            )  # fmt: skip
            self._write_meta(meta or {})

    @staticmethod
    def _check_row(
        order_id: int, status: str, uav_id: Any, attempts: Any, delivered_s: Any
    ) -> None:
        _check_status(status)
        if isinstance(attempts, bool) or not isinstance(attempts, int) or attempts < 0:
            raise StoreError(
                f"order {order_id}: attempts must be an integer >= 0, got {attempts!r}",
                order_id=order_id,
            )
        if uav_id is not None and (isinstance(uav_id, bool) or not isinstance(uav_id, int)):
            raise StoreError(
                f"order {order_id}: uav_id must be an integer, got {uav_id!r}",
                order_id=order_id,
            )
        if status in ("allocated", "reserved") and uav_id is None:
            raise StoreError(
                f"order {order_id}: status {status!r} needs a uav_id", order_id=order_id
            )
        if status == "delivered" and delivered_s is None:
            raise StoreError(f"order {order_id}: delivered needs delivered_s", order_id=order_id)

    def get(self, order_id: int) -> StoredOrder | None:
        """The stored order ``order_id``, or ``None``."""
        with self._errors(f"read order {order_id}", order_id):
            row = self._db.execute(
                f"SELECT {_COLUMNS} FROM orders WHERE id = ?", (order_id,)
            ).fetchone()
        return None if row is None else _row_to_stored(row)

    def load(self) -> list[StoredOrder]:
        """Every stored order, by id (= arrival order)."""
        with self._errors("load orders"):
            rows = self._db.execute(f"SELECT {_COLUMNS} FROM orders ORDER BY id").fetchall()
        return [_row_to_stored(r) for r in rows]

    def __len__(self) -> int:
        with self._errors("count orders"):
            return int(self._db.execute("SELECT COUNT(*) FROM orders").fetchone()[0])

    def restore_into(self, fc: FulfilmentCentre) -> int:
        """Rebuild ``fc``'s records and queue from the store.

        Queued orders go back in the queue (in arrival order), allocated and reserved
        ones stay with their UAV, delivered ones stay delivered. Orders ``fc`` already
        has (with the same content) are left as they are, so calling this twice
        duplicates nothing.

        Returns:
            The number of orders added to ``fc``.

        Raises:
            StoreError: ``fc`` has an order with a stored id but different content.
        """
        added = 0
        for stored in self.load():
            oid = stored.order.order_id
            mine = fc.records.get(oid)
            if mine is not None:
                if mine.order != stored.order:
                    raise StoreError(
                        f"order {oid}: the FC has {mine.order!r} but the store has "
                        f"{stored.order!r}",
                        order_id=oid,
                    )
                continue
            fc.records[oid] = stored.to_record()
            if stored.status == "queued":
                fc.queue.add(oid)
            added += 1
        return added

    # -- meta ---------------------------------------------------------------------------

    def get_meta(self, key: str, default: Any = None) -> Any:
        """The JSON value stored under ``key``, or ``default``."""
        with self._errors(f"read meta {key!r}"):
            row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else json.loads(row[0])

    def set_meta(self, key: str, value: Any) -> None:
        """Store a JSON-able ``value`` under ``key`` (committed at once)."""
        self.write_meta({key: value})

    def write_meta(self, entries: Mapping[str, Any]) -> None:
        """Store several meta entries in one commit."""
        if not entries:
            return
        with self._errors(f"write meta {sorted(entries)!r}"), self._transaction():
            self._write_meta(entries)

    def meta(self) -> dict[str, Any]:
        """Every meta entry."""
        with self._errors("read meta"):
            rows = self._db.execute("SELECT key, value FROM meta ORDER BY key").fetchall()
        return {k: json.loads(v) for k, v in rows}

    def _write_meta(self, entries: Mapping[str, Any]) -> None:
        for key, value in entries.items():
            if not isinstance(key, str):
                raise TypeError(f"meta keys must be strings, got {key!r}")
            try:
                text = json.dumps(value, allow_nan=False)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"meta {key!r}: {value!r} is not JSON-able: {exc}") from exc
            self._db.execute(
                "INSERT INTO meta (key, value) VALUES (?, ?)"
                " ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                (key, text),
            )


def _describe(row: Any) -> str:
    names = ("id", "arrival_s", "distance_m", "mass_kg", "bearing_deg", "source", "request_id")
    return ", ".join(f"{n}={v!r}" for n, v in zip(names, row, strict=False))


def _row_to_stored(row: Any) -> StoredOrder:
    (oid, arrival, dist, mass, bearing, status, attempts, uav, delivered, src, rid, hist) = row
    return StoredOrder(
        order=Order(
            order_id=oid, arrival_s=arrival, distance_m=dist, mass_kg=mass, bearing_deg=bearing
        ),
        status=OrderStatus(status),
        attempts=attempts,
        uav_id=uav,
        delivered_s=delivered,
        source=src,
        request_id=rid,
        history=tuple((float(t), str(e), int(u)) for t, e, u in json.loads(hist)),
    )


# -- submitted orders -------------------------------------------------------------------


def validate_order_request(
    data: Any,
    *,
    distance_range_m: tuple[float, float] | None = None,
    mass_range_kg: tuple[float, float] | None = None,
) -> OrderRequest | str:
    """Check a submitted order; return the request or the reason it is refused.

    Args:
        data: A dict (e.g. a decoded MQTT payload) or a JSON text/bytes of one (e.g. a
            line of the orders file): ``distance_m``, ``mass_kg``, optional
            ``bearing_deg`` (default 0), ``request_id`` (a string) and ``type`` (must be
            ``"order"`` if present).
        distance_range_m: Inclusive ``(min, max)`` the distance must lie in, if given.
        mass_range_kg: Inclusive ``(min, max)`` the mass must lie in, if given.

    Returns:
        The :class:`OrderRequest`, or a one-line reason naming the bad field and value.
        Bad user input never raises.
    """
    got = parse_order_request(data, distance_range_m=distance_range_m, mass_range_kg=mass_range_kg)
    return got.reason if isinstance(got, InvalidMessage) else got  # type: ignore[return-value]
