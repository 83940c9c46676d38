"""``fleet sweep --fcs/--routing`` and ``fleet report`` on sweeps with several FCs."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fleet_controller import cli
from fleet_controller.core.config import ROUTINGS, SimConfig, fc_grid
from fleet_controller.experiments.records import (
    NONDETERMINISTIC_COLUMNS,
    SCHEMA_VERSION,
    fc_positions,
    record_files,
)
from fleet_controller.experiments.report import build_report, region_series
from fleet_controller.experiments.sweep import SweepSpec, load_records, plan
from fleet_controller.sim import run_trial

SMALL = ["--uavs", "3", "--weeks", "0.03", "--runs", "2", "--no-progress", "--workers", "1"]
ROUTING = ",".join(ROUTINGS)  # whatever routings exist today
FC_COLUMNS = (
    "fc_placed",
    "fc_orders",
    "fc_delivered",
    "fc_aborted",
    "fc_pending",
    "fc_delivery_time_median_min",
)


def _rows(out: Path) -> list[dict]:
    return [
        {k: v for k, v in r.items() if k not in NONDETERMINISTIC_COLUMNS}
        for r in load_records(out).to_pylist()
    ]


@pytest.fixture(scope="module")
def dirs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A sweep over fcs=1,2 and every routing, and the same trials without --fcs."""
    region = tmp_path_factory.mktemp("region")
    plain = tmp_path_factory.mktemp("plain")
    argv = ["sweep", "--out", str(region), "--fcs", "1,2", "--routing", ROUTING, *SMALL]
    assert cli.main(argv) == 0
    assert cli.main(["sweep", "--out", str(plain), *SMALL]) == 0
    return {"region": region, "plain": plain}


def test_records_have_n_fcs_and_per_fc_columns(dirs: dict[str, Path], capsys) -> None:
    rows = _rows(dirs["region"])
    # fcs=1 runs once per run whatever the routing (it means nothing with one FC)
    assert len(rows) == 2 * (1 + len(ROUTINGS)) == len(record_files(dirs["region"]))
    one = [r for r in rows if r["n_fcs"] == 1]
    two = [r for r in rows if r["n_fcs"] == 2]
    assert len(one) == 2 and len(two) == 2 * len(ROUTINGS)
    for r in one:
        assert r["fcs"] is None and r["routing"] is None
        assert all(r[c] is None for c in FC_COLUMNS)
    assert {r["routing"] for r in two} == set(ROUTINGS)
    for r in two:
        assert fc_positions(r) == list(fc_grid(2, 6000.0))  # spacing: distance_max_m
        assert r["fcs"] == [-3000.0, 0.0, 3000.0, 0.0]
        assert all(len(r[c]) == 2 for c in FC_COLUMNS)
        assert sum(r["fc_orders"]) == r["orders"]
        assert sum(r["fc_delivered"]) == r["delivered"]
        assert sum(r["fc_aborted"]) == r["aborted"]
        assert sum(r["fc_placed"]) == r["orders"]
        assert len(r["uav_delivered"]) == 2 * 3  # every UAV of every FC
        assert r["schema_version"] == SCHEMA_VERSION
    # any region record is reproduced by one trial with the recorded fields
    r = next(r for r in two if r["run"] == 1 and r["routing"] == ROUTINGS[-1])
    cfg = SimConfig(uavs=3, weeks=0.03, seed=r["seed"], fcs=fc_positions(r), routing=r["routing"])
    m = run_trial(cfg)
    assert (r["orders"], r["delivered"], r["aborted"]) == (
        m["orders"],
        m["delivered"],
        m["aborted"],
    )
    assert r["fc_orders"] == [f["orders"] for f in m["fcs"]]
    assert r["fc_delivery_time_median_min"] == [f["delivery_time_median_min"] for f in m["fcs"]]


def test_one_fc_record_is_the_plain_trials_record(dirs: dict[str, Path]) -> None:
    one = [r for r in _rows(dirs["region"]) if r["n_fcs"] == 1]
    plain = _rows(dirs["plain"])
    assert len(plain) == 2 and all(r["n_fcs"] == 1 for r in plain)
    # the same trial keys and every column equal: an old sweep directory resumes
    assert one == plain


