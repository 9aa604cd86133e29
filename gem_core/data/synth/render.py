"""Ray casting of the synthetic world: z-buffered camera images and the LIDAR_TOP range image.

Every sensor is a bundle of rays (one per pixel / beam firing). Rays hit the ground plane z = 0
(analytically) and yaw-only boxes (slab test, evaluated only for the rays inside each box's projected
bounding rectangle); the nearest hit wins (a z-buffer). Camera ray directions have z = 1 in the camera
frame, so the ray parameter is the pixel's depth; lidar directions are unit vectors, so it is the range.

Shading: class colour (per-instance jitter) × (ambient + Lambert term of a fixed sun), ground texture
and lane paint, distance haze, a sky gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gem_core.classes import CLASS_COLORS, CLASS_INDEX, FREE
from gem_core.data.synth.rig import Camera, Lidar
from gem_core.data.synth.primitives import BoxSet, GroundMap

_SUN = np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])
_SKY_TOP = np.array([90.0, 140.0, 215.0])
_SKY_HORIZON = np.array([200.0, 215.0, 230.0])
_HAZE = np.array([195.0, 205.0, 215.0])
_GROUND_LUT = (np.asarray(CLASS_COLORS, dtype=np.float32) * 0.55 + 40.0) * 0.95  # ground class -> shaded RGB
_SKY_TOP = _SKY_TOP.astype(np.float32)
_SKY_HORIZON = _SKY_HORIZON.astype(np.float32)
_HAZE = _HAZE.astype(np.float32)
_MAX_GROUND_DEPTH = 150.0


@dataclass
class RenderResult:
    """One sensor's view.

    Attributes:
        depth: [H, W] float32 ray parameter of the nearest hit (camera depth or lidar range), inf = none.
        label: [H, W] uint8 class of the hit (17 = free / sky).
        rgb: [H, W, 3] uint8 image, or None when only geometry was asked for.
    """

    depth: np.ndarray
    label: np.ndarray
    rgb: np.ndarray | None


def camera_rays(cam: Camera) -> np.ndarray:
    """[H, W, 3] ray directions in the camera frame with z = 1 through pixel centres."""
    u = (np.arange(cam.width) + 0.5 - cam.intrinsic[0, 2]) / cam.intrinsic[0, 0]
    v = (np.arange(cam.height) + 0.5 - cam.intrinsic[1, 2]) / cam.intrinsic[1, 1]
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1)


def lidar_rays(lidar: Lidar) -> np.ndarray:
    """[R, A] unit ray directions [R, A, 3] in the lidar frame (ring r, azimuth a·2π/A from +x)."""
    az = np.arange(lidar.azimuths) * (2 * np.pi / lidar.azimuths)
    el = lidar.elevations
    ce = np.cos(el)[:, None]
    return np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None], np.sin(el)[:, None] * np.ones_like(az)[None]], -1)


def _box_corners(boxes: BoxSet) -> np.ndarray:
    """[M, 8, 3] corners of boxes, world frame."""
    l, w, h = boxes.sizes[:, 0:1], boxes.sizes[:, 1:2], boxes.sizes[:, 2:3]
    sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1]) * 0.5
    sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1]) * 0.5
    sz = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    lx, ly = l * sx, w * sy
    c, s = np.cos(boxes.yaws)[:, None], np.sin(boxes.yaws)[:, None]
    x = boxes.centres[:, 0:1] + c * lx - s * ly
    y = boxes.centres[:, 1:2] + s * lx + c * ly
    z = boxes.centres[:, 2:3] + h * sz
    return np.stack([x, y, z], axis=-1)


class SensorView:
    """A ray bundle placed in the world: the shared ray caster of cameras and the lidar.

    Args:
        rays: [H, W, 3] sensor-frame directions.
        sensor_to_world: [4, 4].
        pinhole: the sensor's intrinsic [3, 3] (cameras) or None (lidar: spherical indexing).
        max_depth: hits beyond this are ignored.
    """

    def __init__(self, rays: np.ndarray, sensor_to_world: np.ndarray, pinhole: np.ndarray | None,
                 max_depth: float) -> None:
        self.rays_sensor = rays
        self.h, self.w = rays.shape[:2]
        self.r = sensor_to_world[:3, :3]
        self.o = sensor_to_world[:3, 3]
        self.world_to_sensor_r = self.r.T
        self.dirs = (rays @ self.r.T).astype(np.float32)  # [H, W, 3] world-frame directions (same ray parameter)
        self.pinhole = pinhole
        self.max_depth = max_depth
        # Lower bound of the ray parameter per metre of Euclidean distance (z-depth <= distance for cameras).
        norms = np.linalg.norm(rays, axis=-1)
        self.min_param_per_metre = float(1.0 / norms.max())

    def _rects(self, corners_world: np.ndarray) -> list[tuple[int, int, int, int, float]]:
        """Per box [M, 8, 3]: (r0, r1, c0, c1, lower bound of the ray parameter); r0 = -1 = not visible.

        Cameras get the bounding rectangle of the projected corners (the full image when a box
        straddles the image plane); the lidar's columns are computed later by `_rect` (r0 = 0 here).
        """
        m = corners_world.shape[0]
        if self.pinhole is None:
            dist = np.linalg.norm(corners_world[:, :, :2].mean(1) - self.o[:2], axis=1) - \
                0.5 * np.linalg.norm(corners_world[:, 0, :2] - corners_world[:, 2, :2], axis=1)
            return [(0, self.h, 0, self.w, max(float(d), 0.0) * self.min_param_per_metre) for d in dist]
        pc = (corners_world - self.o) @ self.world_to_sensor_r.T  # [M, 8, 3]
        z = pc[..., 2]
        k = self.pinhole
        with np.errstate(divide="ignore", invalid="ignore"):
            u = k[0, 0] * pc[..., 0] / z + k[0, 2]
            v = k[1, 1] * pc[..., 1] / z + k[1, 2]
        front = z > 0.05
        all_front = front.all(1)
        any_front = front.any(1)
        c0 = np.where(all_front, np.floor(np.nanmin(u, 1) - 0.5), 0).clip(0, self.w).astype(np.int64)
        c1 = np.where(all_front, np.ceil(np.nanmax(u, 1) + 0.5), self.w).clip(0, self.w).astype(np.int64)
        r0 = np.where(all_front, np.floor(np.nanmin(v, 1) - 0.5), 0).clip(0, self.h).astype(np.int64)
        r1 = np.where(all_front, np.ceil(np.nanmax(v, 1) + 0.5), self.h).clip(0, self.h).astype(np.int64)
        ok = any_front & (c1 > c0) & (r1 > r0)
        zlow = np.maximum(z.min(1), 0.0)
        return [(int(r0[i]) if ok[i] else -1, int(r1[i]), int(c0[i]), int(c1[i]), float(zlow[i])) for i in range(m)]

    def _rect(self, corners_world: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Row and column index arrays of the rays that may hit a box with these [8, 3] corners."""
        pc = (corners_world - self.o) @ self.world_to_sensor_r.T  # [8, 3] sensor frame
        if self.pinhole is not None:
            z = pc[:, 2]
            if np.all(z <= 0.05):
                return None
            if np.any(z <= 0.05):  # straddles the image plane: conservative full-width rectangle
                rows, cols = np.arange(self.h), np.arange(self.w)
                return rows, cols
            k = self.pinhole
            u = k[0, 0] * pc[:, 0] / z + k[0, 2]
            v = k[1, 1] * pc[:, 1] / z + k[1, 2]
            c0, c1 = int(np.floor(u.min() - 0.5)), int(np.ceil(u.max() + 0.5))
            r0, r1 = int(np.floor(v.min() - 0.5)), int(np.ceil(v.max() + 0.5))
            c0, c1, r0, r1 = max(c0, 0), min(c1, self.w), max(r0, 0), min(r1, self.h)
            if c0 >= c1 or r0 >= r1:
                return None
            return np.arange(r0, r1), np.arange(c0, c1)
        # Spherical (lidar): azimuth columns around the box centre's azimuth; all rings.
        az = np.arctan2(pc[:, 1], pc[:, 0])
        centre_az = np.arctan2(pc[:, 1].mean(), pc[:, 0].mean())
        rel = (az - centre_az + np.pi) % (2 * np.pi) - np.pi
        if np.linalg.norm(pc[:, :2].mean(0)) < np.linalg.norm(pc[0, :2] - pc[2, :2]) or np.ptp(rel) > np.pi:
            cols = np.arange(self.w)
        else:
            step = 2 * np.pi / self.w
            a0 = int(np.floor((centre_az + rel.min()) / step)) - 1
            a1 = int(np.ceil((centre_az + rel.max()) / step)) + 1
            cols = np.arange(a0, a1 + 1) % self.w
        return np.arange(self.h), cols

    def cast(self, ground: GroundMap, boxes: BoxSet, with_colour: bool) -> RenderResult:
        """Nearest hits of all rays against the ground plane and the boxes."""
        h, w = self.h, self.w
        depth = np.full((h, w), np.inf, np.float32)
        label = np.full((h, w), FREE, np.uint8)
        colour = np.zeros((h, w, 3), np.float32) if with_colour else None
        # Ground plane z = 0.
        dz = self.dirs[..., 2].reshape(-1)
        idx = np.flatnonzero(dz < -1e-6)
        if idx.size:
            tg = (-self.o[2] / dz[idx]).astype(np.float32)
            keep = tg <= min(self.max_depth, _MAX_GROUND_DEPTH)
            idx, tg = idx[keep], tg[keep]
            d = self.dirs.reshape(-1, 3)[idx]
            pts = np.stack([self.o[0] + d[:, 0] * tg, self.o[1] + d[:, 1] * tg], axis=-1)
            row, col, inside = ground.cell(pts)
            cls = np.where(inside, ground.classes[row, col], CLASS_INDEX["terrain"]).astype(np.uint8)
            depth.reshape(-1)[idx] = tg
            label.reshape(-1)[idx] = cls
            if with_colour:
                base = _GROUND_LUT[cls]
                paint = (ground.paint[row, col] > 0) & inside & (cls == CLASS_INDEX["driveable_surface"])
                base[paint] = (223.0, 223.0, 214.0)
                base += np.where(inside, ground.texture[row, col], 0).astype(np.float32)[:, None]
                colour.reshape(-1, 3)[idx] = base
        # Boxes, nearest first, so that a box hidden behind nearer hits over its whole rectangle is skipped.
        if len(boxes):
            corners = _box_corners(boxes)
            dist = np.linalg.norm(boxes.centres[:, :2] - self.o[:2], axis=1) - 0.5 * np.linalg.norm(boxes.sizes[:, :2], axis=1)
            order = np.argsort(dist, kind="stable")
            order = order[dist[order] < self.max_depth]
            rects = self._rects(corners[order])
            for m, (r0, r1, c0, c1, zlow) in zip(order, rects):
                if r0 < 0:
                    continue
                if self.pinhole is None:
                    rect = self._rect(corners[m])
                    if rect is None:
                        continue
                    rows, cols = rect
                    sel = (rows[:, None], cols[None, :])
                else:
                    rows, cols = np.arange(r0, r1), np.arange(c0, c1)
                    sel = (slice(r0, r1), slice(c0, c1))
                cur = depth[sel]
                if zlow >= cur.max():
                    continue  # hidden behind nearer hits everywhere in its rectangle
                c, s = np.cos(boxes.yaws[m]), np.sin(boxes.yaws[m])
                rel = self.o - np.array([boxes.centres[m, 0], boxes.centres[m, 1], 0.0])
                o_loc = (c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2])
                dxw = self.dirs[sel]
                d_loc = (c * dxw[..., 0] + s * dxw[..., 1], -s * dxw[..., 0] + c * dxw[..., 1], dxw[..., 2])
                lsz = boxes.sizes[m]
                lo = (-lsz[0] / 2, -lsz[1] / 2, boxes.centres[m, 2])
                hi = (lsz[0] / 2, lsz[1] / 2, boxes.centres[m, 2] + lsz[2])
                t_near = None
                t_far = None
                entry = []
                with np.errstate(divide="ignore", invalid="ignore"):
                    for ax in range(3):
                        inv = 1.0 / d_loc[ax]
                        a = (lo[ax] - o_loc[ax]) * inv
                        b = (hi[ax] - o_loc[ax]) * inv
                        near_ax = np.fmin(a, b)
                        far_ax = np.fmax(a, b)
                        entry.append(near_ax)
                        t_near = near_ax if t_near is None else np.fmax(t_near, near_ax)
                        t_far = far_ax if t_far is None else np.fmin(t_far, far_ax)
                hit_box = (t_near <= t_far) & (t_near > 0) & (t_near < cur) & (t_near < self.max_depth)
                if not hit_box.any():
                    continue
                rr, cc = np.nonzero(hit_box)
                gr, gc = rows[rr], cols[cc]
                tn = t_near[rr, cc]
                depth[gr, gc] = tn
                label[gr, gc] = boxes.labels[m]
                if with_colour:
                    # The entry face is the axis whose slab is entered last.
                    axis = np.where(entry[0][rr, cc] == tn, 0, np.where(entry[1][rr, cc] == tn, 1, 2))
                    sign = -np.sign(np.choose(axis, [d_loc[0][rr, cc], d_loc[1][rr, cc], d_loc[2][rr, cc]]))
                    nx = np.where(axis == 0, sign, 0.0)
                    ny = np.where(axis == 1, sign, 0.0)
                    nz = np.where(axis == 2, sign, 0.0)
                    lam = np.clip((c * nx - s * ny) * _SUN[0] + (s * nx + c * ny) * _SUN[1] + nz * _SUN[2], 0, 1)
                    colour[gr, gc] = boxes.colours[m].astype(np.float32) * (0.45 + 0.55 * lam.astype(np.float32))[:, None]
        if not with_colour:
            return RenderResult(depth, label, None)
        # Distance haze on hits; a sky gradient by the ray's elevation elsewhere.
        flat_depth = depth.reshape(-1)
        flat = colour.reshape(-1, 3)
        hits = np.flatnonzero(np.isfinite(flat_depth))
        fog = np.minimum(flat_depth[hits] * (1.0 / 150.0), 0.75)[:, None]
        flat[hits] = flat[hits] * (1 - fog) + _HAZE * fog
        sky = np.flatnonzero(~np.isfinite(flat_depth))
        if sky.size:
            d = self.dirs.reshape(-1, 3)[sky]
            a = np.clip(d[:, 2] / np.linalg.norm(d, axis=-1) * 3.0, 0, 1)[:, None]
            flat[sky] = _SKY_HORIZON * (1 - a) + _SKY_TOP * a
        return RenderResult(depth, label, np.clip(colour, 0, 255).astype(np.uint8))


def render_camera(cam: Camera, rays: np.ndarray, ego_to_world: np.ndarray, ground: GroundMap, boxes: BoxSet,
                  with_colour: bool = True, max_depth: float = 90.0) -> RenderResult:
    """Render one camera (rays from `camera_rays`) at an ego pose; depth = camera z, metres."""
    view = SensorView(rays, ego_to_world @ cam.cam_to_ego, cam.intrinsic, max_depth)
    return view.cast(ground, boxes, with_colour)


def render_lidar(lidar: Lidar, rays: np.ndarray, ego_to_world: np.ndarray, ground: GroundMap,
                 boxes: BoxSet) -> RenderResult:
    """The lidar's range image [R, A] (range in metres, inf = no return) and hit classes."""
    view = SensorView(rays, ego_to_world @ lidar.sensor_to_ego, None, lidar.max_range)
    return view.cast(ground, boxes, with_colour=False)


__all__ = ["RenderResult", "camera_rays", "lidar_rays", "render_camera", "render_lidar", "SensorView"]
