"""`sweep search`: an Optuna search over the alignment weights, on the results database.

    run_search(spec, db, settings, n_trials=24)   # the grid's `search:` block drives it

The study lives in Optuna's own tables in the same database as the results (Optuna's RDB
storage at the same URL), so `optuna.load_study(study_name=..., storage=URL)` and
optuna-dashboard open it as it is. Every trial is a run of the orchestrator: its parameters,
the grid's fixed settings and a seed make a canonical configuration whose hash is the run id;
the run is registered in the results database (as a member of the study's own sweep, table
"trials") and trained by the same scheduler, slots and worker processes as `sweep run`.
So a trial that asks for a setting that already has a finished run reuses its result and
trains nothing, and the grid's completed runs warm-start the study.

Trials use Optuna's ask-and-tell interface in batches of n_parallel: ask, train the batch's
runs through the scheduler, tell each trial its run's outcome (COMPLETE with the objective
from the run's last validation epoch; PRUNED; FAIL for a failed or diverged run). Pruning
happens inside the worker process: it loads the study, reports each validation epoch to its
trial and stops training when the study's pruner says so (the run ends "pruned"). A trial
left running by an interrupted search is adopted by the next one, whose scheduler resumes its
run (from the run's checkpoint) or picks up its finished result.

Parameters of a trial (names as Optuna records them):
    target                     categorical over search.targets
    lambda_sg, lambda_temp     a float in the range (log or linear, optional step); absent
                               when fixed in the grid, or when the `_zero` choice below is True
    lambda_sg_zero, ...        with `zero: true` on a range: categorical [False, True], True
                               meaning the weight is exactly 0 (which a log range cannot reach)
"""

from __future__ import annotations

import copy
import math
import os
import socket
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from model.errors import InputError
from sweep.grid import Membership, RunSpec, SearchRange, SearchSpec, SweepSpec, canonical_config, run_id_for

if TYPE_CHECKING:
    import optuna

    from sweep.db import ResultsDB
    from sweep.executor import PlannedRun, Reporter, SweepOutcome, SweepSettings

STUDY_ATTR = "sgsweep"  # study user attr: how the search is set up (read by workers)
TRIALS_TABLE = "trials"  # the study's sweep: one row per trial
CONFIRM_TABLE = "search_confirm"  # the grid's sweep: the best settings with the grid's seeds
LAMBDAS: tuple[str, ...] = ("lambda_sg", "lambda_temp")
OBJECTIVES: dict[str, tuple[str, ...]] = {
    "l2": ("l2_avg",),
    "collision": ("collision_avg",),
    "both": ("l2_avg", "collision_avg"),
}
SQLITE_TIMEOUT_S = 30.0
VAL_SPLIT = "val"


# --------------------------------------------------------------------------------------------
# Storage and study
# --------------------------------------------------------------------------------------------


def optuna_storage(url: str) -> "optuna.storages.RDBStorage":
    """Optuna's RDB storage at the results database's URL.

    SQLite: the file is in WAL mode (ResultsDB sets it, and it persists in the file); the
    connection timeout is the busy timeout, so a writer waits for the lock instead of failing
    with "database is locked". Python's sqlite3 opens a transaction only before a write, so
    Optuna's read-then-write sessions never hold a stale read snapshot when they start writing.
    """
    import optuna
    from sqlalchemy.engine import make_url

    u = make_url(url)
    kwargs: dict[str, Any] = {}
    if u.get_backend_name() == "sqlite":
        if not u.database or u.database == ":memory:" or "mode=memory" in str(u):
            raise InputError(f"{url}: a search needs a database its worker processes share "
                             "(a SQLite file or a server), not an in-memory one")
        kwargs = {"connect_args": {"timeout": SQLITE_TIMEOUT_S}}
    else:
        kwargs = {"pool_pre_ping": True}
    return optuna.storages.RDBStorage(url, engine_kwargs=kwargs)


def directions(search: SearchSpec) -> list[str]:
    return ["minimize"] * len(OBJECTIVES[search.objective])


def study_attrs(spec: SweepSpec) -> dict[str, Any]:
    """What a worker needs to prune a trial (stored as the study's user attr "sgsweep")."""
    from model.config import RunConfig

    s = _search(spec)
    return {
        "sweep": spec.name,
        "objective": s.objective,
        "metrics": list(OBJECTIVES[s.objective]),
        "pruner": s.pruner,
        "pruner_startup_trials": s.pruner_startup_trials,
        "pruner_warmup_epochs": s.pruner_warmup_epochs,
        "prune_above": s.prune_above,
        "epochs": RunConfig.from_dict(copy.deepcopy(spec.base)).train.epochs,
    }


