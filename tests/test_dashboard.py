"""``fleet run --dashboard``: frames of real runs, cancellation, and failures that must not
reach the run."""

from __future__ import annotations

import asyncio
import io
import logging
import re
from collections.abc import Awaitable, Callable
from contextlib import AsyncExitStack
from types import SimpleNamespace

import pytest
from rich.console import Console

from fleet_controller.core.agent import UavState
from fleet_controller.core.config import SimConfig
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.runtime.live import LiveConfig, LiveRun, run_live
from fleet_controller.sim import fleet_soh
from fleet_controller.testing import FakeVehicle
from fleet_controller.ui import dashboard
from fleet_controller.ui.dashboard import SpeedMeter, live_dashboard, render, soc_bar

SHOW_CURSOR = "\x1b[?25h"
HIDE_CURSOR = "\x1b[?25l"
_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


def plain_console() -> Console:
    return Console(file=io.StringIO(), force_terminal=False, width=120)


def terminal_console() -> Console:
    return Console(file=io.StringIO(), force_terminal=True, width=120)


def text_of(console: Console) -> str:
    return console.file.getvalue()  # type: ignore[attr-defined]


def frame(run: LiveRun, **kw: object) -> str:
    c = plain_console()
    c.print(render(run, **kw))  # type: ignore[arg-type]
    return text_of(c)


async def emulated_run(during: Callable[[LiveRun], Awaitable[None]]) -> tuple[LiveRun, dict]:
    """A short real ``run_live`` (3 emulated vehicles, 0.5 sim h at 500x) with ``during``
    running next to it from the moment the run has started."""
    cfg = LiveConfig(sim=SimConfig(uavs=3, tau_min=3.0, xi=0.55), hours=0.5, speedup=500.0)
    started: asyncio.Future[LiveRun] = asyncio.get_running_loop().create_future()

    async def side() -> None:
        await during(await started)

    side_task = asyncio.create_task(side())
    metrics = await asyncio.wait_for(run_live(cfg, on_start=started.set_result), timeout=60)
    await asyncio.wait_for(side_task, timeout=10)
    return started.result(), metrics


async def run_dashboard_for(run: LiveRun, console: Console, wall_s: float) -> None:
    task = asyncio.create_task(live_dashboard(run, refresh_hz=10.0, console=console))
    await asyncio.sleep(wall_s)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


@pytest.mark.asyncio
@pytest.mark.network
@pytest.mark.slow
async def test_frames_of_a_real_run_and_cancelled_dashboards() -> None:
    term, plain = terminal_console(), plain_console()
    mid_frames: list[str] = []

    async def during(run: LiveRun) -> None:
        await asyncio.gather(
            run_dashboard_for(run, term, 2.5),
            run_dashboard_for(run, plain, 1.0),
        )
        mid_frames.append(frame(run))

    run, m = await emulated_run(during)
    assert m["orders"] > 0 and m["delivered"] > 0

    # render() of the run as it ended: every UAV, its state, the FC's counters
    out = frame(run)
    for s in run.agents:
        row = next(line for line in out.splitlines() if line.startswith(f"uav-{s.uav_id:02d} "))
        assert s.agent.state.value in row
        assert "%" in row and "ok " in row  # SoC bar and link
    fc = run.fc
    assert fc is not None
    delivered = sum(1 for r in fc.fc.records.values() if r.status == "delivered")
    assert re.search(rf"orders {len(fc.fc.records)}\b", out)
    assert re.search(rf"delivered {delivered}\b", out)
    assert re.search(rf"queue {len(fc.fc.queue)}\b", out)
    assert re.search(rf"aborted {fc.stats.aborted}\b", out)
    assert re.search(rf"lost {fc.stats.lost}\b", out)
    assert "withdrawn 0" in out
    assert "hours 0." in out and "/ 0.5" in out and "speedup 500x set" in out
    assert mid_frames and "uav-02" in mid_frames[0]

    # the terminal view: drawn in place, cursor hidden, and shown again when cancelled
    t = text_of(term)
    assert HIDE_CURSOR in t and t.rstrip("\n").endswith(SHOW_CURSOR)
    plain_t = _ANSI.sub("", t)
    assert "uav-00" in plain_t and re.search(r"\d+x measured", plain_t)

    # not a terminal: plain frames without control codes (one at start, one at the end)
    p = text_of(plain)
    assert "\x1b" not in p and p.count("uav-01") == 2


