"""Append refiner blocks to a trained GEM: ``python tools/grow_blocks.py SRC DST --num-blocks N``.

Each new block is a copy of the source's last block, *gated* (``ModelConfig.gated_blocks``): it adds its
update through gates that start at zero, so the grown model computes exactly what the source did (the last
block's world, plan and features) until training opens the gates; the copied weights give the gates a
non-zero direction to open in. Every other weight is copied. Fine-tune the result with
``gem-train --init-from DST --num-blocks N --gated-blocks G`` (the two numbers this tool prints).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem_core.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from gem_core.model import GEM  # noqa: E402
from gem_core.refiner import GATE_PARAMETER  # noqa: E402


def grow(state: dict[str, torch.Tensor], old_blocks: int, new_blocks: int, model: GEM) -> dict[str, torch.Tensor]:
    """The state dict with blocks ``old_blocks .. new_blocks - 1`` copied from block ``old_blocks - 1``, gates 0."""
    last = f"blocks.{old_blocks - 1}."
    out = dict(state)
    for k in range(old_blocks, new_blocks):
        for name, value in state.items():
            if name.startswith(last) and not GATE_PARAMETER.search(name):
                out[f"blocks.{k}." + name[len(last):]] = value.clone()
        block = model.blocks[k]
        out[f"blocks.{k}.gate_features"] = torch.zeros_like(block.gate_features)
        out[f"blocks.{k}.gate_anchors"] = torch.zeros_like(block.gate_anchors)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="trained GEM checkpoint")
    p.add_argument("dst", help="checkpoint to write (weights and configs; no optimiser state)")
    p.add_argument("--num-blocks", type=int, required=True, help="blocks of the new model (> the source's)")
    args = p.parse_args(argv)
    ck = load_checkpoint(args.src)
    old = ck.model_config.num_blocks
    if args.num_blocks <= old:
        raise SystemExit(f"grow_blocks: --num-blocks {args.num_blocks} must exceed the source's {old}")
    cfg = replace(ck.model_config, num_blocks=args.num_blocks,
                  gated_blocks=ck.model_config.gated_blocks + args.num_blocks - old)
    model = GEM(cfg)
    state = grow(ck.model_state, old, args.num_blocks, model)
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    save_checkpoint(args.dst, model, cfg, train_config=ck.train_config, step=0)
    print(f"grow_blocks: {old} -> {cfg.num_blocks} blocks (gated_blocks {cfg.gated_blocks}), wrote {args.dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
