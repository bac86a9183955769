"""Session fixtures that start the real cluster engines on this machine: a single-node SLURM
cluster (scripts/slurm_cluster.sh) and a Ray head on 127.0.0.1.

An engine that cannot start fails the test under CI=true (CI must test the backends) and
skips it elsewhere, in both cases saying why.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def engine_unavailable(engine: str, why: str) -> None:
    if os.environ.get("CI", "").lower() in ("true", "1", "yes"):
        pytest.fail(f"{engine} could not be started, and CI=true requires it: {why}", pytrace=False)
    pytest.skip(f"{engine} could not be started here: {why}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class SlurmCluster:
    conf: Path  # SLURM_CONF for clients
    folder: Path  # state, spool and logs


@pytest.fixture(scope="session")
def slurm_cluster(tmp_path_factory: pytest.TempPathFactory):
    """A cluster of this host alone (munged, slurmctld, slurmd as root); SLURM_CONF is set
    for the session so that submitit's sbatch and squeue reach it."""
    if sys.platform != "linux":
        engine_unavailable("SLURM", "the test cluster needs Linux")
    if os.geteuid() != 0:
        engine_unavailable("SLURM", "the test cluster runs its daemons as root (run the tests as root)")
    try:
        import submitit  # noqa: F401
    except ImportError:
        engine_unavailable("SLURM", "submitit is not installed (bash scripts/setup.sh --test installs it)")
    folder = tmp_path_factory.mktemp("slurm")
    script = ROOT / "scripts" / "slurm_cluster.sh"
    try:
        up = subprocess.run(["bash", str(script), "up", str(folder)], capture_output=True, text=True, timeout=300)
    except subprocess.TimeoutExpired:
        subprocess.run(["bash", str(script), "down", str(folder)], capture_output=True, timeout=120)
        engine_unavailable("SLURM", "the cluster did not come up within 300 s")
    if up.returncode != 0:
        subprocess.run(["bash", str(script), "down", str(folder)], capture_output=True, timeout=120)
        engine_unavailable("SLURM", (up.stderr or up.stdout).strip() or f"slurm_cluster.sh exited {up.returncode}")
    conf = folder / "slurm.conf"
    saved = os.environ.get("SLURM_CONF")
    os.environ["SLURM_CONF"] = str(conf)
    try:
        yield SlurmCluster(conf=conf, folder=folder)
    finally:
        subprocess.run(["bash", str(script), "down", str(folder)], capture_output=True, timeout=120)
        if saved is None:
            os.environ.pop("SLURM_CONF", None)
        else:
            os.environ["SLURM_CONF"] = saved


@dataclass(frozen=True)
class RayHead:
    address: str  # host:port for ray.init / executor.ray.address
    pid: int


@pytest.fixture(scope="session")
def ray_head(tmp_path_factory: pytest.TempPathFactory):
    """`ray start --head` on 127.0.0.1 with 2 CPUs, stopped (its whole process group) at the end."""
    try:
        import ray  # noqa: F401
    except ImportError:
        engine_unavailable("Ray", "the ray package is not installed (bash scripts/setup.sh --test installs it)")
    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if ray_cli is None:
        engine_unavailable("Ray", "the `ray` command is not on PATH")
    port = free_port()
    # Ray's socket paths must stay short: a folder of its own under /tmp, not pytest's deep one.
    temp = Path(f"/tmp/sgray{port}")
    temp.mkdir(exist_ok=True)
    log = tmp_path_factory.mktemp("ray") / "head.log"
    # Ray 2.61 and later refuse to start a cluster without an authentication token. The head
    # gets one of its own through the environment, and so does every client of it started by
    # this session (the `sweep` commands under test, `ray status`), as a user's shell would
    # hold RAY_AUTH_TOKEN; Ray's default token file in the home folder is left alone. Earlier
    # versions ignore both variables.
    auth = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    saved = {k: os.environ.get(k) for k in auth}
    os.environ.update(auth)
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [ray_cli, "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
             "--num-cpus=2", "--num-gpus=0", "--include-dashboard=false", "--disable-usage-stats",
             f"--temp-dir={temp}"],
            stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
            env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"},
        )
    address = f"127.0.0.1:{port}"

    def stop() -> None:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        # A throwaway head: a few seconds for a clean exit, then its whole group is killed (Ray
        # was seen to take over 30 s to stop on SIGTERM here).
        for sig, wait_s in ((signal.SIGTERM, 5), (signal.SIGKILL, 10)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(timeout=wait_s)
                break
            except subprocess.TimeoutExpired:
                continue
        shutil.rmtree(temp, ignore_errors=True)

    deadline = time.monotonic() + 240
    while True:
        if proc.poll() is not None:
            stop()
            engine_unavailable("Ray", f"`ray start --head` exited {proc.returncode}: {log.read_text()[-2000:]}")
        probe = subprocess.run([ray_cli, "status", f"--address={address}"], capture_output=True, text=True,
                               timeout=120)
        if probe.returncode == 0:
            break
        if time.monotonic() > deadline:
            stop()
            engine_unavailable("Ray", f"the head did not answer within 240 s: {probe.stderr.strip()[-500:]}")
        time.sleep(1)
    try:
        yield RayHead(address=address, pid=proc.pid)
    finally:
        stop()
