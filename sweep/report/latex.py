"""Booktabs LaTeX for report tables: one file per table (\\input-able by a paper that loads
booktabs, amsmath and xcolor) and a standalone wrapper that compiles with pdflatex.

Only booktabs, amsmath and xcolor are used: group labels are header rows spanning the table
(\\multicolumn), not \\multirow, so nothing outside a basic TeX Live is needed.
"""

from __future__ import annotations

import re
import unicodedata
from collections.abc import Sequence

from sweep.report.layout import (
    MISSING,
    TableLayout,
    build_layout,
    caption,
    cell,
    paper_cell,
    stub_value,
)
from sweep.report.tables import TableResult

PACKAGES: tuple[str, ...] = ("booktabs", "amsmath", "xcolor")

_ASCII_SPECIALS = {
    "\\": r"\textbackslash{}", "{": r"\{", "}": r"\}", "$": r"\$", "&": r"\&", "#": r"\#",
    "^": r"\textasciicircum{}", "_": r"\_", "%": r"\%", "~": r"\textasciitilde{}",
    "<": r"\textless{}", ">": r"\textgreater{}", "|": r"\textbar{}",
}
_UNICODE = {
    "±": r"$\pm$", "†": r"$^{\dagger}$", "‡": r"$^{\ddagger}$", "—": "---", "–": "--", "−": "$-$",
    "↓": r"$\downarrow$", "↑": r"$\uparrow$", "≥": r"$\geq$", "≤": r"$\leq$", "×": r"$\times$",
    "…": r"\ldots{}", "‘": "`", "’": "'", "“": "``", "”": "''", "·": r"$\cdot$", "°": r"$^{\circ}$",
    "µ": r"$\mu$", "→": r"$\rightarrow$", "≈": r"$\approx$", "\u00a0": "~",
}
# Greek letters as math commands (those TeX has; omicron and the capitals that look Latin
# fall through to their ASCII look-alikes below).
_GREEK_LOWER = ("alpha beta gamma delta epsilon zeta eta theta iota kappa lambda mu nu xi - pi rho "
                "varsigma sigma tau upsilon phi chi psi omega").split()
_GREEK: dict[str, str] = {chr(0x3B1 + i): f"$\\{name}$" for i, name in enumerate(_GREEK_LOWER) if name != "-"}
_GREEK.update({chr(0x391 + i): f"$\\{name.capitalize()}$" for i, name in enumerate(_GREEK_LOWER)
               if name in ("gamma", "delta", "theta", "lambda", "xi", "pi", "sigma", "upsilon", "phi", "psi", "omega")})
_LATIN_LOOKALIKES = dict(zip("ΑΒΕΖΗΙΚΜΝΟΡΤΧο", "ABEZHIKMNOPTXo"))


def latex_escape(text: str) -> str:
    """Text (labels, titles, notes: user strings) as LaTeX that typesets it literally.

    TeX's specials are escaped; common symbols and Greek letters become their math commands;
    other non-ASCII characters fall back to their ASCII decomposition (é -> e), or '?', so
    that pdflatex never stops on an unknown character.
    """
    out: list[str] = []
    for ch in str(text):
        if ch in _ASCII_SPECIALS:
            out.append(_ASCII_SPECIALS[ch])
        elif ch in _UNICODE:
            out.append(_UNICODE[ch])
        elif ch in "\n\r\t":
            out.append(" ")
        elif " " <= ch <= "~":
            out.append(ch)
        elif unicodedata.category(ch).startswith("C"):
            continue  # control and format characters print nothing
        else:
            out.append(_non_ascii(ch))
    return "".join(out)


def _non_ascii(ch: str) -> str:
    if ch in _GREEK:
        return _GREEK[ch]
    if ch in _LATIN_LOOKALIKES:
        return _LATIN_LOOKALIKES[ch]
    base = unicodedata.normalize("NFD", ch)[0]
    if base != ch and base in _GREEK:  # accented Greek: its letter without the accent
        return _GREEK[base]
    ascii_ = unicodedata.normalize("NFKD", ch).encode("ascii", "ignore").decode("ascii")
    return "".join(_ASCII_SPECIALS.get(c, c) for c in ascii_) if ascii_ else "?"


def safe_label(text: str) -> str:
    """A \\label key: letters, digits, '-', '.' and ':' only."""
    return re.sub(r"[^A-Za-z0-9.:-]+", "-", text).strip("-") or "table"


def _cell_tex(t: TableResult, label: str, metric: str) -> str:
    c = cell(t, label, metric)
    if c.empty:
        return "---"
    out = rf"\textbf{{{c.mean}}}" if c.bold else c.mean
    if c.std is not None:
        out += rf"{{\scriptsize$\pm${c.std}}}"
    if c.dagger:
        out += r"$^{\dagger}$"
    if c.n_note:
        out += rf"\,{{\scriptsize({c.n_note})}}"
    return out


def _delta_tex(t: TableResult, label: str, metric: str) -> str:
    d = cell(t, label, metric).delta
    return rf"{{\scriptsize\color{{gray}}{latex_escape(d)}}}" if d else ""


