"""The web view of a fleet: ``fleet run --web`` (live) and ``fleet replay`` (a finished run).

:class:`WebView` serves one small page (``static/``: HTML, JavaScript and CSS written for
this project; the page loads nothing from anywhere else) on loopback by default, and
pushes *frames* to it as server-sent events (``GET /events``) a few times a wall second:

- ``event: init``: ``{"config": {...}, "tracks": {uav: [[lat, lon], ...]}, "frame": ...}``
  when a page connects (the tracks so far);
- ``event: frame``: the state now, plus ``track_add`` (the track points that became
  final since the previous frame);
- ``event: end``: the run is over (the last frame has ``"finished": true``).

A frame is a plain JSON object (``GET /frame.json`` returns the current one)::

    {"kind": "live", "t_s": 5400.0, "horizon_s": 86400.0, "speedup": 200.0,
     "eta_s": 403.0, "finished": false,
     "fcs": [[lat, lon]],
     "uavs": [{"id": 0, "sysid": 1, "state": "deliver", "soc": 81.2, "order": 17,
               "lat": ..., "lon": ..., "alt": 10.0, "mode": "OFFBOARD", "armed": true,
               "link": true, "reason": ""}, ...],
     "customers": [{"id": 17, "lat": ..., "lon": ..., "status": "allocated", "uav": 0,
                    "distance_m": 3120.0, "mass_kg": 2.1}, ...],
     "queue": [21, 22, 25], "counters": {"orders": ..., "delivered": ..., ...},
     "track_add": {"0": [[lat, lon], ...]}}

Every field of a UAV but ``id`` and ``state`` may be ``null``: a source that only hears
the bus (``UavStatus``: state, SoC) and has no position yet still gives a valid frame.

With several FCs (``fleet run --fcs N``: :meth:`LiveSource.attach_fc`, or a region's
record in :class:`ReplaySource`) UAV and order ids repeat from FC to FC: each UAV and
customer has ``"fc"`` first (``id`` and ``uav`` are numbers at that FC), ``queue`` holds
``[fc, order_id]`` pairs, track keys are ``"fc:uav"``, ``fcs`` lists the FCs in order,
``counters`` are summed over them, and ``fc_stats`` gives each FC's own::

    "fc_stats": [{"fc": 0, "lat": ..., "lon": ..., "uavs": 5, "t_s": 1790.2,
                  "states": {"wait": 3, "prepare": 0, "deliver": 1, "return": 1, "lost": 0},
                  "counters": {"orders": 7, "delivered": 6, ...}}, ...]

Sources (anything with ``kind``, ``frame()``, ``tracks``, ``config()``):

- :class:`LiveSource` reads a running :class:`~fleet_controller.runtime.live.LiveRun` in
  memory (the FC's records and stats, the agents, their vehicles' latest samples) and
  follows every vehicle's position samples into its tracks;
- :class:`ReplaySource` plays a .tlog (GLOBAL_POSITION_INT, HEARTBEAT, battery per sysid)
  and, if given, a run record (:mod:`fleet_controller.experiments.run_report`) or a
  ``fleet run --json`` summary for the counters.

Tracks are thinned as they come (:class:`~fleet_controller.experiments.run_report.Simplifier`,
:data:`~fleet_controller.ui.tracks.TRACK_TOL_M`): a straight leg costs two points however
fast the telemetry.
Everything runs in the caller's asyncio loop (aiohttp's ``AppRunner``, no thread).
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import json
import logging
import math
import os
import socket
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from aiohttp import web

from fleet_controller.core.geo import destination
from fleet_controller.experiments.run_report import (
    RunRecord,
)
from fleet_controller.ui.fcs import fc_home, region_counters, state_counts
from fleet_controller.ui.tracks import TRACK_TOL_M as TRACK_TOL_M  # re-exported
from fleet_controller.ui.tracks import Tracks

if TYPE_CHECKING:
    from fleet_controller.runtime.live import LiveConfig, LiveRun

__all__ = [
    "FRAME_HZ",
    "LiveSource",
    "ReplaySource",
    "Source",
    "TlogTracks",
    "Tracks",
    "WebView",
    "parse_address",
    "read_tlog",
    "static_files",
    "validate_tile_url",
]

log = logging.getLogger("fleet_controller.ui.web")

FRAME_HZ = 4.0  #: frames per wall second
MAX_CUSTOMERS = 300  #: queued customers drawn at most (plus every allocated one)
QUEUE_SHOWN = 60  #: queue entries listed
CLIENT_BACKLOG = 8  #: frames buffered per page; a slower page skips frames


def parse_address(text: str | None, *, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` (port 0: a free one)."""
    if text is None or text.strip() == "":
        return default_host, 0
    t = text.strip()
    host, port_text = default_host, t
    if t.startswith("["):  # [::1]:8080
        end = t.find("]")
        host, port_text = t[1:end], t[end + 2 :] if end + 1 < len(t) else "0"
    elif t.count(":") == 1:
        host, port_text = t.split(":")
        host = host or default_host
    elif not t.isdigit():
        host, port_text = t, "0"
    try:
        port = int(port_text or "0")
    except ValueError:
        raise ValueError(f"--web {text!r}: expected HOST:PORT, got port {port_text!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--web {text!r}: port must be in [0, 65535], got {port}")
    return host, port


