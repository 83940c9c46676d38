"""The web view: the server and its frames in-process, then a real ``fleet run --web`` and
``fleet replay`` in headless Chromium (Debian's, driven by playwright)."""

from __future__ import annotations

import asyncio
import http.server
import json
import signal
import socket
import sys
import threading
import time
from contextlib import AsyncExitStack
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

aiohttp = pytest.importorskip("aiohttp")

from web_tools import FleetProc, record_frames  # noqa: E402

from fleet_controller.core.config import SimConfig  # noqa: E402
from fleet_controller.core.geo import destination, ground_distance_m  # noqa: E402
from fleet_controller.experiments.run_report import RunRecord  # noqa: E402
from fleet_controller.runtime.clock import ScaledClock  # noqa: E402
from fleet_controller.runtime.live import LiveConfig, LiveRun, run_live  # noqa: E402
from fleet_controller.sim import fleet_soh  # noqa: E402
from fleet_controller.testing import FakeVehicle  # noqa: E402
from fleet_controller.ui import web  # noqa: E402
from fleet_controller.ui.web import (  # noqa: E402
    LiveSource,
    ReplaySource,
    Tracks,
    WebView,
    parse_address,
    validate_tile_url,
)

FLEET = [sys.executable, "-m", "fleet_controller.cli"]
COUNTERS = ("orders", "delivered", "aborted", "lost", "pending")


# -- pieces ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (None, ("127.0.0.1", 0)),
        ("", ("127.0.0.1", 0)),
        ("8089", ("127.0.0.1", 8089)),
        (":8089", ("127.0.0.1", 8089)),
        ("127.0.0.2:0", ("127.0.0.2", 0)),
        ("localhost", ("localhost", 0)),
        ("[::1]:8089", ("::1", 8089)),
    ],
)
def test_parse_address(text, expected) -> None:
    assert parse_address(text) == expected


@pytest.mark.parametrize("bad", ["127.0.0.1:http", "127.0.0.1:70000"])
def test_parse_address_rejects_bad_ports(bad) -> None:
    with pytest.raises(ValueError, match="port"):
        parse_address(bad)


def test_tile_url_needs_the_xyz_placeholders() -> None:
    assert validate_tile_url(None) is None
    ok = "https://tiles.example/{z}/{x}/{y}.png"
    assert validate_tile_url(ok) == ok
    with pytest.raises(ValueError, match=r"\{z\}"):
        validate_tile_url("https://tiles.example/tile.png")
    with pytest.raises(ValueError, match="http"):
        validate_tile_url("file:///{z}/{x}/{y}.png")


def test_tracks_keep_the_corners_of_a_path_and_little_else() -> None:
    home = (-35.0, 149.0, 0.0)
    tracks = Tracks((home[0], home[1]))
    # out 3 km north-east in 300 samples, then back home in 300: one corner
    for k in range(301):
        lat, lon = destination(home, 45.0, 10.0 * k)
        tracks.add(0, lat, lon)
    for k in range(1, 301):
        lat, lon = destination(home, 45.0, 3000.0 - 10.0 * k)
        tracks.add(0, lat + 1e-6 * (k % 2), lon)  # 0.1 m of noise
    for _ in range(50):  # parked at home: adds nothing
        tracks.add(0, home[0], home[1])
    tracks.flush()
    pts = tracks.all()["0"]
    assert len(pts) <= 8
    far = max(ground_distance_m(home[0], home[1], lat, lon) for lat, lon in pts)
    assert far == pytest.approx(3000.0, abs=web.TRACK_TOL_M)
    assert ground_distance_m(home[0], home[1], *pts[-1]) < 1.0
    assert tracks.take_new()["0"] == pts  # the deltas are the same points, once
    assert tracks.take_new() == {}


def test_static_page_loads_nothing_from_elsewhere() -> None:
    for path in web.static_files():
        text = path.read_text()
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, path
    html = next(p for p in web.static_files() if p.name == "index.html").read_text()
    assert 'src="/static/app.js"' in html and 'href="/static/style.css"' in html


