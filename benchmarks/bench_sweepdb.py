"""The results database at scale, on SQLite and PostgreSQL: planning, status, claims, load.

    python benchmarks/bench_sweepdb.py [--runs 10000] [--agents 8] [--claims 2000]
                                       [--backends sqlite,postgresql] [--epochs 6] [--load-s 20]
                                       [--repeats 3] [--compare-with OTHER_CHECKOUT]

Prints the machine (CPU, load average, the fp32 matmul peak of one thread), then per backend
(PostgreSQL: SGSWEEP_TEST_POSTGRES_URL's server, else a throwaway one started as the tests
start theirs), for this checkout and, with --compare-with, for another checkout of sgsweep
(its code on PYTHONPATH, its own new database), the two alternated command by command:
- `sweep run GRID --dry-run --json` of a grid of about --runs runs (a new interpreter, as a
  person types it; the median of --repeats);
- registering it, and registering it again (which adds nothing), in a process of that code;
- `sweep status --sweep NAME` and `--json` (wall, new interpreters, medians), the same status
  computed and rendered in a process of that code (the fastest of 5), and the imports of the
  status command (the sum of `python -X importtime`'s own times: what it loads);
then for this checkout alone:
- claims per second with --agents processes racing through the sweep's runs in plan order
  (claim + finish, as schedulers do) over --claims runs, and whether every run was claimed
  exactly once; the status again with those runs finished;
- the scheduler's own database load per running run: statements per second issued by a
  the local driver holding --agents running runs (workers that only sleep) over --load-s s;
- record_evaluation throughput and the DataFrame reads the report makes.
Each backend and checkout gets a new, empty database. Every new interpreter finds the checkouts'
modules compiled (their __pycache__ folders), as an installed sgsweep has them.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import multiprocessing as mp
import os
import platform
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the throwaway PostgreSQL server of the tests

from machine_info import MATMUL_N, cpu_model, matmul_peaks  # noqa: E402

from sweep.db import ResultsDB  # noqa: E402
from sweep.grid.expand import expand  # noqa: E402
from sweep.grid.loading import load_grid

METRICS = {f"{n}_{h}": 0.0 for n in ("l2", "collision") for h in ("1s", "2s", "3s", "avg")} | {"loss": 0.0}
SWEEP = "bench"


def grid_text(runs: int) -> str:
    """One baseline row and an a x b grid of lambda values: about `runs` runs, one seed."""
    a = max(1, int(math.sqrt(runs - 1)))
    b = max(1, (runs - 1) // a)
    sg = ", ".join(f"{(i + 1) / a:.5f}" for i in range(a))
    temp = ", ".join(f"{(i + 1) / b:.5f}" for i in range(b))
    return f"""\
name: {SWEEP}
seeds: {{count: 1}}
baseline: LAW
tables:
  main:
    include:
      - {{label: LAW, target: none}}
  sweep:
    label: "sg={{lambda_sg}} temp={{lambda_temp}}"
    grid:
      target: [scene_graph]
      lambda_sg: [{sg}]
      lambda_temp: [{temp}]
"""


def _env(url: str, code: Path = ROOT) -> dict[str, str]:
    # Every interpreter the bench starts finds each checkout's modules compiled, as a user's
    # install has them (pip compiles on install; an editable install on first import), even
    # where this environment says not to write bytecode (precompile).
    env = {**os.environ, "SGSWEEP_DB": url, "PYTHONPATH": str(code)}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def precompile(code: Path) -> None:
    """Compile a checkout's packages into their __pycache__ folders, as a first import does
    (its site-packages are compiled already)."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", str(code / "sweep"), str(code / "model")],
                   env=_env("", code), check=True, capture_output=True, timeout=600)


def cli(args: list[str], url: str, cwd: Path, code: Path = ROOT) -> tuple[float, int, int]:
    """Wall seconds, exit status and stdout bytes of `sweep ARGS` in a new interpreter, with
    the sgsweep of `code` (a checkout)."""
    t = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "sweep.cli", *args], capture_output=True, cwd=cwd,
                         env=_env(url, code), timeout=600)
    wall = time.perf_counter() - t
    if out.returncode:
        print(f"  ({code}: `sweep {' '.join(args)}` exited {out.returncode}: "
              f"{out.stderr.decode(errors='replace').strip()[-400:]})")
    return wall, out.returncode, len(out.stdout)


