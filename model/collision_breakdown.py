"""Where a planner's collisions happen: by command, ego speed, actor class, side and step.

The collision metric (model.metrics) counts a (sample, step) when the plan's footprint covers
an occupied cell and the logged ego's does not. `collision_avg` is the mean over samples of
each sample's contribution c_n = 100/3 x sum_k mean_{t <= 2k} counted[n, t], so it splits
exactly into parts:

- over samples (command, ego speed): a group's share is the sum of its samples' c_n / N;
- over counted steps (step, actor class, side): step t of a sample carries the weight
  100/3 x sum_{k: t <= 2k} 1/(2k) / N, shared equally by the actors its footprint hits.

Every table's shares add up to the planner's collision_avg. The side is the bearing of the
hit actor's centre from the planned footprint's centre at that step (front within 45 deg of
the ego's forward axis, rear beyond 135 deg, side between), and "plan behind / ahead of the
log" the sign of the plan's longitudinal error at that step.

`explain_run(run_dir)` scores a trained run's exported model on its val frames and the
reference planners (per-command mean trajectory, stand still) on the same frames;
`python -m model.metrics --explain RUN_DIR` prints it.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.data.records import COMMANDS, FUTURE_STEPS
from model.errors import InputError
from model.metrics import EGO_CENTRE_AHEAD_M, STEPS_PER_SECOND, _box_collisions, average_weights, planning_metrics

SPEED_BINS_MPS: tuple[float, ...] = (0.5, 3.0, 6.0, 9.0)  # upper edges; the last bin is open
FRONT_DEG, REAR_DEG = 45.0, 135.0
BREAKDOWNS: tuple[str, ...] = ("command", "ego_speed", "actor_class", "side", "plan_vs_log", "step")


def step_weights() -> np.ndarray:
    """Weight of each step t = 1..6 in collision_avg, per sample (x100 %): sums to 100."""
    return 100.0 * average_weights()


def speed_label(speed_mps: float) -> str:
    lower = 0.0
    for edge in SPEED_BINS_MPS:
        if speed_mps < edge:
            return f"{lower:g}-{edge:g} m/s"
        lower = edge
    return f">= {lower:g} m/s"


def side_label(dx: float, dy: float) -> str:
    bearing = abs(float(np.degrees(np.arctan2(dy, dx))))
    return "front" if bearing <= FRONT_DEG else "rear" if bearing > REAR_DEG else "side"


@dataclass
class Breakdown:
    """One planner's collisions, split by each of BREAKDOWNS: label -> (share of collision_avg, count)."""

    planner: str
    n_samples: int
    collision_avg: float
    counted_steps: int  # (sample, step) pairs the metric counts
    gt_collision_steps: int  # steps where the logged ego itself collides (never counted)
    tables: dict[str, dict[str, tuple[float, int]]] = field(default_factory=dict)
    group_sizes: dict[str, dict[str, int]] = field(default_factory=dict)  # samples per command / speed bin

    def to_dict(self) -> dict[str, Any]:
        return {
            "planner": self.planner, "n_samples": self.n_samples, "collision_avg": self.collision_avg,
            "counted_steps": self.counted_steps, "gt_collision_steps": self.gt_collision_steps,
            "tables": {name: {label: {"share": s, "count": c} for label, (s, c) in t.items()}
                       for name, t in self.tables.items()},
            "group_sizes": self.group_sizes,
        }


def _hit_agents(traj: np.ndarray, boxes: np.ndarray, mask: np.ndarray, n_i: np.ndarray,
                t_i: np.ndarray) -> list[np.ndarray]:
    """For each counted (sample n, step t), the agent rows whose box the footprint hits at t."""
    pairs_n, pairs_t, pairs_a = [], [], []
    for n, t in zip(n_i, t_i):
        agents = np.flatnonzero(mask[n, :, t])
        pairs_n.append(np.full(len(agents), n))
        pairs_t.append(np.full(len(agents), t))
        pairs_a.append(agents)
    if not pairs_n:
        return []
    pn, pt, pa = (np.concatenate(x).astype(np.int64) for x in (pairs_n, pairs_t, pairs_a))
    one_agent_mask = np.zeros((len(pn), 1, FUTURE_STEPS), dtype=bool)
    one_agent_mask[np.arange(len(pn)), 0, pt] = True
    hit = _box_collisions(traj[pn], None, boxes[pn, pa][:, None], one_agent_mask)[0][np.arange(len(pn)), pt]
    out, start = [], 0
    for agents in pairs_a:
        out.append(agents[hit[start : start + len(agents)]])
        start += len(agents)
    return out