def test_render_before_the_run_has_started() -> None:
    run = LiveRun(LiveConfig(sim=SimConfig(uavs=4), hours=1.0))
    assert "starting 4 vehicles" in frame(run)


async def fake_fleet_run(
    during: Callable[[LiveRun, list[FakeVehicle]], Awaitable[None]],
) -> LiveRun:
    """A run with in-memory vehicles (no sockets), for the link-loss rows."""
    sim = SimConfig(uavs=2, tau_min=5.0, xi=0.55)
    clock = ScaledClock(1500.0)
    soh = fleet_soh(sim)
    started: asyncio.Future[LiveRun] = asyncio.get_running_loop().create_future()
    async with AsyncExitStack() as stack:
        vs = [
            await stack.enter_async_context(
                FakeVehicle(uav_id=i, clock=clock, soh=float(soh[i]), energy=sim.energy)
            )
            for i in range(sim.uavs)
        ]
        side = asyncio.create_task(during(started, vs))
        cfg = LiveConfig(sim=sim, hours=0.5, speedup=1500.0)
        await asyncio.wait_for(
            run_live(cfg, vehicles=vs, clock=clock, on_start=started.set_result), timeout=60
        )
        await asyncio.wait_for(side, timeout=10)
    return started.result()


@pytest.mark.asyncio
async def test_a_vehicle_without_heartbeats_shows_no_link_and_withdrawn() -> None:
    seen: list[str] = []

    async def during(started: asyncio.Future[LiveRun], vs: list[FakeVehicle]) -> None:
        run = await started
        vs[1].stop_heartbeats()
        for _ in range(100):  # the FC withdraws it after its silence timeout (wall s)
            await asyncio.sleep(0.1)
            out = frame(run)
            if "withdrawn 1" in out:
                seen.append(out)
                return

    await fake_fleet_run(during)
    assert seen, "the FC never withdrew the silent vehicle"
    row = next(line for line in seen[0].splitlines() if line.startswith("uav-01 "))
    assert "NO LINK" in row


