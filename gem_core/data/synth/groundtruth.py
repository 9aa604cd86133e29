"""Exact Occ3D-style ground truth of the synthetic world.

Semantics (voxel-centre convention): voxel [i, j, k] takes the class of the primitive that contains its
centre (x_min + (i + ½) v, ...) in the ego frame at time t; the ground (a slab from -0.3 m to +0.05 m,
so exactly the layer whose centre is at z = 0) first, then static props, then agents (later wins);
everything else is free (17).

Visibility (a depth-buffer test, equivalent to casting each camera's pixel rays through the voxels):
a voxel is camera-visible when its centre projects inside some camera image and lies no farther along
that pixel's ray than the rendered surface plus a tolerance of 0.25 m + 1 % of the depth (the centre of a
surface voxel may sit up to half a voxel behind the surface). Free voxels in front of surfaces and the
first occupied layer are visible; voxels behind surfaces are not — as in Occ3D's ray-casting mask.
``mask_lidar`` applies the same test to the LIDAR_TOP range image (beam = nearest ring and azimuth;
voxels farther than 0.7 beam spacings from a beam's elevation are unobserved).
Because the cameras and the grid are both fixed to the ego body, each voxel's pixel and depth are
precomputed once per rig (`VisibilityModel`).
"""

from __future__ import annotations

import numpy as np

from gem_core.classes import FREE
from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.data.occ3d import voxel_centres
from gem_core.data.synth.rig import Camera, Lidar
from gem_core.data.synth.primitives import BoxSet, GroundMap

GROUND_SLAB = (-0.3, 0.05)  # m, world z of the ground's voxel-centre test


def voxelise(ground: GroundMap, boxes: BoxSet, ego_to_world: np.ndarray, grid: GridConfig = OCC3D_GRID) -> np.ndarray:
    """Semantics [X, Y, Z] uint8 in the ego frame of ``ego_to_world`` (yaw-only pose, z = 0)."""
    nx, ny, nz = grid.shape
    v = grid.voxel_size
    x0, y0, z0 = grid.origin
    sem = np.full((nx, ny, nz), FREE, np.uint8)
    cx = x0 + (np.arange(nx) + 0.5) * v
    cy = y0 + (np.arange(ny) + 0.5) * v
    cz = z0 + (np.arange(nz) + 0.5) * v
    r = ego_to_world[:2, :2]
    t = ego_to_world[:2, 3]
    ego_z = ego_to_world[2, 3]
    # Ground layer(s).
    layers = np.flatnonzero((cz + ego_z > GROUND_SLAB[0]) & (cz + ego_z <= GROUND_SLAB[1]))
    if layers.size:
        gx, gy = np.meshgrid(cx, cy, indexing="ij")
        wx = r[0, 0] * gx + r[0, 1] * gy + t[0]
        wy = r[1, 0] * gx + r[1, 1] * gy + t[1]
        cls = ground.classes_at(np.stack([wx, wy], -1))
        for k in layers:
            sem[:, :, k] = cls
    # Boxes: into the ego frame, then test the centres inside each box's axis-aligned index range.
    if len(boxes):
        ego_yaw = np.arctan2(r[1, 0], r[0, 0])
        rel = boxes.centres[:, :2] - t
        ex = r[0, 0] * rel[:, 0] + r[1, 0] * rel[:, 1]   # Rᵀ (p - t)
        ey = r[0, 1] * rel[:, 0] + r[1, 1] * rel[:, 1]
        yaw = boxes.yaws - ego_yaw
        radius = 0.5 * np.hypot(boxes.sizes[:, 0], boxes.sizes[:, 1])
        near = (ex + radius > x0) & (ex - radius < x0 + nx * v) & (ey + radius > y0) & (ey - radius < y0 + ny * v)
        for m in np.flatnonzero(near):
            i0, i1 = np.clip([int(np.floor((ex[m] - radius[m] - x0) / v)), int(np.ceil((ex[m] + radius[m] - x0) / v))], 0, nx)
            j0, j1 = np.clip([int(np.floor((ey[m] - radius[m] - y0) / v)), int(np.ceil((ey[m] + radius[m] - y0) / v))], 0, ny)
            zb = boxes.centres[m, 2] - ego_z
            k_in = np.flatnonzero((cz >= zb - 1e-6) & (cz <= zb + boxes.sizes[m, 2]))
            if i0 >= i1 or j0 >= j1 or k_in.size == 0:
                continue
            dx = cx[i0:i1, None] - ex[m]
            dy = cy[None, j0:j1] - ey[m]
            c, s = np.cos(yaw[m]), np.sin(yaw[m])
            lx = c * dx + s * dy
            ly = -s * dx + c * dy
            inside = (np.abs(lx) <= boxes.sizes[m, 0] / 2) & (np.abs(ly) <= boxes.sizes[m, 1] / 2)
            if inside.any():
                ii, jj = np.nonzero(inside)
                sem[(ii + i0)[:, None], (jj + j0)[:, None], k_in[None, :]] = boxes.labels[m]
    return sem


