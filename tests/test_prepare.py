"""The shared preparation (model/prepare.py): texts per frame, embeddings, idempotence, locking."""

from __future__ import annotations

import hashlib
import json
import threading

import numpy as np
import pytest

import model.data.cache
import model.prepare
import model.scene_graph
import model.text
from model.config import RunConfig
from model.errors import InputError
from model.prepare import TARGET_TYPES, prepare, preparation_key, scene_graph_key
from model.scene_graph import frame_texts
from model.text.encoder import TextEncoder
from train_fakes import FakeCache


class FakeEncoder(TextEncoder):
    """Deterministic vectors from a text's hash; a "token" is a word."""

    def __init__(self, dim: int = 8, max_tokens: int = 10_000):
        self.key = f"fake-{dim}d-{max_tokens}t"
        self.dim = dim
        self.max_tokens = max_tokens
        self.batch_size = 16
        self.encoded = 0

    def token_lengths(self, texts: list[str]) -> list[int]:
        return [len(t.split()) + 2 for t in texts]

    def _encode_batch(self, texts: list[str]) -> np.ndarray:
        self.encoded += len(texts)
        seeds = [int(hashlib.sha256(t.encode()).hexdigest()[:8], 16) for t in texts]
        return np.stack([np.random.default_rng(s).normal(size=self.dim) for s in seeds]).astype(np.float32)


@pytest.fixture
def world(tmp_path, monkeypatch):
    cache = FakeCache(tmp_path / "cache" / "fake", scenes=2, frames_per_scene=6)
    encoder = FakeEncoder()
    counts = {"frame_texts": 0, "load_encoder": 0}

    def counted_frame_texts(boxes, cfg):
        counts["frame_texts"] += 1
        return frame_texts(boxes, cfg)

    def fake_load_encoder(cfg, **kw):
        counts["load_encoder"] += 1
        return encoder

    monkeypatch.setattr(model.data.cache, "prepare_cache", lambda data, results_dir, progress=True, on_progress=None: cache)
    monkeypatch.setattr(model.scene_graph, "frame_texts", counted_frame_texts)
    monkeypatch.setattr(model.text, "load_encoder", fake_load_encoder)
    return cache, encoder, counts


def test_baseline_preparation_writes_both_texts_and_no_embeddings(world, tmp_path):
    cache, encoder, counts = world
    data = prepare(RunConfig(), tmp_path, progress=False)
    assert data.embeddings == {} and counts["load_encoder"] == 0
    texts = data.texts()
    assert set(texts) == set(TARGET_TYPES)
    cfg = RunConfig().scene_graph
    for i in (0, 5, cache.n - 1):
        assert texts["scene_graph"][i] == frame_texts(cache.boxes(i), cfg)["scene_graph"]
        assert texts["caption"][i] == frame_texts(cache.boxes(i), cfg)["caption"]
    assert data.texts_path == cache.root / "texts" / f"{scene_graph_key(cfg)}.json"
    assert data.embeddings_for("none") is None
    with pytest.raises(InputError, match="not prepared"):
        data.embeddings_for("scene_graph")


def test_targets_prepare_the_embeddings_of_each_type(world, tmp_path):
    cache, encoder, counts = world
    data = prepare(RunConfig(), tmp_path, progress=False, targets=["scene_graph", "caption"])
    texts = data.texts()
    for target in TARGET_TYPES:
        z = data.embeddings_for(target)
        assert z.shape == (cache.n, encoder.dim)
        assert np.allclose(z, encoder.encode(texts[target]), atol=1e-6)
    assert not np.allclose(data.embeddings["scene_graph"], data.embeddings["caption"])
    # A run's own target is prepared without being asked for.
    cfg = RunConfig.from_dict({"target": "caption", "lambda_sg": 0.1})
    assert set(prepare(cfg, tmp_path, progress=False).embeddings) == {"caption"}


def test_second_call_reads_what_the_first_made(world, tmp_path):
    cache, encoder, counts = world
    prepare(RunConfig(), tmp_path, progress=False, targets=TARGET_TYPES)
    texts_file = next((cache.root / "texts").glob("*.json"))
    mtime = texts_file.stat().st_mtime_ns
    built, encoded = counts["frame_texts"], encoder.encoded
    data = prepare(RunConfig(), tmp_path, progress=False, targets=TARGET_TYPES)
    assert counts["frame_texts"] == built == cache.n
    assert encoder.encoded == encoded
    assert all(s.n_new == 0 for s in data.embedding_stats.values())
    assert texts_file.stat().st_mtime_ns == mtime


def test_a_new_scene_graph_configuration_gets_its_own_texts(world, tmp_path):
    cache, _, counts = world
    prepare(RunConfig(), tmp_path, progress=False)
    other = RunConfig.from_dict({"scene_graph": {"max_actors": 1}})
    prepare(other, tmp_path, progress=False)
    assert len(list((cache.root / "texts").glob("*.json"))) == 2
    assert counts["frame_texts"] == 2 * cache.n


def test_concurrent_callers_build_the_texts_once(world, tmp_path):
    cache, encoder, counts = world
    errors = []

    def call():
        try:
            prepare(RunConfig(), tmp_path, progress=False, targets=TARGET_TYPES)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=call) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert counts["frame_texts"] == cache.n
    distinct = {t for texts in prepare(RunConfig(), tmp_path, progress=False).texts().values() for t in texts}
    assert encoder.encoded == len(distinct)


def test_a_damaged_texts_file_is_rebuilt(world, tmp_path):
    cache, _, counts = world
    data = prepare(RunConfig(), tmp_path, progress=False)
    data.texts_path.write_text(json.dumps({"format": 1, "texts": {"scene_graph": ["x"]}}))
    data = prepare(RunConfig(), tmp_path, progress=False)
    assert counts["frame_texts"] == 2 * cache.n
    assert len(data.texts()["caption"]) == cache.n


def test_truncation_is_reported(world, tmp_path, monkeypatch, capsys):
    short = FakeEncoder(max_tokens=4)
    monkeypatch.setattr(model.text, "load_encoder", lambda cfg, **kw: short)
    data = prepare(RunConfig(), tmp_path, progress=False, targets=["scene_graph"])
    n = data.embedding_stats["scene_graph"].n_truncated
    assert n > 0
    assert f"{n} truncated at 4 tokens" in capsys.readouterr().err


def test_unknown_target_type_is_an_input_error(world, tmp_path):
    with pytest.raises(InputError, match="unknown target type 'graph'"):
        prepare(RunConfig(), tmp_path, progress=False, targets=["graph"])


def test_preparation_key_groups_runs_sharing_data_graphs_and_encoder():
    base = RunConfig()
    same = [
        RunConfig.from_dict({"target": "scene_graph", "lambda_sg": 0.1, "seed": 3}),
        RunConfig.from_dict({"train": {"epochs": 1}, "model": {"preset": "tiny"}}),
        RunConfig.from_dict({"text": {"batch_size": 7}}),
    ]
    different = [
        RunConfig.from_dict({"data": {"synthetic_scenes": 10}}),
        RunConfig.from_dict({"scene_graph": {"max_actors": 3}}),
        RunConfig.from_dict({"text": {"max_length": 64}}),
    ]
    assert all(preparation_key(c) == preparation_key(base) for c in same)
    assert all(preparation_key(c) != preparation_key(base) for c in different)
