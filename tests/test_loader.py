"""The nuScenes loader, checked against exact geometry and against the devkit's own view."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from loader_tiny_root import VERSION, ego_pose_b, synthetic_tiny_root, write_tiny_root
from pyquaternion import Quaternion

from model.data.nuscenes_loader import load_frame, load_frames, open_nuscenes, scene_splits
from model.data.records import (
    AGENT_RANGE_X_M,
    AGENT_RANGE_Y_M,
    CATEGORY_TO_CLASS,
    COLLISION_CLASSES,
    COMMAND_LEFT,
    COMMAND_STRAIGHT,
    command_from_future,
)
from model.errors import DataError, InputError


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    return write_tiny_root(tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="session")
def tiny_frames(tiny_root):
    return load_frames(tiny_root, VERSION, progress=False)


@pytest.fixture(scope="session")
def synthetic_root(tmp_path_factory) -> tuple[Path, str]:
    return synthetic_tiny_root(tmp_path_factory)


@pytest.fixture(scope="session", params=["tiny", "synthetic"])
def any_root(request) -> tuple[Path, str]:
    if request.param == "tiny":
        return request.getfixturevalue("tiny_root"), VERSION
    return request.getfixturevalue("synthetic_root")


@pytest.fixture(scope="session")
def devkit_view(any_root):
    root, version = any_root
    nusc = open_nuscenes(root, version)
    return nusc, load_frames(root, version, nusc=nusc, progress=False)


def by_scene(frames):
    out: dict[str, list] = {}
    for f in frames:
        out.setdefault(f.scene_name, []).append(f)
    return out


# -- the devkit's own view ---------------------------------------------------------------


def ego_pose(nusc, sample: dict) -> dict:
    channel = "LIDAR_TOP" if "LIDAR_TOP" in sample["data"] else "CAM_FRONT"
    return nusc.get("ego_pose", nusc.get("sample_data", sample["data"][channel])["ego_pose_token"])


def devkit_box_in_ego(nusc, ann_token: str, pose: dict):
    box = nusc.get_box(ann_token)
    box.translate(-np.array(pose["translation"]))
    box.rotate(Quaternion(pose["rotation"]).inverse)
    return box


def yaw_diff(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2 * math.pi))


def test_ego_future_equals_later_ego_poses_in_current_frame(devkit_view):
    nusc, frames = devkit_view
    for f in frames:
        sample = nusc.get("sample", f.sample_token)
        pose = ego_pose(nusc, sample)
        q, t = Quaternion(pose["rotation"]), np.array(pose["translation"])
        expected, later = [], sample
        while later["next"] and len(expected) < 6:
            later = nusc.get("sample", later["next"])
            expected.append(q.inverse.rotate(np.array(ego_pose(nusc, later)["translation"]) - t)[:2])
        k = len(expected)
        assert f.ego_future_mask.tolist() == [True] * k + [False] * (6 - k)
        assert f.ego_future_valid == (k == 6)
        if k:
            np.testing.assert_allclose(f.ego_future[:k], np.array(expected), atol=1e-3)
        assert not f.ego_future[k:].any()
        assert f.command == command_from_future(f.ego_future, f.ego_future_mask)


def test_boxes_equal_devkit_boxes_in_ego_frame(devkit_view):
    nusc, frames = devkit_view
    n_checked = 0
    for f in frames:
        sample = nusc.get("sample", f.sample_token)
        pose = ego_pose(nusc, sample)
        anns = [nusc.get("sample_annotation", t) for t in sample["anns"]]
        kept = [a for a in anns if a["category_name"] in CATEGORY_TO_CLASS]
        assert [b.instance_token for b in f.boxes] == [a["instance_token"] for a in kept]
        for b, a in zip(f.boxes, kept):
            ref = devkit_box_in_ego(nusc, a["token"], pose)
            np.testing.assert_allclose([b.x, b.y, b.z], ref.center, atol=1e-6)
            np.testing.assert_allclose([b.width, b.length, b.height], ref.wlh, atol=1e-9)
            assert yaw_diff(b.yaw, ref.orientation.yaw_pitch_roll[0]) < 1e-6
            velocity = Quaternion(pose["rotation"]).inverse.rotate(nusc.box_velocity(a["token"]))
            np.testing.assert_allclose([b.vx, b.vy], velocity[:2], atol=1e-6, equal_nan=True)
            assert b.category == a["category_name"]
            assert b.detection_class == CATEGORY_TO_CLASS[a["category_name"]]
            assert b.attributes == tuple(nusc.get("attribute", t)["name"] for t in a["attribute_tokens"])
            assert b.num_lidar_pts == a["num_lidar_pts"]
            assert 1 <= b.visibility <= 4
            n_checked += 1
    assert n_checked > 0


def test_agent_future_equals_later_annotations_in_current_frame(devkit_view):
    nusc, frames = devkit_view
    n_scored = 0
    for f in frames:
        sample = nusc.get("sample", f.sample_token)
        pose = ego_pose(nusc, sample)
        later_samples, s = [], sample
        while s["next"] and len(later_samples) < 6:
            s = nusc.get("sample", s["next"])
            later_samples.append(s)
        for a, b in enumerate(f.boxes):
            scored = (b.detection_class in COLLISION_CLASSES and abs(b.x) <= AGENT_RANGE_X_M
                      and abs(b.y) <= AGENT_RANGE_Y_M)
            for k in range(6):
                ann = None
                if k < len(later_samples):
                    ann = next((nusc.get("sample_annotation", t) for t in later_samples[k]["anns"]
                                if nusc.get("sample_annotation", t)["instance_token"] == b.instance_token), None)
                if ann is None:
                    assert not f.agent_future_mask[a, k]
                    assert not f.agent_future[a, k].any()
                    continue
                ref = devkit_box_in_ego(nusc, ann["token"], pose)
                x, y, length, width, yaw = f.agent_future[a, k]
                np.testing.assert_allclose([x, y], ref.center[:2], atol=1e-3)
                np.testing.assert_allclose([width, length], ref.wlh[:2], atol=1e-5)
                assert yaw_diff(float(yaw), ref.orientation.yaw_pitch_roll[0]) < 1e-5
                assert f.agent_future_mask[a, k] == scored
                n_scored += int(scored)
    assert n_scored > 0


# -- exact geometry on the hand-made root --------------------------------------------------


def test_frames_are_ordered_by_scene_then_time_and_unsplit_scenes_skipped(tiny_frames):
    assert [(f.scene_name, f.index_in_scene) for f in tiny_frames] == (
        [("scene-a", i) for i in range(8)] + [("scene-b", i) for i in range(5)])
    assert {f.split for f in tiny_frames if f.scene_name == "scene-a"} == {"train"}
    assert {f.split for f in tiny_frames if f.scene_name == "scene-b"} == {"val"}
    timestamps = [f.timestamp_us for f in tiny_frames[:8]]
    assert timestamps == sorted(timestamps)


def test_ego_future_exact_straight_and_left_turn(tiny_frames):
    scenes = by_scene(tiny_frames)
    a0 = scenes["scene-a"][0]
    np.testing.assert_allclose(a0.ego_future, [[2.0 * k, 0.0] for k in range(1, 7)], atol=1e-9)
    assert a0.command == COMMAND_STRAIGHT
    b0 = scenes["scene-b"][0]
    expected = []
    for k in range(1, 5):  # scene-b has 5 keyframes: 4 future steps from the first
        theta = ego_pose_b(k).yaw
        expected.append([10.0 * math.sin(theta), 10.0 * (1 - math.cos(theta))])
    np.testing.assert_allclose(b0.ego_future[:4], expected, atol=1e-6)
    assert b0.ego_future[3, 1] > 2.0 and b0.command == COMMAND_LEFT


def test_masks_at_scene_end(tiny_frames):
    a = by_scene(tiny_frames)["scene-a"]
    for i, f in enumerate(a):
        k = min(6, 7 - i)
        assert f.ego_future_mask.tolist() == [True] * k + [False] * (6 - k), i
        assert f.ego_future_valid == (i <= 1)
    assert not a[-1].ego_future_mask.any() and not a[-1].ego_future.any()


def test_target_offset_at_scene_end(tiny_root, tiny_frames):
    a = by_scene(tiny_frames)["scene-a"]
    assert [f.target_offset for f in a] == [3] * 5 + [0] * 3
    b = by_scene(tiny_frames)["scene-b"]
    assert [f.target_offset for f in b] == [3, 3, 0, 0, 0]
    one = load_frames(tiny_root, VERSION, target_horizon=1, progress=False)
    assert [f.target_offset for f in by_scene(one)["scene-a"]] == [1] * 7 + [0]


def test_boxes_exact_size_yaw_velocity_and_skipped_categories(tiny_frames):
    f = tiny_frames[0]
    boxes = {b.instance_token: b for b in f.boxes}
    assert set(boxes) == {"inst-car-lead", "inst-ped", "inst-barrier", "inst-car-far"}  # the animal is skipped
    car = boxes["inst-car-lead"]
    assert (car.length, car.width, car.height) == (4.5, 1.9, 1.6)  # nuScenes size is [w, l, h]
    assert car.x == pytest.approx(10.0, abs=1e-9) and car.y == pytest.approx(0.0, abs=0.05)
    assert car.vx == pytest.approx(4.0, abs=1e-6) and car.vy == pytest.approx(0.0, abs=1e-6)
    assert car.attributes == ("vehicle.moving",) and car.visibility == 4 and car.num_lidar_pts == 120
    assert boxes["inst-ped"].yaw == pytest.approx(-math.radians(30), abs=1e-3)
    assert boxes["inst-barrier"].yaw == pytest.approx(0.5, abs=1e-3)
    assert boxes["inst-barrier"].visibility == 2 and boxes["inst-barrier"].attributes == ()


def test_agent_future_exact_with_class_range_and_disappearance(tiny_frames):
    a = by_scene(tiny_frames)["scene-a"]
    for i, f in enumerate(a):
        rows = {b.instance_token: r for r, b in enumerate(f.boxes)}
        n_future = min(6, 7 - i)
        if "inst-car-lead" in rows:  # exists up to keyframe 4, always 10 m ahead
            r = rows["inst-car-lead"]
            for k in range(1, 7):
                exists = k <= n_future and i + k < 5
                assert f.agent_future_mask[r, k - 1] == exists, (i, k)
                if exists:
                    np.testing.assert_allclose(f.agent_future[r, k - 1, :2], [10 + 2 * k, 0], atol=0.05)
                    np.testing.assert_allclose(f.agent_future[r, k - 1, 2:4], [4.5, 1.9], atol=1e-6)
        ped = rows["inst-ped"]  # static in the world: seen from frame i it stays at (6 - 2i, 3)
        assert f.agent_future_mask[ped].tolist() == [True] * n_future + [False] * (6 - n_future)
        if n_future:
            np.testing.assert_allclose(f.agent_future[ped, :n_future, :2], [[6 - 2 * i, 3]] * n_future, atol=0.05)
        barrier = rows["inst-barrier"]  # not a collision class: values kept, never scored
        assert not f.agent_future_mask[barrier].any()
        assert np.allclose(f.agent_future[barrier, :n_future, 0], 5 - 2 * i, atol=0.05)
        far = rows["inst-car-far"]  # 40 - 2i m ahead: scored only once within 30 m (i = 5 is the edge)
        if i != 5:
            assert f.agent_future_mask[far].any() == (40 - 2 * i < AGENT_RANGE_X_M and n_future > 0), i
        assert f.agent_future.shape == (len(f.boxes), 6, 5) and f.agent_future_mask.shape == (len(f.boxes), 6)


def test_loading_twice_gives_identical_records(tiny_root, tiny_frames):
    again = load_frames(tiny_root, VERSION, progress=False)
    assert len(again) == len(tiny_frames)
    for f, g in zip(tiny_frames, again):
        assert signature(f) == signature(g)


def test_loading_twice_identical_on_synthetic(synthetic_root):
    root, version = synthetic_root
    first = load_frames(root, version, progress=False)
    second = load_frames(root, version, progress=False)
    assert [signature(f) for f in first] == [signature(g) for g in second]


def signature(f) -> tuple:
    # repr() makes NaN velocities compare equal, which == on dataclasses would not.
    return (f.sample_token, f.scene_token, f.split, f.timestamp_us, f.index_in_scene, tuple(sorted(f.image_paths.items())),
            f.command, f.ego_future.tobytes(), f.ego_future_mask.tobytes(), f.ego_future_valid,
            repr(f.boxes), f.agent_future.tobytes(), f.agent_future_mask.tobytes(), f.target_offset)


def test_load_frame_equals_the_load_frames_entry(tiny_root, tiny_frames):
    for f in (tiny_frames[0], tiny_frames[6], tiny_frames[-1]):
        assert signature(load_frame(tiny_root, VERSION, f.sample_token)) == signature(f)


def test_image_paths_are_absolute_and_exist(tiny_frames):
    for f in tiny_frames:
        assert len(f.image_paths) == 6
        for cam, path in f.image_paths.items():
            assert Path(path).is_absolute() and Path(path).is_file() and f"/{cam}/" in path


def test_splits_come_from_splits_json(tiny_root):
    nusc = open_nuscenes(tiny_root, VERSION)
    assert scene_splits(nusc) == {"scene-a": "train", "scene-b": "val"}


# The official splits: the same root written as v1.0-mini and as v1.0-trainval, its scenes
# named like scenes of the devkit's mini_train / mini_val and train / val lists (and scene-c
# like a scene in neither), with no splits.json: only the devkit's lists can split it.
OFFICIAL = {
    "v1.0-mini": ({"scene-a": "scene-0061", "scene-b": "scene-0103", "scene-c": "scene-0001"},
                  {"scene-0061": "train", "scene-0103": "val"}),
    "v1.0-trainval": ({"scene-a": "scene-0001", "scene-b": "scene-0003", "scene-c": "scene-0077"},
                      {"scene-0001": "train", "scene-0003": "val"}),
}


@pytest.mark.parametrize("version", sorted(OFFICIAL))
def test_official_versions_split_by_the_devkits_scene_lists(tmp_path, version, tiny_frames):
    from nuscenes.utils.splits import create_splits_scenes

    names, expected = OFFICIAL[version]
    root = write_tiny_root(tmp_path / "root", version=version, scene_names=names)
    assert not (root / version / "splits.json").exists()
    nusc = open_nuscenes(root, version)
    ours = {n: s for n, s in scene_splits(nusc).items() if n in set(names.values())}
    assert ours == expected
    official = create_splits_scenes()
    train, val = ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val")
    assert set(scene_splits(nusc)) == set(official[train]) | set(official[val])
    frames = load_frames(root, version, progress=False)
    assert {f.scene_name: f.split for f in frames} == expected  # scene-c's stand-in is in neither list
    # The scenes are the tiny root's, renamed: the same frames in the same order.
    renamed = {v: k for k, v in names.items()}
    assert [(renamed[f.scene_name], f.split, f.index_in_scene, f.timestamp_us) for f in frames] == [
        (f.scene_name, f.split, f.index_in_scene, f.timestamp_us) for f in tiny_frames]


# -- bad input ----------------------------------------------------------------------------


def test_missing_root_names_it(tmp_path):
    with pytest.raises(DataError, match=str(tmp_path / "nowhere")):
        load_frames(tmp_path / "nowhere", VERSION, progress=False)


def test_wrong_version_names_the_folder(tiny_root):
    with pytest.raises(DataError, match=r"v1\.0-trainval.*not found.*v1\.0-tiny"):
        open_nuscenes(tiny_root, "v1.0-trainval")


def test_missing_table_names_the_file(tmp_path):
    root = write_tiny_root(tmp_path / "root")
    (root / VERSION / "sample_annotation.json").unlink()
    with pytest.raises(DataError, match="sample_annotation.json"):
        open_nuscenes(root, VERSION)


def test_missing_split_file_names_it(tmp_path):
    root = write_tiny_root(tmp_path / "root")
    (root / VERSION / "splits.json").unlink()
    with pytest.raises(DataError, match="splits.json"):
        load_frames(root, VERSION, progress=False)


def test_missing_image_names_the_path(tmp_path):
    root = write_tiny_root(tmp_path / "root")
    victim = sorted((root / "samples" / "CAM_BACK_LEFT").iterdir())[3]
    victim.unlink()
    with pytest.raises(DataError, match="image file missing: " + str(victim.resolve())):
        load_frames(root, VERSION, progress=False)


def test_scene_without_future_names_the_scene(tmp_path):
    root = write_tiny_root(tmp_path / "root", scene_lengths={"scene-b": 1})
    with pytest.raises(DataError, match="scene scene-b .*1 keyframe"):
        load_frames(root, VERSION, progress=False)


def test_unknown_sample_token_and_bad_horizon(tiny_root):
    with pytest.raises(DataError, match="no-such-token"):
        load_frame(tiny_root, VERSION, "no-such-token")
    with pytest.raises(InputError, match="target_horizon"):
        load_frames(tiny_root, VERSION, target_horizon=-1, progress=False)


def test_root_copied_elsewhere_loads_the_same(tmp_path, tiny_root, tiny_frames):
    copy = Path(shutil.copytree(tiny_root, tmp_path / "copy"))
    frames = load_frames(copy, VERSION, progress=False)
    assert [f.ego_future.tobytes() for f in frames] == [f.ego_future.tobytes() for f in tiny_frames]
    assert all(p.startswith(str(copy.resolve())) for f in frames for p in f.image_paths.values())
