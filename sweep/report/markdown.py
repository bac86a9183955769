"""GitHub-flavoured Markdown for report tables (pipe tables, notes as a list)."""

from __future__ import annotations

import re
from collections.abc import Sequence

from sweep.report.layout import MISSING, build_layout, caption, cell, paper_cell, stub_value
from sweep.report.tables import TableResult

_MD_SPECIALS = re.compile(r"([\\`*_\[\]<>|#~])")


def md_escape(text: str) -> str:
    """User text as literal Markdown inside a table cell (no emphasis, links or cell breaks)."""
    return _MD_SPECIALS.sub(r"\\\1", str(text).replace("\r", " ").replace("\n", " "))


def _cell_md(t: TableResult, label: str, metric: str, *, with_delta: bool = True) -> str:
    c = cell(t, label, metric)
    if c.empty:
        return MISSING
    text = c.mean if c.std is None else f"{c.mean} ± {c.std}"
    if c.bold:
        text = f"**{text}**"
    if c.dagger:
        text += "†"
    if c.n_note:
        text += f" ({c.n_note})"
    if with_delta and c.delta:
        text += f" ({c.delta})"
    return text


def table_md(t: TableResult, *, figure: str | None = None) -> str:
    lay = build_layout(t)
    headers: list[str] = [s.header.plain for s in lay.stub]
    groups = [g.header.plain for g in lay.groups for _ in range(g.span)] if lay.groups else []
    for i, c in enumerate(lay.columns):
        if t.layout == "horizons" and groups:
            headers.append(f"{groups[i].replace(' ↓', '')} {c.header.plain} ↓")
        elif groups:
            headers.append(f"{c.header.plain} ({'paper' if c.source == 'paper' else 'ours'})")
        else:
            headers.append(c.header.plain)
    show_missing = any(t.rows["missing"].notna())
    if show_missing:
        headers.append("Missing")
    aligns = [":---" if s.key == "label" else "---:" for s in lay.stub] + ["---:"] * len(lay.columns)
    if show_missing:
        aligns.append(":---")
    lines = [f"### {md_escape(caption(t))}", "",
             "| " + " | ".join(md_escape(h) for h in headers) + " |",
             "| " + " | ".join(aligns) + " |"]
    n_cols = len(headers)
    for sec in lay.sections:
        if sec.heading is not None:
            lines.append("| " + " | ".join([f"*{md_escape(sec.heading)}*"] + [""] * (n_cols - 1)) + " |")
        for label in sec.labels:
            stub = [("—" if sec.source == "paper" and s.key == "n" else md_escape(stub_value(t, label, s.key)))
                    for s in lay.stub]
            if sec.source == "paper":
                values = [paper_cell(t, label, c.metric) for c in lay.columns]
                extra = [""] if show_missing else []
            else:
                values = [_cell_md(t, label, c.metric) if c.source == "ours" else paper_cell(t, label, c.metric)
                          for c in lay.columns]
                extra = [md_escape(t.rows.at[label, "missing"] or "")] if show_missing else []
            lines.append("| " + " | ".join(stub + values + extra) + " |")
    lines.append("")
    if t.notes:
        lines += [f"- {md_escape(n)}" for n in t.notes]
        lines.append("")
    if figure:
        lines += [f"![{md_escape(t.name)}: average L2 and collision against lambda]({figure})", ""]
    return "\n".join(lines)


def document_md(sweep: str, description: str | None, tables: Sequence[str], notes: Sequence[str] = ()) -> str:
    lines = [f"# Sweep {md_escape(sweep)}", ""]
    if description:
        lines += [md_escape(description), ""]
    for n in notes:
        lines += [md_escape(n), ""]
    for t in tables:
        lines += [t, ""]
    return "\n".join(lines).rstrip() + "\n"
