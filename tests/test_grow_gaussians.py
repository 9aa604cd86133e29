"""tools/grow_gaussians.py: a trained GEM warm-starts a larger Q (the trained Gaussians kept, jittered copies added)."""

from __future__ import annotations

import importlib.util
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from gem_core.checkpoint import load_checkpoint, save_checkpoint
from gem_core.config import SMALL
from gem_core.model import GEM
from gem_core.refiner import anchors_from_logits

ROOT = Path(__file__).resolve().parents[1]
CFG = replace(SMALL, num_gaussians=32, num_latents=8, image_size=(32, 64), num_cameras=2, num_history=2)


def _tool():
    spec = importlib.util.spec_from_file_location("grow_gaussians", ROOT / "tools" / "grow_gaussians.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_grown_model_keeps_the_trained_gaussians_and_adds_jittered_copies(tmp_path):
    torch.manual_seed(0)
    src_model = GEM(CFG)
    src = save_checkpoint(tmp_path / "src.pt", src_model, CFG, step=7)
    tool = _tool()
    assert tool.main([str(src), str(tmp_path / "big.pt"), "--num-gaussians", "80", "--jitter", "1.0"]) == 0
    big = load_checkpoint(tmp_path / "big.pt")
    assert big.model_config == replace(CFG, num_gaussians=80)
    old, new = src_model.state_dict(), big.model_state
    for key, value in old.items():  # every other weight is the source's
        if key not in ("anchor_logits", "gaussian_embed"):
            torch.testing.assert_close(new[key], value, msg=key)
    torch.testing.assert_close(new["anchor_logits"][:32], old["anchor_logits"])
    torch.testing.assert_close(new["gaussian_embed"][:32], old["gaussian_embed"])
    # each copy: its original's anchor moved in x, y only (metres), the same time and height
    model = GEM(big.model_config)
    src_index = torch.arange(48) % 32
    (mu_new, t_new), (mu_old, t_old) = (anchors_from_logits(u, model.anchor_low, model.anchor_high) for u in
                                        (new["anchor_logits"][32:], old["anchor_logits"][src_index]))
    moved = mu_new - mu_old
    torch.testing.assert_close(moved[:, 2], torch.zeros(48), atol=1e-4, rtol=0)
    torch.testing.assert_close(t_new, t_old, atol=1e-4, rtol=0)
    planar = moved[:, :2].norm(dim=1)
    assert 0.3 < float(planar.median()) < 3.0 and float(planar.min()) > 0.0
    assert not torch.equal(new["gaussian_embed"][32:], old["gaussian_embed"][src_index])
    # the grown checkpoint loads into a network that runs
    model.load_state_dict(new)
    assert model.initial_anchors(1, None).shape == (1, 80, 4)


def test_shrinking_is_refused(tmp_path):
    src = save_checkpoint(tmp_path / "src.pt", GEM(CFG), CFG)
    with pytest.raises(SystemExit, match="below the source's 32"):
        _tool().main([str(src), str(tmp_path / "small.pt"), "--num-gaussians", "16"])
    assert not (tmp_path / "small.pt").exists()
