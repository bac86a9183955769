"""The shape of a report table, shared by the LaTeX, Markdown and terminal renderers.

A TableResult holds numbers; this module decides what a reader sees: which stub columns
(Method, or lambda_SG / lambda_temp as in the paper's Table 2), which metric column groups,
the order of row sections (the table's row groups, then the published values where the
layout puts them in a block of their own), and how a number is written. Each renderer only
turns these pieces into its own syntax.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import pandas as pd

from sweep.report.tables import DECIMALS, TableResult, printed

MISSING = "—"
PAPER_HEADING = "Published (paper, nuScenes val)"


@dataclass(frozen=True)
class Text:
    """A header in plain text (Markdown, terminal) and in LaTeX (already escaped)."""

    plain: str
    latex: str


HORIZON_HEADERS: dict[str, Text] = {
    "1s": Text("1s", "1s"), "2s": Text("2s", "2s"), "3s": Text("3s", "3s"), "avg": Text("Avg.", "Avg."),
}
METRIC_GROUPS: dict[str, Text] = {
    "l2": Text("L2 [m] ↓", r"L2 [m] $\downarrow$"),
    "collision": Text("Collision [%] ↓", r"Collision [\%] $\downarrow$"),
}
AVG_HEADERS: dict[str, Text] = {
    "l2_avg": Text("Avg. L2 [m] ↓", r"Avg.\ L2 [m] $\downarrow$"),
    "collision_avg": Text("Avg. Collision [%] ↓", r"Avg.\ Collision [\%] $\downarrow$"),
}
LAMBDA_HEADERS: dict[str, Text] = {
    "lambda_sg": Text("λ_SG", r"$\lambda_{\mathrm{SG}}$"),
    "lambda_temp": Text("λ_temp", r"$\lambda_{\mathrm{temp}}$"),
}


@dataclass(frozen=True)
class StubColumn:
    key: Literal["label", "lambda_sg", "lambda_temp", "target", "n"]
    header: Text


@dataclass(frozen=True)
class MetricColumn:
    metric: str  # l2_1s ...
    source: Literal["ours", "paper"]
    header: Text  # leaf header


@dataclass(frozen=True)
class ColumnGroup:
    header: Text
    span: int  # number of metric columns it covers (consecutive, in order)


@dataclass(frozen=True)
class Section:
    """Consecutive body rows under an optional heading (a row group, or the published block)."""

    heading: str | None  # user text (a group name) or a fixed heading
    labels: tuple[str, ...]
    source: Literal["ours", "paper"]


@dataclass(frozen=True)
class TableLayout:
    stub: tuple[StubColumn, ...]
    columns: tuple[MetricColumn, ...]
    groups: tuple[ColumnGroup, ...]  # over `columns`; empty: one header row
    sections: tuple[Section, ...]
    paper_block: bool  # published values as a block of rows (horizons) rather than columns



def build_layout(t: TableResult) -> TableLayout:
    """Horizons layout (Table 1): Method, n, then L2 and collision at 1/2/3 s and Avg., the
    published rows as a block below ours. Ablation layout (Table 2): lambda_SG, lambda_temp,
    n, Avg. L2, Avg. collision, the published averages as a column group beside ours."""
    rows = t.rows
    paper_rows = _paper_rows(t)
    if t.layout == "horizons":
        stub = [StubColumn("label", Text("Method", "Method")), StubColumn("n", Text("n", "$n$"))]
        columns = [MetricColumn(m, "ours", HORIZON_HEADERS[m.rsplit("_", 1)[1]]) for m in t.metrics]
        groups: list[ColumnGroup] = []
        for name in dict.fromkeys(m.rsplit("_", 1)[0] for m in t.metrics):
            groups.append(ColumnGroup(METRIC_GROUPS[name], sum(1 for m in t.metrics if m.startswith(name + "_"))))
        sections = _row_sections(t)
        if paper_rows:
            sections.append(Section(PAPER_HEADING, tuple(paper_rows), "paper"))
        return TableLayout(tuple(stub), tuple(columns), tuple(groups), tuple(sections), True)

    stub = [StubColumn("lambda_sg", LAMBDA_HEADERS["lambda_sg"]),
            StubColumn("lambda_temp", LAMBDA_HEADERS["lambda_temp"])]
    # The paper's Table 2 aligns every row to the scene graph; name the target only when a
    # table uses another one.
    aligned = set(rows["target"]) - {"none"}
    if aligned and aligned != {"scene_graph"}:
        stub.append(StubColumn("target", Text("Target", "Target")))
    keys = [(r.group, r.target, r.lambda_sg, r.lambda_temp) for r in rows.itertuples()]
    if len(set(keys)) < len(keys):  # the lambdas alone do not tell the rows apart
        stub.insert(0, StubColumn("label", Text("Row", "Row")))
    stub.append(StubColumn("n", Text("n", "$n$")))
    columns = [MetricColumn(m, "ours", AVG_HEADERS.get(m, Text(m, m))) for m in t.metrics]
    groups = []
    if paper_rows:
        columns += [MetricColumn(m, "paper", AVG_HEADERS.get(m, Text(m, m))) for m in t.metrics]
        groups = [ColumnGroup(Text("This sweep (synthetic)", "This sweep (synthetic)"), len(t.metrics)),
                  ColumnGroup(Text("Paper (nuScenes val)", "Paper (nuScenes val)"), len(t.metrics))]
    return TableLayout(tuple(stub), tuple(columns), tuple(groups), tuple(_row_sections(t)), False)


def _row_sections(t: TableResult) -> list[Section]:
    out: list[Section] = []
    for label in t.labels:
        group = t.rows.at[label, "group"]
        group = None if group is None or (isinstance(group, float) and math.isnan(group)) else str(group)
        if out and out[-1].heading == group and out[-1].source == "ours":
            out[-1] = Section(group, (*out[-1].labels, label), "ours")
        else:
            out.append(Section(group, (label,), "ours"))
    return out


def _paper_rows(t: TableResult) -> list[str]:
    if t.paper is None:
        return []
    return [label for label in t.labels if t.paper.loc[label].notna().any()]


# --------------------------------------------------------------------------------------------
# Numbers
# --------------------------------------------------------------------------------------------


def fmt(v: Any, decimals: int = DECIMALS) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)) or pd.isna(v):
        return MISSING
    return printed(v, decimals)


def fmt_lambda(v: Any) -> str:
    return fmt(v, 2)


def fmt_pct(v: Any) -> str | None:
    """'+5.9%', '−5.9%' (a true minus sign), None when there is no change to show."""
    if v is None or pd.isna(v) or not math.isfinite(float(v)):
        return None
    v = float(v)
    if round(v, 1) == 0:
        return "±0.0%"
    return f"{'+' if v > 0 else '−'}{abs(v):.1f}%"


def fmt_n(t: TableResult, label: str) -> str:
    """'3' for a complete row, '2/3' when seeds are missing."""
    done, expected = int(t.rows.at[label, "n_completed"]), int(t.rows.at[label, "n_expected"])
    return str(done) if done == expected else f"{done}/{expected}"


@dataclass(frozen=True)
class CellValue:
    """What one metric cell of our rows says."""

    mean: str  # "0.287" or MISSING
    std: str | None  # "0.012"; None with fewer than 2 values
    n_note: str | None  # "n=2" when this cell has fewer values than the row's completed seeds
    bold: bool
    dagger: bool
    delta: str | None  # "−5.9%"
    empty: bool


def cell(t: TableResult, label: str, metric: str) -> CellValue:
    mean = t.mean.at[label, metric]
    n = int(t.n.at[label, metric])
    if pd.isna(mean):
        return CellValue(MISSING, None, None, False, False, None, True)
    std = t.std.at[label, metric]
    done = int(t.rows.at[label, "n_completed"])
    return CellValue(
        mean=fmt(mean),
        std=None if pd.isna(std) else fmt(std),
        n_note=f"n={n}" if n < done else None,
        bold=bool(t.best.at[label, metric]),
        dagger=bool(t.significant.at[label, metric]),
        delta=None if t.rows.at[label, "is_baseline"] else fmt_pct(t.delta_pct.at[label, metric]),
        empty=False,
    )


def paper_cell(t: TableResult, label: str, metric: str) -> str:
    assert t.paper is not None
    return fmt(t.paper.at[label, metric])


def stub_value(t: TableResult, label: str, key: str) -> str:
    """Plain text of a stub cell (user text for `label` and `target`)."""
    if key == "label":
        return label
    if key == "n":
        return fmt_n(t, label)
    if key in ("lambda_sg", "lambda_temp"):
        return fmt_lambda(t.rows.at[label, key])
    return str(t.rows.at[label, key])


def caption(t: TableResult) -> str:
    title = t.title or t.name
    return f"{title} (sweep {t.sweep}, table {t.name})"
