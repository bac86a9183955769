"""The prepared data cache: every frame's images at model resolution, targets and metadata.

One cache per data configuration lives in `results_dir/cache/<key>/`, where the key hashes
the content-relevant `DataConfig` fields and `CACHE_FORMAT_VERSION` (and, for a real root,
the size and mtime of its JSON tables: see table_stamps). It is built once, under
a file lock (concurrent processes wait, then reuse it), into a temporary folder that is
renamed into place when complete, and is read-only afterwards. Layout:

    images.npy          uint8 [N, 6, H, W, 3], cameras in records.CAMERAS order (memory-mapped)
    ego_future.npy      float32 [N, 6, 2]        ego_future_mask.npy  bool [N, 6]
    ego_future_valid.npy bool [N]                command.npy          int64 [N]
    target_index.npy    int64 [N]: absolute index of the world-model target frame (own if none)
    agent_boxes.npy     float32 [N, A, 6, 5]     agent_mask.npy       bool [N, A, 6]
    intrinsics.npy      float32 [N, 6, 3, 3]: each camera's intrinsics at model resolution
    camera_to_ego.npy   float32 [N, 6, 4, 4]: camera -> ego (the frame's own ego frame)
    frames.json         per-frame metadata (columns: sample_token, scene_name, split, ...)
    boxes.jsonl         one line per frame: {"boxes": [...], "agent_rows": [...]}
    boxes_offsets.npy   int64 [N + 1]: byte offsets of those lines
    manifest.json       written last: sizes, shapes, checksums, `image_content_height` (rows
                    above the bottom padding; image_height when nothing is padded); its
                    absence means "partial"

Agent arrays are compacted: a frame's rows are only its boxes that count for the collision
metric (mask True at some step), in box order, padded to A = max over frames (at least 1)
with all-False masks; `agent_rows` in boxes.jsonl maps each row to its index in boxes(i).

Checksums (blake2b): each small file is hashed whole; the image array's data bytes are hashed
while they are written. Opening checks every size and shape, and the checksums of files up
to VERIFY_AUTO_MAX_BYTES (all of them with verify=True).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
import socket
import sys
import time
import uuid
from concurrent.futures import ProcessPoolExecutor
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from filelock import FileLock, Timeout
from PIL import Image, UnidentifiedImageError

from model.config import DataConfig
from model.data.records import CAMERAS, FUTURE_STEPS, Box, Frame
from model.data.synthetic.config import FORMAT_VERSION as SYNTHETIC_FORMAT_VERSION
from model.errors import DataError, InputError
from model.progress import ProgressFn, report

# 2: camera calibration (intrinsics, camera_to_ego), data.image_resize, image_content_height.
CACHE_FORMAT_VERSION = 2
VERIFY_AUTO_MAX_BYTES = 256 * 2**20
SYNTHETIC_VERSION = "v1.0-synthetic"  # interfaces: model.data.synthetic.SYNTHETIC_VERSION
MANIFEST = "manifest.json"
_SMALL_ARRAYS = ("ego_future", "ego_future_mask", "ego_future_valid", "command", "target_index",
                 "agent_boxes", "agent_mask", "boxes_offsets", "intrinsics", "camera_to_ego")
_CHUNK_BYTES = 16 * 2**20


def data_format_versions(source: str) -> dict[str, int]:
    """The format versions of the code that turns a data source into training frames.

    They decide what a run trains on beside its configuration, so run ids include them: a
    result computed on a world or cache of an older format is never taken for a current one.
    """
    versions = {"cache": CACHE_FORMAT_VERSION}
    if source == "synthetic":
        versions["synthetic_world"] = SYNTHETIC_FORMAT_VERSION
    return versions


# -- data roots ----------------------------------------------------------------------------


def synthetic_root_name(data: DataConfig) -> str:
    # The generator's format version is part of the name: a world written by an older
    # generator is never silently reused by a newer one.
    return (f"synthetic-g{SYNTHETIC_FORMAT_VERSION}-s{data.synthetic_seed}-n{data.synthetic_scenes}"
            f"-{data.synthetic_image_width}x{data.synthetic_image_height}")


def data_root_for(data: DataConfig, results_dir: Path, *, progress: bool = True,
                  on_progress: ProgressFn | None = None) -> tuple[Path, str]:
    """(dataroot, version) for a data configuration; generates the synthetic world on first use.

    Synthetic worlds are written under `data.dataroot` when set, else `results_dir/data`, in a
    folder named by their parameters, so different worlds never collide.
    """
    if data.source == "nuscenes":
        if not data.dataroot:
            raise InputError("data.dataroot is required when data.source is 'nuscenes'")
        root = Path(data.dataroot).expanduser()
        if not data.version:
            found = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir()) if root.is_dir() else []
            raise InputError(f"data.version is required for source 'nuscenes' (versions in {root}: "
                             f"{', '.join(found) or 'none'})")
        return root.resolve(), data.version
    base = Path(data.dataroot).expanduser() if data.dataroot else Path(results_dir) / "data"
    root = base / synthetic_root_name(data)
    marker = root / SYNTHETIC_VERSION / "_complete.json"
    base.mkdir(parents=True, exist_ok=True)
    with _locked(base / f"{root.name}.lock", f"synthetic data {root}", progress):
        if not marker.is_file():
            if root.exists():
                # The generator writes atomically, so an incomplete folder under this name is
                # a leftover from an interrupted run of an older layout: start afresh.
                shutil.rmtree(root)
            from model.data.synthetic import generate

            generate(root, scenes=data.synthetic_scenes, seed=data.synthetic_seed,
                     image_width=data.synthetic_image_width, image_height=data.synthetic_image_height,
                     progress=progress, on_progress=on_progress)
            if not marker.is_file():
                raise DataError(f"synthetic generation finished without writing {marker}")
        _check_generation_parameters(marker, data)
    return root.resolve(), SYNTHETIC_VERSION


def _check_generation_parameters(marker: Path, data: DataConfig) -> None:
    try:
        params = json.loads(marker.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{marker} is not valid JSON: {exc}") from exc
    expected = {"scenes": data.synthetic_scenes, "seed": data.synthetic_seed,
                "image_width": data.synthetic_image_width, "image_height": data.synthetic_image_height}
    for name, value in expected.items():
        if isinstance(params, dict) and name in params and params[name] != value:
            raise DataError(f"{marker}: {name} is {params[name]!r}, the configuration asks for {value!r}")


# -- cache key -----------------------------------------------------------------------------


def cache_key_fields(data: DataConfig, dataroot: Path, version: str) -> dict[str, Any]:
    """The fields that decide a cache's content (where a synthetic world lives does not)."""
    fields: dict[str, Any] = {"format_version": CACHE_FORMAT_VERSION, "source": data.source,
                              "image_width": data.image_width, "image_height": data.image_height,
                              "image_resize": data.image_resize, "target_horizon": data.target_horizon}
    if data.source == "synthetic":
        fields.update(synthetic_format_version=SYNTHETIC_FORMAT_VERSION,
                      synthetic_scenes=data.synthetic_scenes, synthetic_seed=data.synthetic_seed,
                      synthetic_image_width=data.synthetic_image_width,
                      synthetic_image_height=data.synthetic_image_height, version=version)
    else:
        fields.update(dataroot=str(Path(dataroot).resolve()), version=version,
                      tables=table_stamps(Path(dataroot) / version))
    return fields


