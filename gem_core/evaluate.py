"""``gem-eval``: occupancy-forecasting and planning scores in the layout of the paper's Tables 1 and 2.

Two modes:

* ``--data ROOT --checkpoint CKPT``: run a trained GEM over a split, splat its world at the 6 future
  times (0.5 ... 3 s) on the Occ3D grid, take the arg-max class per voxel, and score occupancy
  (mIoU, geometry IoU) and the plan (L2; collision both occupancy-based and, where the tables hold
  sample_annotation, box-based as the paper's Table 2). Baselines (``--baseline``):
  ``motion-off`` = the same model with every velocity zeroed (primitives static in the ego frame);
  ``copy-last`` = the last observed ground truth (``current_labels``) copied to every future step
  (no plan; planning is not scored). These need no separate tool.
* ``--pred DIR --gt ROOT``: score saved predictions. The GT root is an Occ3D folder with
  ``gts/<scene>/<token>/labels.npz`` and ``annotations.json`` (``scene_infos[scene][token]['next']``
  orders the keyframes; ``ego_pose`` gives the GT plan). The prediction format (ours, documented here):

    ``<pred>/<scene>/<token>/labels.npz`` where ``<token>`` is the "now" keyframe, holding
      ``semantics``: uint8 [K, 200, 200, 16], the forecast for future keyframes 1 ... K after the
      token (0.5 s apart), Occ3D class indices (17 = free); and optionally ``waypoints``: float
      [K, 2] metres in the ego frame of the token (x forward, y left) for planning.
    or per-step files ``<pred>/<scene>/<token>/future_<k>.npz`` (k = 1 ... K) each with
      ``semantics`` uint8 [200, 200, 16] (and optionally ``plan.npz`` with ``waypoints`` [K, 2]).

  Future step k of token s is scored against the GT of the k-th keyframe after s; steps past the end
  of the scene are skipped.

The camera mask (``mask_camera`` of each future GT) is ON by default, as in the official Occ3D protocol
(and OccWorld's forecasting evaluation); ``--no-camera-mask`` scores every voxel. Collision rates are
the occupancy-based variant of :mod:`gem_core.metrics` (no GT boxes here): not directly comparable to
box-based numbers in papers; in model mode the box-based rate (GT agent boxes from sample_annotation,
OccWorld's denominator: all samples) is reported beside it. Every score is also given per band of distance
from the ego (0-10, 10-20, 20-30, >= 30 m; ``by_range``). ``--json FILE`` (``-`` = stdout) writes the
scores for machines.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import traceback
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.geometry import pose_matrix_wxyz
from gem_core.metrics import (HORIZON_STEPS, HorizonScores, OccupancyMetrics, PlanningMetrics, RangeOccupancyMetrics,
                              at_horizons)

__all__ = [
    "BASELINES",
    "EvalReport",
    "evaluate_model",
    "evaluate_predictions",
    "load_prediction",
    "format_tables",
    "build_parser",
    "main",
]

BASELINES = ("none", "motion-off", "copy-last")
NUM_FUTURE = 6


@dataclass
class EvalReport:
    """Accumulated scores of one evaluation."""

    occupancy: OccupancyMetrics
    planning: PlanningMetrics | None
    samples: int
    camera_mask: bool
    method: str
    # t = 0 against the keyframe's own labels (model mode): the ceiling of every later horizon; copy-last is
    # perfect there by construction. None in saved-prediction mode.
    present: OccupancyMetrics | None = None
    # the same scores per band of distance from the ego (forecast steps; the present in model mode)
    by_range: RangeOccupancyMetrics | None = None
    present_by_range: RangeOccupancyMetrics | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready scores (NaN -> None); percentages are NOT applied here (fractions, metres)."""
        def clean(v):
            if isinstance(v, float):
                return None if math.isnan(v) else v
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            return v

        def hs(s: HorizonScores) -> dict[str, float]:
            return {"1s": s.s1, "2s": s.s2, "3s": s.s3, "avg": s.avg}

        occ = self.occupancy
        out: dict[str, Any] = {
            "method": self.method,
            "samples": self.samples,
            "camera_mask": self.camera_mask,
            "occupancy": {
                "miou": hs(occ.miou()), "iou": hs(occ.iou()),
                "miou_per_step": occ.miou_per_step(), "iou_per_step": occ.iou_per_step(),
                "class_iou_per_step": occ.class_iou_per_step().tolist(),
            },
            "planning": None,
            "present": None,
            "by_range": None,
        }
        if self.by_range is not None:
            pbr = self.present_by_range
            out["by_range"] = {"edges_m": list(self.by_range.edges), "forecast": self.by_range.to_dict(),
                               "present": pbr.to_dict() if pbr is not None else None}
        if self.present is not None:
            pr = self.present
            out["present"] = {"miou": pr.miou_per_step()[0], "iou": pr.iou_per_step()[0],
                              "class_iou": pr.class_iou_per_step().tolist()[0]}
        if self.planning is not None and self.planning.l2_count.sum() > 0:
            p = self.planning
            out["planning"] = {
                "l2_stp3": hs(p.l2()), "l2_single": hs(p.l2_single()),
                "collision_stp3": hs(p.collision()), "collision_single": hs(p.collision_single()),
                "l2_per_step": p.l2_per_step(), "collision_per_step": p.collision_per_step(),
                "collision_variant": "occupancy (ego box vs GT dynamic-class voxels)",
                "collision_denominator": "samples whose GT path does not collide at that step (occupancy)",
                "collision_box_stp3": None, "collision_box_single": None, "collision_box_per_step": None,
                "collision_box_denominator": "all samples (OccWorld); hits where the GT path collides not counted",
            }
            if p.box_count.sum() > 0:
                out["planning"].update({"collision_box_stp3": hs(p.box_collision()),
                                        "collision_box_single": hs(p.box_collision_single()),
                                        "collision_box_per_step": p.box_collision_per_step()})
        return clean(out)


