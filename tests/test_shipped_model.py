"""The shipped checkpoint loads into SMALL and reaches the scores its model card claims (within 1 point)."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import pytest
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "gem_small_synth.pt"
CLAIMS = ROOT / "models" / "gem_small_synth.json"


def _card_tool():
    spec = importlib.util.spec_from_file_location("model_card", ROOT / "tools" / "model_card.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_shipped_checkpoint_is_small_and_compact() -> None:
    from gem_core.checkpoint import load_model
    from gem_core.config import SMALL

    assert MODEL.stat().st_size <= 25 * 1024 * 1024, "the shipped checkpoint must stay <= 25 MB"
    model, cfg = load_model(MODEL, SMALL)
    assert cfg == SMALL
    assert all(p.dtype == torch.float32 and torch.isfinite(p).all() for p in model.parameters())


def test_shipped_model_reaches_its_card_on_the_fixed_heldout_scene(tmp_path) -> None:
    from gem_core.checkpoint import load_model
    from gem_core.config import SMALL

    card = json.loads(CLAIMS.read_text())
    tool = _card_tool()
    assert card["fixed_scene"]["scene"] == tool.HELDOUT_SCENE, "the card was made on another held-out scene"
    claimed = card["fixed_scene"]["scores"]["occupancy"]
    torch.manual_seed(0)
    model, _ = load_model(MODEL, SMALL)
    root = tool.generate_heldout_scene(tmp_path / "heldout")
    measured = tool.score(model, str(root), "all")["occupancy"]
    for metric in ("miou", "iou"):
        got, want = 100 * measured[metric]["avg"], 100 * claimed[metric]["avg"]
        assert got == pytest.approx(want, abs=1.0), f"{metric} avg {got:.2f} vs card {want:.2f}"
