"""The machine a benchmark ran on: the line every benchmark prints first, and its matmul peak.

Imported by the scripts beside it (`python benchmarks/bench_*.py` puts this folder on the path).
"""

from __future__ import annotations

import platform
import statistics
import time

MATMUL_N = 1024


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what `platform` knows."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def matmul_gflops(repeats: int = 10) -> float:
    """Median fp32 GFLOP/s of an N x N matmul on torch's current thread count: the peak that
    a benchmark's FLOP rate is divided by, measured in its own process right before it."""
    import torch

    a, b = torch.randn(MATMUL_N, MATMUL_N), torch.randn(MATMUL_N, MATMUL_N)
    out = torch.empty(MATMUL_N, MATMUL_N)
    for _ in range(3):
        torch.mm(a, b, out=out)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b, out=out)
        times.append(time.perf_counter() - t0)
    return 2 * MATMUL_N**3 / statistics.median(times) / 1e9
