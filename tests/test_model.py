"""Tests of the GEM network: backbone layout, sampler vs its reference, heads, full forward/backward."""

from __future__ import annotations

import math
import time
from dataclasses import replace

import pytest
import torch

from gem_core.backbone import FrameFeatures, ResNet, _cpu_has, encoder_inference_dtype
from gem_core.classes import DYNAMIC_CLASSES
from gem_core.config import PAPER, SMALL
from gem_core.geometry import invert_transform, make_transform, quat_wxyz_from_yaw, transform_points
from gem_core.heads import dynamic_weight, ego_induced_velocity, plan_pose_at
from gem_core.model import GEM, GEMInput
from gem_core.refiner import (project_to_frame, sample_image_features, sample_image_features_reference,
                              sample_visible_features)

TINY = (64, 96)  # (H, W) image size for the fast tests
# SMALL with fewer Gaussians/latents so that the many small tests stay fast on 2 shared cores.
FAST = replace(SMALL, num_gaussians=256, num_latents=16)
FEW_CAMERAS = replace(FAST, num_cameras=2)  # for tests that build several models


@pytest.fixture(scope="module")
def fast_model() -> GEM:
    torch.manual_seed(0)
    return GEM(FAST)


def _expected_resnet_keys(depth: int) -> list[str]:
    """State-dict keys of torchvision.models.resnet{depth}, written out from torchvision's layout."""
    bottleneck = depth == 50
    counts = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3), 50: (3, 4, 6, 3)}[depth]
    bn = ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]
    keys = ["conv1.weight"] + [f"bn1.{k}" for k in bn]
    for stage, count in enumerate(counts, start=1):
        for j in range(count):
            prefix = f"layer{stage}.{j}"
            for c in range(1, 4 if bottleneck else 3):
                keys.append(f"{prefix}.conv{c}.weight")
                keys += [f"{prefix}.bn{c}.{k}" for k in bn]
            if j == 0 and (stage > 1 or bottleneck):
                keys.append(f"{prefix}.downsample.0.weight")
                keys += [f"{prefix}.downsample.1.{k}" for k in bn]
    return keys + ["fc.weight", "fc.bias"]


@pytest.mark.parametrize("depth", [18, 34, 50])
def test_resnet_has_torchvision_keys(depth: int) -> None:
    state = ResNet(depth).state_dict()
    assert sorted(state) == sorted(_expected_resnet_keys(depth))
    assert "layer1.0.conv1.weight" in state and "bn1.running_mean" in state
    if depth == 50:
        assert "layer4.2.bn3.weight" in state and tuple(state["fc.weight"].shape) == (1000, 2048)
        assert tuple(state["layer1.0.downsample.0.weight"].shape) == (256, 64, 1, 1)


@pytest.mark.parametrize("depth", [18, 50])
def test_resnet_state_dict_round_trips_strictly(depth: int, tmp_path) -> None:
    net = ResNet(depth)
    with torch.no_grad():  # the convolutions are already random; make the BatchNorm entries distinct too
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.running_mean.normal_()
                m.running_var.uniform_(0.5, 2.0)
                m.num_batches_tracked.fill_(7)
    path = tmp_path / f"resnet{depth}.pth"
    torch.save(net.state_dict(), path)
    other = ResNet(depth)
    other.load_pretrained(path)
    for k, v in net.state_dict().items():
        torch.testing.assert_close(other.state_dict()[k], v)


def test_resnet_load_rejects_wrong_depth_and_missing_file(tmp_path) -> None:
    path = tmp_path / "r18.pth"
    torch.save(ResNet(18).state_dict(), path)
    with pytest.raises(ValueError, match="r18.pth"):
        ResNet(34).load_pretrained(path)
    with pytest.raises(FileNotFoundError, match="nothing.pth"):
        ResNet(18).load_pretrained(tmp_path / "nothing.pth")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("b,n,s", [(1, 1, 5), (2, 3, 7), (1, 6, 300)])
