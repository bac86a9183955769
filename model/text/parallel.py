"""Embedding in several processes of one thread each, one per core the preparation may use.

A transformer encoder of MiniLM's size computes little per operation on a small CPU, so the
threads of one process wait on each other between its many operations; one process per core,
each with one thread and its own copy of the model (90 MB), keeps every core computing
(benchmarks/bench_text.py times it against one process's threads).

The batches are the ones a single process would make (TextEncoder.encode), handed out one at
a time to whichever process is free, so each text meets exactly the same batch and padding
as before and the vectors differ from one process's only by floating-point summation order.

The processes are spawned, never forked: torch's and the tokenizer's thread pools do not
survive a fork, and the preparation may itself be a fork of the sweep's fork server. Starting
one (torch, sentence-transformers and the model) takes about 5 s, so within `kept_processes()`
(a preparation's targets) they start once and embed every target.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from model.errors import InputError

if TYPE_CHECKING:
    from model.text.encoder import TextEncoder

# Overrides the number of embedding processes (1: embed in this process, as before).
PROCESSES_ENV = "SGSWEEP_EMBED_PROCESSES"
# The cores a cluster engine granted this process (the name sweep.execution.slots sets).
CPUS_ENV = "SGSWEEP_CPUS"
# Starting a process (imports, loading the model) costs what embedding about a hundred texts
# does on one core: fewer texts than this per process are embedded in fewer processes.
MIN_TEXTS_PER_PROCESS = 128


def allowed_cores() -> int:
    """The cores the preparation may use: the threads torch would give it (OMP_NUM_THREADS,
    else the physical cores), within the affinity mask and $SGSWEEP_CPUS."""
    import torch

    n = torch.get_num_threads()
    try:
        n = min(n, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        pass
    granted = os.environ.get(CPUS_ENV, "")
    if granted.isdigit() and int(granted) > 0:
        n = min(n, int(granted))
    return max(1, n)


def embedding_processes(n_texts: int, n_batches: int) -> int:
    """How many processes embed `n_texts` texts in `n_batches` batches: $SGSWEEP_EMBED_PROCESSES
    where set, else one per allowed core with at least MIN_TEXTS_PER_PROCESS texts each; never
    more than there are batches."""
    raw = os.environ.get(PROCESSES_ENV, "").strip()
    if raw:
        if not raw.isdigit() or int(raw) < 1:
            raise InputError(f"${PROCESSES_ENV}: expected a positive integer, got {raw!r}")
        wanted = int(raw)
    else:
        wanted = min(allowed_cores(), n_texts // MIN_TEXTS_PER_PROCESS)
    return max(1, min(wanted, n_batches))


# The pools kept open within kept_processes(), by (id of the encoder, processes), each beside
# its encoder (which started it, and whose id must not be reused meanwhile); None outside it.
_kept: dict[tuple[int, int], tuple["TextEncoder", Any]] | None = None


@contextmanager
def kept_processes() -> Iterator[None]:
    """Within it, the embedding processes of an encoder stay up from one `encode` to the next,
    so that they start once; they end with it (or at once, on an error). Nested uses share the
    outermost one's processes."""
    global _kept
    if _kept is not None:
        yield
        return
    _kept = {}
    try:
        yield
    finally:
        pools, _kept = _kept, None
        for _encoder, pool in pools.values():
            pool.shutdown(wait=True, cancel_futures=True)


def encode_batches(encoder: "TextEncoder", batches: Sequence[list[str]], processes: int,
                   on_batch: Callable[[int, np.ndarray], None]) -> None:
    """Embed every batch in `processes` spawned processes of one thread each; on_batch(i, vectors)
    is called in this process as each batch comes back (in the order they finish)."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    # The same encoder object: its processes were started with its state (model, dtype, layers).
    key = (id(encoder), processes)
    pool = _kept[key][1] if _kept is not None and key in _kept else None
    if pool is None:
        pool = ProcessPoolExecutor(max_workers=processes, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_start_worker, initargs=(encoder,))
        if _kept is not None:
            _kept[key] = (encoder, pool)
    finished = False
    try:
        pending = {pool.submit(_encode, batch): i for i, batch in enumerate(batches)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                i = pending.pop(future)
                on_batch(i, future.result())
        finished = True
    except BrokenProcessPool as exc:
        raise RuntimeError(f"{encoder.key}: an embedding process died ({exc})") from exc
    finally:
        if _kept is None or not finished:
            # On an error or a stop the batches not started are dropped; those in flight end
            # with their process (seconds), which the interpreter waits for at exit.
            pool.shutdown(wait=finished, cancel_futures=not finished)
            if _kept is not None:
                _kept.pop(key, None)


_worker: Any = None


def _start_worker(encoder: "TextEncoder") -> None:
    global _worker
    os.environ["TOKENIZERS_PARALLELISM"] = "false"
    # One loading bar per process would only repeat the preparation's own.
    os.environ["HF_HUB_DISABLE_PROGRESS_BARS"] = "1"
    import torch
    from transformers.utils import logging as transformers_logging

    transformers_logging.disable_progress_bar()

    torch.set_num_threads(1)
    encoder.threads = 1
    _worker = encoder


def _encode(batch: list[str]) -> np.ndarray:
    return np.asarray(_worker._encode_batch(batch), dtype=np.float32)