def _fmt(v: float | None, scale: float = 100.0) -> str:
    return "   -  " if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * scale:6.2f}"


def format_tables(report: dict[str, Any]) -> str:
    """Table 1 (occupancy forecasting) and Table 2 (planning) as text, from :meth:`EvalReport.to_dict`."""
    occ = report["occupancy"]
    name = report["method"][:24]
    lines = [
        f"Occupancy forecasting ({report['samples']} samples, camera mask {'on' if report['camera_mask'] else 'off'})",
        f"{'Method':<24} | {'mIoU (%)':^31} | {'IoU (%)':^31}",
        f"{'':<24} | {'1s':>6} {'2s':>6} {'3s':>6} {'Avg':>6}   | {'1s':>6} {'2s':>6} {'3s':>6} {'Avg':>6}",
        f"{name:<24} | " + " ".join(_fmt(occ["miou"][k]) for k in ("1s", "2s", "3s", "avg"))
        + "   | " + " ".join(_fmt(occ["iou"][k]) for k in ("1s", "2s", "3s", "avg")),
    ]
    present = report.get("present")
    if present is not None:
        lines.append(f"{'present (t = 0)':<24} | mIoU {_fmt(present['miou'])}  IoU {_fmt(present['iou'])}"
                     "   (the ceiling of every horizon)")
    lines += _range_lines(report)
    plan = report.get("planning")
    lines.append("")
    if plan is None:
        lines.append("Planning: not scored (no plan for this method / no GT poses)")
    else:
        lines += [
            "Planning (collision: occupancy-based variant, GT dynamic-class voxels)",
            f"{'Method':<24} | {'L2 (m)':^31} | {'Collision (%)':^31}",
            f"{'':<24} | {'1s':>6} {'2s':>6} {'3s':>6} {'Avg':>6}   | {'1s':>6} {'2s':>6} {'3s':>6} {'Avg':>6}",
        ]
        for label, l2k, colk in (("ST-P3", "l2_stp3", "collision_stp3"), ("single", "l2_single", "collision_single")):
            lines.append(f"{(name + ' (' + label + ')')[:24]:<24} | "
                         + " ".join(_fmt(plan[l2k][k], 1.0) for k in ("1s", "2s", "3s", "avg")) + "   | "
                         + " ".join(_fmt(plan[colk][k]) for k in ("1s", "2s", "3s", "avg")))
        lines.append(f"  occupancy collision denominator: {plan.get('collision_denominator', '')}")
        lines += _box_collision_lines(plan, name)
    return "\n".join(lines)


