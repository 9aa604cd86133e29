"""Why an input was not used: :class:`RejectReason` and :class:`InputRejected`.

Plain Python (no ROS imports), so the synchroniser (:mod:`gem_core.ingest.sync`) and the offline bag tool
(``bags/infer.py``) can use them without a ROS installation. :mod:`gem_ros.conversions` re-exports both.
"""

from __future__ import annotations

import enum


class RejectReason(enum.Enum):
    """Why an input message was not used (the keys of the node's drop counters and diagnostics)."""

    UNDECODABLE_IMAGE = "undecodable_image"
    BAD_ENCODING = "bad_encoding"
    BAD_SIZE = "bad_size"
    NO_CAMERA_INFO = "no_camera_info"
    BAD_CAMERA_INFO = "bad_camera_info"
    OUT_OF_ORDER = "out_of_order"
    TIME_JUMP_BACK = "time_jump_back"
    ODOM_NON_FINITE = "odom_non_finite"
    ODOM_IMPLAUSIBLE = "odom_implausible"
    NO_ODOMETRY = "no_odometry"
    UNSYNCHRONISED = "unsynchronised"
    INFERENCE_BUSY = "inference_busy"
    INFERENCE_FAILED = "inference_failed"
    BAD_POINT_CLOUD = "bad_point_cloud"      # a LiDAR PointCloud2 without float x, y, z, or cut short
    NO_TRANSFORM = "no_transform"            # a LiDAR cloud whose frame has no static transform to base_frame


class InputRejected(ValueError):
    """An input message the node cannot use; ``reason`` says which counter it goes to.

    Attributes:
        reason: the counter.
        detail: what was wrong, a sentence (without the camera: ``camera`` says which one).
        camera: index of the camera the input came from (the node's camera order), or None for inputs that
            are no one camera's (odometry, LiDAR, a whole frame).
    """

    def __init__(self, reason: RejectReason, detail: str, camera: int | None = None) -> None:
        super().__init__(f"{reason.value}: " + (f"camera {camera}: " if camera is not None else "") + detail)
        self.reason = reason
        self.detail = detail
        self.camera = camera

    def for_camera(self, camera: int) -> InputRejected:
        """The same rejection attributed to ``camera``."""
        return InputRejected(self.reason, self.detail, camera)


__all__ = ["RejectReason", "InputRejected"]
