"""The project's ROS names: default topics and frame ids, shared by gem_node's parameter defaults and the bag
tools, so that a converted bag plays straight into the node (docs/interfaces.md, "gem_node's outputs", and
the README's "Using it").

nuScenes channels (``CAM_FRONT``, :data:`gem_core.sensors.CAMERA_CHANNELS`) become ROS names in lower case
(``cam_front``), used both in topic names and as TF frame ids. ROS-free (plain strings; no rclpy, no torch):
``bags`` and ``gem_tools`` import it without a ROS graph, while gem_ros itself never imports them.
"""

from __future__ import annotations

from gem_core.ingest.tf_tree import optical_frame
from gem_core.sensors import CAMERA_CHANNELS

ODOM_FRAME = "odom"
"""The nuScenes global frame as published (/tf odom -> base_link from the ego pose)."""
BASE_FRAME = "base_link"
"""The ego body frame (x forward, y left, z up): the frame Occ3D labels and the node's outputs are in."""

TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
ODOM_TOPIC = "/odom"
CLOCK_TOPIC = "/clock"
LIDAR_TOPIC = "/lidar_top/points"
OCC3D_GT_TOPIC = "/occ3d/ground_truth"


def frame_id(channel: str) -> str:
    """The TF frame (and topic namespace) of a nuScenes channel: ``"CAM_FRONT"`` -> ``"cam_front"``."""
    return channel.lower()


CAMERA_NAMES: tuple[str, ...] = tuple(frame_id(c) for c in CAMERA_CHANNELS)
"""ROS names of the cameras in the model's camera order (``cam_front``, ...): body frame ids and topic
namespaces."""


def optical_frame_id(channel: str) -> str:
    """REP 103 optical frame of a camera channel (x right, y down, z forward; the frame of its images and
    CameraInfo): ``"CAM_FRONT"`` -> ``"cam_front_optical_frame"``, a child of the body frame ``cam_front``."""
    return optical_frame(frame_id(channel))


def compressed_image_topic(channel: str) -> str:
    """``/<channel>/image_raw/compressed`` (sensor_msgs/CompressedImage)."""
    return f"/{frame_id(channel)}/image_raw/compressed"


def raw_image_topic(channel: str) -> str:
    """``/<channel>/image_raw`` (sensor_msgs/Image)."""
    return f"/{frame_id(channel)}/image_raw"


def camera_info_topic(channel: str) -> str:
    """``/<channel>/camera_info`` (sensor_msgs/CameraInfo)."""
    return f"/{frame_id(channel)}/camera_info"


def horizon_topic_suffix(horizon_s: float) -> str:
    """``0.5 -> "t0500ms"``: the name of a forecast horizon in topics and files (whole milliseconds).

    Raises:
        ValueError: a negative horizon.
    """
    if horizon_s < 0:
        raise ValueError(f"forecast horizon must be >= 0 s, got {horizon_s}")
    return f"t{int(round(horizon_s * 1000)):04d}ms"


def occupancy_topic(horizon_s: float, namespace: str) -> str:
    """The forecast occupancy topic of one horizon under ``namespace``: (0.5, "/gem") ->
    ``/gem/occupancy/t0500ms``; gem_node publishes ``~/occupancy/tNNNNms`` (namespace "~")."""
    return f"{namespace}/occupancy/{horizon_topic_suffix(horizon_s)}"


__all__ = [
    "ODOM_FRAME", "BASE_FRAME", "TF_TOPIC", "TF_STATIC_TOPIC", "ODOM_TOPIC", "CLOCK_TOPIC", "LIDAR_TOPIC",
    "OCC3D_GT_TOPIC", "CAMERA_NAMES", "frame_id", "optical_frame_id", "compressed_image_topic", "raw_image_topic",
    "camera_info_topic", "horizon_topic_suffix", "occupancy_topic",
]
