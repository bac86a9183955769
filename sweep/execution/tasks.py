"""What a cluster backend's task runs: one command (an agent for one run), with its output
appended to a log file of its own where one is given."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class TaskCommand:
    """A task's command line; `log_path` None keeps the task's own output (the engine's log)."""

    argv: tuple[str, ...]
    log_path: str | None = None

    def start(self, env: dict[str, str], *, preexec_fn: Callable[[], None] | None = None) -> subprocess.Popen:
        if self.log_path is None:
            return subprocess.Popen(list(self.argv), env=env, stdin=subprocess.DEVNULL, preexec_fn=preexec_fn)
        path = Path(self.log_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "ab", buffering=0) as log:
            return subprocess.Popen(list(self.argv), env=env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, preexec_fn=preexec_fn)