# Run in a process of a checkout's own code (this one's or --compare-with's): only what every
# version has (load_grid, expand, ResultsDB.register_sweep, compute_status, render_status).
_REGISTER = """
import json, sys, time
from pathlib import Path
from sweep.db import ResultsDB
from sweep.grid.expand import expand
from sweep.grid.loading import load_grid
spec = load_grid(Path(sys.argv[1])); runs = expand(spec)
db = ResultsDB(sys.argv[2])
t = time.perf_counter(); db.register_sweep(spec, runs); first = time.perf_counter() - t
t = time.perf_counter(); db.register_sweep(spec, runs); again = time.perf_counter() - t
print(json.dumps({"runs": len(runs), "register": first, "again": again}))
"""
_STATUS = """
import io, json, sys, time
from rich.console import Console
from sweep.db import ResultsDB
from sweep.status import compute_status, render_status
db = ResultsDB(sys.argv[1])
best = None
for _ in range(5):
    t = time.perf_counter(); st = compute_status(db, sys.argv[2]); t1 = time.perf_counter()
    render_status(st, Console(file=io.StringIO(), width=120)); t2 = time.perf_counter()
    best = (t1 - t, t2 - t1) if best is None or t2 - t < sum(best) else best
print(json.dumps({"compute": best[0], "render": best[1]}))
"""


def in_code(script: str, args: list[str], url: str, code: Path, cwd: Path) -> dict:
    """What `script` prints last (JSON), run by the sgsweep of `code` in `cwd` (a folder of no
    checkout: python -c puts the working folder first on the path)."""
    out = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True, env=_env(url, code),
                         cwd=cwd, timeout=1200)
    if out.returncode:
        raise SystemExit(f"{code}: {out.stderr.strip().splitlines()[-1] if out.stderr.strip() else out.returncode}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def imports_s(url: str, cwd: Path, code: Path) -> tuple[float, int]:
    """Seconds and modules of what `sweep status --sweep NAME` imports (-X importtime's own
    times, summed)."""
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "sweep.cli", "status", "--sweep", SWEEP],
                         capture_output=True, text=True, cwd=cwd, env=_env(url, code), timeout=600)
    own = [int(line.split("|")[0].split(":")[1]) for line in out.stderr.splitlines()
           if line.startswith("import time:") and line.split("|")[0].split(":")[1].strip().isdigit()]
    return sum(own) / 1e6, len(own)


def side_by_side(grid: Path, urls: dict[str, str], codes: dict[str, Path], work: Path, repeats: int) -> None:
    """The planning, registration and status figures of each checkout, commands alternated."""
    names = list(codes)

    def alternated(args: list[str]) -> dict[str, float]:
        walls: dict[str, list[float]] = {n: [] for n in names}
        for _ in range(repeats):
            for n in names:
                wall, rc, _size = cli(args, urls[n], work, codes[n])
                if rc:
                    raise SystemExit(f"{n}: `sweep {' '.join(args)}` exited {rc}")
                walls[n].append(wall)
        return {n: statistics.median(w) for n, w in walls.items()}

    def line(what: str, figures: dict[str, str]) -> None:
        print(f"  {what}: " + "; ".join(f"{n} {v}" for n, v in figures.items()))

    dry = alternated(["run", str(grid), "--dry-run", "--json"])
    line("`sweep run GRID --dry-run --json` (wall, median)", {n: f"{v:.2f} s" for n, v in dry.items()})
    reg = {n: in_code(_REGISTER, [str(grid), urls[n]], urls[n], codes[n], work) for n in names}
    line("register the sweep / again (nothing new)", {n: f"{r['register']:.2f} s / {r['again']:.2f} s"
                                                       for n, r in reg.items()})
    for args in (["status", "--sweep", SWEEP], ["status", "--sweep", SWEEP, "--json"]):
        walls = alternated(args)
        line(f"`sweep {' '.join(args[:1] + ['--sweep', 'NAME'] + args[3:])}` (wall, median)",
             {n: f"{v:.2f} s" for n, v in walls.items()})
    inproc = {n: in_code(_STATUS, [urls[n], SWEEP], urls[n], codes[n], work) for n in names}
    line("the same status in process: compute + render (fastest of 5)",
         {n: f"{r['compute']:.3f} + {r['render']:.3f} s" for n, r in inproc.items()})
    imports = {n: imports_s(urls[n], work, codes[n]) for n in names}
    line("imports of `sweep status` (-X importtime, summed)", {n: f"{s:.2f} s ({m} modules)"
                                                                 for n, (s, m) in imports.items()})


def in_process_status(db: ResultsDB) -> tuple[float, float]:
    from rich.console import Console

    from sweep.status import compute_status, render_status

    t = time.perf_counter()
    st = compute_status(db, SWEEP)
    t1 = time.perf_counter()
    render_status(st, Console(file=io.StringIO(), width=120))
    return t1 - t, time.perf_counter() - t1