def make_pruner(attrs: Mapping[str, Any]) -> "optuna.pruners.BasePruner":
    import optuna

    kind = attrs.get("pruner", "none")
    if kind == "none":
        return optuna.pruners.NopPruner()
    if kind == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=int(attrs.get("pruner_startup_trials", 5)),
                                           n_warmup_steps=int(attrs.get("pruner_warmup_epochs", 0)))
    if kind == "hyperband":
        return optuna.pruners.HyperbandPruner(min_resource=1, max_resource=max(1, int(attrs.get("epochs", 1))))
    if kind == "successive_halving":
        return optuna.pruners.SuccessiveHalvingPruner()
    if kind == "threshold":
        # The objectives are minimised: a value above the bound ends the trial.
        return optuna.pruners.ThresholdPruner(upper=float(attrs["prune_above"]))
    raise InputError(f"unknown pruner {kind!r}")


def make_sampler(search: SearchSpec, seed: int) -> "optuna.samplers.BaseSampler":
    import optuna

    s = search.sampler
    if s == "tpe":
        # constant_liar: trials of one batch run at the same time; without it they cluster.
        return optuna.samplers.TPESampler(seed=seed, constant_liar=search.n_parallel > 1)
    if s == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if s == "nsga2":
        # A generation as large as the default (50) would leave a search of a few dozen trials
        # in its random first generation; a quarter of the budget lets it evolve.
        return optuna.samplers.NSGAIISampler(seed=seed, population_size=max(2, min(50, search.n_trials // 4)))
    if s == "gp":
        return optuna.samplers.GPSampler(seed=seed)
    if s == "qmc":
        return optuna.samplers.QMCSampler(seed=seed)
    if s == "cmaes":
        try:
            import cmaes  # noqa: F401
        except ImportError:
            raise InputError("search.sampler cmaes needs the `cmaes` package (pip install cmaes)") from None
        return optuna.samplers.CmaEsSampler(seed=seed)
    raise InputError(f"unknown sampler {s!r}")


def _search(spec: SweepSpec) -> SearchSpec:
    if spec.search is None:
        where = f"{spec.path}: " if spec.path else ""
        raise InputError(f"{where}the grid has no `search:` block (see docs/grid.md, Search)")
    return spec.search


def open_study(spec: SweepSpec, url: str, *, seed_offset: int | None = None) -> "optuna.Study":
    """Create or load the grid's study (directions from the objective); the sampler's seed is
    search.sampler_seed plus the number of trials so far, so that a resumed search does not
    draw the first points again."""
    import optuna

    s = _search(spec)
    storage = optuna_storage(url)
    try:
        existing = optuna.load_study(study_name=s.study, storage=storage)
    except KeyError:
        existing = None
    if existing is not None and [d.name.lower() for d in existing.directions] != directions(s):
        have = ", ".join(d.name.lower() for d in existing.directions)
        raise InputError(f"study {s.study!r} exists with {len(existing.directions)} objective(s) ({have}); "
                         f"objective {s.objective!r} needs {len(directions(s))}: use another search.study")
    n = len(existing.get_trials(deepcopy=False)) if existing is not None else 0
    seed = s.sampler_seed + (n if seed_offset is None else seed_offset)
    attrs = study_attrs(spec)
    study = optuna.create_study(study_name=s.study, storage=storage, directions=directions(s),
                                sampler=make_sampler(s, seed), pruner=make_pruner(attrs), load_if_exists=True)
    study.set_user_attr(STUDY_ATTR, attrs)
    return study


# --------------------------------------------------------------------------------------------
# Parameters <-> settings <-> runs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Setting:
    target: str
    lambda_sg: float
    lambda_temp: float

    def label(self) -> str:
        if self.lambda_sg == 0 and self.lambda_temp == 0:
            return "target=none"
        return f"target={self.target} lambda_sg={self.lambda_sg:.4g} lambda_temp={self.lambda_temp:.4g}"


def _clean(v: float) -> float:
    # A stepped range gives low + k * step in binary floating point (0.30000000000000004);
    # twelve significant digits make it the number the grid writes, so the run ids agree.
    out = float(f"{float(v):.12g}")
    return 0.0 if out == 0 else out


def distributions(search: SearchSpec) -> dict[str, "optuna.distributions.BaseDistribution"]:
    """Every parameter the search can suggest, with its distribution."""
    from optuna.distributions import CategoricalDistribution, FloatDistribution

    out: dict[str, Any] = {"target": CategoricalDistribution(list(search.targets))}
    for name in LAMBDAS:
        r = getattr(search, name)
        if isinstance(r, SearchRange):
            if r.zero:
                out[f"{name}_zero"] = CategoricalDistribution([False, True])
            out[name] = FloatDistribution(r.low, r.high, log=r.log, step=r.step)
    return out


def suggest(trial: "optuna.trial.Trial", search: SearchSpec) -> Setting:
    """Ask the trial for its parameters (define-by-run: a `_zero` choice hides the range)."""
    target = trial.suggest_categorical("target", list(search.targets))
    values: dict[str, float] = {}
    for name in LAMBDAS:
        r = getattr(search, name)
        if not isinstance(r, SearchRange):
            values[name] = float(r)
            continue
        if r.zero and trial.suggest_categorical(f"{name}_zero", [False, True]):
            values[name] = 0.0
            continue
        values[name] = _clean(trial.suggest_float(name, r.low, r.high, log=r.log, step=r.step))
    return Setting(str(target), values["lambda_sg"], values["lambda_temp"])


def setting_from_params(params: Mapping[str, Any], search: SearchSpec) -> Setting | None:
    """The setting a trial's recorded parameters stand for (None: they are incomplete)."""
    if "target" not in params:
        return None
    values: dict[str, float] = {}
    for name in LAMBDAS:
        r = getattr(search, name)
        if not isinstance(r, SearchRange):
            values[name] = float(r)
        elif r.zero and params.get(f"{name}_zero") is True:
            values[name] = 0.0
        elif name in params:
            values[name] = _clean(params[name])
        else:
            return None
    return Setting(str(params["target"]), values["lambda_sg"], values["lambda_temp"])


def params_for(setting: Setting, search: SearchSpec) -> dict[str, Any] | None:
    """Trial parameters giving `setting`, or None when it lies outside the search space."""
    target = setting.target
    if target == "none":  # the baseline: every target is the same run once both weights are 0
        if setting.lambda_sg or setting.lambda_temp:
            return None
        target = search.targets[0]
    if target not in search.targets:
        return None
    params: dict[str, Any] = {"target": target}
    for name in LAMBDAS:
        v = float(getattr(setting, name))
        r = getattr(search, name)
        if not isinstance(r, SearchRange):
            if not math.isclose(v, float(r), rel_tol=1e-9, abs_tol=1e-12):
                return None
            continue
        if r.zero:
            params[f"{name}_zero"] = v == 0
            if v == 0:
                continue
        if not (r.low <= v <= r.high):
            return None
        if r.step is not None:
            k = (v - r.low) / r.step
            if not math.isclose(k, round(k), abs_tol=1e-9):
                return None
        params[name] = v
    return params


def run_config(spec: SweepSpec, setting: Setting, seed: int) -> dict[str, Any]:
    """The canonical configuration of `setting` with the grid's fixed settings and `seed`."""
    d = copy.deepcopy(spec.base)
    d.update(target=setting.target, lambda_sg=float(setting.lambda_sg), lambda_temp=float(setting.lambda_temp),
             seed=int(seed))
    return canonical_config(d)


def setting_runs(spec: SweepSpec, setting: Setting, seeds: Sequence[int]) -> list[RunSpec]:
    out = []
    for seed in seeds:
        cfg = run_config(spec, setting, seed)
        out.append(RunSpec(id=run_id_for(cfg), config=cfg, seed=int(seed)))
    return out


# --------------------------------------------------------------------------------------------
# The results database
# --------------------------------------------------------------------------------------------


def search_sweep_spec(spec: SweepSpec) -> dict[str, Any]:
    """sweeps.spec_json of the study's own sweep (its table "trials" comes from memberships)."""
    grid = spec.to_dict()
    s = _search(spec)
    return {
        "name": s.study,
        "kind": "search",
        "grid_sweep": spec.name,
        "description": f"Optuna study {s.study!r} of sweep {spec.name!r}",
        "paper": None,
        "base": grid["base"],
        "seeds": list(s.seeds),
        "executor": grid["executor"],
        "baseline": spec.baseline,
        "tables": [],
        "search": grid["search"],
    }


def last_val_values(db: "ResultsDB", run_ids: Iterable[str]) -> dict[str, dict[str, float | None]]:
    """run id -> metrics of its last validation epoch (as the report reads them)."""
    from sweep.report_tables import last_val_metrics

    ids = list(dict.fromkeys(run_ids))
    return last_val_metrics(db.metrics(ids)) if ids else {}


def objective_values(metrics: Sequence[Mapping[str, float | None]], keys: Sequence[str]) -> list[float] | None:
    """Per objective key the mean over the runs (seeds); None when any value is missing or NaN."""
    out = []
    for k in keys:
        vals = [m.get(k) for m in metrics]
        if not vals or any(v is None or not math.isfinite(v) for v in vals):
            return None
        out.append(sum(vals) / len(vals))  # type: ignore[arg-type]
    return out


def val_curve(db: "ResultsDB", run_ids: Sequence[str], key: str) -> dict[int, float]:
    """epoch -> mean over the runs of `key` on the validation split (epochs every run has)."""
    from sweep.db import split_metric_key

    name, horizon = split_metric_key(key)
    df = db.metrics(list(run_ids))
    if len(df) == 0:
        return {}
    df = df[(df["split"] == VAL_SPLIT) & (df["name"] == name) & (df["horizon"] == horizon)].dropna(subset=["value"])
    per = df.groupby("epoch")
    out = {}
    for epoch, g in per:
        if g["run_id"].nunique() == len(set(run_ids)):
            out[int(epoch)] = float(g["value"].mean())
    return out


# --------------------------------------------------------------------------------------------
# Warm start from the grid
# --------------------------------------------------------------------------------------------


def _used_run_sets(study: "optuna.Study") -> set[tuple[str, ...]]:
    return {tuple(sorted(t.user_attrs.get("run_ids", []))) for t in study.get_trials(deepcopy=False)
            if t.user_attrs.get("run_ids")}


def warm_start(study: "optuna.Study", spec: SweepSpec, db: "ResultsDB") -> list[int]:
    """Add the grid's completed settings that lie in the search space as completed trials
    (params, objective values, per-epoch values for pruners), each once: the run ids a trial
    stands for are in its user attrs, and a setting whose runs a trial already holds is skipped.
    Returns the numbers of the trials added."""
    import optuna

    s = _search(spec)
    keys = OBJECTIVES[s.objective]
    runs = db.runs(spec.name)
    if len(runs) == 0:
        return []
    done = {str(r["id"]): r for r in runs.to_dict("records") if r["status"] == "completed"}
    settings: dict[Setting, None] = {}
    for r in done.values():
        settings.setdefault(Setting(str(r["target"]), _clean(r["lambda_sg"]), _clean(r["lambda_temp"])), None)
    used = _used_run_sets(study)
    dists = distributions(s)
    added: list[int] = []
    for setting in settings:
        params = params_for(setting, s)
        if params is None:
            continue
        ids = [r.id for r in setting_runs(spec, setting, s.seeds)]
        if not all(i in done for i in ids) or tuple(sorted(ids)) in used:
            continue  # another config (other overrides), seeds missing, or added before
        metrics = last_val_values(db, ids)
        values = objective_values([metrics.get(i, {}) for i in ids], keys)
        if values is None:
            continue
        inter = val_curve(db, ids, keys[0]) if len(keys) == 1 else None
        trial = optuna.trial.create_trial(
            params=params, distributions={k: dists[k] for k in params}, values=values,
            intermediate_values=inter or None,
            user_attrs={"source": "grid", "sweep": spec.name, "run_ids": ids, "setting": setting.label()})
        study.add_trial(trial)
        used.add(tuple(sorted(ids)))
        added.append(len(study.get_trials(deepcopy=False)) - 1)
    return added


# --------------------------------------------------------------------------------------------
# Pruning, in the worker
# --------------------------------------------------------------------------------------------


class TrialPruning:
    """The worker's side of pruning: report a validation epoch to its trial, ask the pruner.

    The pruner is rebuilt from the study's "sgsweep" user attr (the search stores it), so the
    worker prunes exactly as the search was configured.
    """

    def __init__(self, url: str, study_name: str, trial_number: int) -> None:
        import optuna

        storage = optuna_storage(url)
        summary = optuna.load_study(study_name=study_name, storage=storage)
        self.attrs = dict(summary.user_attrs.get(STUDY_ATTR) or {})
        self.study = optuna.load_study(study_name=study_name, storage=storage, pruner=make_pruner(self.attrs))
        study_id = storage.get_study_id_from_name(study_name)
        self.trial = optuna.trial.Trial(self.study, storage.get_trial_id_from_study_id_trial_number(study_id, trial_number))
        self.metric = (self.attrs.get("metrics") or ["l2_avg"])[0]
        self.enabled = len(self.study.directions) == 1 and self.attrs.get("pruner", "none") != "none"

    def should_stop(self, epoch: int, metrics: Mapping[str, float]) -> bool:
        """Report `metrics[metric]` at step `epoch`; True when the trial should be pruned."""
        import optuna

        if not self.enabled:
            return False
        value = metrics.get(self.metric)
        if value is None or not math.isfinite(float(value)):
            return False  # a non-finite loss is the trainer's to call diverged
        try:
            self.trial.report(float(value), int(epoch))
            return bool(self.trial.should_prune())
        except optuna.exceptions.UpdateFinishedTrialError:
            return False  # the search already settled the trial (e.g. it was adopted and told)


def worker_trial_args(study: str, trial_number: int) -> list[str]:
    """What `python -m sweep.worker run` takes to prune its run as `trial_number` of `study`."""
    return ["--study", study, "--trial", str(trial_number)]


# --------------------------------------------------------------------------------------------
# The search loop
# --------------------------------------------------------------------------------------------


@dataclass
class TrialRecord:
    number: int
    setting: Setting
    run_ids: list[str]
    state: str = "RUNNING"  # the Optuna state told
    values: list[float] | None = None
    reused: bool = False  # told from runs that had finished before this search asked


@dataclass
class SearchOutcome:
    study: str
    sweep: str
    n_trials: int  # the search trials the study should hold
    trials: list[TrialRecord] = field(default_factory=list)  # told in this invocation
    warm_started: list[int] = field(default_factory=list)
    adopted: list[int] = field(default_factory=list)
    trained: list[str] = field(default_factory=list)
    interrupted: bool = False
    failed_runs: list[str] = field(default_factory=list)
    confirm: "SweepOutcome | None" = None
    notes: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        if self.interrupted:
            return 130
        if self.failed_runs:
            return 1
        if self.confirm is not None and self.confirm.exit_code:
            return self.confirm.exit_code
        return 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "study": self.study,
            "sweep": self.sweep,
            "n_trials": self.n_trials,
            "trials": [{"number": t.number, "state": t.state, "values": t.values, "reused": t.reused,
                        "run_ids": t.run_ids, "target": t.setting.target, "lambda_sg": t.setting.lambda_sg,
                        "lambda_temp": t.setting.lambda_temp} for t in self.trials],
            "warm_started": self.warm_started,
            "adopted": self.adopted,
            "trained": self.trained,
            "interrupted": self.interrupted,
            "failed_runs": self.failed_runs,
            "confirm": self.confirm.to_dict() if self.confirm is not None else None,
            "notes": self.notes,
            "exit_code": self.exit_code,
        }


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _state_for(statuses: Sequence[str]) -> str | None:
    """The Optuna state a trial's runs end it in; None while any is unfinished."""
    if any(st in ("failed", "diverged") for st in statuses):
        return "FAIL"
    if any(st == "pruned" for st in statuses):
        return "PRUNED"
    if statuses and all(st == "completed" for st in statuses):
        return "COMPLETE"
    return None


ReporterFactory = Callable[[], "Reporter"]


class Search:
    """One `sweep search` invocation: warm start, adopt, ask/train/tell, confirm.

    Up to `parallel()` trials are in flight at once. The scheduler asks for more work each time
    a run ends, so a trial that finishes early (pruned, diverged, a faster setting) is told at
    once and the next trial starts in its slots while the others keep training.
    """

    def __init__(self, spec: SweepSpec, db: "ResultsDB", settings: "SweepSettings", reporter: ReporterFactory, *,
                 n_trials: int | None = None, n_parallel: int | None = None, gpus: Sequence[str] | None = None,
                 note: Callable[[str], None] | None = None, install_signal_handlers: bool = True,
                 scheduler_options: Mapping[str, Any] | None = None) -> None:
        self.spec = spec
        self.search = _search(spec)
        self.db = db
        self.settings = settings
        self.reporter = reporter
        self.n_trials = self.search.n_trials if n_trials is None else n_trials
        if self.n_trials < 0:
            raise InputError(f"--trials must be at least 0, got {self.n_trials}")
        self.gpus = list(gpus) if gpus is not None else None
        self.keys = OBJECTIVES[self.search.objective]
        self.note = note or (lambda msg: None)
        self.install_signal_handlers = install_signal_handlers
        self.host = socket.gethostname()
        self._n_parallel = n_parallel
        self._prune = self.search.pruner != "none"
        # Passed on to every SweepScheduler (worker_argv, prepare_argv: other workers, in tests).
        self.scheduler_options = dict(scheduler_options or {})

    # --- parallelism

    def slots_available(self) -> int:
        from sweep.executor import detect_gpus, plan_slots

        if self.gpus is None:
            self.gpus = detect_gpus()
        return len(plan_slots(1 << 20, gpus=self.gpus, runs_per_gpu=self.settings.runs_per_gpu, jobs=self.settings.jobs))

    def parallel(self) -> int:
        """Trials at a time: n_parallel, bounded by the executor's slots (a trial has a run per seed)."""
        want = self._n_parallel if self._n_parallel is not None else self.search.n_parallel
        if want < 1:
            raise InputError(f"--parallel must be at least 1, got {want}")
        return max(1, min(want, self.slots_available() // max(1, len(self.search.seeds))))

    # --- trials

    def _search_trials(self, study: "optuna.Study") -> list["optuna.trial.FrozenTrial"]:
        return [t for t in study.get_trials(deepcopy=False) if t.user_attrs.get("source") == "search"]

    def _open_trial(self, study: "optuna.Study", number: int) -> "optuna.trial.Trial":
        import optuna

        storage = study._storage  # the storage the study was opened with (public on BaseStudy only in part)
        sid = storage.get_study_id_from_name(study.study_name)
        return optuna.trial.Trial(study, storage.get_trial_id_from_study_id_trial_number(sid, number))

    def _runs_of(self, setting: Setting) -> list[RunSpec]:
        return setting_runs(self.spec, setting, self.search.seeds)

    def _register(self, records: Sequence[TrialRecord]) -> None:
        runs: list[tuple[RunSpec, list[Membership]]] = []
        for rec in records:
            for r in self._runs_of(rec.setting):
                runs.append((r, [Membership(TRIALS_TABLE, f"trial {rec.number}", rec.number, None)]))
        self.db.add_runs(self.search.study, runs, sweep_spec=search_sweep_spec(self.spec))

    def _tell(self, study: "optuna.Study", rec: TrialRecord, statuses: Sequence[str]) -> bool:
        """Tell the trial its runs' outcome; False while a run is unfinished."""
        from optuna.trial import TrialState

        state = _state_for(statuses)
        if state is None:
            return False
        trial = self._open_trial(study, rec.number)
        try:
            trial.set_user_attr("run_status", list(statuses))
        except Exception:  # finished meanwhile by another process: it is told already
            pass
        if state == "COMPLETE":
            metrics = last_val_values(self.db, rec.run_ids)
            values = objective_values([metrics.get(i, {}) for i in rec.run_ids], self.keys)
            if values is None:
                state = "FAIL"
            else:
                rec.values = values
                study.tell(rec.number, values if len(values) > 1 else values[0], skip_if_finished=True)
        if state == "PRUNED":
            study.tell(rec.number, state=TrialState.PRUNED, skip_if_finished=True)
        if state == "FAIL":
            study.tell(rec.number, state=TrialState.FAIL, skip_if_finished=True)
        rec.state = state
        return True

    def _ask(self, study: "optuna.Study") -> TrialRecord:
        trial = study.ask()
        trial.set_user_attr("source", "search")
        trial.set_user_attr("sweep", self.spec.name)
        trial.set_user_attr("host", self.host)
        trial.set_user_attr("pid", os.getpid())
        setting = suggest(trial, self.search)
        ids = [r.id for r in self._runs_of(setting)]
        trial.set_user_attr("run_ids", ids)
        trial.set_user_attr("setting", setting.label())
        return TrialRecord(trial.number, setting, ids)

    def _adopt(self, study: "optuna.Study", outcome: SearchOutcome) -> list[TrialRecord]:
        """Running trials of this study left by a search that is gone (killed, interrupted)."""
        from optuna.trial import TrialState

        out = []
        for t in self._search_trials(study):
            if t.state != TrialState.RUNNING:
                continue
            host, pid = t.user_attrs.get("host"), t.user_attrs.get("pid")
            if host == self.host and isinstance(pid, int) and pid != os.getpid() and _pid_alive(pid):
                continue  # another live search on this machine holds it
            setting = setting_from_params(t.params, self.search)
            if setting is None:
                study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
                outcome.notes.append(f"trial {t.number} had no complete parameters (its search stopped "
                                     "while asking): marked failed")
                continue
            ids = [r.id for r in self._runs_of(setting)]
            out.append(TrialRecord(t.number, setting, ids))
            outcome.adopted.append(t.number)
        return out

    def _schedule(self, sweep: str, planned: Sequence["PlannedRun"], **options: Any) -> "SweepOutcome":
        from sweep.executor import SweepScheduler

        # A pruned run's worker reports to its trial through Optuna: imported once, in the fork server.
        preload = ("optuna", "sweep.search") if self._prune else ()
        sched = SweepScheduler(self.db, sweep, planned, self.settings, self.reporter(), gpus=self.gpus,
                               install_signal_handlers=self.install_signal_handlers, preload=preload,
                               **{**self.scheduler_options, **options})
        return sched.run()

    def _planned(self, records: Sequence[TrialRecord]) -> list["PlannedRun"]:
        """The unfinished runs of `records`' trials, as the scheduler takes them."""
        from sweep.executor import PlannedRun

        runs: dict[str, RunSpec] = {}
        labels: dict[str, str] = {}
        trial_of: dict[str, int] = {}
        for rec in records:
            for r in self._runs_of(rec.setting):
                runs.setdefault(r.id, r)
                labels.setdefault(r.id, f"trial {rec.number}: {rec.setting.label()}")
                trial_of.setdefault(r.id, rec.number)  # a run two trials share reports to the first
        statuses = self.db.statuses(list(runs))
        # A pruned search's worker reports each validation epoch to its trial: the trial is on its argv.
        return [PlannedRun(id=r.id, config=r.config, seed=r.seed, labels=(labels[r.id],),
                           worker_args=tuple(worker_trial_args(self.search.study, trial_of[r.id]))
                           if self._prune else ())
                for rid, r in runs.items() if _state_for([statuses.get(rid, "pending")]) is None]

    def _tell_finished(self, study: "optuna.Study", outcome: SearchOutcome, in_flight: list[TrialRecord]) -> None:
        """Tell every trial of `in_flight` whose runs are all finished; keep the others."""
        statuses = self.db.statuses([i for rec in in_flight for i in rec.run_ids])
        still: list[TrialRecord] = []
        for rec in in_flight:
            st = [statuses.get(i, "pending") for i in rec.run_ids]
            if self._tell(study, rec, st):
                outcome.trials.append(rec)
                outcome.failed_runs.extend(i for i, x in zip(rec.run_ids, st) if x == "failed")
            else:
                still.append(rec)
        in_flight[:] = still

    def _ask_more(self, study: "optuna.Study", outcome: SearchOutcome, in_flight: list[TrialRecord],
                  width: int) -> list[TrialRecord]:
        """Ask trials until `width` are in flight or the study holds n_trials; the new ones.
        A setting whose runs have finished already is told their result and trains nothing."""
        started: list[TrialRecord] = []
        have = len(self._search_trials(study))  # finished and in flight, this search's kind only
        while len(in_flight) < width and have < self.n_trials:
            rec = self._ask(study)
            have += 1
            self._register([rec])
            statuses = self.db.statuses(rec.run_ids)
            if len(statuses) == len(rec.run_ids) and _state_for([statuses[i] for i in rec.run_ids]):
                rec.reused = True
                self._tell(study, rec, [statuses[i] for i in rec.run_ids])
                outcome.trials.append(rec)
                continue
            in_flight.append(rec)
            started.append(rec)
        return started

    def _prepare_configs(self) -> list[dict[str, Any]]:
        """One configuration per target the search may ask for, so that the shared preparation
        builds every target's texts and embeddings before the first trial (the weights do not
        change what is prepared; any non-zero one makes the run carry its target)."""
        seed = self.search.seeds[0]
        return [run_config(self.spec, Setting(t, 1.0, 1.0), seed) for t in self.search.targets]

    def run(self, *, confirm: int | None = None) -> SearchOutcome:
        s = self.search
        outcome = SearchOutcome(study=s.study, sweep=self.spec.name, n_trials=self.n_trials)
        study = open_study(self.spec, self.db.url)
        if s.warm_start:
            outcome.warm_started = warm_start(study, self.spec, self.db)
            if outcome.warm_started:
                self.note(f"warm start: {len(outcome.warm_started)} completed grid setting(s) added as trials")
        in_flight = self._adopt(study, outcome)
        if in_flight:
            self.note(f"continuing {len(in_flight)} trial(s) of an earlier search: "
                      f"{', '.join(str(r.number) for r in in_flight)}")
            self._register(in_flight)
        width = self.parallel()

        def refill() -> list["PlannedRun"]:
            self._tell_finished(study, outcome, in_flight)
            return self._planned(self._ask_more(study, outcome, in_flight, width))

        while True:
            self._tell_finished(study, outcome, in_flight)
            self._ask_more(study, outcome, in_flight, width)
            if not in_flight:
                break
            before = [r.number for r in in_flight]
            # Slots for the trials still to come, no more: on CPU more slots mean fewer threads each.
            to_ask = max(0, self.n_trials - len(self._search_trials(study)))
            trials_at_once = max(len(in_flight), min(width, len(in_flight) + to_ask))
            sched = self._schedule(s.study, self._planned(in_flight), refill=refill,
                                   planned_slots=trials_at_once * len(s.seeds),
                                   prepare_configs=self._prepare_configs())
            outcome.trained.extend(t for t in sched.trained if t not in outcome.trained)
            if sched.interrupted:
                outcome.interrupted = True
            if sched.prepare_returncode:
                raise InputError(f"the shared preparation failed (exit {sched.prepare_returncode}); "
                                 "no trial was trained") if sched.prepare_returncode == 2 else RuntimeError(
                    f"the shared preparation failed (exit {sched.prepare_returncode})")
            self._tell_finished(study, outcome, in_flight)
            if outcome.interrupted:
                break
            if [r.number for r in in_flight] == before and not sched.trained:
                # Their runs are neither finished nor trainable here (held by a process that
                # is gone without going stale yet): the next `sweep search` adopts them.
                outcome.notes.append(f"trial(s) {', '.join(map(str, before))} left running: their runs are "
                                     "held by another process")
                break
        if confirm and not outcome.interrupted:
            outcome.confirm = self.confirm(study, confirm)
        return outcome

    # --- confirmation

    def confirm(self, study: "optuna.Study", k: int) -> "SweepOutcome":
        """Train the k best settings with every seed of the grid, as table search_confirm of
        the grid's sweep (with the baseline as its first row), so the report sets them
        against the baseline like any other row."""
        chosen = best_settings(study, self.search, k)
        if not chosen:
            raise InputError(f"study {self.search.study!r} has no completed trial to confirm")
        base_cfg = self.spec.baseline_config
        base_runs = []
        for seed in self.spec.seeds:
            cfg = copy.deepcopy(base_cfg)
            cfg["seed"] = seed
            base_runs.append(RunSpec(id=run_id_for(cfg), config=cfg, seed=seed))
        rows: list[tuple[RunSpec, list[Membership]]] = [
            (r, [Membership(CONFIRM_TABLE, self.spec.baseline, 0, None)]) for r in base_runs]
        labels: dict[str, str] = {r.id: f"{CONFIRM_TABLE}: {self.spec.baseline}" for r in base_runs}
        for i, (setting, numbers) in enumerate(chosen, start=1):
            label = f"{setting.label()} (trial {numbers[0]})"
            for r in setting_runs(self.spec, setting, self.spec.seeds):
                rows.append((r, [Membership(CONFIRM_TABLE, label, i, None)]))
                labels.setdefault(r.id, f"{CONFIRM_TABLE}: {label}")
        self.db.add_runs(self.spec.name, rows, replace_table=CONFIRM_TABLE)
        all_runs = list({r.id: r for r, _ in rows}.values())
        self.note(f"confirming {len(chosen)} setting(s) with seeds {', '.join(map(str, self.spec.seeds))} "
                  f"as table {CONFIRM_TABLE!r} of sweep {self.spec.name!r}")
        from sweep.executor import PlannedRun

        return self._schedule(self.spec.name, [PlannedRun(id=r.id, config=r.config, seed=r.seed, labels=(labels[r.id],))
                                               for r in all_runs])


def best_settings(study: "optuna.Study", search: SearchSpec, k: int) -> list[tuple[Setting, list[int]]]:
    """The k best distinct settings: by value (one objective), or spread along the Pareto front
    sorted by the first objective, both ends included (two objectives). Each with the trial
    numbers that hold it."""
    from optuna.trial import TrialState

    if k < 1:
        raise InputError(f"--confirm must be at least 1, got {k}")
    complete = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    holders: dict[Setting, list[int]] = {}
    for t in complete:
        s = setting_from_params(t.params, search)
        if s is not None:
            holders.setdefault(_canonical_setting(s), []).append(t.number)
    if len(study.directions) == 1:
        ranked = sorted(complete, key=lambda t: (t.value, t.number))
    else:
        front = sorted(study.best_trials, key=lambda t: (t.values[0], t.values[1], t.number))
        if len(front) > k:
            idx = sorted({round(i * (len(front) - 1) / (k - 1)) for i in range(k)}) if k > 1 else [0]
            front = [front[i] for i in idx]
        ranked = front
    out: list[tuple[Setting, list[int]]] = []
    seen: set[Setting] = set()
    for t in ranked:
        s = setting_from_params(t.params, search)
        if s is None:
            continue
        c = _canonical_setting(s)
        if c in seen:
            continue
        seen.add(c)
        out.append((c, holders.get(c, [t.number])))
        if len(out) == k:
            break
    return out


def _canonical_setting(s: Setting) -> Setting:
    return Setting("none", 0.0, 0.0) if s.lambda_sg == 0 and s.lambda_temp == 0 else s


def describe_trials(study: "optuna.Study") -> list[dict[str, Any]]:
    """Every trial as a plain dict (number, state, source, params, values, run ids)."""
    out = []
    for t in study.get_trials(deepcopy=False):
        out.append({"number": t.number, "state": t.state.name, "source": t.user_attrs.get("source"),
                    "params": dict(t.params), "values": list(t.values) if t.values is not None else None,
                    "run_ids": list(t.user_attrs.get("run_ids", [])), "setting": t.user_attrs.get("setting")})
    return out


def print_summary(study: "optuna.Study", search: SearchSpec, console: Any) -> None:
    """The best trial (one objective) or the Pareto front (two) as a rich table."""
    from rich.table import Table
    from optuna.trial import TrialState

    keys = OBJECTIVES[search.objective]
    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not done:
        console.print("no completed trial yet")
        return
    if len(keys) == 1:
        rows = sorted(done, key=lambda t: (t.value, t.number))[:5]
        title = f"study {study.study_name}: best trials by {keys[0]}"
    else:
        rows = sorted(study.best_trials, key=lambda t: (t.values[0], t.number))
        title = f"study {study.study_name}: Pareto front of {' and '.join(keys)}"
    table = Table(title=title, title_justify="left")
    for col in ("trial", "source", "setting", *keys):
        table.add_column(col, justify="right" if col in keys or col == "trial" else "left")
    for t in rows:
        s = setting_from_params(t.params, search)
        table.add_row(str(t.number), str(t.user_attrs.get("source", "")), s.label() if s else "?",
                      *(f"{v:.4f}" for v in t.values))
    console.print(table)
    counts: dict[str, int] = {}
    for t in study.get_trials(deepcopy=False):
        counts[t.state.name.lower()] = counts.get(t.state.name.lower(), 0) + 1
    console.print(f"{sum(counts.values())} trials: " + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))


__all__ = [
    "CONFIRM_TABLE", "OBJECTIVES", "Search", "SearchOutcome", "Setting", "TrialPruning", "best_settings",
    "describe_trials", "distributions", "make_pruner", "make_sampler", "open_study", "optuna_storage",
    "params_for", "print_summary", "run_config", "setting_from_params", "setting_runs",
    "suggest", "warm_start", "worker_trial_args",
]