class _StubSource:
    kind = "stub"

    def __init__(self) -> None:
        self.tracks = Tracks((0.0, 0.0))
        self.n = 0
        self.finished = False

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, "title": "stub", "uavs": 1}

    def frame(self) -> dict[str, Any]:
        self.n += 1
        self.tracks.add(0, 0.001 * self.n, 0.0)
        self.tracks.add(0, 0.001 * self.n, 0.001)  # a corner each frame
        return {"kind": self.kind, "n": self.n, "finished": self.finished, "uavs": []}


async def _events(resp: Any, n: int) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    event = None
    while len(out) < n:
        line = (await asyncio.wait_for(resp.content.readline(), 10)).decode().rstrip("\n")
        if line.startswith("event: "):
            event = line[7:]
        elif line.startswith("data: "):
            out.append((event, json.loads(line[6:])))
    return out


@pytest.mark.asyncio
async def test_web_view_serves_the_page_frames_and_events() -> None:
    source = _StubSource()
    async with (
        WebView(source, rate_hz=20.0) as view,
        aiohttp.ClientSession() as http,
    ):
        assert view.url.startswith("http://127.0.0.1:") and view.port > 0
        async with http.get(view.url) as r:
            assert r.status == 200 and "text/html" in r.headers["Content-Type"]
            csp = r.headers["Content-Security-Policy"]
            assert "default-src 'self'" in csp and "connect-src 'self'" in csp
            assert "fleetView" not in await r.text()  # the script is a file of its own
        async with http.get(view.url + "static/app.js") as r:
            assert r.status == 200 and "window.fleetView" in await r.text()
        async with http.get(view.url + "static/../web.py") as r:
            assert r.status == 404
        async with http.get(view.url + "static/secret.txt") as r:
            assert r.status == 404
        async with http.get(view.url + "config.json") as r:
            assert (await r.json())["title"] == "stub"
        async with http.get(view.url + "events") as r:
            assert r.headers["Content-Type"].startswith("text/event-stream")
            (kind, init), *frames = await _events(r, 4)
            assert kind == "init" and init["config"]["kind"] == "stub"
            assert [k for k, _ in frames] == ["frame"] * 3
            ns = [f["n"] for _, f in frames]
            assert ns == sorted(ns) and len(set(ns)) == 3
            # every final track point arrives once: in init or in one frame's track_add
            got = list(init["tracks"].get("0", []))
            for _, f in frames:
                got += f["track_add"].get("0", [])
            assert len(got) == len({tuple(p) for p in got})
            assert view.clients == 1
            await view.finish(linger_s=2.0)
            rest = await _events(r, 2)
            assert rest[0][0] == "frame" and rest[0][1]["finished"] is True
            assert rest[1][0] == "end"
        async with http.get(view.url + "frame.json") as r:
            assert (await r.json())["finished"] is True
    assert view.frames_sent >= 4 and view.bytes_sent > 0


@pytest.mark.asyncio
async def test_a_port_in_use_is_one_clear_error() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ValueError, match=rf"127\.0\.0\.1:{port}.*another program"):
            async with WebView(_StubSource(), port=port):
                pass


@pytest.mark.asyncio
async def test_a_source_that_fails_gives_an_error_frame_not_a_dead_view() -> None:
    class Broken(_StubSource):
        def frame(self) -> dict[str, Any]:
            raise RuntimeError("boom")

    async with WebView(Broken(), rate_hz=20.0) as view, aiohttp.ClientSession() as http:
        await asyncio.sleep(0.2)
        async with http.get(view.url + "frame.json") as r:
            assert "boom" in (await r.json())["error"]


