"""Everything a run reads, built once and shared: data cache, per-frame texts, text embeddings.

`prepare(cfg, results_dir)` is idempotent and safe under concurrent callers:

1. the prepared data cache (model.data.cache.prepare_cache; its own file lock);
2. both serialised texts of every frame's scene graph ("scene_graph": subject-relation-object
   statements, "caption": prose), stored in `cache.root/texts/<scene-graph config hash>.json`,
   written atomically under a file lock;
3. the frozen text encoder's embedding z of each text, for the target type(s) asked for,
   through the shared embedding store `cache.root/embeddings/` (each distinct text embedded
   once ever; its own lock), then `text.target_transform` fitted on the train frames and
   stored in `cache.root/embeddings/transforms/` (model/text/target_transform.py).

A second call finds all three and only reads them. The orchestrator calls it once per
`preparation_key` (with `targets=` every type its sweep uses) before launching runs, so no
run prepares anything heavy.
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from filelock import FileLock

from model.atomic_file import write_atomic
from model.config import RunConfig, SceneGraphConfig, TextConfig
from model.errors import DataError, InputError
from model.progress import ProgressFn, report

TARGET_TYPES: tuple[str, ...] = ("scene_graph", "caption")
TEXTS_FORMAT = 1
# TextConfig fields that do not change an embedding (how many texts go through at once).
_TEXT_FIELDS_NOT_IN_KEY = ("batch_size",)


@dataclass
class PreparedData:
    """What a Dataset needs: the cache and, per target type asked for, z per frame [N, D]."""

    cache: Any  # model.data.cache.PreparedCache
    key: str  # preparation_key of the configuration
    texts_path: Path
    embeddings: dict[str, np.ndarray] = field(default_factory=dict)
    embedding_stats: dict[str, Any] = field(default_factory=dict)  # target type -> EmbeddingStats

    def embeddings_for(self, target: str) -> np.ndarray | None:
        """z for every frame of the cache for a target type; None for "none"."""
        if target == "none":
            return None
        if target not in self.embeddings:
            raise InputError(f"target {target!r} was not prepared (prepared: {', '.join(self.embeddings) or 'none'})")
        return self.embeddings[target]

    def texts(self) -> dict[str, list[str]]:
        return _read_texts(self.texts_path, self.cache)


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


def scene_graph_key(cfg: SceneGraphConfig) -> str:
    return _digest({"texts_format": TEXTS_FORMAT, "scene_graph": asdict(cfg)})


def _text_identity(cfg: TextConfig) -> dict[str, Any]:
    return {k: v for k, v in asdict(cfg).items() if k not in _TEXT_FIELDS_NOT_IN_KEY}


def preparation_key(cfg: RunConfig) -> str:
    """Equal for configurations sharing data, scene-graph and text-encoder settings."""
    plain = cfg.to_dict()
    text = {k: v for k, v in plain["text"].items() if k not in _TEXT_FIELDS_NOT_IN_KEY}
    return _digest({"data": plain["data"], "scene_graph": plain["scene_graph"], "text": text})


def _targets_needed(cfg: RunConfig, targets: Iterable[str] | None) -> list[str]:
    needed = set() if cfg.target == "none" else {cfg.target}
    for t in targets or ():
        if t == "none":
            continue
        if t not in TARGET_TYPES:
            raise InputError(f"targets: unknown target type {t!r} (known: none, {', '.join(TARGET_TYPES)})")
        needed.add(t)
    return [t for t in TARGET_TYPES if t in needed]


def check_local_inputs(cfg: RunConfig, *, text_encoder: bool = True) -> None:
    """InputError naming every local file or folder the configuration reads and that is missing.

    Checked before any work, so that a real run without its data says at once all it lacks
    (the dataset root, the backbone's weights, the text encoder's folder) instead of failing
    on the first of them after minutes of preparation.
    """
    missing = []
    if cfg.data.source == "nuscenes" and cfg.data.dataroot and cfg.data.version:
        tables = Path(cfg.data.dataroot).expanduser() / cfg.data.version
        if not tables.is_dir():
            missing.append(f"data.dataroot / data.version: no nuScenes tables at {tables}")
    if cfg.model.backbone_weights and not Path(cfg.model.backbone_weights).expanduser().is_file():
        missing.append(f"model.backbone_weights: no file at {Path(cfg.model.backbone_weights).expanduser()}")
    if text_encoder and cfg.text.encoder == "qwen3" and cfg.text.model_path \
            and not Path(cfg.text.model_path).expanduser().is_dir():
        missing.append(f"text.model_path: no Qwen3-Embedding folder at {Path(cfg.text.model_path).expanduser()}")
    if text_encoder and cfg.text.encoder == "minilm-int8":
        from model.text.encoder import require_onnx

        try:
            require_onnx()
        except InputError as exc:
            missing.append(str(exc))
    if missing:
        raise InputError("missing local inputs: " + "; ".join(missing))


def prepare(
    cfg: RunConfig,
    results_dir: Path,
    *,
    progress: bool = True,
    targets: Iterable[str] | None = None,
    on_progress: ProgressFn | None = None,
) -> PreparedData:
    """The data cache, both texts per frame, and z for cfg.target and every type in `targets`;
    on_progress is told how each stage advances (model.progress)."""
    from model.data.cache import prepare_cache

    cfg.validate()
    needed = _targets_needed(cfg, targets)
    check_local_inputs(cfg, text_encoder=bool(needed))
    results_dir = Path(results_dir)
    cache = prepare_cache(cfg.data, results_dir, progress=progress, on_progress=on_progress)
    texts_path = _ensure_texts(cache, cfg.scene_graph, progress=progress, on_progress=on_progress)
    data = PreparedData(cache=cache, key=preparation_key(cfg), texts_path=texts_path)
    if not needed:
        return data

    from model.text import embed_texts_cached, load_encoder
    from model.text.parallel import kept_processes
    from model.text.target_transform import fitted_target_transform

    encoder = load_encoder(cfg.text)
    texts = _read_texts(texts_path, cache)
    with kept_processes():  # the embedding processes start once for every target
        for target in needed:
            z, stats = embed_texts_cached(
                encoder, texts[target], cache.root / "embeddings", progress=progress, description=target,
                on_progress=on_progress,
            )
            transform, _ = fitted_target_transform(
                cfg.text.target_transform, z[cache.indices("train")], cache.root / "embeddings" / "transforms",
                encoder_key=encoder.key, target=target, whiten_epsilon=cfg.text.whiten_epsilon)
            data.embeddings[target] = transform(z)
            data.embedding_stats[target] = stats
            if progress or stats.n_truncated:
                # Truncation silently changes the target; say it even when asked to be quiet.
                print(
                    f"{target}: {stats.n_texts} texts ({stats.n_unique} distinct, {stats.n_new} newly embedded); "
                    f"{stats.n_truncated} truncated at {stats.max_tokens} tokens by {encoder.key}",
                    file=sys.stderr,
                )
    return data


# -- texts -------------------------------------------------------------------------------------


def _ensure_texts(cache: Any, sg: SceneGraphConfig, *, progress: bool, on_progress: ProgressFn | None = None) -> Path:
    folder = Path(cache.root) / "texts"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{scene_graph_key(sg)}.json"
    if _texts_ok(path, cache):
        return path
    with FileLock(str(path.with_suffix(".lock"))):
        if _texts_ok(path, cache):  # another process wrote it while we waited
            return path
        texts = _build_texts(cache, sg, progress=progress, on_progress=on_progress)
        payload = {
            "format": TEXTS_FORMAT,
            "cache_key": cache.key,
            "cache_build_id": getattr(cache, "build_id", None),
            "n": int(cache.n),
            "scene_graph_config": asdict(sg),
            "texts": texts,
        }
        write_atomic(path, json.dumps(payload))
    return path


def _build_texts(cache: Any, sg: SceneGraphConfig, *, progress: bool,
                 on_progress: ProgressFn | None = None) -> dict[str, list[str]]:
    from rich.progress import Progress

    from model.scene_graph import frame_texts

    out: dict[str, list[str]] = {t: [] for t in TARGET_TYPES}
    with Progress(disable=not (progress and sys.stderr.isatty()), transient=True) as bar:
        task = bar.add_task("Scene graphs and texts", total=cache.n)
        report(on_progress, "texts", 0, cache.n)
        for i in range(cache.n):
            texts = frame_texts(cache.boxes(i), sg)
            for t in TARGET_TYPES:
                out[t].append(texts[t])
            bar.advance(task)
            report(on_progress, "texts", i + 1, cache.n)
    return out


def _load_texts_file(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: unreadable texts file ({exc})") from exc


def _texts_ok(path: Path, cache: Any) -> bool:
    if not path.is_file():
        return False
    try:
        _check_texts(_load_texts_file(path), path, cache)
    except DataError:
        return False
    return True


def _check_texts(payload: dict, path: Path, cache: Any) -> None:
    texts = payload.get("texts") if isinstance(payload, dict) else None
    if (
        not isinstance(texts, dict)
        or payload.get("format") != TEXTS_FORMAT
        or payload.get("cache_key") != cache.key
        or payload.get("cache_build_id") != getattr(cache, "build_id", None)
        or any(not isinstance(texts.get(t), list) or len(texts[t]) != cache.n for t in TARGET_TYPES)
    ):
        raise DataError(f"{path}: texts do not match the prepared cache {cache.root}")


def _read_texts(path: Path, cache: Any) -> dict[str, list[str]]:
    payload = _load_texts_file(path)
    _check_texts(payload, path, cache)
    return payload["texts"]
