"""Approximate-time synchronisation of the cameras with the odometry, and the bounded frame history.

- :class:`CameraSynchroniser`: per-camera queues; a set of N messages whose stamps span at most the
  tolerance becomes one :class:`SyncedFrame` (its stamp = the newest camera stamp). Messages older than
  a camera's last one are rejected (OUT_OF_ORDER); messages dropped without becoming part of a frame
  are counted (UNSYNCHRONISED, per camera).
- :class:`PoseBuffer`: odometry poses of the last few seconds; the pose nearest in time to a frame.
- :class:`FrameHistory`: the frames of the last ``span`` seconds (bounded in time and count), and the
  selection of the model's T history frames spaced ``frame_dt`` apart, newest last.

Everything here is plain Python / numpy on integer-nanosecond stamps; no ROS calls (the node feeds it).
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from gem_core.ingest.errors import InputRejected, RejectReason

if TYPE_CHECKING:  # annotation only: the ingestion policy itself never runs torch
    from gem_core.backbone import FrameFeatures

NS = 1_000_000_000


@dataclass
class FrameCache:
    """What a consumer (:class:`gem_core.streaming.StreamingEngine`) keeps with a frame, so that each frame is
    decoded and encoded once however many forecasts it takes part in.

    Attributes:
        rgb: per camera, the network-size RGB image [H, W, 3] uint8; None until decoded.
        intrinsics: [N, 3, 3] float32 camera matrices of those images (pixels); None until decoded.
        features: the image encoder's features of the N images (batch 1); None until encoded.
    """

    rgb: list[np.ndarray] | None = None
    intrinsics: np.ndarray | None = None
    features: FrameFeatures | None = None

    @property
    def decoded(self) -> bool:
        return self.rgb is not None

    @property
    def encoded(self) -> bool:
        return self.features is not None


@dataclass
class SyncedFrame:
    """One synchronised camera frame.

    Attributes:
        stamp_ns: the newest of the camera stamps (the frame's time, t = 0 of a forecast made from it).
        camera_stamps_ns: per camera, the message stamp.
        messages: per camera, the undecoded image message.
        pose: [4, 4] float64 base -> odom at ``stamp_ns`` (nearest odometry), filled by the feed; None before.
        cache: the decoded images and encoder features kept with the frame (:class:`FrameCache`).
    """

    stamp_ns: int
    camera_stamps_ns: tuple[int, ...]
    messages: tuple[Any, ...]
    pose: np.ndarray | None = None
    cache: FrameCache = field(default_factory=FrameCache)


class CameraSynchroniser:
    """Approximate-time synchroniser of N camera streams.

    Args:
        num_cameras: N.
        tolerance_s: the largest stamp spread within a frame, seconds.
        queue_size: messages kept per camera while waiting for the others.
    """

    def __init__(self, num_cameras: int, tolerance_s: float, queue_size: int = 8) -> None:
        if num_cameras < 1 or tolerance_s <= 0 or queue_size < 1:
            raise ValueError(f"CameraSynchroniser needs num_cameras >= 1, tolerance > 0, queue_size >= 1; got "
                             f"{num_cameras}, {tolerance_s}, {queue_size}")
        self.num_cameras = num_cameras
        self.tolerance_ns = int(round(tolerance_s * NS))
        self.queue_size = queue_size
        self.queues: list[deque[tuple[int, Any]]] = [deque() for _ in range(num_cameras)]
        self.last_stamp_ns: list[int | None] = [None] * num_cameras
        self.unsynchronised: Counter[int] = Counter()  # camera index -> messages never used in a frame
        # per camera, its stamp minus the median of the others' picked stamps in each of the last N attempted frames
        # (ns). A single attempt can blame the wrong camera (a camera whose message of the next frame came
        # first looks early until the others follow); over N attempts the one that keeps frames from forming
        # is off in every one (see offset_ns, out_of_sync).
        self._offsets: list[deque[int]] = [deque(maxlen=num_cameras) for _ in range(num_cameras)]

    @property
    def offset_ns(self) -> list[int | None]:
        """Per camera, its smallest offset (ns, signed) from the other cameras' median over the last N attempted
        frames; None before the first attempt. Near 0 for a camera in sync."""
        return [min(d, key=abs) if d else None for d in self._offsets]

    def out_of_sync(self) -> dict[int, int]:
        """camera index -> offset ns (:attr:`offset_ns`) of the cameras off by more than the tolerance in each
        of the last N attempts: they keep frames from forming."""
        return {cam: off for cam, off in enumerate(self.offset_ns)
                if off is not None and len(self._offsets[cam]) == self.num_cameras and abs(off) > self.tolerance_ns}

    def reset(self) -> None:
        """Forget every queued message and the per-camera stamp order (after a time jump)."""
        for q in self.queues:
            q.clear()
        self.last_stamp_ns = [None] * self.num_cameras
        for d in self._offsets:
            d.clear()

    def add(self, camera: int, stamp_ns: int, msg: Any) -> SyncedFrame | None:
        """Queue one camera message; returns a frame when this message completes one.

        Raises:
            InputRejected: OUT_OF_ORDER when the stamp is not newer than the camera's previous one.
        """
        last = self.last_stamp_ns[camera]
        if last is not None and stamp_ns <= last:
            raise InputRejected(RejectReason.OUT_OF_ORDER,
                                f"stamp {stamp_ns * 1e-9:.3f} s is not after the previous {last * 1e-9:.3f} s", camera)
        self.last_stamp_ns[camera] = stamp_ns
        q = self.queues[camera]
        q.append((stamp_ns, msg))
        while len(q) > self.queue_size:
            q.popleft()
            self.unsynchronised[camera] += 1
        if any(not qq for qq in self.queues):
            return None
        chosen: list[int] = []
        for qq in self.queues:  # the message nearest to the new one, per camera
            stamps = [s for s, _ in qq]
            chosen.append(min(range(len(stamps)), key=lambda i: abs(stamps[i] - stamp_ns)))
        picked = [qq[i] for qq, i in zip(self.queues, chosen)]
        stamps = [s for s, _ in picked]
        for cam, (d, s) in enumerate(zip(self._offsets, stamps)):
            others = sorted(stamps[:cam] + stamps[cam + 1:])
            d.append(s - others[len(others) // 2] if others else 0)
        if max(stamps) - min(stamps) > self.tolerance_ns:
            return None
        for cam, (qq, i) in enumerate(zip(self.queues, chosen)):
            self.unsynchronised[cam] += i  # older messages of this camera that never made a frame
            for _ in range(i + 1):
                qq.popleft()
        return SyncedFrame(stamp_ns=max(stamps), camera_stamps_ns=tuple(stamps), messages=tuple(m for _, m in picked))


class PoseBuffer:
    """Odometry poses (base -> odom, [4, 4]) of the last ``span_s`` seconds, in stamp order."""

    def __init__(self, span_s: float = 5.0) -> None:
        self.span_ns = int(span_s * NS)
        self.stamps: list[int] = []
        self.poses: list[np.ndarray] = []

    def reset(self) -> None:
        self.stamps.clear()
        self.poses.clear()

    @property
    def newest_ns(self) -> int | None:
        return self.stamps[-1] if self.stamps else None

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Append a pose.

        Raises:
            InputRejected: OUT_OF_ORDER when the stamp is not newer than the newest pose.
        """
        if self.stamps and stamp_ns <= self.stamps[-1]:
            raise InputRejected(RejectReason.OUT_OF_ORDER, f"odometry stamp {stamp_ns * 1e-9:.3f} s is not after "
                                                           f"{self.stamps[-1] * 1e-9:.3f} s")
        self.stamps.append(stamp_ns)
        self.poses.append(pose)
        cut = bisect.bisect_left(self.stamps, stamp_ns - self.span_ns)
        if cut:
            del self.stamps[:cut]
            del self.poses[:cut]

    def nearest(self, stamp_ns: int, tolerance_s: float) -> np.ndarray | None:
        """The pose nearest in time to ``stamp_ns`` if within ``tolerance_s``, else None."""
        if not self.stamps:
            return None
        i = bisect.bisect_left(self.stamps, stamp_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(self.stamps)), key=lambda j: abs(self.stamps[j] - stamp_ns))
        if abs(self.stamps[best] - stamp_ns) > tolerance_s * NS:
            return None
        return self.poses[best]