@pytest.mark.asyncio
async def test_live_frames_of_a_run_with_fake_vehicles() -> None:
    """Every UAV in every frame, customers where the orders send them, and the last
    frame's counters equal to the run's record."""
    sim = SimConfig(uavs=3, tau_min=3.0, xi=0.55)
    clock = ScaledClock(1500.0)
    soh = fleet_soh(sim)
    source = LiveSource()
    frames: list[dict[str, Any]] = []
    started: asyncio.Future[LiveRun] = asyncio.get_running_loop().create_future()

    def on_start(run: LiveRun) -> None:
        source.attach(run)
        started.set_result(run)

    async def watch() -> None:
        await started
        await record_frames(source, frames, 0.05)

    async with AsyncExitStack() as stack:
        vs = [
            await stack.enter_async_context(
                FakeVehicle(uav_id=i, clock=clock, soh=float(soh[i]), energy=sim.energy)
            )
            for i in range(sim.uavs)
        ]
        assert source.frame()["starting"] is True
        watcher = asyncio.create_task(watch())
        cfg = LiveConfig(sim=sim, hours=1.0, speedup=1500.0)
        metrics = await asyncio.wait_for(
            run_live(cfg, vehicles=vs, clock=clock, on_start=on_start), timeout=60
        )
        watcher.cancel()
        await source.close()
    run = started.result()
    last = source.frame()
    assert {k: last["counters"][k] for k in COUNTERS} == {k: metrics[k] for k in COUNTERS}
    assert metrics["delivered"] > 0
    assert all(len(f["uavs"]) == 3 for f in frames)
    home = run.agents[0].vehicle.home
    assert last["fcs"] == [[round(home[0], 7), round(home[1], 7)]]
    flying = [u for f in frames for u in f["uavs"] if u["state"] == "deliver"]
    assert flying and all(u["order"] is not None for u in flying)
    seen_customers = {c["id"]: c for f in frames for c in f["customers"]}
    assert seen_customers
    for oid, c in seen_customers.items():
        o = run.fc.fc.records[oid].order
        lat, lon = destination(home, o.bearing_deg, o.distance_m)
        assert (c["lat"], c["lon"]) == (round(lat, 7), round(lon, 7))
    # the tracks reached out as far as the deliveries went
    far = max(
        ground_distance_m(home[0], home[1], lat, lon)
        for pts in source.tracks.all().values()
        for lat, lon in pts
    )
    assert far > 500.0


@pytest.mark.asyncio
async def test_live_frames_of_an_fc_without_its_agents() -> None:
    """``fleet fc --web``: every UAV as the FC knows it (state, SoC, the order it holds; no
    position), the queue, and the last frame's counters equal to the FC's record."""
    from fleet_controller.runtime.live import fleet_metrics, open_fleet
    from fleet_controller.transports.bus import InProcessBus

    sim = SimConfig(uavs=3, tau_min=3.0, xi=0.55)
    clock = ScaledClock(1500.0)
    soh = fleet_soh(sim)
    cfg = LiveConfig(sim=sim, hours=1.0, speedup=1500.0)
    source = LiveSource(title="fleet fc")
    frames: list[dict[str, Any]] = []

    async with AsyncExitStack() as stack:
        bus = await stack.enter_async_context(InProcessBus())
        vs = [
            await stack.enter_async_context(
                FakeVehicle(uav_id=i, clock=clock, soh=float(soh[i]), energy=sim.energy)
            )
            for i in range(sim.uavs)
        ]
        agents = open_fleet(cfg, fc=False, bus=bus, vehicles=vs, clock=clock)
        await stack.enter_async_context(agents)
        run = await stack.enter_async_context(
            open_fleet(cfg, fc=True, agents=[], bus=bus, clock=clock)
        )
        assert not run.agents
        source.attach(run)
        watcher = asyncio.create_task(record_frames(source, frames, 0.05))
        await asyncio.wait_for(run.wait(), timeout=60)
        watcher.cancel()
        metrics = fleet_metrics(run)
        last = source.frame()
        await source.close()
    assert {k: last["counters"][k] for k in COUNTERS} == {k: metrics[k] for k in COUNTERS}
    assert metrics["delivered"] > 0
    assert all([u["id"] for u in f["uavs"]] == [0, 1, 2] for f in frames)
    flying = [u for f in frames for u in f["uavs"] if u["state"] == "deliver"]
    assert flying and all(u["soc"] is not None for u in flying)
    # the order it holds (a status that says "deliver" may trail the delivery report)
    assert sum(u["order"] is not None for u in flying) >= len(flying) / 2
    assert max(f["counters"]["in_air"] for f in frames) >= 1
    assert all(u["lat"] is None for f in frames for u in f["uavs"])  # the FC has no positions


