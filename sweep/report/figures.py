"""Average L2 and average collision against the loss weight, one line per row group / target.

A table's rows fall into series by how their two weights relate: lambda_SG alone
(lambda_temp = 0), lambda_temp alone (lambda_SG = 0), or both in a fixed ratio (the paper's
joint rows have lambda_SG = lambda_temp). Each series is drawn against the weight that varies,
starting from the baseline (both weights 0) where the sweep has it, with error bars of one
sample standard deviation over seeds. Matplotlib's object API on the Agg canvas: no pyplot
state, no display needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from sweep.report.tables import TableResult

FIGURE_METRICS: tuple[tuple[str, str], ...] = (("l2_avg", "Avg. L2 [m]"), ("collision_avg", "Avg. collision [%]"))


@dataclass
class Series:
    name: str
    x_label: str
    points: list[tuple[float, dict[str, tuple[float, float, int]]]] = field(default_factory=list)  # x, metric -> (mean, std, n)


def _relation(lsg: float, ltemp: float) -> tuple[str, str, float]:
    """(series name, x-axis name, x) for a nonzero setting."""
    if ltemp == 0:
        return "λ_SG (λ_temp = 0)", "λ_SG", lsg
    if lsg == 0:
        return "λ_temp (λ_SG = 0)", "λ_temp", ltemp
    ratio = ltemp / lsg
    if math.isclose(ratio, 1.0, rel_tol=1e-9):
        return "λ_SG = λ_temp", "λ_SG = λ_temp", lsg
    return f"λ_temp = {ratio:.3g} · λ_SG", "λ_SG", lsg


def lambda_series(t: TableResult) -> list[Series]:
    """The table's series, each with at least two points (the baseline counts as one)."""
    metrics = [m for m, _ in FIGURE_METRICS]
    if any(m not in t.mean.columns for m in metrics):
        return []
    aligned = {str(x) for x in t.rows["target"]} - {"none"}
    series: dict[tuple, Series] = {}
    for label in t.labels:
        info = t.rows.loc[label]
        lsg, ltemp = float(info["lambda_sg"]), float(info["lambda_temp"])
        if (lsg == 0 and ltemp == 0) or info["is_baseline"]:
            continue
        values = _stats(t, label, metrics)
        if values is None:
            continue
        rel, x_label, x = _relation(lsg, ltemp)
        group = info["group"] if isinstance(info["group"], str) else None
        parts = [p for p in (group, rel, str(info["target"]) if len(aligned) > 1 else None) if p]
        key = (group, rel, info["target"] if len(aligned) > 1 else None)
        s = series.setdefault(key, Series(": ".join(parts), x_label))
        s.points.append((x, values))
    anchor = _baseline_stats(t, metrics)
    out = []
    for s in series.values():
        if anchor is not None:
            s.points.append((0.0, anchor))
        s.points.sort(key=lambda p: p[0])
        if len({x for x, _ in s.points}) >= 2:
            out.append(s)
    return out


def _stats(t: TableResult, label: str, metrics: list[str]) -> dict[str, tuple[float, float, int]] | None:
    out = {}
    for m in metrics:
        mean = t.mean.at[label, m]
        if pd.isna(mean):
            return None
        std = t.std.at[label, m]
        out[m] = (float(mean), 0.0 if pd.isna(std) else float(std), int(t.n.at[label, m]))
    return out


def _baseline_stats(t: TableResult, metrics: list[str]) -> dict[str, tuple[float, float, int]] | None:
    if t.baseline_summary is None:
        return None
    out = {}
    for m in metrics:
        if m not in t.baseline_summary.columns or pd.isna(t.baseline_summary.at["mean", m]):
            return None
        std = t.baseline_summary.at["std", m]
        out[m] = (float(t.baseline_summary.at["mean", m]), 0.0 if pd.isna(std) else float(std),
                  int(t.baseline_summary.at["n", m]))
    return out


def lambda_figure(t: TableResult, out: Any) -> bool:
    """Write the table's figure as PNG to `out`, a path or a binary file (the caller makes it
    atomic). False: the table has no series of two or more points, nothing is written."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    series = lambda_series(t)
    if not series:
        return False
    # The legend goes below both panels, which keep their size however many series there are.
    legend_rows = math.ceil(len(series) / 3)
    fig = Figure(figsize=(9.0, 3.4 + 0.22 * legend_rows), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(FIGURE_METRICS))
    x_labels = sorted({s.x_label for s in series})
    x_label = x_labels[0] if len(x_labels) == 1 else "loss weight λ (which one: see legend)"
    xs_all = [x for s in series for x, _ in s.points]
    # Series share x values (0.1, 0.5, ...): a small sideways shift keeps their error bars apart.
    dodge = 0.012 * ((max(xs_all) - min(xs_all)) or 1.0)
    for ax, (metric, title) in zip(np.atleast_1d(axes), FIGURE_METRICS):
        for k, s in enumerate(series):
            shift = (k - (len(series) - 1) / 2) * dodge
            xs = [x + shift for x, _ in s.points]
            ys = [v[metric][0] for _, v in s.points]
            es = [v[metric][1] for _, v in s.points]
            ax.errorbar(xs, ys, yerr=es, marker="o", markersize=4, capsize=3, linewidth=1.2, label=s.name)
        ax.set_title(title)
        ax.set_xlabel(x_label)
        ax.grid(True, alpha=0.3)
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=min(3, len(series)), fontsize="small",
               frameon=False)
    fig.suptitle(f"{t.title or t.name}: mean ± std over seeds (sweep {t.sweep})", fontsize="medium")
    fig.savefig(out, format="png")
    return True
