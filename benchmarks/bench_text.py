"""Throughput of the default text encoder (all-MiniLM-L6-v2) on scene-graph texts, on this CPU.

    python benchmarks/bench_text.py [--texts 256] [--threads 1 2] [--processes N] [--batch-size 32]
        [--min-tokens 60] [--max-tokens 200] [--frames 4000] [--no-int8] [--no-bf16]
        [--study grid.yaml [--no-study-before]]

Builds random traffic scenes (3..14 actors), serialises them with the project's scene-graph
serialisers (structured statements and captions), keeps texts of --min-tokens..--max-tokens
word pieces, and times `TextEncoder.encode` side by side:

- float32 as the preparation runs it (the linear layers on oneDNN with bias and GELU fused,
  model/text/fused_linear.py, where this torch has the op on this CPU) in one process at each
  of --threads threads, and on torch's BLAS (MKL), the path before, on one thread;
- both in --processes processes of one thread each (default: one per core the preparation may
  use, model.text.parallel.allowed_cores), as the preparation embeds; the rate is given with
  and without the processes' start-up (imports and model loading, paid once per target);
- the int8 encoder (`text.encoder: minilm-int8`, ONNX Runtime) in one process of one thread
  and in --processes processes, where onnxruntime is installed, with its cosine to float32;
- `text.dtype: bfloat16` the same two ways, where the CPU has avx512_bf16 or amx_bf16.

Each rate is set against float32 matmul peaks measured in this process right before: the
better of torch.mm (torch's BLAS) and oneDNN's product at the same thread count ("own"), and
the sum of every core's one-thread peak (the one-thread peak x --processes), the ceiling for a
matmul-bound job on all of them; the share of the summed BLAS peak is printed beside it, since
on a CPU where MKL does not reach the CPU's rate (AMD with AVX-512) the two differ twofold. The
FLOPs are counted once with torch.utils.flop_counter over the same texts and batches (padding
included) on the BLAS path, whose products it sees, with the CPU's attention kernel added;
the int8 path's rate is in those float32-equivalent FLOPs. Timings on a shared machine are
noisy: the load average is printed with them, and so is each path's rate per
CPU-second it was given (this process's CPU time, or its embedding processes' less their
start-up, measured on a separate start), which the load does not scale down: where the
scheduler shares the CPU between sessions (Linux's autogroup), a session of several
processes gets no more of a busy machine than a session of one.

--study GRID additionally times the whole shared preparation of a grid (synthetic world,
cache, texts, every target's embeddings) in a fresh temporary results folder, stage by stage,
then again with float32 on torch's BLAS (--no-study-before leaves that out).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import multiprocessing
import os
import platform
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode, register_flop_formula, sdpa_flop_count
from machine_info import cpu_model, matmul_gflops, matmul_peaks

from model.config import SceneGraphConfig, TextConfig
from model.data.records import Box
from model.scene_graph import frame_texts
from model.text import load_encoder
from model.text.encoder import cpu_runs_in_hardware
from model.text.parallel import allowed_cores


# torch's counter knows the CUDA attention kernels only; BERT's attention on the CPU is this one,
# whose FLOPs (QK^T and PV) it would leave out: about a tenth of MiniLM's on 256 word pieces.
@register_flop_formula(torch.ops.aten._scaled_dot_product_flash_attention_for_cpu)
def _cpu_attention_flops(query_shape, key_shape, value_shape, *args, **kwargs) -> int:
    return sdpa_flop_count(query_shape, key_shape, value_shape)


CLASSES = (
    ("vehicle.car", "car", (4.5, 1.9, 1.6), "vehicle"),
    ("vehicle.truck", "truck", (8.0, 2.5, 3.2), "vehicle"),
    ("vehicle.bus.rigid", "bus", (11.0, 2.9, 3.4), "vehicle"),
    ("human.pedestrian.adult", "pedestrian", (0.7, 0.7, 1.8), "pedestrian"),
    ("vehicle.bicycle", "bicycle", (1.8, 0.6, 1.3), "cycle"),
    ("vehicle.motorcycle", "motorcycle", (2.1, 0.8, 1.5), "cycle"),
)
ATTRIBUTES = {
    "vehicle": ("vehicle.moving", "vehicle.stopped", "vehicle.parked"),
    "pedestrian": ("pedestrian.moving", "pedestrian.standing"),
    "cycle": ("cycle.with_rider", "cycle.without_rider"),
}


def random_boxes(rng: np.random.Generator, n: int) -> list[Box]:
    boxes = []
    for i in range(n):
        category, cls, (length, width, height), group = CLASSES[rng.integers(len(CLASSES))]
        r, bearing = rng.uniform(2.0, 40.0), rng.uniform(-math.pi, math.pi)
        yaw = rng.choice([0.0, math.pi, math.pi / 2]) + rng.normal(0, 0.1)
        speed = rng.choice([0.0, rng.uniform(1.0, 12.0)])
        boxes.append(
            Box(
                instance_token=f"inst{i:03d}",
                category=category,
                detection_class=cls,
                x=r * math.cos(bearing),
                y=r * math.sin(bearing),
                z=0.0,
                length=length,
                width=width,
                height=height,
                yaw=float(yaw),
                vx=float(speed * math.cos(yaw)),
                vy=float(speed * math.sin(yaw)),
                attributes=(str(rng.choice(ATTRIBUTES[group])),),
                visibility=int(rng.integers(1, 5)),
                num_lidar_pts=int(rng.integers(1, 200)),
            )
        )
    return boxes


def scene_graph_texts(n: int, tokenizer, lo: int, hi: int, seed: int = 0) -> tuple[list[str], np.ndarray]:
    rng = np.random.default_rng(seed)
    cfg = SceneGraphConfig()
    texts: list[str] = []
    lengths: list[int] = []
    for _ in range(200 * n):
        if len(texts) >= n:
            break
        pair = frame_texts(random_boxes(rng, int(rng.integers(3, 15))), cfg)
        for text in pair.values():
            k = len(tokenizer(text, add_special_tokens=False, truncation=False, verbose=False)["input_ids"])
            if lo <= k <= hi and len(texts) < n:
                texts.append(text)
                lengths.append(k)
    if len(texts) < n:
        raise SystemExit(f"only {len(texts)} texts of {lo}..{hi} word pieces were generated")
    return texts, np.asarray(lengths)


def children_cpu_s() -> float:
    """CPU seconds of this process's ended children (the embedding processes, once shut down)."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _one_thread_matmul(start, library: str) -> float:
    torch.set_num_threads(1)
    start.wait()
    return matmul_gflops(repeats=20, library=library)