def _record(tmp_path: Path) -> Path:
    """A small run record: 2 UAVs, 3 orders, one delivery, one abort."""
    home = [-35.363261, 149.16523, 584.0]
    lines: list[dict[str, Any]] = [
        {"type": "meta", "format": 1, "source": "fleet run", "uavs": 2, "horizon_s": 3600.0,
         "speedup": 100.0, "wall_epoch_s": None, "home": home, "sysids": [1, 2],
         "soh": [0.9, 0.7]},
        {"type": "order", "t_s": 0.0, "order_id": 0, "distance_m": 2000.0, "mass_kg": 1.0,
         "bearing_deg": 90.0},
        {"type": "order", "t_s": 10.0, "order_id": 1, "distance_m": 3000.0, "mass_kg": 2.0,
         "bearing_deg": 180.0},
        {"type": "order", "t_s": 20.0, "order_id": 2, "distance_m": 1500.0, "mass_kg": 2.0,
         "bearing_deg": 270.0},
        {"type": "event", "t_s": 100.0, "uav_id": 0, "event": "award", "order_id": 0,
         "soc_percent": 100.0},
        {"type": "event", "t_s": 101.0, "uav_id": 0, "event": "takeoff", "order_id": 0,
         "soc_percent": 100.0},
        {"type": "event", "t_s": 300.0, "uav_id": 0, "event": "delivered", "order_id": 0,
         "soc_percent": 80.0},
        {"type": "event", "t_s": 500.0, "uav_id": 0, "event": "landed", "order_id": None,
         "soc_percent": 62.0},
        {"type": "event", "t_s": 600.0, "uav_id": 1, "event": "award", "order_id": 1,
         "soc_percent": 100.0},
        {"type": "event", "t_s": 601.0, "uav_id": 1, "event": "takeoff", "order_id": 1,
         "soc_percent": 100.0},
        {"type": "event", "t_s": 700.0, "uav_id": 1, "event": "aborted", "order_id": 1,
         "soc_percent": 55.0},
        {"type": "soc", "t_s": 650.0, "uav_id": 1, "soc_percent": 77.0},
        {"type": "event", "t_s": 800.0, "uav_id": 1, "event": "returned", "order_id": 1,
         "soc_percent": 10.0},
        {"type": "event", "t_s": 800.0, "uav_id": 1, "event": "landed", "order_id": None,
         "soc_percent": 10.0},
        {"type": "summary", "orders": 3, "delivered": 1, "aborted": 1, "lost": 0,
         "pending": 2, "sim_hours": 1.0, "uavs": [
             {"uav_id": 0, "soh": 0.9, "delivered": 1, "aborted": 0},
             {"uav_id": 1, "soh": 0.7, "delivered": 0, "aborted": 1}]},
    ]  # fmt: skip
    path = tmp_path / "run.jsonl"
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return path


