"""``fleet sweep``: grids of trials over config fields, resumable, on a process pool or Dask.

A sweep is a grid over :class:`~fleet_controller.core.config.SimConfig` fields times ``runs``
repetitions. Run ``r`` of every condition uses ``seed = base seed + r`` (common random
numbers across conditions), so any record can be re-run on its own with ``fleet sim
--seed`` and the same options, and the back end (in-process, local pool, Dask) cannot
change a result. Each finished trial is one Parquet file under ``OUT/trials/`` named by
its *trial key*, a hash of the phase and the full configuration (a policy file by its
contents); rerunning the same command skips trials whose file exists.

Chaining (the paper's Sec. 5.4): a sweep run with ``--save-policies`` keeps the learned
fleet policies of every trial; a later sweep with ``--policies-from phase=main,strategy=
least-confident`` starts each of its trials from the policies of the finished trial with
the same run index and the same ``--match`` fields (default ``tau_min,uavs``).

Several fulfilment centres: the grid field ``fcs`` takes whole numbers, ``N`` meaning
:func:`~fleet_controller.core.config.fc_grid` ``(N, spacing)`` with ``spacing`` the spec's
``fc_spacing_m`` (default: the trial's ``distance_max_m``); ``1`` is the paper's one FC, the
very trial (and trial key) of a sweep without ``fcs``. ``routing`` means nothing with one FC,
so a grid that crosses ``routing`` with ``fcs = 1`` runs that trial once.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import math
import os
import re
import typing
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from fleet_controller.core.config import SimConfig, fc_grid
from fleet_controller.core.errors import ConfigError
from fleet_controller.experiments import executor as ex
from fleet_controller.experiments import records as rec
from fleet_controller.sim.artefacts import FleetPolicies

__all__ = [
    "PAPER_STRATEGIES",
    "PAPER_TAUS",
    "SweepResult",
    "SweepSpec",
    "Trial",
    "load_records",
    "parse_grid_values",
    "plan",
    "run_sweep",
    "run_trials",
]

Trial = ex.Trial
load_records = rec.load_records

#: The paper's grid (Sec. 5): inter-arrival times and the 10 strategies compared.
PAPER_TAUS: tuple[float, ...] = (15.0, 20.0, 25.0, 30.0, 35.0, 40.0)
PAPER_STRATEGIES: tuple[str, ...] = (
    "least-confident",
    "most-confident",
    "random",
    *(f"threshold-{n}" for n in (50, 60, 70, 80, 90, 100)),
    "reservation",
)

_HINTS = typing.get_type_hints(SimConfig)
#: Fields a grid can range over: the scalar ones (``seed`` comes from ``--seed``/``--runs``)
#: and ``fcs``, as a number of FCs.
GRID_FIELDS = tuple(
    f.name
    for f in fields(SimConfig)
    if _HINTS[f.name] in (int, float, str, str | None) or f.name == "fcs"
)
_NOT_GRIDDABLE = ("seed",)
_PHASE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def _fcs_count(v: Any) -> int:
    """A grid value of ``fcs``: a number of FCs (errors name the value)."""
    n = v
    if isinstance(v, str):
        try:
            n = int(v.strip())
        except ValueError:
            n = None
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"fcs values must be whole numbers of FCs >= 1, got {v!r}")
    return n


def _field_value(name: str, text: str) -> Any:
    """Convert a command-line value to the type of config field ``name``."""
    if name == "fcs":
        return _fcs_count(text)
    hint = _HINTS[name]
    try:
        if hint is int:
            return int(text)
        if hint is float:
            return float(text)
    except ValueError:
        raise ConfigError(f"{name} values must be {hint.__name__}s, got {text!r}") from None
    return text


def parse_grid_values(name: str, text: str) -> tuple[Any, ...]:
    """``"15,20,25"`` for field ``name`` -> ``(15.0, 20.0, 25.0)`` (errors name the value)."""
    if name not in GRID_FIELDS or name in _NOT_GRIDDABLE:
        raise ConfigError(
            f"cannot sweep over {name!r}; grid fields are "
            f"{', '.join(f for f in GRID_FIELDS if f not in _NOT_GRIDDABLE)}"
        )
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(p == "" for p in parts):
        raise ConfigError(f"empty value in the {name} list {text!r}")
    return tuple(_field_value(name, p) for p in parts)


def parse_filter(text: str) -> tuple[tuple[str, Any], ...]:
    """``phase=main,strategy=least-confident`` -> pairs (config fields, ``phase``, ``run``)."""
    out = []
    for part in text.split(","):
        k, sep, v = part.partition("=")
        k, v = k.strip(), v.strip()
        if not sep or not k:
            raise ConfigError(f"--policies-from wants FIELD=VALUE pairs, got {part!r}")
        if k == "phase":
            out.append((k, v))
        elif k == "run":
            out.append((k, int(v)))
        elif k in _HINTS:
            out.append((k, _field_value(k, v)))
        else:
            raise ConfigError(f"--policies-from: unknown field {k!r}")
    return tuple(out)


@dataclass(frozen=True, slots=True, kw_only=True)
class SweepSpec:
    """What a sweep runs. Validated when built; errors name the bad value.

    ``base`` holds every non-grid setting (its ``seed`` is the base seed); ``grid`` maps
    config fields to the values to cross, in order (``fcs``: numbers of FCs, on a square
    grid ``fc_spacing_m`` apart, default each trial's ``distance_max_m``). ``policies_from``
    selects finished trials (with saved policies) of the same sweep directory to start from;
    they are matched on ``run`` and on the ``match`` fields.
    """

    base: SimConfig = field(default_factory=SimConfig)
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    runs: int = 1
    phase: str = "main"
    save_policies: bool = False
    policies_from: tuple[tuple[str, Any], ...] | None = None
    match: tuple[str, ...] = ("tau_min", "uavs")
    fc_spacing_m: float | None = None

    def __post_init__(self) -> None:
        grid = self.grid.items() if isinstance(self.grid, Mapping) else self.grid
        grid = tuple((str(k), tuple(v)) for k, v in grid)
        object.__setattr__(self, "grid", grid)
        names = [k for k, _ in grid]
        for k, values in grid:
            if k not in GRID_FIELDS or k in _NOT_GRIDDABLE:
                raise ConfigError(f"cannot sweep over {k!r}")
            if not values:
                raise ConfigError(f"grid field {k!r} has no values")
            if len(set(values)) != len(values):
                raise ConfigError(f"grid field {k!r} repeats a value: {list(values)!r}")
        dup = sorted({k for k in names if names.count(k) > 1})
        if dup:
            raise ConfigError(f"grid field(s) given twice: {', '.join(dup)}")
        n_fcs = [self.base.n_fcs]
        if "fcs" in names:
            values = tuple(_fcs_count(v) for v in dict(grid)["fcs"])
            grid = tuple((k, values if k == "fcs" else v) for k, v in grid)
            object.__setattr__(self, "grid", grid)
            n_fcs = list(values)
        if self.fc_spacing_m is not None:
            sp = self.fc_spacing_m
            if isinstance(sp, bool) or not isinstance(sp, int | float) or not math.isfinite(sp):
                raise ConfigError(f"fc_spacing_m must be a finite number, got {sp!r}")
            if sp <= 0:
                raise ConfigError(f"fc_spacing_m must be > 0, got {sp!r}")
            if "fcs" not in names:
                raise ConfigError(f"fc_spacing_m={sp!r} needs a grid over fcs (--fcs N,...)")
        several = [n for n in n_fcs if n > 1]
        if several and (self.save_policies or self.policies_from is not None):
            raise ConfigError(
                "--save-policies and --policies-from keep one fleet; fcs="
                f"{several[0]} has several (use fcs=1)"
            )
        if isinstance(self.runs, bool) or not isinstance(self.runs, int) or self.runs < 1:
            raise ConfigError(f"runs must be a whole number >= 1, got {self.runs!r}")
        if not isinstance(self.phase, str) or not _PHASE.match(self.phase):
            raise ConfigError(f"phase must be a short name ([A-Za-z0-9_.-]), got {self.phase!r}")
        if self.policies_from is not None:
            pf = self.policies_from
            if isinstance(pf, Mapping):
                pf = tuple(pf.items())
            object.__setattr__(self, "policies_from", tuple(pf))
            if self.base.policies is not None or "policies" in names:
                raise ConfigError("policies_from and a policies file exclude each other")
        object.__setattr__(self, "match", tuple(self.match))
        for k in self.match:
            if k not in _HINTS:
                raise ConfigError(f"unknown match field {k!r}")

    @property
    def n_trials(self) -> int:
        """Number of grid points times runs (:func:`plan` runs a one-FC trial once
        whatever its ``routing``, so it may give fewer)."""
        n = self.runs
        for _, values in self.grid:
            n *= len(values)
        return n

    def points(self) -> Iterator[dict[str, Any]]:
        """The grid's conditions, first field outermost."""
        keys = [k for k, _ in self.grid]
        for combo in itertools.product(*(v for _, v in self.grid)):
            yield dict(zip(keys, combo, strict=True))


@dataclass(frozen=True, slots=True)
class SweepResult:
    """How a sweep went."""

    total: int
    skipped: int
    ran: int
    failed: tuple[tuple[str, str], ...] = ()  # (trial key, error)

    def line(self) -> str:
        """One line for the console."""
        return (
            f"sweep: {self.total} trials: {self.skipped} already done, {self.ran} run, "
            f"{len(self.failed)} failed"
        )


# -- planning ----------------------------------------------------------------------------


def _overrides(cfg: SimConfig) -> dict[str, Any]:
    """The fields of ``cfg`` that differ from its preset's defaults."""
    plain = SimConfig.from_mapping({}, preset=cfg.preset).to_dict()
    return {
        k: v
        for k, v in cfg.to_dict().items()
        if (k not in plain or v != plain[k]) and k != "preset"  # fcs, routing: only if set
    }


def _point_config(
    base: SimConfig, point: Mapping[str, Any], seed: int, fc_spacing_m: float | None = None
) -> SimConfig:
    """``base`` with a grid point applied; a different preset re-applies its values.

    ``fcs = N`` becomes N positions on a square grid ``fc_spacing_m`` apart (default: the
    trial's ``distance_max_m``), and ``fcs = 1`` the paper's one FC (``fcs=None``).
    """
    point = dict(point)
    preset = point.pop("preset", base.preset)
    n_fcs = point.pop("fcs", None)
    if n_fcs is not None:  # first without the FCs: the spacing may follow distance_max_m
        point["fcs"] = None
    if preset != base.preset:
        cfg = SimConfig.from_mapping({**_overrides(base), **point, "seed": seed}, preset=preset)
    else:
        cfg = base.replace(**point, seed=seed)
    if n_fcs is not None and n_fcs > 1:
        spacing = cfg.distance_max_m if fc_spacing_m is None else fc_spacing_m
        cfg = cfg.replace(fcs=fc_grid(n_fcs, spacing))
    return cfg


def _sha256_file(path: str | Path) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except FileNotFoundError:
        raise ConfigError(f"policy file not found: {str(path)!r}") from None


def trial_key(phase: str, config: SimConfig, policies_sha256: str | None) -> str:
    """A stable hash of what defines a trial (a policy file counts by its contents)."""
    cfg = config.to_dict()
    cfg["policies"] = policies_sha256
    text = json.dumps(
        {"v": rec.SCHEMA_VERSION, "phase": phase, "config": cfg}, sort_keys=True, default=str
    )
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _label(path: Path, out: Path) -> str:
    try:
        return str(path.resolve().relative_to(out.resolve()))
    except ValueError:
        return str(path)


class _PolicySource:
    """Finished trials of the sweep directory whose saved policies later trials start from."""

    def __init__(self, out: Path, spec: SweepSpec) -> None:
        assert spec.policies_from is not None
        self.filter = spec.policies_from
        self.match = tuple(k for k in spec.match if k not in dict(self.filter))
        self.out = out
        self.index: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
        for row in rec.load_records(out).to_pylist():
            if row["policies_file"] and all(row[k] == v for k, v in self.filter):
                key = (row["run"], *(row[k] for k in self.match))
                self.index.setdefault(key, []).append(row)

    def find(self, run: int, cfg: SimConfig) -> Path:
        want = (run, *(getattr(cfg, k) for k in self.match))
        rows = self.index.get(want, [])
        what = ", ".join(
            f"{k}={v!r}"
            for k, v in (*self.filter, ("run", run), *zip(self.match, want[1:], strict=True))
        )
        if not rows:
            raise ConfigError(
                f"no finished trial with saved policies for {what} in {str(self.out)!r}; "
                "run that sweep first (with --save-policies)"
            )
        if len(rows) > 1:
            raise ConfigError(f"{len(rows)} trials match {what}; narrow --policies-from/--match")
        return self.out / rows[0]["policies_file"]


def plan(spec: SweepSpec, out: str | Path) -> list[Trial]:
    """Every trial of the sweep (all configs validated), run index outermost."""
    out = Path(out)
    source = _PolicySource(out, spec) if spec.policies_from is not None else None
    points = list(spec.points())
    trials: list[Trial] = []
    keys: set[str] = set()
    for r in range(spec.runs):
        for point in points:
            cfg = _point_config(spec.base, point, spec.base.seed + r, spec.fc_spacing_m)
            if source is not None:
                cfg = cfg.replace(policies=str(source.find(r, cfg).resolve()))
            sha = _sha256_file(cfg.policies) if cfg.policies else None
            label = _label(Path(cfg.policies), out) if cfg.policies else None
            key = trial_key(spec.phase, cfg, sha)
            if key in keys:
                if cfg.fcs is None and "routing" in point:
                    continue  # one FC: routing changes nothing, the trial is already planned
                raise ConfigError(f"the grid has two identical trials ({point!r}, run {r})")
            keys.add(key)
            trials.append(Trial(key, spec.phase, r, cfg, spec.save_policies, sha, label))
    return trials


def _is_done(trial: Trial, out: Path) -> bool:
    f = out / "trials" / f"{trial.key}.parquet"
    if not f.exists():
        return False
    if trial.save_policies and not (out / "policies" / f"{trial.key}.json").exists():
        return False
    try:
        rec.read_record_file(f)
    except ValueError:  # damaged by something other than us: run it again
        return False
    return True


def _store(outcome: ex.Outcome, out: Path) -> None:
    assert outcome.row is not None
    row = dict(outcome.row)
    if outcome.policies is not None:
        pfile = out / "policies" / f"{outcome.key}.json"
        fp = FleetPolicies.from_dict(outcome.policies)
        rec.write_atomic(pfile, lambda tmp: fp.save(tmp))
        row["policies_file"] = f"policies/{outcome.key}.json"
    rec.write_record(out / "trials" / f"{outcome.key}.parquet", row)


def _write_manifest(spec: SweepSpec, out: Path, argv: Sequence[str] | None, n_trials: int) -> None:
    data = {
        "phase": spec.phase,
        "grid": {k: list(v) for k, v in spec.grid},
        "runs": spec.runs,
        "base_seed": spec.base.seed,
        "seed_rule": "seed = base_seed + run",
        "save_policies": spec.save_policies,
        "policies_from": dict(spec.policies_from) if spec.policies_from else None,
        "match": list(spec.match),
        "base": spec.base.to_dict(),
        "argv": list(argv) if argv is not None else None,
        "n_trials": n_trials,
    }
    if spec.fc_spacing_m is not None:
        data["fc_spacing_m"] = spec.fc_spacing_m
    path = out / f"sweep-{spec.phase}.json"
    text = json.dumps(data, indent=1, default=str)
    rec.write_atomic(path, lambda tmp: tmp.write_text(text))


def run_sweep(
    spec: SweepSpec,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    argv: Sequence[str] | None = None,
) -> SweepResult:
    """Run the trials of ``spec`` not yet under ``out``; write each as soon as it finishes.

    ``workers`` local processes (default: all CPUs; 1 runs in this process), or the Dask
    scheduler at ``scheduler``. Interrupting loses only the trials that were running.
    """
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    trials = plan(spec, out)
    _write_manifest(spec, out, argv, len(trials))
    return run_trials(
        trials, out, workers=workers, scheduler=scheduler, progress=progress, label=spec.phase
    )


def run_trials(
    trials: Sequence[Trial],
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    label: str = "sweep",
) -> SweepResult:
    """Run the planned ``trials`` (e.g. of several :func:`plan` calls) not yet under ``out``,
    in the order given, as :func:`run_sweep` does; no manifest is written."""
    if workers is not None and workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = [t.key for t in trials]
    if len(set(keys)) != len(keys):
        raise ConfigError("run_trials got the same trial twice")
    todo = [t for t in trials if not _is_done(t, out)]
    n_workers = workers or os.cpu_count() or 1
    bar = ex.Progress(len(trials), len(trials) - len(todo), enabled=progress, label=label)
    failed: list[tuple[str, str]] = []
    source = (
        ex.run_dask(todo, scheduler)
        if scheduler is not None
        else ex.run_local(todo, min(n_workers, len(todo)))
    )
    try:
        with contextlib.closing(source) as outcomes:
            for outcome in outcomes:
                if outcome.row is None:
                    failed.append((outcome.key, outcome.error or "unknown error"))
                else:
                    _store(outcome, out)
                bar.advance(outcome.row is not None)
    finally:
        bar.close()
    return SweepResult(len(trials), len(trials) - len(todo), len(todo), tuple(failed))