def _nan_for_none(values: list) -> list[float]:
    """JSON's None (a NaN score: nothing of it seen) back to NaN."""
    return [math.nan if v is None else v for v in values]


def _range_lines(report: dict[str, Any]) -> list[str]:
    """mIoU / IoU at 1 / 2 / 3 s (and the present's, where scored) per band of distance from the ego."""
    br = report.get("by_range")
    if not br:
        return []
    lines = ["", "By distance from the ego (horizontal, voxel column centre)",
             f"{'band':<24} | {'mIoU (%) 1s / 2s / 3s':^22} | {'IoU (%) 1s / 2s / 3s':^22} |"
             + (" present mIoU / IoU" if br.get("present") else "")]
    present = br.get("present") or [None] * len(br["forecast"])
    for band, now in zip(br["forecast"], present):
        name = f"{band['from_m']:g}-{band['to_m']:g} m" if band["to_m"] is not None else f">= {band['from_m']:g} m"
        m = at_horizons(_nan_for_none(band["miou_per_step"])) if len(band["miou_per_step"]) > max(HORIZON_STEPS) else None
        i = at_horizons(_nan_for_none(band["iou_per_step"])) if m is not None else None
        row = f"{name:<24} | " + (" ".join(_fmt(v) for v in (m.s1, m.s2, m.s3)) if m else f"{'-':^20}") + "  | " \
            + (" ".join(_fmt(v) for v in (i.s1, i.s2, i.s3)) if i else f"{'-':^20}") + "  |"
        if now is not None:
            row += f" {_fmt(now['miou_per_step'][0])} {_fmt(now['iou_per_step'][0])}"
        lines.append(row)
    return lines


def _box_collision_lines(plan: dict[str, Any], name: str) -> list[str]:
    """The box-based collision rows of Table 2 (GT agent boxes), or a line saying why there are none."""
    if not plan.get("collision_box_stp3"):
        return ["Collision (box-based): not scored (no GT agent boxes: needs sample_annotation, model mode)"]
    lines = [f"Collision (box-based, GT agent boxes; denominator: {plan['collision_box_denominator']})",
             f"{'Method':<24} | {'Collision (%)':^31}",
             f"{'':<24} | {'1s':>6} {'2s':>6} {'3s':>6} {'Avg':>6}"]
    for label, key in (("ST-P3", "collision_box_stp3"), ("single", "collision_box_single")):
        lines.append(f"{(name + ' (' + label + ')')[:24]:<24} | "
                     + " ".join(_fmt(plan[key][k]) for k in ("1s", "2s", "3s", "avg")))
    return lines


# --- model mode ------------------------------------------------------------------------------------