def agent(url: str, quota: int, ready: mp.Queue, go: mp.Event, out: mp.Queue) -> None:
    """From `go`: claim and finish runs until `quota` are done or none is left, as a scheduler
    does: through the sweep's claimable runs in plan order (read once), one conditional UPDATE
    per try, a run another agent took first being skipped."""
    db = ResultsDB(url, migrate=False)
    order = db.claimable(SWEEP)
    claimed: list[str] = []
    error = None
    ready.put(os.getpid())
    go.wait()
    t = time.perf_counter()
    try:
        for rid in order:
            if len(claimed) >= quota:
                break
            if not db.claim(rid, host="bench", pid=os.getpid(), device="cpu"):
                continue
            claimed.append(rid)
            db.finish(rid, "completed", train_seconds=1.0)
    except Exception as exc:  # reported, not raised: whether any occur is the point
        error = f"{type(exc).__name__}: {exc}"
    finally:
        db.close()
    out.put((claimed, error, time.perf_counter() - t))


def race(url: str, agents: int, claims: int) -> None:
    ctx = mp.get_context("spawn")
    out: mp.Queue = ctx.Queue()
    ready: mp.Queue = ctx.Queue()
    go = ctx.Event()
    quota = math.ceil(claims / agents)
    procs = [ctx.Process(target=agent, args=(url, quota, ready, go, out)) for _ in range(agents)]
    for p in procs:
        p.start()
    for _ in procs:
        ready.get(timeout=600)
    go.set()
    results = [out.get(timeout=1200) for _ in procs]
    wall = max(r[2] for r in results)
    for p in procs:
        p.join()
    ids = [rid for claimed, _, _ in results for rid in claimed]
    errors = [e for _, e, _ in results if e]
    db = ResultsDB(url, migrate=False)
    attempts = {r["id"]: r["attempts"] for r in db.run_states(ids=ids)}
    db.close()
    once = len(ids) == len(set(ids)) and all(a == 1 for a in attempts.values())
    print(f"  claims: {agents} agents racing claim + finish in plan order: {len(ids)} runs in {wall:.2f} s "
          f"({len(ids) / wall:.0f} claims/s), each claimed once: {once}, errors: {errors or 'none'}")


def scheduler_load(url: str, planned: list, workers: int, seconds: float, results_dir: Path) -> None:
    """Statements per second of a scheduler's own engine while `workers` runs are running."""
    from rich.console import Console
    from sqlalchemy import event

    from sweep.execution.driver import Driver
    from sweep.execution.local import LocalBackend
    from sweep.execution.settings import SweepSettings
    from sweep.live import PlainReporter

    db = ResultsDB(url, migrate=False)
    count = {"n": 0, "on": False}

    @event.listens_for(db.engine, "before_cursor_execute")
    def _count(*_args):
        if count["on"]:
            count["n"] += 1

    settings = SweepSettings(results_dir=results_dir, db_url=url, jobs=workers, progress=False, launch="exec")
    sleeper = [sys.executable, "-c", f"import time; time.sleep({seconds + 60})"]
    backend = LocalBackend(settings, gpus=[], worker_argv=lambda run, slot, attempt: sleeper,
                           prepare_argv=lambda path: [sys.executable, "-c", "pass"])
    scheduler = Driver(db, SWEEP, planned, settings,
                       PlainReporter(Console(file=io.StringIO()), stale_after_s=settings.stale_after_s), backend,
                       install_signal_handlers=False)
    thread = threading.Thread(target=scheduler.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 300
    while len(backend.active) < workers and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)  # past the launch burst
    count["on"] = True
    time.sleep(seconds)
    count["on"] = False
    running = len(backend.active)
    scheduler.request_stop()
    thread.join(timeout=120)
    db.close()
    rate = count["n"] / seconds
    print(f"  scheduler load: {count['n']} statements in {seconds:.0f} s with {running} running runs of a "
          f"{len(planned)}-run sweep: {rate:.1f}/s, {rate / max(1, running):.2f}/s per running run "
          f"(each worker adds its own heartbeat: 1 UPDATE per {settings.heartbeat_s:g} s)")


