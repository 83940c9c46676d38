"""``fleet inspect``: a MAVLink traffic inspector for a live link or a .tlog.

Like QGroundControl's MAVLink inspector: per system id and message type, the count, the
rate and the latest field values. SOURCE is a pymavlink URL (``udpin:127.0.0.1:14550``,
``tcp:127.0.0.1:5760``, ...) or a ``.tlog`` path. ``--json`` prints one machine-readable
summary (a tlog is summarised whole; a live link for ``--duration`` seconds), ``--dump``
prints every decoded message, otherwise a live table is drawn with rich.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink's mavutil is imported

__all__ = ["TrafficStats", "iter_messages", "register", "run", "summarise"]

RATE_WINDOW_S = 5.0


@dataclass(slots=True)
class _TypeStats:
    count: int = 0
    first_s: float = math.nan
    last_s: float = math.nan
    recent: deque[float] = field(default_factory=lambda: deque(maxlen=256))
    latest: dict[str, Any] = field(default_factory=dict)


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


class TrafficStats:
    """Counts, rates and latest values per (system id, message type).

    ``add(msg, t_s)`` with ``t_s`` the receive time (wall clock for a live link, the
    record time for a tlog). ``rate_hz`` is the whole-span average; ``recent_rate_hz``
    covers the last :data:`RATE_WINDOW_S` seconds.
    """

    def __init__(self, *, sysids: Iterable[int] = (), types: Iterable[str] = ()) -> None:
        self.sysids = frozenset(sysids)
        self.types = frozenset(t.upper() for t in types)
        self.by_key: dict[tuple[int, str], _TypeStats] = {}
        self.total = 0
        self.bad = 0
        self.first_s = math.nan
        self.last_s = math.nan

    def accepts(self, msg: Any) -> bool:
        """True if ``msg`` passes the ``--sysid``/``--type`` filters."""
        if self.sysids and msg.get_srcSystem() not in self.sysids:
            return False
        return not self.types or msg.get_type() in self.types

    def add(self, msg: Any, t_s: float) -> bool:
        """Account for one message; False if it was filtered out or bad."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.bad += 1
            return False
        if not self.accepts(msg):
            return False
        key = (msg.get_srcSystem(), mtype)
        st = self.by_key.get(key)
        if st is None:
            st = self.by_key[key] = _TypeStats(first_s=t_s)
        st.count += 1
        st.last_s = t_s
        st.recent.append(t_s)
        st.latest = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        self.total += 1
        if math.isnan(self.first_s):
            self.first_s = t_s
        self.last_s = t_s
        return True

    @staticmethod
    def _rate(count: int, first_s: float, last_s: float) -> float:
        span = last_s - first_s
        return (count - 1) / span if count > 1 and span > 0 else 0.0

    def recent_rate_hz(self, key: tuple[int, str], now_s: float) -> float:
        """Rate of ``key`` over the last RATE_WINDOW_S seconds before ``now_s``."""
        st = self.by_key[key]
        times = [t for t in st.recent if t >= now_s - RATE_WINDOW_S]
        if len(times) < 2:
            return 0.0
        return (len(times) - 1) / max(times[-1] - times[0], 1e-9)

    def summary(self, source: str) -> dict[str, Any]:
        """The machine-readable summary printed by ``--json``."""
        systems: dict[str, dict[str, Any]] = {}
        for (sysid, mtype), st in sorted(self.by_key.items()):
            systems.setdefault(str(sysid), {})[mtype] = {
                "count": st.count,
                "rate_hz": round(self._rate(st.count, st.first_s, st.last_s), 3),
                "latest": {k: _jsonable(v) for k, v in st.latest.items()},
            }
        span = self.last_s - self.first_s if self.total else 0.0
        return {
            "source": source,
            "messages": self.total,
            "bad_frames": self.bad,
            "duration_s": round(span, 3),
            "systems": systems,
        }


def _is_tlog(source: str) -> bool:
    return source.endswith((".tlog", ".tlog.raw")) or (
        os.path.isfile(source) and ":" not in os.path.basename(source)
    )


def _open(source: str) -> Any:
    from pymavlink import mavutil

    try:
        return mavutil.mavlink_connection(source, source_system=255, source_component=191)
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot open SOURCE {source!r}: {exc}") from exc