def test_rerun_skips_finished_trials(dirs: dict[str, Path], capsys) -> None:
    out = dirs["region"]
    before = {f.name: f.stat().st_mtime_ns for f in record_files(out)}
    capsys.readouterr()
    argv = ["sweep", "--out", str(out), "--fcs", "1,2", "--routing", ROUTING, *SMALL]
    assert cli.main(argv) == 0
    n = len(before)
    assert f"{n} trials: {n} already done, 0 run, 0 failed" in capsys.readouterr().out
    assert {f.name: f.stat().st_mtime_ns for f in record_files(out)} == before
    # the plain sweep's trials are the fcs=1 ones: running it here skips them all
    assert cli.main(["sweep", "--out", str(out), *SMALL]) == 0
    assert "2 trials: 2 already done, 0 run" in capsys.readouterr().out


def test_records_written_before_the_fc_columns_still_read(
    dirs: dict[str, Path], tmp_path: Path, capsys
) -> None:
    """A record file without n_fcs, fcs, routing and fc_* (as written before them)."""
    for f in record_files(dirs["plain"]):
        table = pq.read_table(f)
        new = {"n_fcs", "fcs", "routing", *FC_COLUMNS}
        old = table.select([c for c in table.column_names if c not in new])
        (tmp_path / "trials").mkdir(exist_ok=True)
        pq.write_table(old, tmp_path / "trials" / f.name)
    rows = _rows(tmp_path)
    assert rows == _rows(dirs["plain"])  # n_fcs = 1, the rest null
    assert cli.main(["sweep", "--out", str(tmp_path), *SMALL]) == 0
    assert "2 trials: 2 already done, 0 run" in capsys.readouterr().out


def test_fc_spacing_and_grid_flag(tmp_path: Path) -> None:
    spec = SweepSpec(
        base=SimConfig(uavs=2, weeks=0.01),
        grid={"fcs": (1, 4), "uavs": (2, 3)},
        fc_spacing_m=2500.0,
    )
    trials = plan(spec, tmp_path)
    assert len(trials) == spec.n_trials == 4
    by = {(t.config.n_fcs, t.config.uavs): t.config for t in trials}
    assert by[(1, 2)].fcs is None
    assert by[(4, 3)].fcs == fc_grid(4, 2500.0)
    # --grid fcs=... is the same as --fcs
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli.main(["sweep", "--out", str(a), "--grid", "fcs=1,3", *SMALL[:4], "--no-progress",
                     "--workers", "1", "--fc-spacing", "2000"]) == 0  # fmt: skip
    assert cli.main(["sweep", "--out", str(b), "--fcs", "1,3", *SMALL[:4], "--no-progress",
                     "--workers", "1", "--fc-spacing", "2000"]) == 0  # fmt: skip
    assert _rows(a) == _rows(b)
    three = next(r for r in _rows(a) if r["n_fcs"] == 3)
    assert fc_positions(three) == list(fc_grid(3, 2000.0))


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--fcs", "0"], "'0'"),
        (["--fcs", "two"], "'two'"),
        (["--fcs", "1,-2"], "'-2'"),
        (["--grid", "fcs=1.5"], "'1.5'"),
        (["--fcs", "1,1"], "repeats"),
        (["--fcs", "1,,2"], "'1,,2'"),
        (["--fcs", "1,2", "--routing", "nearest,bogus"], "'bogus'"),
        (["--fcs", "2", "--fc-spacing", "-100"], "-100"),
        (["--fcs", "2", "--fc-spacing", "0"], "fc_spacing_m"),
        (["--fcs", "1,2", "--save-policies"], "fcs=2"),
        (["--fcs", "1", "--grid", "fcs=2"], "'fcs' given twice"),
    ],
)
def test_bad_grid_values_exit_2_naming_the_value(
    tmp_path: Path, capsys, argv: list[str], needle: str
) -> None:
    assert cli.main(["sweep", "--out", str(tmp_path), "--weeks", "0.01", *argv]) == 2
    assert needle in capsys.readouterr().err
    assert not record_files(tmp_path)


def test_spec_refuses_bad_fcs_values() -> None:
    for bad in (0, True, 2.0, "x"):
        with pytest.raises(ValueError, match=repr(bad)):
            SweepSpec(grid={"fcs": (2, bad)})
    with pytest.raises(ValueError, match="needs a grid over fcs"):
        SweepSpec(grid={"uavs": (2,)}, fc_spacing_m=100.0)


