"""The synthetic sensor suite: renders the six cameras and LIDAR_TOP and computes the labels at any time."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.data.occ3d import Occ3DLabels
from gem_core.data.synth.groundtruth import VisibilityModel, voxelise
from gem_core.data.synth.render import RenderResult, camera_rays, lidar_rays, render_camera, render_lidar
from gem_core.data.synth.rig import make_cameras, make_lidar

if TYPE_CHECKING:
    from gem_core.data.synth.world import SynthConfig, SynthScene

# Lidar return intensity per class (0-255 scale like nuScenes), before noise.
_INTENSITY = np.array([20, 60, 30, 45, 40, 40, 35, 15, 90, 40, 45, 8, 10, 12, 6, 25, 5, 0], np.float32)


class SensorSuite:
    """Cameras (``CAMERA_CHANNELS`` order), LIDAR_TOP and the visibility model of one `SynthConfig`."""

    def __init__(self, config: SynthConfig, grid: GridConfig = OCC3D_GRID) -> None:
        h, w = config.image_size
        self.cameras = make_cameras(w, h)
        self.lidar = make_lidar(config.lidar_rings, config.lidar_azimuths)
        self.grid = grid
        self._cam_rays = [camera_rays(c) for c in self.cameras]
        self._lidar_rays = lidar_rays(self.lidar)
        self.visibility = VisibilityModel(self.cameras, self.lidar, grid)

    def render_cameras(self, scene: SynthScene, t: float, with_colour: bool = True) -> list[RenderResult]:
        """The six camera views at time t (depth buffers always; RGB when ``with_colour``)."""
        ego = scene.ego_pose(t)
        boxes = scene.boxes_at(t)
        return [render_camera(c, r, ego, scene.ground, boxes, with_colour) for c, r in zip(self.cameras, self._cam_rays)]

    def lidar_scan(self, scene: SynthScene, t: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(points [P, 5] float32 (x, y, z, intensity, ring) in the lidar frame, range image [R, A] m)."""
        res = render_lidar(self.lidar, self._lidar_rays, scene.ego_pose(t), scene.ground, scene.boxes_at(t))
        ring, col = np.nonzero(np.isfinite(res.depth))
        rng_m = res.depth[ring, col].astype(np.float64) + rng.normal(0.0, 0.01, ring.size)
        xyz = self._lidar_rays[ring, col] * rng_m[:, None]
        intensity = np.clip(_INTENSITY[res.label[ring, col]] + rng.normal(0, 3, ring.size), 0, 255)
        pts = np.concatenate([xyz, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)
        return pts, res.depth

    def labels_from_views(self, scene: SynthScene, t: float, camera_depths: list[np.ndarray],
                          lidar_range: np.ndarray) -> Occ3DLabels:
        """Labels at time t given already-rendered depth buffers of that time."""
        sem = voxelise(scene.ground, scene.boxes_at(t), scene.ego_pose(t), self.grid)
        return Occ3DLabels(semantics=sem, mask_lidar=self.visibility.lidar_mask(lidar_range),
                           mask_camera=self.visibility.camera_mask(camera_depths))

    def ground_truth(self, scene: SynthScene, t: float) -> Occ3DLabels:
        """Exact Occ3D-style labels at any time t (s): semantics in the ego frame at t and both masks."""
        depths = [r.depth for r in self.render_cameras(scene, t, with_colour=False)]
        res = render_lidar(self.lidar, self._lidar_rays, scene.ego_pose(t), scene.ground, scene.boxes_at(t))
        return self.labels_from_views(scene, t, depths, res.depth)


__all__ = ["SensorSuite"]