@torch.no_grad()
def evaluate_model(model, dataset, baseline: str = "none", camera_mask: bool = True,
                   device: str | torch.device = "cpu", grid: GridConfig = OCC3D_GRID,
                   label_grid: GridConfig = OCC3D_GRID, batch_size: int = 1, progress: bool = False,
                   method: str | None = None) -> EvalReport:
    """Score a model (or a baseline) over a dataset of Samples.

    Args:
        model: a GEM in eval mode (unused for ``copy-last``; may be None then).
        dataset: a torch Dataset of :class:`gem_core.data.Sample`.
        baseline: "none", "motion-off" or "copy-last".
        camera_mask: score only camera-visible voxels.
        grid: the grid the model splats on (the label grid, or an integer coarsening of it).
        label_grid: the grid of the dataset's labels.

    Returns:
        :class:`EvalReport`.
    """
    from torch.utils.data import DataLoader

    from gem_core.data import collate_samples
    from gem_core.losses import coarsen_labels
    from gem_core.train import coarsening_factor, predict_probabilities, supervised_times

    if baseline not in BASELINES:
        raise ValueError(f"baseline must be one of {BASELINES}, got {baseline!r}")
    factor = coarsening_factor(label_grid, grid)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_samples)
    # counted per range band; the whole grid's matrices are the bands' sums
    by_range: RangeOccupancyMetrics | None = None
    present_by_range = RangeOccupancyMetrics(1, grid, use_camera_mask=camera_mask)
    plan: PlanningMetrics | None = None  # created on the first model batch; copy-last has no plan
    n = 0
    iterator = loader
    if progress:
        from tqdm import tqdm

        iterator = tqdm(loader, desc="gem-eval", unit="batch")
    for batch in iterator:
        batch = batch.to(device)
        k = batch.future_labels.shape[1]
        if by_range is None:
            by_range = RangeOccupancyMetrics(k, grid, use_camera_mask=camera_mask)
        labels, mask = coarsen_labels(batch.future_labels, batch.future_mask, factor)
        cur, cur_mask = coarsen_labels(batch.current_labels, batch.current_mask, factor)
        if baseline == "copy-last":
            pred = cur[:, None].expand_as(labels)
            pred_now = cur
        else:
            probs, out = predict_probabilities(model, batch, grid, static_world=baseline == "motion-off",
                                               times=supervised_times(batch, present=True))
            pred_all = probs.argmax(-1)
            pred, pred_now = pred_all[:, 1:], pred_all[:, 0]
            if plan is None:
                plan = PlanningMetrics(k)
            plan.update(out.waypoints, batch.future_waypoints, labels, grid)
            if batch.future_boxes is not None:
                plan.update_boxes(out.waypoints, batch.future_waypoints,
                                  [b if b is not None else torch.zeros(0, 6) for b in batch.future_boxes])
        by_range.update(pred, labels, mask)
        present_by_range.update(pred_now, cur, cur_mask, step=0)
        n += batch.batch_size
    if by_range is None:
        raise ValueError("the dataset is empty: nothing to evaluate")
    return EvalReport(occupancy=by_range.total(), planning=plan, samples=n, camera_mask=camera_mask,
                      present=present_by_range.total(),
                      by_range=by_range, present_by_range=present_by_range,
                      method=method or ("GEM" if baseline == "none" else f"GEM {baseline}" if baseline == "motion-off"
                                        else "copy last GT"))


# --- saved-prediction mode ---------------------------------------------------------------------------

