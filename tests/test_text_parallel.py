"""Embedding in several processes, and the encoders of their own (int8, reduced dtypes)."""

from __future__ import annotations

import importlib.util
import os
import sys
import time
import types

import numpy as np
import pytest

from model.config import RunConfig, TextConfig
from model.errors import InputError
from model.prepare import check_local_inputs, preparation_key
from model.text import encoder as encoder_module
from model.text import load_encoder
from model.text.parallel import CPUS_ENV, MIN_TEXTS_PER_PROCESS, PROCESSES_ENV, embedding_processes
from sweep.grid.canonical import canonical_config, run_id_for

HAS_ONNX = all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))


def _texts(n: int) -> list[str]:
    """Short scene-graph-like texts of many token counts, so batches differ in length."""
    rels = ["near", "very_near", "in_direct_front_of", "to_left_of", "oncoming", "fully_visible"]
    return [f"car_{i} moving " + " ".join(rels[: 1 + i % len(rels)]) + " ego" + " pedestrian_0 parked ego" * (i % 3)
            for i in range(n)]


@pytest.fixture(scope="module")
def minilm():
    return load_encoder(TextConfig(batch_size=4), device="cpu")


def test_processes_give_the_vectors_of_one_process_in_input_order(minilm):
    texts = _texts(30)
    one = minilm.encode(texts, processes=1)
    seen: list[tuple[str, int, int]] = []
    two = minilm.encode(texts, processes=2, on_progress=lambda *a: seen.append(a))
    assert two.shape == (30, 384)
    assert float((one * two).sum(1).min()) > 1 - 1e-5
    # Row i is text i: the same as embedding each text alone.
    alone = np.stack([minilm.encode([t], processes=1)[0] for t in texts[:: 7]])
    assert float((alone * two[:: 7]).sum(1).min()) > 1 - 1e-5
    # The counts move batch by batch (8 batches of at most 4) up to the total.
    counts = [done for stage, done, total in seen]
    assert {stage for stage, *_ in seen} == {"embeddings"} and {t for *_, t in seen} == {30}
    assert counts[0] == 0 and counts[-1] == 30 and counts == sorted(counts) and len(counts) == 9


def test_kept_processes_start_once_and_end_with_the_block_or_a_failure(minilm):
    from model.text import parallel

    first, second = _texts(24), _texts(40)[24:]
    with parallel.kept_processes():
        a = minilm.encode(first, processes=2)
        ((_, pool),) = parallel._kept.values()
        pids = set(pool._processes)
        b = minilm.encode(second, processes=2)
        assert [p for _, p in parallel._kept.values()] == [pool] and set(pool._processes) == pids and len(pids) == 2
        with pytest.raises(ValueError, match="NoneType"):  # the batch fails in its process
            parallel.encode_batches(minilm, [["a car"], [None]], 2, lambda i, v: None)
        assert parallel._kept == {}  # a failure ends the kept processes at once
    assert parallel._kept is None
    # After a failure the processes are told to end, not waited for: they go within seconds.
    deadline = time.monotonic() + 30
    while any(_alive(pid) for pid in pids):
        assert time.monotonic() < deadline, f"embedding processes {pids} still alive"
        time.sleep(0.1)
    assert float((a * minilm.encode(first, processes=1)).sum(1).min()) > 1 - 1e-5
    assert float((b * minilm.encode(second, processes=1)).sum(1).min()) > 1 - 1e-5


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_how_many_processes(monkeypatch):
    monkeypatch.delenv(PROCESSES_ENV, raising=False)
    monkeypatch.delenv(CPUS_ENV, raising=False)
    assert embedding_processes(MIN_TEXTS_PER_PROCESS - 1, 4) == 1  # too few texts to pay for a process
    monkeypatch.setenv(CPUS_ENV, "1")
    assert embedding_processes(100 * MIN_TEXTS_PER_PROCESS, 400) == 1  # the cores granted
    monkeypatch.setenv(PROCESSES_ENV, "3")
    assert embedding_processes(10, 2) == 2  # never more than the batches
    assert embedding_processes(10, 8) == 3
    for bad in ("0", "two"):
        monkeypatch.setenv(PROCESSES_ENV, bad)
        with pytest.raises(InputError, match=PROCESSES_ENV):
            embedding_processes(10, 8)


@pytest.fixture
def onnx_importable(monkeypatch):
    """onnxruntime and onnx importable: the real ones, or empty stand-ins where the extra is not
    installed (building the encoder's identity needs no more than that they import)."""
    if not HAS_ONNX:
        for name in ("onnxruntime", "onnx"):
            monkeypatch.setitem(sys.modules, name, types.ModuleType(name))


def test_int8_is_an_encoder_of_its_own(onnx_importable, minilm):
    int8 = load_encoder(TextConfig(encoder="minilm-int8"), device="cpu")
    assert int8.key.startswith("minilm-int8-all-MiniLM-L6-v2-384d-256t-i8-") and int8.key != minilm.key
    assert int8.dim == minilm.dim and int8.max_tokens == minilm.max_tokens
    fp32 = RunConfig.from_dict({"target": "scene_graph", "lambda_sg": 0.1})
    int8_cfg = RunConfig.from_dict({"target": "scene_graph", "lambda_sg": 0.1, "text": {"encoder": "minilm-int8"}})
    assert run_id_for(canonical_config(fp32.to_dict())) != run_id_for(canonical_config(int8_cfg.to_dict()))
    assert preparation_key(fp32) != preparation_key(int8_cfg)
    with pytest.raises(InputError, match="text.dtype.*minilm-int8"):
        load_encoder(TextConfig(encoder="minilm-int8", dtype="float32"), device="cpu")


def test_int8_without_onnxruntime_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime raises ImportError
    with pytest.raises(InputError, match=r"minilm-int8.*onnxruntime.*pip install 'sgsweep\[onnx\]'"):
        load_encoder(TextConfig(encoder="minilm-int8"), device="cpu")
    # The preparation's first check lists it with any other missing input, before any work.
    cfg = RunConfig.from_dict({"target": "caption", "lambda_sg": 0.1, "text": {"encoder": "minilm-int8"}})
    with pytest.raises(InputError, match=r"missing local inputs: .*minilm-int8.*onnxruntime"):
        check_local_inputs(cfg)


def test_reduced_dtype_on_a_cpu_without_it_is_refused(monkeypatch, minilm):
    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx2", "fma"})
    with pytest.raises(InputError, match="bfloat16.*avx512_bf16 nor amx_bf16.*minilm-int8"):
        load_encoder(TextConfig(dtype="bfloat16"), device="cpu")
    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx2", "amx_bf16"})
    bf16 = load_encoder(TextConfig(dtype="bfloat16"), device="cpu")
    assert "-bf16-" in bf16.key and bf16.key != minilm.key


@pytest.mark.skipif(not HAS_ONNX, reason="the onnx extra (onnxruntime, onnx) is not installed")
def test_int8_vectors_are_close_to_float32_and_the_same_in_processes(minilm):
    int8 = load_encoder(TextConfig(encoder="minilm-int8", batch_size=4), device="cpu")
    texts = _texts(12)
    one = int8.encode(texts, processes=1)
    two = int8.encode(texts, processes=2)
    assert float((one * two).sum(1).min()) > 1 - 1e-5
    assert float((one * minilm.encode(texts, processes=1)).sum(1).min()) > 0.97
