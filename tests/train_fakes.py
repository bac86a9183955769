"""A small in-memory stand-in for model.data.cache.PreparedCache (the documented interface)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from model.data.records import Box, command_from_future


class FakeCache:
    """`scenes` scenes of `frames_per_scene` keyframes; the last quarter of the scenes is val.

    Each scene drives at its own speed and its images are as bright as it is fast, so a model
    can learn the plan from the pixels.
    """

    def __init__(self, root: Path, *, scenes: int = 4, frames_per_scene: int = 8, height: int = 32,
                 width: int = 48, horizon: int = 3, agents: int = 2, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.key = f"fake-{seed}"
        self.build_id = f"fake-build-{seed}"
        n = scenes * frames_per_scene
        self.n = n
        speed = rng.uniform(0.0, 10.0, scenes)  # m/s per scene
        turn = rng.uniform(-0.6, 0.6, scenes)  # lateral m per step^2
        steps = np.arange(1, 7)
        images = rng.integers(0, 60, (n, 6, height, width, 3), dtype=np.uint8)
        ego_future = np.zeros((n, 6, 2), np.float32)
        mask = np.zeros((n, 6), bool)
        target_index = np.arange(n, dtype=np.int64)
        split = []
        for s in range(scenes):
            for k in range(frames_per_scene):
                i = s * frames_per_scene + k
                images[i] += np.uint8(speed[s] * 19)
                ego_future[i, :, 0] = speed[s] * 0.5 * steps
                ego_future[i, :, 1] = turn[s] * steps**2 / 6
                mask[i] = steps <= frames_per_scene - 1 - k
                if k + horizon < frames_per_scene:
                    target_index[i] = i + horizon
                split.append("val" if s >= scenes - max(1, scenes // 4) else "train")
        ego_future[~mask] = 0.0
        self.images = images
        self.ego_future = ego_future
        self.ego_future_mask = mask
        self.ego_future_valid = mask.all(axis=1)
        self.command = np.array([command_from_future(f, m) for f, m in zip(ego_future, mask)], dtype=np.int64)
        self.target_index = target_index
        self.agent_boxes = np.zeros((n, agents, 6, 5), np.float32)
        self.agent_boxes[..., 0] = rng.uniform(-10, 30, (n, agents, 1))
        self.agent_boxes[..., 1] = rng.uniform(-6, 6, (n, agents, 1))
        self.agent_boxes[..., 2] = 4.5
        self.agent_boxes[..., 3] = 1.9
        self.agent_mask = rng.random((n, agents, 6)) < 0.8
        self._split = np.array(split)
        # A forward camera rig (the fake world has no geometry; petr3d runs need a calibration).
        self.intrinsics = np.tile(np.array([[width * 0.8, 0, width / 2], [0, width * 0.8, height / 2], [0, 0, 1]],
                                           np.float32), (n, 6, 1, 1))
        self.camera_to_ego = np.tile(np.eye(4, dtype=np.float32), (n, 6, 1, 1))
        self.camera_to_ego[..., :3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)
        self.image_content_height = height
        self._boxes = [self._make_boxes(rng, i) for i in range(n)]

    @staticmethod
    def _make_boxes(rng: np.random.Generator, i: int) -> list[Box]:
        out = []
        for j in range(int(rng.integers(0, 4))):
            out.append(Box(
                instance_token=f"inst-{i}-{j}", category="vehicle.car", detection_class="car",
                x=float(rng.uniform(-20, 30)), y=float(rng.uniform(-8, 8)), z=0.0, length=4.5, width=1.9,
                height=1.6, yaw=float(rng.uniform(-3, 3)), vx=float(rng.uniform(0, 5)), vy=0.0,
                attributes=("vehicle.moving",), visibility=4, num_lidar_pts=10,
            ))
        return out

    def indices(self, split: str) -> np.ndarray:
        return np.flatnonzero(self._split == split).astype(np.int64)

    def boxes(self, i: int) -> list[Box]:
        return list(self._boxes[i])

    def sample_token(self, i: int) -> str:
        return f"sample-{i}"


def fake_embeddings(n: int, dim: int = 8, seed: int = 0) -> np.ndarray:
    z = np.random.default_rng(seed).normal(size=(n, dim)).astype(np.float32)
    return z / np.linalg.norm(z, axis=1, keepdims=True)