def test_replay_of_a_record_plays_its_counters_in_sim_time(tmp_path) -> None:
    from fleet_controller.experiments.run_report import load_run_record

    now = [0.0]
    rec: RunRecord = load_run_record(_record(tmp_path))
    src = ReplaySource(record=rec, speed=1.0, time_fn=lambda: now[0])
    f0 = src.frame()  # playback starts: sim 0
    assert f0["counters"]["orders"] == 1 and f0["counters"]["delivered"] == 0
    now[0] = 3.5  # x speedup 100: sim 350 s
    f1 = src.frame()
    assert f1["counters"] == {**f1["counters"], "orders": 3, "delivered": 1, "pending": 2}
    u0 = next(u for u in f1["uavs"] if u["id"] == 0)
    assert u0["state"] == "return"
    cust = {c["id"]: c for c in f1["customers"]}
    assert set(cust) == {1, 2} and cust[1]["status"] == "queued"
    lat, lon = destination((-35.363261, 149.16523, 0.0), 180.0, 3000.0)
    assert (cust[1]["lat"], cust[1]["lon"]) == (round(lat, 7), round(lon, 7))
    now[0] = 6.5  # sim 650: UAV 1 is delivering order 1
    f2 = src.frame()
    u1 = next(u for u in f2["uavs"] if u["id"] == 1)
    assert (u1["state"], u1["order"]) == ("deliver", 1)
    assert next(c for c in f2["customers"] if c["id"] == 1)["uav"] == 1
    now[0] = 100.0
    end = src.frame()
    assert end["finished"] is True
    assert {k: end["counters"][k] for k in COUNTERS} == {
        "orders": 3, "delivered": 1, "aborted": 1, "lost": 0, "pending": 2
    }  # fmt: skip


def test_replay_of_a_json_summary_shows_its_counters_at_once(tmp_path) -> None:
    from fleet_controller.experiments.run_report import load_run_record

    summary = tmp_path / "run.json"
    summary.write_text(json.dumps({"orders": 9, "delivered": 7, "aborted": 3, "lost": 0,
                                   "pending": 2, "sim_hours": 24.0, "uavs": []}))  # fmt: skip
    f = ReplaySource(record=load_run_record(summary)).frame()
    assert f["finished"] is True
    assert {k: f["counters"][k] for k in COUNTERS} == {
        "orders": 9, "delivered": 7, "aborted": 3, "lost": 0, "pending": 2
    }  # fmt: skip


def test_replay_needs_something_to_play() -> None:
    with pytest.raises(ValueError, match="tlog"):
        ReplaySource()


# -- the real thing in a real browser -------------------------------------------------------


def _turns(track: list[list[float]], home: list[float]) -> list[list[float]]:
    """The points of a track farthest from home on each flight (> 300 m out)."""
    d = [ground_distance_m(home[0], home[1], lat, lon) for lat, lon in track]
    return [
        track[i]
        for i in range(1, len(track) - 1)
        if d[i] > 300.0 and d[i] >= d[i - 1] and d[i] > d[i + 1]
    ]


@pytest.fixture(scope="module")
def live_session(browser, tmp_path_factory) -> SimpleNamespace:
    """A short ``fleet run --web`` watched from start to end in Chromium."""
    d = tmp_path_factory.mktemp("web")
    t0 = time.monotonic()
    p = FleetProc(
        [
            *FLEET, "run", "--vehicles", "4", "--hours", "1.5", "--speedup", "400",
            "--tau", "4", "--seed", "3", "--web", "127.0.0.1:0", "--json",
            "--tlog", str(d / "run.tlog"), "--record", str(d / "run.jsonl"),
        ]
    )  # fmt: skip
    url = p.wait_url()
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function(
        "() => window.fleetView && fleetView.last && (fleetView.last.uavs || []).length === 4 "
        "&& fleetView.last.uavs.every(u => u.lat !== null)",
        timeout=90_000,
    )
    samples: list[list[Any]] = []
    painted: list[tuple[str, list[int], list[int]]] = []
    while not page.evaluate("fleetView.ended") and p.proc.poll() is None:
        samples.append(page.evaluate("fleetView.last.uavs.map(u => [u.id, u.lat, u.lon])"))
        # the map draws each UAV in its state's colour where it is
        got = page.evaluate(
            """() => {
              const v = fleetView, f = v.last;
              const u = f.uavs.find(u => u.armed && (u.alt || 0) > 5);
              if (!u) return null;
              v.draw();
              const [x, y] = v.project(u.lat, u.lon), dpr = window.devicePixelRatio || 1;
              const px = document.getElementById('map').getContext('2d')
                .getImageData(Math.round((x - 5) * dpr), Math.round((y - 3) * dpr), 1, 1).data;
              const c = v.colours[u.state];
              return [u.state, [...px].slice(0, 3),
                      [1, 3, 5].map(i => parseInt(c.slice(i, i + 2), 16))];
            }"""
        )
        if got:
            painted.append(got)
        page.wait_for_timeout(250)
    code, out, err = p.finish()
    assert code == 0, err[-3000:]
    page.wait_for_function("fleetView.ended", timeout=15_000)
    counters = {k: page.inner_text(f"#c-{k}") for k in COUNTERS}
    session = SimpleNamespace(
        dir=d,
        metrics=json.loads(out),
        stderr=err,
        counters=counters,
        tracks=page.evaluate("fleetView.tracks"),
        rows=page.locator("#uavs tbody tr").count(),
        status=page.inner_text("#status"),
        samples=samples,
        painted=painted,
        requests=requests,
        errors=errors,
        origin=url,
        wall_s=time.monotonic() - t0,
        home=page.evaluate("fleetView.last.fcs[0]"),
    )
    page.close()
    return session


