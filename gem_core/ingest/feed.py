"""The ingestion policy of gem_node and gem-bag-infer, in one class: camera message -> synchronised frame ->
odometry pose -> keyframe -> history -> the T frames of the next forecast, with the time-jump and
relocalisation resets.

:class:`KeyframeFeed` holds the :class:`~gem_core.ingest.sync.CameraSynchroniser`, the
:class:`~gem_core.ingest.sync.PoseBuffer` behind the :class:`~gem_core.ingest.odometry.OdometryGate`, and the
:class:`~gem_core.ingest.sync.FrameHistory`. Its caller feeds it messages in arrival order (the node from its
subscriptions, gem-bag-infer in the bag's order) and, for every posed frame it hands back, asks
:meth:`KeyframeFeed.wants` (a keyframe?), prepares the frame (decodes its images: the part the node does
outside its lock), then :meth:`KeyframeFeed.keep` and :meth:`KeyframeFeed.next_history`:

    for frame in feed.add_image(camera, stamp_ns, msg).posed:     # or feed.add_odometry(stamp_ns, pose)
        if feed.wants(frame):
            try:
                engine.decode(frame, ...)
            except InputRejected as exc:
                feed.reject(exc)
                continue
            if feed.keep(frame) and (frames := feed.next_history()) is not None:
                ... forecast from frames ...

Rules (the node's; its parameters of the same names, :class:`FeedConfig`):
  * time: a stamp (camera or odometry) more than ``time_jump_threshold`` behind the newest one seen (a looped
    bag) resets everything (TIME_JUMP_BACK, ``resets``); other stamps that go backwards are OUT_OF_ORDER;
  * odometry: the gate drops implausible samples (ODOM_IMPLAUSIBLE); a jump that persists is a
    relocalisation and resets everything, so that no forecast mixes poses across it;
  * pose: a frame takes the odometry sample nearest its stamp once a sample at or after it arrived, or once
    a frame ``odom_wait`` s younger is synchronised (the odometry lags or stopped); none within
    ``odom_tolerance`` -> NO_ODOMETRY. The wait is in stamps, not frames: a node whose odometry callbacks
    fall behind its camera callbacks on a loaded CPU still poses every frame with the sample gem-bag-infer
    gives it;
  * keyframes: with ``keyframes_only`` a frame enters the history when it is no more than ``sync_tolerance``
    before the next keyframe time, else every posed frame does. The keyframe times are a grid of
    ``keyframe_period`` phased on the last keyframe kept on its time (within ``sync_tolerance``): while none is
    lost that is ``keyframe_period - sync_tolerance`` after the last kept one, following the stream's own
    cadence; when a keyframe is lost (a bad image, no odometry) the next frame stands in for it and the later
    keyframes stay on the grid instead of all moving by a camera frame;
  * each history (T frames, ``frame_dt`` apart, newest last) is handed out once;
  * LiDAR (only for a LiDAR-initialised model): the caller adds clouds already in the base frame
    (:meth:`KeyframeFeed.add_lidar`; :mod:`gem_core.ingest.lidar` reads them); the ``lidar_clouds`` newest by
    stamp are kept, and :meth:`KeyframeFeed.lidar_for` gives a forecast the one nearest its newest frame's
    stamp within ``lidar_tolerance``, moved into the ego frame at that stamp by the odometry. So that the
    nearest cloud is there to choose, a keyframe also waits (as for its odometry, at most ``odom_wait``)
    for a cloud stamped at or after it while the LiDAR is live (its newest cloud at most
    ``frame_dt`` older than the frame); a node that never adds a cloud never waits. A reset forgets the
    clouds too.

Every rejection is counted in ``rejected`` (and per camera in ``rejected_by_camera``), never raised.
Plain Python + numpy; no ROS, no torch.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.lidar import LidarBuffer, LidarCloud, cloud_at_observation
from gem_core.ingest.odometry import OdometryGate, OdometryLimits
from gem_core.ingest.sync import NS, CameraSynchroniser, FrameHistory, PoseBuffer, SyncedFrame


@dataclass(frozen=True)
class FeedConfig:
    """The ingestion parameters; their defaults are gem_node's (gem_ros.params takes them from here).

    Attributes:
        num_cameras: N cameras per frame, in the model's camera order.
        frame_dt: s between the model's history frames (``ModelConfig.frame_dt``).
        num_history: T frames per forecast (``ModelConfig.num_history``).
        keyframe_period: s between keyframes (1 / the node's ``keyframe_rate``).
        keyframes_only: only keyframes enter the history (the node's ``inference_trigger: keyframe``).
        sync_tolerance: s, the largest camera stamp spread within a frame.
        history_length: s of frames kept.
        history_tolerance: s a history frame may be from its ideal time.
        odom_tolerance: s, how near an odometry sample must be to a frame.
        time_jump_threshold: s back that counts as a time jump (a looped bag) rather than out of order.
        odom_limits: the odometry gate's plausibility limits.
        odom_wait: s: how much younger a synchronised frame may be before an older one stops waiting for an
            odometry sample (and a keyframe for a LiDAR cloud) stamped at or after it. A bound on the frames held
            (13 at 12 Hz), not a latency: a frame is posed as soon as its sample arrives.
        lidar_tolerance: s, how near a LiDAR cloud's stamp must be to a forecast's newest frame to start its
            anchors (LiDAR-initialised models only).
        lidar_clouds: LiDAR clouds kept (the newest by stamp).
    """

    num_cameras: int = 6
    frame_dt: float = 0.5
    num_history: int = 5
    keyframe_period: float = 0.5
    keyframes_only: bool = True
    sync_tolerance: float = 0.05
    history_length: float = 2.0
    history_tolerance: float = 0.1
    odom_tolerance: float = 0.25
    time_jump_threshold: float = 1.0
    odom_limits: OdometryLimits = field(default_factory=OdometryLimits)
    odom_wait: float = 1.0
    lidar_tolerance: float = 0.1
    lidar_clouds: int = 4

    def __post_init__(self) -> None:
        if self.keyframe_period <= self.sync_tolerance:
            raise ValueError(f"FeedConfig: keyframe_period {self.keyframe_period} s must exceed sync_tolerance "
                             f"{self.sync_tolerance} s")
        if not self.odom_wait >= 0:
            raise ValueError(f"FeedConfig: odom_wait must be >= 0 s, got {self.odom_wait}")


@dataclass
class ImageUpdate:
    """What one camera message did.

    Attributes:
        synchronised: the frame it completed (before it has a pose), or None.
        posed: frames that now have their pose, oldest first: hand each to :meth:`KeyframeFeed.wants`.
    """

    synchronised: SyncedFrame | None = None
    posed: list[SyncedFrame] = field(default_factory=list)


class KeyframeFeed:
    """The ingestion policy (see the module docstring).

    Args:
        cfg: the parameters.
        on_reject: called with every rejection after it is counted (the node logs it); None = count only.
        on_reset: called with a sentence saying why, after every reset (time jump, relocalisation).

    Attributes:
        rejected: reason -> count (the caller may count its own reasons here too: INFERENCE_BUSY, ...).
        rejected_by_camera: (camera, reason) -> count, for rejections that name a camera.
        resets: history resets (time jumps back and odometry relocalisations).
    """

    def __init__(self, cfg: FeedConfig, on_reject: Callable[[InputRejected], None] | None = None,
                 on_reset: Callable[[str], None] | None = None) -> None:
        self.cfg = cfg
        self.sync = CameraSynchroniser(cfg.num_cameras, cfg.sync_tolerance)
        self.poses = PoseBuffer(span_s=max(5.0, 2 * cfg.history_length))
        self.gate = OdometryGate(cfg.odom_limits)
        self.history = FrameHistory(cfg.history_length, cfg.frame_dt, cfg.num_history, cfg.history_tolerance)
        self.pending: list[SyncedFrame] = []  # synchronised frames waiting for odometry
        self.lidar = LidarBuffer(cfg.lidar_clouds)
        self.rejected: Counter[RejectReason] = Counter()
        self.rejected_by_camera: Counter[tuple[int, RejectReason]] = Counter()
        self.resets = 0
        self.newest_seen_ns: int | None = None
        self.last_kept_ns: int | None = None
        self.last_inferred_ns: int | None = None
        self.phase_ns: int | None = None  # the last keyframe kept on its time: the grid of the next ones
        self._period_ns = int(round(cfg.keyframe_period * NS))
        self._sync_tol_ns = int(round(cfg.sync_tolerance * NS))
        self._time_jump_ns = cfg.time_jump_threshold * NS
        self._odom_wait_ns = cfg.odom_wait * NS
        self._on_reject = on_reject
        self._on_reset = on_reset

    # --- counting --------------------------------------------------------------------------------------
    def reject(self, exc: InputRejected) -> None:
        """Count one rejected input (by camera too when ``exc.camera`` is set) and report it."""
        self.rejected[exc.reason] += 1
        if exc.camera is not None:
            self.rejected_by_camera[(exc.camera, exc.reason)] += 1
        if self._on_reject is not None:
            self._on_reject(exc)

    def reset(self, why: str) -> None:
        """Forget every frame, pose and queued message (counted in ``resets``); ``why`` goes to ``on_reset``."""
        self.resets += 1
        self.sync.reset()
        self.poses.reset()
        self.gate.reset()
        self.history.reset()
        self.pending.clear()
        self.lidar.reset()
        self.last_kept_ns = self.last_inferred_ns = self.phase_ns = None
        if self._on_reset is not None:
            self._on_reset(why)

    def _check_time(self, stamp_ns: int) -> None:
        if self.newest_seen_ns is not None and stamp_ns < self.newest_seen_ns - self._time_jump_ns:
            self.rejected[RejectReason.TIME_JUMP_BACK] += 1
            why = f"time jumped back from {self.newest_seen_ns / NS:.3f} s to {stamp_ns / NS:.3f} s"
            self.newest_seen_ns = stamp_ns
            self.reset(why)
        elif self.newest_seen_ns is None or stamp_ns > self.newest_seen_ns:
            self.newest_seen_ns = stamp_ns

    # --- inputs ----------------------------------------------------------------------------------------
    def add_image(self, camera: int, stamp_ns: int, msg: Any) -> ImageUpdate:
        """Feed one camera message (header stamp ``stamp_ns``; ``msg`` is kept undecoded in the frame)."""
        self._check_time(stamp_ns)
        try:
            frame = self.sync.add(camera, stamp_ns, msg)
        except InputRejected as exc:
            self.reject(exc)
            return ImageUpdate()
        if frame is None:
            return ImageUpdate()
        self.pending.append(frame)
        return ImageUpdate(frame, self._resolve_pending())

    def add_odometry(self, stamp_ns: int, pose: np.ndarray) -> list[SyncedFrame]:
        """Feed one odometry sample: ``pose`` [4, 4] float64 base -> odom at ``stamp_ns``. Returns the frames it
        gave a pose to, oldest first."""
        self._check_time(stamp_ns)
        try:  # physically implausible jumps are dropped; one that persists resets the history
            relocalised = self.gate.check(stamp_ns, pose)
        except InputRejected as exc:
            self.reject(exc)
            return []
        if relocalised:
            self.reset(f"odometry jumped and stayed there for odom_relocalise_after = "
                       f"{self.cfg.odom_limits.relocalise_after} s (relocalisation {self.gate.relocalisations})")
        try:
            self.poses.add(stamp_ns, pose)
        except InputRejected as exc:
            self.reject(exc)
            return []
        self.gate.accept(stamp_ns, pose)
        return self._resolve_pending()

    def _resolve_pending(self) -> list[SyncedFrame]:
        """Give waiting frames their nearest odometry pose once it is decided; returns them, oldest first."""
        posed: list[SyncedFrame] = []
        newest = self.poses.newest_ns
        while self.pending:
            frame = self.pending[0]
            decided = newest is not None and newest >= frame.stamp_ns and self._lidar_decided(frame)
            if not decided and self.pending[-1].stamp_ns - frame.stamp_ns <= self._odom_wait_ns:
                break
            self.pending.pop(0)
            pose = self.poses.nearest(frame.stamp_ns, self.cfg.odom_tolerance)
            if pose is None:
                self.reject(InputRejected(RejectReason.NO_ODOMETRY, f"no odometry within {self.cfg.odom_tolerance} s "
                                                                    f"of frame {frame.stamp_ns / NS:.3f} s"))
                continue
            frame.pose = pose
            posed.append(frame)
        return posed

    def add_lidar(self, stamp_ns: int, points: np.ndarray) -> list[SyncedFrame]:
        """Keep one LiDAR cloud: ``points`` [P, 3] metres in the base frame at ``stamp_ns`` (its header stamp).
        Its stamp is not checked for time jumps (the cameras and odometry decide resets). Returns the frames
        that waited for it and now have their pose, oldest first (as :meth:`add_odometry`)."""
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"add_lidar: points must be [P, 3], got {list(pts.shape)}")
        self.lidar.add(LidarCloud(int(stamp_ns), pts))
        return self._resolve_pending()

    def _lidar_decided(self, frame: SyncedFrame) -> bool:
        """Whether the cloud nearest ``frame`` is known: no LiDAR (no cloud yet), a cloud stamped at or after
        it, a LiDAR silent for more than ``frame_dt`` before it, or a frame that is no keyframe."""
        newest = self.lidar.newest_ns
        if newest is None or newest >= frame.stamp_ns or frame.stamp_ns - newest > self.cfg.frame_dt * NS:
            return True
        return not self.wants(frame)

    def lidar_for(self, frame: SyncedFrame) -> LidarCloud | None:
        """The kept cloud nearest ``frame``'s stamp within ``lidar_tolerance``, its points moved into the ego frame
        at ``frame.stamp_ns`` (the odometry pose nearest the cloud's stamp, within ``odom_tolerance``, against
        the frame's pose; without one the points are used as they are); None when no cloud is that near."""
        cloud = self.lidar.nearest(frame.stamp_ns, int(round(self.cfg.lidar_tolerance * NS)))
        if cloud is None:
            return None
        if frame.pose is None:
            raise ValueError("lidar_for: the frame has no pose yet (hand it a frame the feed has posed)")
        pose = self.poses.nearest(cloud.stamp_ns, self.cfg.odom_tolerance)
        return LidarCloud(cloud.stamp_ns, cloud_at_observation(cloud.points, pose, frame.pose))

    # --- keyframes and history -------------------------------------------------------------------------
    def next_keyframe_ns(self) -> int | None:
        """The next keyframe time: the first point of the grid (``phase_ns`` + k ``keyframe_period``) more than
        ``sync_tolerance`` after the last kept keyframe; None before the first keyframe."""
        if self.last_kept_ns is None or self.phase_ns is None:
            return None
        k = (self.last_kept_ns - self.phase_ns + self._sync_tol_ns) // self._period_ns + 1
        return self.phase_ns + k * self._period_ns

    def wants(self, frame: SyncedFrame) -> bool:
        """Whether a posed frame is to enter the history (a keyframe, or any frame without ``keyframes_only``)."""
        if not self.cfg.keyframes_only:
            return True
        due = self.next_keyframe_ns()
        return due is None or frame.stamp_ns >= due - self._sync_tol_ns

    def keep(self, frame: SyncedFrame) -> bool:
        """Store a wanted (and prepared) frame in the history; False when it is rejected (OUT_OF_ORDER)."""
        try:
            self.history.add(frame)
        except InputRejected as exc:
            self.reject(exc)
            return False
        due = self.next_keyframe_ns()
        if due is None or abs(frame.stamp_ns - due) <= self._sync_tol_ns:
            self.phase_ns = frame.stamp_ns  # on its time (or the first): the grid follows the stream's cadence
        self.last_kept_ns = frame.stamp_ns
        return True

    def next_history(self) -> list[SyncedFrame] | None:
        """The T frames of the next forecast (oldest first), once per newest frame; None when the history is
        short or its newest frame was handed out already."""
        frames = self.history.select()
        if frames is None or frames[-1].stamp_ns == self.last_inferred_ns:
            return None
        self.last_inferred_ns = frames[-1].stamp_ns
        return frames


__all__ = ["FeedConfig", "ImageUpdate", "KeyframeFeed"]