def table_stamps(folder: Path) -> dict[str, list[int]]:
    """{table file: [size, mtime_ns]} of a nuScenes version folder's JSON tables.

    Part of a real root's cache key, so that a root whose annotations were edited or replaced
    gets a new cache instead of the old frames. Hashing the tables would be exact but reads
    gigabytes for v1.0-trainval; size and mtime are what make(1) trusts. A copy that does not
    keep mtimes builds the cache again (slow, never wrong). Edited images are not detected.
    """
    out: dict[str, list[int]] = {}
    for p in sorted(Path(folder).glob("*.json")):  # a missing folder has none
        try:
            st = p.stat()
        except OSError:
            continue
        out[p.name] = [int(st.st_size), int(st.st_mtime_ns)]
    return out


def cache_key(fields: dict[str, Any]) -> str:
    blob = json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# -- the cache -----------------------------------------------------------------------------


class PreparedCache:
    """A complete, validated cache folder, opened read-only (see the module docstring)."""

    def __init__(self, root: Path, manifest: dict, *, built: bool = False) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.key: str = manifest["key"]
        self.n: int = int(manifest["n"])
        self.build_id: str = manifest["build_id"]
        self.built = built  # True when this call built it (as opposed to reusing it)
        self.images: np.ndarray = np.load(self.root / "images.npy", mmap_mode="r")
        arrays = {name: np.load(self.root / f"{name}.npy", mmap_mode="r") for name in _SMALL_ARRAYS}
        self.ego_future: np.ndarray = arrays["ego_future"]
        self.ego_future_mask: np.ndarray = arrays["ego_future_mask"]
        self.ego_future_valid: np.ndarray = arrays["ego_future_valid"]
        self.command: np.ndarray = arrays["command"]
        self.target_index: np.ndarray = arrays["target_index"]
        self.agent_boxes: np.ndarray = arrays["agent_boxes"]
        self.agent_mask: np.ndarray = arrays["agent_mask"]
        self.intrinsics: np.ndarray = arrays["intrinsics"]
        self.camera_to_ego: np.ndarray = arrays["camera_to_ego"]
        self.image_content_height: int = int(manifest["image_content_height"])
        self._box_offsets = np.asarray(arrays["boxes_offsets"])
        self._meta: dict[str, list] = json.loads((self.root / "frames.json").read_text())
        self._split = np.asarray(self._meta["split"])

    def __reduce__(self):
        # Memory maps would be pickled as full copies; a worker process reopens the folder.
        return (_reopen, (str(self.root),))

    def __len__(self) -> int:
        return self.n

    def indices(self, split: str) -> np.ndarray:
        if split not in ("train", "val"):
            raise InputError(f"split must be 'train' or 'val', got {split!r}")
        return np.flatnonzero(self._split == split).astype(np.int64)

    def _box_record(self, i: int) -> dict:
        i = self._check_index(i)
        start, end = int(self._box_offsets[i]), int(self._box_offsets[i + 1])
        with open(self.root / "boxes.jsonl", "rb") as f:
            f.seek(start)
            return json.loads(f.read(end - start))

    def boxes(self, i: int) -> list[Box]:
        return [Box(**{**b, "attributes": tuple(b["attributes"])}) for b in self._box_record(i)["boxes"]]

    def agent_rows(self, i: int) -> list[int]:
        """For each row of agent_boxes[i] in use, the index of its box in boxes(i)."""
        return list(self._box_record(i)["agent_rows"])

    def sample_token(self, i: int) -> str:
        return self._meta["sample_token"][self._check_index(i)]

    def frame_meta(self, i: int) -> dict:
        i = self._check_index(i)
        return {name: self._meta[name][i] for name in
                ("sample_token", "scene_token", "scene_name", "split", "index_in_scene", "timestamp_us")}

    def _check_index(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < self.n:
            raise IndexError(f"frame index {i} out of range for a cache of {self.n} frames")
        return i


def _reopen(root: str) -> PreparedCache:
    return open_cache(Path(root), verify=False)


def open_cache(path: Path, *, verify: bool | None = None) -> PreparedCache:
    """Open a complete cache; DataError if it is missing, partial or corrupt.

    verify: True checks every checksum, False none (sizes and shapes are always checked),
    None (default) those of files up to VERIFY_AUTO_MAX_BYTES.
    """
    path = Path(path)
    if not path.is_dir():
        raise DataError(f"no prepared cache at {path}")
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        raise DataError(f"prepared cache {path} is partial: {MANIFEST} is missing")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"prepared cache {path} is corrupt: {manifest_path} is not valid JSON ({exc})") from exc
    if manifest.get("format_version") != CACHE_FORMAT_VERSION:
        raise DataError(f"prepared cache {path} has format {manifest.get('format_version')!r}; "
                        f"this code reads format {CACHE_FORMAT_VERSION}")
    try:
        for name, entry in manifest["files"].items():
            _check_file(path, name, entry, verify)
        n = int(manifest["n"])
        meta = json.loads((path / "frames.json").read_text())
        if any(len(column) != n for column in meta.values()):
            raise DataError(f"prepared cache {path} is corrupt: frames.json does not hold {n} frames")
        return PreparedCache(path, manifest)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"prepared cache {path} is corrupt: {exc!r}") from exc


