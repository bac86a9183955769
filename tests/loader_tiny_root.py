"""A hand-made nuScenes root with known geometry, for loader and cache tests.

Unlike the synthetic world it is tiny and analytic: every pose and box is a closed-form
function of time, so tests can compare the loader with exact values as well as with the
devkit, and craft broken roots (a one-keyframe scene, a missing image).

Scenes (2 Hz keyframes, version "v1.0-tiny", splits in splits.json):
- "scene-a" (train, 8 keyframes): the ego drives along +x at 4 m/s from (100, 200) with a
  yaw of 30 deg (and a small roll, so the full quaternion path is exercised); it carries
  - "car-lead": a car 10 m ahead (in the ego frame), moving with the ego; absent from
    keyframe 5 on (the instance disappears);
  - "ped": a pedestrian static in the world at 6 m ahead, 3 m left of the first ego pose;
  - "barrier": a barrier static 5 m ahead, 2 m right of the first pose (not a collision class);
  - "car-far": a car static 40 m ahead of the first pose (outside the metric range);
  - "dog": an animal (no detection class: never in Frame.boxes).
- "scene-b" (val, 5 keyframes): the ego turns left on a circle of radius 10 m at 5 m/s.
- "scene-c" (in no split, 3 keyframes): skipped by the loader.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from pyquaternion import Quaternion

VERSION = "v1.0-tiny"
CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CATEGORIES = ("vehicle.car", "human.pedestrian.adult", "movable_object.barrier", "animal")
ATTRIBUTES = ("vehicle.moving", "vehicle.parked", "pedestrian.standing")
IMAGE_WIDTH, IMAGE_HEIGHT = 48, 27
DT_S = 0.5
T0_US = 1_600_000_000_000_000
ROLL_RAD = 0.02


@dataclass
class Pose:
    x: float
    y: float
    yaw: float

    def quaternion(self, roll: float = 0.0) -> Quaternion:
        return Quaternion(axis=[0, 0, 1], angle=self.yaw) * Quaternion(axis=[1, 0, 0], angle=roll)

    def to_global(self, dx: float, dy: float) -> tuple[float, float]:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return self.x + c * dx - s * dy, self.y + s * dx + c * dy


def ego_pose_a(i: int) -> Pose:
    yaw = math.radians(30.0)
    d = 4.0 * DT_S * i
    return Pose(100.0 + d * math.cos(yaw), 200.0 + d * math.sin(yaw), yaw)


def ego_pose_b(i: int) -> Pose:
    radius, speed = 10.0, 5.0
    theta = speed * DT_S * i / radius
    # Start at (0, 0) heading +x, centre of the circle at (0, radius): a left turn.
    return Pose(radius * math.sin(theta), radius * (1.0 - math.cos(theta)), theta)


def ego_pose_c(i: int) -> Pose:
    return Pose(-50.0 + 2.0 * i, 0.0, 0.0)


SCENES = (("scene-a", 8, ego_pose_a, "train"), ("scene-b", 5, ego_pose_b, "val"), ("scene-c", 3, ego_pose_c, None))


def write_tiny_root(out: Path, *, scene_lengths: dict[str, int] | None = None, version: str = VERSION,
                    scene_names: dict[str, str] | None = None) -> Path:
    """Write the root into `out` (created) and return it.

    version / scene_names: the same root as another version with its scenes renamed (e.g. as
    v1.0-mini with scene-a named like a mini_train scene); a version whose splits the devkit
    knows (v1.0-mini, v1.0-trainval) gets no splits.json, so only the devkit can split it."""
    out = Path(out)
    official = version in ("v1.0-mini", "v1.0-trainval")
    tables: dict[str, list[dict]] = {name: [] for name in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
        "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    for c in CATEGORIES:
        tables["category"].append({"token": f"cat-{c}", "name": c, "description": c})
    for a in ATTRIBUTES:
        tables["attribute"].append({"token": f"attr-{a}", "name": a, "description": a})
    for n, level in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1):
        tables["visibility"].append({"token": str(n), "level": level, "description": level})
    for cam in CAMERAS:
        tables["sensor"].append({"token": f"sensor-{cam}", "channel": cam, "modality": "camera"})
        tables["calibrated_sensor"].append({
            "token": f"calib-{cam}", "sensor_token": f"sensor-{cam}", "translation": [1.0, 0.0, 1.5],
            "rotation": [0.5, -0.5, 0.5, -0.5],
            "camera_intrinsic": [[40.0, 0.0, 24.0], [0.0, 40.0, 13.5], [0.0, 0.0, 1.0]],
        })
    tables["log"].append({"token": "log-0", "logfile": "tiny", "vehicle": "tiny", "date_captured": "2020-01-01",
                          "location": "tiny-town"})
    (out / "maps").mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((8, 8), dtype=np.uint8)).save(out / "maps" / "map-0.png")
    tables["map"].append({"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior",
                          "filename": "maps/map-0.png"})
    for cam in CAMERAS:
        (out / "samples" / cam).mkdir(parents=True, exist_ok=True)

    instances: dict[str, dict] = {}
    anns_by_instance: dict[str, list[dict]] = {}
    splits: dict[str, list[str]] = {"train": [], "val": []}
    for s, (name, length, pose_fn, split) in enumerate(SCENES):
        length = (scene_lengths or {}).get(name, length)
        scene_token = f"scene-tok-{name}"
        name = (scene_names or {}).get(name, name)  # tokens and geometry stay those of the scene
        if split:
            splits[split].append(name)
        sample_tokens = [f"sample-{name}-{i}" for i in range(length)]
        for i, token in enumerate(sample_tokens):
            ts = T0_US + s * 100_000_000 + int(i * DT_S * 1e6)
            pose = pose_fn(i)
            q = pose.quaternion(ROLL_RAD if scene_token == "scene-tok-scene-a" else 0.0)
            ego_token = f"ego-{name}-{i}"
            tables["ego_pose"].append({"token": ego_token, "timestamp": ts, "rotation": list(q.elements),
                                       "translation": [pose.x, pose.y, 0.0]})
            tables["sample"].append({"token": token, "timestamp": ts, "scene_token": scene_token,
                                     "prev": sample_tokens[i - 1] if i else "",
                                     "next": sample_tokens[i + 1] if i + 1 < length else ""})
            for c, cam in enumerate(CAMERAS):
                filename = f"samples/{cam}/{name}__{cam}__{ts}.jpg"
                _write_image(out / filename, seed=s * 1000 + i * 10 + c)
                tables["sample_data"].append({
                    "token": f"sd-{name}-{i}-{cam}", "sample_token": token, "ego_pose_token": ego_token,
                    "calibrated_sensor_token": f"calib-{cam}", "timestamp": ts, "fileformat": "jpg",
                    "is_key_frame": True, "height": IMAGE_HEIGHT, "width": IMAGE_WIDTH, "filename": filename,
                    "prev": f"sd-{name}-{i - 1}-{cam}" if i else "",
                    "next": f"sd-{name}-{i + 1}-{cam}" if i + 1 < length else "",
                })
            if scene_token == "scene-tok-scene-a":
                for inst, ann in _scene_a_annotations(i):
                    ann.update(token=f"ann-{inst}-{i}", sample_token=token, instance_token=f"inst-{inst}")
                    anns_by_instance.setdefault(inst, []).append(ann)
                    instances.setdefault(inst, {"token": f"inst-{inst}", "category_token": f"cat-{ann.pop('cat')}"})
        tables["scene"].append({"token": scene_token, "log_token": "log-0", "nbr_samples": length,
                                "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                                "name": name, "description": name})
    for inst, anns in anns_by_instance.items():
        for k, ann in enumerate(anns):
            ann["prev"] = anns[k - 1]["token"] if k else ""
            ann["next"] = anns[k + 1]["token"] if k + 1 < len(anns) else ""
            tables["sample_annotation"].append(ann)
        instances[inst].update(nbr_annotations=len(anns), first_annotation_token=anns[0]["token"],
                               last_annotation_token=anns[-1]["token"])
        tables["instance"].append(instances[inst])

    table_dir = out / version
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(rows))
    if not official:
        (table_dir / "splits.json").write_text(json.dumps(splits))
    return out


def _scene_a_annotations(i: int) -> list[tuple[str, dict]]:
    ego = ego_pose_a(i)
    first = ego_pose_a(0)
    out = []

    def ann(cat: str, xy: tuple[float, float], yaw: float, size: list[float], attrs: list[str], vis: str,
            pts: int) -> dict:
        return {"cat": cat, "translation": [xy[0], xy[1], 0.8], "size": size,
                "rotation": list(Quaternion(axis=[0, 0, 1], angle=yaw).elements),
                "attribute_tokens": [f"attr-{a}" for a in attrs], "visibility_token": vis,
                "num_lidar_pts": pts, "num_radar_pts": 0}

    if i < 5:
        out.append(("car-lead", ann("vehicle.car", ego.to_global(10.0, 0.0), ego.yaw, [1.9, 4.5, 1.6],
                                    ["vehicle.moving"], "4", 120)))
    out.append(("ped", ann("human.pedestrian.adult", first.to_global(6.0, 3.0), 0.0, [0.6, 0.7, 1.8],
                           ["pedestrian.standing"], "3", 15)))
    out.append(("barrier", ann("movable_object.barrier", first.to_global(5.0, -2.0), first.yaw + 0.5,
                               [2.0, 0.5, 1.0], [], "2", 7)))
    out.append(("car-far", ann("vehicle.car", first.to_global(40.0, 0.0), first.yaw, [1.8, 4.2, 1.5],
                               ["vehicle.parked"], "1", 0)))
    out.append(("dog", ann("animal", first.to_global(3.0, 5.0), 0.0, [0.3, 0.8, 0.5], [], "1", 2)))
    return out


def _write_image(path: Path, *, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # Smooth content (a gradient plus a colour) so resizing is well defined and comparable.
    yy, xx = np.mgrid[0:IMAGE_HEIGHT, 0:IMAGE_WIDTH]
    base = rng.integers(0, 200, size=3)
    img = np.stack([(base[c] + xx * (c + 1) + yy) % 256 for c in range(3)], axis=-1).astype(np.uint8)
    Image.fromarray(img).save(path, quality=95)


def synthetic_tiny_root(tmp_path_factory) -> tuple[Path, str]:
    """Two scenes of the built-in synthetic world with small images, once per test session."""
    from model.config import DataConfig
    from model.data.cache import synthetic_root_name
    from model.data.synthetic import SYNTHETIC_VERSION, generate

    # The session's base folder is shared by every test module, so the world is generated once.
    data = DataConfig(synthetic_scenes=2, synthetic_seed=0, synthetic_image_width=64, synthetic_image_height=36)
    root = tmp_path_factory.getbasetemp() / synthetic_root_name(data)  # the name data_root_for gives it
    if not (root / SYNTHETIC_VERSION / "_complete.json").is_file():
        generate(root, scenes=2, seed=0, image_width=64, image_height=36, workers=1, progress=False)
    return root, SYNTHETIC_VERSION