def test_visible_pair_sampler_matches_reference(b: int, n: int, s: int, dtype: torch.dtype) -> None:
    """The inference sampler (only the cameras that see a point) against the per-camera loop, with points on and
    past every image edge, where a tap must read zero padding and never the neighbouring camera's pixels."""
    gen = torch.Generator().manual_seed(b * 100 + n + s)
    levels = (torch.randn(b, n, 4, 6, 9, generator=gen, dtype=dtype) + 3.0,   # no zero-mean cancellation
              torch.randn(b, n, 4, 3, 5, generator=gen, dtype=dtype) + 3.0)
    feats = FrameFeatures(levels=levels, strides=(8, 16), image_size=(48, 72))
    grid = torch.rand(b, n, s, 2, generator=gen, dtype=dtype) * 2.4 - 1.2
    edges = torch.tensor([-1.0, -0.99, 0.97, 1.0, 1.1, -1.15], dtype=dtype)   # rows and columns at the borders
    grid[..., : len(edges), 1] = edges[: min(s, len(edges))]
    grid[..., -len(edges):, 0] = edges[-min(s, len(edges)):]
    valid = torch.rand(b, n, s, generator=gen) > 0.5
    level_weights = torch.rand(b, s, 2, generator=gen, dtype=dtype).softmax(-1)
    with torch.no_grad():
        fast = sample_image_features(feats, grid, valid, level_weights)        # dispatches to the visible pairs
    torch.testing.assert_close(fast, sample_visible_features(feats, grid, valid, level_weights))
    reference = sample_image_features_reference(feats, grid, valid, level_weights)
    tol = {} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(fast, reference, **tol)


@pytest.mark.parametrize("b,n,s", [(1, 1, 5), (2, 3, 7)])
def test_sampler_matches_reference(b: int, n: int, s: int) -> None:
    gen = torch.Generator().manual_seed(b * 10 + n)
    levels = (torch.randn(b, n, 4, 6, 9, generator=gen, dtype=torch.float64),
              torch.randn(b, n, 4, 3, 5, generator=gen, dtype=torch.float64))
    feats = FrameFeatures(levels=levels, strides=(8, 16), image_size=(48, 72))
    grid = torch.rand(b, n, s, 2, generator=gen, dtype=torch.float64) * 2.2 - 1.1
    valid = torch.rand(b, n, s, generator=gen) > 0.3
    level_weights = torch.rand(b, s, 2, generator=gen, dtype=torch.float64).softmax(-1)
    torch.testing.assert_close(sample_image_features(feats, grid, valid, level_weights),
                               sample_image_features_reference(feats, grid, valid, level_weights))
    # Gradients reach the features and the level weights alike.
    levels = tuple(x.clone().requires_grad_() for x in levels)
    lw = level_weights.clone().requires_grad_()
    fast = FrameFeatures(levels, (8, 16), (48, 72))
    torch.autograd.gradcheck(lambda a, c, w: sample_image_features(FrameFeatures((a, c), (8, 16), (48, 72)),
                                                                   grid, valid, w), (*fast.levels, lw))


def test_projection_of_the_example_rig() -> None:
    inp = GEMInput.example(FAST, image_size=TINY)
    # A point 10 m ahead at camera height is the image centre of the front camera only.
    pts = torch.tensor([[[10.0, 0.0, 1.6], [0.0, -10.0, 1.6]]])
    grid, valid = project_to_frame(pts, inp.intrinsics[:, -1], inp.cam_to_ego[:, -1], inp.ego_to_current[:, -1],
                                   TINY)
    torch.testing.assert_close(grid[0, 0, 0], torch.zeros(2), atol=1e-5, rtol=0)
    assert valid[0, :, 0].tolist() == [True] + [False] * 5
    # 10 m to the right is seen by the right-hand cameras, not the front one.
    assert not bool(valid[0, 0, 1]) and bool(valid[0, :, 1].any())
    # In the oldest frame (ego 2 s = 10 m behind), the point 10 m ahead of now is 20 m ahead.
    g_old, _ = project_to_frame(torch.tensor([[[10.0, 0.0, 2.6]]]), inp.intrinsics[:, 0], inp.cam_to_ego[:, 0],
                                inp.ego_to_current[:, 0], TINY)
    g_now, _ = project_to_frame(torch.tensor([[[10.0, 0.0, 2.6]]]), inp.intrinsics[:, -1], inp.cam_to_ego[:, -1],
                                inp.ego_to_current[:, -1], TINY)
    assert float(g_old[0, 0, 0, 1]) == pytest.approx(float(g_now[0, 0, 0, 1]) / 2, rel=1e-4)


