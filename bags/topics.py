"""What a bag holds besides the project's ROS names (those are :mod:`gem_ros.topics`, shared with gem_node's
defaults): the message types the bag tools read and write, and the topics gem-bag-infer writes.

The conventions: docs/interfaces.md ("gem_node's outputs") and the README's "Using it".
"""

from __future__ import annotations

from gem_ros.topics import occupancy_topic

# Outputs of offline inference (gem-bag-infer); the node publishes the same under its namespace.
GEM_NAMESPACE = "/gem"
GEM_PLAN_TOPIC = f"{GEM_NAMESPACE}/plan"
GEM_GAUSSIANS_TOPIC = f"{GEM_NAMESPACE}/gaussians"

COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPE = "sensor_msgs/msg/Image"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
PATH_TYPE = "nav_msgs/msg/Path"
TF_TYPE = "tf2_msgs/msg/TFMessage"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
GAUSSIAN_WORLD_TYPE = "gem_msgs/msg/GaussianWorld"


def gem_occupancy_topic(horizon_s: float) -> str:
    """The occupancy topic gem-bag-infer writes for one horizon: 0.5 s -> ``/gem/occupancy/t0500ms``."""
    return occupancy_topic(horizon_s, GEM_NAMESPACE)


__all__ = [
    "GEM_NAMESPACE", "GEM_PLAN_TOPIC", "GEM_GAUSSIANS_TOPIC", "COMPRESSED_IMAGE_TYPE", "IMAGE_TYPE",
    "CAMERA_INFO_TYPE", "POINTCLOUD2_TYPE", "ODOMETRY_TYPE", "PATH_TYPE", "TF_TYPE", "CLOCK_TYPE",
    "GAUSSIAN_WORLD_TYPE", "gem_occupancy_topic",
]
