"""The paper's figures drawn from sweep records (matplotlib, no pyplot: Agg canvases only)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FuncFormatter, NullFormatter, NullLocator

from fleet_controller.core.policy import LinearSvmPolicy
from fleet_controller.sim.artefacts import FleetPolicies

__all__ = [
    "COLORS",
    "aborted_figure",
    "aborted_pct",
    "accuracy_figure",
    "backlog_figure",
    "delivered_share_pct",
    "delivered_vs_time_figure",
    "fc_delivered_shares_pct",
    "fc_loads",
    "fcs_figure",
    "load_per_fc_figure",
    "mean_ci95",
    "per_fc_values",
    "save",
    "soh_heatmap_figure",
    "soh_of_winner",
]

Row = Mapping[str, Any]

#: The paper's colours: least confident green, most confident pink, random orange.
COLORS = {
    "least-confident": "#2ca02c",
    "most-confident": "#e377c2",
    "random": "#ff7f0e",
    "reservation": "#9467bd",
    "oracle": "#7f7f7f",
}
_THRESHOLD_COLOR = "#1f77b4"

#: Sec. 5.2: the task grid of the SoH-of-winner analysis.
HEATMAP_SOC = tuple(range(10, 101, 10))
HEATMAP_D = np.arange(1000.0, 5000.0 + 1e-9, 50.0)
HEATMAP_M = np.round(np.arange(0.5, 5.0 + 1e-9, 0.1), 10)

# two-sided 95% Student t quantiles, df = 1..30 (normal beyond)
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def color(strategy: str) -> str:
    """Plot colour of a strategy (every threshold-N in blue)."""
    return COLORS.get(strategy, _THRESHOLD_COLOR)


def aborted_pct(row: Row) -> float:
    """Aborted attempts as % of all attempts (delivered + aborted + lost)."""
    attempts = row["delivered"] + row["aborted"] + row["lost"]
    return 100.0 * row["aborted"] / attempts if attempts else math.nan


def mean_ci95(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over axis 0 and the half-width of its 95% t confidence interval."""
    n = values.shape[0]
    mean = values.mean(axis=0)
    if n < 2:
        return mean, np.zeros_like(mean)
    t = _T975[n - 2] if n - 1 <= len(_T975) else 1.96
    return mean, t * values.std(axis=0, ddof=1) / math.sqrt(n)


def save(fig: Figure, out: Path, name: str, formats: Sequence[str]) -> list[Path]:
    """Write ``fig`` as ``out/name.<fmt>`` for each format (SVGs byte-reproducible)."""
    paths = []
    with matplotlib.rc_context({"svg.hashsalt": "ready-bid-go", "svg.fonttype": "none"}):
        for fmt in formats:
            p = out / f"{name}.{fmt}"
            meta = {"Date": None} if fmt == "svg" else {"Software": None}
            fig.savefig(p, format=fmt, dpi=150, bbox_inches="tight", metadata=meta)
            paths.append(p)
    return paths


def _box2d(ax: Any, xs: np.ndarray, ys: np.ndarray, c: str, text: str) -> None:
    """A 2D box plot: the IQR box in x and y, median cross, 1.5-IQR whiskers, outliers."""

    def stats(v: np.ndarray) -> tuple[float, float, float, float, float, np.ndarray]:
        q1, med, q3 = np.percentile(v, [25, 50, 75])
        iqr = q3 - q1
        inside = v[(v >= q1 - 1.5 * iqr) & (v <= q3 + 1.5 * iqr)]
        out = v[(v < q1 - 1.5 * iqr) | (v > q3 + 1.5 * iqr)]
        return q1, med, q3, float(inside.min()), float(inside.max()), out

    x1, xm, x3, xlo, xhi, _ = stats(xs)
    y1, ym, y3, ylo, yhi, _ = stats(ys)
    ax.add_patch(Rectangle((x1, y1), x3 - x1, y3 - y1, facecolor=c, alpha=0.3, edgecolor=c))
    ax.plot([x1, x3], [ym, ym], color=c, lw=1.2)
    ax.plot([xm, xm], [y1, y3], color=c, lw=1.2)
    ax.plot([xlo, x1], [ym, ym], [x3, xhi], [ym, ym], color=c, lw=0.8)
    ax.plot([xm, xm], [ylo, y1], [xm, xm], [y3, yhi], color=c, lw=0.8)
    far = (xs < x1 - 1.5 * (x3 - x1)) | (xs > x3 + 1.5 * (x3 - x1))
    far |= (ys < y1 - 1.5 * (y3 - y1)) | (ys > y3 + 1.5 * (y3 - y1))
    ax.scatter(xs[far], ys[far], s=6, color=c, alpha=0.7, linewidths=0)
    ax.annotate(text, (xm, y3), xytext=(2, 2), textcoords="offset points", fontsize=6, color=c)


