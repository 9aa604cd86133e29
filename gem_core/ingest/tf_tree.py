"""Static transforms as a tree: chains such as base_link -> cam_front -> cam_front_optical_frame composed.

REP 103 puts a camera's image in its *optical* frame (x right, y down, z forward) under a body frame (x
forward, y left, z up), so the transform a consumer needs (base_link -> optical frame) is a chain of two
/tf_static entries. Also the planar-pose and point-transform helpers that put forecast clouds into the frame
their header names. ROS-free (numpy only): gem_node and gem-bag-infer both use it.
"""

from __future__ import annotations

import math

import numpy as np

OPTICAL_IN_BODY_WXYZ: tuple[float, float, float, float] = (0.5, -0.5, 0.5, -0.5)
"""REP 103: the rotation of a camera's optical frame in its body frame (w, x, y, z): optical x (right) = body
−y, optical y (down) = body −z, optical z (forward) = body x."""

OPTICAL_IN_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""The same rotation as a matrix: columns = the optical axes in body coordinates."""


def optical_frame(body_frame: str) -> str:
    """``"cam_front"`` -> ``"cam_front_optical_frame"`` (the REP 103 name)."""
    return f"{body_frame}_optical_frame"


def planar_pose_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    """[4, 4] transform of a planar pose (metres, radians): points in that pose's frame -> the reference frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points [P, 3] m moved by a [4, 4] rigid transform -> [P, 3] float32."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return (pts @ transform[:3, :3].T + transform[:3, 3]).astype(np.float32)


class StaticTransforms:
    """Parent -> child transforms (each [4, 4], child points -> parent points); :meth:`lookup` composes chains.

    Args:
        max_depth: longest chain followed (a loop in bad input ends there).
    """

    def __init__(self, max_depth: int = 16) -> None:
        self.max_depth = max_depth
        self._parent: dict[str, tuple[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, transform: np.ndarray) -> None:
        """Set the transform of ``child`` in ``parent`` (a later one for the same child replaces it)."""
        t = np.asarray(transform, dtype=np.float64)
        if t.shape != (4, 4):
            raise ValueError(f"transform {parent} -> {child} must be [4, 4], got {t.shape}")
        self._parent[child.lstrip("/")] = (parent.lstrip("/"), t)

    def lookup(self, target: str, child: str) -> np.ndarray | None:
        """[4, 4] child -> ``target`` points, following the parents of ``child`` up to ``target``; None when
        ``child`` does not hang (within max_depth steps) under ``target``."""
        target, frame = target.lstrip("/"), child.lstrip("/")
        out = np.eye(4)
        for _ in range(self.max_depth):
            if frame == target:
                return out
            if frame not in self._parent:
                return None
            parent, t = self._parent[frame]
            out = t @ out
            frame = parent
        return out if frame == target else None


__all__ = ["OPTICAL_IN_BODY_WXYZ", "OPTICAL_IN_BODY", "optical_frame", "planar_pose_matrix", "transform_points",
           "StaticTransforms"]
