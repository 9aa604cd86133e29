"""LiDAR clouds for a LiDAR-initialised GEM (``ModelConfig.anchor_init == "lidar"``): a PointCloud2's bytes ->
x, y, z points, the few newest clouds by stamp, and the cloud a forecast starts its anchors at.

GEM takes one cloud per forecast, [P, 3] metres in the ego frame at the observation (``GEMInput.lidar_points``,
:meth:`gem_core.model.GEM.initial_anchors`). gem_node and gem-bag-infer both:
  1. read a cloud's x, y, z (:func:`xyz_points`; the message -> fields step is theirs: ``gem_ros.conversions``,
     ``bags.messages``), non-finite points dropped and counted;
  2. move it into the base frame with the static transform of the cloud's frame_id (``/tf_static``,
     :func:`cloud_in_base`);
  3. keep it in the feed (:meth:`gem_core.ingest.feed.KeyframeFeed.add_lidar`, a :class:`LidarBuffer`);
  4. when a forecast is made, hand the engine the cloud nearest the newest keyframe's stamp, within
     ``lidar_tolerance`` (:meth:`~gem_core.ingest.feed.KeyframeFeed.lidar_for`), moved from the ego frame at
     the cloud's stamp into the ego frame at the observation by the odometry (:func:`cloud_at_observation`).
Without such a cloud the model starts from its learned anchors.

Plain Python + numpy; no ROS, no torch.
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.tf_tree import StaticTransforms, transform_points

# sensor_msgs/PointField datatypes of x, y, z that a cloud may use (FLOAT32, FLOAT64)
_FLOAT_FIELDS: dict[int, str] = {7: "f4", 8: "f8"}


class CloudField(NamedTuple):
    """One sensor_msgs/PointField: name, byte offset in a point, datatype code (7 FLOAT32, 8 FLOAT64, ...), count."""

    name: str
    offset: int
    datatype: int
    count: int


class CloudPoints(NamedTuple):
    """The x, y, z of a cloud.

    Attributes:
        points: [P, 3] float32 metres, in the cloud's frame (its header's frame_id), finite.
        non_finite: points dropped for a NaN / inf coordinate (a driver's "no return").
    """

    points: np.ndarray
    non_finite: int


def packed_points(raw: np.ndarray, height: int, width: int, point_step: int, row_step: int) -> np.ndarray:
    """The ``height * width`` points of a PointCloud2's bytes, row padding dropped: [height·width·point_step] uint8,
    contiguous (view it with the points' structured dtype). ``raw`` holds ``height * row_step`` bytes."""
    rows = raw.reshape(height, row_step)[:, :width * point_step]
    return np.ascontiguousarray(rows).reshape(-1)


def xyz_points(data: bytes | np.ndarray, fields: Sequence[CloudField], height: int, width: int, point_step: int,
               row_step: int, is_bigendian: bool) -> CloudPoints:
    """The finite x, y, z of a PointCloud2 (organised or not; its other fields ignored).

    Args:
        data: the message's bytes (``height * row_step`` of them).
        fields: its PointFields; x, y and z must be FLOAT32 or FLOAT64, count 1, inside a point.
        height, width: points per column / row; point_step, row_step: bytes per point / row.
        is_bigendian: the byte order of the data.

    Raises:
        InputRejected: BAD_POINT_CLOUD, saying what is wrong (a missing or non-float x/y/z field, a field
            outside ``point_step``, a row or buffer shorter than the header says).
    """
    raw = np.frombuffer(data, dtype=np.uint8) if isinstance(data, (bytes, bytearray, memoryview)) \
        else np.asarray(data, dtype=np.uint8).reshape(-1)
    by_name = {f.name: f for f in fields}
    missing = [n for n in ("x", "y", "z") if n not in by_name]
    if missing:
        raise InputRejected(RejectReason.BAD_POINT_CLOUD, f"PointCloud2 has no field {', '.join(missing)} (fields: "
                                                          f"{[f.name for f in fields]})")
    order = ">" if is_bigendian else "<"
    names, formats, offsets = [], [], []
    for n in ("x", "y", "z"):
        f = by_name[n]
        kind = _FLOAT_FIELDS.get(int(f.datatype))
        if kind is None or int(f.count) > 1:
            raise InputRejected(RejectReason.BAD_POINT_CLOUD, f"PointCloud2 field {n!r} has datatype {f.datatype} "
                                                              f"count {f.count}: x, y, z must be FLOAT32 or FLOAT64")
        if f.offset < 0 or f.offset + int(kind[1]) > point_step:
            raise InputRejected(RejectReason.BAD_POINT_CLOUD, f"PointCloud2 field {n!r} at byte {f.offset} does not "
                                                              f"fit in point_step {point_step}")
        names.append(n)
        formats.append(order + kind)
        offsets.append(int(f.offset))
    if height < 0 or width < 0 or row_step < width * point_step:
        raise InputRejected(RejectReason.BAD_POINT_CLOUD, f"PointCloud2 row_step {row_step} is less than width "
                                                          f"{width} x point_step {point_step}")
    if raw.size != height * row_step:
        raise InputRejected(RejectReason.BAD_POINT_CLOUD, f"PointCloud2 holds {raw.size} bytes, its header says "
                                                          f"height x row_step = {height * row_step}")
    count = height * width
    if count == 0:
        return CloudPoints(np.zeros((0, 3), np.float32), 0)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step})
    arr = packed_points(raw, height, width, point_step, row_step).view(dtype)
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], -1).astype(np.float32)
    finite = np.isfinite(xyz).all(-1)
    return CloudPoints(xyz[finite], int(count - finite.sum()))


