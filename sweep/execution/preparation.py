"""The shared preparation of a sweep (data cache, scene-graph texts, text embeddings), run
once in a child process before the first worker starts.

Its own process: the encoder's memory and any CUDA context go away with it. It keeps the
terminal so that the preparation's progress is visible, in a session of its own so that
Ctrl-C is forwarded like the workers'. It tells how far it is through
sweep.execution.progress.PreparationProgress.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from sweep.execution.launchers import ForkLauncher, ProcessHandle, signal_group


@contextmanager
def configs_file(configs: Sequence[dict], folder: Path) -> Iterator[Path]:
    """The run configurations to prepare, as a temporary JSON file in `folder` (removed after)."""
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".prepare-", suffix=".json", dir=folder)
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(list(configs), f)
        yield Path(tmp)
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass


def start_forked(fork: ForkLauncher, args: list[str], *, progress: bool) -> ProcessHandle:
    """The preparation forked from the fork server (its imports are done already)."""
    return fork.start_args(args, {**fork.env, **_quiet_env(progress)}, log_path=None)


def start_exec(argv: list[str], base_env: dict[str, str], *, progress: bool) -> ProcessHandle:
    """The preparation as a new interpreter; its stdout goes to our stderr, since the sweep's
    stdout may be a JSON document."""
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=sys.stderr.fileno(),
                            env={**base_env, **_quiet_env(progress)}, start_new_session=True)


def wait(proc: ProcessHandle, *, poll_s: float, signals: Callable[[], int]) -> int:
    """Wait for the preparation; a first stop request sends SIGTERM, a second SIGKILL."""
    while True:
        try:
            return proc.wait(timeout=poll_s)
        except subprocess.TimeoutExpired:
            n = signals()
            if n:
                signal_group(proc, signal.SIGTERM if n == 1 else signal.SIGKILL)


def _quiet_env(progress: bool) -> dict[str, str]:
    return {} if progress else {"HF_HUB_DISABLE_PROGRESS_BARS": "1"}

