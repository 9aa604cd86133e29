"""Bird's-eye pictures of occupancy, Gaussian primitives and plans (numpy + OpenCV, no ROS).

Image convention: the ego at the centre, x (forward) pointing up, y (left) pointing left, one pixel per
``pixels_per_voxel`` of the grid. All functions return RGB uint8 images [H, W, 3].
"""

from __future__ import annotations

import cv2
import numpy as np

from gem_core.classes import CLASS_COLORS, CLASS_NAMES, FREE
from gem_core.config import GridConfig
from gem_core.data.occ3d import dense_labels

_PALETTE = np.array(CLASS_COLORS, dtype=np.uint8)
_BACKGROUND = (24, 24, 24)


def _metres_to_pixels(xy: np.ndarray, grid: GridConfig, scale: int) -> np.ndarray:
    """Ego-frame (x, y) metres [..., 2] -> (col, row) pixels [..., 2] of a BEV image."""
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    res = grid.voxel_size / scale
    col = (y1 - xy[..., 1]) / res
    row = (x1 - xy[..., 0]) / res
    return np.stack([col, row], axis=-1)


def bev_from_labels(labels: np.ndarray, grid: GridConfig, scale: int = 2, mask: np.ndarray | None = None) -> np.ndarray:
    """Top-down picture of a semantic grid: each column shows its highest non-free voxel.

    Args:
        labels: [X, Y, Z] int Occ3D labels (17 = free).
        grid: the grid the labels live on.
        scale: pixels per voxel.
        mask: optional [X, Y, Z] bool; voxels outside it count as free (e.g. the camera mask).

    Returns:
        [Y*scale, X*scale, 3] RGB uint8 (x forward = up).
    """
    labels = np.asarray(labels)
    if labels.shape != grid.shape:
        raise ValueError(f"labels have shape {labels.shape}, the grid is {grid.shape}")
    occupied = labels != FREE
    if mask is not None:
        occupied &= np.asarray(mask, dtype=bool)
    z_count = labels.shape[2]
    # index of the highest occupied voxel per column (argmax over reversed z of occupancy)
    top = z_count - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    any_occ = occupied.any(axis=2)
    top_label = np.take_along_axis(labels, top[..., None], axis=2)[..., 0]
    img = np.empty((*labels.shape[:2], 3), dtype=np.uint8)
    img[:] = _BACKGROUND
    img[any_occ] = _PALETTE[top_label[any_occ]]
    # array axes (x, y) -> image (row = -x, col = -y)
    img = img[::-1, ::-1].copy()
    return np.ascontiguousarray(np.repeat(np.repeat(img, scale, axis=0), scale, axis=1))


def bev_from_points(centres: np.ndarray, labels: np.ndarray, grid: GridConfig, scale: int = 2) -> np.ndarray:
    """Top-down picture from sparse occupied voxel centres [N, 3] m and their labels [N]."""
    return bev_from_labels(dense_labels(centres, labels, grid), grid, scale)


def draw_gaussians(
    img: np.ndarray,
    means: np.ndarray,
    scales: np.ndarray,
    yaws: np.ndarray,
    labels: np.ndarray,
    velocities: np.ndarray | None,
    grid: GridConfig,
    scale: int = 2,
    arrow_seconds: float = 1.0,
) -> np.ndarray:
    """Draw primitives as class-coloured ellipses (1σ footprint) and velocity arrows onto a BEV image.

    Args:
        img: [H, W, 3] RGB uint8, drawn on in place and returned.
        means: [Q, 3] m; scales: [Q, 3] m; yaws: [Q] rad (rotation about z); labels: [Q] class indices.
        velocities: [Q, 3] m/s or None; an arrow shows the displacement over ``arrow_seconds``.
    """
    px_per_m = scale / grid.voxel_size
    centres = _metres_to_pixels(means[:, :2], grid, scale)
    for i in range(len(means)):
        c = tuple(int(v) for v in centres[i])
        axes = (max(1, int(scales[i, 0] * px_per_m)), max(1, int(scales[i, 1] * px_per_m)))
        # image angle: x-axis of the primitive points up (-row); cv2 angles are clockwise from +col
        angle = float(np.degrees(-yaws[i])) - 90.0
        colour = tuple(int(v) for v in _PALETTE[int(labels[i])])
        cv2.ellipse(img, c, axes, angle, 0, 360, colour, 1, cv2.LINE_AA)
        if velocities is not None and np.hypot(*velocities[i, :2]) > 0.3:
            tip = _metres_to_pixels(means[i, :2] + velocities[i, :2] * arrow_seconds, grid, scale)
            cv2.arrowedLine(img, c, tuple(int(v) for v in tip), (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.3)
    return img


def draw_path(img: np.ndarray, waypoints: np.ndarray, grid: GridConfig, scale: int = 2,
              colour: tuple[int, int, int] = (0, 255, 0)) -> np.ndarray:
    """Draw a planned path (waypoints [K, 2] m in the ego frame, starting from the ego) and the ego box."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(waypoints)[:, :2]], axis=0)
    pix = _metres_to_pixels(pts, grid, scale).astype(np.int32)
    cv2.polylines(img, [pix.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
    for p in pix[1:]:
        cv2.circle(img, tuple(int(v) for v in p), 3, colour, -1, cv2.LINE_AA)
    ego = _metres_to_pixels(np.array([[2.542, 0.925], [2.542, -0.925], [-1.542, -0.925], [-1.542, 0.925]]), grid, scale)
    cv2.polylines(img, [ego.astype(np.int32).reshape(-1, 1, 2)], True, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def draw_points(img: np.ndarray, xy: np.ndarray, grid: GridConfig, scale: int = 2,
                colour: tuple[int, int, int] = (255, 255, 255), radius: int = 2) -> np.ndarray:
    """Draw ego-frame positions (xy [N, 2] m) as filled dots onto a BEV image (in place; returned)."""
    for c, r in _metres_to_pixels(np.asarray(xy, dtype=np.float64)[:, :2], grid, scale):
        cv2.circle(img, (int(round(c)), int(round(r))), radius, colour, -1, cv2.LINE_AA)
    return img


def caption(img: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``img`` with a title bar."""
    bar = np.full((26, img.shape[1], 3), 40, dtype=np.uint8)
    cv2.putText(bar, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (240, 240, 240), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def legend(height: int) -> np.ndarray:
    """A class-colour legend column [height, 170, 3]."""
    img = np.full((height, 170, 3), 40, dtype=np.uint8)
    for c, name in enumerate(CLASS_NAMES[:FREE]):
        y = 12 + 18 * c
        if y + 6 > height:
            break
        cv2.rectangle(img, (6, y - 8), (20, y + 4), tuple(int(v) for v in _PALETTE[c]), -1)
        cv2.putText(img, name, (26, y + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
    return img


def save_png(path: str, rgb: np.ndarray) -> None:
    """Write an RGB image as PNG (OpenCV wants BGR)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


__all__ = ["bev_from_labels", "bev_from_points", "draw_gaussians", "draw_path", "draw_points", "caption", "legend",
           "save_png"]
