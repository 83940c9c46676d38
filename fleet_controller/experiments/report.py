"""``fleet report DIR``: the paper's figures and a summary table from sweep records.

Reads every record under ``DIR`` (written by ``fleet sweep``) and draws, for the conditions
present, as PNG and SVG:

========================================= ===================================================
file                                      paper
========================================= ===================================================
``fig3a_winner_rules_delivered_vs_time``  Fig. 3a: delivered vs delivery time, 2D box plots
``fig3b_winner_rules_aborted``            Fig. 3b: % aborted attempts
``fig3c_winner_rules_backlog``            Fig. 3c: cumulative backlog age by arrival week
``fig4a_decision_accuracy``               Fig. 4a: accuracy over weeks with 95% CI bands
``fig4b_soh_of_winner``                   Fig. 4b: SoH of the least-confident winner
``fig5a_learning_vs_threshold_...``       Fig. 5a-c: least confident vs the best threshold
``fig5d_reservations_backlog``            Fig. 5d: backlog with and without reservations
``figS_thresholds_delivered``             (extra) median deliveries of every threshold
========================================= ===================================================

and ``summary.md``: the medians per condition side by side with the numbers the paper
quotes (blank where it quotes none). Figures whose conditions are missing are skipped and
listed in the summary.

When the records include trials with several fulfilment centres (``fleet sweep --fcs``),
the paper's figures and tables use only the one-FC trials, and two more figures (of the
main phase) and a section of ``summary.md`` cover the FC counts:

========================================= ===================================================
``figR1_fcs_delivered_and_time``          delivered share and median delivery time against
                                          the number of FCs (mean, 95% CI over runs)
``figR2_fcs_load_per_fc``                 each FC's orders over its trial's mean per FC, and
                                          each FC's delivered share, a box per FC count
========================================= ===================================================
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet_controller.core.errors import ConfigError
from fleet_controller.experiments import figures as fg
from fleet_controller.experiments.records import load_records

__all__ = ["PAPER_QUOTES", "Report", "build_report", "region_series"]

WINNER_RULES = ("least-confident", "most-confident", "random")

#: What the paper's text quotes: (strategy, tau) -> {column: quoted text}.
PAPER_QUOTES: dict[tuple[str, float], dict[str, str]] = {
    ("least-confident", 20.0): {"delivered": "≈ 3600", "time": "≈ 17"},
    ("threshold-80", 20.0): {"delivered": "≈ 2800", "time": "> 6500"},
    ("least-confident", 15.0): {"accuracy": "≈ 97"},
    ("most-confident", 15.0): {"accuracy": "< 85"},
}

Row = dict[str, Any]


@dataclass(slots=True)
class Report:
    """What ``build_report`` wrote."""

    out: Path
    figures: list[Path] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    summary: Path | None = None


def _groups(rows: Sequence[Row], phase: str) -> dict[tuple[str, float], list[Row]]:
    g: dict[tuple[str, float], list[Row]] = defaultdict(list)
    for r in rows:
        if r["phase"] == phase:
            g[(r["strategy"], float(r["tau_min"]))].append(r)
    return dict(g)


def _median(values: Sequence[float | None]) -> float | None:
    v = [x for x in values if x is not None and not math.isnan(x)]
    return statistics.median(v) if v else None


def _thresholds(groups: Mapping[tuple[str, float], Sequence[Row]]) -> list[str]:
    names = {s for s, _ in groups if s.startswith("threshold-")}
    return sorted(names, key=lambda s: float(s.split("-", 1)[1]))


def best_threshold(groups: Mapping[tuple[str, float], Sequence[Row]]) -> str | None:
    """The threshold strategy with the most deliveries (sum over tau of the medians)."""

    def score(s: str) -> float:
        return sum(
            _median([r["delivered"] for r in rows]) or 0.0
            for (name, _), rows in groups.items()
            if name == s
        )

    names = _thresholds(groups)
    return max(names, key=score) if names else None


def _accuracy(rows: Sequence[Row]) -> np.ndarray | None:
    acc = [r["decision_accuracy_by_week"] for r in rows if r["decision_accuracy_by_week"]]
    if not acc or len({len(a) for a in acc}) != 1:
        return None
    return np.array(acc, dtype=float)


def _final_accuracy_pct(rows: Sequence[Row]) -> float | None:
    a = _accuracy(rows)
    return None if a is None else float(a[:, -1].mean() * 100.0)


class _Builder:
    def __init__(self, sweep_dir: Path, out: Path, formats: Sequence[str]) -> None:
        self.sweep_dir, self.formats = sweep_dir, tuple(formats)
        self.report = Report(out)

    def emit(self, name: str, fig: Any) -> None:
        self.report.figures += fg.save(fig, self.report.out, name, self.formats)

    def comparison(
        self, names: Sequence[str], groups: Any, strategies: Sequence[str], what: str
    ) -> None:
        """Panels a-c of Fig. 3 or 5, named ``names``, for the strategies present."""
        present = [s for s in strategies if any(k[0] == s for k in groups)]
        if not present:
            self.report.skipped.append(f"{names[0]}: no records of {', '.join(strategies)}")
            return
        self.emit(names[0], fg.delivered_vs_time_figure(groups, present, f"{what}: delivered"))
        self.emit(names[1], fg.aborted_figure(groups, present, f"{what}: aborted attempts"))
        self.emit(names[2], fg.backlog_figure(groups, present, f"{what}: backlog"))


def build_report(
    sweep_dir: str | Path,
    out: str | Path | None = None,
    *,
    formats: Sequence[str] = ("png", "svg"),
    main_phase: str = "main",
    forecast_phase: str = "forecast",
    accuracy_tau: float = 15.0,
    heatmap_tau: float | None = None,
) -> Report:
    """Draw the figures and write ``summary.md`` for the records under ``sweep_dir``."""
    sweep_dir = Path(sweep_dir)
    if not sweep_dir.is_dir():
        raise ConfigError(f"sweep directory not found: {str(sweep_dir)!r}")
    for f in formats:
        if f not in ("png", "svg", "pdf"):
            raise ConfigError(f"unsupported figure format {f!r}; use png, svg or pdf")
    rows: list[Row] = load_records(sweep_dir).to_pylist()
    if not rows:
        raise ConfigError(f"no sweep records under {str(sweep_dir)!r} (run fleet sweep first)")
    out_dir = Path(out) if out is not None else sweep_dir / "report"
    out_dir.mkdir(parents=True, exist_ok=True)
    b = _Builder(sweep_dir, out_dir, formats)
    all_rows, rows = rows, _one_fc(rows)  # the paper's figures: its one FC
    main = _groups(rows, main_phase)

    fig3 = (
        "fig3a_winner_rules_delivered_vs_time",
        "fig3b_winner_rules_aborted",
        "fig3c_winner_rules_backlog",
    )
    b.comparison(fig3, main, WINNER_RULES, "Winner selection rules")

    series = {
        s: a for s in WINNER_RULES if (a := _accuracy(main.get((s, accuracy_tau), []))) is not None
    }
    if series:
        b.emit("fig4a_decision_accuracy", fg.accuracy_figure(series, accuracy_tau))
    else:
        b.report.skipped.append(
            f"fig4a: no accuracy records of the winner rules at τ={accuracy_tau:g}"
        )

    _heatmap(b, main, heatmap_tau if heatmap_tau is not None else accuracy_tau)

    best = best_threshold(main)
    if best is not None:
        fig5 = (
            "fig5a_learning_vs_threshold_delivered_vs_time",
            "fig5b_learning_vs_threshold_aborted",
            "fig5c_learning_vs_threshold_backlog",
        )
        b.comparison(fig5, main, ("least-confident", best), f"Least confident vs {best}")
        b.emit("figS_thresholds_delivered", _thresholds_figure(main))
    else:
        b.report.skipped.append("fig5a-c: no threshold-N records")

    fc = _groups(rows, forecast_phase)
    pair = ("least-confident", "reservation")
    if all(any(k[0] == s for k in fc) for s in pair):
        b.emit(
            "fig5d_reservations_backlog",
            fg.backlog_figure(
                fc,
                pair,
                "After 8 weeks of training: without (least confident) and with reservations",
            ),
        )
    else:
        b.report.skipped.append(
            f"fig5d: phase {forecast_phase!r} needs least-confident and reservation records"
        )
    if _has_regions(all_rows):
        _regions(b, [r for r in all_rows if r["phase"] == main_phase], main_phase)
    b.report.summary = out_dir / "summary.md"
    b.report.summary.write_text(
        summary_markdown(all_rows, main_phase, forecast_phase, accuracy_tau, b.report)
    )
    return b.report


def _heatmap(b: _Builder, main: Mapping[tuple[str, float], Sequence[Row]], tau: float) -> None:
    rows = [r for r in main.get(("least-confident", tau), []) if r["policies_file"]]
    if not rows:
        taus = sorted(
            t
            for (s, t), rs in main.items()
            if s == "least-confident" and any(r["policies_file"] for r in rs)
        )
        if not taus:
            b.report.skipped.append(
                "fig4b: no least-confident trial saved its policies (fleet sweep --save-policies)"
            )
            return
        tau = taus[0]
        rows = [r for r in main[("least-confident", tau)] if r["policies_file"]]
    grid = fg.soh_of_winner([b.sweep_dir / r["policies_file"] for r in rows])
    b.emit("fig4b_soh_of_winner", fg.soh_heatmap_figure(grid, len(rows), tau))


def _thresholds_figure(main: Mapping[tuple[str, float], Sequence[Row]]) -> Any:
    fig = fg.Figure(figsize=(5.5, 3.5))
    ax = fig.add_subplot()
    names = _thresholds(main)
    taus = sorted({t for s, t in main if s in names})
    xs = [float(n.split("-", 1)[1]) for n in names]
    for tau in taus:
        ys = [_median([r["delivered"] for r in main.get((n, tau), [])]) for n in names]
        pts = [(x, y) for x, y in zip(xs, ys, strict=True) if y is not None]
        ax.plot(*zip(*pts, strict=True), marker="o", label=f"τ={tau:g}")
        lc = _median([r["delivered"] for r in main.get(("least-confident", tau), [])])
        if lc is not None:
            ax.axhline(lc, color=ax.lines[-1].get_color(), ls=":", lw=0.8)
    ax.set_xlabel("SoC threshold (%)")
    ax.set_ylabel("median delivered parcels")
    ax.set_title("Threshold strategies (dotted: least confident)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig


# -- summary -----------------------------------------------------------------------------


def _fmt(v: float | None, nd: int = 0) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:,.{nd}f}"


def _condition_key(item: tuple[tuple[str, float], Any]) -> tuple[Any, ...]:
    (s, tau), _ = item
    order = {n: i for i, n in enumerate((*WINNER_RULES, "reservation", "oracle"))}
    thr = float(s.split("-", 1)[1]) if s.startswith("threshold-") else 0.0
    return (order.get(s, len(order)), thr, tau)


def summary_markdown(
    rows: Sequence[Row], main_phase: str, forecast_phase: str, accuracy_tau: float, report: Report
) -> str:
    """``summary.md``: paper vs this sweep, then the medians of every condition (and, with
    several FCs, a table per FC count)."""
    lines = ["# Reproduction summary", ""]
    phases = sorted({r["phase"] for r in rows})
    counts = ", ".join(f"{p}: {sum(r['phase'] == p for r in rows)}" for p in phases)
    lines += [f"Records: {len(rows)} trials ({counts}).", ""]
    all_rows, rows = rows, _one_fc(rows)
    if len(rows) < len(all_rows):
        lines += [
            f"{len(all_rows) - len(rows)} trials have several fulfilment centres: the paper's "
            f"tables and figures use the {len(rows)} one-FC trials; see *Several fulfilment "
            "centres* below for the others.",
            "",
        ]
    phases = sorted({r["phase"] for r in rows})
    main = _groups(rows, main_phase)
    if rows:
        lines += _paper_table(main, accuracy_tau)
    for phase in phases:
        groups = _groups(rows, phase)
        lines += [f"## Medians per condition, phase `{phase}`", ""]
        lines += [
            "Medians over runs. *Delivery time* is the median over runs of each run's median "
            "delivery time; *accuracy* is the mean over runs of the fleet's decision accuracy "
            "in the last week, as in Fig. 4a. Paper columns hold only what the text quotes.",
            "",
            "| strategy | τ (min) | runs | weeks | delivered | paper | delivery time (min) "
            "| paper | aborted % | backlog age (h) | pending | accuracy (%) | paper |",
            "|---|---:|---:|---:|---:|---|---:|---|---:|---:|---:|---:|---|",
        ]
        for (s, tau), rs in sorted(groups.items(), key=_condition_key):
            q = PAPER_QUOTES.get((s, tau), {}) if phase == main_phase else {}
            weeks = sorted({r["weeks"] for r in rs})
            lines.append(
                f"| {s} | {tau:g} | {len(rs)} | {'/'.join(f'{w:g}' for w in weeks)} "
                f"| {_fmt(_median([r['delivered'] for r in rs]))} | {q.get('delivered', '')} "
                f"| {_fmt(_median([r['delivery_time_median_min'] for r in rs]), 1)} "
                f"| {q.get('time', '')} "
                f"| {_fmt(_median([fg.aborted_pct(r) for r in rs]), 1)} "
                f"| {_fmt(_median([sum(r['backlog_age_h_by_week']) for r in rs]))} "
                f"| {_fmt(_median([r['pending'] for r in rs]))} "
                f"| {_fmt(_final_accuracy_pct(rs), 1)} | {q.get('accuracy', '')} |"
            )
        lines.append("")
    if _has_regions(all_rows):
        lines += _regions_markdown([r for r in all_rows if r["phase"] == main_phase], main_phase)
    lines += ["## Figures", ""]
    lines += [f"- `{p.name}`" for p in report.figures if p.suffix == ".png"]
    if report.skipped:
        lines += ["", "Skipped:", ""] + [f"- {s}" for s in report.skipped]
    return "\n".join(lines) + "\n"


def _paper_table(main: Mapping[tuple[str, float], Sequence[Row]], acc_tau: float) -> list[str]:
    """The numbers the paper's text quotes, next to this sweep's."""

    def med(s: str, tau: float, key: str) -> float | None:
        return _median([r[key] for r in main.get((s, tau), [])])

    def orders_per_week(tau: float) -> float | None:
        rs = [r for (s, t), v in main.items() if t == tau for r in v]
        return _median([r["orders"] / r["weeks"] for r in rs])

    best = best_threshold(main)
    taus = sorted({t for _, t in main})
    lc_best = [
        t
        for t in taus
        if all(
            (med("least-confident", t, "delivered") or -1) >= (med(o, t, "delivered") or 0)
            for o in WINNER_RULES[1:]
        )
        and main.get(("least-confident", t))
    ]
    rows = [
        ("delivered parcels", "least confident, τ=20", "≈ 3600",
         _fmt(med("least-confident", 20.0, "delivered"))),
        ("median delivery time (min)", "least confident, τ=20", "≈ 17",
         _fmt(med("least-confident", 20.0, "delivery_time_median_min"), 1)),
        ("delivered parcels", "threshold-80, τ=20", "≈ 2800",
         _fmt(med("threshold-80", 20.0, "delivered"))),
        ("median delivery time (min)", "threshold-80, τ=20", "> 6500",
         _fmt(med("threshold-80", 20.0, "delivery_time_median_min"), 1)),
        ("decision accuracy after the last week (%)", f"least confident, τ={acc_tau:g}",
         "≈ 97" if acc_tau == 15.0 else "",
         _fmt(_final_accuracy_pct(main.get(("least-confident", acc_tau), [])), 1)),
        ("decision accuracy after the last week (%)", f"most confident, τ={acc_tau:g}",
         "< 85" if acc_tau == 15.0 else "",
         _fmt(_final_accuracy_pct(main.get(("most-confident", acc_tau), [])), 1)),
        ("decision accuracy after the last week (%)", f"random, τ={acc_tau:g}", "",
         _fmt(_final_accuracy_pct(main.get(("random", acc_tau), [])), 1)),
        ("orders per week", "τ=15", "672 (expected)", _fmt(orders_per_week(15.0))),
        ("orders per week", "τ=40", "252 (expected)", _fmt(orders_per_week(40.0))),
        ("best SoC threshold (most deliveries)", "threshold-50 … 100", "80 %",
         best.split("-", 1)[1] + " %" if best else ""),
        ("least confident delivers most of the three rules", "every τ", "yes",
         f"at {len(lc_best)} of {len(taus)} τ"
         + (f" ({', '.join(f'{t:g}' for t in lc_best)})" if lc_best else "")),
    ]  # fmt: skip
    out = [
        "## The paper's quoted numbers and this sweep",
        "",
        "Paper: the numbers its text states (Sec. 5.1-5.3); this sweep: medians over runs "
        "(accuracy: mean over runs). A blank paper cell: the paper quotes no number.",
        "",
        *_caveat(main),
        "| quantity | condition | paper | this sweep |",
        "|---|---|---|---|",
    ]
    out += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return [*out, ""]


def _caveat(main: Mapping[tuple[str, float], Sequence[Row]]) -> list[str]:
    """A warning when the sweep's set-up is not the paper's (8 weeks, 25 UAVs, 20 runs)."""
    rows = [r for v in main.values() for r in v]
    weeks = sorted({r["weeks"] for r in rows})
    uavs = sorted({r["uavs"] for r in rows})
    runs = max((len(v) for v in main.values()), default=0)
    if weeks == [8.0] and uavs == [25] and runs >= 20:
        return []
    return [
        f"**Not the paper's set-up** (weeks {'/'.join(f'{w:g}' for w in weeks)}, "
        f"UAVs {'/'.join(map(str, uavs))}, up to {runs} runs per condition; the paper: "
        "8 weeks, 25 UAVs, 20 runs): compare shapes, not numbers.",
        "",
    ]


# -- several fulfilment centres ----------------------------------------------------------

#: What tells two conditions apart besides their number of FCs and routing.
_REGION_FIELDS = ("strategy", "tau_min", "uavs", "weeks", "xi", "preset")
_REGION_NAMES = ("", "τ=", "UAVs/FC=", "weeks=", "ξ=", "preset ")

Series = list[tuple[str, dict[int, list[Row]]]]


def _n_fcs(row: Row) -> int:
    return int(row.get("n_fcs") or 1)


def _one_fc(rows: Sequence[Row]) -> list[Row]:
    return [r for r in rows if _n_fcs(r) == 1]


def _has_regions(rows: Sequence[Row]) -> bool:
    return any(_n_fcs(r) > 1 for r in rows)


def _per_fc_key(r: Row) -> tuple[Any, ...]:
    return tuple(r[f] for f in _REGION_FIELDS)


def _total_key(r: Row) -> tuple[Any, ...]:
    n = _n_fcs(r)
    rate = round(n * 60.0 / float(r["tau_min"]), 6)  # orders per hour in the whole area
    return (r["strategy"], r["weeks"], r["xi"], r["preset"], n * int(r["uavs"]), rate)


def _join(rows: Sequence[Row], key: Any) -> dict[tuple[str, Any], dict[int, list[Row]]]:
    """Series ``(routing, key) -> {n_fcs: runs}``; a one-FC trial (whose routing means
    nothing) joins every routing's series of its key."""
    out: dict[tuple[str, Any], dict[int, list[Row]]] = {}
    for r in rows:
        if _n_fcs(r) > 1:
            out.setdefault((str(r["routing"]), key(r)), {}).setdefault(_n_fcs(r), []).append(r)
    for r in rows:
        if _n_fcs(r) == 1:
            for (_, k), points in out.items():
                if k == key(r):
                    points.setdefault(1, []).append(r)
    return dict(sorted(out.items(), key=lambda kv: (kv[0][0], repr(kv[0][1]))))


