"""The suite's own guard: pytest-timeout is configured, so a hung test fails alone and the
tests after it still run (instead of CI hanging until it is killed)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_this_run_has_a_per_test_timeout(request):
    assert request.config.pluginmanager.hasplugin("timeout")
    assert 0 < float(request.config.getini("timeout")) <= 900


def test_a_hung_test_fails_alone_and_the_next_one_runs(tmp_path: Path):
    (tmp_path / "test_hang.py").write_text(
        "import threading\n\n"
        "def test_hangs():\n    threading.Event().wait()\n\n"
        "def test_after():\n    assert True\n")
    # The project's configuration, with its timeout shortened for this check.
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-c",
                        str(ROOT / "pyproject.toml"), "--rootdir", str(tmp_path), "-o", "timeout=3", "-o", "addopts=",
                        str(tmp_path / "test_hang.py")],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "1 failed, 1 passed" in p.stdout and "Timeout" in p.stdout