def table_tex(t: TableResult, *, label_prefix: str = "tab") -> str:
    """One table environment (needs booktabs and xcolor in the including document)."""
    lay = build_layout(t)
    n_cols = len(lay.stub) + len(lay.columns)
    align = "".join("l" if s.key == "label" else "c" for s in lay.stub) + "c" * len(lay.columns)
    lines: list[str] = [
        f"% sweep report: sweep {t.sweep!s}, table {t.name!s}. Needs \\usepackage{{{','.join(PACKAGES)}}}.",
        "% For a narrow column, wrap the tabular in \\resizebox{\\columnwidth}{!}{...} (graphicx).",
        r"\begin{table}[htbp]",
        r"  \centering",
        f"  \\caption{{{latex_escape(caption(t))}}}",
        f"  \\label{{{label_prefix}:{safe_label(t.sweep)}:{safe_label(t.name)}}}",
        r"  \footnotesize" if t.layout == "horizons" else r"  \small",
        r"  \setlength{\tabcolsep}{2pt}" if t.layout == "horizons" else r"  \setlength{\tabcolsep}{5pt}",
        f"  \\begin{{tabular}}{{{align}}}",
        r"    \toprule",
    ]
    lines += _header(lay)
    lines.append(r"    \midrule")
    first = True
    for sec in lay.sections:
        if not first:
            lines.append(r"    \midrule")
        first = False
        if sec.heading is not None:
            lines.append(f"    \\multicolumn{{{n_cols}}}{{l}}{{\\textit{{{latex_escape(sec.heading)}}}}} \\\\")
        for i, label in enumerate(sec.labels):
            lines += _row(t, lay, label, sec.source)
            # The paper's Table 1 sets the baseline apart from the rows compared with it.
            if (sec.source == "ours" and len(lay.sections) >= 1 and sec.heading is None and i == 0
                    and label == t.baseline_row and len(sec.labels) > 1):
                lines.append(r"    \midrule")
    lines += [r"    \bottomrule", r"  \end{tabular}"]
    if t.notes:
        lines += [r"  \par\smallskip", r"  \begin{minipage}{\linewidth}\scriptsize"]
        lines += [f"    {latex_escape(n)}\\par" for n in t.notes]
        lines.append(r"  \end{minipage}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


def _header(lay: TableLayout) -> list[str]:
    stub_n = len(lay.stub)
    out: list[str] = []
    if lay.groups:
        cells = [""] * stub_n
        rules = []
        col = stub_n + 1
        for g in lay.groups:
            cells.append(f"\\multicolumn{{{g.span}}}{{c}}{{{g.header.latex}}}")
            rules.append(f"\\cmidrule(lr){{{col}-{col + g.span - 1}}}")
            col += g.span
        out.append("    " + " & ".join(cells) + r" \\")
        out.append("    " + "".join(rules))
    leaf = [s.header.latex for s in lay.stub] + [c.header.latex for c in lay.columns]
    out.append("    " + " & ".join(leaf) + r" \\")
    return out


def _row(t: TableResult, lay: TableLayout, label: str, source: str) -> list[str]:
    stub = []
    for s in lay.stub:
        if source == "paper" and s.key == "n":
            stub.append("---")
        else:
            stub.append(latex_escape(stub_value(t, label, s.key)))
    if source == "paper":
        values = [paper_cell(t, label, c.metric).replace(MISSING, "---") for c in lay.columns]
        return ["    " + " & ".join(stub + values) + r" \\"]
    values = [_cell_tex(t, label, c.metric) if c.source == "ours"
              else paper_cell(t, label, c.metric).replace(MISSING, "---") for c in lay.columns]
    lines = ["    " + " & ".join(stub + values) + r" \\"]
    deltas = [_delta_tex(t, label, c.metric) if c.source == "ours" else "" for c in lay.columns]
    if any(deltas):
        lines.append("    " + " & ".join([""] * len(lay.stub) + deltas) + r" \\")
    return lines


def document_tex(sweep: str, description: str | None, table_files: Sequence[str], notes: Sequence[str] = ()) -> str:
    """A standalone document that \\inputs the table files (names relative to it)."""
    body = [
        r"\documentclass[10pt]{article}",
        *(f"\\usepackage{{{p}}}" for p in PACKAGES),
        # Wide tables (8 metric columns) need more than article's default text width; plain
        # lengths keep the wrapper free of extra packages.
        r"\setlength{\textwidth}{17.5cm}",
        r"\setlength{\oddsidemargin}{-0.7cm}",
        r"\setlength{\evensidemargin}{-0.7cm}",
        r"\setlength{\parindent}{0pt}",
        r"\setlength{\textheight}{23cm}",
        r"\setlength{\topmargin}{-1.5cm}",
        r"\begin{document}",
        f"\\section*{{Sweep {latex_escape(sweep)}}}",
    ]
    if description:
        body.append(latex_escape(description) + r"\par")
    body += [latex_escape(n) + r"\par" for n in notes]
    for name in table_files:
        body.append(f"\\input{{{name}}}")
    body.append(r"\end{document}")
    return "\n".join(body) + "\n"
