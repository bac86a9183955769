"""The runs table as the orchestrator reads it: typed rows, and database timestamps as seconds.

The read side of the database layer that status views, live displays and the scheduler share,
so that none of them imports another to read a run.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import time
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class RunRow:
    """One run's row as the scheduler needs it (from ResultsDB.runs())."""

    id: str
    status: str
    attempts: int
    host: str | None
    pid: int | None
    heartbeat_at: Any
    progress: dict
    train_seconds: float | None
    error: str | None
    started_at: Any
    finished_at: Any
    seed: int | None = None
    device: str | None = None


def _none_if_nan(v: Any) -> Any:
    if v is None:
        return None
    try:
        if isinstance(v, float) and math.isnan(v):
            return None
    except TypeError:
        pass
    try:
        import pandas as pd

        if v is pd.NaT or (not isinstance(v, (str, dict, list)) and pd.isna(v)):
            return None
    except (TypeError, ValueError):
        pass
    return v


def run_row(rec: dict) -> RunRow:
    """A runs-table record (a DataFrame row or ResultsDB.get_run) as a RunRow."""
    rec = {k: _none_if_nan(v) for k, v in rec.items()}
    progress = rec.get("progress_json") or {}
    if isinstance(progress, str):
        try:
            progress = json.loads(progress)
        except ValueError:
            progress = {}
    pid = rec.get("pid")
    return RunRow(
        id=str(rec["id"]),
        status=str(rec.get("status") or "pending"),
        attempts=int(rec.get("attempts") or 0),
        host=rec.get("host"),
        pid=int(pid) if pid is not None else None,
        heartbeat_at=rec.get("heartbeat_at"),
        progress=progress if isinstance(progress, dict) else {},
        train_seconds=float(rec["train_seconds"]) if rec.get("train_seconds") is not None else None,
        error=rec.get("error"),
        started_at=rec.get("started_at"),
        finished_at=rec.get("finished_at"),
        seed=int(rec["seed"]) if rec.get("seed") is not None else None,
        device=rec.get("device"),
    )


def read_runs(db: Any, sweep: str) -> dict[str, RunRow]:
    """The sweep's runs by id (from ResultsDB.runs), with NaN/NaT normalised to None and progress parsed."""
    df = db.runs(sweep)
    if df is None or len(df) == 0:
        return {}
    return {str(rec["id"]): run_row(rec) for rec in df.to_dict(orient="records")}


def timestamp_s(ts: Any) -> float | None:
    """Seconds since the epoch of a DB timestamp (naive timestamps are UTC)."""
    ts = _none_if_nan(ts)
    if ts is None:
        return None
    if isinstance(ts, (int, float)):
        return float(ts)
    if isinstance(ts, str):
        try:
            ts = dt.datetime.fromisoformat(ts)
        except ValueError:
            return None
    if hasattr(ts, "to_pydatetime"):
        ts = ts.to_pydatetime()
    if isinstance(ts, dt.datetime):
        if ts.tzinfo is None:
            ts = ts.replace(tzinfo=dt.timezone.utc)
        return ts.timestamp()
    return None


def age_s(ts: Any, now: float | None = None) -> float | None:
    t = timestamp_s(ts)
    if t is None:
        return None
    return max(0.0, (time.time() if now is None else now) - t)


def last_line(text: str | None) -> str:
    if not text:
        return ""
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""
