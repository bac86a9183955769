"""Write a complete nuScenes root of simulated scenes, atomically, with a process pool.

Each scene is simulated, rendered and encoded by one worker (scenes are independent and
deterministic in (seed, index)); the main process merges the table rows in scene order, so
the result does not depend on the number of workers or their timing. Everything is written
into a temporary folder beside the target and renamed into place at the end; a complete
root holds v1.0-synthetic/_complete.json.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from model.data.records import CAMERAS, COMMANDS, FUTURE_STEPS, command_from_future
from model.data.synthetic.config import FORMAT_VERSION, SynthConfig
from model.data.synthetic.nuscenes_writer import SYNTHETIC_VERSION, TABLES, scene_tables, static_tables, token
from model.data.synthetic.render import SceneRenderer
from model.data.synthetic.simulation import SceneState, simulate_scene
from model.data.synthetic.world import drivable_mask_png, rasterize
from model.errors import InputError
from model.progress import ProgressFn, report

COMPLETE_MARKER = "_complete.json"
VAL_FRACTION = 0.2


@dataclass
class GenerationSummary:
    out_dir: Path
    version: str
    seed: int
    scenes: int
    keyframes: int
    images: int
    annotations: int
    instances: int
    image_width: int
    image_height: int
    train_scenes: int
    val_scenes: int
    commands: dict[str, int] = field(default_factory=dict)  # keyframes with a full 3 s future
    workers: int = 1
    seconds: float = 0.0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out_dir"] = str(self.out_dir)
        return d


def split_scenes(names: list[str], seed: int) -> dict[str, list[str]]:
    """80/20 by scene, a seeded permutation (at least one val scene when there are two)."""
    n_val = 0 if len(names) < 2 else max(1, round(VAL_FRACTION * len(names)))
    order = np.random.default_rng([seed, 0x5EED]).permutation(len(names))
    val = sorted(names[i] for i in order[:n_val])
    return {"train": [n for n in names if n not in val], "val": val}


def ego_future(state: SceneState, k: int) -> np.ndarray:
    """The ego's next FUTURE_STEPS keyframe positions in keyframe k's ego frame, [6, 2]
    (keyframe k + FUTURE_STEPS must exist)."""
    kf = state.keyframe_steps
    ox, oy, oyaw = state.ego_origin(int(kf[k]))
    c, s = np.cos(oyaw), np.sin(oyaw)
    fut = []
    for j in range(1, FUTURE_STEPS + 1):
        x, y, _ = state.ego_origin(int(kf[k + j]))
        fut.append([c * (x - ox) + s * (y - oy), -s * (x - ox) + c * (y - oy)])
    return np.array(fut)


def ego_commands(state: SceneState) -> list[int]:
    """LAW's command for every keyframe whose 6 future keyframes exist in the scene."""
    return [command_from_future(ego_future(state, k), np.ones(FUTURE_STEPS, bool))
            for k in range(len(state.keyframe_steps) - FUTURE_STEPS)]


