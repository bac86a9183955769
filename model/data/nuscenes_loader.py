"""Per-keyframe records (`model.data.records.Frame`) from a nuScenes root, read with the devkit.

One loader serves every source: the real `v1.0-mini` and `v1.0-trainval` roots and the
built-in synthetic world (`v1.0-synthetic`, written in the nuScenes format). Everything is
expressed in the ego frame of the frame's own keyframe (x forward, y left, metres):

- ego pose of a sample: its LIDAR_TOP sample_data's ego_pose, else CAM_FRONT's;
- ego future: the ego positions of the next 6 keyframes of the same scene, with per-step
  masks and the all-6-valid flag; the command follows LAW's rule
  (`records.command_from_future`);
- boxes: every annotation whose category maps to a detection class
  (`records.CATEGORY_TO_CLASS`; others are skipped), unfiltered by range, so scene graphs see
  everything (they apply their own range). Velocity is the devkit's `box_velocity` (ground
  velocity) rotated into the ego axes;
- agent futures (rows aligned with `Frame.boxes`): the same instance's annotations in the
  next 6 keyframes, moved into the CURRENT ego frame as (x, y, length, width, yaw). Values are
  filled wherever the instance exists; the mask is True only where it exists at that step,
  its class is in `records.COLLISION_CLASSES`, and the box lies in LAW/VAD's metric range
  (|x| <= 30 m, |y| <= 15 m) at the current keyframe;
- target_offset: `target_horizon` when that keyframe exists in the same scene, else 0.

Splits: v1.0-trainval uses the devkit's train/val scenes, v1.0-mini its mini_train/mini_val
(named train/val here), any other version `<version>/splits.json`. Scenes in no split are
skipped.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

import numpy as np
from pyquaternion import Quaternion

from model.data.records import (
    AGENT_RANGE_X_M,
    AGENT_RANGE_Y_M,
    CAMERAS,
    CATEGORY_TO_CLASS,
    COLLISION_CLASSES,
    FUTURE_STEPS,
    Box,
    Frame,
    command_from_future,
)
from model.errors import DataError, InputError

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes

SPLITS: tuple[str, ...] = ("train", "val")
# The tables the devkit reads; checked up front so a missing one is named, not an assert.
_TABLES: tuple[str, ...] = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
# nuScenes visibility levels in table order: token "1".."4" names these bins.
_VISIBILITY_LEVELS: tuple[str, ...] = ("v0-40", "v40-60", "v60-80", "v80-100")


def open_nuscenes(dataroot: str | Path, version: str) -> "NuScenes":
    """Open a nuScenes root with the official devkit; DataError naming what is missing."""
    root = Path(dataroot).expanduser()
    if not root.is_dir():
        raise DataError(f"nuScenes root not found: {root}")
    table_root = root / version
    if not table_root.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DataError(
            f"nuScenes version {version!r} not found: {table_root} does not exist"
            f" (versions in {root}: {', '.join(found) or 'none'})"
        )
    for table in _TABLES:
        path = table_root / f"{table}.json"
        if not path.is_file():
            raise DataError(f"nuScenes table missing: {path}")

    from nuscenes.nuscenes import NuScenes  # heavy import (sklearn, cv2): only when needed

    try:
        # verbose=False still lets a few devkit paths print; keep stdout clean for --json CLIs.
        with contextlib.redirect_stdout(io.StringIO()):
            return NuScenes(version=version, dataroot=str(root.resolve()), verbose=False)
    except json.JSONDecodeError as exc:
        raise DataError(f"nuScenes table in {table_root} is not valid JSON: {exc}") from exc
    except (AssertionError, KeyError, IndexError, TypeError, ValueError, FileNotFoundError) as exc:
        raise DataError(f"nuScenes root {root} version {version!r} cannot be opened: {exc!r}") from exc


def scene_splits(nusc: "NuScenes") -> dict[str, str]:
    """Scene name -> "train" / "val" for the root's version (scenes in no split are absent)."""
    version = nusc.version
    if version == "v1.0-trainval" or version == "v1.0-mini":
        from nuscenes.utils.splits import create_splits_scenes

        official = create_splits_scenes()
        names = {"train": "train", "val": "val"} if version == "v1.0-trainval" else {
            "train": "mini_train", "val": "mini_val"}
        lists = {split: official[name] for split, name in names.items()}
        where = f"the devkit's {version} splits"
    else:
        path = Path(nusc.dataroot) / version / "splits.json"
        if not path.is_file():
            raise DataError(f"split file missing: {path} (needed for version {version!r})")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise DataError(f"split file {path} is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise DataError(f"split file {path}: expected a mapping of split -> scene names")
        lists = {}
        for split in SPLITS:
            names_in = data.get(split, [])
            if not isinstance(names_in, list) or not all(isinstance(n, str) for n in names_in):
                raise DataError(f"split file {path}: {split!r} must be a list of scene names")
            lists[split] = names_in
        where = str(path)
    out: dict[str, str] = {}
    for split, scene_names in lists.items():
        for name in scene_names:
            if out.get(name, split) != split:
                raise DataError(f"scene {name} is in both train and val in {where}")
            out[name] = split
    return out


def load_frames(
    dataroot: str | Path,
    version: str,
    *,
    target_horizon: int = 3,
    nusc: "NuScenes | None" = None,
    progress: bool = True,
) -> list[Frame]:
    """All train/val keyframes of the root, ordered by scene name then time."""
    _check_horizon(target_horizon)
    if nusc is None:
        nusc = open_nuscenes(dataroot, version)
    splits = scene_splits(nusc)
    scenes = sorted((s for s in nusc.scene if s["name"] in splits), key=lambda s: s["name"])
    if not scenes:
        raise DataError(f"no scene of {Path(dataroot) / version} is in the train or val split")
    frames: list[Frame] = []
    for scene in _track(scenes, "Loading scenes", progress):
        frames.extend(_SceneReader(nusc, scene, splits[scene["name"]]).frames(target_horizon))
    return frames


def load_frame(
    dataroot: str | Path,
    version: str,
    sample_token: str,
    *,
    target_horizon: int = 3,
    nusc: "NuScenes | None" = None,
) -> Frame:
    """One keyframe's record (its scene is read to find its future)."""
    _check_horizon(target_horizon)
    if nusc is None:
        nusc = open_nuscenes(dataroot, version)
    try:
        sample = nusc.get("sample", sample_token)
    except KeyError:
        raise DataError(f"sample token {sample_token!r} not found in {Path(dataroot) / version}") from None
    scene = nusc.get("scene", sample["scene_token"])
    split = scene_splits(nusc).get(scene["name"])
    if split is None:
        raise DataError(f"sample {sample_token} belongs to scene {scene['name']}, which is in no train/val split")
    reader = _SceneReader(nusc, scene, split)
    return reader.frame(reader.index_of(sample_token), target_horizon)


def _check_horizon(target_horizon: int) -> None:
    if isinstance(target_horizon, bool) or not isinstance(target_horizon, int) or target_horizon < 0:
        raise InputError(f"target_horizon must be an integer >= 0, got {target_horizon!r}")


@dataclass(frozen=True)
class _Ann:
    """What the agent futures need from one annotation, in global coordinates."""

    center: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]
    length_m: float
    width_m: float