def concurrent_peak(processes: int, library: str) -> float:
    """The summed fp32 matmul rate of `processes` one-thread processes running at once: what the
    cores deliver together, which is less than the sum of their peaks alone where they share a
    physical core, its caches or the memory bandwidth (a VM's vCPUs may)."""
    ctx = multiprocessing.get_context("spawn")
    with ctx.Manager() as manager, ProcessPoolExecutor(processes, mp_context=ctx) as pool:
        start = manager.Barrier(processes)
        return sum(pool.map(_one_thread_matmul, [start] * processes, [library] * processes))


def timed_encode(encoder, texts: list[str], processes: int) -> tuple[float, float, float]:
    """(seconds in all, seconds after the first batch came back, CPU seconds of the embedding
    processes less their start-up) for embedding `texts` in `processes` processes; the second
    leaves out the processes' start-up, and the texts of that first batch."""
    # A start of the same processes on one short text each: what starting them costs in CPU.
    before = children_cpu_s()
    encoder.encode(["ego no_actors_nearby"] * (encoder.batch_size * (processes - 1) + 1), processes=processes)
    start_up_cpu = children_cpu_s() - before
    first: list[float] = []
    before = children_cpu_s()
    t = time.perf_counter()
    encoder.encode(texts, processes=processes,
                   on_progress=lambda stage, done, total: first.append(time.perf_counter()) if done and not first else None)
    end = time.perf_counter()
    return end - t, end - first[0], children_cpu_s() - before - start_up_cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--texts", type=int, default=256, help="texts timed per configuration")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts of the one-process path")
    parser.add_argument("--processes", type=int, default=None, help="processes of the new path (default: one per allowed core)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--min-tokens", type=int, default=60)
    parser.add_argument("--max-tokens", type=int, default=200)
    parser.add_argument("--frames", type=int, default=4000, help="frames of the study to estimate for")
    parser.add_argument("--int8", action=argparse.BooleanOptionalAction, default=None,
                        help="time the int8 encoder too (default: where onnxruntime is installed)")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                        help="time text.dtype bfloat16 too (default: where the CPU has avx512_bf16 or amx_bf16)")
    parser.add_argument("--study", type=Path, default=None, help="also time the whole preparation of this grid")
    parser.add_argument("--study-before", action=argparse.BooleanOptionalAction, default=True,
                        help="time --study's preparation a second time with float32 on torch's BLAS, as before "
                             "the fused oneDNN layers (where those are used)")
    args = parser.parse_args()
    processes = args.processes or allowed_cores()

    t0 = time.perf_counter()
    encoder = load_encoder(TextConfig(batch_size=args.batch_size), device="cpu")
    tokenizer = encoder._load().tokenizer
    load_s = time.perf_counter() - t0
    texts, lengths = scene_graph_texts(args.texts + args.batch_size, tokenizer, args.min_tokens, args.max_tokens)
    warmup, timed, timed_len = texts[: args.batch_size], texts[args.batch_size :], lengths[args.batch_size :]

    print(f"machine: {platform.node()}  nproc {os.cpu_count()}  cpu {cpu_model()}  "
          f"torch {torch.__version__}  default torch threads {torch.get_num_threads()}  "
          f"allowed cores {allowed_cores()}  load avg {os.getloadavg()[0]:.1f}")
    print(f"encoder: {encoder.key}  (load {load_s:.1f} s)  batch {args.batch_size}")
    print(f"texts: {len(timed)} scene-graph texts (structured + caption), word pieces "
          f"min {timed_len.min()} p50 {np.median(timed_len):.0f} mean {timed_len.mean():.0f} max {timed_len.max()}")
    cut = np.minimum(np.asarray(encoder.token_lengths(timed)), encoder.max_tokens)
    batches = [sorted(cut, reverse=True)[i : i + args.batch_size] for i in range(0, len(cut), args.batch_size)]
    padded = sum(max(b) * len(b) for b in batches)
    default_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    # FLOPs are counted on the BLAS path: FlopCounterMode sees aten's products, not oneDNN's op,
    # and the two compute the same products.
    plain = load_encoder(TextConfig(batch_size=args.batch_size), device="cpu")
    plain.fused_linears = False
    with FlopCounterMode(display=False) as counter:
        reference = plain.encode(timed, processes=1)
    gflop = counter.get_total_flops() / 1e9
    print(f"FLOPs: {gflop:.1f} GFLOP for the {len(timed)} texts ({gflop / len(timed):.2f} per text); "
          f"padded tokens {100 * (1 - cut.sum() / padded):.1f} % of the batches' tokens")
    peaks = matmul_peaks()
    one_thread_peak = peaks["best"]
    summed, summed_blas = one_thread_peak * processes, peaks["blas"] * processes
    library = "onednn" if peaks.get("onednn", 0.0) >= peaks["blas"] else "blas"
    together = concurrent_peak(processes, library)
    print(f"peaks: one thread {one_thread_peak:.1f} GFLOP/s (torch.mm, torch's BLAS: {peaks['blas']:.1f}; "
          f"oneDNN: {peaks.get('onednn', float('nan')):.1f}); {processes} cores' one-thread peaks summed "
          f"{summed:.1f} GFLOP/s (BLAS {summed_blas:.1f}); {processes} one-thread processes at once "
          f"{together:.1f} GFLOP/s together")
    study_texts = 2 * args.frames

    def line(label: str, dt: float, n: int, own_peak: float | None, cpu_s: float | None = None, extra: str = "") -> None:
        if n <= 0:  # a steady rate of texts after the first batch: none when there is one batch
            return
        rate, flops = n / dt, gflop * n / len(timed) / dt
        own = f"{100 * flops / own_peak:3.0f} % of own peak ({own_peak:5.1f})" if own_peak else " " * 26
        per_cpu = f"{gflop * n / len(timed) / cpu_s:5.1f} GFLOP/CPU-s" if cpu_s and cpu_s > 0 else " " * 17
        if " processes x " in label:
            extra = f"  {100 * flops / together:3.0f} % of the processes' peak at once{extra}"
        print(f"{label:<58} {rate:6.1f} texts/s  {flops:6.1f} GFLOP/s  {own}  {100 * flops / summed:3.0f} % of summed  "
              f"({100 * flops / summed_blas:3.0f} % of BLAS summed)  {per_cpu}  load {os.getloadavg()[0]:4.1f}  "
              f"-> {study_texts} texts: {study_texts / rate / 60:5.1f} min{extra}")

    print(f"{'path':<58} {'rate':>13}  {'FLOP rate':>14}  {'':26}  {'':13}  {'':23}  {'':17}  {'':9}  "
          f"study of {args.frames} frames x 2 targets")
    fused = encoder.fused_linears
    label = "oneDNN fused" if fused else "BLAS, no fused op here"
    for threads in args.threads:
        torch.set_num_threads(threads)
        encoder.encode(warmup, processes=1)
        peak = matmul_peaks()["best"]
        t, c = time.perf_counter(), time.process_time()
        vectors = encoder.encode(timed, processes=1)
        cos = (vectors * reference).sum(1)
        line(f"fp32 {label}: 1 process x {threads} thread(s)", time.perf_counter() - t, len(timed), peak,
             time.process_time() - c, f"  cosine to BLAS min {cos.min():.7f}" if fused else "")
    torch.set_num_threads(1)
    plain.encode(warmup, processes=1)
    t, c = time.perf_counter(), time.process_time()
    plain.encode(timed, processes=1)
    line("fp32 BLAS (before): 1 process x 1 thread", time.perf_counter() - t, len(timed), one_thread_peak,
         time.process_time() - c)
    torch.set_num_threads(default_threads)
    total, steady, cpu_s = timed_encode(encoder, timed, processes)
    line(f"fp32 {label} (now): {processes} processes x 1 thread", total, len(timed), None, cpu_s, "  (start-up included)")
    line(f"fp32 {label} (now): {processes} processes x 1 thread, steady", steady, len(timed) - args.batch_size, None)
    if fused:
        total, steady, cpu_s = timed_encode(plain, timed, processes)
        line(f"fp32 BLAS (before): {processes} processes x 1 thread", total, len(timed), None, cpu_s, "  (start-up included)")
        line(f"fp32 BLAS (before): {processes} processes x 1 thread, steady", steady, len(timed) - args.batch_size, None)

    want_int8 = args.int8 if args.int8 is not None else all(
        __import__("importlib").util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))

    def reduced(name: str, encoder) -> None:
        """A reduced-precision encoder in one process of one thread, with its cosine to float32's
        vectors, then in the preparation's processes."""
        torch.set_num_threads(1)
        encoder.threads = 1
        encoder.encode(warmup, processes=1)
        t, c = time.perf_counter(), time.process_time()
        vectors = encoder.encode(timed, processes=1)
        cos = (vectors * reference).sum(1)
        line(f"{name}: 1 process x 1 thread", time.perf_counter() - t, len(timed), one_thread_peak,
             time.process_time() - c, f"  cosine to fp32 min {cos.min():.4f} mean {cos.mean():.4f}")
        torch.set_num_threads(default_threads)
        total, steady, cpu_s = timed_encode(encoder, timed, processes)
        line(f"{name}: {processes} processes x 1 thread", total, len(timed), None, cpu_s, "  (start-up included)")
        line(f"{name}: {processes} processes x 1 thread, steady", steady, len(timed) - args.batch_size, None)

    if want_int8:
        int8 = load_encoder(TextConfig(encoder="minilm-int8", batch_size=args.batch_size), device="cpu")
        t = time.perf_counter()
        int8._before_processes()
        print(f"int8: {int8.key}  (ONNX export, fusion and quantisation {time.perf_counter() - t:.1f} s)")
        reduced("int8", int8)

    want_bf16 = args.bf16 if args.bf16 is not None else cpu_runs_in_hardware("bfloat16")
    if want_bf16:
        bf16 = load_encoder(TextConfig(dtype="bfloat16", batch_size=args.batch_size), device="cpu")
        print(f"bf16: {bf16.key}")
        reduced("bf16", bf16)

    if args.study is not None:
        time_study(args.study)
        if fused and args.study_before:
            time_study(args.study, blas=True)
    return 0


