"""The demo's scoring, picture and summary code on tiny synthetic inputs (no ROS graph; the full demo,
``make demo``, is not run here), and the node's default-checkpoint rule."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from gem_core.ingest.sync import NS
from gem_core.classes import CLASS_COLORS, CLASS_INDEX, FREE
from gem_core.config import GridConfig
from gem_core.data.occ3d import dense_ground_truth, dense_labels
from gem_tools import demo
from gem_ros.params import default_values, resolve_checkpoint, validate

GRID = GridConfig(x_range=(-8.0, 8.0), y_range=(-8.0, 8.0), z_range=(-1.0, 0.6), voxel_size=0.4)  # 40 x 40 x 4
CAR, ROAD = CLASS_INDEX["car"], CLASS_INDEX["driveable_surface"]


def centre(i: int, j: int, k: int) -> list[float]:
    return [GRID.x_range[0] + (i + 0.5) * 0.4, GRID.y_range[0] + (j + 0.5) * 0.4, GRID.z_range[0] + (k + 0.5) * 0.4]


def car_scene(i0: int) -> np.ndarray:
    """Road everywhere at k = 0, a 3 x 2 x 2 car whose rear is at row i0."""
    labels = np.full(GRID.shape, FREE, np.int64)
    labels[:, :, 0] = ROAD
    labels[i0:i0 + 3, 30:32, 1:3] = CAR
    return labels


def test_dense_labels_and_dense_ground_truth_round_trip():
    labels = car_scene(30)
    mask = np.zeros(GRID.shape, bool)
    mask[20:, :, :] = True
    keep = (labels != FREE) | mask
    idx = np.argwhere(keep)
    pts = np.zeros(len(idx), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1"), ("visible", "u1")])
    xyz = np.array([centre(*v) for v in idx])
    pts["x"], pts["y"], pts["z"] = xyz.T
    pts["label"] = labels[keep]
    pts["visible"] = mask[keep]
    sem, vis_mask = dense_ground_truth(pts, GRID)
    assert sem.dtype == np.uint8 and vis_mask.dtype == bool  # Occ3D's semantics and mask_camera dtypes
    np.testing.assert_array_equal(sem, labels)
    np.testing.assert_array_equal(vis_mask, mask)
    # points outside the grid are ignored
    assert (dense_labels(np.array([[100.0, 0, 0]]), np.array([CAR]), GRID) == FREE).all()
    np.testing.assert_array_equal(dense_labels(xyz, labels[keep], GRID), np.where(keep, labels, FREE))


def test_score_pair_known_values():
    gt = car_scene(30)
    mask = np.ones(GRID.shape, bool)
    assert demo.score_pair(gt, gt, mask) == (1.0, 1.0)
    pred = gt.copy()
    pred[30:33, 30:32, 1:3] = FREE          # the car missed entirely
    iou, miou = demo.score_pair(pred, gt, mask)
    road = 40 * 40
    assert iou == pytest.approx(road / (road + 12))
    assert miou == pytest.approx((1.0 + 0.0) / 2)   # road perfect, car 0 (classes absent from both are skipped)


def test_match_stamp():
    assert demo.match_stamp([0, 500_000_000, NS], 520_000_000) == 500_000_000
    assert demo.match_stamp([0, NS], 500_000_000) is None
    assert demo.match_stamp([], 0) is None


def test_score_forecasts_against_copy_last():
    t0 = 1_600_000_000 * NS
    mask = np.ones(GRID.shape, bool)
    truth = {t0: (car_scene(30), mask), t0 + NS // 2: (car_scene(33), mask)}   # the car drives 1.2 m in 0.5 s
    future = car_scene(33)
    idx = np.argwhere(future != FREE)
    fc = demo.Forecast(t0, clouds={0.5: (np.array([centre(*v) for v in idx]), future[future != FREE])})
    (s,) = demo.score_forecasts([fc], truth, horizons=(0.5,), grid=GRID)
    assert (s.pairs, s.iou, s.miou) == (1, 1.0, 1.0)
    # copy-last: the car at rows 30..32 instead of 33..35 -> car IoU 0 / 12 voxels; occupied IoU counts them
    road = 40 * 40
    assert s.copy_last_iou == pytest.approx(road / (road + 24))
    assert s.copy_last_miou == pytest.approx(0.5)
    # a horizon without ground truth is not scored
    (none,) = demo.score_forecasts([fc], truth, horizons=(1.0,), grid=GRID)
    assert none.pairs == 0 and math.isnan(none.iou)


def test_forecast_picture_size_and_colours():
    gt = car_scene(30)
    mask = np.ones(GRID.shape, bool)
    mask[:, :, :] = True
    mask[:10] = False                              # the rear quarter unseen: dimmed
    img, iou, miou = demo.forecast_picture(gt, gt, mask, 1.0, GRID, scale=2)
    assert (iou, miou) == (1.0, 1.0)
    bev = 40 * 2
    assert img.shape == (26 + 26 + bev, bev + 4 + bev + 4 + 170, 3) and img.dtype == np.uint8
    # car voxel (31, 30): image row = (X - 1 - i) * scale below the two caption bars, col = (Y - 1 - j) * scale
    row, col = 52 + (40 - 1 - 31) * 2, (40 - 1 - 30) * 2
    assert tuple(img[row, col]) == CLASS_COLORS[CAR]                       # forecast panel
    assert tuple(img[row, bev + 4 + col]) == CLASS_COLORS[CAR]             # ground-truth panel
    # an unseen road voxel (i = 2) is drawn dimmed to 35 %
    dim = tuple(int(v * 0.35) for v in CLASS_COLORS[ROAD])
    assert tuple(img[52 + (40 - 1 - 2) * 2, 2]) == dim


def test_gaussians_picture_draws_class_ellipses_and_arrows():
    q = 2
    world = {
        "means": np.array([[4.0, 4.0, 0.5], [-4.0, -4.0, 0.0]], np.float32),
        "scales": np.array([[1.6, 0.8, 0.7], [1.0, 1.0, 0.2]], np.float32),
        "rotations": np.tile(np.array([1.0, 0, 0, 0], np.float32), (q, 1)),
        "opacity": np.array([0.9, 0.05], np.float32),                 # the second is below min_opacity
        "alpha": np.array([1.0, 1.0], np.float32),
        "vel_dyn": np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32),
        "class_probs": np.full((q, 18), 0.01, np.float32),
    }
    world["class_probs"][:, CAR] = 0.9
    img = demo.gaussians_picture(world, None, GRID, scale=4, half_extent=None)
    assert img.shape == (26 + 160, 160 + 4 + 170, 3)
    body = img[26:, :160]
    # the 1-sigma ellipse of the car: its end 1.6 m ahead along x, i.e. 16 px above the centre pixel
    cx, cy = (8.0 - 4.0) / 0.4 * 4, (8.0 - 4.0) / 0.4 * 4                # (col, row) of the mean
    ring = body[int(cy) - 17:int(cy) - 14, int(cx) - 1:int(cx) + 2].reshape(-1, 3)
    assert any(np.abs(p.astype(int) - CLASS_COLORS[CAR]).max() < 60 for p in ring)
    # the velocity arrow (3 m/s, 1 s = 30 px forward) is white, above the ellipse
    arrow = body[int(cy) - 28:int(cy) - 20, int(cx) - 1:int(cx) + 2].reshape(-1, 3)
    assert (arrow.min(axis=1) > 200).any()
    # zoomed (central +-4 m): the car at (4, 4) m lies at the corner, the picture is 80 px wide at scale 10
    zoom = demo.gaussians_picture(world, np.full(GRID.shape, FREE), GRID, scale=10, half_extent=4.0)
    assert zoom.shape == (26 + 200, 200 + 4 + 170, 3)


def test_plan_and_query_pictures():
    pred = car_scene(30)
    plan = np.array([[1.0 * k, 0.0, 0.0] for k in range(1, 7)])
    true_xy = plan[:, :2] + np.array([0.0, -1.0])
    img = demo.plan_picture(pred, plan, true_xy, 3.0, GRID, scale=2, l2=[0.7] * 6, half_extent=None)
    assert img.shape == (26 + 80, 80 + 4 + 170, 3)
    # the path is green from the ego forwards: x = 2 m straight ahead -> row (8 - 2) / 0.4 * 2, col = 40
    assert tuple(img[26 + 30, 40]) == (0, 255, 0)
    # the true positions are white dots 1 m to the right of the plan: (3, -1) m -> row 25, col (8 + 1) / 0.4 * 2
    assert tuple(img[26 + 25, 45]) == (255, 255, 255)
    assert demo.plan_picture(pred, plan, None, 3.0, GRID, scale=4, half_extent=4.0).shape == (26 + 80, 80 + 4 + 170, 3)
    answers = [{"t": t, "latency_ms": 12.0, "xyz": np.array([centre(31, 30, 1)]), "labels": np.array([CAR]),
                "pose": (t * 2.0, 0.0, 0.0)} for t in (0.8, 1.37, 2.6)]
    q = demo.queries_picture(answers, GRID, scale=2)
    assert q.shape == (26 + 26 + 80, 3 * 80 + 3 * 4 + 170, 3)
    row, col = 52 + (40 - 1 - 31) * 2, (40 - 1 - 30) * 2
    assert tuple(q[row, col]) == CLASS_COLORS[CAR]


def test_summary_numbers_and_markdown(tmp_path):
    scores = [demo.HorizonScore(0.5, 3, 0.5, 0.25, 0.4, 0.2), demo.HorizonScore(1.0, 0, math.nan, math.nan,
                                                                                 math.nan, math.nan)]
    queries = [{"t": 0.8, "latency_ms": 80.0, "success": True, "message": "", "voxels": 10, "pose": [1.0, 0.0, 0.0],
                "xyz": np.zeros((10, 3))}, {"t": 2.6, "latency_ms": 120.0, "success": True, "message": "",
                                            "voxels": 4, "pose": [5.0, 0.1, 0.0]}]
    metrics = demo.summarise(scores, queries, {"keyframes_forecast": 13, "plan_l2_m": [0.1, 0.2]})
    assert metrics["horizons"]["0.5"] == {"pairs": 3, "iou": 0.5, "miou": 0.25, "copy_last_iou": 0.4,
                                          "copy_last_miou": 0.2}
    assert metrics["horizons"]["1.0"]["iou"] is None
    assert metrics["query_latency_ms"] == {"mean": 100.0, "max": 120.0}
    assert "xyz" not in metrics["queries"][0]
    json.dumps(metrics)  # JSON-ready
    md = demo.summary_markdown(metrics)
    assert "| 0.5 | 3 | 0.500 | 0.250 | 0.400 | 0.200 |" in md
    assert "| 1.0 | 0 | n/a | n/a | n/a | n/a |" in md
    assert "**13**" in md and "| 2.6 | 120.000 | 4 | 5.00, 0.10, 0.00 |" in md


def test_default_checkpoint_rule(tmp_path):
    defaults = default_values()
    explicit = tmp_path / "mine.pt"
    assert validate({**defaults, "checkpoint": str(explicit)}).checkpoint == str(explicit)
    # a configuration other than the shipped one (SMALL without overrides) never gets the shipped model
    small = validate({**defaults, "model_num_gaussians": 128, "model_image_size": [64, 112]})
    assert small.checkpoint == "" and resolve_checkpoint(replace(small, checkpoint="")) == ""
    # defaults: the shipped model when it is there, else "" (random model, with the node's warning)
    found = demo.REPO / "models" / "gem_small_synth.pt"
    assert validate(defaults).checkpoint == (str(found) if found.is_file() else "")


def test_gaussians_picture_keeps_dynamic_primitives_first():
    q = 30
    rng = np.random.default_rng(0)
    world = {
        "means": np.c_[rng.uniform(-6, 6, (q, 2)), np.zeros(q)].astype(np.float32),
        "scales": np.full((q, 3), 0.5, np.float32),
        "rotations": np.tile(np.array([1.0, 0, 0, 0], np.float32), (q, 1)),
        "opacity": np.linspace(0.9, 0.2, q).astype(np.float32),
        "alpha": np.ones(q, np.float32), "vel_dyn": np.zeros((q, 3), np.float32),
        "class_probs": np.full((q, 18), 0.01, np.float32),
    }
    world["class_probs"][:, ROAD] = 0.9
    world["class_probs"][-1, CAR] = 0.95          # the least opaque one is a car
    world["means"][-1] = [-6.0, 6.0, 0.0]           # behind and to the left: bottom-left of the picture
    img = demo.gaussians_picture(world, None, GRID, scale=4, max_primitives=5, half_extent=None)
    body = img[26:, :160]
    cx, cy = int((8.0 - 6.0) / 0.4 * 4), int((8.0 + 6.0) / 0.4 * 4)   # (col, row) of (-6, 6) m
    patch = body[cy - 7:cy + 8, cx - 7:cx + 8].reshape(-1, 3).astype(int)
    assert (np.abs(patch - CLASS_COLORS[CAR]).max(axis=1) < 60).any()


def test_in_forecast_frames_moves_clouds_by_the_ego_motion():
    # the ego drives 5 m/s along x and turns 90° by t = 1 s: a point 6 m ahead of the observed ego is, in the
    # ego frame at t = 1 s (at x = 5, y = 0 in odom, heading +y), at x = 0, y = -1 (behind is -x, right is -y)
    def pose(x: float, y: float, yaw: float) -> np.ndarray:
        m = np.eye(4)
        m[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
        m[:2, 3] = x, y
        return m
    odom = [(0, pose(0, 0, 0)), (NS // 2, pose(2.5, 0, 0.3)), (NS, pose(5, 0, math.pi / 2))]
    fc = demo.Forecast(0, clouds={1.0: (np.array([[6.0, 0.0, 0.2]], np.float32), np.array([CAR])),
                                  2.0: (np.array([[1.0, 0.0, 0.0]], np.float32), np.array([CAR]))})
    (moved,) = demo.in_forecast_frames([fc], odom, grid=GRID)
    xyz, labels = moved.clouds[1.0]
    assert xyz.shape == (8, 3) and (labels == CAR).all()                  # 2 x 2 x 2 sub-voxel points
    np.testing.assert_allclose(xyz.mean(0), [0.0, -1.0, 0.2], atol=1e-5)
    np.testing.assert_allclose(np.ptp(xyz, axis=0), [0.2, 0.2, 0.2], atol=1e-5)
    assert 2.0 not in moved.clouds  # no odometry at t = 2 s: left out, not scored in the wrong frame
    # coverage: the future grid's voxels whose centre lies in the observation's grid box (16 m square). A future
    # point (fx, fy) is at observation (5 - fy, fx): the future ego's own voxel (observation (4.9, 0.1)) and one
    # 7 m behind it (observation (4.9, -7.1)) are covered, one 7 m to its right (observation (12.1, 0.1)) is not
    cov = moved.coverage[1.0]
    assert cov.shape == GRID.shape
    ij = lambda x, y: (int((x - GRID.x_range[0]) // 0.4), int((y - GRID.y_range[0]) // 0.4))  # noqa: E731
    assert cov[(*ij(0.1, 0.1), 1)]
    assert cov[(*ij(-7.1, 0.1), 1)]
    assert not cov[(*ij(0.1, -7.1), 1)]