def test_report_draws_the_fc_figures_and_tables(dirs: dict[str, Path], capsys) -> None:
    assert cli.main(["report", str(dirs["region"])]) == 0
    capsys.readouterr()
    rep = dirs["region"] / "report"
    for name in ("figR1_fcs_delivered_and_time", "figR2_fcs_load_per_fc"):
        assert (rep / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert b"<svg" in (rep / f"{name}.svg").read_bytes()[:2000], name
    text = (rep / "summary.md").read_text()
    assert "## Several fulfilment centres, phase `main`" in text
    assert "### 1 FC\n" in text and "### 2 FCs\n" in text
    two = [ln for ln in text.splitlines() if ln.startswith(f"| {ROUTINGS[0]} | least-confident")]
    cells = [c.strip() for c in two[0].strip("|").split("|")]
    assert cells[2:7] == ["3", "6", "20", "0.03", "2"]  # UAVs/FC, UAVs, τ, weeks, runs
    # the paper's tables keep to the one-FC trials
    assert "the paper's tables and figures use the 2 one-FC trials" in text
    medians = text.split("## Medians per condition, phase `main`")[1].split("##")[0]
    assert medians.count("| least-confident | 20 | 2 |") == 1


def test_report_without_several_fcs_is_unchanged(dirs: dict[str, Path], tmp_path: Path) -> None:
    rep = build_report(dirs["plain"], tmp_path, formats=("svg",))
    assert not any(p.stem.startswith("figR") for p in rep.figures)
    text = rep.summary.read_text()  # type: ignore[union-attr]
    assert "fulfilment centres" not in text and "one-FC" not in text


def _row(n: int, uavs: int, tau: float, routing: str | None, run: int) -> dict:
    share = 0.9 - 0.1 * n
    return {"n_fcs": n, "uavs": uavs, "tau_min": tau, "routing": routing, "run": run,
            "strategy": "least-confident", "weeks": 1.0, "xi": 0.5, "preset": "paper",
            "orders": 100 * n, "delivered": int(100 * n * share), "aborted": 0, "lost": 0,
            "delivery_time_median_min": 10.0 + n, "fc_orders": None if n == 1 else [100] * n,
            "fc_delivered": None if n == 1 else [int(100 * share)] * n}  # fmt: skip


def test_series_join_a_fixed_total_fleet_when_that_gives_longer_lines() -> None:
    # 1 x 4 UAVs at tau 5, 2 x 2 at tau 10, 4 x 1 at tau 20: the same fleet and load in all
    rows = [_row(1, 4, 5.0, None, k) for k in range(2)]
    rows += [_row(n, 4 // n, 5.0 * n, r, k) for n in (2, 4) for r in ("a", "b") for k in range(2)]
    series, how = region_series(rows)
    assert how == "in all"
    assert [label for label, _ in series] == ["a, 4 UAVs in all", "b, 4 UAVs in all"]
    for _, points in series:
        assert sorted(points) == [1, 2, 4] and all(len(v) == 2 for v in points.values())
    # one FC alone with 2 UAVs at tau 10 joins 2 x 2 per FC, but the total lines are longer
    series, how = region_series([*rows, _row(1, 2, 10.0, None, 0)])
    assert how == "in all" and all(sorted(p) == [1, 2, 4] for _, p in series)
    # the same per FC (uavs and tau fixed): lines per routing and per UAVs/FC
    rows = [_row(n, u, 5.0, None if n == 1 else "a", 0) for n in (1, 2) for u in (2, 3)]
    series, how = region_series(rows)
    assert how == "per FC"
    assert [label for label, _ in series] == ["UAVs/FC=2", "UAVs/FC=3"]
    assert all(sorted(p) == [1, 2] for _, p in series)


def test_preset_grid_keeps_the_base_fcs(tmp_path: Path) -> None:
    base = SimConfig(weeks=0.01, uavs=2, fcs=((0.0, 0.0), (5000.0, 0.0)), routing=ROUTINGS[-1])
    trials = plan(SweepSpec(base=base, grid={"preset": ("paper", "authors")}), tmp_path)
    by = {t.config.preset: t.config for t in trials}
    assert by["authors"].fcs == base.fcs and by["authors"].routing == ROUTINGS[-1]
    assert by["authors"].fc_radius_m == 800.0  # the preset's own values apply
