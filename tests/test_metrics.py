"""Metrics: hand-computed confusion / mIoU / IoU, horizons, planning L2 and occupancy collisions."""

from __future__ import annotations

import math

import pytest
import torch

from gem_core.classes import FREE
from gem_core.config import GridConfig
from gem_core.metrics import (
    OccupancyMetrics,
    PlanningMetrics,
    at_horizons,
    confusion_matrix,
    ego_box_corners,
    geometry_iou,
    mean_iou,
    occupancy_collisions,
    path_headings,
    per_class_iou,
)


def test_confusion_rows_gt_cols_pred_and_mask():
    gt = torch.tensor([0, 0, 1, 17, 17])
    pred = torch.tensor([0, 1, 1, 17, 0])
    conf = confusion_matrix(pred, gt)
    assert conf[0, 0] == 1 and conf[0, 1] == 1 and conf[1, 1] == 1 and conf[17, 17] == 1 and conf[17, 0] == 1
    assert conf.sum() == 5
    masked = confusion_matrix(pred, gt, torch.tensor([True, False, True, True, False]))
    assert masked.sum() == 3 and masked[0, 1] == 0 and masked[17, 0] == 0
    with pytest.raises(ValueError, match="labels must lie"):
        confusion_matrix(torch.tensor([18]), torch.tensor([0]))


def test_miou_and_geometry_iou_hand_case():
    gt = torch.tensor([0, 0, 1, 17, 17, 4])
    pred = torch.tensor([0, 1, 1, 17, 0, 17])
    conf = confusion_matrix(pred, gt)
    iou = per_class_iou(conf)
    # class 0: TP 1, row 2, col 2 -> 1/3. class 1: TP 1, row 1, col 2 -> 1/2. class 4: TP 0, row 1 -> 0.
    assert iou[0].item() == pytest.approx(1 / 3)
    assert iou[1].item() == pytest.approx(1 / 2)
    assert iou[4].item() == 0.0
    assert math.isnan(iou[2].item())  # absent from both: NaN, skipped
    assert mean_iou(conf) == pytest.approx((1 / 3 + 1 / 2 + 0) / 3)
    # geometry: occupied GT {0,1,2,5} , occupied pred {0,1,2,4}; TP 3 (idx 0,1,2), FP 1 (idx 4), FN 1 (idx 5)
    assert geometry_iou(conf) == pytest.approx(3 / 5)
    # free (17) is in the matrix but never in the mean
    only_free = confusion_matrix(torch.tensor([17]), torch.tensor([17]))
    assert math.isnan(mean_iou(only_free)) and math.isnan(geometry_iou(only_free))


def test_occupancy_metrics_accumulate_dataset_wide_and_horizons():
    metrics = OccupancyMetrics(num_steps=6)
    gt = torch.full((2, 6, 2, 1, 1), FREE)
    gt[:, :, 0] = 4
    pred = gt.clone()
    pred[0, 3, 0] = FREE  # one miss at step 3 in sample 0
    mask = torch.ones_like(gt, dtype=torch.bool)
    metrics.update(pred, gt, mask)
    miou = metrics.miou_per_step()
    assert miou[1] == 1.0 and miou[3] == pytest.approx(1 / 2)  # dataset-wide: car TP 1 / (2 + 1 - 1)
    iou = metrics.iou()
    assert iou.s1 == 1.0 and iou.s2 == pytest.approx(0.5) and iou.s3 == 1.0
    assert iou.avg == pytest.approx((1 + 0.5 + 1) / 3)
    # mask off the missed voxel: that step is perfect again
    masked = OccupancyMetrics(num_steps=6)
    mask[0, 3, 0] = False
    masked.update(pred, gt, mask)
    assert masked.miou().s2 == 1.0
    unmasked = OccupancyMetrics(num_steps=6, use_camera_mask=False)
    unmasked.update(pred, gt, mask)
    assert unmasked.miou().s2 == pytest.approx(0.5)


def test_at_horizons_picks_steps_1_3_5():
    scores = at_horizons([10.0, 1.0, 20.0, 2.0, 30.0, 3.0])
    assert scores == (1.0, 2.0, 3.0, 2.0)


def test_planning_l2_conventions():
    pm = PlanningMetrics(6)
    gt = torch.zeros(1, 6, 3)
    gt[0, :, 0] = torch.arange(1, 7, dtype=torch.float32)
    pred = gt[..., :2].clone()
    pred[0, :, 1] = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # L2 per step = 1..6
    pm.update(pred, gt)
    assert pm.l2_per_step() == pytest.approx([1, 2, 3, 4, 5, 6])
    st = pm.l2()
    assert (st.s1, st.s2, st.s3) == pytest.approx((1.5, 2.5, 3.5))  # means of 1..2, 1..4, 1..6
    assert st.avg == pytest.approx(2.5)
    single = pm.l2_single()
    assert (single.s1, single.s2, single.s3, single.avg) == pytest.approx((2, 4, 6, 4))


def test_path_headings_and_box():
    wp = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [1.0, 1.0]]])
    h = path_headings(wp)
    assert h[0].tolist() == pytest.approx([0.0, math.pi / 2, math.pi / 2])  # stationary keeps heading
    corners = ego_box_corners(torch.zeros(2), torch.tensor(0.0))
    xs, ys = corners[:, 0], corners[:, 1]
    assert xs.max().item() == pytest.approx(0.5 + 4.084 / 2) and xs.min().item() == pytest.approx(0.5 - 4.084 / 2)
    assert ys.max().item() == pytest.approx(1.85 / 2)


