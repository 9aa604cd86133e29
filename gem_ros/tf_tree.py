"""Static transforms as a tree: chains such as base_link -> cam_front -> cam_front_optical_frame composed.

REP 103 puts a camera's image in its *optical* frame (x right, y down, z forward) under a body frame (x
forward, y left, z up), so the transform a consumer needs (base_link -> optical frame) is a chain of two
/tf_static entries. ROS-free (numpy only): gem_node and gem-bag-infer both use it.
"""

from __future__ import annotations

import numpy as np

OPTICAL_IN_BODY_WXYZ: tuple[float, float, float, float] = (0.5, -0.5, 0.5, -0.5)
"""REP 103: the rotation of a camera's optical frame in its body frame (w, x, y, z): optical x (right) = body
−y, optical y (down) = body −z, optical z (forward) = body x."""

OPTICAL_IN_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""The same rotation as a matrix: columns = the optical axes in body coordinates."""


def optical_frame(body_frame: str) -> str:
    """``"cam_front"`` -> ``"cam_front_optical_frame"`` (the REP 103 name)."""
    return f"{body_frame}_optical_frame"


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


__all__ = ["OPTICAL_IN_BODY_WXYZ", "OPTICAL_IN_BODY", "optical_frame", "StaticTransforms"]
