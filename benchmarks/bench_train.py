"""Training-step throughput of LAW per preset, against the CPU's fp32 matmul peak.

Each preset runs in its own process (so that peak RSS is its own). A step is what
model.train does: gather a batch of (frame t, frame t+1) pairs from a memory-mapped uint8
image array, forward both frames, backward, clip, AdamW step. Data come from a temporary
memmap of random images at the preset's default input size, or (tiny, small) from the real
prepared cache given with --cache.

The figure that compares across machines is the fraction of the matmul peak: in the same
process, on the same thread count, the benchmark times an fp32 1024x1024 matmul right before
each round of training steps, counts the step's FLOPs with torch.utils.flop_counter (both
frames, forward and backward), and divides. Rounds alternate peak and steps; the medians over
rounds are reported, so a burst of load on a shared machine moves both figures alike.

    python benchmarks/bench_train.py                     # tiny, small, one paper step; 1 thread
    python benchmarks/bench_train.py --presets small --json
    python benchmarks/bench_train.py --presets small --side-by-side 2   # two runs at once
    python benchmarks/bench_train.py --presets small --compare-with /tmp/old   # old tree vs this one
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np
from machine_info import cpu_model, matmul_gflops

SIZES = {"tiny": (64, 112), "small": (64, 112), "paper": (384, 640)}  # (height, width)
HERE = Path(__file__).resolve().parent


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
        # A forward camera on every view (the paper preset's petr3d embedding reads a calibration).
        k = np.array([[0.8 * width, 0, width / 2], [0, 0.8 * width, height / 2], [0, 0, 1]], np.float32)
        self.intrinsics = np.tile(k, (n, 6, 1, 1))
        self.camera_to_ego = np.tile(np.eye(4, dtype=np.float32), (n, 6, 1, 1))
        self.camera_to_ego[..., :3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)


def run_one(preset: str, steps: int, rounds: int, batch_size: int, threads: int, cache_dir: Path | None) -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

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
        order = np.random.default_rng(0).permutation(len(dataset))
        phases = dict.fromkeys(("data", "forward", "backward", "optimiser"), 0.0)

        def one_step(step: int, timed: bool, count_flops: bool = False) -> float:
            positions = order[(step * batch_size) % len(order):][:batch_size]
            t0 = time.perf_counter()
            batch = dataset.batch(positions)
            z = torch.nn.functional.normalize(torch.randn(len(positions), 384), dim=-1)
            batch.targets.scene_embedding, batch.targets.target_scene_embedding = z, z
            t1 = time.perf_counter()
            counter = FlopCounterMode(display=False) if count_flops else None
            with counter if counter is not None else nullcontext():
                # A tree from before camera calibrations (--compare-with) has no such fields.
                calibration = (batch.calibration, batch.target_calibration) if hasattr(batch, "calibration") else ()
                terms = training_objective(model, batch.images, batch.target_images, batch.targets, weights,
                                           *calibration)
                t2 = time.perf_counter()
                optimiser.zero_grad(set_to_none=True)
                terms.total.backward()
            t3 = time.perf_counter()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
            optimiser.step()
            t4 = time.perf_counter()
            if timed:
                for k, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                    phases[k] += dt
            return counter.get_total_flops() / len(positions) if counter is not None else 0.0

        # The first step counts FLOPs (slow: every op goes through the counter) and warms up.
        flop_per_sample = one_step(0, timed=False, count_flops=True)
        warmup = 0 if preset == "paper" else 2
        for step in range(1, 1 + warmup):
            one_step(step, timed=False)
        peaks, rates, wall, cpu = [], [], 0.0, 0.0
        step = 1 + warmup
        for _ in range(rounds):
            peaks.append(matmul_gflops())
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(steps):
                one_step(step, timed=True)
                step += 1
            dt = time.perf_counter() - t0
            wall, cpu = wall + dt, cpu + time.process_time() - c0
            rates.append(steps * batch_size / dt)
    peak, samples_per_s = statistics.median(peaks), statistics.median(rates)
    timed_steps = steps * rounds
    return {
        "preset": preset,
        "input": f"{width}x{height}",
        "data_source": source,
        "batch_size": batch_size,
        "steps": timed_steps,
        "rounds": rounds,
        "threads": torch.get_num_threads(),
        "parameters_law": sum(p.numel() for p in model.law.parameters()),
        "matmul_gflops": peak,
        "model_gflop_per_sample": flop_per_sample / 1e9,
        "samples_per_s": samples_per_s,
        "model_gflops": flop_per_sample * samples_per_s / 1e9,
        "fraction_of_peak": flop_per_sample * samples_per_s / 1e9 / peak,
        "fraction_of_peak_per_round": [flop_per_sample * r / 1e9 / p for p, r in zip(peaks, rates)],
        "step_ms": 1000 * wall / timed_steps,
        # Process CPU time per step: on a busy shared machine, closer than wall time to what
        # the step costs on a core of its own (with one thread).
        "step_cpu_ms": 1000 * cpu / timed_steps,
        "split_ms": {k: 1000 * v / timed_steps for k, v in phases.items()},
        "data_fraction": phases["data"] / wall,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "load_average": os.getloadavg()[0],
    }


def _command(preset: str, args: argparse.Namespace) -> list[str]:
    paper = preset == "paper"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", preset, "--threads", str(args.threads),
           "--steps", str(1 if paper else args.steps), "--rounds", str(1 if paper else args.rounds),
           "--batch-size", str(1 if paper else args.batch_size)]
    if args.cache:
        cmd += ["--cache", str(args.cache)]
    return cmd


def _launch(preset: str, args: argparse.Namespace, code: Path) -> subprocess.Popen:
    """One benchmark process whose `model` package comes from the tree `code`."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(code), str(HERE)]))
    return subprocess.Popen(_command(preset, args), cwd=code, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _collect(proc: subprocess.Popen, preset: str) -> dict:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{preset}: benchmark process failed\n{err}")
    return json.loads(out.strip().splitlines()[-1])


def _print_row(r: dict, label: str = "") -> None:
    split = ", ".join(f"{k} {v:.1f}" for k, v in r["split_ms"].items())
    print(f"{label}{r['preset']:>5}  {r['input']:>7}  batch {r['batch_size']}  {r['parameters_law'] / 1e6:.2f} M params  "
          f"peak {r['matmul_gflops']:.1f} GFLOP/s  model {r['model_gflop_per_sample']:.4f} GFLOP/sample  "
          f"{r['samples_per_s']:7.2f} samples/s  {100 * r['fraction_of_peak']:5.1f} % of peak  "
          f"step {r['step_ms']:8.1f} ms ({split} ms; CPU {r['step_cpu_ms']:.1f} ms)  "
          f"data {100 * r['data_fraction']:.1f} %  peak RSS {r['peak_rss_mib']:.0f} MiB  [{r['data_source']}]")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small", "paper"], choices=list(SIZES))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per round for tiny/small (paper: 1)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of (matmul peak, steps); medians are reported")
    parser.add_argument("--batch-size", type=int, default=16, help="pairs per step for tiny/small (paper: 1)")
    parser.add_argument("--cache", type=Path, help="a prepared cache folder (results/cache/<key>) for tiny/small")
    parser.add_argument("--side-by-side", type=int, default=1, metavar="N",
                        help="run N identical benchmark processes at once (each reports its own fraction)")
    parser.add_argument("--compare-with", type=Path, metavar="TREE",
                        help="a checkout of another commit: benchmark its model and this one alternately "
                             "(--repeats times each) and print the ratio of samples/s")
    parser.add_argument("--repeats", type=int, default=3, help="alternations for --compare-with")
    parser.add_argument("--json", action="store_true", help="one JSON object per preset (and process) per line")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one, args.steps, args.rounds, args.batch_size, args.threads, args.cache)))
        return 0

    import torch

    this_tree = HERE.parent
    if not args.json:
        print(f"machine: {os.cpu_count()} CPUs ({cpu_model()}), torch {torch.__version__}, "
              f"threads per run {args.threads}, load average {os.getloadavg()[0]:.2f}")
    try:
        for preset in args.presets:
            if args.compare_with is not None:
                _compare(preset, args, args.compare_with.resolve(), this_tree)
                continue
            procs = [_launch(preset, args, this_tree) for _ in range(args.side_by_side)]
            for i, proc in enumerate(procs):
                r = _collect(proc, preset)
                r["side_by_side"] = args.side_by_side
                if args.json:
                    print(json.dumps(r), flush=True)
                else:
                    _print_row(r, f"[{i + 1}/{args.side_by_side}] " if args.side_by_side > 1 else "")
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


