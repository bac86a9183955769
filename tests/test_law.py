"""LAW, the alignment head and the objective (model/law.py), presets and the inference export."""

from __future__ import annotations

import math

import pytest
import torch

from model.errors import InputError
from model.export import export_inference_model, inference_state, load_inference_model
from model.law import (
    LAW,
    AlignmentHead,
    FramePairTargets,
    LossWeights,
    build_model,
    cosine_distance,
    objective_from_latents,
    offsets_to_waypoints,
    select_command,
    trajectory_l1,
    training_objective,
    waypoints_to_offsets,
    world_model_mse,
)
from model.presets import PRESETS, architecture, check_input_size

H, W = 32, 48  # tiny test images
TEXT_DIM = 12


def _images(batch: int, h: int = H, w: int = W, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, 6, h, w, 3), dtype=torch.uint8, generator=g)


def _targets(batch: int, text_dim: int | None = TEXT_DIM, seed: int = 0) -> FramePairTargets:
    g = torch.Generator().manual_seed(seed)
    z = lambda: torch.nn.functional.normalize(torch.randn(batch, text_dim, generator=g), dim=-1)  # noqa: E731
    return FramePairTargets(
        command=torch.randint(0, 3, (batch,), generator=g),
        ego_future=torch.randn(batch, 6, 2, generator=g).cumsum(1),
        ego_future_mask=torch.ones(batch, 6, dtype=torch.bool),
        target_command=torch.randint(0, 3, (batch,), generator=g),
        target_ego_future=torch.randn(batch, 6, 2, generator=g).cumsum(1),
        target_ego_future_mask=torch.ones(batch, 6, dtype=torch.bool),
        scene_embedding=z() if text_dim else None,
        target_scene_embedding=z() if text_dim else None,
    )


def _model(text_dim: int | None = TEXT_DIM, seed: int = 0, preset: str = "tiny"):
    torch.manual_seed(seed)
    return build_model(architecture(preset), H, W, text_dim)


def test_shapes_of_latents_and_waypoints():
    model = _model()
    arch = model.law.arch
    latents = model.law.vision_encoder(_images(3))
    assert latents.shape == (3, 6 * arch.queries_per_camera, arch.latent_dim)
    waypoints = model.law(_images(3), torch.tensor([0, 1, 2]))
    assert waypoints.shape == (3, 6, 2)
    assert model.alignment_head(latents).shape == (3, TEXT_DIM)


def test_ground_truth_command_selects_one_of_three_outputs():
    per_command = torch.randn(4, 6, 3, 2)
    command = torch.tensor([2, 0, 1, 2])
    chosen = select_command(per_command, command)
    for b in range(4):
        assert torch.equal(chosen[b], per_command[b, :, command[b]])


def test_waypoints_are_cumulative_offsets_and_masks_follow_both_ends():
    offsets = torch.randn(2, 6, 2)
    waypoints = offsets_to_waypoints(offsets)
    mask = torch.tensor([[1, 1, 1, 1, 1, 1], [1, 1, 1, 0, 0, 0]], dtype=torch.bool)
    back, known = waypoints_to_offsets(waypoints, mask)
    assert torch.allclose(back, offsets, atol=1e-6)
    assert known.tolist() == mask.tolist()


def test_trajectory_l1_ignores_masked_steps():
    pred = torch.randn(2, 6, 2)
    gt = torch.randn(2, 6, 2).cumsum(1)
    mask = torch.tensor([[1, 1, 1, 1, 0, 0], [1] * 6], dtype=torch.bool)
    total, count = trajectory_l1(pred, gt, mask)
    assert count.item() == (4 + 6) * 2
    gt_changed = gt.clone()
    gt_changed[0, 4:] += 100.0
    assert torch.allclose(trajectory_l1(pred, gt_changed, mask)[0], total)
    gt_changed[0, 3] += 1.0  # a known step does count
    assert not torch.allclose(trajectory_l1(pred, gt_changed, mask)[0], total)


def test_cosine_distance_is_one_minus_cosine():
    a = torch.tensor([[1.0, 0.0], [1.0, 0.0], [2.0, 2.0]])
    b = torch.tensor([[0.0, 3.0], [-1.0, 0.0], [1.0, 1.0]])
    per_row = [1.0, 2.0, 0.0]
    assert cosine_distance(a, b).item() == pytest.approx(sum(per_row) / 3, abs=1e-6)


def test_world_model_target_is_detached():
    model = _model()
    latents = model.law.vision_encoder(_images(2))
    future = model.law.vision_encoder(_images(2, seed=1)).detach().requires_grad_(True)
    loss = world_model_mse(model.law.predict_future_latents(latents, torch.randn(2, 6, 2)), future)
    loss.backward()
    assert future.grad is None


def test_world_model_gradient_reaches_waypoints_and_encoder():
    """W_t is not detached: L_WM trains D_wp and E_vis through the action-aware latents."""
    model = _model()
    terms = training_objective(model, _images(2), _images(2, seed=1), _targets(2), LossWeights(trajectory=0.0))
    terms.world_model.backward()
    assert model.law.waypoint_decoder.head[0].weight.grad.abs().sum() > 0
    assert model.law.vision_encoder.backbone.layers[0].weight.grad.abs().sum() > 0