def bench(urls: dict[str, str], grid: Path, args: argparse.Namespace, work: Path, codes: dict[str, Path]) -> None:
    url = urls["this"]
    print(f"database: {url.split('@')[-1] if '@' in url else url}")
    side_by_side(grid, urls, codes, work, args.repeats)

    spec = load_grid(grid)
    runs = expand(spec)
    db = ResultsDB(url)

    def status(when: str) -> None:
        compute, render = in_process_status(db)
        wall, rc, _ = cli(["status", "--sweep", SWEEP], url, work)
        wall_json, rc_json, size = cli(["status", "--sweep", SWEEP, "--json"], url, work)
        print(f"  status ({when}): `sweep status --sweep NAME` {wall:.2f} s wall (exit {rc}), --json {wall_json:.2f} s "
              f"({size / 1e6:.1f} MB); in this process: compute {compute:.2f} s + render {render:.2f} s")

    race(url, args.agents, args.claims)
    ids = [r.id for r in runs]
    status(f"{args.claims} completed")

    planned_ids = set(db.claimable(SWEEP, limit=len(ids)))
    from sweep.execution.agent import planned_from_specs

    planned = [p for p in planned_from_specs(runs) if p.id in planned_ids]
    scheduler_load(url, planned, args.agents, args.load_s, work / "results")
    status(f"{args.claims} completed, {args.agents} cancelled when the scheduler stopped")

    rng = random.Random(0)
    some = ids[: min(len(ids), 2000)]
    t = time.perf_counter()
    for rid in some:
        for epoch in range(1, args.epochs + 1):
            db.record_evaluation(rid, "val", epoch, {k: rng.random() for k in METRICS})
    el = time.perf_counter() - t
    print(f"  record_evaluation: {len(some) * args.epochs} evaluations in {el:.2f} s "
          f"({len(some) * args.epochs / el:.0f}/s, one process)")
    for name, fn in (("runs(sweep)", lambda: db.runs(SWEEP)), ("memberships(sweep)", lambda: db.memberships(SWEEP)),
                     ("metrics()", lambda: db.metrics()), ("metrics_wide()", lambda: db.metrics_wide())):
        t = time.perf_counter()
        df = fn()
        print(f"  {name}: {len(df)} rows in {time.perf_counter() - t:.2f} s")
    db.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10_000)
    ap.add_argument("--agents", type=int, default=8)
    ap.add_argument("--claims", type=int, default=2000)
    ap.add_argument("--backends", default="sqlite,postgresql")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--load-s", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3, help="runs of each timed command (the median is printed)")
    ap.add_argument("--compare-with", type=Path, default=None,
                    help="another checkout of sgsweep (e.g. the main line): its planning, registration and "
                         "status figures beside this one's, measured alternately on the same machine")
    args = ap.parse_args()
    codes = {"this": ROOT}
    if args.compare_with is not None:
        other = args.compare_with.resolve()
        if not (other / "sweep" / "cli.py").is_file():
            raise SystemExit(f"--compare-with: {other} is not a checkout of sgsweep (no sweep/cli.py)")
        codes["other"] = other

    peaks = matmul_peaks()
    print(f"machine: {cpu_model()}, nproc={os.cpu_count()}, python {platform.python_version()}, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"fp32 matmul peak {peaks['best']:.1f} GFLOP/s ({MATMUL_N}x{MATMUL_N}, one process; torch.mm "
          f"{peaks['blas']:.1f}, oneDNN {peaks.get('onednn', float('nan')):.1f})")
    if len(codes) > 1:
        print(f"this: {ROOT}; other: {codes['other']}")
    for code in codes.values():
        precompile(code)
    with tempfile.TemporaryDirectory(prefix="bench-sweepdb-") as tmp:
        work = Path(tmp)
        grid = work / "grid.yaml"
        grid.write_text(grid_text(args.runs))
        t = time.perf_counter()
        spec = load_grid(grid)
        t1 = time.perf_counter()
        runs = expand(spec)
        t2 = time.perf_counter()
        print(f"plan in this process: load + validate {t1 - t:.2f} s, expand {t2 - t1:.2f} s: {len(runs)} runs")
        for backend in [b.strip() for b in args.backends.split(",") if b.strip()]:
            if backend == "sqlite":
                bench({n: f"sqlite:///{work / f'bench-{n}.db'}" for n in codes}, grid, args, work, codes)
            elif backend == "postgresql":
                from pg_server import ServerUnavailable, start_server

                try:
                    server = start_server()
                except ServerUnavailable as exc:
                    print(f"database: postgresql: not measured ({exc})")
                    continue
                try:
                    bench({n: server.new_database(f"bench_{n}") for n in codes}, grid, args, work, codes)
                finally:
                    server.stop()
            else:
                raise SystemExit(f"--backends: {backend!r} is not sqlite or postgresql")
    print(f"load average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