def test_small_forward_shapes_and_finite(fast_model: GEM) -> None:
    inp = GEMInput.example(FAST, batch_size=2, image_size=TINY)
    fast_model.eval()
    with torch.no_grad():
        out = fast_model(inp)
    w, q = out.world, FAST.num_gaussians
    assert w.means.shape == (2, q, 3) and w.t_anchor.shape == (2, q) and w.logits.shape == (2, q, 18)
    assert w.scales.shape == (2, q, 3) and w.quats.shape == (2, q, 4) and w.sigma_t.shape == (2, q)
    assert out.waypoints.shape == (2, FAST.num_waypoints, 2) and out.ego_motion.shape == (2, 3)
    assert len(out.intermediate_worlds) == FAST.num_blocks - 1 and out.gaussian_features.shape == (2, q, 64)
    for name in ("means", "t_anchor", "vel_ego", "vel_dyn", "alpha", "scales", "quats", "sigma_t", "opacity",
                 "logits"):
        assert torch.isfinite(getattr(w, name)).all(), name
    lo, hi = FAST.scale_range
    assert (w.scales >= lo).all() and (w.scales <= hi).all()
    assert (w.sigma_t >= FAST.sigma_t_min).all() and ((w.opacity > 0) & (w.opacity < 1)).all()
    torch.testing.assert_close(w.quats.norm(dim=-1), torch.ones(2, q))
    assert (w.vel_dyn[..., 2] == 0).all() and (w.vel_ego[..., 2] == 0).all()
    g = FAST.grid
    assert (w.means[..., 0] > g.x_range[0]).all() and (w.means[..., 0] < g.x_range[1]).all()
    assert (w.t_anchor >= FAST.time_span[0]).all() and (w.t_anchor <= FAST.time_span[1]).all()
    sliced = w.slice_at(torch.tensor([[0.5, 3.0], [1.0, 2.0]]))
    assert sliced.means.shape == (2, 2, q, 3) and torch.isfinite(sliced.opacity).all()


def test_some_sampling_points_see_the_images(fast_model: GEM) -> None:
    """The refiner samples real image evidence: a good share of the projected points are valid."""
    inp = GEMInput.example(FAST, image_size=TINY)
    block = fast_model.blocks[0]
    low, high = block.low, block.high
    means = low[:3] + (high[:3] - low[:3]) * fast_model.anchor_logits.sigmoid()[None, :, :3]
    _, valid = project_to_frame(means, inp.intrinsics[:, -1], inp.cam_to_ego[:, -1], inp.ego_to_current[:, -1], TINY)
    share = valid.any(1).float().mean().item()
    assert 0.5 < share <= 1.0, share


def test_cached_and_uncached_forward_agree(fast_model: GEM) -> None:
    inp = GEMInput.example(FAST, image_size=TINY, seed=3)
    fast_model.eval()
    with torch.no_grad():
        full = fast_model(inp)
        cache = [fast_model.encode(inp.images[:, k]) for k in range(FAST.num_history)]
        cached = fast_model(inp, features=cache)
    for a, b in zip(full.frame_features, cache):
        for la, lb in zip(a.levels, b.levels):
            torch.testing.assert_close(la, lb, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.world.means, full.world.means, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.world.logits, full.world.logits, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.waypoints, full.waypoints, atol=1e-4, rtol=1e-4)


def test_encoder_precision_settings() -> None:
    assert encoder_inference_dtype("float32", "cpu") == torch.float32
    assert encoder_inference_dtype("auto", "cpu") == (torch.bfloat16 if _cpu_has("_is_amx_tile_supported")
                                                      else torch.float32)
    with pytest.raises(ValueError, match="one of"):
        encoder_inference_dtype("float16", "cpu")
    for setter in (GEM(FAST).encoder.set_inference_dtype, GEM(FAST).encoder.set_training_dtype):
        with pytest.raises(ValueError, match="torch.float32 or torch.bfloat16"):
            setter(torch.float16)


@pytest.mark.skipif(not (_cpu_has("_is_avx512_bf16_supported") or _cpu_has("_is_amx_tile_supported")),
                    reason="this CPU has no bf16 support")
