"""The paper's published numbers (sweep/report/paper_values.yaml) and their lookup by setting.

They are shown beside a sweep's own numbers when the sweep's grid names the paper; they come
from nuScenes and VAD's rasterised collision, ours from the synthetic world and centre-sampled
collision, so they are context, never part of the bold or significance computations.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from model.errors import InputError
from model.metrics import METRIC_KEYS

PAPER_VALUES_FILE = "paper_values.yaml"
HORIZONS: tuple[str, ...] = ("1s", "2s", "3s", "avg")

# Why the published numbers are not ours to compare with in absolute terms (metrics.md).
PAPER_CAVEAT = (
    "Published values are the paper's (nuScenes val, Qwen3-Embedding-8B targets, VAD's "
    "rasterised box collision); ours come from the synthetic traffic world, which is not "
    "nuScenes, and our collision samples grid-cell centres, which can differ from VAD's "
    "cv2 rasterisation by one boundary cell. They are shown for context only and take no "
    "part in the bold or significance marks."
)

Value = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Row(_Strict):
    label: str | None = None
    group: str | None = None
    target: Literal["none", "scene_graph", "caption"]
    lambda_sg: Value
    lambda_temp: Value
    l2: Annotated[list[Value], Field(min_length=4, max_length=4)] | None = None
    collision: Annotated[list[Value], Field(min_length=4, max_length=4)] | None = None
    l2_avg: Value | None = None
    collision_avg: Value | None = None

    @model_validator(mode="after")
    def _some_values(self) -> "_Row":
        if not any(v is not None for v in (self.l2, self.collision, self.l2_avg, self.collision_avg)):
            raise ValueError("a row needs l2/collision (4 horizons) or l2_avg/collision_avg")
        if self.l2 is not None and self.l2_avg is not None:
            raise ValueError("give l2 (all horizons) or l2_avg, not both")
        if self.collision is not None and self.collision_avg is not None:
            raise ValueError("give collision (all horizons) or collision_avg, not both")
        return self

    def metrics(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for name in ("l2", "collision"):
            seq = getattr(self, name)
            if seq is not None:
                out.update({f"{name}_{h}": float(v) for h, v in zip(HORIZONS, seq)})
            avg = getattr(self, f"{name}_avg")
            if avg is not None:
                out[f"{name}_avg"] = float(avg)
        return out


class _Table(_Strict):
    caption: str
    rows: Annotated[list[_Row], Field(min_length=1)]


class _File(_Strict):
    paper: str
    citation: str
    dataset: str
    metric: str
    encoder: str | None = None
    tables: dict[str, _Table]


def setting_key(target: str, lambda_sg: float, lambda_temp: float) -> tuple[str, float, float]:
    """The identity of a setting as the paper states it. All-zero lambdas are the baseline
    whatever the target names (as in the grid's canonical form)."""
    lsg, ltemp = round(float(lambda_sg), 9), round(float(lambda_temp), 9)
    if lsg == 0 and ltemp == 0:
        return ("none", 0.0, 0.0)
    return (str(target), lsg, ltemp)


@dataclass(frozen=True)
class PaperTable:
    name: str
    caption: str
    rows: tuple[tuple[tuple[str, float, float], str | None, dict[str, float]], ...]  # (setting, label, metrics)

    def lookup(self, target: str, lambda_sg: float, lambda_temp: float) -> dict[str, float] | None:
        key = setting_key(target, lambda_sg, lambda_temp)
        for k, _, values in self.rows:
            if k == key:
                return dict(values)
        return None


@dataclass(frozen=True)
class PaperValues:
    paper: str
    citation: str
    dataset: str
    metric: str
    encoder: str | None
    tables: dict[str, PaperTable]


def parse_paper_values(text: str, name: str = PAPER_VALUES_FILE) -> PaperValues:
    """Validate the YAML text of a paper-values file (InputError naming the key on a problem)."""
    try:
        data: Any = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise InputError(f"{name}: invalid YAML: {e}") from None
    try:
        f = _File.model_validate(data)
    except ValidationError as e:
        first = e.errors(include_url=False)[0]
        where = ".".join(str(p) for p in first["loc"])
        raise InputError(f"{name}: {where}: {first['msg']}") from None
    tables: dict[str, PaperTable] = {}
    for tname, t in f.tables.items():
        rows = []
        seen: set[tuple[str, float, float]] = set()
        for i, r in enumerate(t.rows):
            key = setting_key(r.target, r.lambda_sg, r.lambda_temp)
            if key in seen:
                raise InputError(f"{name}: tables.{tname}.rows.{i}: the setting {key} is listed twice")
            seen.add(key)
            values = r.metrics()
            unknown = set(values) - set(METRIC_KEYS)
            assert not unknown, unknown  # the schema only builds known keys
            rows.append((key, r.label, values))
        tables[tname] = PaperTable(tname, t.caption, tuple(rows))
    return PaperValues(f.paper, f.citation, f.dataset, f.metric, f.encoder, tables)


def load_paper_values() -> PaperValues:
    """The packaged sweep/report/paper_values.yaml."""
    text = resources.files("sweep.report").joinpath(PAPER_VALUES_FILE).read_text(encoding="utf-8")
    return parse_paper_values(text)


def paper_values_for(paper: str | None) -> PaperValues | None:
    """The published values of the paper a grid names (None: the grid names none, or another)."""
    if not paper:
        return None
    values = load_paper_values()
    return values if values.paper == paper else None
