"""The record of one run (events and SoC over time) and its plots.

``fleet run --record FILE.jsonl`` and ``fleet sim --events FILE.jsonl`` write the same
JSON lines format; ``fleet report FILE.jsonl`` (or a ``fleet run --json`` /
``fleet sim --json`` record) draws it:

- ``soc``: the SoC of every UAV against time, with take-offs, deliveries, aborts and
  losses marked (one panel per UAV);
- ``soh``: each UAV's hidden SoH against its deliveries and aborts: what the agents
  learned about their batteries without ever being told.

One object per line, told apart by ``type``::

    {"type": "meta", "format": 1, "source": "fleet run", "uavs": 3, "horizon_s": ...,
     "speedup": 200.0, "wall_epoch_s": ..., "home": [lat, lon, alt], "sysids": [1, 2, 3],
     "soh": [...], "xi": 0.55}
    {"type": "order", "t_s": 12.5, "order_id": 0, "distance_m": ..., "mass_kg": ...,
     "bearing_deg": ...}
    {"type": "event", "t_s": 40.0, "uav_id": 2, "event": "takeoff", "order_id": 0,
     "soc_percent": 97.1}
    {"type": "soc", "t_s": 44.0, "uav_id": 2, "soc_percent": 96.2}
    {"type": "summary", ...}   (the run's --json record, last)

With several FCs (``fleet run --fcs N --record``) every line but the summary carries its
``fc``; ``uav_id`` is the region's (FC ``j``'s UAV ``i`` is ``j * uavs + i``, as in the
summary's ``uavs``), ``fc_uav_id`` the UAV's number at its FC, and ``order_id`` the FC's
own. The meta line lists the FCs: ``"fcs": [{"fc": 0, "home": [...], "uavs": 3,
"first_uav_id": 0, "wall_epoch_s": ...}, ...]`` (each FC has its own operation period,
so its own ``wall_epoch_s``). ``fleet report`` labels each UAV's panel with its FC.

Events are ``award``, ``takeoff``, ``delivered``, ``aborted``, ``landed``, ``returned``,
``released`` and ``lost``. SoC samples are thinned by :class:`Simplifier` (a sample is
kept only where the curve bends by more than ``soc_tol_percent``), and every event
carries the SoC at that moment. ``wall_epoch_s`` is the Unix time of sim time 0, so a
.tlog (which stamps frames with Unix time) can be put on the same time axis.

Nothing here imports matplotlib until a plot is drawn.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fleet_controller.core.config import SimConfig
    from fleet_controller.sim import SimResult

__all__ = [
    "RunRecord",
    "Simplifier",
    "build_run_report",
    "is_run_record",
    "load_run_record",
    "sim_record_lines",
    "write_sim_record",
]

log = logging.getLogger("fleet_controller.experiments.run_report")

FORMAT = 1
EVENTS = ("award", "takeoff", "delivered", "aborted", "landed", "returned", "released", "lost")

Point = tuple[float, float]


def vertical_deviation(a: Point, b: Point, p: Point) -> float:
    """|p.y - line(a, b) at p.x|: for time series (x is time)."""
    (x0, y0), (x1, y1) = a, b
    if x1 == x0:
        return abs(p[1] - y1)
    return abs(p[1] - (y0 + (y1 - y0) * (p[0] - x0) / (x1 - x0)))


def perpendicular_deviation(a: Point, b: Point, p: Point) -> float:
    """Distance from p to the segment a-b: for paths (x, y in metres)."""
    (x0, y0), (x1, y1) = a, b
    dx, dy = x1 - x0, y1 - y0
    den = dx * dx + dy * dy
    if den == 0.0:
        return math.hypot(p[0] - x0, p[1] - y0)
    u = min(max(((p[0] - x0) * dx + (p[1] - y0) * dy) / den, 0.0), 1.0)
    return math.hypot(p[0] - (x0 + u * dx), p[1] - (y0 + u * dy))


class Simplifier:
    """Streaming polyline simplification: keep a point only where the line bends.

    :meth:`add` returns the points that became final (0 or 1 of them): a point is final
    once a straight line from the previous final point to the newest point would pass
    more than ``tol`` from one of the points in between. :meth:`flush` makes the newest
    point final (at events, and at the end). The result stays within about ``tol`` of
    every point added (exactly while at most 16 points wait; past that the line is tested
    at a spread of them), with a handful of points per straight leg.

    Parameters
    ----------
    tol : float
        Largest deviation allowed (units of ``deviation``).
    deviation : callable, default :func:`vertical_deviation`
        ``deviation(a, b, p)`` of point ``p`` from the line ``a-b``.
    min_step : float, default 0
        A point closer than this to the previous one (by ``deviation(prev, prev, p)``)
        replaces it instead of being added: a vehicle parked at home adds nothing.
    max_pending : int, default 4096
        At most this many points wait for a decision. Past 16 of them, the line is tested
        at about 16 of them (evenly spread, and the newest), so the work per point stays
        bounded on long straight legs.
    """

    __slots__ = ("_anchor", "_buf", "deviation", "max_pending", "min_step", "tol")

    def __init__(
        self,
        tol: float,
        *,
        deviation: Callable[[Point, Point, Point], float] = vertical_deviation,
        min_step: float = 0.0,
        max_pending: int = 4096,
    ) -> None:
        if not (math.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
        self.tol = tol
        self.deviation = deviation
        self.min_step = min_step
        self.max_pending = max(1, max_pending)
        self._anchor: Point | None = None
        self._buf: list[Point] = []

    @property
    def last(self) -> Point | None:
        """The newest point added (final or not)."""
        return self._buf[-1] if self._buf else self._anchor

    def add(self, p: Point) -> list[Point]:
        """Add ``p``; the points that became final."""
        if self._anchor is None:
            self._anchor = p
            return [p]
        buf = self._buf
        if buf and self.min_step > 0 and self.deviation(buf[-1], buf[-1], p) < self.min_step:
            buf[-1] = p
            return []
        if not buf:
            if self.min_step > 0 and self.deviation(self._anchor, self._anchor, p) < self.min_step:
                return []
            buf.append(p)
            return []
        a, tol, dev = self._anchor, self.tol, self.deviation
        n = len(buf)
        # a long straight stretch is checked at ~16 points, not all: O(1) work per point
        probe = buf if n <= 16 else buf[:: n // 12] + buf[-3:]
        if n >= self.max_pending or any(dev(a, p, q) > tol for q in probe):
            final = buf[-1]
            self._anchor = final
            self._buf = [p]
            return [final]
        buf.append(p)
        return []

    def flush(self) -> list[Point]:
        """Make the newest point final (returns it, or nothing if it already is)."""
        if not self._buf:
            return []
        final = self._buf[-1]
        self._anchor = final
        self._buf = []
        return [final]


# -- the record of a fleet run ------------------------------------------------------------


def _num(v: float, nd: int = 3) -> float | None:
    return round(float(v), nd) if v is not None and math.isfinite(v) else None


def _fleet_soh(sim: SimConfig) -> list[float]:
    from fleet_controller.sim import fleet_soh

    return [float(v) for v in fleet_soh(sim)]


# -- the same record from the fast simulator ---------------------------------------------


def sim_record_lines(result: SimResult, config: SimConfig) -> Iterator[dict[str, Any]]:
    """The record of a ``Simulation(config, record_events=True).run()``, line by line.

    The simulator logs take-off SoCs and landing SoCs; the SoC at a delivery or abort and
    along the charge curve is computed from the energy model with each UAV's SoH (what
    the simulator itself does), so the result has the same form as a ``fleet run``
    record.
    """
    import energy
    from fleet_controller.sim import order_schedule

    c = result.metrics["config"]
    soh = [float(v) for v in c["soh"]]
    params = config.energy
    tol = 0.2
    tau = params.charge_time_constant_s
    horizon = config.horizon_s
    _, dist, mass, bearing = order_schedule(config)
    yield {
        "type": "meta",
        "format": FORMAT,
        "source": "fleet sim",
        "uavs": config.uavs,
        "horizon_s": horizon,
        "speedup": None,
        "wall_epoch_s": None,
        "home": None,
        "sysids": None,
        "soh": soh,
        "xi": config.xi,
        "strategy": config.strategy,
    }
    # per UAV: (time, soc) where charging started, and the current flight
    charge_from: dict[int, tuple[float, float]] = {i: (0.0, 100.0) for i in range(config.uavs)}
    flight: dict[int, tuple[float, float, float]] = {}  # takeoff t, soc, payload

    def charging(i: int, until: float) -> Iterator[dict[str, Any]]:
        t0, s0 = charge_from[i]
        if until <= t0:
            return
        # sample the charge curve where it bends by ~tol: dSoC/dt = (100 - soc) / tau
        t = t0
        while True:
            soc = float(energy.soc_after_charging(s0, t - t0, params))
            step = max(math.sqrt(8 * tol * tau * tau / max(100.0 - soc, 1e-9)), 60.0)
            t = min(t + step, until)
            if t >= until:
                return
            v = float(energy.soc_after_charging(s0, t - t0, params))
            yield {"type": "soc", "t_s": _num(t), "uav_id": i, "soc_percent": _num(v)}

    def ev(t: float, i: int, name: str, oid: Any, soc: float) -> dict[str, Any]:
        return {
            "type": "event",
            "t_s": _num(t),
            "uav_id": i,
            "event": name,
            "order_id": None if oid is None else int(oid),
            "soc_percent": _num(soc),
        }

    for i in range(config.uavs):  # every battery starts full
        yield {"type": "soc", "t_s": 0.0, "uav_id": i, "soc_percent": 100.0}
    for row in result.events:
        t, name, i, oid = float(row[0]), str(row[1]), int(row[2]), row[3]
        detail = row[4] if len(row) > 4 else None
        if name == "order":
            k = int(oid)
            yield {
                "type": "order",
                "t_s": _num(t),
                "order_id": k,
                "distance_m": _num(float(dist[k]), 1),
                "mass_kg": _num(float(mass[k]), 4),
                "bearing_deg": _num(float(bearing[k]), 3),
            }
        elif name == "award":
            t0, s0 = charge_from[i]
            yield ev(t, i, "award", oid, float(energy.soc_after_charging(s0, t - t0, params)))
        elif name == "takeoff":
            yield from charging(i, t)
            t0, s0 = charge_from[i]
            soc = float(energy.soc_after_charging(s0, t - t0, params))
            flight[i] = (t, soc, float(mass[int(oid)]))
            yield ev(t, i, "takeoff", oid, soc)
        elif name in ("delivered", "aborted", "lost"):
            tf, sf, m = flight.get(i, (t, math.nan, 0.0))
            soc = sf - float(energy.discharge_rate_pct_s(m, soh[i], params)) * (t - tf)
            if name == "lost":
                soc = 0.0
            yield ev(t, i, name, oid, soc)
            if name == "delivered":
                flight[i] = (t, soc, 0.0)
            else:
                flight[i] = (t, soc, m)
        elif name == "landed":
            soc = float(detail) if detail is not None else math.nan
            flight.pop(i, None)
            charge_from[i] = (t, soc)
            yield ev(t, i, "landed", None, soc)
            if oid is not None:
                yield ev(t, i, "returned", oid, soc)
        elif name == "released":
            yield ev(t, i, "released", oid, math.nan)
    for i in range(config.uavs):
        if i not in flight:
            yield from charging(i, horizon)
            t0, s0 = charge_from[i]
            if horizon > t0:
                v = float(energy.soc_after_charging(s0, horizon - t0, params))
                yield {"type": "soc", "t_s": _num(horizon), "uav_id": i, "soc_percent": _num(v)}
    yield {"type": "summary", **result.metrics}


def write_sim_record(path: str | Path, result: SimResult, config: SimConfig) -> int:
    """Write :func:`sim_record_lines` to ``path``; the number of lines."""
    n = 0
    try:
        with Path(path).open("w") as f:
            for line in sim_record_lines(result, config):
                f.write(json.dumps(line, separators=(",", ":")) + "\n")
                n += 1
    except OSError as exc:
        raise ValueError(f"--events {str(path)!r}: cannot write: {exc.strerror}") from None
    return n


# -- reading -------------------------------------------------------------------------------


@dataclass(slots=True)
class RunRecord:
    """A run read back: the meta line, the summary, and per-UAV series."""

    path: Path
    meta: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    orders: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    soc: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    _fcs_of: dict[int, tuple[int, int]] | None = field(default=None, repr=False)

    @property
    def has_series(self) -> bool:
        """Whether there is anything to plot against time (a record, not only --json)."""
        return bool(self.soc or self.events)

    def uav_ids(self) -> list[int]:
        """Every UAV of the run."""
        n = self.meta.get("uavs") or (len(self.summary["uavs"]) if self.summary else 0)
        ids = set(range(int(n))) | set(self.soc) | {int(e["uav_id"]) for e in self.events}
        return sorted(ids)

    def fc_of(self, uav_id: int) -> tuple[int, int] | None:
        """``(fc, uav at that FC)`` of a UAV of a record with several FCs, else None."""
        if self._fcs_of is None:
            self._fcs_of = _fcs_of(self)
        return self._fcs_of.get(uav_id)

    def uav_label(self, uav_id: int, *, short: bool = False) -> str:
        """``UAV 3``, or with several FCs ``FC 1 UAV 0`` (``1:0`` when ``short``)."""
        at = self.fc_of(uav_id)
        if at is None:
            return str(uav_id) if short else f"UAV {uav_id}"
        return f"{at[0]}:{at[1]}" if short else f"FC {at[0]} UAV {at[1]}"

    def soc_series(self, uav_id: int) -> list[tuple[float, float]]:
        """(t_s, SoC %) of one UAV: samples and events merged in time order."""
        pts = list(self.soc.get(uav_id, []))
        for e in self.events:
            if e["uav_id"] == uav_id and e.get("soc_percent") is not None:
                pts.append((float(e["t_s"]), float(e["soc_percent"])))
        return sorted(set(pts))

    def per_uav(self) -> list[dict[str, Any]]:
        """Per-UAV SoH, deliveries and aborts (the summary's ``uavs``, else counted)."""
        if self.summary and isinstance(self.summary.get("uavs"), list):
            return list(self.summary["uavs"])
        soh = self.meta.get("soh") or []
        out = []
        for i in self.uav_ids():
            mine = [e["event"] for e in self.events if e["uav_id"] == i]
            out.append(
                {
                    "uav_id": i,
                    "soh": soh[i] if i < len(soh) else None,
                    "delivered": mine.count("delivered"),
                    "aborted": mine.count("aborted"),
                }
            )
        return out


def _whole(v: Any, what: str, limit: int = 1_000_000) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= limit:
        raise ValueError(f"{what} must be a whole number in [0, {limit}], got {v!r}")
    return v


def _meta_fcs(fcs: Any) -> list[dict[str, Any]]:
    """The meta line's ``fcs`` (several FCs), checked: each FC's index, first UAV id,
    fleet size and home; UAV ranges that do not overlap."""
    if not isinstance(fcs, list) or not fcs or len(fcs) > 10_000:
        raise ValueError(f"meta fcs must be a list of 1 to 10000 FCs, got {str(fcs)[:80]!r}")
    out = []
    spans: list[tuple[int, int, int]] = []
    for f in fcs:
        if not isinstance(f, dict):
            raise ValueError(f"meta fcs: each FC must be an object, got {str(f)[:80]!r}")
        j = _whole(f.get("fc"), "meta fcs: fc")
        first = _whole(f.get("first_uav_id"), f"meta fcs: FC {j}'s first_uav_id")
        n = _whole(f.get("uavs"), f"meta fcs: FC {j}'s uavs")
        spans.append((first, first + n, j))
        home = f.get("home")
        if home is not None and not (
            isinstance(home, list)
            and len(home) >= 2
            and all(isinstance(x, int | float) and math.isfinite(x) for x in home)
            and -90 <= home[0] <= 90
            and -180 <= home[1] <= 180
        ):
            raise ValueError(f"meta fcs: FC {j}'s home must be [lat, lon, ...], got {home!r}")
        out.append({**f, "fc": j, "first_uav_id": first, "uavs": n, "home": home})
    spans.sort()
    for (_, end, a), (start, _, b) in itertools.pairwise(spans):
        if start < end:
            raise ValueError(f"meta fcs: the UAV ids of FCs {a} and {b} overlap")
    if len({f["fc"] for f in out}) != len(out):
        raise ValueError("meta fcs: an FC is listed twice")
    return out


def _fcs_of(rec: RunRecord) -> dict[int, tuple[int, int]]:
    """Each UAV's ``(fc, uav at that FC)``: from the meta line's ``fcs``, else from a
    region summary's ``uavs`` (each with its ``fc``); empty with one FC."""
    out: dict[int, tuple[int, int]] = {}
    for f in rec.meta.get("fcs") or []:
        first, n, j = int(f["first_uav_id"]), int(f["uavs"]), int(f["fc"])
        out.update({first + i: (j, i) for i in range(n)})
    summary = rec.summary or {}
    uavs = summary.get("uavs")
    if out or not isinstance(uavs, list) or not isinstance(summary.get("fcs"), list):
        return out
    firsts: dict[int, int] = {}
    for u in uavs:
        if isinstance(u, dict) and u.get("fc") is not None:
            j, uid = int(u["fc"]), int(u["uav_id"])
            first = firsts.setdefault(j, uid)
            out[uid] = (j, uid - first)
    return out


def _first_object(path: Path) -> dict[str, Any] | None:
    try:
        with path.open() as f:
            head = f.readline()
            if head.strip().startswith("{") and not head.rstrip().endswith("}"):
                head += f.read()  # a pretty-printed single object
    except (OSError, UnicodeDecodeError):
        return None
    try:
        obj = json.loads(head)
    except json.JSONDecodeError:
        return None
    return obj if isinstance(obj, dict) else None


def is_run_record(path: str | Path) -> bool:
    """True if ``path`` is a file holding a run record (JSON lines) or a run's --json."""
    p = Path(path)
    if not p.is_file():
        return False
    obj = _first_object(p)
    if obj is None:
        return False
    return obj.get("type") == "meta" or ("uavs" in obj and "delivered" in obj)


def load_run_record(path: str | Path) -> RunRecord:
    """Read a record (JSON lines) or a ``--json`` summary; bad lines are an error."""
    p = Path(path)
    rec = RunRecord(path=p)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ValueError(f"{str(path)!r}: cannot read: {exc.strerror}") from None
    stripped = text.strip()
    if stripped.startswith("{") and "\n" in stripped:
        try:  # one pretty-printed object
            obj = json.loads(stripped)
        except json.JSONDecodeError:
            obj = None
        if isinstance(obj, dict) and obj.get("type") is None:
            rec.summary = obj
            return rec
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{str(path)!r} line {n}: not JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise ValueError(f"{str(path)!r} line {n}: not a JSON object")
        kind = obj.get("type")
        try:
            if kind == "meta":
                if obj.get("fcs") is not None:
                    obj["fcs"] = _meta_fcs(obj["fcs"])
                rec.meta = obj
            elif kind == "summary" or (kind is None and "delivered" in obj):
                rec.summary = {k: v for k, v in obj.items() if k != "type"}
            elif kind == "order":
                if obj.get("fc") is not None:
                    obj["fc"] = _whole(obj["fc"], "fc")
                rec.orders.append(obj)
            elif kind == "event":
                if obj["event"] not in EVENTS:
                    raise ValueError(f"unknown event {obj['event']!r}")
                obj["uav_id"] = int(obj["uav_id"])
                if obj.get("fc") is not None:
                    obj["fc"] = _whole(obj["fc"], "fc")
                obj["t_s"] = float(obj["t_s"])
                rec.events.append(obj)
            elif kind == "soc":
                if obj["soc_percent"] is not None:
                    rec.soc.setdefault(int(obj["uav_id"]), []).append(
                        (float(obj["t_s"]), float(obj["soc_percent"]))
                    )
            else:
                raise ValueError(f"unknown line type {kind!r}")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{str(path)!r} line {n}: {exc}") from None
    return rec


# -- plots -----------------------------------------------------------------------------------

_MARKS = {  # event: (marker, colour, label)
    "takeoff": ("^", "tab:blue", "take-off"),
    "delivered": ("o", "tab:green", "delivered"),
    "aborted": ("X", "tab:red", "aborted"),
    "lost": ("*", "black", "lost"),
}


def _plot_soc(rec: RunRecord, out_dir: Path, formats: Iterable[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ids = rec.uav_ids()
    n_fcs = len({at[0] for i in ids if (at := rec.fc_of(i)) is not None})

    def line(i: int) -> Any:  # several FCs: each FC's UAVs in a colour of its own
        at = rec.fc_of(i)
        return "0.3" if at is None else plt.get_cmap("tab10")(at[0] % 10)

    horizon = float(rec.meta.get("horizon_s") or 0.0)
    span = max([horizon] + [t for i in ids for t, _ in rec.soc_series(i)] + [1.0])
    scale, unit = (3600.0, "h") if span >= 3 * 3600 else (60.0, "min")
    soh = rec.meta.get("soh") or [u.get("soh") for u in rec.per_uav()]
    fig, axes = plt.subplots(
        len(ids), 1, figsize=(10, 0.9 + 1.1 * len(ids)), sharex=True, squeeze=False
    )
    for ax, i in zip(axes[:, 0], ids, strict=True):
        pts = rec.soc_series(i)
        if pts:
            ax.plot([t / scale for t, _ in pts], [v for _, v in pts], lw=0.9, color=line(i))
        for ev, (marker, colour, label) in _MARKS.items():
            xs = [
                (e["t_s"] / scale, e["soc_percent"])
                for e in rec.events
                if e["uav_id"] == i and e["event"] == ev and e.get("soc_percent") is not None
            ]
            if xs:
                ax.scatter(*zip(*xs, strict=True), marker=marker, s=22, color=colour, label=label)
        ax.set_ylim(-3, 103)
        ax.set_yticks([0, 50, 100])
        h = soh[i] if i < len(soh) and soh[i] is not None else None
        ax.set_ylabel(rec.uav_label(i) + ("" if h is None else f"\nSoH {h:.2f}"), fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(f"sim time ({unit})")
    handles = {}
    for ax in axes[:, 0]:
        for hdl, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, hdl)
    if handles:
        fig.legend(handles.values(), handles.keys(), loc="upper right", ncol=len(handles))
    src = rec.meta.get("source", "run")
    fcs = f", {n_fcs} FCs" if n_fcs > 1 else ""
    fig.suptitle(f"SoC per UAV ({src}{fcs}, {rec.path.name})", x=0.02, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    out = []
    for fmt in formats:
        target = out_dir / f"soc.{fmt}"
        fig.savefig(target, dpi=110)
        out.append(target)
    plt.close(fig)
    return out


def _plot_soh(rec: RunRecord, out_dir: Path, formats: Iterable[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [u for u in rec.per_uav() if u.get("soh") is not None]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    x = [float(u["soh"]) for u in rows]
    ax.scatter(x, [u["delivered"] for u in rows], color="tab:green", label="deliveries")
    ax.scatter(x, [u["aborted"] for u in rows], color="tab:red", marker="X", label="aborts")
    for u in rows:
        ax.annotate(
            rec.uav_label(int(u["uav_id"]), short=True), (float(u["soh"]), u["delivered"]),
            fontsize=7, xytext=(3, 2),
            textcoords="offset points",
        )  # fmt: skip
    ax.set_xlabel("hidden SoH (never seen by the agents)")
    ax.set_ylabel("attempts")
    ax.set_title(f"What each UAV learned about its battery ({rec.path.name})", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = []
    for fmt in formats:
        target = out_dir / f"soh.{fmt}"
        fig.savefig(target, dpi=110)
        out.append(target)
    plt.close(fig)
    return out


def build_run_report(
    path: str | Path, out: str | Path | None = None, *, formats: Iterable[str] = ("png",)
) -> tuple[list[Path], list[str]]:
    """Draw the plots of one run record into ``out`` (default ``<record>-report/``).

    Returns the files written and the plots skipped (with the reason).
    """
    rec = load_run_record(path)
    p = Path(path)
    target = Path(out) if out else p.with_name(p.stem + "-report")
    target.mkdir(parents=True, exist_ok=True)
    fmts = [f for f in formats if f]
    if not fmts:
        raise ValueError("--format: give at least one figure format")
    files: list[Path] = []
    skipped: list[str] = []
    if rec.has_series:
        files += _plot_soc(rec, target, fmts)
    else:
        skipped.append(
            "soc: the record has no time series (write one with fleet run --record FILE.jsonl "
            "or fleet sim --events FILE.jsonl)"
        )
    if any(u.get("soh") is not None for u in rec.per_uav()):
        files += _plot_soh(rec, target, fmts)
    else:
        skipped.append("soh: the record has no per-UAV SoH")
    return files, skipped
