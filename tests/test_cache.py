"""The prepared data cache: content, build-once under concurrency, reuse, rebuilds, corruption."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from loader_tiny_root import VERSION, synthetic_tiny_root, write_tiny_root
from PIL import Image

from model.config import DataConfig
from model.data.cache import (
    MANIFEST,
    cache_key,
    cache_key_fields,
    data_root_for,
    open_cache,
    prepare_cache,
    synthetic_root_name,
)
from model.data.nuscenes_loader import load_frames
from model.data.records import CAMERAS
from model.errors import DataError, InputError

W, H = 16, 9
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    return write_tiny_root(tmp_path_factory.mktemp("tiny"))


def tiny_config(root: Path, **changes) -> DataConfig:
    fields = {"source": "nuscenes", "dataroot": str(root), "version": VERSION, "image_width": W, "image_height": H}
    return DataConfig(**{**fields, **changes})


@pytest.fixture(scope="module")
def built(tiny_root, tmp_path_factory):
    results = tmp_path_factory.mktemp("results")
    return prepare_cache(tiny_config(tiny_root), results, progress=False, workers=2), results


def frame_signature(box_list) -> str:
    return repr(box_list)  # repr: NaN velocities compare equal


def test_cache_holds_the_loader_records(built, tiny_root):
    cache, _ = built
    frames = load_frames(tiny_root, VERSION, progress=False)
    assert cache.built and cache.n == len(frames) == 13
    np.testing.assert_array_equal(cache.ego_future, np.stack([f.ego_future for f in frames]))
    np.testing.assert_array_equal(cache.ego_future_mask, np.stack([f.ego_future_mask for f in frames]))
    np.testing.assert_array_equal(cache.ego_future_valid, [f.ego_future_valid for f in frames])
    np.testing.assert_array_equal(cache.command, [f.command for f in frames])
    np.testing.assert_array_equal(cache.target_index, [i + f.target_offset for i, f in enumerate(frames)])
    assert cache.command.dtype == np.int64 and cache.target_index.dtype == np.int64
    assert cache.ego_future.dtype == np.float32 and cache.ego_future_mask.dtype == bool
    for i, f in enumerate(frames):
        assert frame_signature(cache.boxes(i)) == frame_signature(f.boxes)
        assert cache.sample_token(i) == f.sample_token
        assert cache.frame_meta(i) == {"sample_token": f.sample_token, "scene_token": f.scene_token,
                                       "scene_name": f.scene_name, "split": f.split,
                                       "index_in_scene": f.index_in_scene, "timestamp_us": f.timestamp_us}
    np.testing.assert_array_equal(cache.indices("train"), np.arange(8))
    np.testing.assert_array_equal(cache.indices("val"), np.arange(8, 13))
    with pytest.raises(InputError):
        cache.indices("test")


def test_agent_arrays_hold_the_scored_boxes(built, tiny_root):
    cache, _ = built
    frames = load_frames(tiny_root, VERSION, progress=False)
    assert cache.agent_boxes.shape[0] == cache.n and cache.agent_boxes.shape[2:] == (6, 5)
    assert cache.agent_mask.shape == cache.agent_boxes.shape[:3]
    for i, f in enumerate(frames):
        rows = cache.agent_rows(i)
        assert rows == [r for r in range(len(f.boxes)) if f.agent_future_mask[r].any()]
        np.testing.assert_array_equal(cache.agent_boxes[i, : len(rows)], f.agent_future[rows])
        np.testing.assert_array_equal(cache.agent_mask[i, : len(rows)], f.agent_future_mask[rows])
        assert not cache.agent_mask[i, len(rows):].any()
    assert cache.agent_mask.any()


def test_images_are_resized_camera_images_in_camera_order(built, tiny_root):
    cache, _ = built
    frames = load_frames(tiny_root, VERSION, progress=False)
    assert cache.images.shape == (13, 6, H, W, 3) and cache.images.dtype == np.uint8
    for i in (0, 7, 12):
        for c, cam in enumerate(CAMERAS):
            with Image.open(frames[i].image_paths[cam]) as im:
                expected = np.asarray(im.convert("RGB").resize((W, H), Image.Resampling.BILINEAR))
            np.testing.assert_array_equal(cache.images[i, c], expected)
    assert not np.array_equal(cache.images[0, 0], cache.images[0, 1])


def test_cache_is_read_only_and_pickles_small(built):
    cache, _ = built
    with pytest.raises(ValueError):
        cache.images[0, 0, 0, 0, 0] = 1
    with pytest.raises(ValueError):
        cache.ego_future[0, 0, 0] = 1.0
    blob = pickle.dumps(cache)
    assert len(blob) < 1000
    again = pickle.loads(blob)
    np.testing.assert_array_equal(again.images, cache.images)
    assert again.key == cache.key and again.root == cache.root


def test_second_call_reuses_the_cache(built, tiny_root):
    cache, results = built
    images_mtime = (cache.root / "images.npy").stat().st_mtime_ns
    again = prepare_cache(tiny_config(tiny_root), results, progress=False)
    assert not again.built
    assert again.root == cache.root and again.build_id == cache.build_id
    assert (cache.root / "images.npy").stat().st_mtime_ns == images_mtime


def test_rebuilt_under_a_new_key_when_image_size_changes(built, tiny_root):
    cache, results = built
    other = prepare_cache(tiny_config(tiny_root, image_width=8, image_height=6), results, progress=False)
    assert other.built and other.key != cache.key
    assert other.images.shape == (13, 6, 6, 8, 3)
    assert open_cache(cache.root).images.shape == (13, 6, H, W, 3)  # the first one is untouched


def test_key_covers_content_fields_only():
    base = DataConfig()
    root = Path("/somewhere")
    key = cache_key(cache_key_fields(base, root, "v1.0-synthetic"))
    for change in ({"image_width": 96}, {"image_height": 48}, {"target_horizon": 2}, {"synthetic_seed": 1},
                   {"synthetic_scenes": 7}, {"synthetic_image_width": 200}):
        assert cache_key(cache_key_fields(DataConfig(**change), root, "v1.0-synthetic")) != key, change
    # Where the synthetic world is stored does not change what it holds.
    moved = DataConfig(dataroot="/elsewhere")
    assert cache_key(cache_key_fields(moved, Path("/elsewhere"), "v1.0-synthetic")) == key
    real = DataConfig(source="nuscenes", dataroot="/a", version="v1.0-mini")
    assert (cache_key(cache_key_fields(real, Path("/a"), "v1.0-mini"))
            != cache_key(cache_key_fields(real, Path("/b"), "v1.0-mini")))


def test_an_edited_real_root_gets_a_new_cache(tmp_path):
    root = write_tiny_root(tmp_path / "root")
    data = tiny_config(root)
    key = cache_key(cache_key_fields(data, root, VERSION))
    assert cache_key(cache_key_fields(data, root, VERSION)) == key  # stable while nothing changes
    table = root / VERSION / "sample_annotation.json"
    rows = json.loads(table.read_text())
    rows[0]["translation"][0] += 1.0  # a corrected box
    table.write_text(json.dumps(rows))
    assert cache_key(cache_key_fields(data, root, VERSION)) != key
    # The same content written anew counts as new too (size and mtime, not a hash).
    edited = cache_key(cache_key_fields(data, root, VERSION))
    stamp = table.stat().st_mtime_ns
    os.utime(table, ns=(stamp + 10**9, stamp + 10**9))
    assert cache_key(cache_key_fields(data, root, VERSION)) != edited


CONCURRENT_SCRIPT = """
import json, sys, time
from pathlib import Path
from model.config import DataConfig
from model.data.cache import prepare_cache
root, results, start = sys.argv[1], sys.argv[2], float(sys.argv[3])
time.sleep(max(0.0, start - time.time()))  # both processes start building at the same moment
cfg = DataConfig(source="nuscenes", dataroot=root, version="v1.0-tiny", image_width=12, image_height=7)
cache = prepare_cache(cfg, Path(results), progress=False, workers=1)
print(json.dumps({"built": cache.built, "build_id": cache.build_id}))
"""


def test_concurrent_processes_build_once(tiny_root, tmp_path):
    start = time.time() + 4.0
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-c", CONCURRENT_SCRIPT, str(tiny_root), str(tmp_path), str(start)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for _ in range(2)]
    outputs = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        outputs.append(json.loads(out.strip().splitlines()[-1]))
    assert sorted(o["built"] for o in outputs) == [False, True]
    assert outputs[0]["build_id"] == outputs[1]["build_id"]
    entries = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert len([e for e in entries if not e.endswith(".lock")]) == 1  # no temp or trash folder left


def fresh_cache(tiny_root, tmp_path):
    return prepare_cache(tiny_config(tiny_root), tmp_path, progress=False, workers=1)


def test_truncated_image_array_is_refused_and_rebuilt(tiny_root, tmp_path):
    cache = fresh_cache(tiny_root, tmp_path)
    images = cache.root / "images.npy"
    del cache
    with open(images, "r+b") as f:
        f.truncate(images.stat().st_size - 100)
    with pytest.raises(DataError, match="images.npy has .* bytes"):
        open_cache(images.parent)
    rebuilt = fresh_cache(tiny_root, tmp_path)
    assert rebuilt.built and rebuilt.images.shape == (13, 6, H, W, 3)
    open_cache(rebuilt.root, verify=True)


def test_corrupt_image_bytes_are_detected_by_checksum(tiny_root, tmp_path):
    cache = fresh_cache(tiny_root, tmp_path)
    images = cache.root / "images.npy"
    del cache
    with open(images, "r+b") as f:
        f.seek(images.stat().st_size - 10)
        byte = f.read(1)
        f.seek(-1, os.SEEK_CUR)
        f.write(bytes([byte[0] ^ 0xFF]))
    open_cache(images.parent, verify=False)  # sizes and shapes alone cannot see it
    with pytest.raises(DataError, match="checksum of .*images.npy"):
        open_cache(images.parent, verify=True)
    with pytest.raises(DataError, match="checksum"):
        open_cache(images.parent)  # small enough to verify by default
    assert fresh_cache(tiny_root, tmp_path).built


def test_corrupt_small_array_is_detected(tiny_root, tmp_path):
    cache = fresh_cache(tiny_root, tmp_path)
    target = cache.root / "ego_future.npy"
    del cache
    data = bytearray(target.read_bytes())
    data[-3] ^= 0x55
    target.write_bytes(bytes(data))
    with pytest.raises(DataError, match="ego_future.npy"):
        open_cache(target.parent)


def test_missing_manifest_means_partial(tiny_root, tmp_path):
    cache = fresh_cache(tiny_root, tmp_path)
    (cache.root / MANIFEST).unlink()
    with pytest.raises(DataError, match="partial"):
        open_cache(cache.root)
    assert fresh_cache(tiny_root, tmp_path).built
    with pytest.raises(DataError, match="no prepared cache"):
        open_cache(tmp_path / "nothing-here")


def test_bad_input_names_the_file(tiny_root, tmp_path):
    with pytest.raises(DataError, match=str(tmp_path / "missing")):
        prepare_cache(tiny_config(tmp_path / "missing"), tmp_path, progress=False)
    with pytest.raises(DataError, match="v1.0-mini"):
        prepare_cache(DataConfig(source="nuscenes", dataroot=str(tiny_root), version="v1.0-mini"), tmp_path,
                      progress=False)
    with pytest.raises(InputError, match="data.version"):
        prepare_cache(DataConfig(source="nuscenes", dataroot=str(tiny_root)), tmp_path, progress=False)
    root = write_tiny_root(tmp_path / "root")
    victim = sorted((root / "samples" / "CAM_FRONT").iterdir())[2]
    victim.unlink()
    with pytest.raises(DataError, match=str(victim.resolve())):
        prepare_cache(tiny_config(root), tmp_path, progress=False)
    assert not [p for p in (tmp_path / "cache").iterdir() if p.is_dir()]  # nothing half-written stays


def test_undecodable_image_is_named_by_a_pool_worker(tmp_path):
    root = write_tiny_root(tmp_path / "root")
    victim = sorted((root / "samples" / "CAM_BACK").iterdir())[4]
    victim.write_bytes(b"not a jpeg")
    with pytest.raises(DataError, match="cannot be decoded: " + str(victim.resolve())):
        prepare_cache(tiny_config(root), tmp_path, progress=False, workers=2)


# -- the synthetic source ------------------------------------------------------------------


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    return synthetic_tiny_root(tmp_path_factory)


def test_synthetic_root_is_generated_once_and_reused(synthetic_root, tmp_path):
    src, _ = synthetic_root
    data = DataConfig(synthetic_scenes=2, synthetic_seed=0, synthetic_image_width=64, synthetic_image_height=36)
    expected = tmp_path / "data" / synthetic_root_name(data)
    from model.data.synthetic.generation import FORMAT_VERSION

    assert expected.name == f"synthetic-g{FORMAT_VERSION}-s0-n2-64x36"
    root, version = data_root_for(data, tmp_path, progress=False)
    assert root == expected.resolve() and version == "v1.0-synthetic"
    marker = root / version / "_complete.json"
    mtime = marker.stat().st_mtime_ns
    assert data_root_for(data, tmp_path, progress=False) == (root, version)
    assert marker.stat().st_mtime_ns == mtime
    # Same parameters, same world: the generator is deterministic.
    assert (root / version / "sample.json").read_bytes() == (src / version / "sample.json").read_bytes()


def test_synthetic_cache_end_to_end(synthetic_root, tmp_path):
    src, _ = synthetic_root
    data = DataConfig(dataroot=str(src.parent), synthetic_scenes=2, synthetic_seed=0, synthetic_image_width=64,
                      synthetic_image_height=36, image_width=W, image_height=H)
    # dataroot is the folder that holds generated worlds: the session's world is found there.
    marker = src / "v1.0-synthetic" / "_complete.json"
    mtime = marker.stat().st_mtime_ns
    assert data_root_for(data, tmp_path, progress=False)[0] == src.resolve()
    assert marker.stat().st_mtime_ns == mtime and not (tmp_path / "data").exists()
    cache = prepare_cache(data, tmp_path, progress=False)
    frames = load_frames(*data_root_for(data, tmp_path, progress=False), progress=False)
    assert cache.n == len(frames) and cache.images.shape == (len(frames), 6, H, W, 3)
    assert len(cache.indices("train")) + len(cache.indices("val")) == cache.n
    np.testing.assert_array_equal(cache.ego_future, np.stack([f.ego_future for f in frames]))
    # Synthetic images are larger than twice the target, so JPEG draft decoding is in play:
    # the result stays close to a full decode followed by the same resize.
    for c, cam in enumerate(CAMERAS):
        with Image.open(frames[0].image_paths[cam]) as im:
            full = np.asarray(im.convert("RGB").resize((W, H), Image.Resampling.BILINEAR)).astype(int)
        assert np.abs(cache.images[0, c].astype(int) - full).mean() < 6.0


# -- a real nuScenes root --------------------------------------------------------------


@pytest.mark.slow
def test_nuscenes_mini_loader_and_cache(tmp_path):
    mini = os.environ.get("NUSCENES_MINI_ROOT")
    if not mini:
        pytest.skip("set NUSCENES_MINI_ROOT to a nuScenes v1.0-mini root to run this test")
    data = DataConfig(source="nuscenes", dataroot=mini, version="v1.0-mini")
    cache = prepare_cache(data, tmp_path, progress=False)
    assert cache.n == 404
    scenes = {cache.frame_meta(i)["scene_name"] for i in cache.indices("train")}
    assert len(scenes) == 8
    assert len({cache.frame_meta(i)["scene_name"] for i in cache.indices("val")}) == 2
    assert cache.images.shape == (404, 6, data.image_height, data.image_width, 3)
    assert cache.ego_future_valid.sum() > 300 and cache.agent_mask.any()
    assert any(b.detection_class == "car" for b in cache.boxes(0))


def test_a_mini_root_is_cached_with_the_devkits_mini_splits(tmp_path):
    # The tiny root written as v1.0-mini, scene-a named like a mini_train scene and scene-b like
    # a mini_val one (no splits.json): the cache's train and val frames are the devkit's.
    names = {"scene-a": "scene-0061", "scene-b": "scene-0103", "scene-c": "scene-0001"}
    root = write_tiny_root(tmp_path / "mini", version="v1.0-mini", scene_names=names)
    cache = prepare_cache(tiny_config(root, version="v1.0-mini"), tmp_path / "results", progress=False, workers=1)
    split_scenes = {split: {cache.frame_meta(i)["scene_name"] for i in cache.indices(split)} for split in ("train", "val")}
    assert split_scenes == {"train": {"scene-0061"}, "val": {"scene-0103"}}
    assert len(cache.indices("train")) == 8 and len(cache.indices("val")) == 5


# -- LAW's input: scale and pad; camera calibration -----------------------------------------


def test_cache_keeps_each_cameras_calibration_at_model_resolution(built, tiny_root):
    cache, _ = built
    from loader_tiny_root import IMAGE_HEIGHT, IMAGE_WIDTH

    assert cache.intrinsics.shape == (13, 6, 3, 3) and cache.camera_to_ego.shape == (13, 6, 4, 4)
    k = np.array([[40.0, 0.0, 24.0], [0.0, 40.0, 13.5], [0.0, 0.0, 1.0]])
    k[0] *= W / IMAGE_WIDTH
    k[1] *= H / IMAGE_HEIGHT
    np.testing.assert_allclose(cache.intrinsics[3, 2], k, rtol=1e-6)
    # The tiny root's cameras look along ego +x from (1, 0, 1.5) (camera ego pose = keyframe's).
    to_ego = cache.camera_to_ego[0, 0]
    np.testing.assert_allclose(to_ego[:3, 2], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(to_ego[:3, 3], [1.0, 0.0, 1.5], atol=1e-5)
    assert cache.image_content_height == H


def test_scale_pad_keeps_the_aspect_and_pads_the_bottom(tiny_root, tmp_path):
    from loader_tiny_root import IMAGE_HEIGHT, IMAGE_WIDTH

    height = 12  # the tiny root's 16:9 images at width 16 are 9 rows: 3 rows of padding
    cache = prepare_cache(tiny_config(tiny_root, image_height=height, image_resize="scale_pad"), tmp_path,
                          progress=False, workers=1)
    content = round(IMAGE_HEIGHT * W / IMAGE_WIDTH)
    assert cache.image_content_height == content == 9
    frames = load_frames(tiny_root, VERSION, progress=False)
    with Image.open(frames[5].image_paths["CAM_BACK"]) as im:
        expected = np.asarray(im.convert("RGB").resize((W, content), Image.Resampling.BILINEAR))
    np.testing.assert_array_equal(cache.images[5, 3, :content], expected)
    assert not cache.images[:, :, content:].any()
    scale = W / IMAGE_WIDTH  # one factor for both axes
    np.testing.assert_allclose(cache.intrinsics[0, 0, :2, :], np.array([[40.0, 0, 24], [0, 40, 13.5]]) * scale,
                               rtol=1e-6)
    fields = cache_key_fields(tiny_config(tiny_root, image_height=height, image_resize="scale_pad"), tiny_root, VERSION)
    assert fields["image_resize"] == "scale_pad" and fields["format_version"] >= 2
    with pytest.raises(DataError, match="more than data.image_height 8"):
        prepare_cache(tiny_config(tiny_root, image_height=8, image_resize="scale_pad"), tmp_path, progress=False,
                      workers=1)


def test_synthetic_world_writes_the_same_calibration(synthetic_root, tmp_path):
    from model.data.synthetic.cameras import RIG

    src, _ = synthetic_root
    data = DataConfig(dataroot=str(src.parent), synthetic_scenes=2, synthetic_seed=0, synthetic_image_width=64,
                      synthetic_image_height=36, image_width=32, image_height=24, image_resize="scale_pad")
    cache = prepare_cache(data, tmp_path, progress=False)
    assert cache.image_content_height == 18  # 64x36 scaled by 0.5, padded to 24 rows
    for c, cam in enumerate(CAMERAS):
        rig = RIG[cam]
        np.testing.assert_allclose(cache.camera_to_ego[7, c, :3, 3], rig.translation_m, atol=1e-5)
        np.testing.assert_allclose(cache.camera_to_ego[7, c, :3, :3], rig.rotation(), atol=1e-5)
        np.testing.assert_allclose(cache.intrinsics[7, c], np.asarray(rig.intrinsic(64, 36)) * [[0.5], [0.5], [1]],
                                   rtol=1e-5)
