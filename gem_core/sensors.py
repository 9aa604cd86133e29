"""The sensors of the nuScenes rig by channel name: the six cameras in the model's camera order, and the lidar.

Plain Python (no torch, no ROS), like :mod:`gem_core.classes`: the dataset reader, the synthetic rig, the
bag tools and the node's ROS names (``gem_ros.topics``: the same names in lower case) all take them from here.
"""

from __future__ import annotations

CAMERA_CHANNELS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
"""nuScenes camera channels in the model's camera order (index = camera index of every [B, N, ...] tensor)."""

LIDAR_CHANNEL = "LIDAR_TOP"
"""nuScenes channel of the top lidar (Occ3D labels are stamped at its keyframe timestamps)."""

__all__ = ["CAMERA_CHANNELS", "LIDAR_CHANNEL"]
