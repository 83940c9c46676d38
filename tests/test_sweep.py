"""``fleet sweep``: records, seeds, resuming after a kill, the local pool against Dask."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fleet_controller import cli
from fleet_controller.core.config import SimConfig
from fleet_controller.experiments.executor import Progress
from fleet_controller.experiments.records import NONDETERMINISTIC_COLUMNS, record_files
from fleet_controller.experiments.sweep import SweepSpec, load_records, plan, run_sweep
from fleet_controller.sim import run_trial

SMALL = ["--weeks", "0.1", "--uavs", "8", "--no-progress"]
GRID = ["--tau", "10,20", "--strategy", "least-confident,most-confident,threshold-80"]


def _rows(out: Path, phase: str | None = None) -> list[dict]:
    table = load_records(out, phases=None if phase is None else [phase])
    return [
        {k: v for k, v in row.items() if k not in NONDETERMINISTIC_COLUMNS}
        for row in table.to_pylist()
    ]


def _sweep(out: Path, *extra: str) -> int:
    return cli.main(["sweep", "--out", str(out), *GRID, *SMALL, *extra])


def test_records_one_flat_row_per_trial_with_reproducible_seeds(tmp_path: Path, capsys) -> None:
    assert _sweep(tmp_path, "--runs", "2", "--seed", "7", "--workers", "1") == 0
    assert "12 trials: 0 already done, 12 run, 0 failed" in capsys.readouterr().out
    rows = _rows(tmp_path)
    assert len(rows) == 12 == len(record_files(tmp_path))
    assert {(r["tau_min"], r["strategy"], r["run"]) for r in rows} == {
        (t, s, r)
        for t in (10.0, 20.0)
        for s in ("least-confident", "most-confident", "threshold-80")
        for r in (0, 1)
    }
    for r in rows:
        assert r["seed"] == 7 + r["run"]
        assert r["uavs"] == 8 and r["weeks"] == 0.1 and r["phase"] == "main"
        assert len(r["soh"]) == 8 and isinstance(r["backlog_age_h_by_week"], list)
        assert r["energy_capacity_wh"] == 800.0
    # any one record is reproduced by a single trial with the recorded seed
    r = next(r for r in rows if r["strategy"] == "most-confident" and r["run"] == 1)
    m = run_trial(SimConfig(tau_min=r["tau_min"], strategy=r["strategy"], seed=r["seed"],
                            weeks=0.1, uavs=8))  # fmt: skip
    for k in ("orders", "delivered", "aborted", "pending", "delivery_time_median_min"):
        assert r[k] == m[k]
    assert r["decision_accuracy_by_week"] == m["decision_accuracy_by_week"]
    assert r["soh"] == m["config"]["soh"]


def test_resume_skips_finished_trials(tmp_path: Path, capsys) -> None:
    assert _sweep(tmp_path, "--workers", "1") == 0
    before = {f.name: f.stat().st_mtime_ns for f in record_files(tmp_path)}
    capsys.readouterr()
    assert _sweep(tmp_path, "--workers", "1") == 0
    assert "6 trials: 6 already done, 0 run" in capsys.readouterr().out
    assert {f.name: f.stat().st_mtime_ns for f in record_files(tmp_path)} == before
    # a larger grid in the same directory runs only what is new
    assert _sweep(tmp_path, "--workers", "1", "--runs", "2") == 0
    assert "12 trials: 6 already done, 6 run" in capsys.readouterr().out


def test_killed_sweep_rerun_runs_only_the_missing_trials(tmp_path: Path) -> None:
    """SIGKILL the whole sweep (parent and pool) mid-way, rerun, compare with a clean run."""
    args = ["sweep", "--tau", "6,8,10,12", "--strategy", "least-confident,random",
            "--runs", "4", "--weeks", "0.25", "--uavs", "8", "--workers", "2"]  # fmt: skip
    killed = tmp_path / "killed"
    cmd = [sys.executable, "-m", "fleet_controller.cli", *args, "--out", str(killed)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    )
    try:
        while len(record_files(killed)) < 3 and proc.poll() is None:
            time.sleep(0.01)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
    done = {f.name: f.stat().st_mtime_ns for f in record_files(killed)}
    assert 3 <= len(done) < 32, "the sweep was not interrupted mid-way"
    rerun = subprocess.run(
        [*cmd, "--no-progress"], capture_output=True, text=True, check=True, timeout=120
    )
    assert f"32 trials: {len(done)} already done, {32 - len(done)} run, 0 failed" in rerun.stdout
    after = {f.name: f.stat().st_mtime_ns for f in record_files(killed)}
    assert len(after) == 32
    assert {k: after[k] for k in done} == done  # finished trials were not run again
    clean = tmp_path / "clean"
    assert cli.main([*args, "--out", str(clean), "--no-progress"]) == 0
    assert _rows(killed) == _rows(clean)


def test_sigint_stops_cleanly_with_exit_130(tmp_path: Path) -> None:
    # 200 trials: far more than can finish between the first record and the signal (the
    # simulator got fast enough that 40 short ones sometimes all did)
    cmd = [sys.executable, "-m", "fleet_controller.cli", "sweep", "--out", str(tmp_path),
           "--tau", "6,8", "--runs", "100", "--weeks", "0.5", "--uavs", "8",
           "--workers", "2", "--no-progress"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    while not record_files(tmp_path) and proc.poll() is None:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert 1 <= len(record_files(tmp_path)) < 200
    assert f"Resume with: fleet sweep --out {tmp_path} --tau 6,8" in err, err  # the same command


def test_local_pool_and_dask_local_cluster_give_identical_records(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    assert _sweep(tmp_path / "pool", "--runs", "2", "--workers", "2") == 0
    with (
        distributed.LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
    ):
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        assert _sweep(tmp_path / "dask", "--runs", "2", "--scheduler", address) == 0
    pool, dask = _rows(tmp_path / "pool"), _rows(tmp_path / "dask")
    assert len(pool) == 12
    assert pool == dask


def test_chained_phase_starts_from_saved_policies(tmp_path: Path, capsys) -> None:
    """Sec. 5.4: train, then continue the same fleets with and without reservations."""
    train = ["--tau", "10,20", "--strategy", "least-confident", "--runs", "2"]
    assert cli.main(["sweep", "--out", str(tmp_path), *train, *SMALL, "--workers", "1",
                     "--save-policies"]) == 0  # fmt: skip
    forecast = ["--phase", "forecast", "--tau", "10,20", "--strategy",
                "least-confident,reservation", "--runs", "2", "--seed", "1000",
                "--policies-from", "phase=main,strategy=least-confident"]  # fmt: skip
    assert cli.main(["sweep", "--out", str(tmp_path), *forecast, *SMALL, "--workers", "1"]) == 0
    main = {(r["tau_min"], r["run"]): r for r in _rows(tmp_path, "main")}
    rows = _rows(tmp_path, "forecast")
    assert len(rows) == 8
    for r in rows:
        src = main[(r["tau_min"], r["run"])]
        assert r["policies"] == src["policies_file"]
        assert r["soh"] == src["soh"]  # the same fleet
        assert r["seed"] == 1000 + r["run"]
        assert (tmp_path / r["policies"]).exists()
    capsys.readouterr()
    # resumable too: keys depend on the policy file's contents, not on where it is
    assert cli.main(["sweep", "--out", str(tmp_path), *forecast, *SMALL, "--workers", "1"]) == 0
    assert "8 already done, 0 run" in capsys.readouterr().out


def test_chained_phase_without_training_names_what_is_missing(tmp_path: Path, capsys) -> None:
    code = cli.main(["sweep", "--out", str(tmp_path), "--tau", "10", *SMALL,
                     "--policies-from", "phase=main,strategy=least-confident"])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err
    assert "no finished trial with saved policies" in err and "tau_min=10.0" in err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--tau", "10,abc"], "'abc'"),
        (["--strategy", "least-confident,bogus"], "'bogus'"),
        (["--grid", "seed=1,2"], "'seed'"),
        (["--grid", "nonsense=1"], "'nonsense'"),
        (["--grid", "alpha"], "'alpha'"),
        (["--tau", "10,,20"], "'10,,20'"),
        (["--tau", "10,10"], "repeats"),
        (["--runs", "0"], "runs"),
        (["--workers", "0"], "workers"),
        (["--uavs", "0"], "uavs"),
        (["--phase", "a b"], "'a b'"),
    ],
)
def test_bad_input_exits_2_naming_the_value(
    tmp_path: Path, capsys, argv: list[str], needle: str
) -> None:
    assert cli.main(["sweep", "--out", str(tmp_path), "--weeks", "0.01", *argv]) == 2
    assert needle in capsys.readouterr().err
    assert not record_files(tmp_path)


def test_bad_argparse_input_exits_2() -> None:
    with pytest.raises(SystemExit) as e:
        cli.main(["sweep", "--tau", "10"])  # --out missing
    assert e.value.code == 2


def test_grid_over_any_field_and_preset(tmp_path: Path) -> None:
    spec = SweepSpec(
        base=SimConfig(weeks=0.05, uavs=4, seed=3),
        grid={"preset": ("paper", "authors"), "alpha": (0.01, 0.1)},
        runs=2,
    )
    trials = plan(spec, tmp_path)
    assert spec.n_trials == len(trials) == 8
    assert len({t.key for t in trials}) == 8
    by = {(t.config.preset, t.config.alpha, t.run): t.config for t in trials}
    assert by[("authors", 0.1, 1)].fc_radius_m == 800.0  # the preset's own values apply
    assert by[("authors", 0.1, 1)].uavs == 4 and by[("authors", 0.1, 1)].seed == 4
    assert by[("paper", 0.01, 0)].fc_radius_m == 0.0
    result = run_sweep(spec, tmp_path, workers=1, progress=False)
    assert (result.ran, result.skipped, result.failed) == (8, 0, ())
    # keys are stable: planning again gives the same trials
    assert [t.key for t in plan(spec, tmp_path)] == [t.key for t in trials]


class _FakeTTY:
    def __init__(self, tty: bool) -> None:
        self.tty, self.text = tty, []

    def isatty(self) -> bool:
        return self.tty

    def write(self, s: str) -> int:
        self.text.append(s)
        return len(s)

    def flush(self) -> None:
        pass


@pytest.mark.parametrize("tty", [False, True])
def test_progress_works_with_and_without_a_terminal(tty: bool) -> None:
    now = [0.0]
    stream = _FakeTTY(tty)
    bar = Progress(10, 4, stream=stream, clock=lambda: now[0])  # type: ignore[arg-type]
    assert bar.eta_s() is None
    for _ in range(3):
        now[0] += 2.0
        bar.advance()
    assert bar.eta_s() == pytest.approx(6.0)  # 3 left at 0.5 trial/s
    for _ in range(3):
        bar.advance()
    bar.close()
    text = "".join(stream.text)
    assert "10/10" in text
    if not tty:
        assert "ETA" in text and "\x1b[" not in text