@pytest.mark.network
@pytest.mark.slow
def test_the_live_page_shows_every_uav_moving_and_the_final_counters(live_session) -> None:
    s = live_session
    assert not s.errors
    assert s.rows == 4 and "finished" in s.status
    assert {k: int(v) for k, v in s.counters.items()} == {k: s.metrics[k] for k in COUNTERS}
    assert s.metrics["delivered"] > 0
    # every UAV was on the page; they moved between samples
    ids = {u[0] for frame in s.samples for u in frame}
    assert ids == {0, 1, 2, 3}
    moved = set()
    for a, b in zip(s.samples, s.samples[1:], strict=False):
        for (i, la, lo), (_, lb, lob) in zip(a, b, strict=True):
            if ground_distance_m(la, lo, lb, lob) > 20.0:
                moved.add(i)
    assert len(moved) >= 2, moved
    assert s.painted, "no UAV was seen in the air"
    assert any(px == want for _, px, want in s.painted), s.painted[:5]
    # offline by default: the page asked nothing of anyone but its own server
    assert s.requests and all(r.startswith(s.origin) for r in s.requests), s.requests
    # progress off a terminal: plain lines, no carriage returns
    assert "\r" not in s.stderr and "sim " in s.stderr
    # flight paths went out to the customers
    assert set(s.tracks) == {"0", "1", "2", "3"}
    assert any(_turns(t, s.home) for t in s.tracks.values())


@pytest.mark.network
@pytest.mark.slow
def test_replay_of_the_same_run_shows_the_same_tracks(live_session, browser) -> None:
    s = live_session
    p = FleetProc(
        [*FLEET, "replay", str(s.dir / "run.tlog"), str(s.dir / "run.jsonl"), "--speed", "4"]
    )
    url = p.wait_url()
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        page.goto(url)
        page.wait_for_function("() => window.fleetView && fleetView.frames > 0", timeout=30_000)
        first = page.evaluate("fleetView.last.t_s")
        page.wait_for_function("() => fleetView.last && fleetView.last.finished", timeout=60_000)
        assert page.evaluate("fleetView.frames") > 3 and page.evaluate("fleetView.last.t_s") > first
        replay = page.evaluate("fleetView.tracks")
        counters = {k: int(page.inner_text(f"#c-{k}")) for k in COUNTERS}
        assert page.locator("#uavs tbody tr").count() == 4
    finally:
        page.close()
        p.proc.send_signal(signal.SIGINT)
        code, _, err = p.finish(30)
    assert code == 0, err
    assert counters == {k: s.metrics[k] for k in COUNTERS}
    assert set(replay) == set(s.tracks)
    for uid, live in s.tracks.items():
        a, b = _turns(live, s.home), _turns(replay[uid], s.home)
        assert len(a) == len(b), (uid, a, b)
        for pa, pb in zip(a, b, strict=True):
            assert ground_distance_m(*pa, *pb) < 25.0, (uid, pa, pb)