def test_bfloat16_encoder_features_stay_close_and_float32() -> None:
    torch.manual_seed(0)
    model = GEM(FAST).eval()
    inp = GEMInput.example(FAST, image_size=TINY, seed=3)
    with torch.no_grad():
        ref = model.encode(inp.images[:, -1])
        model.encoder.set_inference_dtype(encoder_inference_dtype("bfloat16", "cpu"))
        low = model.encode(inp.images[:, -1])
    for a, b in zip(ref.levels, low.levels):
        assert b.dtype == torch.float32 and b.shape == a.shape and b.is_contiguous()
        rel = ((b - a).norm() / a.norm()).item()
        assert 0 < rel < 0.05, rel          # bf16 rounding: close, but not the float32 computation
    # Back to float32: the same features as before.
    model.encoder.set_inference_dtype(torch.float32)
    with torch.no_grad():
        again = model.encode(inp.images[:, -1])
    for a, b in zip(ref.levels, again.levels):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    # Train mode has its own setting: float32 by default (bit for bit the plain path), bf16 mixed precision
    # on request (float32 features out, gradients reach the float32 weights).
    model.encoder.set_inference_dtype(torch.bfloat16)
    model.train()
    plain = model.encode(inp.images[:, -1])
    model.encoder.set_training_dtype(torch.bfloat16)
    mixed = model.encode(inp.images[:, -1])
    for a, b in zip(plain.levels, mixed.levels):
        assert a.dtype == b.dtype == torch.float32
        assert 0 < ((b - a).norm() / a.norm()).item() < 0.05
    sum(lv.sum() for lv in mixed.levels).backward()
    grad = model.encoder.resnet.conv1.weight.grad
    assert grad is not None and grad.dtype == torch.float32 and torch.isfinite(grad).all()


def test_gradients_reach_backbone_refiner_and_heads_and_plan_is_detached() -> None:
    torch.manual_seed(1)
    model = GEM(FAST).train()
    inp = GEMInput.example(FAST, image_size=TINY)
    out = model(inp)
    # The planning loss trains the planning head only: no gradient path into the Gaussian features.
    upstream = [model.gaussian_embed, model.encoder.resnet.conv1.weight, model.blocks[-1].rectify[0].weight]
    plan_grads = torch.autograd.grad(out.waypoints.square().sum(), upstream + [model.planning_head.readout.mlp[-1].weight],
                                     allow_unused=True, retain_graph=True)
    assert all(g is None for g in plan_grads[:-1]) and float(plan_grads[-1].abs().sum()) > 0
    w = out.world
    occupancy_loss = (w.logits.logsumexp(-1) + w.opacity + w.scales.sum(-1) + w.velocity.sum(-1)
                      + w.sigma_t + w.means.sum(-1)).mean() + out.ego_motion.sum()
    occupancy_loss.backward()

    def grad_norm(p: torch.nn.Parameter) -> float:
        return 0.0 if p.grad is None else float(p.grad.abs().sum())

    assert grad_norm(model.encoder.resnet.conv1.weight) > 0
    assert grad_norm(model.encoder.fpn.lateral[0].weight) > 0
    assert grad_norm(model.blocks[0].sampler.offsets.weight) > 0
    assert grad_norm(model.blocks[0].sampler.mixing.generator.weight) > 0
    assert grad_norm(model.blocks[-1].interaction.latents) > 0
    assert grad_norm(model.blocks[-1].rectify[-1].weight) > 0
    assert grad_norm(model.gaussian_embed) > 0 and grad_norm(model.anchor_logits) > 0
    assert grad_norm(model.heads.semantic.weight) > 0 and grad_norm(model.heads.velocity.weight) > 0
    assert grad_norm(model.ego_motion_head.readout.mlp[-1].weight) > 0
    assert all(p.grad is None for p in model.planning_head.parameters())


def test_ego_induced_velocity_matches_rigid_motion() -> None:
    """A static point seen from an ego moving with (v_x, v_y, ω): finite difference of its coordinates."""
    torch.manual_seed(2)
    points = torch.randn(1, 50, 3, dtype=torch.float64) * 20
    motion = torch.tensor([[7.0, -1.5, 0.4]], dtype=torch.float64)
    dt = 1e-5
    # Ego pose after dt (in the current ego frame), first order in dt.
    yaw = motion[:, 2] * dt
    pose = make_transform(quat_wxyz_from_yaw(yaw), torch.cat([motion[:, :2] * dt, torch.zeros(1, 1, dtype=torch.float64)], -1))
    moved = transform_points(invert_transform(pose), points)
    expected = (moved - points) / dt
    got = ego_induced_velocity(points, motion)
    torch.testing.assert_close(got, expected, atol=1e-3, rtol=1e-4)
    # Off-axis points: a point to the left (+y) of a turning-left ego moves backwards faster... and sideways.
    p = torch.tensor([[[0.0, 10.0, 0.0]]], dtype=torch.float64)
    v = ego_induced_velocity(p, torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64))
    torch.testing.assert_close(v, torch.tensor([[[5.0, 0.0, 0.0]]], dtype=torch.float64))