def validate_tile_url(url: str | None) -> str | None:
    """An XYZ tile URL template (``https://.../{z}/{x}/{y}.png``) or None."""
    if url is None:
        return None
    if not all(k in url for k in ("{z}", "{x}", "{y}")):
        raise ValueError(f"--web-tiles {url!r}: needs {{z}}, {{x}} and {{y}} in the template")
    if not url.startswith(("http://", "https://")):
        raise ValueError(f"--web-tiles {url!r}: must start with http:// or https://")
    return url


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _r(v: float | None, nd: int) -> float | None:
    return None if v is None or not math.isfinite(v) else round(v, nd)


class Source(Protocol):
    """What :class:`WebView` shows."""

    kind: str
    tracks: Tracks

    def frame(self) -> dict[str, Any]:
        """The state now (without ``track_add``)."""
        ...  # pragma: no cover - protocol

    def config(self) -> dict[str, Any]:
        """What does not change during the view (title, fleet size, ...)."""
        ...  # pragma: no cover - protocol


# -- live ---------------------------------------------------------------------------------


def fleet_counters(run: LiveRun) -> dict[str, int]:
    """The counters of the run now (the same definitions as its --json record)."""
    from fleet_controller.ui.dashboard import fleet_counters as counters

    return counters(run)


class LiveSource:
    """Frames of a running ``fleet run``, read from memory.

    Create it before the run and :meth:`attach` the run from ``run_live(on_start=...)``;
    until then the frames say the run is starting. With several FCs
    (``fleet run --fcs N``), :meth:`attach_fc` each FC's run as it opens instead: the
    frames then show every FC and every UAV of every FC (:meth:`frame`).
    """

    kind = "live"

    def __init__(self, *, title: str = "fleet run") -> None:
        self.title = title
        self.run: LiveRun | None = None
        self.tracks = Tracks()
        self.finished = False
        self._tasks: list[asyncio.Task[None]] = []
        #: several FCs: each FC's run by FC index, and the region's configuration
        self.fc_runs: dict[int, LiveRun] = {}
        self.region: LiveConfig | None = None

    def attach(self, run: LiveRun) -> None:
        """Start following ``run`` (inside the event loop)."""
        self.run = run
        self._tasks = self.tracks.follow(run, "web_track")

    def attach_fc(self, j: int, run: LiveRun, region: LiveConfig) -> None:
        """Start following FC ``j`` of the region ``region`` (inside the event loop)."""
        if self.run is not None:
            raise ValueError("attach_fc: this view already follows one FC's run")
        self.region = region
        self.fc_runs[j] = run
        self._tasks += self.tracks.follow(run, "web_track", fc=j)

    async def close(self) -> None:
        """Stop following the vehicles; the newest points become final."""
        await self.tracks.stop(self._tasks)

    def config(self) -> dict[str, Any]:
        if self.region is not None:
            sim = self.region.sim
            return {
                "kind": self.kind,
                "title": self.title,
                "uavs": sim.uavs * sim.n_fcs,
                "horizon_s": self.region.horizon_s,
                "speedup": self.region.speedup,
                "strategy": sim.strategy,
                "fcs": sim.n_fcs,
                "uavs_per_fc": sim.uavs,
            }
        run = self.run
        cfg = None if run is None else run.config
        return {
            "kind": self.kind,
            "title": self.title,
            "uavs": None if cfg is None else cfg.sim.uavs,
            "horizon_s": None if cfg is None else cfg.horizon_s,
            "speedup": None if cfg is None else cfg.speedup,
            "strategy": None if cfg is None else cfg.sim.strategy,
        }

    def frame(self) -> dict[str, Any]:
        if self.region is not None:
            return self._region_frame()
        run = self.run
        if run is None or run.fc is None or run.clock is None:
            return {"kind": self.kind, "starting": True, "finished": False, "uavs": []}
        cfg = run.config
        fc = run.fc
        now = min(run.sim_time_s(), cfg.horizon_s)
        homes = [s.vehicle.home for s in run.agents]
        uavs = _uav_rows(run) if run.agents else _uavs_seen_by_fc(run)
        customers = _customer_rows(run)
        fcs = sorted({(round(h[0], 7), round(h[1], 7)) for h in homes})
        return {
            "kind": self.kind,
            "t_s": round(now, 1),
            "horizon_s": cfg.horizon_s,
            "speedup": cfg.speedup,
            "eta_s": round(max(cfg.horizon_s - now, 0.0) / cfg.speedup, 1),
            "finished": self.finished,
            "fcs": [list(f) for f in fcs],
            "uavs": uavs,
            "customers": customers,
            "queue": fc.fc.queue.ids()[:QUEUE_SHOWN],
            "counters": fleet_counters(run),
        }

    def _region_frame(self) -> dict[str, Any]:
        """Several FCs: the one-FC frame's fields over every FC, each UAV and customer
        with its ``fc``, ``queue`` as ``[fc, order_id]`` (oldest first over every FC),
        ``fcs`` in FC order and ``fc_stats``: each FC's position, fleet size, UAVs per
        state and counters. ``counters`` are the FCs' summed."""
        region = self.region
        assert region is not None
        runs = [
            (j, r)
            for j, r in sorted(self.fc_runs.items())
            if r.fc is not None and r.clock is not None
        ]
        if not runs:
            return {"kind": self.kind, "starting": True, "finished": False, "uavs": []}
        horizon = region.horizon_s
        # each FC has its own operation period: the view is as far as the last one
        now = min(min(r.sim_time_s() for _, r in runs), horizon)
        uavs: list[dict[str, Any]] = []
        customers: list[dict[str, Any]] = []
        queued: list[tuple[float, int, int]] = []
        fcs: list[list[float] | None] = []
        stats: list[dict[str, Any]] = []
        # the queued customers drawn are shared out: a frame stays the size of one FC's
        per_fc = max(MAX_CUSTOMERS // region.sim.n_fcs, 10)
        for j, run in runs:
            assert run.fc is not None
            uavs += _uav_rows(run, fc=j)
            customers += _customer_rows(run, fc=j, max_queued=per_fc)
            records = run.fc.fc.records
            ids = run.fc.fc.queue.ids()
            queued += [(records[oid].order.arrival_s, j, oid) for oid in ids[:QUEUE_SHOWN]]
            home = fc_home(run)
            pos = None if home is None else [round(home[0], 7), round(home[1], 7)]
            fcs.append(pos)
            counters = fleet_counters(run)
            stats.append(
                {
                    "fc": j,
                    "lat": None if pos is None else pos[0],
                    "lon": None if pos is None else pos[1],
                    "uavs": len(run.agents),
                    "t_s": round(min(run.sim_time_s(), horizon), 1),
                    "states": state_counts(run),
                    "counters": counters,
                }
            )
        queued.sort()
        return {
            "kind": self.kind,
            "t_s": round(now, 1),
            "horizon_s": horizon,
            "speedup": region.speedup,
            "eta_s": round(max(horizon - now, 0.0) / region.speedup, 1),
            "finished": self.finished,
            "fcs": [f for f in fcs if f is not None],
            "fc_stats": stats,
            "uavs": uavs,
            "customers": customers,
            "queue": [[j, oid] for _, j, oid in queued[:QUEUE_SHOWN]],
            "counters": region_counters(s["counters"] for s in stats),
        }


def _uav_rows(run: LiveRun, *, fc: int | None = None) -> list[dict[str, Any]]:
    """Each agent's UAV as a frame shows it (with ``fc`` first when one of several)."""
    rows = []
    for s in run.agents:
        v = s.vehicle
        p = v.position
        st = v.status
        row: dict[str, Any] = {} if fc is None else {"fc": fc}
        row.update(
            {
                "id": s.uav_id,
                "sysid": getattr(v, "sysid", None),
                "state": s.agent.state.value,
                "soc": _r(s.soc(), 1),
                "order": s.current_order,
                "lat": None if p is None else round(p.lat_deg, 7),
                "lon": None if p is None else round(p.lon_deg, 7),
                "alt": None if p is None else _r(p.relative_alt_m, 1),
                "mode": st.mode,
                "armed": st.armed,
                "link": st.connected,
                "reason": s.last_reason,
            }
        )
        rows.append(row)
    return rows


def _customer_rows(
    run: LiveRun, *, fc: int | None = None, max_queued: int = MAX_CUSTOMERS
) -> list[dict[str, Any]]:
    """The customers of ``run``'s orders that are not delivered (at most ``max_queued``
    queued ones), placed around the home of the UAV that flies each (with ``fc`` first
    when one of several)."""
    assert run.fc is not None
    homes = [s.vehicle.home for s in run.agents]
    if not homes:
        return []
    home0 = homes[0]
    in_queue = set(run.fc.fc.queue.ids()[:max_queued])
    customers = []
    for oid, rec in run.fc.fc.records.items():
        if rec.status == "delivered":
            continue
        if rec.status == "queued" and oid not in in_queue:
            continue
        home = homes[rec.uav_id] if rec.uav_id is not None and rec.uav_id < len(homes) else home0
        o = rec.order
        lat, lon = destination(home, o.bearing_deg, o.distance_m)
        row: dict[str, Any] = {} if fc is None else {"fc": fc}
        row.update(
            {
                "id": oid,
                "lat": round(lat, 7),
                "lon": round(lon, 7),
                "status": rec.status,
                "uav": rec.uav_id,
                "distance_m": round(o.distance_m, 1),
                "mass_kg": round(o.mass_kg, 3),
                "attempts": rec.attempts,
            }
        )
        customers.append(row)
    return customers


def _uavs_seen_by_fc(run: LiveRun) -> list[dict[str, Any]]:
    """The fleet as an FC without its agents (``fleet fc``) knows it: each UAV's latest
    status (state, SoC, why it is unavailable) and the order it holds; no positions."""
    fc = run.fc
    assert fc is not None
    held = {h.uav_id: h.order_id for h in fc.holdings.values()}
    uavs = []
    for uid in range(run.config.sim.uavs):
        seen = fc.status.get(uid)
        st = None if seen is None else seen[0]
        uavs.append(
            {
                "id": uid,
                "sysid": None,
                "state": "unknown" if st is None else st.state.value,
                "soc": None if st is None else _r(st.soc_percent, 1),
                "order": held.get(uid),
                "lat": None,
                "lon": None,
                "alt": None,
                "mode": None,
                "armed": None,
                "link": st is not None and uid not in fc.missing,
                "reason": None if st is None else st.reason,
            }
        )
    return uavs


# -- replay -------------------------------------------------------------------------------


@dataclass(slots=True)
class _Vehicle:
    sysid: int
    positions: list[tuple[float, float, float, float]] = field(default_factory=list)
    modes: list[tuple[float, str, bool]] = field(default_factory=list)
    soc: list[tuple[float, float]] = field(default_factory=list)
    home: tuple[float, float] | None = None
    autopilot: int | None = None


@dataclass(slots=True)
class TlogTracks:
    """What :func:`read_tlog` found: per sysid, time-ordered samples (Unix time)."""

    path: str
    vehicles: dict[int, _Vehicle] = field(default_factory=dict)
    first_s: float = math.nan
    last_s: float = math.nan
    messages: int = 0

    @property
    def home(self) -> tuple[float, float] | None:
        """The first vehicle's HOME_POSITION, else its first position."""
        for sysid in sorted(self.vehicles):
            v = self.vehicles[sysid]
            if v.home is not None:
                return v.home
            if v.positions:
                return v.positions[0][1], v.positions[0][2]
        return None


_TLOG_TYPES = [
    "GLOBAL_POSITION_INT",
    "HEARTBEAT",
    "BATTERY_STATUS",
    "SYS_STATUS",
    "NAMED_VALUE_FLOAT",
    "HOME_POSITION",
]


def read_tlog(path: str | os.PathLike[str]) -> TlogTracks:
    """Positions, modes and SoC per vehicle sysid from a .tlog (GCS traffic is skipped)."""
    from fleet_controller.transports.mavlink.inspector import mavutil_v2

    mavutil = mavutil_v2()

    p = str(path)
    if not os.path.isfile(p):
        raise ValueError(f"{p!r}: no such tlog file")
    try:
        conn = mavutil.mavlink_connection(p)
    except OSError as exc:
        raise ValueError(f"{p!r}: cannot read: {exc.strerror}") from None
    except Exception as exc:  # pymavlink's log index trips on files that are not tlogs
        raise ValueError(f"{p!r}: not a MAVLink tlog ({exc!r})") from None
    out = TlogTracks(path=p)
    gcs: set[int] = set()
    fine_soc: set[int] = set()
    try:
        while (msg := conn.recv_match(type=_TLOG_TYPES)) is not None:
            t = float(getattr(msg, "_timestamp", 0.0))
            sysid = msg.get_srcSystem()
            mtype = msg.get_type()
            if sysid in gcs:
                continue
            if mtype == "HEARTBEAT" and msg.type == mavutil.mavlink.MAV_TYPE_GCS:
                gcs.add(sysid)
                out.vehicles.pop(sysid, None)
                continue
            v = out.vehicles.get(sysid)
            if v is None:
                v = out.vehicles[sysid] = _Vehicle(sysid)
            out.messages += 1
            if math.isnan(out.first_s):
                out.first_s = t
            out.last_s = t
            if mtype == "GLOBAL_POSITION_INT":
                if msg.lat == 0 and msg.lon == 0:
                    continue
                v.positions.append((t, msg.lat * 1e-7, msg.lon * 1e-7, msg.relative_alt * 1e-3))
            elif mtype == "HEARTBEAT":
                v.autopilot = msg.autopilot
                armed = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                mode = mavutil.mode_string_v10(msg)
                if not v.modes or v.modes[-1][1:] != (mode, armed):
                    v.modes.append((t, mode, armed))
            elif mtype == "NAMED_VALUE_FLOAT":
                if msg.name.rstrip("\x00") == "BATT_SOC":
                    fine_soc.add(sysid)
                    v.soc.append((t, float(msg.value)))
            elif mtype in ("BATTERY_STATUS", "SYS_STATUS") and sysid not in fine_soc:
                rem = msg.battery_remaining
                if rem is not None and 0 <= rem <= 100:
                    v.soc.append((t, float(rem)))
            elif mtype == "HOME_POSITION" and v.home is None:
                v.home = (msg.latitude * 1e-7, msg.longitude * 1e-7)
    finally:
        conn.close()
    for sysid in list(out.vehicles):
        if not out.vehicles[sysid].positions and not out.vehicles[sysid].modes:
            del out.vehicles[sysid]
    if not out.vehicles:
        raise ValueError(f"{p!r}: no vehicle positions or heartbeats in this tlog")
    return out


def _state_from(mode: str, armed: bool, alt: float | None) -> str:
    if armed or (alt is not None and alt > 1.0):
        return "flying"
    return "wait"


class ReplaySource:
    """A finished run played back: tracks from a .tlog, counters from a record.

    Parameters
    ----------
    tlog : TlogTracks, optional
        From :func:`read_tlog`.
    record : RunRecord, optional
        A ``fleet run --record`` file (events, orders, SoC in sim time) or a
        ``fleet run --json`` summary (final counters only).
    speed : float, default 10
        Playback speed relative to the recording (wall time of the tlog; sim time of a
        record without a tlog divided by its speedup); ``math.inf``: show the end at once.

    A record of several FCs (``fleet run --fcs N --record``) plays as the live view of
    several FCs shows them: every UAV and order with its ``fc``, each FC's counters in
    ``fc_stats``, customers around their own FC. It plays without a tlog (each FC has
    its own, and sysids repeat from FC to FC).
    """

    kind = "replay"

    def __init__(
        self,
        *,
        tlog: TlogTracks | None = None,
        record: RunRecord | None = None,
        speed: float = 10.0,
        title: str = "fleet replay",
        time_fn: Callable[[], float] = time.monotonic,
    ) -> None:
        if tlog is None and record is None:
            raise ValueError("replay needs a .tlog, a run record or both")
        if not (speed > 0):
            raise ValueError(f"--speed must be > 0, got {speed!r}")
        self.tlog = tlog
        self.record = record
        self.speed = speed
        self.title = title
        self.time_fn = time_fn
        meta = record.meta if record is not None else {}
        summary = record.summary if record is not None else None
        conf = (summary or {}).get("config") or {}
        self.speedup = float(meta.get("speedup") or conf.get("speedup") or 1.0)
        self.horizon_s = meta.get("horizon_s") or (
            summary["sim_hours"] * 3600.0 if summary and summary.get("sim_hours") else None
        )
        # sim time of a Unix time stamp in the tlog
        epoch = meta.get("wall_epoch_s")
        if tlog is not None:
            self._epoch = float(epoch) if epoch is not None else tlog.first_s
            start_s = tlog.first_s
            end_s = tlog.last_s
        else:
            self._epoch = 0.0
            start_s = 0.0
            end_s = (self.horizon_s or self._last_event_s()) / self.speedup
            if record is not None and not (record.events or record.orders):
                end_s = 0.0  # a --json summary alone: nothing to play, only the end
        self._start_log = start_s
        self._end_log = end_s
        home = tlog.home if tlog is not None else None
        if home is None and meta.get("home"):
            home = (float(meta["home"][0]), float(meta["home"][1]))
        self.home = home
        self.tracks = Tracks(home)
        sysids = meta.get("sysids") or []
        self._uav_of: dict[int, int] = {int(s): i for i, s in enumerate(sysids) if s is not None}
        self._cursor: dict[int, list[int]] = {}  # sysid: [pos, mode, soc]
        self._events = sorted((record.events if record is not None else []), key=lambda e: e["t_s"])
        self._orders = sorted((record.orders if record is not None else []), key=lambda o: o["t_s"])
        self._ev_i = 0
        self._ord_i = 0
        self._uav_state: dict[int, dict[str, Any]] = {}
        self._order_status: dict[int, dict[str, Any]] = {}
        self._counts = dict.fromkeys(("orders", "delivered", "aborted", "lost"), 0)
        self._t0_wall: float | None = None
        self.finished = False
        # several FCs: each FC's home and counters, and each UAV's (fc, uav at its FC)
        self._fc_homes: dict[int, tuple[float, float]] = {}
        self._fc_counts: dict[int, dict[str, int]] = {}
        self._fc_of: dict[int, tuple[int, int]] = {}
        for f in meta.get("fcs") or []:
            j = int(f["fc"])
            if f.get("home"):
                self._fc_homes[j] = (float(f["home"][0]), float(f["home"][1]))
            self._fc_counts[j] = dict.fromkeys(("orders", "delivered", "aborted", "lost"), 0)
            first = int(f["first_uav_id"])
            self._fc_of.update({first + i: (j, i) for i in range(int(f["uavs"]))})
        if self._fc_counts and tlog is not None:
            raise ValueError(
                f"{str(record.path if record else '?')!r} records {len(self._fc_counts)} FCs: "
                "replay it without a tlog (each FC has its own, NAME-fcJ.tlog)"
            )

    def _last_event_s(self) -> float:
        rec = self.record
        if rec is None or not rec.events:
            return 0.0
        return max(e["t_s"] for e in rec.events)

    def config(self) -> dict[str, Any]:
        n = None
        if self.record is not None:
            n = self.record.meta.get("uavs") or (
                len(self.record.summary["uavs"]) if self.record.summary else None
            )
        if n is None and self.tlog is not None:
            n = len(self.tlog.vehicles)
        return {
            "kind": self.kind,
            "title": self.title,
            "uavs": n,
            "horizon_s": self.horizon_s,
            "speedup": self.speedup,
            "replay_speed": None if math.isinf(self.speed) else self.speed,
        }

    def uav_id(self, sysid: int) -> int:
        """The UAV a sysid belongs to (the record's mapping, else sysid - 1 as in fleet run)."""
        return self._uav_of.get(sysid, sysid - 1)

    def log_time(self) -> float:
        """Where the playback is, in the recording's time (Unix time for a tlog)."""
        now = self.time_fn()
        if self._t0_wall is None:
            self._t0_wall = now
        if math.isinf(self.speed):
            return self._end_log
        return min(self._start_log + (now - self._t0_wall) * self.speed, self._end_log)

    def _sim_time(self, log_t: float) -> float:
        return (log_t - self._epoch) * self.speedup

    def _advance_tlog(self, log_t: float) -> list[dict[str, Any]]:
        assert self.tlog is not None
        uavs = []
        for sysid, v in sorted(self.tlog.vehicles.items()):
            cur = self._cursor.setdefault(sysid, [0, 0, 0])
            uid = self.uav_id(sysid)
            while cur[0] < len(v.positions) and v.positions[cur[0]][0] <= log_t:
                _, lat, lon, _ = v.positions[cur[0]]
                self.tracks.add(uid, lat, lon)
                cur[0] += 1
            while cur[1] < len(v.modes) and v.modes[cur[1]][0] <= log_t:
                cur[1] += 1
            while cur[2] < len(v.soc) and v.soc[cur[2]][0] <= log_t:
                cur[2] += 1
            pos = v.positions[cur[0] - 1] if cur[0] else None
            mode = v.modes[cur[1] - 1] if cur[1] else None
            soc = v.soc[cur[2] - 1][1] if cur[2] else None
            alt = None if pos is None else pos[3]
            uavs.append(
                {
                    "id": uid,
                    "sysid": sysid,
                    "state": _state_from(mode[1], mode[2], alt) if mode else "wait",
                    "soc": _r(soc, 1),
                    "order": None,
                    "lat": None if pos is None else round(pos[1], 7),
                    "lon": None if pos is None else round(pos[2], 7),
                    "alt": _r(alt, 1),
                    "mode": None if mode is None else mode[1],
                    "armed": None if mode is None else mode[2],
                    "link": True,
                    "reason": "",
                }
            )
        return uavs

    def _advance_record(self, t_sim: float) -> None:
        while self._ord_i < len(self._orders) and self._orders[self._ord_i]["t_s"] <= t_sim:
            o = self._orders[self._ord_i]
            self._ord_i += 1
            self._count(o.get("fc"), "orders")
            key = self._order_key(o.get("fc"), int(o["order_id"]))
            self._order_status[key] = {**o, "status": "queued", "uav": None}
        while self._ev_i < len(self._events) and self._events[self._ev_i]["t_s"] <= t_sim:
            e = self._events[self._ev_i]
            self._ev_i += 1
            uid, name, oid = e["uav_id"], e["event"], e.get("order_id")
            st = self._uav_state.setdefault(uid, {"state": "wait", "order": None, "soc": None})
            if e.get("soc_percent") is not None:
                st["soc"] = e["soc_percent"]
            if oid is not None:
                oid = self._order_key(e.get("fc"), int(oid))
            order = self._order_status.get(oid) if oid is not None else None
            if name == "award":
                st["order"] = oid
                if order is not None:
                    order.update(status="allocated", uav=uid)
            elif name == "takeoff":
                st["state"] = "deliver"
            elif name in ("delivered", "aborted"):
                st["state"] = "return"
                self._count(e.get("fc"), name)
                if order is not None and name == "delivered":
                    order["status"] = "delivered"
            elif name == "landed":
                st.update(state="wait", order=None)
            elif name in ("returned", "released") and order is not None:
                order.update(status="queued", uav=None)
                if name == "released":
                    st.update(state="wait", order=None)
            elif name == "lost":
                st.update(state="lost", order=None)
                self._count(e.get("fc"), "lost")
                if order is not None:
                    order.update(status="queued", uav=None)

    def _order_key(self, fc: Any, order_id: int) -> Any:
        """An order's key: its id, or with several FCs ``(fc, order_id)``."""
        return (int(fc), order_id) if self._fc_counts and fc is not None else order_id

    def _count(self, fc: Any, name: str) -> None:
        self._counts[name] += 1
        if fc is not None and int(fc) in self._fc_counts:
            self._fc_counts[int(fc)][name] += 1

    def _region_rows(
        self, uavs: list[dict[str, Any]], customers: list[dict[str, Any]], done: bool
    ) -> dict[str, Any]:
        """Several FCs: UAVs as ``(fc, id)``, customers with their FC, ``fc_stats`` (at
        the end each FC's counters are the record's own, as the totals are)."""
        summary = self.record.summary if self.record is not None else None
        final = {
            int(f["fc"]): f
            for f in ((summary or {}).get("fcs") or [])
            if done and isinstance(f, dict) and isinstance(f.get("fc"), int)
        }
        for u in uavs:
            at = self._fc_of.get(int(u["id"]))
            if at is not None:
                u["fc"], u["id"] = at
        for c in customers:
            at = self._fc_of.get(int(c["uav"])) if c.get("uav") is not None else None
            if at is not None:
                c["uav"] = at[1]
        stats = []
        for j, counts in sorted(self._fc_counts.items()):
            mine = [u for u in uavs if u.get("fc") == j]
            states: dict[str, int] = {}
            for u in mine:
                states[u["state"]] = states.get(u["state"], 0) + 1
            home = self._fc_homes.get(j)
            c: dict[str, int | None] = dict(counts)
            c["pending"] = counts["orders"] - counts["delivered"]
            for k in ("orders", "delivered", "aborted", "lost", "pending"):
                if isinstance(final.get(j, {}).get(k), int):
                    c[k] = final[j][k]
            c["in_air"] = sum(1 for u in mine if u["state"] in ("deliver", "return", "flying"))
            c["queued"] = sum(
                1
                for k, o in self._order_status.items()
                if isinstance(k, tuple) and k[0] == j and o["status"] == "queued"
            )
            stats.append(
                {
                    "fc": j,
                    "lat": None if home is None else round(home[0], 7),
                    "lon": None if home is None else round(home[1], 7),
                    "uavs": sum(1 for at in self._fc_of.values() if at[0] == j),
                    "states": states,
                    "counters": c,
                }
            )
        return {
            "fcs": [[s["lat"], s["lon"]] for s in stats if s["lat"] is not None],
            "fc_stats": stats,
            "uavs": sorted(uavs, key=lambda u: (u.get("fc", 0), u["id"])),
            "customers": customers,
            "queue": sorted(
                list(k) for k, o in self._order_status.items() if o["status"] == "queued"
            )[:QUEUE_SHOWN],
        }

    def frame(self) -> dict[str, Any]:
        log_t = self.log_time()
        t_sim = self._sim_time(log_t) if self.tlog is not None else log_t * self.speedup
        done = log_t >= self._end_log
        if self.record is not None:
            self._advance_record(t_sim if not done else math.inf)
        uavs = self._advance_tlog(log_t) if self.tlog is not None else []
        if done and not self.finished:
            self.tracks.flush()
            self.finished = True
        have_events = bool(self._events or self._orders)
        if have_events:
            by_id = {u["id"]: u for u in uavs}
            for uid, st in self._uav_state.items():
                u = by_id.get(uid)
                if u is None:
                    u = by_id[uid] = {"id": uid, "sysid": None, "lat": None, "lon": None}
                    uavs.append(u)
                u.update(state=st["state"], order=st["order"])
                if u.get("soc") is None:
                    u["soc"] = _r(st["soc"], 1)
        customers = []
        if self.home is not None:
            home = (self.home[0], self.home[1], 0.0)
            for oid, o in self._order_status.items():
                if o["status"] == "delivered" or len(customers) >= MAX_CUSTOMERS:
                    continue
                fc = o.get("fc") if self._fc_counts else None
                around = home
                if fc is not None and int(fc) in self._fc_homes:
                    around = (*self._fc_homes[int(fc)], 0.0)
                lat, lon = destination(around, float(o["bearing_deg"]), float(o["distance_m"]))
                customers.append(
                    {
                        **({} if fc is None else {"fc": int(fc)}),
                        "id": oid if fc is None else oid[1],
                        "lat": round(lat, 7),
                        "lon": round(lon, 7),
                        "status": o["status"],
                        "uav": o["uav"],
                        "distance_m": o["distance_m"],
                        "mass_kg": o["mass_kg"],
                    }
                )
        counters = self._counters(uavs, done, have_events)
        region = self._region_rows(uavs, customers, done) if self._fc_counts else {}
        return {
            "kind": self.kind,
            "t_s": round(t_sim, 1),
            "horizon_s": self.horizon_s,
            "speedup": self.speedup,
            "eta_s": None
            if math.isinf(self.speed)
            else round((self._end_log - log_t) / self.speed, 1),
            "finished": self.finished,
            "fcs": [] if self.home is None else [[round(self.home[0], 7), round(self.home[1], 7)]],
            "uavs": sorted(uavs, key=lambda u: u["id"]),
            "customers": customers,
            "queue": sorted(k for k, o in self._order_status.items() if o["status"] == "queued")[
                :QUEUE_SHOWN
            ],
            "counters": counters,
            **region,
        }

    def _counters(
        self, uavs: list[dict[str, Any]], done: bool, have_events: bool
    ) -> dict[str, int | None]:
        in_air = sum(1 for u in uavs if u["state"] in ("deliver", "return", "flying"))
        summary = self.record.summary if self.record is not None else None
        if have_events:
            c: dict[str, int | None] = dict(self._counts)
            c["pending"] = int(c["orders"] or 0) - int(c["delivered"] or 0)
        else:
            c = dict.fromkeys(("orders", "delivered", "aborted", "lost", "pending"), None)
        if done and summary is not None:  # the record's own final numbers
            for k in ("orders", "delivered", "aborted", "lost", "pending"):
                if k in summary:
                    c[k] = summary[k]
        c["in_air"] = in_air
        c["queued"] = sum(1 for o in self._order_status.values() if o["status"] == "queued")
        return c


# -- the server ---------------------------------------------------------------------------


def _static(name: str) -> bytes:
    return resources.files("fleet_controller.ui").joinpath("static", name).read_bytes()


_STATIC = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}