@pytest.mark.asyncio
async def test_a_frame_that_fails_is_logged_and_the_dashboard_goes_on(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    calls = 0

    def broken(run: LiveRun, **kw: object) -> str:
        nonlocal calls
        calls += 1
        raise RuntimeError("boom")

    monkeypatch.setattr(dashboard, "render", broken)
    run = LiveRun(LiveConfig(sim=SimConfig(uavs=2), hours=1.0))
    console = terminal_console()
    with caplog.at_level(logging.WARNING, logger="fleet_controller.ui.dashboard"):
        await run_dashboard_for(run, console, 0.5)
    assert calls >= 3  # it kept drawing after the first failure
    assert "cannot render this frame: RuntimeError('boom')" in _ANSI.sub("", text_of(console))
    assert text_of(console).rstrip("\n").endswith(SHOW_CURSOR)
    assert sum("cannot render a frame" in r.getMessage() for r in caplog.records) == calls
    assert caplog.records[0].exc_info is not None  # a traceback the first time only
    assert all(r.exc_info is None for r in caplog.records[1:])


class _BrokenFile(io.StringIO):
    def write(self, s: str) -> int:
        raise OSError("console gone")


@pytest.mark.asyncio
@pytest.mark.parametrize("terminal", [True, False])
async def test_a_console_that_fails_ends_the_dashboard_not_the_run(
    terminal: bool, caplog: pytest.LogCaptureFixture
) -> None:
    run = LiveRun(LiveConfig(sim=SimConfig(uavs=2), hours=1.0))
    console = Console(file=_BrokenFile(), force_terminal=terminal, width=80)
    with caplog.at_level(logging.ERROR, logger="fleet_controller.ui.dashboard"):
        await asyncio.wait_for(live_dashboard(run, console=console), timeout=5)  # returns
    assert any("console failed" in r.getMessage() for r in caplog.records)


@pytest.mark.asyncio
async def test_refresh_rate_is_validated() -> None:
    run = LiveRun(LiveConfig(sim=SimConfig(uavs=1), hours=1.0))
    with pytest.raises(ValueError, match="refresh_hz"):
        await live_dashboard(run, refresh_hz=0.0, console=plain_console())


def test_soc_bar() -> None:
    assert str(soc_bar(100.0)) == "█" * 20 + " 100.0 %"
    assert str(soc_bar(50.0)) == "█" * 10 + "░" * 10 + "  50.0 %"
    assert str(soc_bar(-3.0)).startswith("░" * 20)
    assert str(soc_bar(float("nan"))).endswith("- %")
    assert soc_bar(80.0).style == "green"
    assert soc_bar(45.0).style == "yellow"
    assert soc_bar(10.0).style == "red"


def _fake_run(times: list[float | None]) -> SimpleNamespace:
    agents = [
        SimpleNamespace(
            uav_id=i,
            vehicle=SimpleNamespace(
                battery=None if t is None else SimpleNamespace(time_s=t, soc_percent=50.0)
            ),
            agent=SimpleNamespace(state=UavState.WAIT),
        )
        for i, t in enumerate(times)
    ]
    return SimpleNamespace(agents=agents)


def test_speed_meter_uses_each_vehicles_own_clock() -> None:
    meter = SpeedMeter(window_s=5.0)
    assert meter.sample(_fake_run([None, None]), wall_s=0.0) is None
    assert meter.sample(_fake_run([10.0, 1000.0]), wall_s=0.0) is None  # one sample each
    # vehicle 0 runs at 200x, vehicle 1 (booted much earlier) at 100x, 2 has no telemetry
    rate = meter.sample(_fake_run([210.0, 1100.0, None]), wall_s=1.0)
    assert rate == pytest.approx(150.0)
    # a vehicle whose clock goes back (restart) starts again instead of a negative rate
    assert meter.sample(_fake_run([5.0, 1200.0]), wall_s=2.0) == pytest.approx(100.0)
    # the window slides: old samples drop out
    for k in range(3, 20):
        meter.sample(_fake_run([5.0 + 300 * (k - 2), 1200.0 + 100 * (k - 2)]), wall_s=float(k))
    assert meter.sample(_fake_run([5.0 + 300 * 18, 1200.0 + 100 * 18]), wall_s=20.0) == (
        pytest.approx(200.0)
    )


# -- fleet_counters, and fleet run's progress lines and summary ------------------------------


@pytest.mark.asyncio
async def test_fleet_counters_match_the_runs_record() -> None:
    got: list[dict[str, int]] = []

    async def during(started: asyncio.Future[LiveRun], vs: list[FakeVehicle]) -> None:
        run = await started
        while run.fc is None or not run.fc.done.is_set():
            got.append(dashboard.fleet_counters(run))
            await asyncio.sleep(0.05)

    run = await fake_fleet_run(during)
    c = dashboard.fleet_counters(run)
    fc = run.fc
    assert fc is not None
    assert c["orders"] == len(fc.fc.records) and c["queued"] == len(fc.fc.queue)
    assert c["pending"] == c["orders"] - c["delivered"]
    assert c["aborted"] == fc.stats.aborted and c["lost"] == fc.stats.lost
    assert any(g["in_air"] > 0 for g in got)
    assert set(c) == {
        "orders", "delivered", "aborted", "lost", "pending", "in_air", "queued", "withdrawn",
        "rejected",
    }  # fmt: skip


class _Stream(io.StringIO):
    def __init__(self, tty: bool) -> None:
        super().__init__()
        self._tty = tty

    def isatty(self) -> bool:
        return self._tty


def _progress_run(sim_s: float) -> LiveRun:
    run = LiveRun(LiveConfig(sim=SimConfig(uavs=2), hours=2.0))
    run.clock = SimpleNamespace(now=lambda: sim_s)  # type: ignore[assignment]
    run.fc = SimpleNamespace(  # type: ignore[assignment]
        fc=SimpleNamespace(records={}, queue=[]),
        status={},  # the latest UavStatus per UAV, as FcService keeps it
        stats=SimpleNamespace(aborted=0, lost=0, withdrawn=[], rejected_orders=0),
    )
    return run


def test_progress_off_a_terminal_is_plain_lines() -> None:
    from fleet_controller.cli.run import Progress

    out = _Stream(tty=False)
    wall = [0.0]
    p = Progress(out, 7200.0, time_fn=lambda: wall[0])
    assert p.period_s == 10.0
    for k in range(3):
        wall[0] = 10.0 * k
        p.show(_progress_run(1000.0 * k))
    p.end(_progress_run(7200.0))
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert len(lines) == 4 and text.endswith("\n")
    assert "ETA" not in lines[0] and "ETA 52 s" in lines[2]  # 5200 sim s at 100x


def test_progress_on_a_terminal_is_one_line_with_an_eta() -> None:
    from fleet_controller.cli.run import Progress

    out = _Stream(tty=True)
    wall = [0.0]
    p = Progress(out, 7200.0, time_fn=lambda: wall[0])
    assert p.period_s == 1.0
    p.show(_progress_run(0.0))
    wall[0] = 2.0
    p.show(_progress_run(400.0))  # 200x: 6800 sim s left = 34 s
    text = out.getvalue()
    assert text.count("\r") == 2 and "\n" not in text and "ETA 34 s" in text
    p.end(None)
    assert out.getvalue().endswith("\n")


def _metrics(**kw: object) -> dict:
    m = {
        "orders": 5, "delivered": 3, "aborted": 1, "lost": 0, "pending": 2,
        "delivery_time_median_min": 7.0, "delivery_time_mean_min": 7.5,
        "backlog_age_h_by_week": [0.5], "decision_accuracy_by_week": None, "sim_hours": 2.0,
        "wall_s": 40.0, "config": {"strategy": "least-confident", "tau_min": 4, "uavs": 2,
                                   "seed": 0, "preset": "paper"},
        "withdrawn": [], "late_slots": 7, "rejected_orders": 2, "airborne_at_end": [],
        "stopped_early": False,
    }  # fmt: skip
    m.update(kw)
    return m


def test_summary_has_late_slots_withdrawn_rejected_and_exit_statuses(capsys) -> None:
    from fleet_controller.cli.run import EXIT_AIRBORNE, print_result

    assert print_result(_metrics(), as_json=False, airborne_exit=True) == 0
    out = capsys.readouterr().out
    assert re.search(r"late advertisement slots\s+7", out)
    assert re.search(r"rejected orders\s+2", out) and re.search(r"withdrawn UAVs\s+0", out)
    w = _metrics(withdrawn=[[1800.0, 1, "silent"], [3600.0, 1, "vehicle link lost"]])
    assert print_result(w, as_json=False, airborne_exit=True) == 0
    out = capsys.readouterr().out
    assert re.search(r"withdrawn UAVs\s+1", out) and "UAV 1 at 0.50 h (silent)" in out
    up = _metrics(airborne_at_end=[1])
    assert print_result(up, as_json=False, airborne_exit=True) == EXIT_AIRBORNE == 3
    assert "STILL IN THE AIR: UAVs [1]" in capsys.readouterr().out
    assert print_result(up, as_json=True, airborne_exit=True) == 3
    assert print_result(up, as_json=True) == 0  # fleet fc: its agents bring them home
    both = _metrics(airborne_at_end=[0], stopped_early=True)
    assert print_result(both, as_json=True, airborne_exit=True) == 3
    assert print_result(_metrics(stopped_early=True), as_json=True, airborne_exit=True) == 130
