"""The synthetic sensor rig: six nuScenes-like cameras and a LIDAR_TOP, all mounted on the ego body.

Mounting positions and yaws follow the nuScenes vehicle (rounded); intrinsics are those of the
1600x900 nuScenes cameras (f ≈ 1266 px, CAM_BACK f ≈ 809 px with its wider field of view) scaled to
the rendered image size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gem_core.ingest.tf_tree import OPTICAL_IN_BODY
from gem_core.sensors import CAMERA_CHANNELS

# channel: (x, y, z) m in the ego frame, yaw (deg, 0 = forward, + = left), focal length at 1600 px width.
_CAMERA_MOUNTS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0, 1266.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0, 1260.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 1272.0),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 809.0),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 1256.0),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 1259.0),
}


def rotz(yaw: float) -> np.ndarray:
    """[3, 3] rotation about +z by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera on the ego body.

    Attributes:
        channel: nuScenes channel name.
        width, height: image size, pixels.
        intrinsic: [3, 3] K, pixels.
        cam_to_ego: [4, 4] camera (x right, y down, z forward) -> ego.
    """

    channel: str
    width: int
    height: int
    intrinsic: np.ndarray
    cam_to_ego: np.ndarray


@dataclass(frozen=True)
class Lidar:
    """A spinning lidar (HDL-32E-like): ``rings`` beams between the elevation limits, ``azimuths`` per turn.

    Attributes:
        sensor_to_ego: [4, 4] lidar (x right, y backward... as nuScenes: yawed -90°) -> ego.
        elevations: [R] beam elevations, radians (ring 0 = lowest).
        azimuths: number of firings per revolution.
        max_range: m.
    """

    sensor_to_ego: np.ndarray
    elevations: np.ndarray
    azimuths: int
    max_range: float


def make_cameras(width: int, height: int) -> tuple[Camera, ...]:
    """The six cameras in ``CAMERA_CHANNELS`` order at a (width, height) image size."""
    if width < 8 or height < 8:
        raise ValueError(f"camera images must be at least 8x8 pixels, got {width}x{height}")
    scale_x, scale_y = width / 1600.0, height / 900.0
    cams = []
    for channel in CAMERA_CHANNELS:
        (x, y, z), yaw_deg, f = _CAMERA_MOUNTS[channel]
        k = np.array([[f * scale_x, 0.0, 0.5 * width], [0.0, f * scale_y, 0.5 * height], [0.0, 0.0, 1.0]])
        t = np.eye(4)
        t[:3, :3] = rotz(np.deg2rad(yaw_deg)) @ OPTICAL_IN_BODY  # camera axes (REP 103) in the yawed body
        t[:3, 3] = (x, y, z)
        cams.append(Camera(channel, width, height, k, t))
    return tuple(cams)


def make_lidar(rings: int = 32, azimuths: int = 720, max_range: float = 70.0) -> Lidar:
    """LIDAR_TOP at (0.94, 0, 1.84) m, yawed -90° like the nuScenes mounting."""
    t = np.eye(4)
    t[:3, :3] = rotz(-np.pi / 2)
    t[:3, 3] = (0.94, 0.0, 1.84)
    elev = np.deg2rad(np.linspace(-30.67, 10.67, rings))
    return Lidar(sensor_to_ego=t, elevations=elev, azimuths=azimuths, max_range=max_range)


__all__ = ["Camera", "Lidar", "make_cameras", "make_lidar", "rotz"]
