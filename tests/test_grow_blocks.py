"""Gated refiner blocks and tools/grow_blocks.py: a block appended to a trained GEM starts as the identity."""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from gem_core.checkpoint import load_checkpoint, save_checkpoint
from gem_core.config import SMALL
from gem_core.model import GEM, GEMInput

ROOT = Path(__file__).resolve().parents[1]
CFG = replace(SMALL, num_gaussians=32, num_latents=8, image_size=(32, 64), num_cameras=2, num_history=2)
WORLD_FIELDS = ("means", "t_anchor", "vel_ego", "vel_dyn", "alpha", "scales", "quats", "sigma_t", "opacity", "logits")


def _tool():
    spec = importlib.util.spec_from_file_location("grow_blocks", ROOT / "tools" / "grow_blocks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _trained_like(cfg) -> GEM:
    """A GEM whose rectification heads are not at their zero init (as after training)."""
    torch.manual_seed(0)
    model = GEM(cfg)
    with torch.no_grad():
        for block in model.blocks:
            block.rectify[-1].weight.normal_(0.0, 0.05)
    return model


@pytest.mark.parametrize("cfg", [CFG, replace(CFG, depth_bins=8)], ids=["small", "depth"])
def test_grown_model_computes_what_the_source_did_until_its_gates_open(tmp_path, cfg):
    src_model = _trained_like(cfg)
    src = save_checkpoint(tmp_path / "src.pt", src_model, cfg, step=3)
    assert _tool().main([str(src), str(tmp_path / "big.pt"), "--num-blocks", "3"]) == 0
    big = load_checkpoint(tmp_path / "big.pt")
    assert big.model_config == replace(cfg, num_blocks=3, gated_blocks=1)
    grown = GEM(big.model_config)
    grown.load_state_dict(big.model_state)
    assert [b.gated for b in grown.blocks] == [False, False, True]
    for name, value in src_model.state_dict().items():  # every source weight kept; block 2 = a copy of block 1
        torch.testing.assert_close(big.model_state[name], value, msg=name)
        if name.startswith("blocks.1."):
            torch.testing.assert_close(big.model_state["blocks.2." + name[len("blocks.1."):]], value, msg=name)
    inp = GEMInput.example(cfg, speed=6.0, seed=2)
    src_model.eval(), grown.eval()
    with torch.no_grad():
        ref, out = src_model(inp), grown(inp)
    for name in WORLD_FIELDS:
        torch.testing.assert_close(getattr(out.world, name), getattr(ref.world, name), atol=0, rtol=0, msg=name)
    torch.testing.assert_close(out.waypoints, ref.waypoints, atol=0, rtol=0)
    assert len(out.intermediate_worlds) == 2

    # One optimiser step: only the gates get a gradient at first; then the block changes the world.
    grown.train()
    out = grown(inp)
    loss = out.world.opacity.square().mean() + out.world.means.square().mean() + out.gaussian_features.square().mean()
    loss.backward()
    block = grown.blocks[2]
    assert float(block.gate_features.grad.abs().sum()) > 0 and float(block.gate_anchors.grad.abs().sum()) > 0
    assert all(p.grad is None or float(p.grad.abs().sum()) == 0 for n, p in block.named_parameters()
               if not n.startswith("gate_"))
    torch.optim.SGD(grown.parameters(), lr=0.1).step()
    grown.eval()
    with torch.no_grad():
        moved = grown(inp)
    assert not torch.allclose(moved.world.means, ref.world.means)


def test_gated_blocks_are_validated_and_growing_must_grow(tmp_path):
    with pytest.raises(ValueError, match="gated_blocks must be in"):
        replace(CFG, gated_blocks=3)
    src = save_checkpoint(tmp_path / "src.pt", GEM(CFG), CFG)
    with pytest.raises(SystemExit, match="must exceed the source's 2"):
        _tool().main([str(src), str(tmp_path / "same.pt"), "--num-blocks", "2"])
    assert not (tmp_path / "same.pt").exists()


def test_gates_learn_at_their_own_rate_without_weight_decay():
    from gem_core.config import TrainConfig
    from gem_core.train import parameter_groups

    tcfg = TrainConfig(lr=1e-3, gate_lr_scale=25.0)
    plain = parameter_groups(GEM(replace(CFG, depth_bins=8)), tcfg)  # the sampler's gate_proj is no gate
    assert len(plain) == 1
    model = GEM(replace(CFG, num_blocks=3, gated_blocks=1, depth_bins=8))
    groups = parameter_groups(model, tcfg)
    gates = {id(model.blocks[2].gate_features), id(model.blocks[2].gate_anchors)}
    assert {id(p) for p in groups[1]["params"]} == gates and groups[1]["weight_decay"] == 0.0
    assert len(groups[0]["params"]) + 2 == len(list(model.parameters()))
    opt = torch.optim.AdamW(groups, lr=tcfg.lr, weight_decay=0.01)
    torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 0.5)  # the schedule scales both groups alike
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([5e-4, 1.25e-2])
    with pytest.raises(ValueError, match="gate_lr_scale must be > 0"):
        TrainConfig(gate_lr_scale=0.0)
