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


def test_draw_path_marks_pixels() -> None:
    grid = GridConfig()
    img = np.zeros((400, 400, 3), dtype=np.uint8)
    draw_path(img, np.array([[2.0, 0.0], [4.0, 0.0], [6.0, 0.5]]), grid, scale=2)
    assert img[:, :, 1].max() == 255
