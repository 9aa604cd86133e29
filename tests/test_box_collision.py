"""Box-based collision (the paper's Table 2, OccWorld / ST-P3) beside the occupancy variant, on a
hand-built case whose answer is worked out by hand, and end to end through gem-eval's model mode."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from gem_core.config import OCC3D_GRID, SMALL
from gem_core.evaluate import EvalReport, format_tables
from gem_core.metrics import OccupancyMetrics, PlanningMetrics, box_collisions

CAR, PED = 4, 7


def _box(step, x, y, length, width, yaw=0.0):
    return [float(step), x, y, yaw, length, width]


def hand_built():
    """Two samples, six steps (waypoints 0.5 s apart), current ego frame; steps 3-5 hold no boxes.

    Sample 0 plans straight ahead (y = 0); its GT path runs 3 m to the left. Step 1: a 4 m x 2 m car at
    (6.5, 0) overlaps the planned ego box (centre 4.5 m, reaching 6.54 m) but not the GT one -> a hit.
    Step 2: a pedestrian at (6.5, 3) stands on the GT path -> the GT collides there (not a hit).
    Sample 1 plans exactly its GT path; at step 2 a car at (3.5, 0) overlaps both -> GT collides, no hit.

    Box-based rates (hits / all 2 samples): [0, 1/2, 0, 0, 0, 0]. The occupancy variant divides by the
    samples whose GT path is clear: [0/2, 1/2, NaN (both GT paths collide at step 2), 0, 0, 0].
    """
    steps = torch.arange(1, 7, dtype=torch.float64)
    straight = lambda dx, y: torch.stack([dx * steps, torch.full_like(steps, y)], -1)  # noqa: E731
    pred = torch.stack([straight(2.0, 0.0), straight(1.0, 0.0)])
    gt = torch.stack([straight(2.0, 3.0), straight(1.0, 0.0)])
    boxes = [torch.tensor([_box(0, 10.0, 0.0, 4.0, 2.0), _box(1, 6.5, 0.0, 4.0, 2.0), _box(2, 6.5, 3.0, 0.6, 0.6)]),
             torch.tensor([_box(2, 3.5, 0.0, 4.0, 2.0)])]
    return pred, gt, boxes


def rasterise_labels(boxes: list[torch.Tensor], steps: int) -> torch.Tensor:
    """[B, K, X, Y, Z] Occ3D labels with the boxes' voxel columns (centre inside) set to car / pedestrian."""
    g = OCC3D_GRID
    xs = g.x_range[0] + (np.arange(g.shape[0]) + 0.5) * g.voxel_size
    ys = g.y_range[0] + (np.arange(g.shape[1]) + 0.5) * g.voxel_size
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    out = torch.full((len(boxes), steps, *g.shape), 17, dtype=torch.int64)
    for b, bx in enumerate(boxes):
        for k, x, y, yaw, length, width in bx.tolist():
            dx, dy = gx - x, gy - y
            inside = (np.abs(dx * math.cos(yaw) + dy * math.sin(yaw)) <= length / 2) & \
                     (np.abs(-dx * math.sin(yaw) + dy * math.cos(yaw)) <= width / 2)
            out[b, int(k)][torch.from_numpy(inside)] = PED if width < 1 else CAR
    return out


def test_hand_built_case_box_and_occupancy_denominators():
    pred, gt, boxes = hand_built()
    off = [False] * 3
    assert box_collisions(pred, boxes).tolist() == [[False, True, False] + off, [False, False, True] + off]
    assert box_collisions(gt, boxes).tolist() == [[False, False, True] + off, [False, False, True] + off]
    plan = PlanningMetrics(6)
    plan.update(pred, gt, rasterise_labels(boxes, 6), OCC3D_GRID)
    plan.update_boxes(pred, gt, boxes)
    assert plan.box_collision_per_step() == pytest.approx([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    occ = plan.collision_per_step()
    assert occ[:2] == pytest.approx([0.0, 0.5]) and math.isnan(occ[2]) and occ[3:] == [0.0, 0.0, 0.0]
    # ST-P3 "1 s" = mean over steps 0-1; "2 s" over 0-3.
    assert plan.box_collision().s1 == pytest.approx(0.25) and plan.box_collision().s2 == pytest.approx(0.125)
    # Reported side by side with both denominators named.
    occupancy = OccupancyMetrics(6)
    occupancy.update(torch.zeros(1, 6, 4, 4, 2, dtype=torch.int64), torch.zeros(1, 6, 4, 4, 2, dtype=torch.int64))
    scores = EvalReport(occupancy, plan, samples=2, camera_mask=False, method="hand").to_dict()
    assert scores["planning"]["collision_box_per_step"] == pytest.approx([0.0, 0.5, 0.0, 0.0, 0.0, 0.0])
    assert "all samples" in scores["planning"]["collision_box_denominator"]
    assert "does not collide" in scores["planning"]["collision_denominator"]
    text = format_tables(scores)
    assert "box-based" in text and "all samples" in text and "occupancy collision denominator" in text


def test_box_test_follows_heading_and_misses_beside_the_path():
    # A car 2.5 m to the side of a straight path: clear (ego half-width 0.925 m + car half-width 1 m < 2.5 m).
    wp = torch.tensor([[[2.0, 0.0]]], dtype=torch.float64)
    assert not box_collisions(wp, [torch.tensor([_box(0, 2.5, 2.5, 4.0, 2.0)])]).any()
    # Turning left 90 degrees: the ego box is rotated; a car across its new long axis is hit.
    wp = torch.tensor([[[0.0, 3.0]]], dtype=torch.float64)  # heading = +90 degrees from the origin
    assert box_collisions(wp, [torch.tensor([_box(0, 0.0, 5.3, 1.0, 1.0)])]).all()
    assert not box_collisions(wp, [torch.tensor([_box(0, 1.6, 3.5, 1.0, 1.0)])]).any()
    with pytest.raises(ValueError, match="M, 6"):
        box_collisions(wp, [torch.zeros(2, 5)])


def test_gem_eval_model_mode_reports_box_collision(tmp_path, capsys):
    from gem_core.checkpoint import save_checkpoint
    from gem_core.data.synth import DEFAULT_VERSION, SynthConfig, generate_dataset
    from gem_core.evaluate import main
    from gem_core.model import GEM
    from gem_core.train import coarse_grid

    root = tmp_path / "synth"
    generate_dataset(root, 1, seed=3, config=SynthConfig(duration=5.5, image_size=(32, 56), camera_hz=2.0,
                                                          lidar_azimuths=90), progress=False)
    cfg = replace(SMALL, num_gaussians=256, num_cameras=1, image_size=(32, 64), grid=coarse_grid(SMALL.grid, 1.6))
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "m.pt", GEM(cfg), cfg)
    out = tmp_path / "s.json"
    assert main(["--data", str(root), "--version", DEFAULT_VERSION, "--split", "all", "--checkpoint", str(ckpt),
                 "--device", "cpu", "--json", str(out)]) == 0
    assert "box-based" in capsys.readouterr().out
    import json

    plan = json.loads(out.read_text())["planning"]
    assert plan["collision_box_stp3"] is not None and len(plan["collision_box_per_step"]) == 6
    assert all(0.0 <= v <= 1.0 for v in plan["collision_box_per_step"])
