"""Sweep records: one flat Parquet row per trial, written atomically, read back as one table.

Layout of a sweep directory::

    OUT/trials/<trial_key>.parquet     one row (schema :func:`record_schema`)
    OUT/policies/<trial_key>.json      learned fleet policies at the end (``--save-policies``)
    OUT/sweep-<phase>.json             what the last ``fleet sweep`` of that phase asked for

A record file only appears once complete (written to a temporary name, flushed to disk,
then renamed), and a trial's policy file is written before its record, so a record on
disk means that trial is finished. That is what makes a sweep resumable.

Several fulfilment centres (``SimConfig.fcs``): the ``fcs`` column holds the positions
flattened, ``[east_0, north_0, east_1, north_1, ...]``, ``n_fcs`` their number, and the
``fc_*`` columns one value per FC, in that order (null for one FC, whose record is the
paper's). Files written before these columns existed read back with ``n_fcs = 1`` and
null ``fc_*``: the new columns changed no old record's meaning, so ``SCHEMA_VERSION`` (and
with it every trial key) is unchanged.
"""

from __future__ import annotations

import os
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import energy
from fleet_controller.core.config import SimConfig

__all__ = [
    "NONDETERMINISTIC_COLUMNS",
    "SCHEMA_VERSION",
    "fc_positions",
    "load_records",
    "record_schema",
    "write_atomic",
    "write_record",
]

#: Bumped when the meaning of a record changes; part of every trial key.
SCHEMA_VERSION = 1

#: Columns that depend on the machine, not on the trial (left out of equality checks).
NONDETERMINISTIC_COLUMNS = ("wall_s", "cpu_s")

_F64_LIST = pa.list_(pa.float64())


def _arrow_type(hint: Any) -> pa.DataType:
    if hint is int:
        return pa.int64()
    if hint is float:
        return pa.float64()
    if hint is str or hint == (str | None):
        return pa.string()
    if typing.get_origin(hint) is tuple or (
        typing.get_origin(hint) in (typing.Union, type(int | None))
        and any(typing.get_origin(a) is tuple for a in typing.get_args(hint))
    ):
        return _F64_LIST
    raise TypeError(f"no Parquet column type for {hint!r}")  # pragma: no cover - new field


def config_columns() -> list[tuple[str, pa.DataType]]:
    """Columns for every :class:`SimConfig` field (``energy`` flattened to ``energy_*``,
    ``fcs`` to a flat list of coordinates), then ``n_fcs``."""
    cols: list[tuple[str, pa.DataType]] = []
    for name, hint in typing.get_type_hints(SimConfig).items():
        if hint is energy.EnergyParams:
            for ename, ehint in typing.get_type_hints(energy.EnergyParams).items():
                cols.append((f"energy_{ename}", _arrow_type(ehint)))
        else:
            cols.append((name, _arrow_type(hint)))
    cols.append(("n_fcs", pa.int64()))
    return cols


_METRIC_COLUMNS: list[tuple[str, pa.DataType]] = [
    ("orders", pa.int64()),
    ("delivered", pa.int64()),
    ("aborted", pa.int64()),
    ("lost", pa.int64()),
    ("pending", pa.int64()),
    ("delivery_time_median_min", pa.float64()),
    ("delivery_time_mean_min", pa.float64()),
    ("sim_hours", pa.float64()),
    ("backlog_age_h_by_week", _F64_LIST),
    ("decision_accuracy_by_week", _F64_LIST),
    ("uav_delivered", pa.list_(pa.int64())),
    ("uav_aborted", pa.list_(pa.int64())),
    ("uav_state", pa.list_(pa.string())),
    # one value per FC with several FCs (null with one): see the module docstring
    ("fc_placed", pa.list_(pa.int64())),
    ("fc_orders", pa.list_(pa.int64())),
    ("fc_delivered", pa.list_(pa.int64())),
    ("fc_aborted", pa.list_(pa.int64())),
    ("fc_pending", pa.list_(pa.int64())),
    ("fc_delivery_time_median_min", _F64_LIST),
]

