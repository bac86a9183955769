"""Throughput of `planning_metrics` (samples/s) on synthetic validation-like batches.

    python benchmarks/bench_metric.py [--n 6000] [--agents 30 60] [--repeats 3] [--seed 0]

Agents are cars, trucks and pedestrians within LAW's metric range (+-30 m ahead/behind,
+-15 m lateral), moving along their heading; plans are a noisy copy of a ground truth that
drives forward and curves, so that the bounding-box prefilter leaves realistic work.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from machine_info import cpu_model

from model.data.records import (
    AGENT_RANGE_X_M,
    AGENT_RANGE_Y_M,
    FUTURE_STEPS,
    KEYFRAME_INTERVAL_S,
)
from model.metrics import planning_metrics


def make_batch(rng: np.random.Generator, n: int, a: int):
    t_s = KEYFRAME_INTERVAL_S * np.arange(1, FUTURE_STEPS + 1)
    speed = rng.uniform(0.0, 15.0, (n, 1))
    curvature = rng.normal(0.0, 0.02, (n, 1))
    heading = curvature * speed * t_s
    gt = np.zeros((n, FUTURE_STEPS, 2))
    gt[..., 0] = speed * t_s * np.cos(heading / 2)
    gt[..., 1] = speed * t_s * np.sin(heading / 2)
    pred = gt + rng.normal(0.0, 0.3, gt.shape).cumsum(axis=1)

    kind = rng.choice(3, (n, a), p=[0.7, 0.1, 0.2])  # car, truck, pedestrian
    length = np.choose(kind, [rng.uniform(3.8, 5.2, (n, a)), rng.uniform(6.0, 12.0, (n, a)), np.full((n, a), 0.7)])
    width = np.choose(kind, [rng.uniform(1.7, 2.1, (n, a)), rng.uniform(2.3, 2.9, (n, a)), np.full((n, a), 0.7)])
    agent_speed = np.choose(kind, [rng.uniform(0, 14, (n, a)), rng.uniform(0, 10, (n, a)), rng.uniform(0, 1.5, (n, a))])
    yaw = rng.uniform(-np.pi, np.pi, (n, a))
    x0 = rng.uniform(-AGENT_RANGE_X_M, AGENT_RANGE_X_M, (n, a))
    y0 = rng.uniform(-AGENT_RANGE_Y_M, AGENT_RANGE_Y_M, (n, a))
    boxes = np.zeros((n, a, FUTURE_STEPS, 5), dtype=np.float32)
    boxes[..., 0] = x0[..., None] + (agent_speed * np.cos(yaw))[..., None] * t_s
    boxes[..., 1] = y0[..., None] + (agent_speed * np.sin(yaw))[..., None] * t_s
    boxes[..., 2] = length[..., None]
    boxes[..., 3] = width[..., None]
    boxes[..., 4] = yaw[..., None]
    mask = rng.random((n, a, FUTURE_STEPS)) < 0.9
    return pred.astype(np.float32), gt.astype(np.float32), boxes, mask


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=6000, help="samples per batch")
    parser.add_argument("--agents", type=int, nargs="+", default=[30, 60], help="agents per sample")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per setting (best is reported)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    threads = "unknown"
    try:
        import torch  # only to report its thread setting; the metric itself runs in numpy

        threads = str(torch.get_num_threads())
    except ImportError:
        pass
    print(f"machine: nproc={os.cpu_count()} cpu={cpu_model()!r} torch_threads={threads} numpy={np.__version__}")
    rng = np.random.default_rng(args.seed)
    for a in args.agents:
        batch = make_batch(rng, args.n, a)
        planning_metrics(*batch)  # warm-up
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            m = planning_metrics(*batch)
            times.append(time.perf_counter() - start)
        best, median = min(times), float(np.median(times))
        print(
            f"N={args.n} A={a}: best {best * 1e3:.1f} ms = {args.n / best:,.0f} samples/s "
            f"(median {args.n / median:,.0f} samples/s over {args.repeats}); "
            f"collision_3s={m['collision_3s']:.2f}% l2_3s={m['l2_3s']:.2f} m"
        )


if __name__ == "__main__":
    main()
