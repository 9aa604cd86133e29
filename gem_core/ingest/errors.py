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


class InputRejected(ValueError):
    """An input message the node cannot use; ``reason`` says which counter it goes to."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


__all__ = ["RejectReason", "InputRejected"]
