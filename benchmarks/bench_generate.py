"""Synthetic world generation time.

    python benchmarks/bench_generate.py                 # the default: 100 scenes, 224x128
    python benchmarks/bench_generate.py --scenes 10     # a smaller run, extrapolated to 100
    python benchmarks/bench_generate.py --stages        # per-stage times of one scene, one process

Prints the machine (nproc, CPU model, load), then for the run: elapsed seconds, keyframes,
images, images/s, seconds per scene per worker, the CPU time of all processes (which a
shared machine's load does not inflate) and the extrapolation to the default 100 scenes.
The root is written to a temporary folder and removed. Timings on a shared machine are
noisy: report the load average with them.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from machine_info import cpu_model  # noqa: E402

from model.config import DataConfig  # noqa: E402
from model.data.synthetic import generate  # noqa: E402

DEFAULT_SCENES = DataConfig().synthetic_scenes


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)  # finished workers only
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def stages(width: int, height: int) -> None:
    """Where one scene's time goes, best of three, in this process."""
    import numpy as np

    from model.data.synthetic.generation import render_scene
    from model.data.synthetic.nuscenes_writer import scene_tables
    from model.data.synthetic.simulation import simulate_scene
    from model.data.synthetic.world import drivable_mask_png, rasterize

    def best(f, n=3):
        times, out = [], None
        for _ in range(n):
            t = time.perf_counter()
            out = f()
            times.append(time.perf_counter() - t)
        return min(times), out

    t_sim, state = best(lambda: simulate_scene(3, 0))
    t_ras, raster = best(lambda: rasterize(state.world))
    t_png, _ = best(lambda: drivable_mask_png(raster))
    t_all, (_, jpegs, vis, full) = best(lambda: render_scene(state, width, height, state.cfg.jpeg_quality), 1)
    t_tab, _ = best(lambda: scene_tables(state, 0, width, height, vis, full, "0" * 32))
    n_img = len(jpegs) * len(jpegs[0])
    render_only = t_all - t_ras
    print(f"one scene, one process: simulate {t_sim:.2f} s, rasterise {t_ras:.2f} s, map png {t_png:.2f} s, "
          f"render+jpeg {render_only:.2f} s ({render_only / n_img * 1e3:.1f} ms/image), tables {t_tab:.2f} s; "
          f"{len(state.actors)} actors, {int(np.count_nonzero(full))} actor-keyframes drawn")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=DEFAULT_SCENES)
    p.add_argument("--width", type=int, default=DataConfig().synthetic_image_width)
    p.add_argument("--height", type=int, default=DataConfig().synthetic_image_height)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--stages", action="store_true", help="per-stage times of one scene instead")
    a = p.parse_args()
    load = os.getloadavg()
    print(f"machine: nproc {os.cpu_count()}, {cpu_model()}, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    if a.stages:
        stages(a.width, a.height)
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench-generate-"))
    try:
        t0 = time.perf_counter()
        c0 = _cpu_seconds()
        s = generate(tmp / "root", scenes=a.scenes, seed=0, image_width=a.width, image_height=a.height,
                     workers=a.workers, progress=sys.stderr.isatty())
        elapsed = time.perf_counter() - t0
        cpu = _cpu_seconds() - c0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    per_scene = elapsed * s.workers / s.scenes
    print(f"generated {s.scenes} scenes at {s.image_width}x{s.image_height} with {s.workers} workers: "
          f"{elapsed:.1f} s, {s.keyframes} keyframes, {s.images} images, {s.images / elapsed:.0f} images/s, "
          f"{s.annotations} annotations, {per_scene:.2f} s per scene per worker")
    # CPU time is what a shared machine's load does not inflate: the wall time on free cores.
    print(f"CPU time (all processes): {cpu:.1f} s, {cpu / s.scenes:.2f} s per scene; on {s.workers} free cores "
          f"that is about {cpu / s.workers:.0f} s")
    if s.scenes != DEFAULT_SCENES:
        print(f"extrapolated to {DEFAULT_SCENES} scenes: {per_scene * DEFAULT_SCENES / s.workers:.0f} s as measured, "
              f"about {cpu / s.scenes * DEFAULT_SCENES / s.workers:.0f} s on {s.workers} free cores")
    print(f"commands (keyframes with a full 3 s future): {s.commands}")


if __name__ == "__main__":
    main()