def test_total_loss_is_law_plus_weighted_alignment_terms():
    model = _model()
    weights = LossWeights(trajectory=1.0, world_model=0.2, scene_graph=0.3, temporal=0.7)
    terms = training_objective(model, _images(2), _images(2, seed=1), _targets(2), weights)
    expected = terms.trajectory + 0.2 * terms.world_model + 0.3 * terms.scene_graph + 0.7 * terms.temporal
    assert terms.total.item() == pytest.approx(expected.item(), rel=1e-6)
    without = training_objective(model, _images(2), _images(2, seed=1), _targets(2), LossWeights())
    assert without.total.item() == pytest.approx((terms.trajectory + 0.2 * terms.world_model).item(), rel=1e-6)


def test_scene_graph_loss_uses_frame_t_and_temporal_loss_uses_frame_t_plus_1():
    model = _model().eval()
    images, target_images, targets = _images(2), _images(2, seed=1), _targets(2)
    latents = model.law.vision_encoder(images)
    future = model.law.vision_encoder(target_images)
    terms = objective_from_latents(model, latents, future, targets, LossWeights(scene_graph=1, temporal=1))
    head = model.alignment_head
    assert terms.scene_graph.item() == pytest.approx(cosine_distance(head(latents), targets.scene_embedding).item())
    offsets = model.law.plan_offsets(latents, targets.command)
    predicted = model.law.predict_future_latents(latents, offsets)
    assert terms.temporal.item() == pytest.approx(
        cosine_distance(head(predicted), targets.target_scene_embedding).item(), rel=1e-6
    )
    # z_{t+1} alone moves L_temp, not L_SG.
    swapped = FramePairTargets(**{**targets.__dict__, "target_scene_embedding": -targets.target_scene_embedding})
    other = objective_from_latents(model, latents, future, swapped, LossWeights(scene_graph=1, temporal=1))
    assert other.scene_graph.item() == pytest.approx(terms.scene_graph.item())
    assert other.temporal.item() != pytest.approx(terms.temporal.item())


def test_zero_weight_alignment_terms_leave_the_gradient_alone():
    model = _model()
    terms = training_objective(model, _images(2), _images(2, seed=1), _targets(2), LossWeights())
    terms.total.backward()
    assert all(p.grad is None for p in model.alignment_head.parameters())


def test_huge_lambda_gives_a_non_finite_loss():
    model = _model()
    terms = training_objective(model, _images(2), _images(2, seed=1), _targets(2), LossWeights(scene_graph=1e39))
    assert not math.isfinite(terms.total.item())


def test_law_initialisation_does_not_depend_on_the_target():
    with_head, without_head = _model(TEXT_DIM), _model(None)
    assert without_head.alignment_head is None
    a, b = with_head.law.state_dict(), without_head.law.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_tiny_preset_fits_a_batch():
    model = _model()
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-2)
    images, target_images, targets = _images(4), _images(4, seed=1), _targets(4)
    losses = []
    for _ in range(40):
        optimiser.zero_grad()
        terms = training_objective(model, images, target_images, targets, LossWeights(scene_graph=0.1, temporal=0.1))
        terms.total.backward()
        optimiser.step()
        losses.append(terms.total.item())
    assert losses[-1] < 0.5 * losses[0]


def test_exported_model_is_law_alone_with_identical_waypoints(tmp_path):
    model = _model().eval()
    images, command = _images(3), torch.tensor([0, 1, 2])
    with torch.no_grad():
        attached = model.law(images, command)
    path = export_inference_model(model, tmp_path / "model.pt")
    raw = torch.load(path, weights_only=True)
    keys = list(raw["state_dict"])
    assert keys and not any("alignment" in k for k in keys)
    head_shapes = {tuple(p.shape) for p in model.alignment_head.parameters()}
    assert not any(tuple(v.shape) == s for v in raw["state_dict"].values() for s in head_shapes if len(s) == 2 and TEXT_DIM in s)
    assert set(keys) == set(LAW(model.law.arch, H, W).state_dict())
    loaded = load_inference_model(path)
    assert isinstance(loaded, LAW) and not any(isinstance(m, AlignmentHead) for m in loaded.modules())
    with torch.no_grad():
        assert torch.equal(loaded(images, command), attached)
    # Detaching the head from the training model changes nothing either.
    model.alignment_head = None
    with torch.no_grad():
        assert torch.equal(model.law(images, command), attached)
    assert inference_state(model)["state_dict"].keys() == raw["state_dict"].keys()


def test_loading_a_foreign_file_is_an_input_error(tmp_path):
    bad = tmp_path / "bad.pt"
    torch.save({"format": "something-else"}, bad)
    with pytest.raises(InputError, match="not an exported LAW model"):
        load_inference_model(bad)
    with pytest.raises(InputError, match="no exported model"):
        load_inference_model(tmp_path / "missing.pt")


