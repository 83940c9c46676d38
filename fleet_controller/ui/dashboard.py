"""``fleet run --dashboard``: a live terminal view of a run (rich).

:func:`render` is a pure function of a :class:`~fleet_controller.runtime.live.LiveRun`: a header
(sim time, hours done, configured and measured speedup, the FC's counters) over one row
per UAV (state, SoC bar, order, bid, link, last reason). :func:`live_dashboard` redraws it
a few times a wall second until it is cancelled. With several FCs (a
:class:`~fleet_controller.runtime.region.RegionRun`, ``fleet run --fcs N``) the header
holds the totals, a table has one row per FC (where it is, its UAVs per state, its
counters) and the UAV table names each UAV's FC.

The dashboard only reads the run; nothing it does may stop the run. A frame that fails to
render is logged and replaced by a one-line notice, and a console that cannot be written
to ends the dashboard, not the run. On a terminal it draws in place (rich ``Live``); when
the console is not a terminal (a pipe, a log file) it prints a plain frame every few
seconds and a last one when it stops. It writes to stderr by default so that ``fleet run
--json --dashboard`` keeps stdout for the JSON.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import statistics
import sys
import time
from collections import deque
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.table import Table
from rich.text import Text

from fleet_controller.core.agent import UavState
from fleet_controller.core.vehicle import LandedState
from fleet_controller.ui.fcs import fc_home, region_counters, state_counts

if TYPE_CHECKING:
    from fleet_controller.runtime import AgentService
    from fleet_controller.runtime.live import LiveRun

__all__ = ["SpeedMeter", "fleet_counters", "live_dashboard", "render"]

log = logging.getLogger("fleet_controller.ui.dashboard")

SOC_BAR_WIDTH = 20  # characters for 0-100 %
PLAIN_PERIOD_S = 10.0  # wall seconds between frames when the console is not a terminal

_STATE_STYLE = {
    UavState.WAIT: "green",
    UavState.PREPARE: "cyan",
    UavState.DELIVER: "bold yellow",
    UavState.RETURN: "bold blue",
    UavState.LOST: "bold red",
}


class SpeedMeter:
    """Measured speedup: sim seconds per wall second over a sliding window.

    Sim time is read from each vehicle's own clock (its battery timestamps), so an emulator
    or a SITL that falls behind shows here; the result is the median over the vehicles
    (each SITL instance has its own boot time, so each clock is only compared with
    itself). Without any telemetry it is ``None``.
    """

    def __init__(self, window_s: float = 5.0) -> None:
        self.window_s = window_s
        self._samples: dict[Any, deque[tuple[float, float]]] = {}

    def sample(self, run: LiveRun, wall_s: float | None = None) -> float | None:
        """Record the vehicles' sim times now; the rate over the window (None until known)."""
        wall = time.monotonic() if wall_s is None else wall_s
        rates = []
        for key, s in _services(run):
            b = s.vehicle.battery
            if b is None or not math.isfinite(b.time_s):
                continue
            q = self._samples.setdefault(key, deque())
            if q and b.time_s < q[-1][1]:
                q.clear()  # the vehicle restarted (its clock went back)
            q.append((wall, b.time_s))
            while len(q) > 2 and wall - q[1][0] >= self.window_s:
                q.popleft()
            (w0, t0), (w1, t1) = q[0], q[-1]
            if w1 - w0 >= 0.5:
                rates.append((t1 - t0) / (w1 - w0))
        return statistics.median(rates) if rates else None


def _fc_runs(run: Any) -> list[tuple[int, LiveRun]] | None:
    """A region's FCs as ``(fc, run)``; None for one FC's run."""
    runs = getattr(run, "runs", None)
    if runs is None:
        return None
    return list(zip(run.indices, runs, strict=True))


def _services(run: Any) -> Iterator[tuple[Any, AgentService]]:
    """Every agent of ``run`` (of every FC of a region) with its key: ``uav_id``, or
    ``(fc, uav_id)``."""
    fcs = _fc_runs(run)
    if fcs is None:
        for s in run.agents:
            yield s.uav_id, s
        return
    for j, r in fcs:
        for s in r.agents:
            yield (j, s.uav_id), s


