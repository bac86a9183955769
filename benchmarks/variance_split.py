"""Where the seed-to-seed spread of L2 and collision comes from, and what a study needs to see a change.

Evaluation noise is measured by a bootstrap over val scenes (scenes resampled with
replacement, B times; a scene's frames stay together, as its collisions do):

- sigma_boot: the bootstrap sd of one planner's metric, the noise of that number as an
  estimate for the population of scenes;
- the bootstrap sd of the difference of two planners scored on the same resampled scenes:
  what a comparison on one val set does not cancel (the planners' own scene-to-scene luck).

Planners: the reference planners of the prepared cache (per-command mean trajectory, stand
still; no training needed) and, with --db/--sweep, every completed run of that sweep (e.g.
`sweep run benchmarks/variance_baseline.yaml`), whose exported models plan the val frames again.
With two or more runs of one setting the seed spread S^2 (ddof 1) splits into evaluation noise
sigma_E^2 = mean over seed pairs of var_boot(m_i - m_j) / 2 and training noise S^2 - sigma_E^2.

Power: a row against the baseline is a paired t-test over k seeds; a seed's difference has
variance 2 (sigma_T^2 + sigma_E^2 J0 / J) for J val scenes (J0 measured), no correlation
between the arms assumed. Without runs, --seed-sd and --baseline-mean give the seed spread
(e.g. a finished study's LAW row); the evaluation part is then bounded by the reference
planners' bootstrap.

    python benchmarks/variance_split.py --cache results/cache/<key> --seed-sd 0.47 --baseline-mean 1.04
    python benchmarks/variance_split.py --cache results/cache/<key> --db results/results.db --sweep variance-baseline
    python benchmarks/variance_split.py --cache results/cache/<key> --db results/results.db \
        --sweep paper-relational-grounding --row LAW      # the default study's own 3 baseline seeds
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from model.metrics import sample_contributions  # noqa: E402
from sweep.report.significance import paired_t_power, seeds_for_power  # noqa: E402

METRICS = ("collision_avg", "l2_avg")


def reference_plans(cache, frames: np.ndarray) -> dict[str, np.ndarray]:
    from model.reference_planners import MeanTrajectoryPlanner, StandStillPlanner

    train = cache.indices("train")
    mean = MeanTrajectoryPlanner().fit(np.asarray(cache.ego_future)[train], np.asarray(cache.ego_future_mask)[train],
                                       np.asarray(cache.command)[train], valid=np.asarray(cache.ego_future_valid)[train])
    return {"mean_trajectory": mean.predict(np.asarray(cache.command)[frames]),
            "stand_still": StandStillPlanner().predict(len(frames))}


def run_plans(db_url: str, sweep: str, row: str, results_dir: Path, frames: np.ndarray) -> dict[str, np.ndarray]:
    """The val plans of the completed runs of one row (one setting, one run per seed)."""
    from model.collision_breakdown import val_predictions
    from sweep.db import ResultsDB

    members = ResultsDB(db_url).memberships(sweep)
    members = members[members["row_label"] == row].drop_duplicates("run_id")
    if len(members) == 0:
        raise SystemExit(f"sweep {sweep!r} has no row {row!r}")
    out = {}
    for rid, seed, status in zip(members["run_id"], members["seed"], members["status"]):
        if status != "completed":
            continue
        v = val_predictions(results_dir / "runs" / str(rid), results_dir)
        if not np.array_equal(v.frames, frames):
            raise SystemExit(f"run {rid}: scored on other val frames than the cache's")
        out[f"seed {seed}"] = v.pred
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cache", type=Path, required=True, help="the prepared cache (results/cache/<key>)")
    parser.add_argument("--db", help="results database (path or URL) holding trained runs of one setting")
    parser.add_argument("--sweep", default="variance-baseline")
    parser.add_argument("--row", default="LAW", help="the row whose seeds are split (one setting)")
    parser.add_argument("--results-dir", type=Path, default=Path("results"))
    parser.add_argument("--bootstrap", type=int, default=4000, help="scene resamples")
    parser.add_argument("--effect", type=float, default=0.25, help="relative change to detect")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--power", type=float, default=0.8)
    parser.add_argument("--seed-sd", type=float, help="collision_avg seed sd of the baseline, when no runs are given")
    parser.add_argument("--baseline-mean", type=float, help="collision_avg mean of the baseline, when no runs are given")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)

    from model.data.cache import open_cache

    started = time.perf_counter()
    cache = open_cache(args.cache, verify=False)
    frames = cache.indices("val")
    frames = frames[np.asarray(cache.ego_future_valid)[frames].astype(bool)]
    gt = np.asarray(cache.ego_future)[frames]
    boxes, mask = np.asarray(cache.agent_boxes)[frames], np.asarray(cache.agent_mask)[frames]
    scenes = np.array([cache.frame_meta(int(i))["scene_name"] for i in frames])
    scene_ids, scene_index = np.unique(scenes, return_inverse=True)
    n_scenes = len(scene_ids)
    counts = np.bincount(scene_index, minlength=n_scenes).astype(float)

    plans = reference_plans(cache, frames)
    seeds = []
    if args.db:
        runs = run_plans(args.db if "://" in args.db else f"sqlite:///{args.db}", args.sweep, args.row,
                         args.results_dir, frames)
        seeds = list(runs)
        plans.update(runs)

    rng = np.random.default_rng(0)
    draws = rng.multinomial(n_scenes, np.full(n_scenes, 1.0 / n_scenes), size=args.bootstrap).astype(float)
    drawn = draws @ counts
    out: dict = {"cache": str(args.cache), "val_scenes": n_scenes, "val_frames_scored": len(frames),
                 "bootstrap": args.bootstrap, "planners": list(plans), "metrics": {}}
    for m in METRICS:
        per_sample = {name: sample_contributions(p, gt, boxes, mask)[m] for name, p in plans.items()}
        sums = {name: np.bincount(scene_index, weights=v, minlength=n_scenes) for name, v in per_sample.items()}
        value = {name: float(s.sum() / len(frames)) for name, s in sums.items()}
        rep = {name: (draws @ s) / drawn for name, s in sums.items()}
        r: dict = {"value": value, "bootstrap_sd": {k: float(v.std(ddof=1)) for k, v in rep.items()}}
        r["difference_bootstrap_sd"] = {f"{a} - {b}": float((rep[a] - rep[b]).std(ddof=1))
                                       for a, b in itertools.combinations(plans, 2)}
        # How the planners' collisions are spread over scenes: the share in the worst scenes.
        for name, s in sums.items():
            if m == "collision_avg" and s.sum() > 0:
                top = np.sort(s)[::-1]
                r.setdefault("scenes_with_any", {})[name] = int((s > 0).sum())
                r.setdefault("share_in_worst_3_scenes", {})[name] = float(top[:3].sum() / s.sum())
        if len(seeds) >= 2:
            vals = np.array([value[s] for s in seeds])
            seed_var = float(vals.var(ddof=1))
            eval_var = float(np.mean([np.var(rep[a] - rep[b], ddof=1) for a, b in itertools.combinations(seeds, 2)]) / 2)
            r.update(seed_sd=float(np.sqrt(seed_var)), eval_sd=float(np.sqrt(eval_var)),
                     train_var=seed_var - eval_var, baseline_mean=float(vals.mean()))
        out["metrics"][m] = r

    c = out["metrics"]["collision_avg"]
    seed_sd = c.get("seed_sd", args.seed_sd)
    base_mean = c.get("baseline_mean", args.baseline_mean)
    if seed_sd is not None and base_mean is not None:
        effect = args.effect * base_mean
        # The evaluation part of a seed's variance: measured from runs, else at most the bootstrap
        # variance of the reference planner that collides most (the mean trajectory, at a rate near
        # the baseline's): two seeds' luck on the same scenes cancels in part, never more than all.
        eval_var = c["eval_sd"] ** 2 if "eval_sd" in c else max(v ** 2 for v in c["bootstrap_sd"].values())
        eval_var = min(eval_var, seed_sd ** 2)
        train_var = seed_sd ** 2 - eval_var
        design = {}
        for factor in (1, 2, 4, 8):
            sd_d = float(np.sqrt(2 * (train_var + eval_var / factor)))
            design[str(n_scenes * factor)] = {
                "sd_of_difference": sd_d, "seeds_for_power": seeds_for_power(effect, sd_d, args.alpha, args.power),
                "power": {str(k): paired_t_power(effect, sd_d, k, args.alpha) for k in (3, 4, 5, 6, 8, 10)}}
        sd_all = float(np.sqrt(2) * seed_sd)
        out["power"] = {"seed_sd": seed_sd, "baseline_mean": base_mean, "effect": effect,
                        "eval_var": eval_var, "train_var": train_var,
                        "all_noise_fixed": {"sd_of_difference": sd_all,
                                            "seeds_for_power": seeds_for_power(effect, sd_all, args.alpha, args.power),
                                            "power_at_3": paired_t_power(effect, sd_all, 3, args.alpha)},
                        "design_by_val_scenes": design}
    out["seconds"] = time.perf_counter() - started

    print(f"{args.cache}: {n_scenes} val scenes, {len(frames)} scored val frames, {args.bootstrap} scene resamples")
    for m, r in out["metrics"].items():
        print(f"\n{m}")
        for name in plans:
            print(f"  {name:<16} {r['value'][name]:8.4f}   bootstrap sd over scenes {r['bootstrap_sd'][name]:.4f}"
                  + (f"   scenes with a collision {r['scenes_with_any'][name]}, worst 3 hold "
                     f"{100 * r['share_in_worst_3_scenes'][name]:.0f} %" if name in r.get("scenes_with_any", {}) else ""))
        for pair, sd in r["difference_bootstrap_sd"].items():
            print(f"  difference {pair}: bootstrap sd {sd:.4f}")
        if "seed_sd" in r:
            print(f"  seeds: sd {r['seed_sd']:.4f}, evaluation sd {r['eval_sd']:.4f}, training variance {r['train_var']:.3g}")
    if "power" in out:
        p = out["power"]
        print(f"\npower for a {100 * args.effect:.0f} % change of collision_avg ({p['effect']:.3f} of {p['baseline_mean']:.3f}), "
              f"alpha {args.alpha:g}, seed sd {p['seed_sd']:.3f}: evaluation variance {p['eval_var']:.4f}, "
              f"training variance {p['train_var']:.4f}")
        a = p["all_noise_fixed"]
        print(f"  all of the spread fixed: sd of a difference {a['sd_of_difference']:.3f}, power with 3 seeds "
              f"{a['power_at_3']:.2f}, seeds for {args.power:g}: {a['seeds_for_power']}")
        for j, d in p["design_by_val_scenes"].items():
            print(f"  {j:>4} val scenes: sd of a difference {d['sd_of_difference']:.3f}, seeds for {args.power:g}: "
                  f"{d['seeds_for_power']}; power " + ", ".join(f"{k}: {v:.2f}" for k, v in d["power"].items()))
    print(f"\n{out['seconds']:.1f} s")
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
