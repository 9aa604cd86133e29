"""Warm-start a GEM with more Gaussians from a trained one: ``python tools/grow_gaussians.py SRC DST --num-gaussians Q``.

Only two tensors depend on Q: the learnable initial anchors (``anchor_logits`` [Q, 4], x, y, z, t as logits
of the normalised anchor box) and the initial Gaussian features (``gaussian_embed`` [Q, D]). The new model
keeps every trained Gaussian and adds copies of them, cycling through the originals, each copy's anchor moved
by a random planar offset (``--jitter`` metres, standard deviation) and its feature by a little noise, so the
copies see other image evidence and do not stay twins of their originals. Every other weight is copied.
Fine-tune the result with ``gem-train --init-from DST --num-gaussians Q``.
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


def grow(state: dict[str, torch.Tensor], model: GEM, q_new: int, jitter_m: float,
         generator: torch.Generator) -> dict[str, torch.Tensor]:
    """The state dict with ``anchor_logits`` / ``gaussian_embed`` grown to ``q_new`` rows (see the module doc)."""
    logits, embed = state["anchor_logits"].float(), state["gaussian_embed"].float()
    q_old = logits.shape[0]
    if q_new < q_old:
        raise SystemExit(f"grow_gaussians: --num-gaussians {q_new} is below the source's {q_old}")
    extra = q_new - q_old
    src = torch.arange(extra) % q_old
    low, high = model.anchor_low.float(), model.anchor_high.float()
    copies = logits[src].clone()
    step = torch.randn(extra, 2, generator=generator) * jitter_m / (high[:2] - low[:2])
    copies[:, :2] = torch.logit((torch.sigmoid(copies[:, :2]) + step).clamp(0.005, 0.995))  # x, y only
    noise = torch.randn(extra, embed.shape[1], generator=generator) * embed.std() * 0.1
    out = dict(state)
    out["anchor_logits"] = torch.cat([logits, copies])
    out["gaussian_embed"] = torch.cat([embed, embed[src] + noise])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="trained GEM checkpoint")
    p.add_argument("dst", help="checkpoint to write (weights and configs; no optimiser state)")
    p.add_argument("--num-gaussians", type=int, required=True, help="Q of the new model (>= the source's)")
    p.add_argument("--jitter", type=float, default=1.0, help="m, std of the copies' planar anchor offset")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    ck = load_checkpoint(args.src)
    cfg = replace(ck.model_config, num_gaussians=args.num_gaussians)
    model = GEM(cfg)
    state = grow(ck.model_state, model, args.num_gaussians, args.jitter, torch.Generator().manual_seed(args.seed))
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    save_checkpoint(args.dst, model, cfg, train_config=ck.train_config, step=0)
    print(f"grow_gaussians: {ck.model_config.num_gaussians} -> {cfg.num_gaussians} Gaussians, wrote {args.dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