def region_series(rows: Sequence[Row]) -> tuple[Series, str]:
    """The lines of ``figR1``: trials that differ only in their number of FCs (and so have
    the same UAVs and τ per FC), one line per routing and condition; or, when that gives
    longer lines (e.g. a fixed total fleet split over more FCs, ``uavs`` and ``tau_min``
    scaled with it), trials with the same total fleet (FCs x UAVs) and total order rate.
    Returns the lines and which of the two they are (``"per FC"`` or ``"in all"``)."""
    how, series = "per FC", _join(rows, _per_fc_key)
    total = _join(rows, _total_key)

    def longest(s: Mapping[Any, Mapping[int, Any]]) -> int:
        return max((len(p) for p in s.values()), default=0)

    if longest(total) > longest(series):
        how, series = "in all", total
    routings = {routing for routing, _ in series}
    keys = [k for _, k in series]
    varying = [i for i in range(len(keys[0]) if keys else 0) if len({k[i] for k in keys}) > 1]
    out: Series = []
    for (routing, k), points in series.items():
        parts = [routing] if len(routings) > 1 or not varying else []
        if how == "per FC":
            parts += [f"{_REGION_NAMES[i]}{_num(k[i])}" for i in varying]
        else:
            parts += [f"{k[4]} UAVs in all"]
            parts += [f"{_num(k[5])} orders/h"] if 5 in varying else []
            names = ("", "weeks=", "ξ=", "preset ")
            parts += [f"{names[i]}{_num(k[i])}" for i in varying if i < 4]
        out.append((", ".join(parts), points))
    return out, how


