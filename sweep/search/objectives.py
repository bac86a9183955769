"""A trial's objective values, read from its runs' validation evaluations in the results database."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING

from sweep.db import split_metric_key
from sweep.report.tables import last_val_metrics

if TYPE_CHECKING:
    from sweep.db import ResultsDB


VAL_SPLIT = "val"


def last_val_values(db: "ResultsDB", run_ids: Iterable[str]) -> dict[str, dict[str, float | None]]:
    """run id -> metrics of its last validation epoch (as the report reads them)."""
    from sweep.report.tables import last_val_metrics

    ids = list(dict.fromkeys(run_ids))
    return last_val_metrics(db.metrics(ids)) if ids else {}


def objective_values(metrics: Sequence[Mapping[str, float | None]], keys: Sequence[str]) -> list[float] | None:
    """Per objective key the mean over the runs (seeds); None when any value is missing or NaN."""
    out = []
    for k in keys:
        vals = [m.get(k) for m in metrics]
        if not vals or any(v is None or not math.isfinite(v) for v in vals):
            return None
        out.append(sum(vals) / len(vals))  # type: ignore[arg-type]
    return out


def val_curve(db: "ResultsDB", run_ids: Sequence[str], key: str) -> dict[int, float]:
    """epoch -> mean over the runs of `key` on the validation split (epochs every run has)."""
    from sweep.db import split_metric_key

    name, horizon = split_metric_key(key)
    df = db.metrics(list(run_ids))
    if len(df) == 0:
        return {}
    df = df[(df["split"] == VAL_SPLIT) & (df["name"] == name) & (df["horizon"] == horizon)].dropna(subset=["value"])
    per = df.groupby("epoch")
    out = {}
    for epoch, g in per:
        if g["run_id"].nunique() == len(set(run_ids)):
            out[int(epoch)] = float(g["value"].mean())
    return out