def render_scene(state: SceneState, width: int, height: int, jpeg_quality: int):
    """JPEG bytes per (keyframe, camera) and the visible / unoccluded pixel counts per
    (keyframe, actor)."""
    raster = rasterize(state.world)
    tex_seed = int(token(state.seed, "texture", state.index)[:8], 16)
    renderer = SceneRenderer(raster, width, height, state.cfg, state.sun_azimuth_rad, tex_seed)
    n_kf, n_act = len(state.keyframe_steps), len(state.actors)
    visible = np.zeros((n_kf, n_act), np.int64)
    full = np.zeros((n_kf, n_act), np.int64)
    jpegs: list[dict[str, bytes]] = []
    for k, step in enumerate(state.keyframe_steps):
        step = int(step)
        idx = [a for a, tr in enumerate(state.actors) if tr.present[step]]
        acts = [(state.actors[a].look, float(state.actors[a].x[step]), float(state.actors[a].y[step]),
                 float(state.actors[a].yaw[step])) for a in idx]
        images, vis, ful = renderer.render(state.ego_origin(step), acts)
        visible[k, idx] = vis
        full[k, idx] = ful
        frame = {}
        for cam in CAMERAS:
            ok, buf = cv2.imencode(".jpg", images[cam][:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for {cam}")
            frame[cam] = buf.tobytes()
        jpegs.append(frame)
    return raster, jpegs, visible, full


def _worker_init() -> None:
    cv2.setNumThreads(1)  # one process per core already: no nested thread pools


def _scene_job(index: int, seed: int, width: int, height: int, root: str, cfg: SynthConfig) -> dict:
    state = simulate_scene(index, seed, cfg)
    raster, jpegs, visible, full = render_scene(state, width, height, cfg.jpeg_quality)
    map_token = token(seed, "map", index)
    Path(root, "maps", f"{map_token}.png").write_bytes(drivable_mask_png(raster))
    rows, images = scene_tables(state, seed, width, height, visible, full, map_token)
    for n, (cam, filename) in enumerate(images):
        Path(root, filename).write_bytes(jpegs[n // len(CAMERAS)][cam])
    return dict(index=index, rows=rows, commands=ego_commands(state), images=len(images))


def generate(out_dir: Path, *, scenes: int = 100, seed: int = 0, image_width: int = 224, image_height: int = 128,
             workers: int | None = None, progress: bool = True, overwrite: bool = False,
             cfg: SynthConfig | None = None, on_progress: ProgressFn | None = None) -> GenerationSummary:
    """Write a nuScenes root (version v1.0-synthetic) of `scenes` simulated scenes to out_dir.

    out_dir must not exist, or be empty, or overwrite=True (then it is replaced only once
    the new root is complete). on_progress: see model.progress (stage "world", in scenes)."""
    cfg = cfg or SynthConfig()
    out_dir = Path(out_dir)
    _check(out_dir, scenes, seed, image_width, image_height, workers, overwrite)
    workers = min(workers or os.cpu_count() or 1, scenes)
    start = time.perf_counter()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.partial-{uuid.uuid4().hex[:12]}"
    try:
        for sub in [SYNTHETIC_VERSION, "maps", *(f"samples/{c}" for c in CAMERAS)]:
            (tmp / sub).mkdir(parents=True)
        results = _run_scenes(tmp, scenes, seed, image_width, image_height, workers, progress, cfg, on_progress)
        tables = static_tables(seed)
        for t in TABLES:
            tables.setdefault(t, [])
        commands = np.zeros(len(COMMANDS), int)
        for r in results:
            for t, rows in r["rows"].items():
                tables[t].extend(rows)
            commands += np.bincount(np.asarray(r["commands"], int), minlength=len(COMMANDS))
        meta = tmp / SYNTHETIC_VERSION
        for t in TABLES:
            (meta / f"{t}.json").write_text(json.dumps(tables[t], separators=(",", ":")))
        names = [s["name"] for s in tables["scene"]]
        splits = split_scenes(names, seed)
        (meta / "splits.json").write_text(json.dumps(splits, indent=1))
        summary = GenerationSummary(out_dir, SYNTHETIC_VERSION, seed, scenes, len(tables["sample"]),
                                    len(tables["sample_data"]), len(tables["sample_annotation"]),
                                    len(tables["instance"]), image_width, image_height, len(splits["train"]),
                                    len(splits["val"]), dict(zip(COMMANDS, map(int, commands))), workers)
        complete = dict(format_version=FORMAT_VERSION, version=SYNTHETIC_VERSION, scenes=scenes, seed=seed,
                        image_width=image_width, image_height=image_height, keyframes=summary.keyframes,
                        images=summary.images, annotations=summary.annotations, commands=summary.commands,
                        config=cfg.to_dict())
        (meta / COMPLETE_MARKER).write_text(json.dumps(complete, indent=1, sort_keys=True))
        _swap_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary.seconds = time.perf_counter() - start
    return summary


def _check(out_dir: Path, scenes: int, seed: int, width: int, height: int, workers: int | None, overwrite: bool) -> None:
    if isinstance(scenes, bool) or not isinstance(scenes, int) or scenes < 1:
        raise InputError(f"scenes must be a positive integer, got {scenes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    for name, v in (("image width", width), ("image height", height)):
        if isinstance(v, bool) or not isinstance(v, int) or not 16 <= v <= 4096:
            raise InputError(f"{name} must be an integer in 16..4096, got {v!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"workers must be a positive integer, got {workers!r}")
    if out_dir.exists():
        if not out_dir.is_dir():
            raise InputError(f"{out_dir} exists and is not a folder")
        if any(out_dir.iterdir()) and not overwrite:
            what = "a complete synthetic root" if (out_dir / SYNTHETIC_VERSION / COMPLETE_MARKER).exists() else "files"
            raise InputError(f"{out_dir} already holds {what}; choose another folder or pass overwrite")


def _swap_into_place(tmp: Path, out_dir: Path) -> None:
    old = None
    if out_dir.exists():
        old = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:12]}"
        os.replace(out_dir, old)
    os.replace(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _run_scenes(root: Path, scenes: int, seed: int, width: int, height: int, workers: int, progress: bool,
                cfg: SynthConfig, on_progress: ProgressFn | None = None) -> list[dict]:
    console = Console(stderr=True)
    show = progress and console.is_terminal
    results: dict[int, dict] = {}
    columns = (TextColumn("[bold]synthetic world[/]"), BarColumn(), MofNCompleteColumn(), TextColumn("scenes"),
               TextColumn("{task.fields[images]} images, {task.fields[rate]:.0f} img/s"), TimeElapsedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=console, disable=not show, transient=False) as bar:
        task = bar.add_task("scenes", total=scenes, images=0, rate=0.0)
        start = time.perf_counter()
        images = 0
        report(on_progress, "world", 0, scenes)

        def done(r: dict) -> None:
            nonlocal images
            results[r["index"]] = r
            images += r["images"]
            bar.update(task, advance=1, images=images, rate=images / max(time.perf_counter() - start, 1e-6))
            report(on_progress, "world", len(results), scenes)

        if workers == 1:
            for i in range(scenes):
                done(_scene_job(i, seed, width, height, str(root), cfg))
        else:
            # spawn: callers may hold threads (torch) that fork would copy in a locked state.
            with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                     initializer=_worker_init) as pool:
                futures = [pool.submit(_scene_job, i, seed, width, height, str(root), cfg) for i in range(scenes)]
                try:
                    for f in as_completed(futures):
                        done(f.result())
                except BaseException:
                    for f in futures:
                        f.cancel()
                    raise
    return [results[i] for i in range(scenes)]


def is_complete(root: Path) -> bool:
    return (Path(root) / SYNTHETIC_VERSION / COMPLETE_MARKER).is_file()

