"""What a user sees of a run with several FCs (``fleet run --fcs N``, one process): the
web page in headless Chromium, the dashboard, the record and its report, the GeoJSON."""

from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time
from contextlib import AsyncExitStack
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

aiohttp = pytest.importorskip("aiohttp")

from web_tools import FleetProc, record_frames  # noqa: E402

from fleet_controller.core.config import SimConfig  # noqa: E402
from fleet_controller.core.geo import ground_distance_m  # noqa: E402
from fleet_controller.experiments.run_report import build_run_report, load_run_record  # noqa: E402
from fleet_controller.ui.web import ReplaySource  # noqa: E402

FLEET = [sys.executable, "-m", "fleet_controller.cli"]
COUNTERS = ("orders", "delivered", "aborted", "lost", "pending")
FC_KEYS = ("orders", "delivered", "aborted", "lost", "pending")


# -- in-process: every view of one region, attached as its FCs open -------------------------


@pytest.mark.network
@pytest.mark.asyncio
async def test_every_view_of_a_region_shows_each_fc_and_each_uav_with_its_fc(tmp_path) -> None:
    from rich.console import Console

    from fleet_controller.runtime.fleet import LiveConfig
    from fleet_controller.runtime.region import open_region, region_metrics
    from fleet_controller.ui.dashboard import render
    from fleet_controller.ui.geojson import GeoJsonExport
    from fleet_controller.ui.recorder import RunRecorder
    from fleet_controller.ui.web import LiveSource

    sim = SimConfig.from_mapping({"fcs": 2, "uavs": 2, "tau_min": 4.0, "seed": 3})
    cfg = LiveConfig(sim=sim, hours=0.25, speedup=400.0)
    source = LiveSource(title="two FCs")
    recorder = RunRecorder(tmp_path / "r.jsonl")
    geo = GeoJsonExport(tmp_path / "r.geojson")
    opened: list[int] = []

    def on_fc_start(j: int, run: Any) -> None:
        opened.append(j)
        for view in (source, recorder, geo):
            view.attach_fc(j, run, cfg)

    frames: list[dict[str, Any]] = []

    async with AsyncExitStack() as stack:
        region = await stack.enter_async_context(open_region(cfg, on_fc_start=on_fc_start))
        watcher = asyncio.create_task(record_frames(source, frames, 0.1))
        await region.wait()
        watcher.cancel()
        text = _render_text(render(region), Console)
        last = source.frame()
    metrics = region_metrics(region)
    await source.close()
    await geo.close()
    await recorder.close(metrics)
    assert opened == [0, 1]
    with pytest.raises(ValueError, match="attach_fc: FC 0 is already recorded"):
        recorder.attach_fc(0, region.runs[0], cfg)

    # the page's frame: both FCs where they are, every UAV with its FC, per-FC counters
    homes = [r.agents[0].vehicle.home for r in region.runs]
    assert last["fcs"] == [[round(h[0], 7), round(h[1], 7)] for h in homes]
    assert ground_distance_m(*last["fcs"][0], *last["fcs"][1]) > 5000.0
    assert sorted((u["fc"], u["id"]) for u in last["uavs"]) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert [s["fc"] for s in last["fc_stats"]] == [0, 1]
    for s, f in zip(last["fc_stats"], metrics["fcs"], strict=True):
        assert {k: s["counters"][k] for k in FC_KEYS} == {k: f[k] for k in FC_KEYS}
        assert sum(s["states"].values()) == 2
    assert {k: last["counters"][k] for k in COUNTERS} == {k: metrics[k] for k in COUNTERS}
    assert all(c["fc"] in (0, 1) for f in frames for c in f.get("customers", []))
    assert all(isinstance(q, list) and len(q) == 2 for f in frames for q in f.get("queue", []))
    tracks = source.tracks.all()
    assert set(tracks) == {"0:0", "0:1", "1:0", "1:1"}
    for key, pts in tracks.items():  # each UAV's path starts at its own FC
        home = homes[int(key.split(":")[0])]
        assert ground_distance_m(home[0], home[1], *pts[0]) < 50.0, key
    assert source.config()["fcs"] == 2 and source.config()["uavs"] == 4

    # the dashboard: a row per FC and the totals, and every UAV named with its FC
    for needle in ("2 FCs, 4 UAVs", "fc0 ", "fc1 ", "all", "fc0 uav-00", "fc1 uav-01"):
        assert needle in text, text

    # the record: the meta line first, every line with its FC, region-wide UAV ids
    lines = [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert lines[0]["type"] == "meta" and [f["fc"] for f in lines[0]["fcs"]] == [0, 1]
    assert lines[0]["uavs"] == 4 and len(lines[0]["soh"]) == 4
    assert lines[-1]["type"] == "summary"
    body = lines[1:-1]
    assert body and all(x["fc"] in (0, 1) for x in body)
    for x in body:
        if "uav_id" in x:
            assert x["uav_id"] == 2 * x["fc"] + x["fc_uav_id"], x
    events = [x for x in body if x["type"] == "event"]
    # each FC counts what was reported in its own period (its fleet may fly on meanwhile)
    end = {j: r.end_sim_s for j, r in zip(region.indices, region.runs, strict=True)}
    delivered = {
        j: sum(e["event"] == "delivered" and e["fc"] == j and e["t_s"] <= end[j] for e in events)
        for j in (0, 1)
    }
    for j in (0, 1):  # (a report stamped at the very end may miss its FC's count)
        assert 0 <= delivered[j] - metrics["fcs"][j]["delivered"] <= 1, (j, delivered, metrics)
    assert {x["fc"] for x in body if x["type"] == "order"} == {0, 1}
    rec = load_run_record(tmp_path / "r.jsonl")
    assert rec.uav_ids() == [0, 1, 2, 3]
    assert [rec.uav_label(i) for i in range(4)] == [
        "FC 0 UAV 0", "FC 0 UAV 1", "FC 1 UAV 0", "FC 1 UAV 1",
    ]  # fmt: skip
    files, skipped = build_run_report(tmp_path / "r.jsonl", tmp_path / "rep", formats=["png"])
    assert sorted(f.name for f in files) == ["soc.png", "soh.png"] and not skipped

    # its replay: every FC and UAV as the live view showed them, each FC's counters
    end = ReplaySource(record=rec, speed=math.inf).frame()
    assert end["finished"] and end["fcs"] == last["fcs"]
    assert sorted((u["fc"], u["id"]) for u in end["uavs"]) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    for s, f in zip(end["fc_stats"], metrics["fcs"], strict=True):
        assert {k: s["counters"][k] for k in FC_KEYS} == {k: f[k] for k in FC_KEYS}
    assert {k: end["counters"][k] for k in COUNTERS} == {k: metrics[k] for k in COUNTERS}
    assert all(isinstance(q, list) for q in end["queue"])
    with pytest.raises(ValueError, match="records 2 FCs: replay it without a tlog"):
        ReplaySource(record=rec, tlog=SimpleNamespace(first_s=0.0, last_s=1.0, home=None))

    # the GeoJSON: each FC, each UAV's track and each order's customer, with its FC
    feats = json.loads((tmp_path / "r.geojson").read_text())["features"]
    kinds: dict[str, set[Any]] = {}
    for f in feats:
        p = f["properties"]
        kinds.setdefault(p["kind"], set()).add(
            p["fc"] if p["kind"] == "fc" else (p["fc"], p.get("uav_id", p.get("order_id")))
        )
    assert kinds["fc"] == {0, 1}
    # a track of every UAV that delivered (one that never left its FC has no line)
    flew = {(e["fc"], e["fc_uav_id"]) for e in events if e["event"] == "delivered"}
    assert flew and flew <= kinds["track"] <= {(0, 0), (0, 1), (1, 0), (1, 1)}
    customers = [f["properties"] for f in feats if f["properties"]["kind"] == "customer"]
    assert len(customers) == metrics["orders"]
    assert {c["fc"] for c in customers} == {0, 1}


def _render_text(renderable: Any, console_cls: Any) -> str:
    console = console_cls(width=160, record=True, file=open("/dev/null", "w"))  # noqa: SIM115
    try:
        console.print(renderable)
        return console.export_text()
    finally:
        console.file.close()


# -- the real thing: fleet run --fcs 2 --web in a real browser --------------------------------


@pytest.fixture(scope="module")
def two_fc_session(browser, tmp_path_factory) -> SimpleNamespace:
    """``fleet run --fcs 2 --web --dashboard --record --geojson`` watched in Chromium."""
    d: Path = tmp_path_factory.mktemp("web-fcs")
    t0 = time.monotonic()
    p = FleetProc(
        [
            *FLEET, "run", "--fcs", "2", "--vehicles", "2", "--hours", "0.4",
            "--speedup", "400", "--tau", "4", "--seed", "3", "--web", "127.0.0.1:0",
            "--json", "--dashboard", "--record", str(d / "run.jsonl"),
            "--geojson", str(d / "run.geojson"),
        ]
    )  # fmt: skip
    url = p.wait_url()
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function(
        "() => window.fleetView && fleetView.last && (fleetView.last.uavs || []).length === 4 "
        "&& fleetView.last.uavs.every(u => u.lat !== null)",
        timeout=60_000,
    )
    mid = {
        "fc_rows": page.locator("#fcs tbody tr").all_inner_texts(),
        "uav_rows": page.locator("#uavs tbody tr td:first-child").all_inner_texts(),
        "fc_visible": page.locator("#fc-section").is_visible(),
        "fcs": page.evaluate("fleetView.last.fcs"),
        "uavs": page.evaluate("fleetView.last.uavs.map(u => [u.fc, u.id, u.lat, u.lon])"),
    }
    code, out, err = p.finish()
    assert code == 0, err[-3000:]
    page.wait_for_function("fleetView.ended", timeout=15_000)
    session = SimpleNamespace(
        dir=d,
        metrics=json.loads(out),
        stderr=err,
        mid=mid,
        counters={k: page.inner_text(f"#c-{k}") for k in COUNTERS},
        fc_rows=[
            page.locator(f'#fcs tbody tr[data-fc="{k}"] td').all_inner_texts()
            for k in ("0", "1", "all")
        ],
        text=page.inner_text("body"),
        tracks=page.evaluate("fleetView.tracks"),
        status=page.inner_text("#status"),
        errors=errors,
        wall_s=time.monotonic() - t0,
    )
    page.close()
    return session


@pytest.mark.network
@pytest.mark.slow
def test_the_page_of_a_two_fc_run_shows_both_fcs_and_the_uavs_of_both(two_fc_session) -> None:
    s = two_fc_session
    assert not s.errors and "finished" in s.status
    assert s.mid["fc_visible"]
    assert len(s.mid["fcs"]) == 2 and ground_distance_m(*s.mid["fcs"][0], *s.mid["fcs"][1]) > 5e3
    # every UAV of both FCs, named with its FC, near its own FC
    assert sorted(s.mid["uav_rows"]) == ["FC 0 · 0", "FC 0 · 1", "FC 1 · 0", "FC 1 · 1"]
    for fc, _, lat, lon in s.mid["uavs"]:
        near = ground_distance_m(*s.mid["fcs"][fc], lat, lon)
        other = ground_distance_m(*s.mid["fcs"][1 - fc], lat, lon)
        assert near < other, (fc, lat, lon)
    assert [r.split("\t")[0] for r in s.mid["fc_rows"]] == ["FC 0", "FC 1", "all"]
    # at the end: the totals and each FC's counters equal the run's record
    m = s.metrics
    assert {k: int(v) for k, v in s.counters.items()} == {k: m[k] for k in COUNTERS}
    for j in (0, 1):
        row = s.fc_rows[j]
        assert row[0] == f"FC {j}" and int(row[1]) == 2
        got = dict(
            zip(("orders", "delivered", "aborted", "lost", "pending"), row[2:7], strict=True)
        )
        assert {k: int(v) for k, v in got.items()} == {k: m["fcs"][j][k] for k in FC_KEYS}
    assert [int(x) for x in s.fc_rows[2][2:7]] == [m[k] for k in FC_KEYS]
    assert m["orders"] > 0 and {f["fc"] for f in m["fcs"]} == {0, 1}
    assert set(s.tracks) == {"0:0", "0:1", "1:0", "1:1"}
    # the dashboard off a terminal: plain frames with a row per FC and the totals
    assert "2 FCs, 4 UAVs" in s.stderr and "fc1 uav-01" in s.stderr, s.stderr[-3000:]
    # the record and the GeoJSON of the same run
    rec = load_run_record(s.dir / "run.jsonl")
    assert [f["fc"] for f in rec.meta["fcs"]] == [0, 1] and rec.summary is not None
    assert rec.summary["orders"] == m["orders"]
    feats = json.loads((s.dir / "run.geojson").read_text())["features"]
    assert {f["properties"]["fc"] for f in feats} == {0, 1}
    assert all("fc" in f["properties"] for f in feats)
    print(f"2-FC web session: {s.wall_s:.1f} s")


def test_views_with_several_processes_are_refused_naming_both_flags() -> None:
    for flag in (["--web"], ["--dashboard"], ["--record", "x.jsonl"], ["--geojson", "x.gj"]):
        out = subprocess.run(
            [*FLEET, "run", "--fcs", "2", "--processes", "2", "--hours", "0.01", *flag],
            capture_output=True,
            text=True,
            check=False,
            timeout=60,
        )
        assert out.returncode == 2, out.stderr
        assert f"{flag[0]} with --processes 2" in out.stderr, out.stderr


@pytest.mark.parametrize(
    ("fcs", "match"),
    [
        ("x", "meta fcs must be a list"),
        ([{"fc": 0, "first_uav_id": 0}], "FC 0's uavs must be a whole number"),
        ([{"fc": -1, "first_uav_id": 0, "uavs": 2}], "fc must be a whole number"),
        (
            [{"fc": 0, "first_uav_id": 0, "uavs": 3}, {"fc": 1, "first_uav_id": 2, "uavs": 3}],
            "the UAV ids of FCs 0 and 1 overlap",
        ),
        ([{"fc": 0, "first_uav_id": 0, "uavs": 1, "home": [91, 0]}], "home must be"),
    ],
)
def test_a_bad_list_of_fcs_in_a_record_is_named(tmp_path, fcs, match) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps({"type": "meta", "format": 1, "uavs": 2, "fcs": fcs}) + "\n")
    with pytest.raises(ValueError, match=f"line 1: .*{match}"):
        load_run_record(path)
    path.write_text(
        json.dumps({"type": "meta", "format": 1, "uavs": 1})
        + "\n"
        + json.dumps({"type": "order", "fc": "two", "t_s": 0, "order_id": 0})
        + "\n"
    )
    with pytest.raises(ValueError, match=r"line 2: fc must be a whole number.*'two'"):
        load_run_record(path)