def test_presets_and_input_size():
    assert set(PRESETS) == {"tiny", "small", "paper"}
    with pytest.raises(InputError, match="unknown preset"):
        architecture("huge")
    check_input_size(architecture("small"), 112, 64)
    with pytest.raises(InputError, match="image_width=640"):
        check_input_size(architecture("paper"), 112, 64)


def test_paper_preset_has_law_sizes():
    torch.manual_seed(0)
    law = LAW(architecture("paper"), 384, 640)
    enc = law.vision_encoder
    assert (enc.token_rows, enc.token_cols) == (12, 20)  # LAW's 12x20 map per camera
    assert enc.num_latents == 36 and enc.projection.out_features == 256
    assert enc.backbone.out_channels == 768  # Swin-T's stage 4


def test_resnet50_stays_an_option_for_the_paper_preset():
    from model.config import ModelConfig
    from model.presets import resolve_architecture

    arch = resolve_architecture(ModelConfig(preset="paper", backbone="resnet50"))
    law = LAW(arch, 384, 640)
    enc = law.vision_encoder
    assert (enc.token_rows, enc.token_cols) == (12, 20) and enc.backbone.out_channels == 2048
    n_backbone = sum(p.numel() for p in enc.backbone.parameters())
    assert 23_000_000 < n_backbone < 24_000_000  # ResNet-50 without its classifier: 23.5 M


@pytest.mark.slow
def test_paper_preset_forward_backward_on_cpu_at_batch_1():
    # The paper's architecture (Swin-T, its widths and depths) at half its image side, 192 x 320
    # instead of 384 x 640: every layer and the padding of sizes that are not a multiple of the
    # window run, at a quarter of the compute (minutes on a 2-core CI machine otherwise).
    torch.manual_seed(0)
    h, w = 192, 320
    model = build_model(architecture("paper"), h, w, 384)
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (1, 6, h, w, 3), dtype=torch.uint8, generator=g)
    targets = _targets(1, text_dim=384)
    calibration = _calibration(1, h, w)
    terms = training_objective(model, images, images, targets, LossWeights(scene_graph=0.1, temporal=0.1),
                               calibration, calibration)
    terms.total.backward()
    assert math.isfinite(terms.total.item())
    assert model.law.vision_encoder.backbone.patch_embed.proj.weight.grad.abs().sum() > 0
    assert model.alignment_head.mlp[0].weight.grad.abs().sum() > 0


def test_compact_stem_folds_the_normalisation_exactly():
    """Raw pixels through the folded stem give what normalised pixels through the plain conv give."""
    from model.law import IMAGENET_MEAN, IMAGENET_STD

    torch.manual_seed(0)
    backbone = _model(preset="small").law.vision_encoder.backbone.eval()
    pixels = torch.randint(0, 256, (2, 3, 64, 112)).float()
    normalised = (pixels - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    with torch.no_grad():
        expected = backbone.layers(normalised)
        torch.testing.assert_close(backbone(pixels), expected, rtol=1e-4, atol=1e-4)


def _calibration(batch: int, h: int = H, w: int = W, seed: int = 0):
    from model.petr_position import CameraCalibration

    g = torch.Generator().manual_seed(seed)
    k = torch.tensor([[w * 0.8, 0.0, w / 2], [0.0, w * 0.8, h / 2], [0.0, 0.0, 1.0]])
    to_ego = torch.eye(4).repeat(batch, 6, 1, 1)
    to_ego[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    to_ego[..., :3, 3] = torch.randn(batch, 6, 3, generator=g)
    return CameraCalibration(k.repeat(batch, 6, 1, 1), to_ego)


def test_petr3d_position_embedding_reads_the_calibration():
    from dataclasses import replace

    torch.manual_seed(0)
    law = LAW(replace(architecture("tiny"), position_embedding="petr3d"), H, W).eval()
    images = _images(2)
    with torch.no_grad():
        a = law.vision_encoder(images, _calibration(2, seed=0))
        b = law.vision_encoder(images, _calibration(2, seed=1))
    assert a.shape == (2, 6, 16) and not torch.allclose(a, b)
    with pytest.raises(InputError, match="needs each camera's calibration"):
        law.vision_encoder(images)
    assert architecture("paper").position_embedding == "petr3d" and architecture("small").position_embedding == "learned"


def test_bottom_padding_is_zero_after_normalisation():
    torch.manual_seed(0)
    law = LAW(architecture("tiny"), H, W, content_height=H - 8).eval()
    images = _images(2)
    other = images.clone()
    other[:, :, H - 8 :] = torch.randint(0, 256, other[:, :, H - 8 :].shape, dtype=torch.uint8)
    with torch.no_grad():
        assert torch.equal(law.vision_encoder(images), law.vision_encoder(other))
        # What the padded rows hold is 0 in normalised units, not black or any other colour.
        mean = torch.tensor([123.675, 116.28, 103.53]).round().to(torch.uint8)
        grey = images.clone()
        grey[:, :, H - 8 :] = mean
        full = LAW(architecture("tiny"), H, W).eval()
        full.load_state_dict(law.state_dict())
        assert torch.allclose(full.vision_encoder(grey), law.vision_encoder(images), atol=2e-2)
    exported = inference_state(law)
    assert exported["content_height"] == H - 8
