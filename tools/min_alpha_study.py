"""What gem_node's splat approximation ``splat_min_alpha`` costs in accuracy and saves in time.

    python tools/min_alpha_study.py --checkpoint models/gem_small_synth.pt --data data/synth_train \
        [--version v1.0-synth] [--stride 3] [--alphas 0 0.00392 0.01 0.02 0.05] [--json]

For every ``--stride``-th held-out ("val") sample: the model's world (the node's TorchScript runtime and encoder precision),
sliced at 0.5 ... 3 s and splatted as the node publishes it (``splat_sparse``, occupancy >= 0.5, its
argmax label; every other voxel free) once per min_alpha; IoU / mIoU against the Occ3D labels (camera mask
on, gem_core.metrics) and the median time of the six-horizon splat. Prints one row per min_alpha (one JSON
object per line with --json).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem_core.backbone import encoder_inference_dtype  # noqa: E402
from gem_core.checkpoint import load_model  # noqa: E402
from gem_core.classes import FREE  # noqa: E402
from gem_core.config import FORECAST_HORIZONS, SMALL  # noqa: E402
from gem_core.data import collate_samples  # noqa: E402
from gem_core.data.dataset import DatasetConfig, OccDataset  # noqa: E402
from gem_core.data.images import ImageConfig  # noqa: E402
from gem_core.metrics import OccupancyMetrics  # noqa: E402
from gem_core.runtime import TracedStreamer  # noqa: E402
from gem_core.splat import splat_sparse  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="dataset root (gem-synth output)")
    p.add_argument("--version", default="v1.0-synth")
    p.add_argument("--stride", type=int, default=3, help="every N-th val sample (default %(default)s)")
    p.add_argument("--alphas", type=float, nargs="+", default=[0.0, 1 / 255, 0.01, 0.02, 0.05])
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    model, _ = load_model(args.checkpoint, expected_cfg=SMALL, device=torch.device("cpu"))
    model.eval().encoder.set_inference_dtype(encoder_inference_dtype("auto", "cpu"))  # as gem_node's default
    traced = TracedStreamer(model)
    ds = OccDataset(args.data, args.version, "val",
                    DatasetConfig(image=ImageConfig(image_size=SMALL.image_size), load_lidar=False))
    metrics = {a: OccupancyMetrics(len(FORECAST_HORIZONS), use_camera_mask=True) for a in args.alphas}
    times: dict[float, list[float]] = {a: [] for a in args.alphas}
    indices = range(0, len(ds), args.stride)
    for i in indices:
        batch = collate_samples([ds[i]])
        with torch.inference_mode():
            feats = [traced.encode(batch.images[:, k]) for k in range(SMALL.num_history)]
            world, _ = traced.forward(batch, feats)
            sliced = world.slice_at(torch.tensor([FORECAST_HORIZONS]))
            for a in args.alphas:
                t0 = time.perf_counter()
                occ = splat_sparse(sliced, SMALL.grid, min_probability=0.5, min_alpha=a)
                times[a].append(time.perf_counter() - t0)
                pred = torch.full(batch.future_labels.shape, FREE, dtype=torch.long)
                ix = occ.indices
                pred[ix[:, 0], ix[:, 1], ix[:, 2], ix[:, 3], ix[:, 4]] = occ.labels
                metrics[a].update(pred, batch.future_labels.long(), batch.future_mask)
    for a in args.alphas:
        m = metrics[a]
        row = {"min_alpha": a, "samples": len(indices),
               "iou_per_horizon": [round(100 * x, 2) for x in m.iou_per_step()],
               "miou_per_horizon": [round(100 * x, 2) for x in m.miou_per_step()],
               "iou_avg": round(100 * statistics.fmean(m.iou_per_step()), 3),
               "miou_avg": round(100 * statistics.fmean(m.miou_per_step()), 3),
               "splat_6_horizons_ms_p50": round(1e3 * statistics.median(times[a]), 1)}
        print(json.dumps(row) if args.json else
              f"min_alpha {a:.4f}: IoU avg {row['iou_avg']:6.2f}  mIoU avg {row['miou_avg']:6.2f}  "
              f"six-horizon splat p50 {row['splat_6_horizons_ms_p50']:6.1f} ms  (IoU by horizon {row['iou_per_horizon']})",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