def _strategy_legend(ax: Any, strategies: Sequence[str], **kw: Any) -> None:
    ax.legend(
        handles=[Patch(facecolor=color(s), alpha=0.6, label=s) for s in strategies],
        fontsize=7,
        **kw,
    )


Groups = Mapping[tuple[str, float], Sequence[Row]]  # (strategy, tau) -> runs


def _finish(
    ax: Any, xlabel: str, ylabel: str, title: str, strategies: Sequence[str], grid: str
) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis=grid, which="both")
    _strategy_legend(ax, strategies, loc="best")


_TAU_LABEL = "mean inter-arrival time τ (min)"


def _tau_slots(groups: Groups, strategies: Sequence[str]) -> tuple[list[float], float]:
    """The taus on the x axis (one group each) and the width of one strategy's slot."""
    return sorted({tau for (s, tau) in groups if s in strategies}), 0.8 / len(strategies)


def _slot_x(i: int, j: int, k: int, width: float) -> float:
    return i + (j - (k - 1) / 2) * width


def delivered_vs_time_figure(groups: Groups, strategies: Sequence[str], title: str) -> Figure:
    """Fig. 3a / 5a: delivered parcels vs median delivery time, one 2D box per condition."""
    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    all_x: list[float] = []
    for (s, tau), rows in sorted(groups.items()):
        if s not in strategies:
            continue
        pts = [(r["delivery_time_median_min"], r["delivered"]) for r in rows]
        pts = [(x, y) for x, y in pts if x is not None and x > 0]
        if not pts:
            continue
        xs, ys = (np.array(v, dtype=float) for v in zip(*pts, strict=True))
        all_x += list(xs)
        _box2d(ax, xs, ys, color(s), f"τ={tau:g}")
    if all_x:
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        lo, hi = min(all_x), max(all_x)
        ax.set_xlim(lo / 1.5, hi * 1.5)
    ax.autoscale_view()
    xlabel = "median delivery time (min, log scale)"
    _finish(ax, xlabel, "delivered parcels", title, strategies, "both")
    return fig


def aborted_figure(groups: Groups, strategies: Sequence[str], title: str) -> Figure:
    """Fig. 3b / 5b: % aborted attempts per tau, a box per strategy."""
    fig = Figure(figsize=(7, 3.5))
    ax = fig.add_subplot()
    taus, width = _tau_slots(groups, strategies)
    for j, s in enumerate(strategies):
        data, pos = [], []
        for i, tau in enumerate(taus):
            v = [aborted_pct(r) for r in groups.get((s, tau), [])]
            v = [x for x in v if not math.isnan(x)]
            if v:
                data.append(v)
                pos.append(_slot_x(i, j, len(strategies), width))
        if not data:
            continue
        bp = ax.boxplot(
            data,
            positions=pos,
            widths=width * 0.9,
            patch_artist=True,
            manage_ticks=False,
            flierprops={"markersize": 2},
        )
        for patch in bp["boxes"]:
            patch.set_facecolor(color(s))
            patch.set_alpha(0.6)
    ax.set_xticks(range(len(taus)), [f"{t:g}" for t in taus])
    _finish(ax, _TAU_LABEL, "aborted attempts (%)", title, strategies, "y")
    return fig


def backlog_figure(groups: Groups, strategies: Sequence[str], title: str) -> Figure:
    """Fig. 3c / 5c / 5d: cumulative backlog age at the end, stacked by arrival week.

    Each segment is the mean over runs of that week's backlog age (so the bar height is the
    mean total); darker segments are later arrival weeks.
    """
    fig = Figure(figsize=(7, 3.8))
    ax = fig.add_subplot()
    taus, width = _tau_slots(groups, strategies)
    n_weeks = 1
    for j, s in enumerate(strategies):
        for i, tau in enumerate(taus):
            rows = groups.get((s, tau), [])
            if not rows:
                continue
            weeks = np.array([r["backlog_age_h_by_week"] for r in rows], dtype=float)
            seg = weeks.mean(axis=0)
            n_weeks = max(n_weeks, seg.size)
            bottom = 0.0
            x = _slot_x(i, j, len(strategies), width)
            for w, h in enumerate(seg):
                alpha = 0.25 + 0.75 * (w + 1) / seg.size
                ax.bar(
                    x,
                    h,
                    width * 0.9,
                    bottom=bottom,
                    color=color(s),
                    alpha=alpha,
                    edgecolor="black",
                    linewidth=0.3,
                )
                bottom += h
    ax.set_xticks(range(len(taus)), [f"{t:g}" for t in taus])
    title = f"{title}\n(segments: arrival week 1 light … {n_weeks} dark)"
    _finish(ax, _TAU_LABEL, "cumulative backlog age (h)", title, strategies, "y")
    return fig