class VisibilityModel:
    """Per-rig precomputation of every voxel centre's pixel/beam and depth/range (the grid is ego-fixed)."""

    def __init__(self, cameras: tuple[Camera, ...], lidar: Lidar, grid: GridConfig = OCC3D_GRID) -> None:
        self.grid = grid
        centres = voxel_centres(grid).reshape(-1, 3)
        self.cameras = []
        for cam in cameras:
            ego_to_cam = np.linalg.inv(cam.cam_to_ego)
            pc = centres @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
            z = pc[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = cam.intrinsic[0, 0] * pc[:, 0] / z + cam.intrinsic[0, 2]
                v = cam.intrinsic[1, 1] * pc[:, 1] / z + cam.intrinsic[1, 2]
            ok = (z > 0.1) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
            idx = np.flatnonzero(ok)
            pix = v[idx].astype(np.int64) * cam.width + u[idx].astype(np.int64)
            self.cameras.append((idx, pix, z[idx].astype(np.float32)))
        ego_to_lidar = np.linalg.inv(lidar.sensor_to_ego)
        pl = centres @ ego_to_lidar[:3, :3].T + ego_to_lidar[:3, 3]
        rng = np.linalg.norm(pl, axis=1)
        el = np.arcsin(np.clip(pl[:, 2] / np.maximum(rng, 1e-9), -1, 1))
        az = np.arctan2(pl[:, 1], pl[:, 0]) % (2 * np.pi)
        spacing = np.diff(lidar.elevations).mean() if len(lidar.elevations) > 1 else np.deg2rad(1.0)
        ring = np.clip(np.round(np.interp(el, lidar.elevations, np.arange(len(lidar.elevations)))), 0,
                       len(lidar.elevations) - 1).astype(np.int64)
        ok = (np.abs(el - lidar.elevations[ring]) <= 0.7 * spacing) & (rng < lidar.max_range) & (rng > 0.5)
        col = np.round(az / (2 * np.pi / lidar.azimuths)).astype(np.int64) % lidar.azimuths
        idx = np.flatnonzero(ok)
        self.lidar = (idx, ring[idx] * lidar.azimuths + col[idx], rng[idx].astype(np.float32))

    @staticmethod
    def _mask(entry: tuple[np.ndarray, np.ndarray, np.ndarray], depth: np.ndarray, size: int) -> np.ndarray:
        idx, pix, z = entry
        surf = depth.reshape(-1)[pix]
        seen = z <= surf + (0.25 + 0.01 * z)
        out = np.zeros(size, bool)
        out[idx[seen]] = True
        return out

    def camera_mask(self, depths: list[np.ndarray]) -> np.ndarray:
        """[X, Y, Z] bool union over cameras, from their depth buffers [H, W] (inf = nothing hit)."""
        size = int(np.prod(self.grid.shape))
        out = np.zeros(size, bool)
        for entry, depth in zip(self.cameras, depths):
            out |= self._mask(entry, depth, size)
        return out.reshape(self.grid.shape)

    def lidar_mask(self, range_image: np.ndarray) -> np.ndarray:
        """[X, Y, Z] bool from the lidar range image [R, A] (inf = no return: free up to max range)."""
        size = int(np.prod(self.grid.shape))
        return self._mask(self.lidar, range_image, size).reshape(self.grid.shape)


__all__ = ["voxelise", "VisibilityModel", "GROUND_SLAB"]