def test_dynamic_weight_sums_dynamic_class_probabilities() -> None:
    logits = torch.randn(2, 7, 18)
    probs = logits.softmax(-1)
    expected = sum(probs[..., c] for c in DYNAMIC_CLASSES)
    torch.testing.assert_close(dynamic_weight(logits), expected)


def test_decoupled_velocity_composition_and_unified_mode() -> None:
    torch.manual_seed(4)
    inp = GEMInput.example(FEW_CAMERAS, image_size=TINY)
    decoupled = GEM(FEW_CAMERAS).eval()
    with torch.no_grad():
        out = decoupled(inp)
    w = out.world
    torch.testing.assert_close(w.vel_ego, ego_induced_velocity(w.means, out.ego_motion))
    torch.testing.assert_close(w.velocity, w.vel_ego + w.alpha[..., None] * w.vel_dyn)
    torch.testing.assert_close(w.alpha, dynamic_weight(w.logits))
    # Driving straight at 5 m/s: static primitives appear to move backwards at about 5 m/s.
    assert float(out.ego_motion[0, 0]) == pytest.approx(5.0, abs=2.0)

    unified_cfg = replace(FEW_CAMERAS, velocity_mode="unified")
    torch.manual_seed(4)
    unified = GEM(unified_cfg).eval()
    assert unified.ego_motion_head is None
    assert unified.num_parameters() < decoupled.num_parameters()
    with torch.no_grad():
        uout = unified(inp)
    assert uout.ego_motion is None
    assert (uout.world.vel_dyn == 0).all()
    torch.testing.assert_close(uout.world.velocity, uout.world.vel_ego)


def test_full4d_builds_and_slices() -> None:
    from gem_core.gaussians import FullGaussianWorld

    cfg = replace(FEW_CAMERAS, covariance="full4d")
    model = GEM(cfg).eval()
    inp = GEMInput.example(cfg, image_size=TINY)
    with torch.no_grad():
        out = model(inp)
    assert isinstance(out.world, FullGaussianWorld)
    assert out.world.means.shape == (1, cfg.num_gaussians, 4) and out.world.scales.shape == (1, cfg.num_gaussians, 4)
    sliced = out.world.slice_at(1.0)
    assert sliced.means.shape[-1] == 3 and torch.isfinite(sliced.opacity).all()


def test_lidar_anchor_initialisation() -> None:
    cfg = replace(FAST, anchor_init="lidar")
    model = GEM(cfg).eval()
    cloud = torch.tensor([[5.0, 1.0, 0.5], [-12.0, 3.0, 1.0], [100.0, 0.0, 0.0], [3.0, -7.5, 2.0]])
    u = model.initial_anchors(2, [cloud, None])
    means = model.anchor_low[:3] + (model.anchor_high[:3] - model.anchor_low[:3]) * u.sigmoid()[..., :3]
    torch.testing.assert_close(means[0, :3], cloud[[0, 1, 3]], atol=1e-3, rtol=0)  # out-of-grid point dropped
    torch.testing.assert_close(u[0, 3:], model.anchor_logits[3:])                # padded with random anchors
    torch.testing.assert_close(u[1], model.anchor_logits)                        # no cloud: all random
    inp = GEMInput.example(cfg, image_size=TINY)
    inp.lidar_points = [cloud]
    with torch.no_grad():
        assert torch.isfinite(model(inp).world.means).all()