def time_study(grid: Path, *, blas: bool = False) -> None:
    """The whole shared preparation of `grid`, as `sweep run` makes it, in a fresh folder.
    blas: MiniLM's float32 layers on torch's BLAS instead of oneDNN (the path before them)."""
    from unittest import mock

    from model.config import RunConfig
    from model.prepare import prepare, preparation_key
    from sweep.grid.expand import expand
    from sweep.grid.loading import load_grid

    groups: dict[str, tuple[RunConfig, set[str]]] = {}
    for run in expand(load_grid(grid)):
        cfg = RunConfig.from_dict(run.config)
        groups.setdefault(preparation_key(cfg), (cfg, set()))[1].add(cfg.target)
    stages: dict[str, list[float]] = {}  # stage -> [first report, last report, total]
    embedding_rounds = 0

    def on_progress(stage: str, done: int, total: int) -> None:
        nonlocal embedding_rounds
        now = time.perf_counter()
        key = stage if stage != "embeddings" else f"embeddings {embedding_rounds + 1}"
        if done == 0:
            stages[key] = [now, now, total]
        else:
            stages[key][1] = now
            if stage == "embeddings" and done == total:
                embedding_rounds += 1

    print(f"study {grid}{' (float32 on BLAS, before)' if blas else ''}: {len(groups)} preparation(s); "
          f"load avg {os.getloadavg()[0]:.1f}")
    # The encoder decides on its layers when this process loads it (for the token counts),
    # before any embedding process starts, and hands the decision to them.
    unfused = mock.patch("model.text.fused_linear.available", return_value=False) if blas else contextlib.nullcontext()
    with tempfile.TemporaryDirectory(prefix="bench-text-study-") as tmp, unfused:
        t = time.perf_counter()
        for cfg, targets in groups.values():
            prepare(cfg, Path(tmp), progress=False, targets=sorted(targets), on_progress=on_progress)
        whole = time.perf_counter() - t
    for stage, (start, end, total) in stages.items():
        print(f"  {stage:<14} {total:6d} in {end - start:6.1f} s")
    print(f"  whole preparation {whole:.1f} s = {whole / 60:.1f} min  load avg {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    sys.exit(main())