def accuracy_figure(series: Mapping[str, np.ndarray], tau: float) -> Figure:
    """Fig. 4a: mean decision accuracy by week with a 95% confidence band (over runs)."""
    fig = Figure(figsize=(5.5, 3.5))
    ax = fig.add_subplot()
    for s, values in series.items():
        mean, half = mean_ci95(values * 100.0)
        weeks = np.arange(1, mean.size + 1)
        ax.plot(weeks, mean, color=color(s), label=f"{s} (n={values.shape[0]})", marker=".")
        ax.fill_between(weeks, mean - half, mean + half, color=color(s), alpha=0.25, lw=0)
    ax.set_xlabel("week")
    ax.set_ylabel("decision accuracy (%)")
    ax.set_title(f"Decision accuracy, τ = {tau:g} min (mean, 95% CI over runs)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    return fig


def soh_of_winner(policy_files: Sequence[Path]) -> np.ndarray:
    """Sec. 5.2: mean SoH of the least-confident winner on the task grid, shape (SoC, m, d).

    For every fleet (one policy file per run) each UAV bids ``f/||w||`` where ``f >= 0``;
    the lowest bid wins (ties to the highest id, as in the auction). The SoH of the winner
    is averaged over the runs where somebody bid; NaN where nobody ever did.
    """
    soc, m, d = np.meshgrid(HEATMAP_SOC, HEATMAP_M, HEATMAP_D, indexing="ij")
    x = np.column_stack([d.ravel(), m.ravel(), soc.ravel()]).astype(float)
    total = np.zeros(x.shape[0])
    count = np.zeros(x.shape[0])
    for path in policy_files:
        fleet = FleetPolicies.load(path)
        best = np.full(x.shape[0], np.inf)
        soh = np.full(x.shape[0], np.nan)
        for uav in reversed(range(len(fleet.soh))):  # ties: the highest id wins
            state = fleet.policies[uav]
            if state is None:
                continue
            pol = LinearSvmPolicy.from_state(state)
            f = pol.decision_function(x)
            value = np.where(f >= 0.0, f / pol.weight_norm, np.inf)
            better = value < best
            best = np.where(better, value, best)
            soh = np.where(better, fleet.soh[uav], soh)
        won = np.isfinite(best)
        total[won] += soh[won]
        count[won] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return mean.reshape(soc.shape)


def soh_heatmap_figure(grid: np.ndarray, n_runs: int, tau: float) -> Figure:
    """Fig. 4b: one heatmap of the winner's mean SoH per SoC level (white: no bid)."""
    fig = Figure(figsize=(13, 5.2))
    axes = fig.subplots(2, 5, sharex=True, sharey=True)
    cmap = matplotlib.colormaps["coolwarm"].with_extremes(bad="white")
    extent = (HEATMAP_D[0], HEATMAP_D[-1], HEATMAP_M[0], HEATMAP_M[-1])
    im = None
    for ax, k in zip(axes.ravel(), range(len(HEATMAP_SOC)), strict=True):
        im = ax.imshow(
            np.ma.masked_invalid(grid[k]),
            origin="lower",
            aspect="auto",
            extent=extent,
            cmap=cmap,
            vmin=0.5,
            vmax=1.0,
            interpolation="nearest",
        )
        ax.set_title(f"SoC = {HEATMAP_SOC[k]} %", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[1]:
        ax.set_xlabel("distance (m)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("mass (kg)", fontsize=8)
    assert im is not None
    fig.colorbar(im, ax=axes, label="mean SoH of the winner", shrink=0.9)
    fig.suptitle(
        f"SoH of the UAV deployed by least confident (policies after the run, τ = {tau:g} min, "
        f"{n_runs} runs)",
        fontsize=10,
    )
    return fig


# -- several fulfilment centres ----------------------------------------------------------


def delivered_share_pct(row: Row) -> float:
    """Delivered orders as % of the orders placed (the whole region's with several FCs)."""
    return 100.0 * row["delivered"] / row["orders"] if row["orders"] else math.nan


def per_fc_values(row: Row, column: str, whole: str) -> list[float]:
    """A record's ``fc_*`` column as floats (NaN for null); one FC: ``[row[whole]]``."""
    v = row.get(column)
    return [float(row[whole])] if v is None else [math.nan if x is None else float(x) for x in v]


def fc_loads(row: Row) -> list[float]:
    """Orders routed to each FC over the mean per FC of that trial (1: an even load)."""
    orders = per_fc_values(row, "fc_orders", "orders")
    mean = sum(orders) / len(orders) if orders else 0.0
    return [o / mean for o in orders] if mean > 0 else []


def fc_delivered_shares_pct(row: Row) -> list[float]:
    """Each FC's delivered orders as % of the orders routed to it (NaN for none)."""
    orders = per_fc_values(row, "fc_orders", "orders")
    delivered = per_fc_values(row, "fc_delivered", "delivered")
    return [100.0 * d / o if o else math.nan for d, o in zip(delivered, orders, strict=True)]


def _finite(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def _fcs_axis(ax: Any, ns: Sequence[int]) -> None:
    ax.set_xscale("log")
    ax.set_xticks(list(ns), [str(n) for n in ns])
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlim(min(ns) / 1.4, max(ns) * 1.4)
    ax.set_xlabel("fulfilment centres")
    ax.grid(alpha=0.3, which="major")


def fcs_figure(series: Sequence[tuple[str, Mapping[int, Sequence[Row]]]], title: str) -> Figure:
    """Delivered share and median delivery time against the number of FCs: one line per
    series (``(label, {n_fcs: runs})``), the mean over runs with its 95% t-interval."""
    fig = Figure(figsize=(10, 3.9))
    ax_share, ax_time = fig.subplots(1, 2)
    ns = sorted({n for _, points in series for n in points})
    k = len(series)
    measures = (
        (ax_share, delivered_share_pct),
        (ax_time, lambda r: r["delivery_time_median_min"]),
    )
    for j, (label, points) in enumerate(series):
        shift = 1.0 + 0.025 * (j - (k - 1) / 2)  # side by side on the log axis
        for ax, measure in measures:
            xs, means, halves = [], [], []
            for n in sorted(points):
                v = _finite([measure(r) for r in points[n]])
                if not v:
                    continue
                mean, half = mean_ci95(np.array(v, dtype=float)[:, None])
                xs.append(n * shift)
                means.append(float(mean[0]))
                halves.append(float(half[0]))
            if xs:
                ax.errorbar(xs, means, yerr=halves, color=f"C{j % 10}", marker="o", ms=4,
                            lw=1.2, capsize=3, label=label)  # fmt: skip
    for ax in (ax_share, ax_time):
        _fcs_axis(ax, ns)
    ax_share.set_ylabel("delivered (% of orders)")
    ax_time.set_ylabel("median delivery time (min)")
    runs = [r for _, points in series for v in points.values() for r in v]
    times = _finite([r["delivery_time_median_min"] for r in runs])
    if times and min(times) > 0 and max(times) / min(times) > 30:
        ax_time.set_yscale("log")
        ax_time.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax_time.set_ylabel("median delivery time (min, log scale)")
    ax_share.legend(fontsize=7, loc="best")
    fig.suptitle(f"{title} (mean, 95% CI over runs)", fontsize=10)
    return fig


def load_per_fc_figure(groups: Mapping[str, Mapping[int, Sequence[Row]]], title: str) -> Figure:
    """Load per FC: each FC's orders over its trial's mean per FC, and each FC's delivered
    share, pooled over FCs and runs; a box per number of FCs and group (e.g. routing)."""
    fig = Figure(figsize=(10, 3.9))
    ax_load, ax_share = fig.subplots(1, 2)
    ns = sorted({n for by_n in groups.values() for n in by_n})
    width = 0.8 / max(len(groups), 1)
    for j, (_, by_n) in enumerate(groups.items()):
        for ax, measure in ((ax_load, fc_loads), (ax_share, fc_delivered_shares_pct)):
            data, pos = [], []
            for i, n in enumerate(ns):
                v = _finite([x for r in by_n.get(n, []) for x in measure(r)])
                if v:
                    data.append(v)
                    pos.append(_slot_x(i, j, len(groups), width))
            if not data:
                continue
            bp = ax.boxplot(data, positions=pos, widths=width * 0.9, patch_artist=True,
                            manage_ticks=False, flierprops={"markersize": 2})  # fmt: skip
            for patch in bp["boxes"]:
                patch.set_facecolor(f"C{j % 10}")
                patch.set_alpha(0.6)
    for ax in (ax_load, ax_share):
        ax.set_xticks(range(len(ns)), [str(n) for n in ns])
        ax.set_xlabel("fulfilment centres")
        ax.grid(alpha=0.3, axis="y")
    ax_load.axhline(1.0, color="black", lw=0.6, ls=":")
    ax_load.set_ylabel("orders per FC / the trial's mean per FC")
    ax_share.set_ylabel("delivered (% of the FC's orders)")
    ax_load.legend(
        handles=[
            Patch(facecolor=f"C{j % 10}", alpha=0.6, label=label) for j, label in enumerate(groups)
        ],
        fontsize=7,
        loc="best",
    )
    fig.suptitle(f"{title} (every FC of every run)", fontsize=10)
    return fig