def cloud_in_base(points: np.ndarray, frame_id: str, base_frame: str, transforms: StaticTransforms) -> np.ndarray:
    """A cloud moved from its frame into the base frame by the static transforms (chains composed).

    Args:
        points: [P, 3] metres in ``frame_id``.
        frame_id: the cloud's header frame (``base_frame`` itself: the points are returned as they are).
        base_frame: the ego frame (gem_node's ``base_frame``, base_link).
        transforms: /tf_static as collected so far.

    Returns:
        [P, 3] float32 metres, base frame (at the cloud's stamp).

    Raises:
        InputRejected: NO_TRANSFORM when ``frame_id`` does not hang under ``base_frame`` in ``transforms``.
    """
    frame, base = frame_id.lstrip("/"), base_frame.lstrip("/")
    if frame == base:
        return np.asarray(points, dtype=np.float32).reshape(-1, 3)
    to_base = transforms.lookup(base, frame)
    if to_base is None:
        raise InputRejected(RejectReason.NO_TRANSFORM, f"no /tf_static transform {base} -> "
                                                       f"{frame or '(empty frame_id)'} for the LiDAR cloud")
    return transform_points(to_base, points)


@dataclass(frozen=True)
class LidarCloud:
    """One cloud, ready for the model but for the ego motion.

    Attributes:
        stamp_ns: the cloud's header stamp, ns.
        points: [P, 3] float32 metres, base frame at ``stamp_ns``.
    """

    stamp_ns: int
    points: np.ndarray


class LidarBuffer:
    """The ``capacity`` newest clouds by stamp (a late or repeated stamp is placed by its stamp, not dropped).

    Args:
        capacity: clouds kept (>= 1).
    """

    def __init__(self, capacity: int = 4) -> None:
        if capacity < 1:
            raise ValueError(f"LidarBuffer: capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._stamps: list[int] = []
        self._clouds: list[LidarCloud] = []

    def __len__(self) -> int:
        return len(self._clouds)

    @property
    def newest_ns(self) -> int | None:
        """The newest kept cloud's stamp, ns (None: none kept)."""
        return self._stamps[-1] if self._stamps else None

    def reset(self) -> None:
        self._stamps.clear()
        self._clouds.clear()

    def add(self, cloud: LidarCloud) -> None:
        """Keep ``cloud`` (one with the stamp of a kept cloud replaces it); the oldest beyond capacity goes."""
        i = bisect.bisect_left(self._stamps, cloud.stamp_ns)
        if i < len(self._stamps) and self._stamps[i] == cloud.stamp_ns:
            self._clouds[i] = cloud
            return
        self._stamps.insert(i, cloud.stamp_ns)
        self._clouds.insert(i, cloud)
        if len(self._clouds) > self.capacity:
            del self._stamps[0], self._clouds[0]

    def nearest(self, stamp_ns: int, tolerance_ns: int) -> LidarCloud | None:
        """The kept cloud whose stamp is nearest ``stamp_ns`` if at most ``tolerance_ns`` away, else None."""
        if not self._clouds:
            return None
        best = min(self._clouds, key=lambda c: abs(c.stamp_ns - stamp_ns))
        return best if abs(best.stamp_ns - stamp_ns) <= tolerance_ns else None


def cloud_at_observation(points: np.ndarray, cloud_pose: np.ndarray | None, observation_pose: np.ndarray
                         ) -> np.ndarray:
    """A cloud moved from the ego frame at its stamp into the ego frame at the observation.

    Args:
        points: [P, 3] metres, base frame at the cloud's stamp.
        cloud_pose: [4, 4] base -> odom at the cloud's stamp, or None (no odometry that near: the points are
            taken as they are, off by the ego motion between the two stamps, at most ``lidar_tolerance`` of it).
        observation_pose: [4, 4] base -> odom at the observation (the newest frame's pose).

    Returns:
        [P, 3] float32 metres, base frame at the observation.
    """
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if cloud_pose is None:
        return pts
    move = np.linalg.solve(np.asarray(observation_pose, dtype=np.float64), np.asarray(cloud_pose, dtype=np.float64))
    return (pts.astype(np.float64) @ move[:3, :3].T + move[:3, 3]).astype(np.float32)


__all__ = ["CloudField", "CloudPoints", "packed_points", "xyz_points", "cloud_in_base", "LidarCloud", "LidarBuffer", "cloud_at_observation"]