def test_occupancy_collisions_hand_case():
    grid = GridConfig(x_range=(-10.0, 10.0), y_range=(-10.0, 10.0), z_range=(-1.0, 1.0), voxel_size=0.5)
    x, y, z = grid.shape
    labels = torch.full((1, 2, x, y, z), FREE)
    # voxel centre (x, y) = (-10 + 0.5 i + 0.25, ...). A car at x = 7.25 .. 7.75, y = 0.25 (i = 34, 35; j = 20).
    labels[0, 0, 34, 20, 1] = 4
    # step 1: a static "manmade" wall at the same place: not a dynamic class, no collision.
    labels[0, 1, 34, 20, 1] = 15
    straight = torch.tensor([[[5.0, 0.0], [5.0, 0.0]]])   # box x in [3.458, 7.542]: hits x = 7.25
    short = torch.tensor([[[2.0, 0.0], [2.0, 0.0]]])      # box x in [0.458, 4.542]: misses
    sideways = torch.tensor([[[5.0, 1.5], [5.0, 1.5]]])   # box y in [0.575, 2.425] with heading ~0.29 rad
    assert occupancy_collisions(straight, labels, grid).tolist() == [[True, False]]
    assert occupancy_collisions(short, labels, grid).tolist() == [[False, False]]
    assert occupancy_collisions(straight, labels, grid, headings=torch.full((1, 2), math.pi / 2)).tolist() == [[False, False]]
    # centre (5.48, 1.64), heading 0.29 rad: the car is 1.84 m to the right of the axis, outside the 0.925 m half-width
    assert occupancy_collisions(sideways, labels, grid).tolist() == [[False, False]]


def test_collision_rates_exclude_gt_collisions():
    grid = GridConfig(x_range=(-10.0, 10.0), y_range=(-10.0, 10.0), z_range=(-1.0, 1.0), voxel_size=0.5)
    x, y, z = grid.shape
    k = 6
    labels = torch.full((2, k, x, y, z), FREE)
    labels[:, :, 34, 20, 0] = 7  # a pedestrian at (7.25, 0.25) in every step of both samples
    gt = torch.zeros(2, k, 3)
    gt[0, :, 0] = 1.0                       # sample 0: GT stays clear (box up to x = 3.54)
    gt[1, :, 0] = 5.0                       # sample 1: GT itself collides -> excluded everywhere
    pred = torch.zeros(2, k, 2)
    pred[0, :, 0] = torch.tensor([1.0, 5.0, 1.0, 5.0, 1.0, 1.0])  # collides at steps 1 and 3
    pred[1, :, 0] = 5.0
    pm = PlanningMetrics(k)
    pm.update(pred, gt, labels, grid)
    assert pm.collision_per_step() == pytest.approx([0, 1, 0, 1, 0, 0])
    single = pm.collision_single()
    assert (single.s1, single.s2, single.s3) == (1.0, 1.0, 0.0)
    st = pm.collision()
    assert (st.s1, st.s2, st.s3) == pytest.approx((0.5, 0.5, 2 / 6))


def test_range_bands_follow_the_distance_from_the_ego():
    """Each voxel column's band is set by its centre's horizontal distance from the ego origin."""
    import torch

    from gem_core.config import OCC3D_GRID
    from gem_core.metrics import RangeOccupancyMetrics, range_bands

    band = range_bands(OCC3D_GRID)
    assert band.shape == (200, 200) and band.dtype == torch.int64
    # column (100, 100) is centred at (0.2, 0.2) m; (124, 100) at (9.8, 0.2); (125, 100) at (10.2, 0.2)
    assert band[100, 100] == 0 and band[124, 100] == 0 and band[125, 100] == 1
    assert band[0, 0] == 3 and band[199, 100] == 3  # the corners and the edges (39.8 m) are beyond 30 m
    assert torch.bincount(band.reshape(-1)).tolist() == [int((band == b).sum()) for b in range(4)]
    with pytest.raises(ValueError, match="increase strictly from 0"):
        range_bands(OCC3D_GRID, (0.0, 20.0, 10.0))
    with pytest.raises(ValueError, match="increase strictly from 0"):
        range_bands(OCC3D_GRID, (5.0, 10.0))
    acc = RangeOccupancyMetrics(2, OCC3D_GRID)
    gt = torch.full((1, 2, 200, 200, 16), 17)
    gt[0, :, 124, 100, 3] = 4   # a car voxel 9.8 m ahead (band 0) and one 10.2 m ahead (band 1)
    gt[0, :, 125, 100, 3] = 4
    pred = gt.clone()
    pred[0, 1, 125, 100, 3] = 17  # missed at step 1 only
    acc.update(pred, gt)
    d = acc.to_dict()
    assert d[0]["class_iou_per_step"][1][4] == pytest.approx(1.0) and d[1]["class_iou_per_step"][1][4] == 0.0
    assert d[1]["class_iou_per_step"][0][4] == pytest.approx(1.0)
    assert sum(b["voxels_per_step"][0] for b in d) == 200 * 200 * 16