def _compare(preset: str, args: argparse.Namespace, old_tree: Path, new_tree: Path) -> None:
    """Old and new alternately, one process at a time, so that both see the same load."""
    results: dict[str, list[dict]] = {"old": [], "new": []}
    for _ in range(args.repeats):
        for label, tree in (("old", old_tree), ("new", new_tree)):
            r = _collect(_launch(preset, args, tree), preset)
            r["tree"] = str(tree)
            results[label].append(r)
            if args.json:
                print(json.dumps(r | {"label": label}), flush=True)
            else:
                _print_row(r, f"{label:>3} ")
    median = lambda label, key: statistics.median(r[key] for r in results[label])  # noqa: E731
    ratio = median("new", "samples_per_s") / median("old", "samples_per_s")
    summary = {
        "preset": preset,
        "comparison": True,
        "old_tree": str(old_tree),
        "old_samples_per_s": median("old", "samples_per_s"),
        "new_samples_per_s": median("new", "samples_per_s"),
        "old_fraction_of_peak": median("old", "fraction_of_peak"),
        "new_fraction_of_peak": median("new", "fraction_of_peak"),
        "speedup": ratio,
        # Process CPU time per step: on a loaded machine, steadier than wall time.
        "old_step_cpu_ms": median("old", "step_cpu_ms"),
        "new_step_cpu_ms": median("new", "step_cpu_ms"),
        "cpu_speedup": median("old", "step_cpu_ms") / median("new", "step_cpu_ms"),
    }
    if args.json:
        print(json.dumps(summary), flush=True)
    else:
        print(f"{preset}: new/old samples/s {ratio:.2f}x (medians of {args.repeats}: "
              f"{summary['old_samples_per_s']:.1f} -> {summary['new_samples_per_s']:.1f}; fraction of peak "
              f"{100 * summary['old_fraction_of_peak']:.1f} % -> {100 * summary['new_fraction_of_peak']:.1f} %); "
              f"CPU time per step {summary['old_step_cpu_ms']:.1f} -> {summary['new_step_cpu_ms']:.1f} ms "
              f"({summary['cpu_speedup']:.2f}x)")


if __name__ == "__main__":
    sys.exit(main())
