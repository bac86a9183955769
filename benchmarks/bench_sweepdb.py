"""Results-database timings: expansion, registration, concurrent state changes, reading at scale.

    python benchmarks/bench_sweepdb.py [--settings 1000] [--seeds 3] [--epochs 6] [--workers 4]
                                       [--ops 200] [--db sqlite:///results/bench-sweepdb.db]

Prints the machine, then: the time to expand a grid of --settings x --seeds runs and register
it (and to register it again, which adds nothing); the throughput of --workers processes each
doing --ops claim + heartbeat + record_evaluation + finish cycles concurrently (and whether any
raised); the time to record --epochs evaluations of 10 metrics for every run; and the time
pandas takes to read runs, memberships and metrics back. The database is recreated each time.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine_info import cpu_model  # noqa: E402

from sweep.db import ResultsDB, sqlite_file  # noqa: E402
from sweep.grid import expand, load_grid_text  # noqa: E402

METRICS = [f"{n}_{h}" for n in ("l2", "collision") for h in ("1s", "2s", "3s", "avg")] + ["loss", "loss_sg"]


def grid_text(settings: int, seeds: int) -> str:
    values = ", ".join(f"{(i + 1) / settings:.6f}" for i in range(settings - 1))
    return f"""\
name: bench
seeds: {{count: {seeds}}}
baseline: LAW
tables:
  main:
    include:
      - {{label: LAW, target: none}}
  sweep:
    label: "sg={{lambda_sg}}"
    grid:
      target: [scene_graph]
      lambda_sg: [{values}]
"""


def cycle(url: str, ids: list[str], ops: int, seed: int) -> tuple[int, int, str | None]:
    """ops claim/heartbeat/record/finish attempts on random runs: (claims won, writes, error)."""
    rng = random.Random(seed)
    db = ResultsDB(url)
    won = writes = 0
    try:
        for _ in range(ops):
            rid = rng.choice(ids)
            writes += 1
            if not db.claim(rid, host="bench", pid=os.getpid(), device="cpu"):
                continue
            won += 1
            db.heartbeat(rid, pid=os.getpid(), progress={"epoch": 1})
            db.record_evaluation(rid, "val", 1, {k: rng.random() for k in METRICS})
            db.finish(rid, "cancelled")
            writes += 3
    except Exception as exc:  # reported, not raised: the point is to see whether any occur
        return won, writes, f"{type(exc).__name__}: {exc}"
    finally:
        db.close()
    return won, writes, None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", type=int, default=1000)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--ops", type=int, default=200)
    ap.add_argument("--db", default="sqlite:///results/bench-sweepdb.db")
    args = ap.parse_args()

    path = sqlite_file(args.db)
    if path is not None:
        for suffix in ("", "-wal", "-shm", ".lock"):
            Path(str(path) + suffix).unlink(missing_ok=True)

    print(f"machine: {cpu_model()}, nproc={os.cpu_count()}, python {platform.python_version()}")
    print(f"database: {args.db}")

    t = time.perf_counter()
    spec = load_grid_text(grid_text(args.settings, args.seeds))
    runs = expand(spec)
    print(f"load + expand: {len(runs)} runs in {time.perf_counter() - t:.2f} s")

    t = time.perf_counter()
    db = ResultsDB(args.db)
    print(f"open (create + migrate): {time.perf_counter() - t:.2f} s")
    t = time.perf_counter()
    db.register_sweep(spec, runs)
    print(f"register: {time.perf_counter() - t:.2f} s")
    t = time.perf_counter()
    db.register_sweep(spec, runs)
    print(f"register again (nothing new): {time.perf_counter() - t:.2f} s")

    ids = [r.id for r in runs]
    t = time.perf_counter()
    with mp.get_context("fork").Pool(args.workers) as pool:
        results = pool.starmap(cycle, [(args.db, ids, args.ops, s) for s in range(args.workers)])
    wall = time.perf_counter() - t
    writes = sum(r[1] for r in results)
    errors = [r[2] for r in results if r[2]]
    print(f"{args.workers} processes x {args.ops} claim cycles: {sum(r[0] for r in results)} claims won, "
          f"{writes} write transactions in {wall:.2f} s ({writes / wall:.0f}/s), errors: {errors or 'none'}")

    rng = random.Random(0)
    t = time.perf_counter()
    for rid in ids:
        for epoch in range(1, args.epochs + 1):
            db.record_evaluation(rid, "val", epoch, {k: rng.random() for k in METRICS})
    n_rows = len(ids) * args.epochs * len(METRICS)
    el = time.perf_counter() - t
    print(f"record_evaluation: {len(ids) * args.epochs} evaluations ({n_rows} rows) in {el:.2f} s "
          f"({len(ids) * args.epochs / el:.0f} evaluations/s, one process)")

    for name, fn in (("runs(sweep)", lambda: db.runs("bench")), ("memberships(sweep)", lambda: db.memberships("bench")),
                     ("metrics()", lambda: db.metrics()), ("metrics(completed ids)", lambda: db.metrics(ids)),
                     ("metrics_wide()", lambda: db.metrics_wide())):
        t = time.perf_counter()
        df = fn()
        print(f"{name}: {len(df)} rows in {time.perf_counter() - t:.2f} s")
    with db.engine.connect() as conn:
        print(f"integrity_check: {conn.exec_driver_sql('PRAGMA integrity_check').scalar()}"
              if db.engine.dialect.name == "sqlite" else "")
    db.close()


if __name__ == "__main__":
    main()
