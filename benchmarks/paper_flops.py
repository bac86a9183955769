"""FLOPs of one `paper` training step, counted by torch.utils.flop_counter, and the study's cost.

    python benchmarks/paper_flops.py [--batch 1] [--text-dim 4096] [--json]
        [--runs 39] [--epochs 12] [--train-frames 28130] [--val-frames 6019]
        [--peak-tflops 989] [--mfu 0.2]

The model runs on PyTorch's meta device: shapes and FLOPs only, no arithmetic, so this runs
in seconds on any machine. One step is the forward and backward of LAW's objective on `batch`
(frame t, frame t+1) pairs (12 camera images of 640x384 each) with the alignment head (L_SG
and L_temp on), plus the evaluation's forward of the current frame. What the study costs is
then COMPUTED, not measured: FLOPs over (peak x MFU). The peak and MFU are arguments (H100 /
H200 bf16 dense: 989 TFLOP/s; fp32 without tensor cores: 67); benchmarks/gpu_check.py
measures the step time and the MFU on a real GPU to put in.
"""

from __future__ import annotations

import argparse
import json
import sys

import torch
from torch.utils.flop_counter import FlopCounterMode

from model.law import FramePairTargets, LossWeights, build_model, training_objective
from model.petr_position import CameraCalibration
from model.presets import architecture


def step_inputs(batch: int, text_dim: int, device: str | torch.device = "meta"):
    with torch.device(device):
        images = torch.zeros(batch, 6, 384, 640, 3, dtype=torch.uint8)
        calibration = CameraCalibration(torch.eye(3).repeat(batch, 6, 1, 1), torch.eye(4).repeat(batch, 6, 1, 1))
        targets = FramePairTargets(
            command=torch.zeros(batch, dtype=torch.long), ego_future=torch.zeros(batch, 6, 2),
            ego_future_mask=torch.ones(batch, 6, dtype=torch.bool), target_command=torch.zeros(batch, dtype=torch.long),
            target_ego_future=torch.zeros(batch, 6, 2), target_ego_future_mask=torch.ones(batch, 6, dtype=torch.bool),
            scene_embedding=torch.zeros(batch, text_dim), target_scene_embedding=torch.zeros(batch, text_dim))
    return images, calibration, targets


def paper_step_flops(batch: int = 1, text_dim: int = 4096, device: str | torch.device = "meta") -> dict[str, float]:
    """FLOPs of one training step (forward + backward) and of one frame's evaluation forward."""
    with torch.device(device):
        model = build_model(architecture("paper"), 384, 640, text_dim, content_height=360)
    images, calibration, targets = step_inputs(batch, text_dim, device)
    weights = LossWeights(scene_graph=0.1, temporal=0.1)
    with torch.device(device), FlopCounterMode(display=False) as train_count:
        terms = training_objective(model, images, images, targets, weights, calibration, calibration)
        terms.total.backward()
    model.eval()
    with torch.device(device), FlopCounterMode(display=False) as eval_count:  # forward only (no backward taken)
        model.law(images[:1], targets.command[:1], CameraCalibration(calibration.intrinsics[:1],
                                                                      calibration.camera_to_ego[:1]))
    return {"train_step": float(train_count.get_total_flops()), "eval_frame": float(eval_count.get_total_flops())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1, help="pairs per GPU per step (LAW: 1)")
    parser.add_argument("--text-dim", type=int, default=4096, help="text embedding size (Qwen3-Embedding-8B: 4096)")
    parser.add_argument("--runs", type=int, default=39, help="runs of the study (13 settings x 3 seeds)")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--train-frames", type=int, default=28130, help="nuScenes v1.0-trainval train keyframes")
    parser.add_argument("--val-frames", type=int, default=6019, help="nuScenes v1.0-trainval val keyframes")
    parser.add_argument("--peak-tflops", type=float, default=989.0, help="the GPU's dense peak (H100/H200 bf16: 989)")
    parser.add_argument("--mfu", type=float, default=0.2, help="assumed fraction of the peak reached")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    flops = paper_step_flops(args.batch, args.text_dim)
    per_pair = flops["train_step"] / args.batch
    per_run = args.epochs * (args.train_frames * per_pair + args.val_frames * flops["eval_frame"])
    seconds = per_run / (args.peak_tflops * 1e12 * args.mfu)
    out = {"train_step_flops": flops["train_step"], "batch": args.batch, "train_flops_per_pair": per_pair,
           "eval_flops_per_frame": flops["eval_frame"], "run_flops": per_run, "peak_tflops": args.peak_tflops,
           "mfu": args.mfu, "gpu_hours_per_run": seconds / 3600, "runs": args.runs,
           "study_gpu_hours": args.runs * seconds / 3600, "computed_not_measured": True}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"paper preset, one training step at batch {args.batch}: {flops['train_step'] / 1e12:.3f} TFLOP "
          f"({per_pair / 1e12:.3f} per pair, forward + backward, 2 frames x 6 cameras); evaluation "
          f"{flops['eval_frame'] / 1e12:.3f} TFLOP per frame")
    print(f"one run ({args.epochs} epochs of {args.train_frames} pairs, val of {args.val_frames} frames each epoch): "
          f"{per_run:.3e} FLOP")
    print(f"COMPUTED at {args.peak_tflops:g} TFLOP/s x MFU {args.mfu:g}: {seconds / 3600:.2f} GPU-hours per run, "
          f"{args.runs} runs: {args.runs * seconds / 3600:.1f} GPU-hours")
    return 0


if __name__ == "__main__":
    sys.exit(main())