class _Tiles(http.server.BaseHTTPRequestHandler):
    seen: list[str] = []  # noqa: RUF012 - the test's own record of requests
    png = b""  # set below: a 1x1 grey PNG

    def do_GET(self) -> None:
        type(self).seen.append(self.path)
        self.send_response(200)
        self.send_header("Content-Type", "image/png")
        self.send_header("Content-Length", str(len(self.png)))
        self.end_headers()
        self.wfile.write(self.png)

    def log_message(self, *args: object) -> None:
        pass


def _png_1x1() -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", 1, 1, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00\x80\x80\x80"))
        + chunk(b"IEND", b"")
    )


_Tiles.png = _png_1x1()


@pytest.mark.network
def test_a_tile_url_makes_the_page_draw_tiles(browser, tmp_path) -> None:
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Tiles)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    tiles = f"http://127.0.0.1:{server.server_address[1]}/t/{{z}}/{{x}}/{{y}}.png"
    p = FleetProc(
        [*FLEET, "replay", str(_record(tmp_path)), "--speed", "max", "--web-tiles", tiles]
    )
    try:
        url = p.wait_url(30)
        page = browser.new_page()
        page.goto(url)
        page.wait_for_function("() => window.fleetView && fleetView.last", timeout=20_000)
        deadline = time.monotonic() + 10
        while not _Tiles.seen and time.monotonic() < deadline:
            page.wait_for_timeout(100)
        assert "127.0.0.1" in page.inner_text("#attrib")
        page.close()
    finally:
        server.shutdown()
        server.server_close()
        p.proc.send_signal(signal.SIGINT)
        p.finish(30)
    assert _Tiles.seen and all(
        len(x.split("/")) == 5 and x.startswith("/t/") for x in _Tiles.seen
    ), _Tiles.seen
    z = {int(x.split("/")[2]) for x in _Tiles.seen}
    assert len(z) == 1 and 8 <= z.pop() <= 19  # a city-scale zoom level


def test_replay_bad_input_exits_2(tmp_path, capsys) -> None:
    from fleet_controller.cli import main

    assert main(["replay", str(tmp_path / "missing.tlog")]) == 2
    assert "missing.tlog" in capsys.readouterr().err
    junk = tmp_path / "junk.json"
    junk.write_text("{not json\n")
    assert main(["replay", str(junk)]) == 2
    assert "junk.json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(_record(tmp_path)), "--speed", "0"])
    assert exc.value.code == 2 and "--speed" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["run", "fc"])
def test_web_arguments_are_checked_before_starting(command, capsys) -> None:
    from fleet_controller.cli import main

    if command == "fc":  # the same checks, before the broker is dialled
        assert main(["fc", "--mqtt", "mqtt://127.0.0.1:1/f", "--web", ":99999"]) == 2
        assert "99999" in capsys.readouterr().err
        assert main(["fc", "--mqtt", "mqtt://127.0.0.1:1/f", "--web-tiles", "https://x/t"]) == 2
        assert "--web-tiles needs --web" in capsys.readouterr().err
        return
    assert main(["run", "--web", "127.0.0.1:99999"]) == 2
    assert "99999" in capsys.readouterr().err
    assert main(["run", "--web-tiles", "https://x/{z}/{x}/{y}.png"]) == 2
    assert "--web-tiles needs --web" in capsys.readouterr().err
    assert main(["run", "--web", "--web-tiles", "https://x/tile.png"]) == 2
    assert "{z}" in capsys.readouterr().err


def test_run_help_shows_the_defaults_and_exit_statuses(capsys) -> None:
    from fleet_controller.cli import main

    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert "(default: 24.0)" in out and "(default: px4)" in out
    assert "(default: 200, or 1 with" in out
    assert "3    a vehicle was still in the air" in out and "130" in out
    assert "(default: None)" not in out and "(default: False)" not in out