def test_lidar_anchors_cover_the_scan_not_the_road_under_the_ego() -> None:
    """A dense scan (far more points than Q, most of them on the road near the ego, as a spinning LiDAR
    returns them) gives anchors spread over every region it reached: one per occupancy voxel (the mean of
    its points), round-robin over coarse cells, deterministic."""
    cfg = replace(FAST, anchor_init="lidar")               # Q = 256
    model = GEM(cfg).eval()
    gen = torch.Generator().manual_seed(0)
    road = torch.rand(20_000, 3, generator=gen) * torch.tensor([8.0, 8.0, 0.1]) + torch.tensor([-4.0, -4.0, 0.0])
    objects = torch.tensor([[20.0, 10.0, 1.0], [-30.0, 5.0, 2.0], [5.0, -35.0, 0.5]])
    far = objects.repeat_interleave(40, 0) + torch.rand(120, 3, generator=gen) * 0.3   # 40 returns each
    cloud = torch.cat([road, far, torch.tensor([[60.0, 0.0, 0.0]])])                   # + one outside the grid
    anchors = model.lidar_anchor_positions(cloud)
    assert anchors.shape == (256, 3)
    torch.testing.assert_close(model.lidar_anchor_positions(cloud), anchors)           # deterministic
    for obj in objects:                          # every distant object got an anchor, at its points' mean
        assert torch.cdist(obj[None] + 0.15, anchors).min() < 0.2
    near = (anchors[:, :2].abs() <= 4.0).all(-1)
    assert near.sum() <= 256 - 3                 # ... the every-k-th-point rule would have given it none
    every_kth = cloud[:-1][torch.arange(256) * 20_120 // 256]
    assert (every_kth[:, :2].abs() > 4.0).any(-1).sum() <= 1
    # one anchor per voxel: no two anchors share a 0.4 m voxel
    cells = ((anchors - model.anchor_low[:3]) / cfg.grid.voxel_size).floor()
    assert torch.unique(cells, dim=0).shape[0] == anchors.shape[0]
    u = model.initial_anchors(1, [cloud])
    means = model.anchor_low[:3] + (model.anchor_high[:3] - model.anchor_low[:3]) * u.sigmoid()[0, :, :3]
    torch.testing.assert_close(means, anchors, atol=2e-3, rtol=0)


def test_plan_pose_at_interpolates_from_the_origin() -> None:
    wp = torch.tensor([[[1.0, 0.0], [2.0, 1.0], [2.0, 2.0]]])
    torch.testing.assert_close(plan_pose_at(wp, 0.0), torch.tensor([[0.0, 0.0, 0.0]]))
    torch.testing.assert_close(plan_pose_at(wp, 0.25), torch.tensor([[0.5, 0.0, 0.0]]))
    torch.testing.assert_close(plan_pose_at(wp, 0.75), torch.tensor([[1.5, 0.5, math.pi / 4]]))
    torch.testing.assert_close(plan_pose_at(wp, 1.5), torch.tensor([[2.0, 2.0, math.pi / 2]]))
    with pytest.raises(ValueError, match="t must lie"):
        plan_pose_at(wp, 1.6)


def test_bad_input_names_the_field(fast_model: GEM) -> None:
    inp = GEMInput.example(FAST, image_size=TINY)
    inp.ego_history = inp.ego_history[:, :3]
    with pytest.raises(ValueError, match="ego_history"):
        fast_model(inp)
    as_bytes = GEMInput.example(FAST, image_size=TINY)
    as_bytes.images = (as_bytes.images * 255).to(torch.uint8)
    with pytest.raises(ValueError, match="float RGB"):
        fast_model(as_bytes)
    short = GEMInput.example(replace(FAST, num_history=3), image_size=TINY)
    with pytest.raises(ValueError, match="num_history"):
        fast_model(short)


@pytest.mark.slow
def test_paper_preset_builds_and_trains_one_step_at_reduced_size() -> None:
    """PAPER architecture (ResNet-50, D 256, 3 blocks, 5 frames) run at 64x176 pixels with Q reduced from
    25,600 to 512, M from 1,280 to 64 and 1 camera instead of 6, to keep this CPU test short."""
    torch.manual_seed(5)
    full = GEM(PAPER)
    n_params = full.num_parameters()
    print(f"PAPER parameters: {n_params:,}")
    assert 40e6 < n_params < 120e6
    cfg = replace(PAPER, num_gaussians=512, num_latents=64, num_cameras=1)
    model = GEM(cfg).train()
    # Only Q-sized tensors differ: the parameter count shrinks by exactly that.
    q_params = 4 + cfg.embed_dim
    m_params = cfg.num_blocks * cfg.embed_dim
    assert n_params - model.num_parameters() == (PAPER.num_gaussians - cfg.num_gaussians) * q_params \
        + (PAPER.num_latents - cfg.num_latents) * m_params
    inp = GEMInput.example(cfg, image_size=(64, 176))
    start = time.perf_counter()
    out = model(inp)
    loss = out.world.logits.logsumexp(-1).mean() + out.world.opacity.mean() + out.waypoints.square().mean()
    loss.backward()
    print(f"PAPER (reduced) forward+backward: {time.perf_counter() - start:.1f} s")
    assert torch.isfinite(loss)
    assert model.encoder.resnet.layer4[2].conv3.weight.grad is not None
    del full


def test_package_exports_resolve_and_import_without_ros() -> None:
    import subprocess
    import sys

    import gem_core

    for name in gem_core.__all__:
        assert getattr(gem_core, name) is not None, name
    code = ("import sys, gem_core; gem_core.GEM; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('rclpy', 'rosbags', 'sensor_msgs')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_sampler_checkpointing_gives_the_same_gradients() -> None:
    torch.manual_seed(6)
    plain = GEM(replace(FEW_CAMERAS, sampler_checkpointing=False)).eval()
    ckpt = GEM(replace(FEW_CAMERAS, sampler_checkpointing=True)).eval()
    ckpt.load_state_dict(plain.state_dict())
    inp = GEMInput.example(FEW_CAMERAS, image_size=TINY)
    for model in (plain, ckpt):
        w = model(inp).world
        (w.logits.logsumexp(-1).mean() + w.means.square().mean()).backward()
    for name in ("blocks.0.sampler.offsets.weight", "blocks.1.sampler.level_weights.weight",
                 "encoder.fpn.output.0.weight", "gaussian_embed"):
        torch.testing.assert_close(dict(ckpt.named_parameters())[name].grad, dict(plain.named_parameters())[name].grad,
                                   atol=1e-5, rtol=1e-4)


def test_untrained_plan_keeps_the_measured_velocity(fast_model: GEM) -> None:
    """The planning head's residuals start small around the constant-velocity prior (5 m/s straight)."""
    inp = GEMInput.example(FAST, image_size=TINY, speed=5.0)
    with torch.no_grad():
        wp = fast_model(inp).waypoints
    prior = torch.tensor([[2.5 * (k + 1), 0.0] for k in range(FAST.num_waypoints)])
    assert float((wp[0] - prior).norm(dim=-1).max()) < 5.0


def test_a_data_batch_works_directly(fast_model: GEM) -> None:
    from gem_core.data import Sample, collate_samples

    ex = GEMInput.example(FAST, batch_size=2, image_size=TINY, seed=7)
    k, grid = FAST.num_waypoints, (4, 4, 2)
    samples = [Sample(images=ex.images[i], intrinsics=ex.intrinsics[i], cam_to_ego=ex.cam_to_ego[i],
                      ego_to_current=ex.ego_to_current[i], frame_times=ex.frame_times[i], ego_state=ex.ego_state[i],
                      ego_history=ex.ego_history[i], future_times=torch.arange(1, k + 1) * 0.5,
                      future_labels=torch.full((k, *grid), 17), future_mask=torch.ones(k, *grid, dtype=torch.bool),
                      future_waypoints=torch.zeros(k, 3), current_labels=torch.full(grid, 17),
                      current_mask=torch.ones(grid, dtype=torch.bool), lidar_points=None, scene_name="s",
                      sample_token=f"t{i}", timestamp_us=i) for i in range(2)]
    batch = collate_samples(samples)
    fast_model.eval()
    with torch.no_grad():
        from_batch = fast_model(batch)
        from_input = fast_model(ex)
    torch.testing.assert_close(from_batch.world.logits, from_input.world.logits)


def _turning_rig_input(cfg, yaw_rate: float = 0.15, speed: float = 8.0) -> GEMInput:
    """The example rig on an ego that drives at ``speed`` m/s and turns at ``yaw_rate`` rad/s (exact arc)."""
    inp = GEMInput.example(cfg, image_size=TINY, speed=speed)
    poses = []
    for t in inp.frame_times[0].tolist():
        yaw = yaw_rate * t
        # position on the arc, relative to now (t <= 0)
        x = speed / yaw_rate * math.sin(yaw)
        y = speed / yaw_rate * (1 - math.cos(yaw))
        c, s = math.cos(yaw), math.sin(yaw)
        poses.append(make_transform(torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
                                    torch.tensor([x, y, 0.0])))
    inp.ego_to_current = torch.stack(poses)[None]
    inp.ego_state = torch.tensor([[speed, 0.0, 0.0, 0.0, yaw_rate]])
    return inp


def test_sampling_points_land_where_the_splat_draws_the_gaussian() -> None:
    """Issue "GEM learns the moving world" #1: with μ_t != 0, a moving object and a moving, turning ego, each
    history frame samples a Gaussian at the pixel where the splat of the world at that frame's time draws it.

    The splat is run on a fine grid and the occupied voxel's centre projected into the frame's camera; the
    sampler's zero-offset point must land within a voxel's footprint of it. The old sampler (μ_s taken as the
    position at t = 0 and moved by the dynamic velocity only, through ``ego_to_current``) misses by metres.
    """
    from gem_core.config import GridConfig
    from gem_core.gaussians import GaussianWorld
    from gem_core.refiner import SpatioTemporalSampler
    from gem_core.splat import splat_to_voxels

    cfg = replace(FAST, num_cameras=1, num_points=1)
    inp = _turning_rig_input(cfg)
    ego_motion = inp.ego_state[:, [0, 1, 4]]
    means = torch.tensor([[[15.0, 0.0, 1.0]]])
    t_anchor = torch.tensor([[1.0]])
    vel_dyn = torch.tensor([[[2.0, 0.0, 0.0]]])
    world = GaussianWorld(
        means=means, t_anchor=t_anchor, vel_ego=ego_induced_velocity(means, ego_motion), vel_dyn=vel_dyn,
        alpha=torch.ones(1, 1), scales=torch.full((1, 1, 3), 0.3), quats=torch.tensor([[[1.0, 0, 0, 0]]]),
        sigma_t=torch.full((1, 1), 10.0), opacity=torch.full((1, 1), 0.9), logits=torch.zeros(1, 1, 18))
    sampler = SpatioTemporalSampler(cfg)
    with torch.no_grad():
        sampler.offsets.weight.zero_()
        sampler.offsets.bias.zero_()
    query = torch.zeros(1, 1, cfg.embed_dim)
    with torch.no_grad():
        points, times = sampler.sampling_points(query, world.means, world.t_anchor)
    grid_cfg = GridConfig(x_range=(-8.0, 40.0), y_range=(-24.0, 24.0), z_range=(-1.0, 5.4), voxel_size=0.2)
    cam = inp.cam_to_ego[:, 0, :1]          # the front camera, same on the ego in every frame
    k = inp.intrinsics[:, 0, :1]
    old_miss = []
    for f in range(cfg.num_history):
        t_k = inp.frame_times[:, f]
        moved = sampler.points_at_frame(points, times, world.velocity, t_k)       # [1, 1, 1, 3]
        g_sample, valid = project_to_frame(moved.reshape(1, 1, 3), k, cam, None, TINY)
        assert bool(valid.all()), f"frame {f}: the sampling point is not in the camera"
        occ = 1 - splat_to_voxels(world.slice_at(t_k), grid_cfg)[0, 0, ..., 17]
        idx = torch.nonzero(occ == occ.max())[0]
        centre = torch.tensor([grid_cfg.x_range[0], grid_cfg.y_range[0], grid_cfg.z_range[0]]) + \
            (idx.to(torch.float32) + 0.5) * grid_cfg.voxel_size
        g_drawn, _ = project_to_frame(centre.reshape(1, 1, 3), k, cam, None, TINY)
        w_px = TINY[1] / 2
        dist_m = float((moved.reshape(3) - centre).norm())
        assert dist_m <= grid_cfg.voxel_size, (f, moved, centre)
        # in pixels: within the footprint of a voxel at that depth (< 2 px here)
        assert float((g_sample - g_drawn).abs().max()) * w_px < 2.0, (f, g_sample, g_drawn)
        # the old rule: μ_s + α v_dyn (t_k − μ_t) read as current-ego coordinates, through ego_to_current
        old = means + vel_dyn * (t_k - t_anchor)[..., None]
        old_in_frame = transform_points(invert_transform(inp.ego_to_current[:, f]), old)
        old_miss.append(float((old_in_frame.reshape(3) - moved.reshape(3)).norm()))
    assert min(old_miss) > 5.0, old_miss  # μ_t = 1 s, ego at 8 m/s: the old sampler was metres off everywhere


def test_gem_forward_samples_with_the_worlds_velocity(monkeypatch: pytest.MonkeyPatch) -> None:
    """GEM passes each block the full slicing velocity: the measured ego motion's scene velocity for the first
    block, the previous world's v_ego + α·v_dyn after it."""
    from gem_core import refiner

    torch.manual_seed(0)
    cfg = replace(FAST, num_cameras=1)
    model = GEM(cfg).eval()
    inp = _turning_rig_input(cfg)
    seen = []
    original = refiner.SpatioTemporalSampler.forward

    def spy(self, query, means, t_anchor, velocity, *args):  # type: ignore[no-untyped-def]
        seen.append((means.detach().clone(), velocity.detach().clone()))
        return original(self, query, means, t_anchor, velocity, *args)

    monkeypatch.setattr(refiner.SpatioTemporalSampler, "forward", spy)
    with torch.no_grad():
        out = model(inp)
    assert len(seen) == cfg.num_blocks
    means0, vel0 = seen[0]
    torch.testing.assert_close(vel0, ego_induced_velocity(means0, inp.ego_state[:, [0, 1, 4]]))
    first = out.intermediate_worlds[0]
    torch.testing.assert_close(seen[1][1], first.velocity)
