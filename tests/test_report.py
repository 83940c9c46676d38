"""``fleet report``: figures as PNG and SVG, summary.md, the SoH-of-winner analysis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fleet_controller import cli
from fleet_controller.core.config import SimConfig
from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.experiments.figures import HEATMAP_D, HEATMAP_M, mean_ci95, soh_of_winner
from fleet_controller.experiments.report import build_report
from fleet_controller.sim import Simulation
from fleet_controller.sim.artefacts import FleetPolicies

SMALL = ["--weeks", "0.15", "--uavs", "6", "--no-progress", "--workers", "1"]
FIGURES = {
    "fig3a_winner_rules_delivered_vs_time",
    "fig3b_winner_rules_aborted",
    "fig3c_winner_rules_backlog",
    "fig4a_decision_accuracy",
    "fig4b_soh_of_winner",
    "fig5a_learning_vs_threshold_delivered_vs_time",
    "fig5b_learning_vs_threshold_aborted",
    "fig5c_learning_vs_threshold_backlog",
    "fig5d_reservations_backlog",
    "figS_thresholds_delivered",
}


@pytest.fixture(scope="module")
def sweep_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep")
    strategies = "least-confident,most-confident,random,threshold-50,threshold-80"
    assert cli.main(["sweep", "--out", str(out), "--tau", "15,20", "--strategy", strategies,
                     "--runs", "2", "--save-policies", *SMALL]) == 0  # fmt: skip
    forecast = ["--phase", "forecast", "--tau", "15", "--strategy", "least-confident,reservation",
                "--runs", "2", "--seed", "100"]  # fmt: skip
    source = ["--policies-from", "phase=main,strategy=least-confident"]
    assert cli.main(["sweep", "--out", str(out), *forecast, *source, *SMALL]) == 0
    return out


def test_report_writes_every_figure_as_png_and_svg(sweep_dir: Path, capsys) -> None:
    assert cli.main(["report", str(sweep_dir)]) == 0
    assert "20 figure files" in capsys.readouterr().out
    rep = sweep_dir / "report"
    for name in FIGURES:
        png, svg = rep / f"{name}.png", rep / f"{name}.svg"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert b"<svg" in svg.read_bytes()[:2000], name
    first = (rep / "fig3a_winner_rules_delivered_vs_time.svg").read_bytes()
    assert cli.main(["report", str(sweep_dir)]) == 0
    assert (rep / "fig3a_winner_rules_delivered_vs_time.svg").read_bytes() == first


def test_summary_puts_medians_next_to_the_papers_numbers(sweep_dir: Path) -> None:
    rep = build_report(sweep_dir, sweep_dir / "rep2", formats=("png",))
    assert not rep.skipped
    text = rep.summary.read_text()  # type: ignore[union-attr]
    assert "≈ 3600" in text and "> 6500" in text and "≈ 97" in text and "< 85" in text
    assert "Not the paper's set-up" in text
    lines = [ln for ln in text.splitlines() if ln.startswith("| least-confident | 20 |")]
    assert len(lines) == 1
    cells = [c.strip() for c in lines[0].strip("|").split("|")]
    assert cells[2] == "2" and cells[5] == "≈ 3600" and cells[7] == "≈ 17"
    # medians recomputed from the records
    from fleet_controller.experiments.sweep import load_records

    rows = [
        r
        for r in load_records(sweep_dir, phases=["main"]).to_pylist()
        if r["strategy"] == "least-confident" and r["tau_min"] == 20
    ]
    assert cells[4] == f"{np.median([r['delivered'] for r in rows]):,.0f}"
    # a condition the paper quotes nothing for has blank paper cells
    rnd = next(ln for ln in text.splitlines() if ln.startswith("| random | 20 |"))
    assert [c.strip() for c in rnd.strip("|").split("|")][5] == ""
    assert "## Medians per condition, phase `forecast`" in text


def test_report_of_a_partial_sweep_skips_what_is_missing(tmp_path: Path) -> None:
    assert cli.main(["sweep", "--out", str(tmp_path), "--tau", "20", "--strategy",
                     "threshold-80", *SMALL]) == 0  # fmt: skip
    rep = build_report(tmp_path, formats=("svg",))
    names = {p.stem for p in rep.figures}
    assert "fig5a_learning_vs_threshold_delivered_vs_time" in names
    assert "fig4b_soh_of_winner" not in names
    assert any(s.startswith("fig4b") for s in rep.skipped)
    assert "Skipped:" in rep.summary.read_text()  # type: ignore[union-attr]


def test_report_errors_name_the_bad_value(tmp_path: Path, capsys) -> None:
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    assert "nope" in capsys.readouterr().err
    assert cli.main(["report", str(tmp_path)]) == 2
    assert "no sweep records" in capsys.readouterr().err
    assert cli.main(["report", str(tmp_path), "--format", "gif"]) == 2
    assert "'gif'" in capsys.readouterr().err


def test_soh_of_winner_is_the_least_confident_bidders_soh(tmp_path: Path) -> None:
    result = Simulation(SimConfig(weeks=0.1, uavs=5, seed=4, tau_min=10)).run()
    fleet = result.fleet_policies()
    path = tmp_path / "p.json"
    fleet.save(path)
    grid = soh_of_winner([path, path])
    assert grid.shape == (10, HEATMAP_M.size, HEATMAP_D.size)
    # check one cell against a direct auction over the five policies
    k, i, j = 9, 20, 40  # SoC 100 %, m = 2.5 kg, d = 3000 m
    x = np.array([[HEATMAP_D[j], HEATMAP_M[i], 100.0]])
    bids = []
    for uav, state in enumerate(fleet.policies):
        pol = LinearSvmPolicy.from_state(state)  # type: ignore[arg-type]
        b = pol.bid(*x[0])
        if b is not None:
            bids.append((b.value, -uav, fleet.soh[uav]))
    expected = min(bids)[2] if bids else np.nan
    np.testing.assert_equal(grid[k, i, j], expected)
    # no bid anywhere from a fleet that never bids: all white
    empty = FleetPolicies(soh=fleet.soh, policies=tuple(None for _ in fleet.soh))
    empty.save(tmp_path / "none.json")
    assert np.isnan(soh_of_winner([tmp_path / "none.json"])).all()


def test_confidence_interval_uses_students_t() -> None:
    v = np.array([[0.0], [2.0]])
    mean, half = mean_ci95(v)
    assert mean[0] == 1.0
    assert half[0] == pytest.approx(12.706 * np.sqrt(2.0) / np.sqrt(2))