class _SceneReader:
    """Reads one scene: its keyframes, ego poses and an (instance, keyframe) annotation index.

    Everything is indexed per scene, so the whole dataset is read in one linear pass.
    """

    def __init__(self, nusc: "NuScenes", scene: dict, split: str) -> None:
        self.nusc = nusc
        self.scene = scene
        self.split = split
        self.samples = self._walk_samples()
        if len(self.samples) < 2:
            # With one keyframe no frame has any future waypoint: nothing to train or score on.
            raise DataError(
                f"scene {scene['name']} (token {scene['token']}) has {len(self.samples)} keyframe(s);"
                " at least 2 are needed for an ego future"
            )
        self.poses = [self._ego_pose(s) for s in self.samples]
        self.to_ego = [_global_to_ego(p) for p in self.poses]
        self._position = {s["token"]: i for i, s in enumerate(self.samples)}
        self._anns: dict[tuple[str, int], _Ann] = {}
        for i, sample in enumerate(self.samples):
            for token in sample["anns"]:
                rec = nusc.get("sample_annotation", token)
                w, l, _ = rec["size"]
                self._anns[(rec["instance_token"], i)] = _Ann(
                    np.asarray(rec["translation"], dtype=np.float64),
                    Quaternion(rec["rotation"]).rotation_matrix,
                    float(l),
                    float(w),
                )

    def index_of(self, sample_token: str) -> int:
        return self._position[sample_token]

    def frames(self, target_horizon: int) -> list[Frame]:
        return [self.frame(i, target_horizon) for i in range(len(self.samples))]

    def frame(self, i: int, target_horizon: int) -> Frame:
        sample = self.samples[i]
        ego_future, ego_mask = self._ego_future(i)
        boxes = self._boxes(i)
        agent_future, agent_mask = self._agent_future(i, boxes)
        return Frame(
            sample_token=sample["token"],
            scene_token=self.scene["token"],
            scene_name=self.scene["name"],
            split=self.split,
            timestamp_us=int(sample["timestamp"]),
            index_in_scene=i,
            image_paths=self._image_paths(sample),
            command=command_from_future(ego_future, ego_mask),
            ego_future=ego_future,
            ego_future_mask=ego_mask,
            ego_future_valid=bool(ego_mask.all()),
            boxes=boxes,
            agent_future=agent_future,
            agent_future_mask=agent_mask,
            target_offset=target_horizon if i + target_horizon < len(self.samples) else 0,
            **self._calibration(i),
        )

    # -- scene structure ---------------------------------------------------------------

    def _walk_samples(self) -> list[dict]:
        nusc, scene = self.nusc, self.scene
        out: list[dict] = []
        token = scene["first_sample_token"]
        while token:
            try:
                sample = nusc.get("sample", token)
            except KeyError:
                raise DataError(f"scene {scene['name']}: sample {token!r} is referenced but not in sample.json") from None
            if sample["scene_token"] != scene["token"]:
                raise DataError(f"scene {scene['name']}: sample {token} belongs to another scene")
            out.append(sample)
            if len(out) > len(nusc.sample):
                raise DataError(f"scene {scene['name']}: the sample chain loops back on itself")
            token = sample["next"]
        return out

    def _ego_pose(self, sample: dict) -> dict:
        data = sample["data"]
        channel = "LIDAR_TOP" if "LIDAR_TOP" in data else "CAM_FRONT"
        if channel not in data:
            raise DataError(f"sample {sample['token']} has neither LIDAR_TOP nor CAM_FRONT sample_data")
        sd = self.nusc.get("sample_data", data[channel])
        return self.nusc.get("ego_pose", sd["ego_pose_token"])

    def _image_paths(self, sample: dict) -> dict[str, str]:
        paths: dict[str, str] = {}
        for cam in CAMERAS:
            token = sample["data"].get(cam)
            if token is None:
                raise DataError(f"sample {sample['token']} has no {cam} keyframe image")
            path = self.nusc.get_sample_data_path(token)
            if not os.path.isfile(path):
                raise DataError(f"image file missing: {path} (sample {sample['token']}, {cam})")
            paths[cam] = path
        return paths

    def _calibration(self, i: int) -> dict[str, np.ndarray]:
        """Each camera's intrinsics and camera -> ego transform into keyframe i's ego frame.

        The camera's own ego pose (its exposure is up to tens of ms off the keyframe's) takes
        the camera to the world, and keyframe i's pose back to its ego frame, as the devkit's
        sensor -> lidar transform does.
        """
        from nuscenes.utils.geometry_utils import transform_matrix

        sample = self.samples[i]
        intrinsics = np.zeros((len(CAMERAS), 3, 3), dtype=np.float64)
        to_ego = np.zeros((len(CAMERAS), 4, 4), dtype=np.float64)
        for c, cam in enumerate(CAMERAS):
            sd = self.nusc.get("sample_data", sample["data"][cam])
            calib = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
            k = np.asarray(calib.get("camera_intrinsic") or [], dtype=np.float64)
            if k.shape != (3, 3):
                raise DataError(f"sample {sample['token']}: {cam}'s calibrated_sensor {calib['token']} "
                                "has no 3x3 camera_intrinsic")
            intrinsics[c] = k
            sensor_to_cam_ego = transform_matrix(calib["translation"], Quaternion(calib["rotation"]))
            cam_ego_to_global = transform_matrix(pose["translation"], Quaternion(pose["rotation"]))
            to_ego[c] = self.to_ego[i] @ cam_ego_to_global @ sensor_to_cam_ego
        return {"camera_intrinsics": intrinsics.astype(np.float32), "camera_to_ego": to_ego.astype(np.float32)}

    # -- targets ---------------------------------------------------------------------

    def _ego_future(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        future = np.zeros((FUTURE_STEPS, 2), dtype=np.float32)
        mask = np.zeros(FUTURE_STEPS, dtype=bool)
        for k in range(1, FUTURE_STEPS + 1):
            j = i + k
            if j >= len(self.samples):
                break
            point = np.append(np.asarray(self.poses[j]["translation"], dtype=np.float64), 1.0)
            future[k - 1] = (self.to_ego[i] @ point)[:2]
            mask[k - 1] = True
        return future, mask

    def _boxes(self, i: int) -> list[Box]:
        nusc = self.nusc
        pose = self.poses[i]
        to_ego_rotation = Quaternion(pose["rotation"]).inverse
        boxes: list[Box] = []
        for token in self.samples[i]["anns"]:
            rec = nusc.get("sample_annotation", token)
            detection_class = CATEGORY_TO_CLASS.get(rec["category_name"])
            if detection_class is None:
                continue
            box = nusc.get_box(token)
            box.velocity = nusc.box_velocity(token)
            box.translate(-np.asarray(pose["translation"], dtype=np.float64))
            box.rotate(to_ego_rotation)
            w, l, h = box.wlh
            boxes.append(
                Box(
                    instance_token=rec["instance_token"],
                    category=rec["category_name"],
                    detection_class=detection_class,
                    x=float(box.center[0]),
                    y=float(box.center[1]),
                    z=float(box.center[2]),
                    length=float(l),
                    width=float(w),
                    height=float(h),
                    yaw=float(box.orientation.yaw_pitch_roll[0]),
                    vx=float(box.velocity[0]),
                    vy=float(box.velocity[1]),
                    attributes=tuple(nusc.get("attribute", t)["name"] for t in rec["attribute_tokens"]),
                    visibility=self._visibility(rec),
                    num_lidar_pts=int(rec["num_lidar_pts"]),
                )
            )
        return boxes

    def _visibility(self, rec: dict) -> int:
        try:
            level = self.nusc.get("visibility", rec["visibility_token"])["level"]
            return _VISIBILITY_LEVELS.index(level) + 1
        except (KeyError, ValueError):
            raise DataError(
                f"annotation {rec['token']}: unknown visibility token {rec.get('visibility_token')!r}"
            ) from None

    def _agent_future(self, i: int, boxes: list[Box]) -> tuple[np.ndarray, np.ndarray]:
        future = np.zeros((len(boxes), FUTURE_STEPS, 5), dtype=np.float32)
        mask = np.zeros((len(boxes), FUTURE_STEPS), dtype=bool)
        to_ego = self.to_ego[i]
        rot, trans = to_ego[:3, :3], to_ego[:3, 3]
        for a, box in enumerate(boxes):
            scored = (
                box.detection_class in COLLISION_CLASSES
                and abs(box.x) <= AGENT_RANGE_X_M
                and abs(box.y) <= AGENT_RANGE_Y_M
            )
            for k in range(1, FUTURE_STEPS + 1):
                ann = self._anns.get((box.instance_token, i + k))
                if ann is None:
                    continue
                x, y, _ = rot @ ann.center + trans
                rel = rot @ ann.rotation
                # The devkit's yaw (pyquaternion's yaw_pitch_roll) equals atan2(-R01, R00) of the
                # rotation matrix, so future yaws agree with Frame.boxes' yaws under pitch and roll.
                yaw = math.atan2(-rel[0, 1], rel[0, 0])
                future[a, k - 1] = (x, y, ann.length_m, ann.width_m, yaw)
                mask[a, k - 1] = scored
        return future, mask


def _global_to_ego(pose: dict) -> np.ndarray:
    from nuscenes.utils.geometry_utils import transform_matrix

    return transform_matrix(pose["translation"], Quaternion(pose["rotation"]), inverse=True)


def _track(items: list, description: str, progress: bool) -> Iterable:
    """rich progress on an interactive terminal, silent otherwise."""
    if not progress or not sys.stderr.isatty():
        return items
    from rich.console import Console
    from rich.progress import track

    return track(items, description=description, transient=True, console=Console(stderr=True))
