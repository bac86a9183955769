"""Throughput of the default text encoder (all-MiniLM-L6-v2) on scene-graph texts, on this CPU.

    python benchmarks/bench_text.py [--texts 256] [--threads 1 2] [--batch-size 32] [--frames 4000]

Builds random traffic scenes (3..14 actors), serialises them with the project's scene-graph
serialisers (structured statements and captions), keeps texts of 60..200 word pieces, and
times `TextEncoder.encode` at each thread count (after one warm-up batch). Prints the machine,
the token lengths and sentences/s, and what embedding a study of `--frames` frames x 2 target
types would take at that rate. Timings on a shared machine are noisy: the load average is
printed with them.

The FLOP rate is set against the fp32 matmul peak measured in the same process, on the same
thread count, right before each timing: the encoder's FLOPs are counted once with
torch.utils.flop_counter over the same texts and batches (padding included), beside the
share of padded tokens in those batches.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode
from machine_info import cpu_model, matmul_gflops

from model.config import SceneGraphConfig, TextConfig
from model.data.records import Box
from model.scene_graph import frame_texts
from model.text import load_encoder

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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--texts", type=int, default=256, help="texts timed per thread count")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--min-tokens", type=int, default=60)
    parser.add_argument("--max-tokens", type=int, default=200)
    parser.add_argument("--frames", type=int, default=4000, help="frames of the study to estimate for")
    args = parser.parse_args()

    t0 = time.perf_counter()
    encoder = load_encoder(TextConfig(batch_size=args.batch_size), device="cpu")
    tokenizer = encoder._load().tokenizer
    load_s = time.perf_counter() - t0
    texts, lengths = scene_graph_texts(args.texts + args.batch_size, tokenizer, args.min_tokens, args.max_tokens)
    warmup, timed, timed_len = texts[: args.batch_size], texts[args.batch_size :], lengths[args.batch_size :]

    print(f"machine: {platform.node()}  nproc {os.cpu_count()}  cpu {cpu_model()}  "
          f"torch {torch.__version__}  default torch threads {torch.get_num_threads()}")
    print(f"encoder: {encoder.key}  (load {load_s:.1f} s)  batch {args.batch_size}")
    print(f"texts: {len(timed)} scene-graph texts (structured + caption), word pieces "
          f"min {timed_len.min()} p50 {np.median(timed_len):.0f} mean {timed_len.mean():.0f} max {timed_len.max()}")
    cut = np.minimum(np.asarray(encoder.token_lengths(timed)), encoder.max_tokens)
    batches = [sorted(cut, reverse=True)[i : i + args.batch_size] for i in range(0, len(cut), args.batch_size)]
    padded = sum(max(b) * len(b) for b in batches)
    with FlopCounterMode(display=False) as counter:
        encoder.encode(timed)
    gflop = counter.get_total_flops() / 1e9
    print(f"FLOPs: {gflop:.1f} GFLOP for the {len(timed)} texts ({gflop / len(timed):.2f} per text); "
          f"padded tokens {100 * (1 - cut.sum() / padded):.1f} % of the batches' tokens")
    study_texts = 2 * args.frames
    for threads in args.threads:
        torch.set_num_threads(threads)
        encoder.encode(warmup)
        load_before = os.getloadavg()[0]
        peak = matmul_gflops()
        t = time.perf_counter()
        encoder.encode(timed)
        dt = time.perf_counter() - t
        rate = len(timed) / dt
        print(f"threads {threads}: {rate:6.1f} sentences/s  ({dt:.1f} s for {len(timed)})  {gflop / dt:.1f} GFLOP/s = "
              f"{100 * gflop / dt / peak:.0f} % of the matmul peak ({peak:.1f} GFLOP/s)  load avg {load_before:.1f}  "
              f"-> {study_texts} texts ({args.frames} frames x 2 targets): {study_texts / rate / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