def _load_npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` file (no pickles); ValueError naming the file for anything else."""
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as exc:
        raise ValueError(f"{path} cannot be read: {exc}") from exc
    if magic != b"PK\x03\x04":  # np.load would take any other file for a pickle or a bare .npy
        raise ValueError(f"{path} is not an .npz archive (no zip header)")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise ValueError(f"{path} lacks key(s) {missing} (has {data.files})")
            return {k: data[k] for k in data.files}
    except (OSError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} cannot be read as .npz: {exc}") from exc
    except ValueError as exc:  # numpy: an object array (pickled data) inside the archive
        raise ValueError(f"{path} cannot be read as .npz: {exc}") from None


def load_prediction(folder: Path, grid: GridConfig = OCC3D_GRID) -> tuple[np.ndarray, np.ndarray | None]:
    """Read one prediction folder ``<pred>/<scene>/<token>/``.

    Returns:
        (semantics [K, X, Y, Z] uint8, waypoints [K, 2] float or None).

    Raises:
        FileNotFoundError: neither ``labels.npz`` nor ``future_1.npz`` exists.
        ValueError: wrong keys, shapes or class values (the message names the file).
    """
    combined = folder / "labels.npz"
    waypoints = None
    if combined.is_file():
        data = _load_npz(combined, ("semantics",))
        sem = data["semantics"]
        if sem.ndim != 4 or tuple(sem.shape[1:]) != grid.shape:
            raise ValueError(f"{combined}: semantics must be [K, {', '.join(map(str, grid.shape))}] "
                             f"(future steps first), got {sem.shape}")
        waypoints = data.get("waypoints")
    else:
        steps = []
        k = 1
        while (folder / f"future_{k}.npz").is_file():
            path = folder / f"future_{k}.npz"
            s = _load_npz(path, ("semantics",))["semantics"]
            if tuple(s.shape) != grid.shape:
                raise ValueError(f"{path}: semantics must be {grid.shape}, got {s.shape}")
            steps.append(s)
            k += 1
        if not steps:
            raise FileNotFoundError(f"prediction folder {folder} has neither labels.npz nor future_1.npz")
        sem = np.stack(steps)
        plan_file = folder / "plan.npz"
        if plan_file.is_file():
            waypoints = _load_npz(plan_file, ("waypoints",))["waypoints"]
    if sem.dtype == np.bool_ or not np.issubdtype(sem.dtype, np.integer):
        raise ValueError(f"prediction {folder}: semantics must hold integer class indices (uint8), got dtype "
                         f"{sem.dtype} (a float forecast would be truncated, not scored)")
    if sem.size and (int(sem.max()) > 17 or int(sem.min()) < 0):
        raise ValueError(f"prediction {folder}: semantics holds class {int(sem.max()) if int(sem.max()) > 17 else int(sem.min())}"
                         f" outside 0..17")
    if waypoints is not None:
        if not np.issubdtype(np.asarray(waypoints).dtype, np.number) or np.asarray(waypoints).dtype == np.bool_:
            raise ValueError(f"prediction {folder}: waypoints must be numbers, got dtype {np.asarray(waypoints).dtype}")
        waypoints = np.asarray(waypoints, dtype=np.float64)
        if waypoints.ndim != 2 or waypoints.shape[1] < 2 or waypoints.shape[0] != sem.shape[0]:
            raise ValueError(f"prediction {folder}: waypoints must be [K={sem.shape[0]}, 2], got {waypoints.shape}")
        if not np.isfinite(waypoints).all():
            raise ValueError(f"prediction {folder}: waypoints hold NaN or inf (rows "
                             f"{np.flatnonzero(~np.isfinite(waypoints).all(axis=1)).tolist()}): a non-finite plan "
                             "cannot be scored")
    return sem, waypoints


def _pose_matrix(pose: dict, where: str) -> np.ndarray:
    """[4, 4] float64 ego -> global of an Occ3D ``ego_pose`` record (translation, rotation (w, x, y, z))."""
    try:
        return pose_matrix_wxyz(pose["translation"], pose["rotation"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{where}: ego_pose needs 'translation' (3 numbers) and 'rotation' (w, x, y, z): "
                         f"{exc}") from exc


def evaluate_predictions(pred_root: str | Path, gt_root: str | Path, camera_mask: bool = True,
                         grid: GridConfig = OCC3D_GRID, num_future: int = NUM_FUTURE,
                         method: str | None = None) -> EvalReport:
    """Score saved predictions against Occ3D ground truth (format in the module docstring).

    Args:
        pred_root: folder of ``<scene>/<token>/`` prediction folders.
        gt_root: Occ3D root with ``gts/`` and ``annotations.json`` (the ``gts`` folder itself works too
            when ``annotations.json`` sits beside it).
        camera_mask: score only voxels with the future GT's ``mask_camera``.
        num_future: K, future steps scored (predictions may hold more; fewer is an error).

    Returns:
        :class:`EvalReport`.
    """
    from gem_core.data.occ3d import label_path, load_labels

    pred_root, gt_root = Path(pred_root), Path(gt_root)
    if gt_root.name == "gts" and not (gt_root / "gts").is_dir():
        gt_root = gt_root.parent
    ann_path = gt_root / "annotations.json"
    if not ann_path.is_file():
        raise FileNotFoundError(f"{ann_path} not found: the GT root needs Occ3D's annotations.json to order "
                                "future keyframes (scene_infos[scene][token]['next'])")
    with open(ann_path, encoding="utf-8") as f:
        ann = json.load(f)
    infos = ann.get("scene_infos") if isinstance(ann, dict) else None
    if not isinstance(infos, dict):
        raise ValueError(f"{ann_path}: lacks the 'scene_infos' mapping")
    found = list(pred_root.glob("*/*/labels.npz")) + list(pred_root.glob("*/*/future_1.npz"))
    folders = sorted({p.parent for p in found})
    if not folders:
        raise FileNotFoundError(f"no predictions under {pred_root} (expected <scene>/<token>/labels.npz)")
    by_range = RangeOccupancyMetrics(num_future, grid, use_camera_mask=camera_mask)  # the whole = the bands' sum
    plan = PlanningMetrics(num_future)
    n = 0
    for folder in folders:
        scene, token = folder.parent.name, folder.name
        frames = infos.get(scene)
        if not isinstance(frames, dict) or token not in frames:
            raise ValueError(f"prediction {folder}: {ann_path} has no frame {token} in scene {scene}")
        sem, waypoints = load_prediction(folder, grid)
        if sem.shape[0] < num_future:
            raise ValueError(f"prediction {folder}: {sem.shape[0]} future steps, expected at least {num_future}")
        future_tokens: list[str | None] = []
        cur = token
        for _ in range(num_future):
            nxt = frames.get(cur, {}).get("next") if cur is not None else None
            cur = nxt if nxt and nxt in frames else None
            future_tokens.append(cur)
        gt_labels = np.full((num_future, *grid.shape), 17, np.uint8)
        valid = np.zeros(num_future, bool)
        for k, ft in enumerate(future_tokens):
            if ft is None:
                continue
            lab = load_labels(label_path(gt_root, scene, ft), grid)  # names from annotations.json, checked
            gt_labels[k], valid[k] = lab.semantics, True
            step_mask = torch.from_numpy(lab.mask_camera)
            by_range.update(torch.from_numpy(sem[k].astype(np.int64)),
                            torch.from_numpy(lab.semantics.astype(np.int64)), step_mask, step=k)
        if waypoints is not None and valid.any() and "ego_pose" in frames[token]:
            now = np.linalg.inv(_pose_matrix(frames[token]["ego_pose"], f"{ann_path} {scene}/{token}"))
            gt_wp = np.zeros((num_future, 2))
            for k, ft in enumerate(future_tokens):
                if ft is not None:
                    rel = now @ _pose_matrix(frames[ft]["ego_pose"], f"{ann_path} {scene}/{ft}")
                    gt_wp[k] = rel[:2, 3]
            plan.update(torch.from_numpy(waypoints[:num_future, :2])[None], torch.from_numpy(gt_wp)[None],
                        torch.from_numpy(gt_labels.astype(np.int64))[None], grid, torch.from_numpy(valid)[None])
        n += 1
    return EvalReport(occupancy=by_range.total(), planning=plan if plan.l2_count.sum() > 0 else None, samples=n,
                      camera_mask=camera_mask, by_range=by_range, method=method or pred_root.name)


# --- command line ------------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gem-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", help="dataset root (model mode)")
    p.add_argument("--occ3d-root", help="Occ3D-nuScenes folder (gts/, annotations.json): the labels in model mode "
                   "(default: --data); the same as --gt in file mode")
    p.add_argument("--version", default="v1.0-trainval", help="nuScenes table folder (model mode)")
    p.add_argument("--split", default="val", help="split to evaluate (model mode)")
    p.add_argument("--checkpoint", help="GEM checkpoint (model mode; not needed for --baseline copy-last)")
    p.add_argument("--preset", help="refuse a checkpoint whose config differs from this preset")
    p.add_argument("--baseline", default="none", choices=BASELINES,
                   help="motion-off: zero all velocities; copy-last: current GT copied to every future step")
    p.add_argument("--samples", type=int, help="evaluate only the first N samples")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--pred", help="folder of saved predictions <scene>/<token>/labels.npz (file mode)")
    p.add_argument("--gt", help="Occ3D root with gts/ and annotations.json (file mode)")
    p.add_argument("--no-camera-mask", action="store_true", help="score every voxel (default: camera mask on)")
    p.add_argument("--json", help="write the scores as JSON to this file ('-' = stdout)")
    p.add_argument("--method", help="name shown in the tables")
    p.add_argument("--progress", action="store_true", help="tqdm bar (model mode)")
    p.add_argument("--debug", action="store_true", help="on an error, print the traceback (default: one line)")
    return p


def main(argv: list[str] | None = None) -> int:
    """``gem-eval``: 0 on success; a bad input file or argument prints one ``gem-eval: error:`` line naming it
    and returns 1 (``--debug``: the traceback too)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return _main(args, parser)
    except (ValueError, OSError, RuntimeError) as exc:  # bad files, bad checkpoints, torch errors
        if args.debug:
            traceback.print_exc()
        print(f"gem-eval: error: {exc}", file=sys.stderr)
        return 1


def _main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    camera_mask = not args.no_camera_mask
    if args.pred and not args.gt and args.occ3d_root:
        args.gt = args.occ3d_root  # in file mode the Occ3D root is the GT root
    if args.pred or args.gt:
        if not (args.pred and args.gt):
            parser.error("file mode needs both --pred and --gt")
        report = evaluate_predictions(args.pred, args.gt, camera_mask=camera_mask, method=args.method)
    else:
        if not args.data:
            parser.error("give --data (with --checkpoint or --baseline copy-last) or --pred/--gt")
        report = _evaluate_from_args(args, parser, camera_mask)
    scores = report.to_dict()
    if args.json != "-":
        print(format_tables(scores))
    if args.json:
        text = json.dumps(scores, indent=2)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n", encoding="utf-8")
    return 0


def _evaluate_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser, camera_mask: bool) -> EvalReport:
    from torch.utils.data import Subset

    from gem_core.checkpoint import load_model
    from gem_core.config import PRESETS, SMALL
    from gem_core.data import DatasetConfig, ImageConfig, OccDataset
    from gem_core.sensors import CAMERA_CHANNELS

    model = None
    if args.checkpoint:
        expected = None
        if args.preset:
            if args.preset not in PRESETS:
                parser.error(f"--preset must be one of {sorted(PRESETS)}")
            expected = PRESETS[args.preset]
        model, cfg = load_model(args.checkpoint, expected, args.device)
    elif args.baseline != "copy-last":
        parser.error("--checkpoint is required unless --baseline copy-last")
    else:
        cfg = PRESETS[args.preset] if args.preset else SMALL
    ds_cfg = DatasetConfig(image=ImageConfig(image_size=tuple(cfg.image_size)), num_history=cfg.num_history,
                           num_future=cfg.num_waypoints, cameras=CAMERA_CHANNELS[: cfg.num_cameras],
                           load_lidar=cfg.anchor_init == "lidar", load_boxes=True)
    dataset = OccDataset(args.data, version=args.version, split=args.split, config=ds_cfg,
                         occ3d_root=args.occ3d_root)
    if args.samples is not None:
        dataset = Subset(dataset, list(range(min(args.samples, len(dataset)))))
    return evaluate_model(model, dataset, baseline=args.baseline, camera_mask=camera_mask, device=args.device,
                          grid=cfg.grid, label_grid=ds_cfg.grid, progress=args.progress, method=args.method)


if __name__ == "__main__":
    sys.exit(main())
