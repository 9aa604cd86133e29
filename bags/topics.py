"""Default topic names, frame ids and message types of a converted nuScenes bag.

These are the project's conventions (docs/interfaces.md, "gem_node's outputs", and the README's "Using it"), shared with the node's
defaults so that a converted bag plays straight into ``gem_node``. nuScenes channels (``CAM_FRONT``)
become ROS names in lower case (``cam_front``), used both in topic names and as TF frame ids.
"""

from __future__ import annotations

CAMERA_CHANNELS: tuple[str, ...] = (
    "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT",
)
LIDAR_CHANNEL = "LIDAR_TOP"

ODOM_FRAME = "odom"
BASE_FRAME = "base_link"

TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
ODOM_TOPIC = "/odom"
CLOCK_TOPIC = "/clock"
LIDAR_TOPIC = "/lidar_top/points"
OCC3D_GT_TOPIC = "/occ3d/ground_truth"

# Outputs of offline inference (gem-bag-infer); the node publishes the same under its namespace.
GEM_PLAN_TOPIC = "/gem/plan"
GEM_GAUSSIANS_TOPIC = "/gem/gaussians"

COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
GAUSSIAN_WORLD_TYPE = "gem_msgs/msg/GaussianWorld"


def frame_id(channel: str) -> str:
    """The TF frame of a nuScenes channel: ``"CAM_FRONT"`` -> ``"cam_front"``."""
    return channel.lower()


def optical_frame_id(channel: str) -> str:
    """REP 103 optical frame of a camera channel (x right, y down, z forward; the frame of its images and
    CameraInfo): ``"CAM_FRONT"`` -> ``"cam_front_optical_frame"``, a child of the body frame ``cam_front``."""
    return f"{channel.lower()}_optical_frame"


def compressed_image_topic(channel: str) -> str:
    """``/<channel>/image_raw/compressed`` (sensor_msgs/CompressedImage)."""
    return f"/{channel.lower()}/image_raw/compressed"


def raw_image_topic(channel: str) -> str:
    """``/<channel>/image_raw`` (sensor_msgs/Image)."""
    return f"/{channel.lower()}/image_raw"


def camera_info_topic(channel: str) -> str:
    """``/<channel>/camera_info`` (sensor_msgs/CameraInfo)."""
    return f"/{channel.lower()}/camera_info"


def occupancy_topic(horizon_s: float, prefix: str = "/gem") -> str:
    """The forecast occupancy topic of one horizon: 0.5 s -> ``/gem/occupancy/t0500ms``.

    Args:
        horizon_s: forecast time, s after the observation (rounded to whole milliseconds).
        prefix: namespace the topic lives under.
    """
    if horizon_s < 0:
        raise ValueError(f"forecast horizon must be >= 0 s, got {horizon_s}")
    return f"{prefix}/occupancy/t{int(round(horizon_s * 1000)):04d}ms"


__all__ = [
    "CAMERA_CHANNELS", "LIDAR_CHANNEL", "ODOM_FRAME", "BASE_FRAME", "TF_TOPIC", "TF_STATIC_TOPIC",
    "ODOM_TOPIC", "CLOCK_TOPIC", "LIDAR_TOPIC", "OCC3D_GT_TOPIC", "GEM_PLAN_TOPIC", "GEM_GAUSSIANS_TOPIC",
    "COMPRESSED_IMAGE_TYPE", "IMAGE_TYPE", "CAMERA_INFO_TYPE", "POINTCLOUD2_TYPE", "ODOMETRY_TYPE",
    "PATH_TYPE", "TF_TYPE", "CLOCK_TYPE", "GAUSSIAN_WORLD_TYPE", "frame_id", "optical_frame_id", "compressed_image_topic",
    "raw_image_topic", "camera_info_topic", "occupancy_topic",
]