#: ``fc_*`` column -> key of a per-FC record (``metrics["fcs"]``).
_FC_COLUMNS = {
    "fc_placed": "placed_here",
    "fc_orders": "orders",
    "fc_delivered": "delivered",
    "fc_aborted": "aborted",
    "fc_pending": "pending",
    "fc_delivery_time_median_min": "delivery_time_median_min",
}


def record_schema() -> pa.Schema:
    """The schema of a trial record: identity, config fields, metrics, bookkeeping."""
    head = [
        ("trial_key", pa.string()),
        ("phase", pa.string()),
        ("run", pa.int64()),
    ]
    tail = [
        ("policies_sha256", pa.string()),
        ("policies_file", pa.string()),
        ("schema_version", pa.int64()),
        ("wall_s", pa.float64()),
        ("cpu_s", pa.float64()),
    ]
    return pa.schema([pa.field(n, t) for n, t in head + config_columns() + _METRIC_COLUMNS + tail])


def flatten_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """A config dict (as in ``metrics["config"]``) with ``energy`` spread into columns,
    ``fcs`` flattened to ``[e0, n0, e1, n1, ...]`` and ``n_fcs`` added."""
    out = {k: v for k, v in config.items() if k != "energy"}
    e = config["energy"]
    if not isinstance(e, Mapping):  # an EnergyParams object
        e = {name: getattr(e, name) for name in typing.get_type_hints(energy.EnergyParams)}
    for k, v in e.items():
        out[f"energy_{k}"] = v
    fcs = config.get("fcs")
    out["fcs"] = None if fcs is None else [float(x) for p in fcs for x in p]
    out["n_fcs"] = 1 if fcs is None else len(fcs)
    return out


def fc_positions(row: Mapping[str, Any]) -> list[tuple[float, float]] | None:
    """A record's FC positions ``[(east_m, north_m), ...]`` (``None``: the paper's one FC)."""
    flat = row.get("fcs")
    if flat is None:
        return None
    return [(float(flat[i]), float(flat[i + 1])) for i in range(0, len(flat), 2)]


def metric_columns(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """The metric columns of one trial from :func:`fleet_controller.sim.run_trial`'s dict."""
    row = {
        name: metrics.get(name)
        for name, _ in _METRIC_COLUMNS
        if not name.startswith(("uav_", "fc_"))
    }
    uavs = metrics.get("uavs") or []
    row["uav_delivered"] = [int(u["delivered"]) for u in uavs]
    row["uav_aborted"] = [int(u["aborted"]) for u in uavs]
    row["uav_state"] = [str(u["state"]) for u in uavs]
    per_fc = metrics.get("fcs")
    for col, key in _FC_COLUMNS.items():
        row[col] = None if per_fc is None else [f.get(key) for f in per_fc]
    return row


def write_atomic(path: Path, write: typing.Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` then flush ``tmp`` to disk and rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_record(path: Path, row: Mapping[str, Any]) -> None:
    """Write one trial's row as a Parquet file, atomically."""
    table = pa.Table.from_pylist([dict(row)], schema=record_schema())
    write_atomic(path, lambda tmp: pq.write_table(table, tmp))


def read_record_file(path: Path) -> pa.Table:
    """One record file (errors name the file)."""
    try:
        return pq.read_table(path, schema=record_schema())
    except (OSError, pa.ArrowException) as exc:
        raise ValueError(f"unreadable sweep record {str(path)!r}: {exc}") from exc


def record_files(out: str | Path) -> list[Path]:
    """The finished record files under a sweep directory, by name."""
    return sorted((Path(out) / "trials").glob("*.parquet"))


def load_records(out: str | Path, *, phases: Iterable[str] | None = None) -> pa.Table:
    """Every finished trial under ``out`` as one table, sorted by phase and trial key."""
    files = record_files(out)
    if not files:
        return record_schema().empty_table()
    table = pa.concat_tables([read_record_file(f) for f in files])
    # files from before the n_fcs column read it as null: they are one-FC trials
    i = table.schema.get_field_index("n_fcs")
    table = table.set_column(i, "n_fcs", pc.fill_null(table["n_fcs"], 1))
    if phases is not None:
        wanted = pa.array(list(phases), type=pa.string())
        table = table.filter(pc.is_in(table["phase"], value_set=wanted))
    return table.sort_by([("phase", "ascending"), ("trial_key", "ascending")])
