"""gem-eval in file mode (--pred/--gt) on hand-made Occ3D label files with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gem_core.config import OCC3D_GRID
from gem_core.data.occ3d import Occ3DLabels, save_labels
from gem_core.evaluate import evaluate_predictions, format_tables, load_prediction, main

SHAPE = OCC3D_GRID.shape  # (200, 200, 16)
K = 6


def _labels(car_cells: list[tuple[int, int, int]], visible=None) -> Occ3DLabels:
    sem = np.full(SHAPE, 17, np.uint8)
    sem[:, :, 0] = 11  # driveable surface everywhere at the bottom layer
    for c in car_cells:
        sem[c] = 4
    mask = np.zeros(SHAPE, bool) if visible is not None else np.ones(SHAPE, bool)
    if visible is not None:
        mask[visible] = True
    return Occ3DLabels(sem, mask.copy(), mask)


def _write_gt(root, tokens_by_scene, gts):
    infos = {}
    for scene, tokens in tokens_by_scene.items():
        infos[scene] = {}
        for i, tok in enumerate(tokens):
            infos[scene][tok] = {
                "prev": tokens[i - 1] if i else "", "next": tokens[i + 1] if i + 1 < len(tokens) else "",
                "ego_pose": {"translation": [2.0 * i, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]},
            }
            save_labels(root / "gts" / scene / tok / "labels.npz", gts[tok])
    (root / "annotations.json").write_text(json.dumps({"train_split": [], "val_split": list(tokens_by_scene),
                                                       "scene_infos": infos}))


@pytest.fixture()
def dataset(tmp_path):
    """One scene of 8 keyframes; a car at voxel (120, 100, 1) in frames 1..7 (ego drives +2 m per frame)."""
    tokens = [f"tok{i}" for i in range(8)]
    gts = {t: _labels([] if i == 0 else [(120, 100, 1)]) for i, t in enumerate(tokens)}
    gt_root = tmp_path / "occ3d"
    _write_gt(gt_root, {"scene-0001": tokens}, gts)
    return gt_root, tokens, gts


def test_perfect_predictions_score_one_and_plan_zero(tmp_path, dataset):
    gt_root, tokens, gts = dataset
    pred = tmp_path / "pred"
    sem = np.stack([gts[tokens[k]].semantics for k in range(1, K + 1)])
    wp = np.array([[2.0 * k, 0.0] for k in range(1, K + 1)])
    (pred / "scene-0001" / "tok0").mkdir(parents=True)
    np.savez_compressed(pred / "scene-0001" / "tok0" / "labels.npz", semantics=sem, waypoints=wp)
    rep = evaluate_predictions(pred, gt_root).to_dict()
    assert rep["samples"] == 1
    assert rep["occupancy"]["miou"] == {"1s": 1.0, "2s": 1.0, "3s": 1.0, "avg": 1.0}
    assert rep["occupancy"]["iou"]["avg"] == 1.0
    assert rep["planning"]["l2_stp3"]["avg"] == pytest.approx(0.0)
    # The car's voxel centre is at x = 8.2 m; GT waypoint k (1-based) is at x = 2k, its box spans
    # [2k - 1.542, 2k + 2.542] m, which covers 8.2 m for k = 3, 4 (step indices 2, 3): the GT collides
    # there, so those steps are excluded; elsewhere the (identical) plan does not collide.
    assert rep["planning"]["collision_per_step"][0] == 0.0
    assert rep["planning"]["collision_per_step"][2] is None and rep["planning"]["collision_per_step"][3] is None


def test_known_errors_and_mask_default(tmp_path, dataset):
    gt_root, tokens, gts = dataset
    pred = tmp_path / "pred"
    folder = pred / "scene-0001" / "tok0"
    folder.mkdir(parents=True)
    # Per-step files: steps 1..6. Step index 1 (1 s) predicts the car one voxel off (x = 121).
    for k in range(1, K + 1):
        sem = gts[tokens[k]].semantics.copy()
        if k == 2:
            sem[120, 100, 1] = 17
            sem[121, 100, 1] = 4
        np.savez_compressed(folder / f"future_{k}.npz", semantics=sem)
    rep = evaluate_predictions(pred, gt_root).to_dict()
    miou = rep["occupancy"]["miou_per_step"]
    # Step 1: car IoU = 0 / (1 + 1 - 0) = 0; driveable surface 1 -> mIoU = (0 + 1) / 2.
    assert miou[1] == pytest.approx(0.5) and miou[0] == 1.0 and miou[3] == 1.0
    n_occ = 200 * 200 + 1  # bottom layer + the car
    assert rep["occupancy"]["iou_per_step"][1] == pytest.approx((n_occ - 1) / (n_occ + 1))
    assert rep["occupancy"]["miou"]["1s"] == pytest.approx(0.5)
    assert rep["occupancy"]["miou"]["avg"] == pytest.approx((0.5 + 1 + 1) / 3)
    assert rep["planning"] is None  # no waypoints given
    assert rep["camera_mask"] is True


def test_camera_mask_excludes_invisible_voxels(tmp_path):
    tokens = [f"t{i}" for i in range(7)]
    visible = (slice(0, 100), slice(None), slice(None))  # only the rear half is visible
    gts = {t: _labels([(150, 50, 2)], visible) for t in tokens}
    gt_root = tmp_path / "occ3d"
    _write_gt(gt_root, {"scene-0002": tokens}, gts)
    folder = tmp_path / "pred" / "scene-0002" / "t0"
    folder.mkdir(parents=True)
    sem = np.stack([gts[t].semantics for t in tokens[1:]])
    sem[:, 150, 50, 2] = 17  # the invisible car is missed
    np.savez_compressed(folder / "labels.npz", semantics=sem)
    masked = evaluate_predictions(tmp_path / "pred", gt_root).to_dict()
    assert masked["occupancy"]["miou"]["avg"] == 1.0  # car not visible: class absent -> NaN, skipped
    unmasked = evaluate_predictions(tmp_path / "pred", gt_root, camera_mask=False).to_dict()
    assert unmasked["occupancy"]["miou"]["avg"] == pytest.approx(0.5)  # car IoU 0, surface 1


def test_cli_json_and_tables(tmp_path, dataset, capsys):
    gt_root, tokens, gts = dataset
    folder = tmp_path / "pred" / "scene-0001" / "tok1"  # only 6 future frames exist after tok1
    folder.mkdir(parents=True)
    sem = np.stack([gts[tokens[1 + k]].semantics for k in range(1, K + 1)])
    np.savez_compressed(folder / "labels.npz", semantics=sem)
    out = tmp_path / "scores.json"
    assert main(["--pred", str(tmp_path / "pred"), "--gt", str(gt_root / "gts"), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mIoU (%)" in printed and "100.00" in printed
    scores = json.loads(out.read_text())
    assert scores["occupancy"]["miou"]["avg"] == 1.0
    assert "Planning: not scored" in format_tables(scores)


def test_truncated_scene_skips_missing_steps(tmp_path, dataset):
    gt_root, tokens, gts = dataset
    folder = tmp_path / "pred" / "scene-0001" / "tok4"  # only tok5..tok7 exist after tok4
    folder.mkdir(parents=True)
    sem = np.stack([gts[tokens[min(4 + k, 7)]].semantics for k in range(1, K + 1)])
    np.savez_compressed(folder / "labels.npz", semantics=sem)
    rep = evaluate_predictions(tmp_path / "pred", gt_root).to_dict()
    assert rep["occupancy"]["miou_per_step"][:3] == [1.0, 1.0, 1.0]
    assert rep["occupancy"]["miou_per_step"][3] is None  # nothing counted


def test_bad_prediction_files_are_named(tmp_path, dataset):
    gt_root, _, _ = dataset
    folder = tmp_path / "pred" / "scene-0001" / "tok0"
    folder.mkdir(parents=True)
    np.savez_compressed(folder / "labels.npz", semantics=np.zeros((6, 10, 10, 16), np.uint8))
    with pytest.raises(ValueError, match="labels.npz"):
        load_prediction(folder)
    with pytest.raises(ValueError, match="labels.npz"):
        evaluate_predictions(tmp_path / "pred", gt_root)
    with pytest.raises(FileNotFoundError, match="annotations.json"):
        evaluate_predictions(tmp_path / "pred", tmp_path)


def test_copy_last_baseline_on_a_synth_scene(tmp_path):
    """Model mode's copy-last baseline over a real (tiny) gem-synth scene, checked against a direct count."""
    import torch

    from gem_core.config import SMALL
    from gem_core.data import DatasetConfig, ImageConfig, OccDataset
    from gem_core.data.synth import DEFAULT_VERSION, SynthConfig, generate_dataset
    from gem_core.evaluate import evaluate_model, format_tables
    from gem_core.metrics import confusion_matrix, geometry_iou, mean_iou

    root = tmp_path / "synth"
    generate_dataset(root, 1, seed=3, config=SynthConfig(duration=5.5, image_size=(32, 56), camera_hz=2.0),
                     progress=False)
    ds = OccDataset(root, version=DEFAULT_VERSION, split="all",
                    config=DatasetConfig(image=ImageConfig((32, 64)), num_history=5, num_future=6,
                                         cameras=("CAM_FRONT",), load_lidar=False))
    report = evaluate_model(None, ds, baseline="copy-last", grid=SMALL.grid)
    scores = report.to_dict()
    assert scores["planning"] is None and scores["samples"] == len(ds) == 2
    for k in (0, 5):
        conf = sum(confusion_matrix(s.current_labels, s.future_labels[k], s.future_mask[k])
                   for s in (ds[0], ds[1]))
        assert torch.equal(report.occupancy.confusion[k], conf)
        assert scores["occupancy"]["miou_per_step"][k] == pytest.approx(mean_iou(conf))
        assert scores["occupancy"]["iou_per_step"][k] == pytest.approx(geometry_iou(conf))
    # the scene moves: copying the present forward is not perfect 3 s ahead
    assert scores["occupancy"]["miou_per_step"][5] < 1.0
    # ... but it is the present exactly: t = 0 is scored against the keyframe's own labels
    present_conf = sum(confusion_matrix(s.current_labels, s.current_labels, s.current_mask) for s in (ds[0], ds[1]))
    assert torch.equal(report.present.confusion[0], present_conf)
    assert scores["present"]["miou"] == pytest.approx(1.0) and scores["present"]["iou"] == pytest.approx(1.0)
    assert "present (t = 0)" in format_tables(scores)
    # by range: the bands' matrices sum to the whole one, and the nearest band is the count within 10 m
    from gem_core.metrics import range_bands

    assert torch.equal(report.by_range.confusion.sum(dim=1), report.occupancy.confusion)
    assert torch.equal(report.present_by_range.confusion.sum(dim=1), report.present.confusion)
    near = (range_bands(SMALL.grid) == 0)[..., None]
    conf_near = sum(confusion_matrix(s.current_labels, s.future_labels[5], s.future_mask[5] & near)
                    for s in (ds[0], ds[1]))
    assert torch.equal(report.by_range.confusion[5, 0], conf_near)
    bands = scores["by_range"]["forecast"]
    assert [(b["from_m"], b["to_m"]) for b in bands] == [(0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, None)]
    assert bands[0]["miou_per_step"][5] == pytest.approx(mean_iou(conf_near))
    assert scores["by_range"]["present"][0]["iou_per_step"][0] == pytest.approx(1.0)
    assert "By distance from the ego" in format_tables(scores) and ">= 30 m" in format_tables(scores)
    # a band with nothing in it (NaN scores, None in JSON) prints dashes, not an error
    empty = json.loads(json.dumps(scores))
    empty["by_range"]["forecast"][3]["miou_per_step"] = [None] * 6
    empty["by_range"]["forecast"][3]["iou_per_step"] = [None] * 6
    assert ">= 30 m" in format_tables(empty)
    assert main_json_roundtrip(root, tmp_path) == pytest.approx(scores["occupancy"]["miou"]["avg"])


def main_json_roundtrip(root, tmp_path):
    from gem_core.data.synth import DEFAULT_VERSION

    out = tmp_path / "copy.json"
    assert main(["--data", str(root), "--version", DEFAULT_VERSION, "--split", "all", "--baseline", "copy-last",
                 "--preset", "SMALL", "--json", str(out)]) == 0
    return json.loads(out.read_text())["occupancy"]["miou"]["avg"]