def _check_file(root: Path, name: str, entry: dict, verify: bool | None) -> None:
    file = root / name
    if not file.is_file():
        raise DataError(f"prepared cache {root} is partial: {file} is missing")
    size = file.stat().st_size
    if size != entry["size"]:
        raise DataError(f"prepared cache {root} is corrupt: {file} has {size} bytes, expected {entry['size']}")
    if name.endswith(".npy"):
        try:
            arr = np.load(file, mmap_mode="r")
        except (ValueError, OSError) as exc:
            raise DataError(f"prepared cache {root} is corrupt: {file} cannot be read ({exc})") from exc
        if list(arr.shape) != entry["shape"] or str(arr.dtype) != entry["dtype"]:
            raise DataError(f"prepared cache {root} is corrupt: {file} holds {arr.dtype}{list(arr.shape)}, "
                            f"expected {entry['dtype']}{entry['shape']}")
    check = verify if verify is not None else size <= VERIFY_AUTO_MAX_BYTES
    if check:
        digest = _hash_file(file, offset=entry.get("data_offset", 0))
        if digest != entry["blake2b"]:
            raise DataError(f"prepared cache {root} is corrupt: checksum of {file} does not match")


def _hash_file(file: Path, *, offset: int = 0) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(file, "rb") as f:
        f.seek(offset)
        while chunk := f.read(_CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


# -- building ------------------------------------------------------------------------------


def prepare_cache(data: DataConfig, results_dir: Path, *, progress: bool = True,
                  workers: int | None = None, on_progress: ProgressFn | None = None) -> PreparedCache:
    """The cache for `data`, built once (under a file lock) and reused afterwards.

    A partial or corrupt cache under the same key is rebuilt. workers: image decoding
    processes (default os.cpu_count()). on_progress: see model.progress (stages "world" and
    "cache").
    """
    dataroot, version = data_root_for(data, results_dir, progress=progress, on_progress=on_progress)
    fields = cache_key_fields(data, dataroot, version)
    key = cache_key(fields)
    cache_dir = Path(results_dir) / "cache"
    cache_dir.mkdir(parents=True, exist_ok=True)
    final = cache_dir / key
    with _locked(cache_dir / f"{key}.lock", f"prepared cache {final}", progress):
        if final.is_dir():
            try:
                return open_cache(final)
            except DataError as exc:
                _say(progress, f"rebuilding the prepared cache: {exc}")
        for leftover in cache_dir.glob(f".tmp-{key}-*"):
            shutil.rmtree(leftover, ignore_errors=True)  # a build that died; we hold the lock
        tmp = cache_dir / f".tmp-{key}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            _build(tmp, data, dataroot, version, key, fields, workers=workers or os.cpu_count() or 1,
                   progress=progress, on_progress=on_progress)
            if final.exists():
                trash = cache_dir / f".trash-{key}-{uuid.uuid4().hex[:8]}"
                os.replace(final, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.replace(tmp, final)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        cache = open_cache(final, verify=False)
        cache.built = True
        return cache


def _build(tmp: Path, data: DataConfig, dataroot: Path, version: str, key: str, fields: dict, *,
           workers: int, progress: bool, on_progress: ProgressFn | None = None) -> None:
    from model.data.nuscenes_loader import load_frames

    frames = load_frames(dataroot, version, target_horizon=data.target_horizon, progress=progress)
    n = len(frames)
    files: dict[str, dict] = {}

    shape = (n, len(CAMERAS), data.image_height, data.image_width, 3)
    images = np.lib.format.open_memmap(tmp / "images.npy", mode="w+", dtype=np.uint8, shape=shape)
    data_offset = images.offset
    digest = hashlib.blake2b(digest_size=16)
    tasks = [([f.image_paths[c] for c in CAMERAS], data.image_width, data.image_height, data.image_resize)
             for f in frames]
    source_sizes = np.zeros((n, len(CAMERAS), 2), dtype=np.int64)
    content_heights = set()
    report(on_progress, "cache", 0, n)
    for i, (frame_images, sizes, content_height) in enumerate(_resized_images(tasks, workers, progress)):
        images[i] = frame_images
        source_sizes[i] = sizes
        content_heights.add(content_height)
        digest.update(frame_images.tobytes())  # in index order: the array's bytes in C order
        report(on_progress, "cache", i + 1, n)
    images.flush()
    if len(content_heights) > 1:
        raise DataError(f"{dataroot}: camera images of different aspect ratios scale to different heights "
                        f"({sorted(content_heights)} rows); data.image_resize 'stretch' takes them all")
    del images
    files["images.npy"] = {"size": (tmp / "images.npy").stat().st_size, "shape": list(shape), "dtype": "uint8",
                           "data_offset": int(data_offset), "blake2b": digest.hexdigest()}

    arrays, box_lines = _target_arrays(frames)
    arrays.update(_calibration_arrays(frames, source_sizes, data))
    offsets = np.zeros(n + 1, dtype=np.int64)
    with open(tmp / "boxes.jsonl", "wb") as f:
        for i, line in enumerate(box_lines):
            f.write(line)
            offsets[i + 1] = offsets[i] + len(line)
    arrays["boxes_offsets"] = offsets
    for name, arr in arrays.items():
        np.save(tmp / f"{name}.npy", arr)
        files[f"{name}.npy"] = {"shape": list(arr.shape), "dtype": str(arr.dtype)}
    meta = {
        "sample_token": [f.sample_token for f in frames],
        "scene_token": [f.scene_token for f in frames],
        "scene_name": [f.scene_name for f in frames],
        "split": [f.split for f in frames],
        "index_in_scene": [f.index_in_scene for f in frames],
        "timestamp_us": [f.timestamp_us for f in frames],
        "target_offset": [f.target_offset for f in frames],
    }
    (tmp / "frames.json").write_text(json.dumps(meta))
    (tmp / "config.json").write_text(json.dumps({"key": key, "fields": fields}, indent=2, sort_keys=True))
    for name in [*(f"{a}.npy" for a in arrays), "frames.json", "boxes.jsonl", "config.json"]:
        entry = files.setdefault(name, {})
        entry["size"] = (tmp / name).stat().st_size
        entry["blake2b"] = _hash_file(tmp / name)

    manifest = {
        "format_version": CACHE_FORMAT_VERSION,
        "key": key,
        "key_fields": fields,
        "n": n,
        "dataroot": str(dataroot),
        "version": version,
        "build_id": uuid.uuid4().hex,
        "built_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "built_by": {"host": socket.gethostname(), "pid": os.getpid()},
        "files": files,
        "image_content_height": int(content_heights.pop()) if content_heights else data.image_height,
    }
    # Last, so that a folder without a manifest is recognisably partial.
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))


