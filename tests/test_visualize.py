"""BEV pictures: orientation (x forward = up, y left = left) and colours."""

from __future__ import annotations

import numpy as np

from gem_core.classes import CLASS_COLORS, CLASS_INDEX, FREE
from gem_core.config import GridConfig
from gem_core.visualize import bev_from_labels, bev_from_points, draw_path


def test_bev_orientation_and_top_voxel() -> None:
    grid = GridConfig(x_range=(-4.0, 4.0), y_range=(-4.0, 4.0), z_range=(-1.0, 0.6), voxel_size=0.4)
    labels = np.full(grid.shape, FREE, dtype=np.int64)
    car, road = CLASS_INDEX["car"], CLASS_INDEX["driveable_surface"]
    labels[19, 10, 0] = road      # far forward, centre: road under a car
    labels[19, 10, 2] = car
    labels[10, 19, 0] = road      # far left
    img = bev_from_labels(labels, grid, scale=1)
    assert img.shape == (20, 20, 3)
    # forward -> top row; column from y: y index 10 -> col 20 - 1 - 10 = 9
    assert tuple(img[0, 9]) == CLASS_COLORS[car]          # the higher voxel wins
    assert tuple(img[9, 0]) == CLASS_COLORS[road]         # left -> left edge
    sparse = bev_from_points(np.array([[3.8, 0.2, 0.0]]), np.array([car]), grid, scale=1)
    assert tuple(sparse[0, 9]) == CLASS_COLORS[car]


def test_draw_path_marks_the_waypoints_where_they_are() -> None:
    """Each waypoint is a green dot at its own pixel (x forward = up, y left = left; 0.2 m per pixel here), the
    path runs from the ego, the ego box is white, and nothing is drawn behind or beside the path."""
    grid = GridConfig()
    img = np.zeros((400, 400, 3), dtype=np.uint8)
    waypoints = np.array([[6.0, 0.0], [12.0, 0.0], [18.0, 4.0]])
    draw_path(img, waypoints, grid, scale=2)
    green = (img[:, :, 1] == 255) & (img[:, :, 0] == 0) & (img[:, :, 2] == 0)
    for x, y in waypoints:
        row, col = int(round((40.0 - x) / 0.2)), int(round((40.0 - y) / 0.2))
        assert green[row, col], f"waypoint ({x}, {y}) m is not green at pixel (row {row}, col {col})"
    # (18, 4): 4 m to the left is left of the image centre column 200, 18 m forward is above the ego
    assert green[110, 180] and not green[110, 220]
    # the segment between the first two waypoints, on the centre column
    assert green[150, 200]
    # nothing behind the ego or far to the right
    assert not green[260:, :].any() and not green[:, 260:].any()
    # the ego box (white, anti-aliased) around the image centre: its right side 0.93 m right, col 200 + 4.6
    grey = (img.min(-1) > 100) & (img.max(-1) - img.min(-1) < 10)
    assert grey[192:206, 203:207].any(axis=1).all(), "the ego box's right side is missing"
    assert not grey[:150].any(), "white pixels far ahead of the ego"