class FrameHistory:
    """Synchronised frames (with poses) of the last ``span_s`` seconds, newest last.

    Args:
        span_s: frames older than newest − span − tolerance are dropped (2 s: the model's history).
        frame_dt: s between the model's history frames.
        num_frames: T, frames the model takes.
        tolerance_s: how far a history frame may be from its ideal time (previous chosen − frame_dt).
        max_frames: hard cap on stored frames (memory bound whatever the input rate).
    """

    def __init__(self, span_s: float, frame_dt: float, num_frames: int, tolerance_s: float,
                 max_frames: int = 64) -> None:
        self.span_ns = int(round(span_s * NS))
        self.dt_ns = int(round(frame_dt * NS))
        self.num_frames = num_frames
        self.tolerance_ns = int(round(tolerance_s * NS))
        self.frames: deque[SyncedFrame] = deque(maxlen=max_frames)

    def __len__(self) -> int:
        return len(self.frames)

    def reset(self) -> None:
        self.frames.clear()

    @property
    def newest(self) -> SyncedFrame | None:
        return self.frames[-1] if self.frames else None

    def add(self, frame: SyncedFrame) -> None:
        """Append a frame (stamps must increase) and drop the ones that fell out of the span."""
        if self.frames and frame.stamp_ns <= self.frames[-1].stamp_ns:
            raise InputRejected(RejectReason.OUT_OF_ORDER, f"frame stamp {frame.stamp_ns * 1e-9:.3f} s is not after "
                                                           f"{self.frames[-1].stamp_ns * 1e-9:.3f} s")
        self.frames.append(frame)
        oldest_ok = frame.stamp_ns - self.span_ns - self.tolerance_ns
        while self.frames and self.frames[0].stamp_ns < oldest_ok:
            self.frames.popleft()

    def select(self) -> list[SyncedFrame] | None:
        """The model's T frames, oldest first, newest = the newest stored frame; None if the history is short.

        Walks back from the newest frame: each step takes the frame nearest to (previous choice − frame_dt),
        which must be within the tolerance.
        """
        if not self.frames:
            return None
        frames = list(self.frames)
        chosen = [frames[-1]]
        idx = len(frames) - 1
        for _ in range(self.num_frames - 1):
            target = chosen[-1].stamp_ns - self.dt_ns
            candidates = range(idx)
            if not candidates:
                return None
            best = min(candidates, key=lambda j: abs(frames[j].stamp_ns - target))
            if abs(frames[best].stamp_ns - target) > self.tolerance_ns:
                return None
            chosen.append(frames[best])
            idx = best
        return chosen[::-1]


__all__ = ["FrameCache", "SyncedFrame", "CameraSynchroniser", "PoseBuffer", "FrameHistory", "NS"]