def _target_arrays(frames: list[Frame]) -> tuple[dict[str, np.ndarray], list[bytes]]:
    n = len(frames)
    rows = [np.flatnonzero(f.agent_future_mask.any(axis=1)) if len(f.boxes) else np.zeros(0, np.int64)
            for f in frames]
    width = max([1, *(len(r) for r in rows)])
    agent_boxes = np.zeros((n, width, FUTURE_STEPS, 5), dtype=np.float32)
    agent_mask = np.zeros((n, width, FUTURE_STEPS), dtype=bool)
    lines: list[bytes] = []
    for i, (f, r) in enumerate(zip(frames, rows)):
        agent_boxes[i, : len(r)] = f.agent_future[r]
        agent_mask[i, : len(r)] = f.agent_future_mask[r]
        record = {"boxes": [asdict(b) for b in f.boxes], "agent_rows": [int(x) for x in r]}
        lines.append((json.dumps(record) + "\n").encode())
    arrays = {
        "ego_future": np.stack([f.ego_future for f in frames]).astype(np.float32),
        "ego_future_mask": np.stack([f.ego_future_mask for f in frames]).astype(bool),
        "ego_future_valid": np.array([f.ego_future_valid for f in frames], dtype=bool),
        "command": np.array([f.command for f in frames], dtype=np.int64),
        "target_index": np.arange(n, dtype=np.int64) + np.array([f.target_offset for f in frames], dtype=np.int64),
        "agent_boxes": agent_boxes,
        "agent_mask": agent_mask,
    }
    return arrays, lines


