"""Evaluate the shipped model and its baselines; write models/gem_small_synth.json (the card's claims).

    python tools/model_card.py --checkpoint models/gem_small_synth.pt --data data/synth_train \
        [--unified runs/small_synth_unified/final.pt] --out models/gem_small_synth.json

Scores (gem-eval, camera mask on) on the held-out ("val") scenes of the training dataset for: the shipped
model; the same model with motion off; the unified-velocity variant (when given); copy-last-GT. With
``--heldout DATA`` also on a gem-synth dataset of a seed never trained on (split all), and checks the targets
of issue "GEM learns the moving world" there: car IoU at 1 s >= 10 %, dynamic-class mean IoU >= 1.5 x
copy-last at 2 s and 3 s, mIoU Avg >= 18 %, above motion-off on the dynamic classes at every horizon;
``--heldout`` repeated scores each seed and all of them pooled (one confusion matrix per row over every
held-out sample: two 2-scene seeds differ by as much as the levers measured). Every row also reports the
present (t = 0, the model's ceiling). Also scores the fixed held-out scene that tests/test_shipped_model.py
regenerates with gem-synth, so that the test can check the claim.
Prints the tables in the layout of the paper's Tables 1 and 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

from gem_core.checkpoint import load_model
from gem_core.config import SMALL
from gem_core.evaluate import evaluate_model, format_tables
from gem_core.train import RunOptions, build_dataset

# The fixed held-out scene of tests/test_shipped_model.py: a gem-synth seed never used for training.
HELDOUT_SCENE = {"seed": 7, "duration": 8.0, "image_size": [128, 224]}


def generate_heldout_scene(out: Path) -> Path:
    """Generate the fixed held-out scene (deterministic) into ``out``; returns the dataset root."""
    from gem_core import synth_cli
    from gem_core.data.synth import SynthConfig

    # Keyframes only (the camera rate = the keyframe rate): scoring reads no sweeps, and a keyframe's images, LiDAR
    # and labels do not depend on the camera rate (each keyframe draws from its own seeded generator), so the scene
    # scores exactly as the 12 Hz one did, for ~40 % less rendering.
    rc = synth_cli.main(["--scenes", "1", "--out", str(out), "--seed", str(HELDOUT_SCENE["seed"]),
                         "--duration", str(HELDOUT_SCENE["duration"]), "--image-size",
                         *map(str, HELDOUT_SCENE["image_size"]), "--camera-hz", str(SynthConfig().keyframe_hz),
                         "--workers", "1", "--no-progress"])
    if rc:
        raise RuntimeError(f"gem-synth failed with exit code {rc}")
    return out


def score(model, data: str, split: str, baseline: str = "none", method: str = "", stride: int = 1,
          keep_confusion: bool = False):
    """gem-eval scores (camera mask on) of ``model`` over every ``stride``-th sample of a split (with the
    LiDAR clouds a LiDAR-initialised model starts from); with ``keep_confusion`` (scores, the report's
    :class:`~gem_core.metrics.OccupancyMetrics`) so that several datasets can be pooled (its ``merge``)."""
    from torch.utils.data import Subset

    dataset = build_dataset(RunOptions(data=data, version="v1.0-synth", split=split),
                            SMALL if model is None else model.cfg)
    if stride > 1:
        dataset = Subset(dataset, list(range(0, len(dataset), stride)))
    with torch.no_grad():
        report = evaluate_model(model, dataset, baseline=baseline, method=method)
    out = report.to_dict()
    out["dynamic"] = dynamic_scores(report.occupancy.confusion)
    out["car_iou_per_step"] = car_iou_per_step(report.occupancy.confusion)
    return (out, report.occupancy) if keep_confusion else out


def pooled_scores(metrics) -> dict:
    """The targets' figures of an :class:`~gem_core.metrics.OccupancyMetrics` merged over datasets: mIoU and
    geometry IoU at 1 / 2 / 3 s and Avg (gem-eval's), dynamic IoU and car IoU per step."""
    return {"dynamic": dynamic_scores(metrics.confusion), "car_iou_per_step": car_iou_per_step(metrics.confusion),
            "occupancy": {key: {"1s": h.s1, "2s": h.s2, "3s": h.s3, "avg": h.avg}
                          for key, h in (("miou", metrics.miou()), ("iou", metrics.iou()))}}


def car_iou_per_step(confusion: torch.Tensor) -> list[float]:
    """IoU of the car class at each future step (0.5 ... 3.0 s)."""
    from gem_core.classes import CLASS_INDEX
    from gem_core.metrics import per_class_iou

    car = CLASS_INDEX["car"]
    return [float(per_class_iou(confusion[k])[car]) for k in range(confusion.shape[0])]


def target_check(rows: dict) -> dict:
    """The issue's targets on one table (rows 'GEM', 'motion off', 'copy last GT')."""
    gem, off, last = rows["GEM"], rows["motion off"], rows["copy last GT"]
    dyn = gem["dynamic"]["miou_per_step"]
    dyn_off = off["dynamic"]["miou_per_step"]
    checks = {
        "car_iou_1s_ge_10pct": gem["car_iou_per_step"][1] >= 0.10,
        "dynamic_2s_ge_1.5x_copy_last": (gem["dynamic"]["2s"] or 0) >= 1.5 * (last["dynamic"]["2s"] or 0),
        "dynamic_3s_ge_1.5x_copy_last": (gem["dynamic"]["3s"] or 0) >= 1.5 * (last["dynamic"]["3s"] or 0),
        "miou_avg_ge_18pct": (gem["occupancy"]["miou"]["avg"] or 0) >= 0.18,
        "beats_motion_off_dynamic_every_horizon": all(a is not None and b is not None and a > b
                                                      for a, b in zip(dyn, dyn_off)),
    }
    checks["all"] = all(checks.values())
    return checks


def print_rows(rows: dict) -> None:
    for scores in rows.values():
        print(format_tables(scores))
    first = next(iter(rows.values()))
    print("dynamic classes (" + ", ".join(first["dynamic"]["classes"]) + "), mean IoU %; car IoU %:")
    for name, scores in rows.items():
        d = scores["dynamic"]
        car = scores["car_iou_per_step"]
        print(f"  {name:<22} " + "   ".join(f"{h[0]} s " + ("   n/a" if d[h] is None else f"{100 * d[h]:6.2f}")
                                           for h in ("1s", "2s", "3s"))
              + "   | car " + " ".join(f"{100 * c:5.2f}" for c in car[1::2]))


def dynamic_scores(confusion: torch.Tensor) -> dict:
    """Mean IoU over the dynamic classes (car, truck, bus, trailer, construction_vehicle, motorcycle, bicycle,
    pedestrian) that have ground-truth voxels, per step and at 1 s / 2 s / 3 s (steps 2, 4, 6)."""
    from gem_core.classes import CLASS_NAMES, DYNAMIC_CLASSES
    from gem_core.metrics import per_class_iou

    per_step, present = [], set()
    for k in range(confusion.shape[0]):
        iou = per_class_iou(confusion[k])
        classes = [c for c in DYNAMIC_CLASSES if confusion[k][c].sum() > 0]
        present.update(classes)
        per_step.append(float(sum(float(iou[c]) for c in classes) / len(classes)) if classes else None)
    return {"classes": [CLASS_NAMES[c] for c in sorted(present)], "miou_per_step": per_step,
            "1s": per_step[1], "2s": per_step[3], "3s": per_step[5]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True, help="the gem-synth training dataset (its val split is held out)")
    p.add_argument("--unified", help="checkpoint of the unified-velocity variant")
    p.add_argument("--out", required=True, help="JSON file for the card's claims")
    p.add_argument("--stride", type=int, default=1, help="score every N-th held-out sample (default all)")
    p.add_argument("--skip-fixed", action="store_true", help="only the held-out table (keep the fixed-scene claim)")
    p.add_argument("--heldout", action="append", default=[],
                   help="a gem-synth dataset of a seed never trained on (scored whole, targets checked); repeat it "
                        "for more seeds (the first is the card's table; all of them are also pooled)")
    p.add_argument("--heldout-note", action="append", default=[],
                   help="how each --heldout was made (stored in the card), in the same order")
    p.add_argument("--name", default="GEM SMALL (shipped)", help="the model's row name")
    p.add_argument("--any-preset", action="store_true",
                   help="accept a checkpoint of another configuration than SMALL (e.g. SMALL_LIDAR)")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    model, _ = load_model(args.checkpoint, None if args.any_preset else SMALL)
    k = args.stride
    name = args.name
    rows = {
        name: score(model, args.data, "val", method=name, stride=k),
        "motion off": score(model, args.data, "val", "motion-off", method="motion off", stride=k),
    }
    if args.unified:
        unified, _ = load_model(args.unified)
        rows["unified velocity"] = score(unified, args.data, "val", method="unified velocity", stride=k)
    rows["copy last GT"] = score(None, args.data, "val", "copy-last", method="copy last GT", stride=k)
    print_rows(rows)
    model_d, off_d = rows[name]["dynamic"], rows["motion off"]["dynamic"]
    beats = {h: model_d[h] is not None and off_d[h] is not None and model_d[h] > off_d[h] for h in ("2s", "3s")}
    print(f"shipped model beats motion-off on the dynamic classes: 2 s {beats['2s']}, 3 s {beats['3s']}")
    out = Path(args.out)
    card = json.loads(out.read_text()) if out.is_file() else {}
    card["heldout_val"] = rows
    card["heldout_val_stride"] = k
    card["beats_motion_off_dynamic"] = beats
    card["heldout_val_targets"] = target_check({"GEM": rows[name], "motion off": rows["motion off"],
                                                "copy last GT": rows["copy last GT"]})
    print(f"targets on the val scenes: {card['heldout_val_targets']}")
    if len(args.heldout_note) > len(args.heldout):
        p.error("more --heldout-note than --heldout")
    seeds, pooled = [], None
    for i, data in enumerate(args.heldout):
        reports = {
            "GEM": score(model, data, "all", method=name, keep_confusion=True),
            "motion off": score(model, data, "all", "motion-off", method="motion off", keep_confusion=True),
            "copy last GT": score(None, data, "all", "copy-last", method="copy last GT", keep_confusion=True),
        }
        seed_rows = {k: v for k, (v, _) in reports.items()}
        print(f"== held-out seed dataset {data} ==")
        print_rows(seed_rows)
        note = args.heldout_note[i] if i < len(args.heldout_note) else data
        seeds.append({"data": note, "rows": seed_rows, "targets": target_check(seed_rows)})
        print(f"targets on the held-out seed: {seeds[-1]['targets']}")
        if pooled is None:
            pooled = {k: m for k, (_, m) in reports.items()}
        else:
            for k, (_, m) in reports.items():
                pooled[k].merge(m)
    if seeds:
        card["heldout_seed"] = seeds[0]
        card.pop("heldout_seeds_pooled", None)
        card["heldout_other_seeds"] = seeds[1:]  # the first is "heldout_seed"
        if len(seeds) > 1:  # every held-out sample of every seed in one confusion matrix per row
            rows = {k: pooled_scores(m) for k, m in pooled.items()}
            card["heldout_seeds_pooled"] = {"data": [s["data"] for s in seeds], "rows": rows,
                                            "targets": target_check(rows)}
            print("== all held-out seeds pooled: dynamic mean IoU %; car IoU % ==")
            for key, r in rows.items():
                dyn = " / ".join(f"{100 * (r['dynamic'][h] or 0):.2f}" for h in ("1s", "2s", "3s"))
                print(f"  {key:<22} dynamic {dyn}"
                      + f"   car 1 s {100 * r['car_iou_per_step'][1]:.2f}"
                      + f"   mIoU Avg {100 * r['occupancy']['miou']['avg']:.2f}"
                      + f"   IoU Avg {100 * r['occupancy']['iou']['avg']:.2f}")
            print(f"targets on the pooled held-out seeds: {card['heldout_seeds_pooled']['targets']}")
    if not args.skip_fixed:
        with tempfile.TemporaryDirectory() as tmp:
            heldout = generate_heldout_scene(Path(tmp) / "heldout")
            fixed = score(model, str(heldout), "all", method="fixed held-out scene")
        card["fixed_scene"] = {"scene": HELDOUT_SCENE, "scores": fixed}
    out.write_text(json.dumps(card, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