def _hmm(t_s: float) -> str:
    minutes = int(max(t_s, 0.0) // 60)
    return f"{minutes // 60}:{minutes % 60:02d}"


def soc_bar(soc_percent: float, width: int = SOC_BAR_WIDTH) -> Text:
    """A coloured bar for a state of charge in % (green > 60, yellow > 30, else red)."""
    if not math.isfinite(soc_percent):
        return Text("·" * width + "    - %", style="dim")
    soc = min(max(soc_percent, 0.0), 100.0)
    full = round(soc / 100.0 * width)
    style = "green" if soc > 60 else "yellow" if soc > 30 else "red"
    bar = Text("█" * full, style=style)
    bar.append("░" * (width - full), style="dim")
    bar.append(f" {soc:5.1f} %")
    return bar


def _bid_text(s: AgentService) -> str:
    bid = s.current_bid
    if bid is None:
        return "-"
    if bid.kind == "reservation":  # value is the forecast wait (s)
        return f"wait {bid.value:.0f} s (reservation)"
    return f"{bid.value:+.3f} ({bid.kind})"


def _link_text(s: AgentService) -> Text:
    st = s.vehicle.status
    if not st.connected:
        return Text("NO LINK", style="bold red")
    t = Text("ok ", style="green")
    t.append("armed " if st.armed else "disarmed ", style="bold" if st.armed else "dim")
    t.append(st.mode or "?")
    if st.landed is not LandedState.ON_GROUND:
        t.append(f" {st.landed.value}", style="cyan")
    if st.emergency:
        t.append(" EMERGENCY", style="bold red")
    return t


_COUNTERS = (
    "orders",
    "delivered",
    "aborted",
    "lost",
    "pending",
    "in_air",
    "queued",
    "withdrawn",
    "rejected",
)


_IN_AIR = (UavState.DELIVER, UavState.RETURN)


def fleet_counters(run: LiveRun) -> dict[str, int]:
    """The FC's counters now, defined as in the run's ``--json`` record.

    ``orders``, ``delivered``, ``aborted``, ``lost`` and ``pending`` (orders not delivered)
    are the record's keys; ``in_air`` counts UAVs delivering or returning, ``queued`` the
    orders waiting for a UAV, ``withdrawn`` the UAVs the FC has taken out of auctions at
    least once (silent, link lost, ...), ``rejected`` the submitted orders refused.
    """
    fc = run.fc
    if fc is None:
        return dict.fromkeys(_COUNTERS, 0)
    orders = len(fc.fc.records)
    delivered = sum(1 for r in fc.fc.records.values() if r.status == "delivered")
    return {
        "orders": orders,
        "delivered": delivered,
        "aborted": fc.stats.aborted,
        "lost": fc.stats.lost,
        "pending": orders - delivered,
        "in_air": sum(1 for s in run.agents if s.agent.state in _IN_AIR)
        if run.agents  # else as the FC last heard (fleet fc)
        else sum(1 for st, _ in fc.status.values() if st.state in _IN_AIR),
        "queued": len(fc.fc.queue),
        "withdrawn": len({uid for _, uid, _ in fc.stats.withdrawn}),
        "rejected": fc.stats.rejected_orders,
    }


def _header(run: LiveRun, measured_speedup: float | None) -> Table:
    c, whose = fleet_counters(run), f"{len(run.agents)} UAVs, {run.config.sim.strategy}"
    return _head(run.config, run.sim_time_s(), c, measured_speedup, "fleet", whose)


def _head(
    cfg: Any,
    now: float,
    c: dict[str, int],
    measured_speedup: float | None,
    label: str,
    whose: str,
) -> Table:
    """The two header rows: time and speed and ``label whose``, then the counters ``c``."""
    measured = "-" if measured_speedup is None else f"{measured_speedup:.0f}x"
    head = Table.grid(padding=(0, 3))
    for _ in range(4):
        head.add_column()
    head.add_row(
        Text.assemble(("sim ", "dim"), (_hmm(now), "bold")),
        Text.assemble(("hours ", "dim"), f"{now / 3600:.2f} / {cfg.hours:g}"),
        Text.assemble(("speedup ", "dim"), f"{cfg.speedup:g}x set, {measured} measured"),
        Text.assemble((f"{label} ", "dim"), whose),
    )
    head.add_row(
        Text.assemble(("queue ", "dim"), (str(c["queued"]), "bold")),
        Text.assemble(("orders ", "dim"), str(c["orders"])),
        Text.assemble(("delivered ", "dim"), (str(c["delivered"]), "bold green")),
        Text.assemble(
            ("aborted ", "dim"),
            (str(c["aborted"]), "yellow" if c["aborted"] else ""),
            ("  lost ", "dim"),
            (str(c["lost"]), "bold red" if c["lost"] else ""),
            ("  withdrawn ", "dim"),
            (str(c["withdrawn"]), "red" if c["withdrawn"] else ""),
        ),
    )
    return head


def _uav_table(run: LiveRun) -> Table:
    fcs = _fc_runs(run)
    table = Table(expand=True, show_edge=False, pad_edge=False)
    table.add_column("UAV", no_wrap=True, min_width=None if fcs is None else 10)
    table.add_column("state", no_wrap=True)
    table.add_column("SoC", no_wrap=True, width=SOC_BAR_WIDTH + 8)
    table.add_column("order", justify="right", no_wrap=True)
    table.add_column("bid", no_wrap=True)
    table.add_column("link", no_wrap=True)
    table.add_column("last reason", overflow="ellipsis", no_wrap=True, ratio=1)
    for key, s in _services(run):
        state = s.agent.state
        table.add_row(
            f"uav-{s.uav_id:02d}" if fcs is None else f"fc{key[0]} uav-{s.uav_id:02d}",
            Text(state.value, style=_STATE_STYLE.get(state, "")),
            soc_bar(s.soc()),
            "-" if s.current_order is None else f"#{s.current_order}",
            _bid_text(s),
            _link_text(s),
            Text(s.last_reason or "", style="dim"),
        )
    return table


def _region_header(fcs: list[tuple[int, LiveRun]], measured_speedup: float | None) -> Table:
    cfg = fcs[0][1].config
    now = min(r.sim_time_s() for _, r in fcs)
    c = region_counters(fleet_counters(r) for _, r in fcs)
    uavs = sum(len(r.agents) for _, r in fcs)
    whose = f"{len(fcs)} FCs, {uavs} UAVs, {cfg.sim.strategy}"
    return _head(cfg, now, c, measured_speedup, "region", whose)


_FC_COLUMNS = (  # counter, column heading
    ("orders", "orders"),
    ("delivered", "deliv."),
    ("aborted", "abort."),
    ("lost", "lost"),
    ("pending", "pend."),
    ("in_air", "in air"),
    ("queued", "queued"),
)


def _fc_table(fcs: list[tuple[int, LiveRun]]) -> Table:
    """One row per FC and one for all: its UAVs per state and its counters; where each
    FC is under the table."""
    where = []
    for j, r in fcs:
        home = fc_home(r)
        where.append(f"fc{j} at " + ("?" if home is None else f"{home[0]:.5f}, {home[1]:.5f}"))
    table = Table(
        expand=True,
        show_edge=False,
        pad_edge=False,
        caption="; ".join(where),
        caption_justify="left",
        caption_style="dim",
    )
    table.add_column("FC", no_wrap=True)
    table.add_column("UAVs", ratio=1)
    for _, heading in _FC_COLUMNS:
        table.add_column(heading, justify="right", no_wrap=True)
    counters = []
    for j, r in fcs:
        c = fleet_counters(r)
        counters.append(c)
        states = state_counts(r)
        summary = Text(f"{len(r.agents)}:")
        for state in UavState:
            n = states.get(state.value, 0)
            if n:
                summary.append(f" {n} {state.value}", style=_STATE_STYLE.get(state, ""))
        table.add_row(f"fc{j}", summary, *(str(c[k]) for k, _ in _FC_COLUMNS))
    total = region_counters(counters)
    table.add_row(
        Text("all", style="bold"),
        Text(str(sum(len(r.agents) for _, r in fcs)), style="bold"),
        *(Text(str(total[k]), style="bold") for k, _ in _FC_COLUMNS),
    )
    return table


def render(run: LiveRun, *, measured_speedup: float | None = None) -> RenderableType:
    """One frame of the dashboard for ``run`` as it is now (pure: only reads ``run``).

    ``run`` may be a region (several FCs): totals, a row per FC, every FC's UAVs."""
    fcs = _fc_runs(run)
    if fcs is not None:
        started = [(j, r) for j, r in fcs if r.fc is not None and r.clock is not None]
        if not started:
            n = run.config.sim.n_fcs
            return Text(f"fleet run: starting {n} FCs ...", style="dim")
        return Group(
            _region_header(started, measured_speedup),
            Text(""),
            _fc_table(started),
            Text(""),
            _uav_table(run),
        )
    if run.fc is None or run.clock is None:
        return Text(f"fleet run: starting {run.config.sim.uavs} vehicles ...", style="dim")
    return Group(_header(run, measured_speedup), Text(""), _uav_table(run))


class _Frames:
    """render() that never raises: errors are logged (with a traceback the first time)."""

    def __init__(self, run: LiveRun) -> None:
        self.run = run
        self.meter = SpeedMeter()
        self.errors = 0

    def __call__(self) -> RenderableType:
        try:
            return render(self.run, measured_speedup=self.meter.sample(self.run))
        except Exception as exc:
            self.errors += 1
            if self.errors == 1:
                log.exception("dashboard: cannot render a frame")
            else:
                log.warning("dashboard: cannot render a frame (%d so far): %r", self.errors, exc)
            return Text(f"dashboard: cannot render this frame: {exc!r}", style="red")


@contextlib.contextmanager
def _logs_above(original: object) -> Iterator[None]:
    """Send the root logger's handlers on ``original`` (stderr) through the Live's proxy.

    A handler keeps the stream it was made with, so without this a warning would be
    written in the middle of the live view instead of above it.
    """
    if sys.stderr is original:  # the Live did not redirect stderr
        yield
        return
    moved = [
        h
        for h in logging.getLogger().handlers
        if isinstance(h, logging.StreamHandler) and h.stream is original
    ]
    for h in moved:
        h.setStream(sys.stderr)
    try:
        yield
    finally:
        for h in moved:
            h.setStream(original)


async def live_dashboard(
    run: LiveRun, *, refresh_hz: float = 4.0, console: Console | None = None
) -> None:
    """Show :func:`render` of ``run`` until cancelled; restores the terminal on the way out."""
    if not (math.isfinite(refresh_hz) and refresh_hz > 0):
        raise ValueError(f"refresh_hz must be a finite number > 0, got {refresh_hz!r}")
    console = console or Console(stderr=True)
    frames = _Frames(run)
    try:
        if console.is_terminal and not console.is_dumb_terminal:
            await _draw_live(console, frames, 1.0 / refresh_hz)
        else:
            await _print_plain(console, frames, max(PLAIN_PERIOD_S, 1.0 / refresh_hz))
    except asyncio.CancelledError:
        raise
    except Exception:  # the console, not a frame: give up the view, keep the run
        log.exception("dashboard: stopped (the console failed)")


async def _draw_live(console: Console, frames: _Frames, period_s: float) -> None:
    stderr = sys.stderr
    live = Live(frames(), console=console, auto_refresh=False, redirect_stdout=False)
    with live, _logs_above(stderr):
        while True:
            await asyncio.sleep(period_s)
            live.update(frames(), refresh=True)
    # leaving the with block (also on cancellation) stops the Live and shows the cursor


async def _print_plain(console: Console, frames: _Frames, period_s: float) -> None:
    try:
        while True:
            console.print(frames())
            await asyncio.sleep(period_s)
    finally:
        console.print(frames())  # the state at the end