def _calibration_arrays(frames: list[Frame], source_sizes: np.ndarray, data: DataConfig) -> dict[str, np.ndarray]:
    """intrinsics at model resolution and camera_to_ego, [N, 6, ...] each.

    The intrinsics scale with the image, row 0 by the horizontal and row 1 by the vertical
    factor, as LAW scales its projection matrices (the bottom padding moves no pixel).
    """
    n = len(frames)
    intrinsics = np.zeros((n, len(CAMERAS), 3, 3), dtype=np.float32)
    camera_to_ego = np.zeros((n, len(CAMERAS), 4, 4), dtype=np.float32)
    for i, f in enumerate(frames):
        if f.camera_intrinsics is None or f.camera_to_ego is None:
            raise DataError(f"sample {f.sample_token}: the data source gives no camera calibration")
        width, height = source_sizes[i, :, 0].astype(np.float64), source_sizes[i, :, 1].astype(np.float64)
        sx = data.image_width / width
        sy = sx if data.image_resize == "scale_pad" else data.image_height / height
        k = f.camera_intrinsics.astype(np.float64).copy()
        k[:, 0] *= sx[:, None]
        k[:, 1] *= sy[:, None]
        intrinsics[i] = k
        camera_to_ego[i] = f.camera_to_ego
    return {"intrinsics": intrinsics, "camera_to_ego": camera_to_ego}


