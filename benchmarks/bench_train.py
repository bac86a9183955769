"""Training-step throughput of LAW per preset: samples/s, time split, peak memory.

Each preset runs in its own process (so that peak RSS is its own). A step is what
model.train does: gather a batch of (frame t, frame t+1) pairs from a memory-mapped uint8
image array, forward both frames, backward, clip, AdamW step. Data come from a temporary
memmap of random images at the preset's default input size, or (tiny, small) from the real
prepared cache given with --cache.

    python benchmarks/bench_train.py                     # tiny, small, one paper step; 1 thread
    python benchmarks/bench_train.py --presets small --batch-size 16 --cache results/cache/<key>
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine_info import cpu_model

SIZES = {"tiny": (64, 112), "small": (64, 112), "paper": (384, 640)}  # (height, width)


class _MemmapCache:
    """The fields of a PreparedCache that a training step reads, over a temporary memmap."""

    def __init__(self, folder: Path, n: int, height: int, width: int):
        rng = np.random.default_rng(0)
        path = folder / "images.npy"
        images = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=(n, 6, height, width, 3))
        for i in range(n):
            images[i] = rng.integers(0, 256, images.shape[1:], dtype=np.uint8)
        images.flush()
        del images
        self.images = np.load(path, mmap_mode="r")
        self.n = n
        self.ego_future = np.cumsum(rng.normal(size=(n, 6, 2)), axis=1).astype(np.float32)
        self.ego_future_mask = np.ones((n, 6), bool)
        self.command = rng.integers(0, 3, n)
        self.target_index = np.minimum(np.arange(n) + 3, n - 1)


def run_one(preset: str, steps: int, batch_size: int, threads: int, cache_dir: Path | None) -> dict:
    import torch

    from model.dataset import FramePairDataset
    from model.law import LossWeights, build_model, training_objective
    from model.presets import architecture

    torch.set_num_threads(threads)
    height, width = SIZES[preset]
    source = "random memmap"
    with tempfile.TemporaryDirectory() as tmp:
        cache = None
        if cache_dir is not None and preset != "paper":
            from model.data.cache import open_cache

            cache = open_cache(cache_dir, verify=False)
            height, width = cache.images.shape[2:4]
            source = f"prepared cache {cache_dir}"
        if cache is None:
            cache = _MemmapCache(Path(tmp), max(16, min(512, (steps + 2) * batch_size * 2)), height, width)
        indices = np.arange(cache.n) if not hasattr(cache, "indices") else cache.indices("train")
        dataset = FramePairDataset(cache, indices)
        torch.manual_seed(0)
        model = build_model(architecture(preset), height, width, 384)
        optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)  # as model.train
        weights = LossWeights(scene_graph=0.1)
        phases = dict.fromkeys(("data", "forward", "backward", "optimiser"), 0.0)
        order = np.random.default_rng(0).permutation(len(dataset))
        warmup = 1 if preset == "paper" else 2
        start_all = None
        for step in range(steps + warmup):
            if step == warmup:
                phases = dict.fromkeys(phases, 0.0)
                start_all = time.perf_counter()
                cpu_all = time.process_time()
            positions = order[(step * batch_size) % len(order):][:batch_size]
            t0 = time.perf_counter()
            batch = dataset.batch(positions)
            z = torch.nn.functional.normalize(torch.randn(len(positions), 384), dim=-1)
            batch.targets.scene_embedding, batch.targets.target_scene_embedding = z, z
            t1 = time.perf_counter()
            terms = training_objective(model, batch.images, batch.target_images, batch.targets, weights)
            t2 = time.perf_counter()
            optimiser.zero_grad(set_to_none=True)
            terms.total.backward()
            t3 = time.perf_counter()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
            optimiser.step()
            t4 = time.perf_counter()
            for k, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                phases[k] += dt
        total = time.perf_counter() - start_all
        cpu_total = time.process_time() - cpu_all
    return {
        "preset": preset,
        "input": f"{width}x{height}",
        "data_source": source,
        "batch_size": batch_size,
        "steps": steps,
        "threads": torch.get_num_threads(),
        "parameters_law": sum(p.numel() for p in model.law.parameters()),
        "samples_per_s": steps * batch_size / total,
        "step_ms": 1000 * total / steps,
        # Process CPU time per step: on a busy shared machine, closer than wall time to what
        # the step costs on a core of its own (with one thread).
        "step_cpu_ms": 1000 * cpu_total / steps,
        "split_ms": {k: 1000 * v / steps for k, v in phases.items()},
        "data_fraction": phases["data"] / total,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small", "paper"], choices=list(SIZES))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=20, help="timed steps for tiny/small (paper: 1)")
    parser.add_argument("--batch-size", type=int, default=16, help="pairs per step for tiny/small (paper: 1)")
    parser.add_argument("--cache", type=Path, help="a prepared cache folder (results/cache/<key>) for tiny/small")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        steps, batch = (1, 1) if args.one == "paper" else (args.steps, args.batch_size)
        print(json.dumps(run_one(args.one, steps, batch, args.threads, args.cache)))
        return 0

    import torch

    print(f"machine: {os.cpu_count()} CPUs ({cpu_model()}), torch {torch.__version__}, "
          f"threads per run {args.threads}, load average {os.getloadavg()[0]:.2f}")
    for preset in args.presets:
        cmd = [sys.executable, __file__, "--one", preset, "--threads", str(args.threads), "--steps", str(args.steps),
               "--batch-size", str(args.batch_size)]
        if args.cache:
            cmd += ["--cache", str(args.cache)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if out.returncode != 0:
            print(f"{preset}: failed\n{out.stderr}", file=sys.stderr)
            return 1
        r = json.loads(out.stdout.strip().splitlines()[-1])
        split = ", ".join(f"{k} {v:.1f}" for k, v in r["split_ms"].items())
        print(f"{r['preset']:>5}  {r['input']:>7}  batch {r['batch_size']}  {r['parameters_law'] / 1e6:.2f} M params  "
              f"{r['samples_per_s']:7.2f} samples/s  step {r['step_ms']:8.1f} ms ({split} ms; CPU {r['step_cpu_ms']:.1f} ms)  "
              f"data {100 * r['data_fraction']:.1f} %  peak RSS {r['peak_rss_mib']:.0f} MiB  [{r['data_source']}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
