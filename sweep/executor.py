"""The local executor: slots (a GPU or a share of the CPU cores each), one subprocess per run,
and the scheduling loop that drives a sweep's runs through the results database.

The parent process never imports torch: GPUs are counted by `nvidia-smi -L` (or, failing that,
by torch in a short-lived subprocess), the shared preparation runs in a child process, and
every run trains in its own worker process (`python -m sweep.worker run ...`) in its own
process group, so that a signal reaches the worker and its data-loader children alike and a
CUDA context never lives in the long-lived parent.

The database is the single source of truth: the parent claims a run atomically before it
spawns its worker (so two `sweep run` of the same grid never train a run twice), reads the
run's state back when the worker exits, re-queues runs whose worker died (bounded by
max_attempts, resuming from the run's last checkpoint), and re-queues stale runs of other
hosts whose heartbeat stopped.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from model.errors import InputError

# Exit status of a worker that was told its run belongs to another process.
EXIT_NOT_CLAIMED = 3
# Exit status of a worker stopped by SIGTERM / SIGINT (128 + SIGTERM, as a shell reports it).
EXIT_CANCELLED = 128 + signal.SIGTERM

FINISHED_STATUSES = ("completed", "failed", "diverged", "pruned")
CLAIMABLE_STATUSES = ("pending", "cancelled")

DEFAULT_HEARTBEAT_S = 5.0
DEFAULT_STALE_AFTER_S = 120.0
DEFAULT_MAX_ATTEMPTS = 3
DEFAULT_RUNS_PER_GPU = 1
# How long workers get to checkpoint-free exit after SIGTERM before they are killed.
DEFAULT_GRACE_S = 30.0


# ----------------------------------------------------------------------------- slots


@dataclass(frozen=True)
class Slot:
    """Where one run executes: a GPU (or a share of one) or a share of the CPU cores."""

    index: int
    device: str  # "cuda:<physical id>" or "cpu"
    threads: int  # intra-op threads the worker may use
    env: dict[str, str] = field(default_factory=dict)  # merged over the parent's environment

    @property
    def label(self) -> str:
        return f"{self.device}" if self.device != "cpu" else f"cpu x{self.threads}"


def available_cpus() -> int:
    """Cores this process may run on (the affinity mask, which containers and taskset narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def parse_visible_devices(value: str) -> list[str]:
    """CUDA_VISIBLE_DEVICES as a list of ids ("" or "-1" hide every GPU)."""
    ids: list[str] = []
    for token in value.split(","):
        token = token.strip()
        if not token:
            continue
        if token.startswith("-"):
            break  # CUDA stops at the first invalid id
        ids.append(token)
    return ids


def parse_nvidia_smi_list(text: str) -> list[str]:
    """GPU indices from `nvidia-smi -L` ("GPU 0: NVIDIA H100 ... (UUID: ...)")."""
    ids = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("GPU "):
            head = line[4:].split(":", 1)[0].strip()
            if head.isdigit():
                ids.append(head)
    return ids


def _gpu_driver_present() -> bool:
    """Whether a GPU driver is loaded (NVIDIA device nodes or procfs entries, ROCm's /dev/kfd)."""
    if sys.platform != "linux":
        return True  # no cheap test elsewhere: ask
    return (any(Path("/dev").glob("nvidia[0-9]*")) or Path("/proc/driver/nvidia/gpus").is_dir()
            or Path("/dev/kfd").exists())


def detect_gpus(env: dict[str, str] | None = None, *, timeout_s: float = 60.0) -> list[str]:
    """The GPU ids a run can be pinned to, without initialising CUDA in this process.

    An explicit CUDA_VISIBLE_DEVICES is the user's choice and wins. Otherwise `nvidia-smi -L`
    lists the GPUs; where it is missing, there are none without a GPU driver, and with one
    torch counts them in a subprocess, so that this long-lived process never holds a CUDA context.
    """
    env = dict(os.environ if env is None else env)
    if "CUDA_VISIBLE_DEVICES" in env:
        return parse_visible_devices(env["CUDA_VISIBLE_DEVICES"])
    smi = shutil.which("nvidia-smi", path=env.get("PATH"))
    if smi:
        try:
            out = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=timeout_s, check=False)
            if out.returncode == 0:
                return parse_nvidia_smi_list(out.stdout)
        except (OSError, subprocess.TimeoutExpired):
            pass
    if not _gpu_driver_present():
        return []  # no NVIDIA or ROCm driver: no GPU torch could use, and no torch import to ask
    try:
        out = subprocess.run(
            [sys.executable, "-c", "import torch; print(torch.cuda.device_count())"],
            capture_output=True, text=True, timeout=timeout_s, check=False, env=env,
        )
        n = int(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 and out.stdout.strip() else 0
    except (OSError, subprocess.TimeoutExpired, ValueError):
        n = 0
    return [str(i) for i in range(n)]


def thread_env(threads: int) -> dict[str, str]:
    """Thread limits for every math library a worker may load, so slots do not oversubscribe."""
    t = str(threads)
    return {
        "OMP_NUM_THREADS": t,
        "MKL_NUM_THREADS": t,
        "OPENBLAS_NUM_THREADS": t,
        "NUMEXPR_NUM_THREADS": t,
        "VECLIB_MAXIMUM_THREADS": t,
        # The text encoder's tokenizer would otherwise start a thread per core in each worker.
        "TOKENIZERS_PARALLELISM": "false",
        # Workers log to files: no progress bars from the encoder's loader there.
        "HF_HUB_DISABLE_PROGRESS_BARS": "1",
    }


def plan_slots(
    n_runs: int,
    *,
    gpus: Sequence[str],
    runs_per_gpu: int = DEFAULT_RUNS_PER_GPU,
    jobs: int | None = None,
    cpu_count: int | None = None,
) -> list[Slot]:
    """Slots for `n_runs` runs: one per GPU x runs_per_gpu, or one per CPU core, capped by n_runs.

    `jobs` overrides the number of slots (spread round-robin over the GPUs when there are any).
    CPU threads are split evenly between the slots (at least one each).
    """
    if jobs is not None and jobs < 1:
        raise InputError(f"--jobs must be at least 1, got {jobs}")
    if runs_per_gpu < 1:
        raise InputError(f"executor.runs_per_gpu must be at least 1, got {runs_per_gpu}")
    cpus = cpu_count or available_cpus()
    if gpus:
        n = jobs if jobs is not None else len(gpus) * runs_per_gpu
    else:
        n = jobs if jobs is not None else cpus
    n = max(1, min(n, max(1, n_runs)))
    threads = max(1, cpus // n)
    slots = []
    for i in range(n):
        env = thread_env(threads)
        if gpus:
            gpu = gpus[i % len(gpus)]
            env["CUDA_VISIBLE_DEVICES"] = gpu
            slots.append(Slot(index=i, device=f"cuda:{gpu}", threads=threads, env=env))
        else:
            # Hide any GPU the detection missed: a CPU slot must not grab one.
            env["CUDA_VISIBLE_DEVICES"] = ""
            slots.append(Slot(index=i, device="cpu", threads=threads, env=env))
    return slots


# ----------------------------------------------------------------------------- processes


class ProcessHandle(Protocol):
    """What the scheduler needs of a worker process (subprocess.Popen has all of it)."""

    pid: int

    @property
    def returncode(self) -> int | None: ...
    def poll(self) -> int | None: ...
    def wait(self, timeout: float | None = None) -> int: ...
    def send_signal(self, sig: int) -> None: ...


@dataclass
class WorkerProcess:
    run_id: str
    slot: Slot
    popen: ProcessHandle
    log_path: Path
    started_at: float  # time.monotonic()
    attempt: int = 1  # the run's attempt count after this worker's claim
    term_sent_at: float | None = None
    # A descriptor that becomes readable when the process exits (fork: its sentinel; exec: a
    # pidfd where the kernel has them), so the scheduler wakes up at once to refill the slot.
    sentinel: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.popen, ForkedProcess):
            self.sentinel = self.popen.proc.sentinel
        elif hasattr(os, "pidfd_open"):
            try:
                self.sentinel = os.pidfd_open(self.popen.pid)
                self._own_sentinel = True
            except OSError:
                self.sentinel = None

    def release(self) -> None:
        """Close the exit descriptor once the process is reaped."""
        if getattr(self, "_own_sentinel", False) and self.sentinel is not None:
            os.close(self.sentinel)
        self.sentinel = None

    @property
    def pid(self) -> int:
        return self.popen.pid


def spawn(argv: Sequence[str], *, env: dict[str, str], log_path: Path, cwd: Path | None = None) -> subprocess.Popen:
    """Start `argv` in its own session (own process group) with stdout+stderr appended to log_path."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "ab", buffering=0) as log:
        return subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=cwd,
            # A process group of its own: the terminal's Ctrl-C reaches the parent only, which
            # forwards SIGTERM to the whole group (the worker and anything it started).
            start_new_session=True,
            close_fds=True,
        )


def signal_group(popen: ProcessHandle, sig: int) -> None:
    """Send `sig` to the process group led by `popen` (no error if it already exited)."""
    if popen.poll() is not None:
        # The leader exited; its group may still hold stragglers (data-loader children).
        try:
            os.killpg(popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass
        return
    try:
        os.killpg(popen.pid, sig)
    except (ProcessLookupError, PermissionError):
        # No group of that id (yet): a forked worker makes its own session first thing, so
        # in that instant the signal goes to the process itself.
        try:
            popen.send_signal(sig)
        except ProcessLookupError:
            pass


class ForkedProcess:
    """A worker forked from the preloaded fork server, with subprocess.Popen's interface."""

    def __init__(self, proc: Any) -> None:
        self.proc = proc
        self.pid: int = proc.pid
        self._returncode: int | None = None

    @property
    def returncode(self) -> int | None:
        return self._returncode

    def poll(self) -> int | None:
        if self._returncode is None and not self.proc.is_alive():
            self._settle()
        return self._returncode

    def wait(self, timeout: float | None = None) -> int:
        if self._returncode is None:
            self.proc.join(timeout)
            if self.proc.exitcode is None:
                raise subprocess.TimeoutExpired(f"worker {self.pid}", timeout or 0)
            self._settle()
        assert self._returncode is not None
        return self._returncode

    def _settle(self) -> None:
        self._returncode = self.proc.exitcode
        self.proc.close()  # its sentinel pipe: a long sweep must not run out of descriptors

    def send_signal(self, sig: int) -> None:
        os.kill(self.pid, sig)


WorkerArgs = Callable[["PlannedRun", Slot, int], list[str]]


class ExecLauncher:
    """Each worker is a new interpreter: `argv(run, slot, attempt)` through subprocess.Popen."""

    name = "exec"

    def __init__(self, argv: WorkerArgs, base_env: dict[str, str]) -> None:
        self.argv = argv
        self.base_env = base_env

    def warm_up(self) -> None:
        pass

    def start(self, run: "PlannedRun", slot: Slot, attempt: int, *, log_path: Path) -> ProcessHandle:
        return spawn(self.argv(run, slot, attempt), env={**self.base_env, **slot.env}, log_path=log_path)


class ForkLauncher:
    """Each worker is forked from a server that imported torch, the trainer and the database
    layer once (multiprocessing's forkserver), instead of importing them again: that start-up
    (seconds on a CPU) would otherwise be paid by every run. The fork is still a process of
    its own per run: it starts its own session (process group), writes its worker.log, takes
    its slot's environment, and is watched and signalled like an exec'd worker. The server
    never touches CUDA, so a forked worker initialises its own GPU context."""

    name = "fork"
    # multiprocessing re-runs the parent's entry module in each child ('__main__' preloaded
    # avoids that for a script, and preloading sweep.cli makes it cheap for `python -m`).
    PRELOAD = ("__main__", "sweep.cli", "sweep.worker", "sweep.db", "model.train")

    def __init__(self, args: WorkerArgs, *, preload: Sequence[str] = ()) -> None:
        import multiprocessing

        self.args = args
        self.ctx = multiprocessing.get_context("forkserver")
        self.ctx.set_forkserver_preload(list(self.PRELOAD) + [m for m in preload if m not in self.PRELOAD])

    def warm_up(self) -> None:
        """Start the server now (its imports overlap the shared preparation)."""
        from multiprocessing import forkserver

        forkserver.ensure_running()

    def start(self, run: "PlannedRun", slot: Slot, attempt: int, *, log_path: Path) -> ProcessHandle:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        return self.start_args(self.args(run, slot, attempt), dict(slot.env), log_path=log_path,
                               name=f"sweep-worker-{run.id}")

    def start_args(self, args: list[str], env: dict[str, str], *, log_path: Path | None,
                   name: str = "sweep-worker") -> ProcessHandle:
        """`python -m sweep.worker ARGS`, forked; output to log_path (None: this terminal)."""
        from sweep.worker import forked_main

        proc = self.ctx.Process(target=forked_main, args=(args, env, str(log_path) if log_path else None), name=name)
        proc.start()
        return ForkedProcess(proc)


def fork_available() -> bool:
    import multiprocessing

    return sys.platform == "linux" and "forkserver" in multiprocessing.get_all_start_methods()


# ----------------------------------------------------------------------------- the database view


class ResultsStore(Protocol):
    """The part of sweep.db.ResultsDB the scheduler uses."""

    def claim(self, run_id: str, *, host: str, pid: int, device: str) -> bool: ...
    def get_run(self, run_id: str) -> dict | None: ...
    def finish(self, run_id: str, status: str, *, error: str | None = None, train_seconds: float | None = None,
               attempt: int | None = None) -> bool: ...
    def requeue_stale(self, *, stale_after_s: float, max_attempts: int) -> list[str]: ...
    def heartbeat(self, run_id: str, *, pid: int, progress: dict | None = None, attempt: int | None = None) -> bool: ...
    def reset(self, run_ids: Iterable[str], *, from_statuses: Iterable[str]) -> int: ...
    def runs(self, sweep: str | None = None) -> Any: ...


@dataclass(frozen=True)
class RunRow:
    """One run's row as the scheduler needs it (from ResultsDB.runs())."""

    id: str
    status: str
    attempts: int
    host: str | None
    pid: int | None
    heartbeat_at: Any
    progress: dict
    train_seconds: float | None
    error: str | None
    started_at: Any
    finished_at: Any
    seed: int | None = None
    device: str | None = None


def _none_if_nan(v: Any) -> Any:
    if v is None:
        return None
    try:
        if isinstance(v, float) and math.isnan(v):
            return None
    except TypeError:
        pass
    try:
        import pandas as pd

        if v is pd.NaT or (not isinstance(v, (str, dict, list)) and pd.isna(v)):
            return None
    except (TypeError, ValueError):
        pass
    return v


def run_row(rec: dict) -> RunRow:
    """A runs-table record (a DataFrame row or ResultsDB.get_run) as a RunRow."""
    rec = {k: _none_if_nan(v) for k, v in rec.items()}
    progress = rec.get("progress_json") or {}
    if isinstance(progress, str):
        try:
            progress = json.loads(progress)
        except ValueError:
            progress = {}
    pid = rec.get("pid")
    return RunRow(
        id=str(rec["id"]),
        status=str(rec.get("status") or "pending"),
        attempts=int(rec.get("attempts") or 0),
        host=rec.get("host"),
        pid=int(pid) if pid is not None else None,
        heartbeat_at=rec.get("heartbeat_at"),
        progress=progress if isinstance(progress, dict) else {},
        train_seconds=float(rec["train_seconds"]) if rec.get("train_seconds") is not None else None,
        error=rec.get("error"),
        started_at=rec.get("started_at"),
        finished_at=rec.get("finished_at"),
        seed=int(rec["seed"]) if rec.get("seed") is not None else None,
        device=rec.get("device"),
    )


def read_runs(db: ResultsStore, sweep: str) -> dict[str, RunRow]:
    """The sweep's runs by id, with NaN/NaT normalised to None and progress parsed."""
    df = db.runs(sweep)
    if df is None or len(df) == 0:
        return {}
    return {str(rec["id"]): run_row(rec) for rec in df.to_dict(orient="records")}


def timestamp_s(ts: Any) -> float | None:
    """Seconds since the epoch of a DB timestamp (naive timestamps are UTC)."""
    import datetime as dt

    ts = _none_if_nan(ts)
    if ts is None:
        return None
    if isinstance(ts, (int, float)):
        return float(ts)
    if isinstance(ts, str):
        try:
            ts = dt.datetime.fromisoformat(ts)
        except ValueError:
            return None
    if hasattr(ts, "to_pydatetime"):
        ts = ts.to_pydatetime()
    if isinstance(ts, dt.datetime):
        if ts.tzinfo is None:
            ts = ts.replace(tzinfo=dt.timezone.utc)
        return ts.timestamp()
    return None


def age_s(ts: Any, now: float | None = None) -> float | None:
    t = timestamp_s(ts)
    if t is None:
        return None
    return max(0.0, (time.time() if now is None else now) - t)


def last_line(text: str | None) -> str:
    if not text:
        return ""
    lines = [ln.strip() for ln in str(text).strip().splitlines() if ln.strip()]
    return lines[-1] if lines else ""


# ----------------------------------------------------------------------------- the scheduler


@dataclass(frozen=True)
class SweepSettings:
    """How a sweep is executed (grid's executor settings, overridden by the command line)."""

    results_dir: Path
    db_url: str
    jobs: int | None = None
    runs_per_gpu: int = DEFAULT_RUNS_PER_GPU
    heartbeat_s: float = DEFAULT_HEARTBEAT_S
    stale_after_s: float = DEFAULT_STALE_AFTER_S
    max_attempts: int = DEFAULT_MAX_ATTEMPTS
    retry_failed: bool = False
    retry_diverged: bool = False
    grace_s: float = DEFAULT_GRACE_S
    poll_s: float = 0.25  # longest sleep between checks (an exiting worker wakes the loop at once)
    refresh_s: float = 1.0
    progress: bool = True  # show preparation progress bars
    # How a worker process starts: "fork" from a preloaded server (Linux), or "exec" a new
    # interpreter (`python -m sweep.worker`); see ForkLauncher.
    launch: str = "fork"


@dataclass(frozen=True)
class PlannedRun:
    """A run of the sweep as the scheduler sees it: id, canonical config, where it serves."""

    id: str
    config: dict
    seed: int
    labels: tuple[str, ...] = ()  # "table: row" for display
    # Appended to its worker's arguments (a search trial's `--study NAME --trial N`, for pruning).
    worker_args: tuple[str, ...] = ()


@dataclass
class SweepOutcome:
    sweep: str
    slots: list[Slot]
    statuses: dict[str, str]  # run id -> final status in the DB
    trained: list[str]  # run ids whose worker trained in this invocation (any outcome)
    interrupted: bool = False
    prepare_s: float = 0.0
    makespan_s: float = 0.0  # first worker start to last worker exit
    wall_s: float = 0.0
    worker_seconds: float = 0.0  # sum over workers of their process lifetimes
    # One entry per worker started: run id, slot index, start and end (seconds from the first
    # start), exit status. For the efficiency figures of benchmarks/bench_sweep.py.
    workers: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    prepare_returncode: int = 0

    def count(self, status: str) -> int:
        return sum(1 for s in self.statuses.values() if s == status)

    @property
    def exit_code(self) -> int:
        if self.prepare_returncode:
            return 2 if self.prepare_returncode == 2 else 1
        if self.interrupted:
            return 130
        if any(s in ("failed",) for s in self.statuses.values()):
            return 1
        if any(s not in ("completed", "diverged", "pruned") for s in self.statuses.values()):
            return 1
        return 0

    def to_dict(self) -> dict:
        counts: dict[str, int] = {}
        for s in self.statuses.values():
            counts[s] = counts.get(s, 0) + 1
        return {
            "sweep": self.sweep,
            "slots": [{"index": s.index, "device": s.device, "threads": s.threads} for s in self.slots],
            "runs": len(self.statuses),
            "counts": counts,
            "trained": self.trained,
            "interrupted": self.interrupted,
            "prepare_s": round(self.prepare_s, 3),
            "makespan_s": round(self.makespan_s, 3),
            "wall_s": round(self.wall_s, 3),
            "worker_seconds": round(self.worker_seconds, 3),
            "workers": self.workers,
            "notes": self.notes,
            "exit_code": self.exit_code,
        }


class Reporter(Protocol):
    """What the scheduler tells the user (sweep.live implements it for a TTY and for logs)."""

    def start(self, sweep: str, slots: list[Slot], runs: dict[str, PlannedRun], queued: int) -> None: ...
    def note(self, message: str) -> None: ...
    def launched(self, run: PlannedRun, slot: Slot, attempt: int) -> None: ...
    def exited(self, run: PlannedRun, row: RunRow | None, returncode: int, requeued: bool) -> None: ...
    def refresh(self, rows: dict[str, RunRow], active: dict[str, Slot]) -> None: ...
    def stop(self) -> None: ...


WorkerArgv = WorkerArgs


def default_worker_args(settings: SweepSettings) -> WorkerArgs:
    """The arguments of `python -m sweep.worker` for one run."""

    def args(run: PlannedRun, slot: Slot, attempt: int) -> list[str]:
        return [
            "run",
            "--db", settings.db_url,
            "--run-id", run.id,
            "--results-dir", str(settings.results_dir),
            "--threads", str(slot.threads),
            "--heartbeat-s", str(settings.heartbeat_s),
            "--attempt", str(attempt),
            "--claimed",
            *run.worker_args,
        ]
    return args


def default_worker_argv(settings: SweepSettings) -> WorkerArgv:
    args = default_worker_args(settings)
    return lambda run, slot, attempt: [sys.executable, "-m", "sweep.worker", *args(run, slot, attempt)]


def default_prepare_args(settings: SweepSettings, configs_file: Path) -> list[str]:
    """The arguments of `python -m sweep.worker` for the shared preparation."""
    return [
        "prepare",
        "--configs", str(configs_file),
        "--results-dir", str(settings.results_dir),
        "--progress" if settings.progress else "--no-progress",
    ]


def default_prepare_argv(settings: SweepSettings, configs_file: Path) -> list[str]:
    return [sys.executable, "-m", "sweep.worker", *default_prepare_args(settings, configs_file)]


def run_dir_for(results_dir: Path, run_id: str) -> Path:
    return results_dir / "runs" / run_id


class SweepScheduler:
    """Drives a sweep's runs to a final state through the local executor.

    One instance per `sweep run`. `run()` returns when every run of the sweep is finished
    (completed, failed, diverged, pruned) or the user interrupted it.

    `refill`, when given, is asked for more runs whenever a worker exits and while a slot is
    idle with nothing queued; the runs it returns (registered in the database by the caller)
    join the queue, so a caller that decides what to train next from what finished (the
    Optuna search) keeps every slot busy. `planned_slots` then sizes the slots for the runs
    still to come, and `prepare_configs` are prepared with the first runs' shared data.
    `preload` names further modules for the fork server to import once for every worker.
    """

    def __init__(
        self,
        db: ResultsStore,
        sweep: str,
        runs: Sequence[PlannedRun],
        settings: SweepSettings,
        reporter: Reporter,
        *,
        gpus: Sequence[str] | None = None,
        worker_argv: WorkerArgv | None = None,
        prepare_argv: Callable[[Path], list[str]] | None = None,
        host: str | None = None,
        install_signal_handlers: bool = True,
        refill: Callable[[], Sequence[PlannedRun]] | None = None,
        planned_slots: int | None = None,
        prepare_configs: Sequence[dict] = (),
        preload: Sequence[str] = (),
    ) -> None:
        self.db = db
        self.sweep = sweep
        self.order = [r.id for r in runs]
        self.runs = {r.id: r for r in runs}
        self.settings = settings
        self.reporter = reporter
        self.gpus = list(gpus) if gpus is not None else None
        self.prepare_argv = prepare_argv
        self.host = host or socket.gethostname()
        self.install_signal_handlers = install_signal_handlers
        self.refill = refill
        self.planned_slots = planned_slots
        self.prepare_configs = list(prepare_configs)
        self.active: dict[str, WorkerProcess] = {}
        self._signals = 0
        self._base_env = dict(os.environ)
        self._exec = ExecLauncher(worker_argv or default_worker_argv(settings), self._base_env)
        self.launcher: ExecLauncher | ForkLauncher = self._exec
        if worker_argv is None and settings.launch == "fork" and fork_available():
            self.launcher = ForkLauncher(default_worker_args(settings), preload=preload)

    # --- signals

    def _on_signal(self, signum: int, frame: Any) -> None:  # noqa: ARG002 - signal API
        self._signals += 1

    def _with_signals(self) -> tuple[Any, Any]:
        if not self.install_signal_handlers:
            return None, None
        old_int = signal.signal(signal.SIGINT, self._on_signal)
        old_term = signal.signal(signal.SIGTERM, self._on_signal)
        return old_int, old_term

    def request_stop(self) -> None:
        """Stop as Ctrl-C would (used by embedding code and tests)."""
        self._signals += 1

    # --- queue

    def _claimable(self, rows: dict[str, RunRow]) -> list[str]:
        return [rid for rid in self.order if rows.get(rid) and rows[rid].status in CLAIMABLE_STATUSES]

    def _refill_into(self, queue: deque[str]) -> int:
        """Queue the runs `refill` gives that this scheduler does not know yet; how many."""
        if self.refill is None:
            return 0
        added = 0
        for run in self.refill():
            if run.id in self.runs:
                continue
            self.runs[run.id] = run
            self.order.append(run.id)
            queue.append(run.id)
            added += 1
        return added

    def _prepare(self, queued: list[str]) -> tuple[int, float]:
        """Run the shared preparation once, in a child process, for every queued run's config."""
        t0 = time.monotonic()
        configs = [self.runs[rid].config for rid in queued] + self.prepare_configs
        prep_dir = self.settings.results_dir / "runs"
        prep_dir.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".prepare-", suffix=".json", dir=prep_dir)
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(configs, f)
            # Its own process: the encoder's memory and any CUDA context go away with it. It
            # keeps the terminal so that the preparation's progress bars are visible, in a
            # session of its own so that Ctrl-C is forwarded like the workers'.
            quiet_env = {} if self.settings.progress else {"HF_HUB_DISABLE_PROGRESS_BARS": "1"}
            proc: ProcessHandle
            if self.prepare_argv is None and isinstance(self.launcher, ForkLauncher):
                try:
                    proc = self.launcher.start_args(default_prepare_args(self.settings, Path(tmp)), quiet_env,
                                                    log_path=None)
                except (OSError, EOFError, ValueError) as exc:
                    self.reporter.note(f"the fork server failed ({exc}); starting workers as new interpreters")
                    self.launcher = self._exec
            if not isinstance(self.launcher, ForkLauncher) or self.prepare_argv is not None:
                argv = (self.prepare_argv or (lambda f: default_prepare_argv(self.settings, f)))(Path(tmp))
                # stdout to our stderr: the sweep's stdout may be a JSON document.
                proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=sys.stderr.fileno(),
                                        env={**self._base_env, **quiet_env}, start_new_session=True)
            while True:
                try:
                    rc = proc.wait(timeout=self.settings.poll_s * 5)
                    break
                except subprocess.TimeoutExpired:
                    if self._signals:
                        signal_group(proc, signal.SIGTERM if self._signals == 1 else signal.SIGKILL)
            return rc, time.monotonic() - t0
        finally:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass

    # --- main loop

    def run(self) -> SweepOutcome:
        t_start = time.monotonic()
        s = self.settings
        old_handlers = self._with_signals()
        outcome = SweepOutcome(sweep=self.sweep, slots=[], statuses={}, trained=[])
        first_start: float | None = None
        last_exit: float | None = None
        try:
            requeued = self.db.requeue_stale(stale_after_s=s.stale_after_s, max_attempts=s.max_attempts)
            rows = read_runs(self.db, self.sweep)
            mine = [r for r in requeued if r in self.runs]
            if mine:
                outcome.notes.append(f"re-queued {len(mine)} stale run(s) whose heartbeat stopped")
            retry_from = [st for st, on in (("failed", s.retry_failed), ("diverged", s.retry_diverged)) if on]
            if retry_from:
                ids = [rid for rid in self.order if rows.get(rid) and rows[rid].status in retry_from]
                if ids:
                    n = self.db.reset(ids, from_statuses=retry_from)
                    outcome.notes.append(f"reset {n} {'/'.join(retry_from)} run(s) for a retry")
                    rows = read_runs(self.db, self.sweep)
            for st, flag in (("failed", "--retry-failed"), ("diverged", "--retry-diverged")):
                left = sum(1 for rid in self.order if rows.get(rid) and rows[rid].status == st)
                if left and st not in retry_from:
                    outcome.notes.append(f"{left} {st} run(s) not retried (use {flag})")

            queue = deque(self._claimable(rows))
            elsewhere = [rid for rid in self.order if rows.get(rid) and rows[rid].status == "running"]
            gpus = self.gpus if self.gpus is not None else (detect_gpus(self._base_env) if queue or elsewhere else [])
            slots = plan_slots(max(len(queue) + len(elsewhere), self.planned_slots or 0), gpus=gpus,
                               runs_per_gpu=s.runs_per_gpu, jobs=s.jobs)
            outcome.slots = slots
            for note in outcome.notes:
                self.reporter.note(note)
            if not queue and not elsewhere:
                done = sum(1 for rid in self.order if rows.get(rid) and rows[rid].status in FINISHED_STATUSES)
                msg = f"nothing to train: all {len(self.order)} runs of sweep {self.sweep!r} are finished ({done} finished)"
                outcome.notes.append(msg)
                self.reporter.note(msg)
                outcome.statuses = {rid: rows[rid].status for rid in self.order if rid in rows}
                return outcome

            if queue:
                try:
                    self.launcher.warm_up()
                except (OSError, ValueError) as exc:
                    self.reporter.note(f"the fork server did not start ({exc}); starting workers as new interpreters")
                    self.launcher = self._exec
                self.reporter.note(f"preparing shared data for {len(queue)} run(s)")
                rc, outcome.prepare_s = self._prepare(list(queue))
                if rc != 0:
                    outcome.prepare_returncode = rc
                    if self._signals:
                        outcome.interrupted = True
                        outcome.prepare_returncode = 0
                    else:
                        self.reporter.note(f"preparation failed (exit {rc}); no run was started")
                    outcome.statuses = {rid: rows[rid].status for rid in self.order if rid in rows}
                    return outcome

            self.reporter.start(self.sweep, slots, self.runs, len(queue))
            free = list(slots)
            stopping_since: float | None = None
            last_refresh = last_refill = 0.0
            last_stale_check = last_beat = time.monotonic()
            while True:
                now = time.monotonic()
                if self._signals and stopping_since is None:
                    stopping_since = now
                    outcome.interrupted = True
                    queue.clear()
                    self.reporter.note(f"stopping: asking {len(self.active)} worker(s) to stop (Ctrl-C again to kill)")
                    for wp in self.active.values():
                        signal_group(wp.popen, signal.SIGTERM)
                        wp.term_sent_at = now
                if stopping_since is not None and self.active and (
                    self._signals > 1 or now - stopping_since > s.grace_s
                ):
                    for wp in self.active.values():
                        signal_group(wp.popen, signal.SIGKILL)

                # Reap exited workers.
                exited = False
                for rid, wp in list(self.active.items()):
                    rc = wp.popen.poll()
                    if rc is None:
                        continue
                    end = time.monotonic()
                    last_exit = end
                    outcome.worker_seconds += end - wp.started_at
                    t0 = first_start if first_start is not None else wp.started_at
                    outcome.workers.append({"run_id": rid, "slot": wp.slot.index, "attempt": wp.attempt,
                                            "start_s": round(wp.started_at - t0, 3),
                                            "end_s": round(end - t0, 3), "returncode": rc})
                    del self.active[rid]
                    exited = True
                    free.append(wp.slot)
                    free.sort(key=lambda sl: sl.index)
                    signal_group(wp.popen, signal.SIGKILL)  # stragglers of its group, if any
                    wp.release()
                    requeued_now = self._after_exit(wp, rc, interrupted=stopping_since is not None)
                    record = self.db.get_run(rid)
                    self.reporter.exited(self.runs[rid], run_row(record) if record else None, rc, requeued_now)
                    if requeued_now and stopping_since is None:
                        queue.appendleft(rid)

                # A finished run may decide what runs next; an idle slot asks now and then.
                if stopping_since is None and (exited or (free and not queue and now - last_refill >= s.refresh_s)):
                    last_refill = now
                    self._refill_into(queue)

                # Launch into free slots.
                while stopping_since is None and free and queue:
                    rid = queue.popleft()
                    slot = free.pop(0)
                    wp = self._launch(rid, slot)
                    if wp is None:
                        free.insert(0, slot)
                        continue
                    if first_start is None:
                        first_start = wp.started_at
                    if rid not in outcome.trained:
                        outcome.trained.append(rid)

                if now - last_refresh >= s.refresh_s:
                    last_refresh = now
                    self.reporter.refresh(read_runs(self.db, self.sweep), {r: w.slot for r, w in self.active.items()})

                # Beat for our workers too: a worker that is still importing (or whose own
                # heartbeat thread is starved) must not look stale while its process lives.
                if now - last_beat >= s.heartbeat_s:
                    last_beat = now
                    for rid, wp in self.active.items():
                        try:
                            self.db.heartbeat(rid, pid=wp.pid, attempt=wp.attempt)
                        except Exception:  # a busy database: the worker's own beats carry on
                            pass

                # Runs of this sweep held by workers elsewhere that stopped beating go back to
                # the queue (the database decides; a run re-queued here resumes from its checkpoint).
                if stopping_since is None and now - last_stale_check >= min(s.stale_after_s / 4, 5.0):
                    last_stale_check = now
                    for rid in self.db.requeue_stale(stale_after_s=s.stale_after_s, max_attempts=s.max_attempts):
                        if rid in self.runs and rid not in self.active and rid not in queue:
                            queue.append(rid)

                if not self.active and (stopping_since is not None or not queue):
                    if stopping_since is not None:
                        break
                    # Nothing of ours is running: wait for runs held elsewhere, re-queueing them
                    # when their heartbeat goes stale, and pick up runs that became claimable.
                    rows = read_runs(self.db, self.sweep)
                    queue.extend(rid for rid in self._claimable(rows) if rid not in queue)
                    if queue:
                        continue
                    held = [rid for rid in self.order if rows.get(rid) and rows[rid].status == "running"]
                    if not held:
                        if self._refill_into(queue):
                            continue
                        break
                    time.sleep(min(1.0, s.refresh_s))
                    continue
                self._wait_for_exit(s.poll_s)
        finally:
            if self.active:  # an exception in the loop: leave no worker behind
                for wp in self.active.values():
                    signal_group(wp.popen, signal.SIGKILL)
                for wp in list(self.active.values()):
                    try:
                        wp.popen.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        pass
                    self._after_exit(wp, wp.popen.returncode if wp.popen.returncode is not None else -9, interrupted=True)
                self.active.clear()
            self.reporter.stop()
            if old_handlers[0] is not None:
                signal.signal(signal.SIGINT, old_handlers[0])
                signal.signal(signal.SIGTERM, old_handlers[1])
            outcome.wall_s = time.monotonic() - t_start
            if first_start is not None and last_exit is not None:
                outcome.makespan_s = last_exit - first_start
        rows = read_runs(self.db, self.sweep)
        outcome.statuses = {rid: rows[rid].status for rid in self.order if rid in rows}
        return outcome

    def _wait_for_exit(self, timeout_s: float) -> None:
        """Sleep until a worker exits or `timeout_s` passes (a slot is refilled at once)."""
        from multiprocessing.connection import wait

        sentinels = [wp.sentinel for wp in self.active.values() if wp.sentinel is not None]
        if sentinels:
            wait(sentinels, timeout=timeout_s)
        else:
            time.sleep(timeout_s)

    def _launch(self, rid: str, slot: Slot) -> WorkerProcess | None:
        """Claim `rid` and start its worker in `slot`; None when another process holds it."""
        if not self.db.claim(rid, host=self.host, pid=os.getpid(), device=slot.device):
            return None
        run = self.runs[rid]
        row = self.db.get_run(rid)
        attempt = int(row["attempts"]) if row else 1
        run_dir = run_dir_for(self.settings.results_dir, rid)
        log_path = run_dir / "worker.log"
        try:
            try:
                popen = self.launcher.start(run, slot, attempt, log_path=log_path)
            except (OSError, EOFError, ValueError) as exc:
                if self.launcher is self._exec:
                    raise
                # The fork server is gone or broken: every further worker is exec'd instead.
                self.reporter.note(f"the fork server failed ({exc}); starting workers as new interpreters")
                self.launcher = self._exec
                popen = self.launcher.start(run, slot, attempt, log_path=log_path)
        except BaseException as exc:
            # The claim is ours: give the run back rather than leave it stuck "running".
            self.db.finish(rid, "cancelled", error=f"could not start its worker: {exc}", attempt=attempt)
            raise
        wp = WorkerProcess(run_id=rid, slot=slot, popen=popen, log_path=log_path,
                           started_at=time.monotonic(), attempt=attempt)
        self.active[rid] = wp
        self.reporter.launched(run, slot, attempt)
        return wp

    def _after_exit(self, wp: WorkerProcess, rc: int, *, interrupted: bool) -> bool:
        """Settle the run of an exited worker; True when it was put back in the queue.

        A worker records its own outcome (completed, diverged, failed, cancelled). When its run
        is still "running" under this host, the worker died before it could (SIGKILL, OOM
        killer, a crash in native code): the run is re-queued to resume from its checkpoint, or
        failed once it has used max_attempts.
        """
        row = self.db.get_run(wp.run_id)
        if row is None or row["status"] != "running" or int(row["attempts"]) != wp.attempt:
            return False  # settled by the worker, or re-queued as stale and claimed elsewhere
        how = describe_exit(rc)
        log_tail = tail_text(wp.log_path, 5)
        if interrupted:
            self.db.finish(wp.run_id, "cancelled", error=f"interrupted: worker {how}", attempt=wp.attempt)
            return False
        if wp.attempt >= self.settings.max_attempts:
            self.db.finish(
                wp.run_id, "failed",
                error=f"worker {how} on attempt {wp.attempt} of {self.settings.max_attempts}"
                + (f"\n{log_tail}" if log_tail else ""),
                attempt=wp.attempt,
            )
            return False
        # "cancelled" is the claimable state that keeps the attempt count: the next claim
        # resumes from the run's last checkpoint. finish() is conditional on the attempt, so a
        # run that another process re-queued and claimed meanwhile is left alone.
        return bool(self.db.finish(wp.run_id, "cancelled", attempt=wp.attempt,
                                   error=f"worker {how} on attempt {wp.attempt}; re-queued"))


def describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        return f"was killed by {name}"
    return f"exited with status {rc}"


def tail_text(path: Path, n: int) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 8192))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.strip().splitlines()[-n:])
