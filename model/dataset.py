"""(frame t, frame t+1) pairs from the prepared cache, as batches of tensors.

A sample is one frame t of a split together with its world-model target frame t+1
(`cache.target_index`, the frame itself when the target lies outside the scene). Images stay
uint8 as the cache holds them (the model normalises them); a batch is gathered straight from
the memory-mapped cache in the calling process, so no DataLoader workers compete with the
training threads for cores. `FramePairDataset` is still a torch Dataset (`__getitem__`) for
callers that want one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from model.law import FramePairTargets
from model.petr_position import CameraCalibration


@dataclass
class FramePairBatch:
    frame_index: np.ndarray  # int64 [B] absolute cache indices of frame t
    images: Tensor  # uint8 [B, 6, H, W, 3], frame t
    target_images: Tensor  # uint8 [B, 6, H, W, 3], frame t+1
    targets: FramePairTargets
    calibration: CameraCalibration | None = None  # frame t's cameras
    target_calibration: CameraCalibration | None = None  # frame t+1's

    def __len__(self) -> int:
        return len(self.frame_index)


def _slice(calibration: CameraCalibration, part: slice) -> CameraCalibration:
    return CameraCalibration(calibration.intrinsics[part], calibration.camera_to_ego[part])


def gather_rows(array: np.ndarray, index: np.ndarray) -> np.ndarray:
    """array[index] for a memmap, reading each distinct row once and in file order."""
    unique, inverse = np.unique(index, return_inverse=True)
    rows = np.asarray(array[unique])
    return rows[inverse]


class FramePairDataset(torch.utils.data.Dataset):
    """Samples over `frame_indices` of a prepared cache; `embeddings` is z per frame [N, D] or None."""

    def __init__(self, cache: Any, frame_indices: np.ndarray, embeddings: np.ndarray | None = None):
        self.cache = cache
        self.frame_indices = np.asarray(frame_indices, dtype=np.int64)
        self.embeddings = embeddings
        if embeddings is not None and len(embeddings) != cache.n:
            raise ValueError(f"embeddings hold {len(embeddings)} rows for a cache of {cache.n} frames")

    def __len__(self) -> int:
        return len(self.frame_indices)

    def __getitem__(self, position: int) -> dict[str, Tensor]:
        batch = self.batch(np.array([position]))
        out = {"images": batch.images[0], "target_images": batch.target_images[0]}
        for name, value in batch.targets.__dict__.items():
            if value is not None:
                out[name] = value[0]
        return out

    def targets(self, positions: np.ndarray) -> FramePairTargets:
        """The supervision of the samples at `positions`, without their images."""
        cache = self.cache
        frames = self.frame_indices[np.asarray(positions, dtype=np.int64)]
        target_frames = np.asarray(cache.target_index)[frames]

        def rows(array: Any, index: np.ndarray, dtype: Any) -> Tensor:
            return torch.from_numpy(gather_rows(array, index).astype(dtype, copy=False))

        z = self.embeddings
        return FramePairTargets(
            command=rows(cache.command, frames, np.int64),
            ego_future=rows(cache.ego_future, frames, np.float32),
            ego_future_mask=rows(cache.ego_future_mask, frames, bool),
            target_command=rows(cache.command, target_frames, np.int64),
            target_ego_future=rows(cache.ego_future, target_frames, np.float32),
            target_ego_future_mask=rows(cache.ego_future_mask, target_frames, bool),
            scene_embedding=None if z is None else rows(z, frames, np.float32),
            target_scene_embedding=None if z is None else rows(z, target_frames, np.float32),
        )

    def batch(self, positions: np.ndarray) -> FramePairBatch:
        positions = np.asarray(positions, dtype=np.int64)
        frames = self.frame_indices[positions]
        target_frames = np.asarray(self.cache.target_index)[frames]
        # One read of the memmap for both frames of every pair (neighbours share frames).
        images = torch.from_numpy(gather_rows(self.cache.images, np.concatenate([frames, target_frames])))
        b = len(frames)
        calibration = frame_calibration(self.cache, np.concatenate([frames, target_frames]))
        return FramePairBatch(frames, images[:b], images[b:], self.targets(positions),
                              _slice(calibration, slice(0, b)), _slice(calibration, slice(b, None)))


def frame_images(cache: Any, frames: np.ndarray) -> Tensor:
    """uint8 images of single frames [n, 6, H, W, 3] (evaluation: the current frame only)."""
    return torch.from_numpy(gather_rows(cache.images, np.asarray(frames, dtype=np.int64)))


def frame_calibration(cache: Any, frames: np.ndarray) -> CameraCalibration:
    """The cameras' calibration of frames [n, 6, 3, 3] and [n, 6, 4, 4]."""
    frames = np.asarray(frames, dtype=np.int64)
    return CameraCalibration(torch.from_numpy(np.asarray(cache.intrinsics)[frames].astype(np.float32)),
                             torch.from_numpy(np.asarray(cache.camera_to_ego)[frames].astype(np.float32)))
