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


def matmul_gflops(repeats: int = 10, library: str = "blas") -> float:
    """Median fp32 GFLOP/s of an N x N matmul on torch's current thread count: the peak that
    a benchmark's FLOP rate is divided by, measured in its own process right before it.

    library "blas": `torch.mm`, torch's BLAS (MKL in the PyPI wheels), which every nn.Linear of
    a trained model goes through; "onednn": oneDNN's product (model/text/fused_linear.py), which
    on an AMD CPU with AVX-512 reaches about twice MKL's rate (MKL picks its kernels by vendor).
    """
    import torch

    a, b = torch.randn(MATMUL_N, MATMUL_N), torch.randn(MATMUL_N, MATMUL_N)
    if library == "blas":
        out = torch.empty(MATMUL_N, MATMUL_N)

        def product() -> None:
            torch.mm(a, b, out=out)
    elif library == "onednn":
        def product() -> None:
            torch.ops.mkldnn._linear_pointwise(a, b, None, "none", [], "")
    else:
        raise ValueError(f"library: {library!r}, expected 'blas' or 'onednn'")
    for _ in range(3):
        product()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        product()
        times.append(time.perf_counter() - t0)
    return 2 * MATMUL_N**3 / statistics.median(times) / 1e9


def matmul_peaks(repeats: int = 10) -> dict[str, float]:
    """{"blas": ..., "onednn": ..., "best": ...} GFLOP/s on the current thread count; oneDNN's
    only where this torch has it on this CPU. "best" is what the CPU can do in float32."""
    from model.text.fused_linear import available

    peaks = {"blas": matmul_gflops(repeats, "blas")}
    if available():
        peaks["onednn"] = matmul_gflops(repeats, "onednn")
    peaks["best"] = max(peaks.values())
    return peaks
