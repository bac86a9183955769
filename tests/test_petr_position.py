"""The PETR-style 3D position embedding (model/petr_position.py)."""

from __future__ import annotations

import numpy as np
import torch

from model.petr_position import Petr3DPositionEmbedding, depth_bins, image_to_ego


def _camera(yaw_rad: float = 0.0):
    # A forward camera 1.5 m up: camera z (optical axis) along ego x, camera x along -y, camera y along -z.
    k = torch.tensor([[100.0, 0, 64], [0, 100.0, 32], [0, 0, 1]])
    axes = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # columns: camera x, y, z in ego
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    yaw = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=torch.float32)
    t = torch.eye(4)
    t[:3, :3] = yaw @ axes
    t[:3, 3] = torch.tensor([1.0, 0.0, 1.5])
    return k, t


def test_depth_bins_are_laws_linear_increasing_bins_to_61_2_m():
    d = depth_bins()
    assert d.shape == (64,) and d[0] == 0 and torch.all(d[1:] > d[:-1])
    assert torch.isclose(d[-1], torch.tensor(61.2 * 63 * 64 / (64 * 65)))
    steps = d[1:] - d[:-1]
    assert torch.allclose(steps[1:] - steps[:-1], torch.full((62,), 2 * 61.2 / (64 * 65)), atol=1e-5)


def test_image_to_ego_takes_the_principal_ray_along_the_optical_axis():
    k, t = _camera()
    to_ego = image_to_ego(k, t)
    point = to_ego @ torch.tensor([64.0 * 10, 32.0 * 10, 10.0, 1.0])  # the principal point at 10 m
    assert torch.allclose(point[:3], torch.tensor([11.0, 0.0, 1.5]), atol=1e-4)


def test_embedding_follows_the_calibration():
    torch.manual_seed(0)
    pe = Petr3DPositionEmbedding(rows=2, cols=4, stride=16, dim=8)
    k, t = _camera()
    _, t_turned = _camera(yaw_rad=np.pi / 2)
    intrinsics = k.expand(1, 2, 3, 3)
    out = pe(intrinsics, torch.stack([t, t])[None])
    assert out.shape == (1, 2, 8, 8)
    assert torch.equal(out[0, 0], out[0, 1])  # same camera, same embedding
    turned = pe(intrinsics, torch.stack([t, t_turned])[None])
    assert not torch.allclose(turned[0, 0], turned[0, 1])  # a turned camera sees other rays
