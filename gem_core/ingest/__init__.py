"""The ROS-free ingestion policy shared by gem_node and the bag tools (gem-bag-infer): what an input is
rejected for (`errors`), camera synchronisation and the keyframe history with its time-jump rule (`sync`),
and the odometry plausibility gate (`odometry`). Plain Python + numpy: no ROS, no torch."""

__all__ = ["errors", "sync", "odometry"]