def collision_breakdown(planner: str, pred: np.ndarray, gt: np.ndarray, boxes: np.ndarray, mask: np.ndarray,
                        command: np.ndarray, actor_classes: list[list[str]] | Any) -> Breakdown:
    """Split `pred`'s collision_avg on these samples (all valid) into the parts of BREAKDOWNS.

    actor_classes[n][a]: the class of agent row a of sample n (a list, or a callable n -> list).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    boxes, mask = np.asarray(boxes), np.asarray(mask, bool)
    command = np.asarray(command, np.int64)
    n = len(pred)
    pred_col, gt_col = _box_collisions(pred, gt, boxes, mask)
    counted = pred_col & ~gt_col
    w = step_weights()
    per_sample = (counted * w).sum(axis=1)  # c_n
    total = float(per_sample.mean()) if n else 0.0
    speed = np.hypot(gt[:, 0, 0], gt[:, 0, 1]) * STEPS_PER_SECOND  # logged speed over the first 0.5 s

    tables: dict[str, dict[str, tuple[float, int]]] = {name: {} for name in BREAKDOWNS}
    sizes: dict[str, dict[str, int]] = {"command": {}, "ego_speed": {}}

    def add(table: str, label: str, share: float, count: int = 1) -> None:
        s, c = tables[table].get(label, (0.0, 0))
        tables[table][label] = (s + share, c + count)

    for i in range(n):
        for name, label in (("command", COMMANDS[command[i]]), ("ego_speed", speed_label(speed[i]))):
            sizes[name][label] = sizes[name].get(label, 0) + 1
            tables[name].setdefault(label, (0.0, 0))
            if per_sample[i] > 0:
                add(name, label, per_sample[i] / n, int(counted[i].sum()))

    n_i, t_i = np.nonzero(counted)
    classes = actor_classes if callable(actor_classes) else (lambda k: actor_classes[k])
    for (ni, ti, agents) in zip(n_i, t_i, _hit_agents(pred, boxes, mask, n_i, t_i)):
        weight = w[ti] / n
        add("step", f"{(ti + 1) / STEPS_PER_SECOND:.1f} s", weight)
        longitudinal = pred[ni, ti, 0] - gt[ni, ti, 0]
        add("plan_vs_log", "plan behind the log" if longitudinal < 0 else "plan ahead of the log", weight)
        if len(agents) == 0:  # cannot happen for a counted step; kept visible rather than dropped
            add("actor_class", "unknown", weight)
            add("side", "unknown", weight)
            continue
        row_classes = classes(ni)
        for a in agents:
            dx = boxes[ni, a, ti, 0] - (pred[ni, ti, 0] + EGO_CENTRE_AHEAD_M)
            dy = boxes[ni, a, ti, 1] - pred[ni, ti, 1]
            add("actor_class", row_classes[a], weight / len(agents))
            add("side", side_label(dx, dy), weight / len(agents))
    return Breakdown(planner, n, total, int(counted.sum()), int(gt_col.sum()),
                     {k: dict(sorted(v.items())) for k, v in tables.items()}, sizes)


@dataclass
class ValPredictions:
    """A trained run's plans on its scored val frames (those with all 6 future keyframes)."""

    cache: Any
    frames: np.ndarray  # absolute cache indices
    pred: np.ndarray  # [N, 6, 2]
    command: np.ndarray
    gt: np.ndarray
    boxes: np.ndarray
    mask: np.ndarray