def iter_messages(source: str, *, duration_s: float | None = None) -> Iterator[tuple[Any, float]]:
    """(message, time) pairs from a tlog (record times) or a live URL (wall clock)."""
    conn = _open(source)
    try:
        if _is_tlog(source):
            while (msg := conn.recv_match()) is not None:
                yield msg, float(getattr(msg, "_timestamp", 0.0))
            return
        deadline = math.inf if duration_s is None else time.monotonic() + duration_s
        while time.monotonic() < deadline:
            timeout = min(0.2, max(deadline - time.monotonic(), 0.0))
            msg = conn.recv_match(blocking=True, timeout=timeout)
            if msg is not None:
                yield msg, time.time()
            else:
                yield None, time.time()  # a tick, so live views can refresh
    finally:
        conn.close()


def summarise(
    source: str,
    *,
    sysids: Iterable[int] = (),
    types: Iterable[str] = (),
    duration_s: float | None = None,
) -> dict[str, Any]:
    """The ``--json`` summary of ``source`` (a whole tlog, or a live link for a while)."""
    stats = TrafficStats(sysids=sysids, types=types)
    for msg, t in iter_messages(source, duration_s=duration_s):
        if msg is not None:
            stats.add(msg, t)
    return stats.summary(source)


def _table(stats: TrafficStats, source: str, now_s: float, live: bool) -> Any:
    from rich.table import Table

    table = Table(title=f"MAVLink inspector: {source} ({stats.total} messages)")
    for col in ("sysid", "type", "count", "Hz", "latest"):
        table.add_column(col, justify="right" if col in ("sysid", "count", "Hz") else "left")
    for key, st in sorted(stats.by_key.items()):
        if live:
            rate = stats.recent_rate_hz(key, now_s)
        else:
            rate = stats._rate(st.count, st.first_s, st.last_s)
        latest = ", ".join(f"{k}={v}" for k, v in list(st.latest.items())[:8])
        table.add_row(str(key[0]), key[1], str(st.count), f"{rate:.2f}", latest[:120])
    return table


def register(subparsers: Any) -> None:
    """Add the ``inspect`` sub-command to the ``fleet`` parser."""
    p = subparsers.add_parser(
        "inspect",
        help="MAVLink traffic inspector (live URL or .tlog)",
        description="Message rates and latest values per system id and message type.",
    )
    p.add_argument("source", metavar="SOURCE", help="MAVLink URL (udpin:127.0.0.1:14550) or .tlog")
    p.add_argument("--sysid", type=int, action="append", default=[], help="only this system id")
    p.add_argument("--type", action="append", default=[], help="only this message type")
    p.add_argument("--json", action="store_true", help="print one JSON summary and exit")
    p.add_argument("--dump", action="store_true", help="print every decoded message")
    p.add_argument(
        "--duration", type=float, default=None, metavar="SECONDS", help="stop a live view after"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``fleet inspect``."""
    source: str = args.source
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration!r}")
    for sysid in args.sysid:
        if not 0 <= sysid <= 255:
            raise ValueError(f"--sysid must be in [0, 255], got {sysid!r}")
    tlog = _is_tlog(source)
    if tlog and not os.path.isfile(source):
        raise ValueError(f"SOURCE {source!r}: no such tlog file")
    if not tlog and ":" not in source:
        raise ValueError(f"SOURCE {source!r} is neither a .tlog file nor a MAVLink URL")
    if args.json and not tlog and args.duration is None:
        raise ValueError("--json on a live SOURCE needs --duration SECONDS")
    stats = TrafficStats(sysids=args.sysid, types=args.type)
    messages = iter_messages(source, duration_s=args.duration)
    try:
        if args.json or args.dump:
            for msg, t in messages:
                if msg is not None and stats.add(msg, t) and args.dump:
                    print(f"{t:.6f} {msg.get_srcSystem()}/{msg.get_srcComponent()} {msg}")
            if args.json:
                print(json.dumps(stats.summary(source)))
            return 0
        _live(stats, source, messages, tlog)
    except KeyboardInterrupt:
        pass
    return 0


def _live(stats: TrafficStats, source: str, messages: Iterator[Any], tlog: bool) -> None:
    from rich.console import Console
    from rich.live import Live

    console = Console()
    if tlog:
        for msg, t in messages:
            if msg is not None:
                stats.add(msg, t)
        console.print(_table(stats, source, stats.last_s, live=False))
        return
    last_draw = 0.0
    with Live(_table(stats, source, time.time(), True), console=console, auto_refresh=False) as lv:
        for msg, t in messages:
            if msg is not None:
                stats.add(msg, t)
            if t - last_draw >= 0.5:
                lv.update(_table(stats, source, t, live=True), refresh=True)
                last_draw = t
    sys.stdout.flush()
