"""Geometric primitives of the synthetic world: yaw-only boxes (`BoxSet`) and the ground raster (`GroundMap`)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from gem_core.classes import CLASS_INDEX
from gem_core.data.synth.kinematics import Centreline

ROAD_HALF_WIDTH = 9.5        # lanes + parking strip, m
SIDEWALK_OUTER = 12.5        # m
GROUND_RESOLUTION = 0.2      # m per ground-raster cell

_C = CLASS_INDEX


@dataclass(frozen=True)
class BoxSet:
    """Yaw-only boxes standing on their bottom face, in the world frame.

    Attributes:
        centres: [M, 3] (x, y, z_bottom) m.
        sizes: [M, 3] (length along yaw, width, height) m.
        yaws: [M] radians.
        labels: [M] int Occ3D classes.
        colours: [M, 3] uint8 RGB.
    """

    centres: np.ndarray
    sizes: np.ndarray
    yaws: np.ndarray
    labels: np.ndarray
    colours: np.ndarray

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @staticmethod
    def concat(parts: list[BoxSet]) -> BoxSet:
        return BoxSet(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                        ("centres", "sizes", "yaws", "labels", "colours")))


class GroundMap:
    """The ground plane's classes (and a texture) rasterised at 0.2 m around the road."""

    def __init__(self, centreline: Centreline, margin: float = 60.0, seed: int = 0) -> None:
        pts = centreline.polyline()
        self.origin = pts.min(axis=0) - margin
        extent = pts.max(axis=0) + margin - self.origin
        self.shape = (int(np.ceil(extent[1] / GROUND_RESOLUTION)), int(np.ceil(extent[0] / GROUND_RESOLUTION)))
        self.classes = np.full(self.shape, _C["terrain"], np.uint8)
        self.paint = np.zeros(self.shape, np.uint8)

        def px(poly: np.ndarray) -> np.ndarray:
            return np.round((poly - self.origin) / GROUND_RESOLUTION * 16).astype(np.int32).reshape(-1, 1, 2)

        def band(label: int, half_width: float) -> None:
            thick = max(1, int(round(2 * half_width / GROUND_RESOLUTION)))
            cv2.polylines(self.classes, [px(pts)], False, int(label), thickness=thick, lineType=cv2.LINE_8, shift=4)

        band(_C["sidewalk"], SIDEWALK_OUTER)
        band(_C["driveable_surface"], ROAD_HALF_WIDTH)
        # Lane markings: solid centre and edge lines, dashed lane separators (3 m on, 6 m off).
        s = centreline.s
        for offset, dashed in ((0.0, False), (3.5, True), (-3.5, True), (7.0, False), (-7.0, False)):
            line = centreline.polyline(offset)
            if dashed:
                on = (np.floor((s - s[0]) / 3.0) % 3) == 0
                breaks = np.flatnonzero(np.diff(on.astype(np.int8)) != 0) + 1
                for chunk, mask in zip(np.split(line, breaks), np.split(on, breaks)):
                    if mask[0] and len(chunk) > 1:
                        cv2.polylines(self.paint, [px(chunk)], False, 255, thickness=1, shift=4)
            else:
                cv2.polylines(self.paint, [px(line)], False, 255, thickness=1, shift=4)
        noise = np.random.default_rng(seed).uniform(-22.0, 22.0, self.shape).astype(np.float32)
        self.texture = cv2.blur(noise, (5, 5)).astype(np.int8)  # ~1 m blotches: motion cues that compress well

    def cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) raster indices of world points xy [..., 2]; outside points clamp to the border."""
        col = np.floor((xy[..., 0] - self.origin[0]) / GROUND_RESOLUTION).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / GROUND_RESOLUTION).astype(np.int64)
        inside = (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])
        return np.clip(row, 0, self.shape[0] - 1), np.clip(col, 0, self.shape[1] - 1), inside

    def classes_at(self, xy: np.ndarray) -> np.ndarray:
        """[...] ground class at world points xy [..., 2] (terrain outside the raster)."""
        row, col, inside = self.cell(xy)
        return np.where(inside, self.classes[row, col], _C["terrain"]).astype(np.uint8)


__all__ = ["BoxSet", "GroundMap", "ROAD_HALF_WIDTH", "SIDEWALK_OUTER", "GROUND_RESOLUTION"]