class WebView:
    """Serve the page of ``source`` and push its frames (an async context manager).

    Parameters
    ----------
    source : LiveSource or ReplaySource
    host, port : str, int
        Where to listen (port 0: a free port; see :attr:`url`). Loopback by default; the
        page is read-only and has no authentication.
    tiles : str, optional
        XYZ tile URL template for the map background (the page then loads tiles from
        there); default: a plain metric grid, nothing loaded from elsewhere.
    rate_hz : float, default FRAME_HZ
        Frames per wall second.
    """

    def __init__(
        self,
        source: Any,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        tiles: str | None = None,
        rate_hz: float = FRAME_HZ,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        self.source = source
        self.host = host
        self.port = port
        self.tiles = validate_tile_url(tiles)
        self.rate_hz = rate_hz
        self.frames_sent = 0
        self.bytes_sent = 0
        self.frame_build_s = 0.0
        self._clients: set[asyncio.Queue[tuple[str, str] | None]] = set()
        self._runner: web.AppRunner | None = None
        self._task: asyncio.Task[None] | None = None
        self._sock: socket.socket | None = None
        self._last: dict[str, Any] | None = None
        self._static = {name: _static(name) for name in _STATIC}

    @property
    def url(self) -> str:
        """``http://host:port/`` of the page."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    @property
    def clients(self) -> int:
        """Pages connected now."""
        return len(self._clients)

    def _bind(self) -> socket.socket:
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        try:
            infos = socket.getaddrinfo(self.host, self.port, family, socket.SOCK_STREAM)
        except socket.gaierror as exc:
            raise ValueError(f"--web {self.host}:{self.port}: unknown host ({exc})") from None
        sock = socket.socket(infos[0][0], socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(infos[0][4])
            sock.listen(64)
        except OSError as exc:
            sock.close()
            who = "another program is listening there" if exc.errno == 98 else exc.strerror
            raise ValueError(
                f"--web {self.host}:{self.port}: cannot listen ({who}); "
                "give another port, or none for a free one"
            ) from None
        sock.setblocking(False)
        self.port = int(sock.getsockname()[1])
        return sock

    def _headers(self) -> dict[str, str]:
        img = "'self' data:"
        if self.tiles:
            from urllib.parse import urlsplit

            u = urlsplit(self.tiles.replace("{", "").replace("}", ""))
            img += f" {u.scheme}://{u.netloc}"
        return {
            "Content-Security-Policy": (
                f"default-src 'self'; img-src {img}; connect-src 'self'; "
                "style-src 'self'; script-src 'self'; object-src 'none'; base-uri 'none'"
            ),
            "X-Content-Type-Options": "nosniff",
            "Cache-Control": "no-store",
        }

    async def __aenter__(self) -> WebView:
        sock = self._bind()
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._file)
        app.router.add_get("/events", self._events)
        app.router.add_get("/frame.json", self._frame_json)
        app.router.add_get("/config.json", self._config_json)
        self._sock = sock
        try:
            self._runner = web.AppRunner(
                app, handle_signals=False, access_log=None, shutdown_timeout=1.0
            )
            await self._runner.setup()
            await web.SockSite(self._runner, sock).start()
        except BaseException:
            await self.close()
            raise
        self._task = asyncio.create_task(self._broadcast(), name="fleet[web].broadcast")
        if not _is_loopback(self.host):
            log.warning(
                "the web view listens on %s: anyone who can reach it sees the fleet", self.host
            )
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Stop pushing, end every page's stream, stop listening."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        for q in list(self._clients):
            _offer(q, None)
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    async def finish(self, linger_s: float = 0.5) -> None:
        """Push a last frame (``finished``) and an ``end`` event; give pages time to get it."""
        with contextlib.suppress(AttributeError):
            self.source.finished = True
        self._push_frame()
        for q in list(self._clients):
            _offer(q, ("end", "{}"))
        deadline = time.monotonic() + linger_s
        while any(not q.empty() for q in self._clients) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)

    # -- frames --------------------------------------------------------------------------

    def _build(self) -> dict[str, Any]:
        t = time.perf_counter()
        try:
            frame = self.source.frame()
        except Exception as exc:  # a view never stops a run
            log.exception("web: cannot build a frame")
            frame = {"kind": getattr(self.source, "kind", "?"), "error": repr(exc), "uavs": []}
        frame["track_add"] = self.source.tracks.take_new()
        self.frame_build_s += time.perf_counter() - t
        self._last = frame
        return frame

    def _push_frame(self) -> None:
        frame = self._build()
        if not self._clients:
            return
        data = json.dumps(frame, separators=(",", ":"))
        self.frames_sent += 1
        for q in list(self._clients):
            _offer(q, ("frame", data))

    async def _broadcast(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while True:
            self._push_frame()
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 5 * period:  # the loop was busy: do not catch up
                next_t = time.monotonic()

    # -- handlers ------------------------------------------------------------------------

    async def _index(self, request: web.Request) -> web.Response:
        return web.Response(
            body=self._static["index.html"],
            content_type="text/html",
            charset="utf-8",
            headers=self._headers(),
        )

    async def _file(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        if name not in _STATIC:
            raise web.HTTPNotFound()
        ctype, _, _ = _STATIC[name].partition(";")
        return web.Response(
            body=self._static[name], content_type=ctype, charset="utf-8", headers=self._headers()
        )

    def _config(self) -> dict[str, Any]:
        c = dict(self.source.config())
        c["tiles"] = self.tiles
        c["rate_hz"] = self.rate_hz
        return c

    async def _config_json(self, request: web.Request) -> web.Response:
        return web.json_response(self._config(), headers=self._headers())

    async def _frame_json(self, request: web.Request) -> web.Response:
        frame = self._last if self._last is not None else self._build()
        return web.json_response(frame, headers=self._headers())

    async def _events(self, request: web.Request) -> web.StreamResponse:
        resp = web.StreamResponse(
            headers={
                **self._headers(),
                "Content-Type": "text/event-stream",
                "X-Accel-Buffering": "no",
            }
        )
        await resp.prepare(request)
        q: asyncio.Queue[tuple[str, str] | None] = asyncio.Queue(CLIENT_BACKLOG)
        frame = self._last if self._last is not None else self._build()
        init = {"config": self._config(), "tracks": self.source.tracks.all(), "frame": frame}
        self._clients.add(q)
        try:
            await self._send(resp, "init", json.dumps(init, separators=(",", ":")))
            while True:
                item = await q.get()
                if item is None:
                    break
                await self._send(resp, *item)
                if item[0] == "end":
                    break
        except ConnectionError:
            pass
        finally:
            self._clients.discard(q)
        return resp

    async def _send(self, resp: web.StreamResponse, event: str, data: str) -> None:
        body = f"event: {event}\ndata: {data}\n\n".encode()
        self.bytes_sent += len(body)
        await resp.write(body)


def _offer(q: asyncio.Queue[Any], item: Any) -> None:
    """Queue ``item`` for a page, dropping its oldest frame if it is behind."""
    if q.full():
        with contextlib.suppress(asyncio.QueueEmpty):
            q.get_nowait()
    q.put_nowait(item)


def static_files() -> Iterable[Path]:
    """The page's files (for packaging checks)."""
    base = resources.files("fleet_controller.ui").joinpath("static")
    return [Path(str(base.joinpath(n))) for n in _STATIC]