def val_predictions(run_dir: Path, results_dir: Path | None = None) -> ValPredictions:
    """Load a run's config.json and exported model and plan its val frames (results_dir:
    data and caches, default run_dir/../.. as results/runs/<id>/ lies in results/)."""
    import torch

    from model.config import RunConfig
    from model.data.cache import prepare_cache
    from model.dataset import frame_images
    from model.errors import InputError
    from model.export import load_inference_model
    from model.train import EXPORTED_MODEL, evenly_spaced

    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    try:
        cfg = RunConfig.from_dict(json.loads(config_path.read_text())).validate()
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{config_path}: not a run's configuration ({exc})") from exc
    law = load_inference_model(run_dir / EXPORTED_MODEL)
    cache = prepare_cache(cfg.data, Path(results_dir) if results_dir else run_dir.parent.parent, progress=False)
    frames = evenly_spaced(cache.indices("val"), cfg.train.max_val_frames)
    frames = frames[np.asarray(cache.ego_future_valid)[frames].astype(bool)]
    command = np.asarray(cache.command)[frames]
    with torch.inference_mode():
        pred = np.concatenate([
            law(frame_images(cache, frames[s : s + 32]), torch.from_numpy(command[s : s + 32])).float().numpy()
            for s in range(0, len(frames), 32)
        ])
    return ValPredictions(cache, frames, pred, command, np.asarray(cache.ego_future)[frames],
                          np.asarray(cache.agent_boxes)[frames], np.asarray(cache.agent_mask)[frames])


def explain_run(run_dir: Path, results_dir: Path | None = None) -> list[Breakdown]:
    """The breakdown of a trained run's exported model on its val frames, and of the reference planners."""
    from model.reference_planners import MeanTrajectoryPlanner, StandStillPlanner

    v = val_predictions(run_dir, results_dir)
    cache = v.cache
    train = cache.indices("train")
    mean_planner = MeanTrajectoryPlanner().fit(
        np.asarray(cache.ego_future)[train], np.asarray(cache.ego_future_mask)[train],
        np.asarray(cache.command)[train], valid=np.asarray(cache.ego_future_valid)[train])

    def classes(k: int) -> list[str]:
        every = cache.boxes(int(v.frames[k]))
        return [every[r].detection_class for r in cache.agent_rows(int(v.frames[k]))]

    planners = {"model": v.pred, "mean_trajectory": mean_planner.predict(v.command),
                "stand_still": StandStillPlanner().predict(len(v.frames))}
    out = []
    for name, p in planners.items():
        b = collision_breakdown(name, p, v.gt, v.boxes, v.mask, v.command, classes)
        # The same number the evaluation stores: the breakdown is of that metric and no other.
        stored = planning_metrics(p, v.gt, v.boxes, v.mask)["collision_avg"]
        if abs(b.collision_avg - stored) > 1e-9:
            raise RuntimeError(f"collision breakdown of {name}: {b.collision_avg} differs from the metric's {stored}")
        out.append(b)
    return out


def format_breakdowns(breakdowns: list[Breakdown]) -> str:
    """A plain-text table per breakdown: one column per planner, share of collision_avg (count)."""
    lines = []
    head = f"{'':<24}" + "".join(f"{b.planner:>22}" for b in breakdowns)
    lines.append(head)
    lines.append(f"{'collision_avg (%)':<24}" + "".join(f"{b.collision_avg:>22.3f}" for b in breakdowns))
    lines.append(f"{'counted steps':<24}" + "".join(f"{b.counted_steps:>22d}" for b in breakdowns))
    lines.append(f"{'logged ego collides':<24}" + "".join(f"{b.gt_collision_steps:>22d}" for b in breakdowns))
    for name in BREAKDOWNS:
        labels = sorted({label for b in breakdowns for label in b.tables.get(name, {})})
        sizes = breakdowns[0].group_sizes.get(name) if breakdowns else None
        lines.append("")
        lines.append(f"by {name.replace('_', ' ')} (share of collision_avg, % points; counted steps)"
                     + ("; samples per group" if sizes else ""))
        for label in labels:
            cells = "".join(
                f"{b.tables[name].get(label, (0.0, 0))[0]:>15.3f} ({b.tables[name].get(label, (0.0, 0))[1]:>3d})"
                for b in breakdowns)
            extra = f"   n={sizes.get(label, 0)}" if sizes else ""
            lines.append(f"  {label:<22}{cells}{extra}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.metrics", description="Explain a run's planning metric.")
    parser.add_argument("--explain", type=Path, metavar="RUN_DIR", required=True,
                        help="a trained run's folder (config.json, model.pt): where its val collisions happen")
    parser.add_argument("--results-dir", type=Path, help="data and caches (default: RUN_DIR/../..)")
    parser.add_argument("--json", action="store_true", help="print the breakdowns as JSON")
    args = parser.parse_args(argv)
    try:
        breakdowns = explain_run(args.explain, args.results_dir)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps([b.to_dict() for b in breakdowns], indent=2) if args.json else format_breakdowns(breakdowns))
    return 0
