"""Depth-aware sampling (``ModelConfig.depth_bins``): the depth gate, the gated samplers against their reference,
the LiDAR depth targets, and a depth model through the traced and ONNX Runtime fast paths."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from gem_core.backbone import FrameFeatures
from gem_core.config import SMALL, SMALL_DEPTH, ModelConfig
from gem_core.geometry import make_transform
from gem_core.losses import depth_cross_entropy, lidar_depth_targets
from gem_core.model import GEM, GEMInput
from gem_core.refiner import (depth_gate, project_to_frame, sample_image_features, sample_image_features_reference,
                              sample_visible_features)
from gem_core.train import keyframe_depth_loss

DEPTH = replace(SMALL_DEPTH, num_gaussians=128, num_latents=16, image_size=(64, 96))


def _depth_model(cfg: ModelConfig = DEPTH) -> GEM:
    """A depth model whose depth head and gate map are not at their (neutral) initialisation."""
    torch.manual_seed(0)
    model = GEM(cfg).eval()
    with torch.no_grad():
        model.encoder.depth_head[-1].weight.normal_(0.0, 0.2)
        for block in model.blocks:
            block.sampler.gate_proj.weight.normal_(0.0, 0.5)
    return model


def _one_pixel_rig() -> tuple[torch.Tensor, torch.Tensor]:
    """One camera at the ego origin looking along +x (optical z = ego x), focal 50 px, principal point (48, 32)."""
    k = torch.tensor([[[50.0, 0.0, 48.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]]])
    # camera axes in the ego frame: x_cam = -y_ego, y_cam = -z_ego, z_cam = x_ego
    rot = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    return k, make_transform(rot, torch.zeros(3))[None]


def test_the_gate_is_the_depth_probability_at_the_points_depth() -> None:
    """A pixel certain of 10.5 m: a point there gets gate 1, half a bin off 1 (p = 0.5), a bin off 0, and so
    does a point outside the depth range or the image."""
    k, cam_to_ego = _one_pixel_rig()
    bins, lo, hi = 20, 0.0, 20.0                          # 1 m bins; bin 10 is centred at 10.5 m
    probs = torch.zeros(1, 1, bins, 8, 12)
    probs[..., 10, :, :] = 1.0
    pts = torch.tensor([[[10.5, 0.0, 0.0], [11.0, 0.0, 0.0], [11.5, 0.0, 0.0], [10.75, 0.0, 0.0],
                         [25.0, 0.0, 0.0], [10.5, 30.0, 0.0]]])
    grid, valid, depth = project_to_frame(pts, k[None], cam_to_ego[None], None, (64, 96), with_depth=True)
    torch.testing.assert_close(depth[0, 0, :4], pts[0, :4, 0])
    gate = depth_gate(probs, grid, depth, (lo, hi))[0, 0]
    expected = torch.tensor([1.0, 1.0, 0.0, 1.0, 0.0, 0.0])
    torch.testing.assert_close(gate, expected, atol=1e-5, rtol=0)
    assert not bool(valid[0, 0, 5])
    # Between bin centres the probability is linear: with the mass in bin 11 (centred at 11.5 m), 11.0 m gets
    # p = 0.5 -> gate 1, and 10.75 m gets p = 0.25 -> gate 0.5.
    probs2 = torch.zeros_like(probs)
    probs2[..., 11, :, :] = 1.0
    torch.testing.assert_close(depth_gate(probs2, grid, depth, (lo, hi))[0, 0, 1], torch.tensor(1.0))
    torch.testing.assert_close(depth_gate(probs2, grid, depth, (lo, hi))[0, 0, 3], torch.tensor(0.5),
                               atol=1e-5, rtol=0)


@pytest.mark.parametrize("b,n,s", [(1, 1, 5), (2, 3, 40)])
def test_gated_samplers_match_the_reference(b: int, n: int, s: int) -> None:
    gen = torch.Generator().manual_seed(b * 7 + n)
    levels = (torch.randn(b, n, 4, 6, 9, generator=gen, dtype=torch.float64) + 2.0,
              torch.randn(b, n, 4, 3, 5, generator=gen, dtype=torch.float64) + 2.0)
    feats = FrameFeatures(levels=levels, strides=(8, 16), image_size=(48, 72))
    grid = torch.rand(b, n, s, 2, generator=gen, dtype=torch.float64) * 2.2 - 1.1
    valid = torch.rand(b, n, s, generator=gen) > 0.3
    lw = torch.rand(b, s, 2, generator=gen, dtype=torch.float64).softmax(-1)
    gate = torch.rand(b, n, s, generator=gen, dtype=torch.float64)
    reference = sample_image_features_reference(feats, grid, valid, lw, gate)
    torch.testing.assert_close(sample_image_features(feats, grid, valid, lw, gate), reference)       # autograd path
    with torch.no_grad():
        torch.testing.assert_close(sample_image_features(feats, grid, valid, lw, gate), reference)   # visible pairs
        torch.testing.assert_close(sample_visible_features(feats, grid, valid, lw, gate), reference)
    # the gate really weights: all-ones is the ungated sampler, zeros give zeros
    torch.testing.assert_close(sample_image_features(feats, grid, valid, lw, torch.ones_like(gate)),
                               sample_image_features(feats, grid, valid, lw))
    assert float(sample_image_features(feats, grid, valid, lw, torch.zeros_like(gate)).abs().max()) == 0.0
    # gradients reach the gate (and so the depth head)
    g = gate.clone().requires_grad_()
    torch.autograd.gradcheck(lambda w: sample_image_features(feats, grid, valid, lw, w), (g,))


def test_lidar_depth_targets_take_the_nearest_point_of_each_cell() -> None:
    k, cam_to_ego = _one_pixel_rig()
    bins, rng = 20, (0.0, 20.0)
    # Two points on the optical axis (pixel (48, 32) -> stride-8 cell row 4, col 6) at 12.3 m and 7.25 m; one
    # 2 m to the left at 10 m (u = 48 - 10 = 38 -> col 4); one behind the camera; one beyond the range.
    pts = torch.tensor([[12.3, 0.0, 0.0], [7.25, 0.0, 0.0], [10.0, 2.0, 0.0], [-5.0, 0.0, 0.0], [30.0, 0.0, 0.0]])
    target, has = lidar_depth_targets(pts, k, cam_to_ego, (64, 96), 8, bins, rng)
    assert target.shape == (1, bins, 8, 12) and has.shape == (1, 8, 12)
    assert int(has.sum()) == 2 and bool(has[0, 4, 6]) and bool(has[0, 4, 4])
    # the nearer point wins; 7.25 m lies 0.75 of the way from bin 6's centre (6.5 m) to bin 7's
    axis = target[0, :, 4, 6]
    torch.testing.assert_close(axis[6], torch.tensor(0.25))
    torch.testing.assert_close(axis[7], torch.tensor(0.75))
    torch.testing.assert_close(target[0, :, 4, 4].sum(), torch.tensor(1.0))
    assert float(target[0, 9, 4, 4]) == pytest.approx(0.5) and float(target[0, 10, 4, 4]) == pytest.approx(0.5)
    assert float(target.sum()) == pytest.approx(2.0)
    # the loss is the cross-entropy at the cells with a target
    probs = torch.full((1, bins, 8, 12), 1.0 / bins)
    assert float(depth_cross_entropy(probs, target, has)) == pytest.approx(math.log(bins), rel=1e-5)


def test_a_depth_model_trains_its_head_from_lidar_and_stays_camera_only_at_inference() -> None:
    model = GEM(DEPTH)
    inp = GEMInput.example(DEPTH, seed=2)
    out = model(inp)
    depth = out.frame_features[-1].depth
    assert depth.shape == (1, DEPTH.num_cameras, DEPTH.depth_bins, 8, 12)
    torch.testing.assert_close(depth.sum(2), torch.ones(1, DEPTH.num_cameras, 8, 12))

    class _Batch:   # the fields keyframe_depth_loss reads
        lidar_points = [torch.tensor([[10.0, 0.0, 1.0], [20.0, 1.0, 0.5], [5.0, -3.0, 0.2]])]
        intrinsics, cam_to_ego = inp.intrinsics, inp.cam_to_ego

    loss = keyframe_depth_loss(model, _Batch, out)
    assert loss is not None and float(loss.detach()) == pytest.approx(math.log(DEPTH.depth_bins), rel=1e-4)  # uniform start
    loss.backward()
    assert float(model.encoder.depth_head[-1].weight.grad.abs().sum()) > 0
    # A model without a depth head has no depth loss, and its features carry no depth.
    plain = GEM(replace(SMALL, num_gaussians=64, num_latents=8, image_size=(64, 96)))
    assert keyframe_depth_loss(plain, _Batch, plain(inp)) is None
    # Features without depth are refused by a depth model, clearly.
    with torch.no_grad():
        feats = [replace(f, depth=None) for f in out.frame_features]
        with pytest.raises(ValueError, match="has no depth"):
            model(inp, features=feats)


def test_the_depth_distribution_changes_the_forecast_and_autograd_agrees_with_inference() -> None:
    model = _depth_model()
    inp = GEMInput.example(DEPTH, seed=4)
    with torch.no_grad():
        fast = model(inp)
        feats = list(fast.frame_features)
        flat = [replace(f, depth=torch.full_like(f.depth, 1.0 / DEPTH.depth_bins)) for f in feats]
        other = model(inp, features=flat)
    slow = model(inp)  # autograd sampler (every camera), eval-mode BatchNorm
    torch.testing.assert_close(slow.world.logits.detach(), fast.world.logits, atol=1e-4, rtol=1e-4)
    assert not torch.allclose(other.world.logits, fast.world.logits, atol=1e-3)


def test_traced_runtime_and_onnx_encoder_carry_the_depth() -> None:
    from gem_core.runtime import TracedStreamer

    model = _depth_model()
    traced = TracedStreamer(model)
    inp = GEMInput.example(DEPTH, speed=4.0, seed=9)
    with torch.inference_mode():
        feats = [traced.encode(inp.images[:, k]) for k in range(DEPTH.num_history)]
        eager = [model.encode(inp.images[:, k]) for k in range(DEPTH.num_history)]
        for a, b in zip(feats, eager):
            torch.testing.assert_close(a.depth, b.depth, atol=1e-5, rtol=1e-5)
        world, _ = traced.forward(inp, feats)
        ref = model(inp, features=eager)
    torch.testing.assert_close(world.logits, ref.world.logits, atol=1e-4, rtol=1e-4)
    pytest.importorskip("onnxruntime")
    from gem_core.ort_encoder import OnnxEncoder

    onnx = OnnxEncoder(model.encoder, DEPTH.num_cameras, DEPTH.image_size, threads=1)
    got = onnx.encode(inp.images[:, -1])
    torch.testing.assert_close(got.depth, eager[-1].depth, atol=1e-5, rtol=1e-4)
