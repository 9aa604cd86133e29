"""gem_core.runtime.TracedStreamer: the TorchScript graphs give eager's numbers, on inputs unlike the trace's."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from gem_core.config import SMALL
from gem_core.gaussians import FullGaussianWorld, GaussianWorld
from gem_core.model import GEM, GEMInput
from gem_core.runtime import TracedStreamer

FAST = replace(SMALL, num_gaussians=128, num_latents=16, image_size=(64, 96))


def _model(cfg) -> GEM:
    torch.manual_seed(0)
    model = GEM(cfg).eval()
    with torch.no_grad():  # open the gates of gated blocks (they start at 0, the identity)
        for block in model.blocks:
            if block.gated:
                block.gate_features.normal_(0.0, 0.5)
                block.gate_anchors.normal_(0.0, 0.5)
    return model


@pytest.mark.parametrize("cfg", [FAST, replace(FAST, velocity_mode="unified"),
                                 replace(FAST, num_blocks=3, gated_blocks=1)], ids=["decoupled", "unified", "gated"])
def test_traced_matches_eager_on_a_new_input(cfg) -> None:
    model = _model(cfg)
    traced = TracedStreamer(model)
    # An input the trace never saw: other images, speed, ego state; frames encoded by the traced encoder.
    inp = GEMInput.example(cfg, speed=3.0, seed=7)
    inp.ego_state[:, 4] = 0.2
    with torch.inference_mode():
        feats = [traced.encode(inp.images[:, k]) for k in range(cfg.num_history)]
        eager_feats = [model.encode(inp.images[:, k]) for k in range(cfg.num_history)]
        for a, b in zip(feats, eager_feats):
            assert a.strides == b.strides and a.image_size == b.image_size
            for x, y in zip(a.levels, b.levels):
                torch.testing.assert_close(x, y, atol=1e-5, rtol=1e-5)
        world, waypoints = traced.forward(inp, feats)
        ref = model(inp, features=eager_feats)
    assert isinstance(world, GaussianWorld)
    for name in ("means", "vel_ego", "vel_dyn", "scales", "quats", "opacity", "logits", "sigma_t", "alpha"):
        torch.testing.assert_close(getattr(world, name), getattr(ref.world, name), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(waypoints, ref.waypoints, atol=1e-5, rtol=1e-5)
    # The world really depends on the input (not a constant baked in at trace time).
    with torch.inference_mode():
        other, _ = traced.forward(GEMInput.example(cfg, speed=9.0, seed=8), feats)
    assert not torch.allclose(other.vel_ego, world.vel_ego)


def test_full4d_world_and_wrong_shapes_are_refused_clearly() -> None:
    cfg = replace(FAST, covariance="full4d", num_blocks=1)
    traced = TracedStreamer(_model(cfg))
    inp = GEMInput.example(cfg, seed=3)
    with torch.inference_mode():
        feats = [traced.encode(inp.images[:, k]) for k in range(cfg.num_history)]
        world, _ = traced.forward(inp, feats)
        assert isinstance(world, FullGaussianWorld)
        with pytest.raises(ValueError, match="images must be"):
            traced.encode(inp.images[:, 0, :2])
        with pytest.raises(ValueError, match="T = 5 frames"):
            traced.forward(inp, feats[:4])
    with pytest.raises(ValueError, match="eval mode"):
        TracedStreamer(GEM(cfg).train())
