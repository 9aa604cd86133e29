"""The ROS-free ingestion policy shared by gem_node and the bag tools (gem-bag-infer): what an input is
rejected for (`errors`), camera synchronisation and the keyframe history (`sync`), the odometry plausibility
gate (`odometry`), LiDAR clouds for a LiDAR-initialised model (`lidar`), and the policy that ties them together with its time-jump and relocalisation resets (`feed`:
`KeyframeFeed`). Plain Python + numpy: no ROS, no torch."""

__all__ = ["errors", "sync", "odometry", "lidar", "feed"]
