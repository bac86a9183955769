"""How much of the expert ego's 3 s future is explained by what one frame shows?

    python benchmarks/synthetic_predictability.py [--scenes 50] [--seed 3]

Simulates scenes (no rendering) and, for every keyframe with a full 3 s future, compares
the ego's future waypoints (its own frame) with
  - the per-command mean trajectory (the baseline a planner must beat),
  - a random forest on features a single frame shows: command, street class, distance to
    the next intersection and whether it has a stop bar, being inside an intersection, the
    distance to the obstacle ahead in the ego's lane and whether it is a pedestrian, the
    distance to the ego's nearest stop target and whether a pedestrian causes it, and the
    road's bend ahead (no ego speed, no history),
  - the same forest given the ego's true speed as well (an upper reference).
Scenes are split 80/20 by scene. Prints L2 (mean over the 6 waypoints, and at 3 s) in metres.
The gap between the first two lines is the room a camera-only model has to beat the baseline.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data.records import FUTURE_STEPS  # noqa: E402
from model.data.synthetic import simulate_scene  # noqa: E402
from model.data.synthetic.generation import ego_commands, ego_future  # noqa: E402


def frame_features(state, k: int, command: int) -> list[float]:
    step = int(state.keyframe_steps[k])
    path, s = state.ego_path, float(state.ego_s[step])
    rank = path.road_rank[min(int(s), len(path.road_rank) - 1)]
    ahead = [q for q in path.passages if q.s_exit > s]
    d_int = min(ahead[0].s_enter - s, 100.0) if ahead else 100.0
    minor = float(bool(ahead) and not ahead[0].major)
    inside = float(bool(ahead) and ahead[0].s_enter < s)
    i0 = int(s)
    bend = [path.heading[min(i0 + d, len(path.heading) - 1)] - path.heading[i0] for d in (10, 20, 30)]
    lead_ped = float(state.ego_leader_kind[step] in ("adult", "child", "worker"))
    stop_ped = float(state.ego_stop_reason[step] == "crosswalk")
    return [command, rank, d_int, minor, inside, min(state.ego_leader_gap_m[step], 60.0), lead_ped,
            min(state.ego_stop_m[step], 60.0), stop_ped, *bend]


def future(state, k: int) -> np.ndarray:
    return ego_future(state, k).ravel()


def l2(pred: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    d = np.linalg.norm((pred - truth).reshape(-1, FUTURE_STEPS, 2), axis=2)
    return float(d.mean()), float(d[:, -1].mean())


def main() -> None:
    from sklearn.ensemble import RandomForestRegressor  # installed with nuscenes-devkit

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=50)
    p.add_argument("--seed", type=int, default=3)
    a = p.parse_args()
    if a.scenes < 5:
        p.error(f"--scenes must be at least 5 (every 5th scene is the val split), got {a.scenes}")
    x, y, cmd, scene, speed = [], [], [], [], []
    for i in range(a.scenes):
        state = simulate_scene(i, a.seed)
        for k, c in enumerate(ego_commands(state)):
            x.append(frame_features(state, k, c))
            y.append(future(state, k))
            cmd.append(c)
            scene.append(i)
            speed.append(state.ego.speed[int(state.keyframe_steps[k])])
    x, y, cmd, speed = np.asarray(x, float), np.asarray(y), np.asarray(cmd), np.asarray(speed)
    val = np.asarray(scene) % 5 == 4
    tr = ~val
    mean = np.zeros_like(y)
    for c in range(3):
        mean[cmd == c] = y[tr & (cmd == c)].mean(0) if (tr & (cmd == c)).any() else y[tr].mean(0)
    print(f"{len(y)} keyframes ({val.sum()} val) from {a.scenes} scenes, seed {a.seed}; command fractions "
          f"right/left/straight {np.round(np.bincount(cmd, minlength=3) / len(cmd), 3).tolist()}; ego speed "
          f"mean {speed.mean():.2f} m/s, stopped {np.mean(speed < 0.5):.2f}")
    print("L2 avg / at 3 s (m):")
    print("  per-command mean trajectory     %.2f / %.2f" % l2(mean[val], y[val]))
    forest = RandomForestRegressor(200, min_samples_leaf=5, random_state=0, n_jobs=1).fit(x[tr], y[tr])
    print("  one frame's visible context     %.2f / %.2f" % l2(forest.predict(x[val]), y[val]))
    xs = np.concatenate([x, speed[:, None]], axis=1)
    forest = RandomForestRegressor(200, min_samples_leaf=5, random_state=0, n_jobs=1).fit(xs[tr], y[tr])
    print("  ... plus the true ego speed     %.2f / %.2f" % l2(forest.predict(xs[val]), y[val]))


if __name__ == "__main__":
    main()