def _resized_images(tasks: list[tuple[list[str], int, int, str]], workers: int,
                    progress: bool) -> Iterator[tuple[np.ndarray, np.ndarray, int]]:
    """Each frame's 6 camera images at model resolution, their source sizes [6, 2] and the
    rows above any bottom padding, in task order."""
    workers = max(1, min(workers, len(tasks)))
    bar = _progress_bar(progress)
    with bar if bar is not None else nullcontext():
        job = bar.add_task("Resizing images", total=len(tasks)) if bar is not None else None
        if workers == 1:
            for arr in map(_load_frame_images, tasks):
                yield arr
                if bar is not None:
                    bar.advance(job)
            return
        # spawn: the caller may hold threads (torch), which fork does not copy safely.
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
        try:
            chunksize = max(1, min(32, len(tasks) // (4 * workers)))
            for arr in pool.map(_load_frame_images, tasks, chunksize=chunksize):
                yield arr
                if bar is not None:
                    bar.advance(job)
        finally:
            # On an error (e.g. a missing image) do not decode the rest of the dataset first.
            pool.shutdown(wait=True, cancel_futures=True)


def _load_frame_images(task: tuple[list[str], int, int, str]) -> tuple[np.ndarray, np.ndarray, int]:
    paths, width, height, resize = task
    loaded = [_load_image(p, width, height, resize) for p in paths]
    heights = {content for _, _, content in loaded}
    if len(heights) > 1:
        raise DataError(f"the cameras of {paths[0]}'s frame scale to different heights ({sorted(heights)} rows)")
    return np.stack([a for a, _, _ in loaded]), np.array([s for _, s, _ in loaded], dtype=np.int64), heights.pop()


def _load_image(path: str, width: int, height: int, resize: str = "stretch") -> tuple[np.ndarray, tuple[int, int], int]:
    """The image at width x height, its own (width, height), and the rows above the padding."""
    try:
        with Image.open(path) as im:
            source = im.size
            content_height = height
            if resize == "scale_pad":
                content_height = round(source[1] * width / source[0])
                if content_height > height:
                    raise DataError(f"{path}: a {source[0]}x{source[1]} image scaled to width {width} is "
                                    f"{content_height} rows tall, more than data.image_height {height}")
            # JPEG draft mode decodes at 1/2, 1/4 or 1/8 scale (still >= 2x the target), which
            # makes full-size nuScenes frames several times cheaper to shrink. The size it
            # reports afterwards is the reduced one, so the source size is taken before.
            im.draft("RGB", (2 * width, 2 * content_height))
            rgb = im.convert("RGB")
            # PIL's bilinear filter widens with the scale factor, so shrinking averages (no aliasing).
            scaled = np.asarray(rgb.resize((width, content_height), Image.Resampling.BILINEAR), dtype=np.uint8)
            if content_height == height:
                return scaled, source, content_height
            out = np.zeros((height, width, 3), dtype=np.uint8)
            out[:content_height] = scaled
            return out, source, content_height
    except FileNotFoundError:
        raise DataError(f"image file missing: {path}") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise DataError(f"image file cannot be decoded: {path} ({exc})") from None


# -- progress and locking ------------------------------------------------------------------


def _interactive(progress: bool) -> bool:
    return progress and sys.stderr.isatty()


def _progress_bar(progress: bool):
    if not _interactive(progress):
        return None
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    console=Console(stderr=True), transient=True)


def _say(progress: bool, message: str) -> None:
    if progress:
        print(message, file=sys.stderr)


class _locked:
    """An inter-process file lock that says when it has to wait for another process."""

    def __init__(self, path: Path, what: str, progress: bool) -> None:
        self.lock = FileLock(str(path))
        self.what = what
        self.progress = progress

    def __enter__(self) -> "_locked":
        try:
            self.lock.acquire(timeout=0)
        except Timeout:
            _say(self.progress, f"waiting for another process to finish {self.what} ...")
            self.lock.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.lock.release()