def _num(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _by_routing(rows: Sequence[Row]) -> dict[str, dict[int, list[Row]]]:
    """``routing -> {n_fcs: runs}`` over every condition (one-FC trials in every routing)."""
    routings = sorted({str(r["routing"]) for r in rows if _n_fcs(r) > 1})
    out: dict[str, dict[int, list[Row]]] = {x: {} for x in routings}
    for r in rows:
        for x in routings if _n_fcs(r) == 1 else [str(r["routing"])]:
            out[x].setdefault(_n_fcs(r), []).append(r)
    return out


def _regions(b: _Builder, rows: Sequence[Row], phase: str) -> None:
    """``figR1`` and ``figR2`` from the trials of ``phase`` (several FC counts)."""
    if not _has_regions(rows):
        b.report.skipped.append(f"figR1-2: no trial of phase {phase!r} has several FCs")
        return
    series, how = region_series(rows)
    title = "UAVs and τ per FC fixed" if how == "per FC" else "total fleet and order rate fixed"
    b.emit("figR1_fcs_delivered_and_time", fg.fcs_figure(series, f"Fulfilment centres, {title}"))
    b.emit(
        "figR2_fcs_load_per_fc",
        fg.load_per_fc_figure(_by_routing(rows), "Load per fulfilment centre"),
    )


def _span(values: Sequence[float], nd: int = 0) -> str:
    v = [x for x in values if not math.isnan(x)]
    if not v:
        return ""
    lo, hi = _fmt(min(v), nd), _fmt(max(v), nd)
    return lo if lo == hi else f"{lo}–{hi}"


def _regions_markdown(rows: Sequence[Row], phase: str) -> list[str]:
    """The section of ``summary.md`` on several FCs: a table per FC count."""
    lines = [
        f"## Several fulfilment centres, phase `{phase}`",
        "",
        "Each FC has its own UAVs and its own orders (one every τ on average), on a square "
        "grid; the area gets as many orders as FCs times one FC's. *Delivered* is the share "
        "of the area's orders delivered by the end, mean over runs ± the 95% t-interval; "
        "*delivery time* the median over runs of each run's median; *orders per FC* and "
        "*delivered per FC* the range over every FC of every run. With one FC routing "
        "means nothing (—).",
        "",
    ]
    if not rows:
        return [*lines, f"No trials of phase `{phase}`.", ""]
    for n in sorted({_n_fcs(r) for r in rows}):
        groups: dict[tuple[Any, ...], list[Row]] = defaultdict(list)
        for r in rows:
            if _n_fcs(r) == n:
                routing = "—" if n == 1 else str(r["routing"])
                groups[(routing, *_per_fc_key(r))].append(r)
        lines += [
            f"### {n} FC{'s' if n > 1 else ''}",
            "",
            "| routing | strategy | UAVs/FC | UAVs | τ per FC (min) | weeks | runs | orders "
            "| delivered % | delivery time (min) | aborted % | orders per FC "
            "| delivered % per FC |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for (routing, s, tau, uavs, weeks, _, _), rs in sorted(groups.items(), key=repr):
            share = np.array([fg.delivered_share_pct(r) for r in rs], dtype=float)
            share = share[~np.isnan(share)]
            delivered = ""
            if share.size:
                mean, half = fg.mean_ci95(share[:, None])
                delivered = f"{mean[0]:.1f} ± {half[0]:.1f}"
            per_fc_orders = [o for r in rs for o in fg.per_fc_values(r, "fc_orders", "orders")]
            per_fc_share = [x for r in rs for x in fg.fc_delivered_shares_pct(r)]
            lines.append(
                f"| {routing} | {s} | {uavs} | {n * uavs} | {tau:g} | {weeks:g} | {len(rs)} "
                f"| {_fmt(_median([r['orders'] for r in rs]))} | {delivered} "
                f"| {_fmt(_median([r['delivery_time_median_min'] for r in rs]), 1)} "
                f"| {_fmt(_median([fg.aborted_pct(r) for r in rs]), 1)} "
                f"| {_span(per_fc_orders)} | {_span(per_fc_share, 1)} |"
            )
        lines.append("")
    return lines
