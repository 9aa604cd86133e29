"""Anchors at the depth head's surfaces (``anchor_init="depth"``, preset SMALL_DEPTH_ANCHORS): the decoded points
lie on their cells' rays at the decoded depth, the model starts its first anchors there (μ_t = 0) and the rest
learned, the configuration refuses what cannot work, and the streaming engine runs such a model eager."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from gem_core.config import SMALL_DEPTH, SMALL_DEPTH_ANCHORS, ModelConfig
from gem_core.geometry import invert_transform, make_transform, project_points, transform_points
from gem_core.model import GEM, GEMInput, depth_surface_points
from gem_core.streaming import StreamingEngine

TINY = replace(SMALL_DEPTH_ANCHORS, num_gaussians=128, num_latents=16, image_size=(64, 96), anchor_init_limit=48)


def _rig() -> tuple[torch.Tensor, torch.Tensor]:
    """Two cameras 1.5 m up: one looking along +x, one along +y, turned; focal 50 px, principal point (48, 32)."""
    k = torch.tensor([[50.0, 0.0, 48.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    front = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])   # cam axes in the ego frame
    left = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    poses = torch.stack([make_transform(front, torch.tensor([1.0, 0.0, 1.5])),
                         make_transform(left, torch.tensor([0.0, 0.5, 1.5]))])
    return k, poses


def test_points_lie_on_the_cell_rays_at_the_decoded_depth_and_unsure_cells_are_dropped() -> None:
    k, cam_to_ego = _rig()
    bins, lo, hi = 20, 0.0, 20.0                         # 1 m bins, bin i centred at i + 0.5 m
    h, w = 8, 12                                          # stride 8 on 64 x 96 images
    probs = torch.full((2, bins, h, w), 1.0 / bins)       # no surface seen: uniform (dropped)
    rng = np.random.default_rng(0)
    sure = torch.from_numpy(rng.random((2, h, w)) < 0.6)
    depth = torch.from_numpy(rng.uniform(1.0, 19.0, (2, h, w))).float()
    pos = depth - lo - 0.5                                # two-hot over the two nearest bin centres
    low = pos.floor().clamp(0, bins - 2).long()
    frac = (pos - low).clamp(0, 1)
    two_hot = torch.zeros(2, bins, h, w).scatter_(1, low[:, None], (1 - frac)[:, None])
    two_hot.scatter_add_(1, (low + 1)[:, None], frac[:, None])
    probs = torch.where(sure[:, None], two_hot, probs)
    pts = depth_surface_points(probs, k, cam_to_ego, (64, 96), (lo, hi))
    assert pts.shape == (int(sure.sum()), 3)
    # Back into the cameras: every point sits at its cell's centre pixel, at the cell's depth.
    cam = transform_points(invert_transform(cam_to_ego), pts[None].expand(2, -1, -1))       # [2, P, 3]
    owner = torch.arange(2).repeat_interleave(sure.view(2, -1).sum(-1))
    own = cam[owner, torch.arange(pts.shape[0])]                                            # [P, 3]
    uv, in_front = project_points(own[:, None], k[owner])
    uv, in_front = uv[:, 0], in_front[:, 0]
    assert bool(in_front.all())
    rows, cols = torch.nonzero(sure, as_tuple=True)[1:]
    torch.testing.assert_close(uv, torch.stack([(cols + 0.5) * 8, (rows + 0.5) * 8], -1).float(), atol=1e-3, rtol=0)
    torch.testing.assert_close(own[:, 2], depth[sure], atol=1e-4, rtol=0)


def test_a_surface_in_the_first_or_last_bin_is_decoded_once() -> None:
    k, cam_to_ego = _rig()
    probs = torch.zeros(2, 10, 1, 1)
    probs[0, 0] = 1.0                                       # all mass in the first bin: 0.5 m
    probs[1, 9] = 1.0                                       # ... in the last: 9.5 m
    pts = depth_surface_points(probs, k, cam_to_ego, (8, 8), (0.0, 10.0))
    cam = transform_points(invert_transform(cam_to_ego), pts[:, None])[..., 0, :]  # each point in its camera
    torch.testing.assert_close(torch.stack([cam[0, 2], cam[1, 2]]), torch.tensor([0.5, 9.5]), atol=1e-5, rtol=0)


def test_the_model_starts_its_first_anchors_at_its_depth_surfaces_and_learns_the_rest() -> None:
    torch.manual_seed(0)
    model = GEM(TINY).eval()
    with torch.no_grad():
        model.encoder.depth_head[-1].weight.normal_(0.0, 0.5)        # confident, varied depths
    inp = GEMInput.example(TINY, seed=2)
    feats = model.encode_history(inp.images)
    clouds = model.depth_anchor_clouds(feats[-1], inp.intrinsics[:, -1], inp.cam_to_ego[:, -1],
                                       inp.ego_to_current[:, -1])
    expected = model.lidar_anchor_positions(clouds[0])
    count = expected.shape[0]
    assert 0 < count <= TINY.anchor_init_limit
    anchors = model.initial_anchors(1, clouds)
    learned = model.initial_anchors(1, None)
    torch.testing.assert_close(anchors[0, count:], learned[0, count:])          # the rest: the learned anchors
    # A randomly initialised model's rectification is zero: the world keeps the anchors it started at.
    world = model(inp, features=feats).world
    torch.testing.assert_close(world.means[0, :count], expected, atol=1e-3, rtol=0)
    torch.testing.assert_close(world.t_anchor[0, :count], torch.zeros(count), atol=1e-3, rtol=0)
    # Training: the loss reaches the network; the anchors' placement takes no gradient through the depth.
    model.train()
    out = model(inp)
    out.world.opacity.sum().backward()
    assert model.gaussian_embed.grad is not None and float(model.gaussian_embed.grad.abs().sum()) > 0


@pytest.mark.parametrize("change, message", [({"depth_bins": 0}, "needs depth_bins > 0"),
                                             ({"anchor_init_limit": -1}, "anchor_init_limit must be >= 0"),
                                             ({"anchor_init": "sonar"}, "'random', 'lidar' or 'depth'")])
def test_the_configuration_refuses_what_cannot_work(change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        replace(SMALL_DEPTH_ANCHORS, **change)
    assert isinstance(replace(SMALL_DEPTH, anchor_init="depth"), ModelConfig)   # limit 0: up to Q


def test_the_engine_runs_a_depth_anchored_model_eager_and_says_why() -> None:
    torch.set_num_threads(1)
    engine = StreamingEngine.load(TINY, "", "cpu", "float32", runtime="torchscript", encoder_runtime="torch")
    assert engine.runtime == "eager" and engine.traced is None
    assert "anchor_init 'depth'" in engine.runtime_note
    assert not engine.uses_lidar
