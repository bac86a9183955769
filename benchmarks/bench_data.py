"""Data pipeline timings: synthetic generation, cache build, cache read throughput.

    python benchmarks/bench_data.py [--scenes 10] [--reuse] [--results-dir results/bench-data]
    python benchmarks/bench_data.py --dataroot /data/nuscenes --version v1.0-mini   # a real root

Prints the machine (CPU model, cores, torch threads), the time to generate the default
synthetic world at the given scene count (or says it reused one, with --reuse), the time to
build its prepared cache from scratch, and how many frames per second random training
batches read from the cache (each frame with its world-model target frame, as training does).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine_info import cpu_model  # noqa: E402

from model.config import DataConfig  # noqa: E402
from model.data.cache import (  # noqa: E402
    SYNTHETIC_VERSION,
    cache_key,
    cache_key_fields,
    prepare_cache,
    synthetic_root_name,
)


def time_generation(data: DataConfig, root: Path, *, reuse: bool, workers: int | None) -> None:
    if reuse and (root / SYNTHETIC_VERSION / "_complete.json").is_file():
        print(f"generation: reused {root} (no timing)")
        return
    from model.data.synthetic import generate

    if root.exists():
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    generate(root, scenes=data.synthetic_scenes, seed=data.synthetic_seed,
             image_width=data.synthetic_image_width, image_height=data.synthetic_image_height,
             workers=workers, progress=False)
    gen_s = time.perf_counter() - t0
    print(f"generation: {data.synthetic_scenes} scenes at {data.synthetic_image_width}x"
          f"{data.synthetic_image_height} in {gen_s:.1f} s ({gen_s / data.synthetic_scenes:.2f} s/scene, "
          f"workers={workers or os.cpu_count()})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--results-dir", type=Path, default=Path("results/bench-data"))
    parser.add_argument("--reuse", action="store_true", help="reuse an existing synthetic world")
    parser.add_argument("--dataroot", type=Path, default=None, help="a nuScenes root instead of the synthetic world")
    parser.add_argument("--version", default="v1.0-mini", help="with --dataroot")
    parser.add_argument("--workers", type=int, default=None, help="image processes (default: all cores)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--batches", type=int, default=200)
    args = parser.parse_args()

    import torch

    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"machine: {cpu_model()}; os.cpu_count()={os.cpu_count()}, usable cores={affinity}, "
          f"torch threads={torch.get_num_threads()}")

    results = args.results_dir
    if args.dataroot is not None:
        data = DataConfig(source="nuscenes", dataroot=str(args.dataroot), version=args.version)
        root, version = args.dataroot.resolve(), args.version
        print(f"generation: none (nuScenes root {root}, {version})")
    else:
        data = DataConfig(synthetic_scenes=args.scenes, synthetic_seed=args.seed)
        root, version = (results / "data" / synthetic_root_name(data)).resolve(), SYNTHETIC_VERSION
        time_generation(data, root, reuse=args.reuse, workers=args.workers)

    from model.data.nuscenes_loader import load_frames

    t0 = time.perf_counter()
    n_loaded = len(load_frames(root, version, target_horizon=data.target_horizon, progress=False))
    print(f"loader: {n_loaded} frames (devkit import + open + records) in {time.perf_counter() - t0:.1f} s")

    key = cache_key(cache_key_fields(data, root, version))
    shutil.rmtree(results / "cache" / key, ignore_errors=True)
    t0 = time.perf_counter()
    cache = prepare_cache(data, results, progress=False, workers=args.workers)
    build_s = time.perf_counter() - t0
    size_mb = (cache.root / "images.npy").stat().st_size / 2**20
    print(f"cache build (loader included): {cache.n} frames x 6 cameras -> {data.image_width}x{data.image_height} in {build_s:.1f} s "
          f"({cache.n / build_s:.0f} frames/s, {6 * cache.n / build_s:.0f} images/s, "
          f"workers={args.workers or os.cpu_count()}); images.npy {size_mb:.1f} MiB")

    # Random batches as training reads them (model/dataset.py): frames t and their target
    # frames in one memmap read of the distinct rows, in file order, plus the targets.
    rng = np.random.default_rng(0)
    train = cache.indices("train")
    n_frames = 0
    t0 = time.perf_counter()
    for _ in range(args.batches):
        frames = rng.choice(train, size=args.batch_size, replace=len(train) < args.batch_size)
        target_frames = cache.target_index[frames]
        unique, inverse = np.unique(np.concatenate([frames, target_frames]), return_inverse=True)
        images = np.asarray(cache.images[unique])[inverse]
        targets = (cache.ego_future[frames], cache.ego_future_mask[frames], cache.command[frames],
                   cache.ego_future[target_frames], cache.ego_future_mask[target_frames])
        assert images.shape[0] == 2 * len(frames) and targets[0].shape == (len(frames), 6, 2)
        n_frames += len(frames)
    read_s = time.perf_counter() - t0
    print(f"cache read: {args.batches} random batches of {args.batch_size} frames (+ their target frames) "
          f"in {read_s:.2f} s = {n_frames / read_s:.0f} frames/s (page cache warm: just built)")


if __name__ == "__main__":
    main()
