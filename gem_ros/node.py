"""``gem_node``: six cameras + odometry (+ a LiDAR for a LiDAR-initialised model) in; future occupancy, the planned
path and a query service out.

Data path: camera messages -> :class:`~gem_core.ingest.feed.KeyframeFeed` (the ingestion policy shared with
gem-bag-infer: 6-camera sync, nearest odometry pose, keyframes, 2 s history, time-jump resets) -> on each
keyframe (or at a fixed rate; with ``lidar_topic`` and a LiDAR-initialised model, the cloud nearest the keyframe,
:mod:`gem_core.ingest.lidar`) the compute thread (:mod:`gem_ros.worker`) runs the
:class:`~gem_core.streaming.StreamingEngine` (decode + encode only the frames not yet cached, then GEM's
forward) -> the forecast is kept -> per horizon ``slice_at`` + ``splat_sparse`` -> PointCloud2; plan ->
Path; world -> gem_msgs/GaussianWorld + MarkerArray. ``~/query_occupancy`` slices the kept world at any t in
the horizon without re-running the encoder. /diagnostics: :mod:`gem_ros.diagnostics`.

This module is the wiring: parameters, subscriptions (messages -> arrays, :mod:`gem_ros.conversions`), the
feed, publishers and the service.

Time: forecast t is seconds after the newest synchronised camera stamp (the observation); outputs carry
header.stamp = the observation, and every output is expressed in the frame its header names at that stamp:
the clouds in ``output_frame`` (``base_frame`` at the observation, or ``odom_frame``), the plan and markers
in ``base_frame`` (docs/interfaces.md "gem_node's outputs").

Run: ``ros2 run gem_ros gem_node --ros-args --params-file gem_ros/config/gem_node.yaml`` or
``gem_node`` / ``python -m gem_ros.node`` with the same arguments.
"""

from __future__ import annotations

import hashlib
import importlib.util
import math
import sys
import threading
import time
from pathlib import Path as FilePath  # nav_msgs' Path is the message

import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry, Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

from gem_core.ingest.feed import FeedConfig, KeyframeFeed
from gem_core.ingest.lidar import cloud_in_base
from gem_core.ingest.odometry import OdometryLimits
from gem_core.ingest.sync import NS, SyncedFrame
from gem_core.ingest.tf_tree import StaticTransforms
from gem_core.memory import release_freed_memory
from gem_core.streaming import Forecast, OccupancyFrame, SourceCamera, StreamingEngine
from gem_ros import conversions as conv
from gem_ros.conversions import InputRejected, RejectReason
from gem_ros.diagnostics import DiagnosticLimits, LogThrottle, NodeDiagnostics, PipelineSnapshot, Status
from gem_ros.param_declarations import declare_node_params
from gem_ros.params import (NodeParams, ParameterError, apply_runtime_changes, is_shipped_config, lidar_notes,
                            model_config, output_grid, uses_lidar)
from gem_ros.topics import horizon_topic_suffix
from gem_ros.worker import ComputeWorker, EncodeAhead, InferenceWork, WorkItem

_HAVE_TF2_MSGS = importlib.util.find_spec("tf2_msgs") is not None

__all__ = ["GemNode", "Forecast", "main"]

_LIDAR_REJECTS = (RejectReason.BAD_POINT_CLOUD, RejectReason.NO_TRANSFORM)


def _model_card(checkpoint: str) -> str:
    """The title of the MODEL_CARD.md beside ``checkpoint`` when it describes that file, else ''."""
    if not checkpoint:
        return ""
    card = FilePath(checkpoint).with_name("MODEL_CARD.md")
    try:
        title = card.read_text(encoding="utf-8").splitlines()[0].lstrip("# ").strip()
    except (OSError, IndexError, UnicodeDecodeError):
        return ""
    return f"{card}: {title}" if FilePath(checkpoint).name in title else ""


def _file_sha256(path: str) -> str:
    """sha256 hex digest of a file ('' for no path)."""
    if not path:
        return ""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class GemNode(Node):
    """The live GEM node (see the module docstring). Raises ParameterError / ValueError at construction."""

    def __init__(self, **kwargs) -> None:  # kwargs: rclpy Node options (parameter_overrides, ...)
        super().__init__("gem_node", **kwargs)
        self.p: NodeParams = declare_node_params(self)
        self.cfg = model_config(self.p)
        log = self.get_logger()
        if self.p.num_threads:
            torch.set_num_threads(self.p.num_threads)
        n = self.cfg.num_cameras
        self.camera_names = [str(f) for f in self.p.camera_frames]                   # TF frames (optical)
        self.camera_labels = [f.removesuffix("_optical_frame") for f in self.camera_names]  # in logs, diagnostics
        self._reject_log = LogThrottle(2.0)  # one line per (source, reason) every 2 s
        # One compute thread owns the model and runs every torch call of the node (gem_ros.worker); it builds
        # the engine first, and a bad checkpoint is raised here.
        self.lock = threading.Lock()
        self.worker = ComputeWorker(self.lock, self._make_engine, self._take_work, self._run_work, self._on_work_error)
        self.engine: StreamingEngine = self.worker.start()
        if self.engine.runtime_note:
            log.warning(self.engine.runtime_note)
        if self.engine.encoder_note.startswith("ONNX Runtime encoder unavailable"):
            log.warning(self.engine.encoder_note)
        if self.engine.randomly_initialised:
            why = ("the shipped model models/gem_small_synth.pt is not installed" if is_shipped_config(self.p)
                   else f"the shipped model fits only preset SMALL without overrides (this node: preset "
                        f"{self.p.preset}, Q={self.cfg.num_gaussians}, image {list(self.cfg.image_size)})")
            for line in ("!" * 72, f"gem_node: no checkpoint given and {why}:",
                         "running a RANDOMLY INITIALISED GEM. Its occupancy and plan are meaningless;",
                         "pass checkpoint:=<file from gem-train>.", "!" * 72):
                log.warning(line)
        for note in lidar_notes(self.p):
            log.warning(note)
        self.use_lidar = uses_lidar(self.p)  # lidar_topic set and the model LiDAR-initialised
        self.lidar_clouds_received = 0
        self.lidar_points_non_finite = 0          # points dropped from accepted clouds (NaN / inf)
        self.lidar_points_last = 0                # points of the cloud the last forecast got (0: learned anchors)
        self.lidar_anchors_last = 0               # anchors the last forecast started at LiDAR points
        self.lidar_offset_last: float | None = None  # s, that cloud's stamp - the keyframe's
        self.static_tf = StaticTransforms()
        self._warned_extrinsics = False
        self.cam_to_ego = conv.extrinsics_from_list(self.p.camera_extrinsics, n)
        self.extrinsics_source = ["parameter"] * n
        self.cameras: list[SourceCamera | None] = [None] * n   # per camera, its CameraInfo calibration
        self.decode_image = conv.decode_raw_image if self.p.image_transport == "raw" else conv.decode_compressed_image

        self.feed = KeyframeFeed(FeedConfig(
            num_cameras=n, frame_dt=self.cfg.frame_dt, num_history=self.cfg.num_history,
            keyframe_period=1.0 / self.p.keyframe_rate, keyframes_only=self.p.inference_trigger == "keyframe",
            sync_tolerance=self.p.sync_tolerance, history_length=self.p.history_length,
            history_tolerance=self.p.history_tolerance, odom_tolerance=self.p.odom_tolerance,
            odom_wait=self.p.odom_wait,
            time_jump_threshold=self.p.time_jump_threshold, lidar_tolerance=self.p.lidar_tolerance,
            odom_limits=OdometryLimits(self.p.odom_max_position, self.p.odom_max_speed, self.p.odom_max_yaw_rate,
                                       self.p.odom_relocalise_after)),
            on_reject=self._log_reject, on_reset=self._on_reset)
        self.last_synced_wall: float | None = None    # monotonic time the last synchronised frame completed
        self.forecast_ready_wall: float | None = None  # monotonic time the kept world's newest frame completed
        self.last_receipt = [None] * n            # monotonic time of each camera's last message
        self.frame_ready_wall: dict[int, float] = {}  # frame stamp -> monotonic time it was complete
        self.started = time.monotonic()
        self.inferences = 0
        self.latencies: list[float] = []
        self.forecast: Forecast | None = None
        self.last_outputs: list[str] = []         # what the last inference computed and published
        self.last_stages: dict[str, float] = {}   # seconds per stage of the last inference
        self.last_query_ms: dict[str, float] = {}  # ms: wait / compute / reply of the last answered query
        # /diagnostics levels say how things are now: counters are looked at over the last diagnostics_window
        self.diagnostics = NodeDiagnostics(self.camera_labels, self.p.diagnostics_window)
        self.checkpoint_sha256 = _file_sha256(self.p.checkpoint)
        self.model_card = _model_card(self.p.checkpoint)

        inputs = MutuallyExclusiveCallbackGroup()
        services = MutuallyExclusiveCallbackGroup()
        timers = MutuallyExclusiveCallbackGroup()
        # Subscriptions in priority order: rclpy's executor serves the ready ones of a callback group in the
        # order they were created, so on a saturated CPU the last ones starve. Odometry (one message per
        # frame), the LiDAR, /tf_static and the calibrations first: a frame's pose never lags behind its images.
        self.create_subscription(Odometry, self.p.odom_topic, self._on_odom, qos_profile_sensor_data,
                                 callback_group=inputs)
        if self.use_lidar:
            self.create_subscription(PointCloud2, self.p.lidar_topic, self._on_lidar, qos_profile_sensor_data,
                                     callback_group=inputs)
        if _HAVE_TF2_MSGS:
            from tf2_msgs.msg import TFMessage
            latched = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                                 reliability=ReliabilityPolicy.RELIABLE)
            self.create_subscription(TFMessage, "/tf_static", self._on_tf_static, latched, callback_group=inputs)
        else:
            log.info("tf2_msgs is not installed: camera extrinsics come from parameter 'camera_extrinsics'")

        raw = self.p.image_transport == "raw"
        for cam, topic in enumerate(self.p.camera_info_topics):
            self.create_subscription(CameraInfo, topic, lambda msg, cam=cam: self._on_camera_info(cam, msg),
                                     qos_profile_sensor_data, callback_group=inputs)
        for cam, topic in enumerate(self.p.camera_topics):
            self.create_subscription(Image if raw else CompressedImage, topic,
                                     lambda msg, cam=cam: self._on_image(cam, msg), qos_profile_sensor_data,
                                     callback_group=inputs)

        out_qos = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
        self.cloud_pubs = [self.create_publisher(PointCloud2, f"~/occupancy/{horizon_topic_suffix(h)}", out_qos)
                           for h in self.p.horizons]
        self.plan_pub = self.create_publisher(Path, "~/plan", out_qos)
        from gem_msgs.msg import GaussianWorld as GaussianWorldMsg
        from gem_msgs.srv import QueryOccupancy
        self.world_pub = self.create_publisher(GaussianWorldMsg, "~/gaussians", out_qos) \
            if self.p.publish_gaussians else None
        self.marker_pub = self.create_publisher(MarkerArray, "~/gaussian_markers", out_qos) \
            if self.p.publish_markers else None
        self._marker_qos = out_qos
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_service(QueryOccupancy, "~/query_occupancy", self._on_query, callback_group=services)
        self.create_timer(self.p.diagnostics_period, self._publish_diagnostics, callback_group=timers)
        if self.p.inference_trigger == "fixed_rate":
            self.create_timer(1.0 / self.p.inference_rate, self._trigger, callback_group=timers)

        log.info(f"gem_node checkpoint: {self.p.checkpoint or '(none: randomly initialised)'}"
                 + (f" (sha256 {self.checkpoint_sha256[:16]})" if self.checkpoint_sha256 else "")
                 + (f", model card {self.model_card}" if self.model_card else ""))
        log.info(f"gem_node ready: preset {self.p.preset} (Q={self.cfg.num_gaussians}, image {self.cfg.image_size}"
                 + (f", anchors at LiDAR {self.p.lidar_topic}" if self.use_lidar else "") + "), "
                 f"device {self.p.device} (encoder {str(self.engine.encoder_dtype).removeprefix('torch.')} on "
                 f"{self.engine.encoder_runtime} [{self.engine.encoder_note}], network {self.engine.runtime}), "
                 f"trigger {self.p.inference_trigger}, horizons {list(self.p.horizons)} s")

    def _make_engine(self) -> StreamingEngine:
        """The engine of the node's parameters (built on the compute thread)."""
        return StreamingEngine.load(self.cfg, self.p.checkpoint, self.p.device, self.p.encoder_precision,
                                    output_grid(self.p), self.p.splat_backend, self.p.network_runtime,
                                    self.p.encoder_runtime)

    def _on_set_parameters(self, params: list) -> SetParametersResult:
        """``ros2 param set`` on a run-time parameter (gem_ros.params.RUNTIME_PARAMETERS): validated as at
        start-up, then used from the next inference or query; read-only ones are refused by rclpy itself."""
        try:
            new = apply_runtime_changes(self.p, {p.name: p.value for p in params})
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if new.publish_markers and self.marker_pub is None:
            self.marker_pub = self.create_publisher(MarkerArray, "~/gaussian_markers", self._marker_qos)
        self.p = new
        self.get_logger().info("parameters changed: " + ", ".join(f"{p.name}={p.value!r}" for p in params))
        return SetParametersResult(successful=True)

    # --- bookkeeping (the feed's callbacks; lock held) -------------------------------------------------
    def _log_reject(self, exc: InputRejected) -> None:
        """Log one rejected input the feed has counted, throttled per source and reason (2 s)."""
        where = self.camera_labels[exc.camera] if exc.camera is not None else \
            "lidar" if exc.reason in _LIDAR_REJECTS else "odometry"
        if self._reject_log.ready((where, exc.reason), time.monotonic()):
            self.get_logger().warning(f"rejected input from {where}: {exc.reason.value}: {exc.detail} (total "
                                      f"{exc.reason.value}: {self.feed.rejected[exc.reason]})")

    def _on_reset(self, why: str) -> None:
        """The feed forgot every frame, pose and queued message (a time jump, a relocalisation)."""
        self.frame_ready_wall.clear()
        self.get_logger().warning(f"{why}: history reset")

    # --- input callbacks -----------------------------------------------------------------------------
    def _on_camera_info(self, cam: int, msg: CameraInfo) -> None:
        try:
            info = SourceCamera(*conv.camera_info_to_k(msg))
        except InputRejected as exc:
            with self.lock:
                self.feed.reject(exc.for_camera(cam))
            return
        self.cameras[cam] = info

    def _on_tf_static(self, msg) -> None:  # tf2_msgs/TFMessage
        """Camera extrinsics from /tf_static, chains composed (REP 103: base_frame -> cam_x -> cam_x_optical_frame).
        A camera frame named without ``_optical_frame`` whose optical child is not published is taken as it is
        (bags of converter version 1 put the optical pose there)."""
        for tr in msg.transforms:
            try:
                self.static_tf.add(tr.header.frame_id, tr.child_frame_id, conv.transform_to_matrix(tr.transform))
            except ValueError as exc:
                self.get_logger().warning(f"/tf_static {tr.child_frame_id}: {exc}", throttle_duration_sec=2.0)
        for cam, frame in enumerate(self.camera_names):
            found = self.static_tf.lookup(self.p.base_frame, frame)
            legacy = frame.removesuffix("_optical_frame")
            if found is None and legacy != frame and self.static_tf.lookup(legacy, frame) is None:
                found = self.static_tf.lookup(self.p.base_frame, legacy)
            if found is not None:
                self.cam_to_ego[cam] = found
                self.extrinsics_source[cam] = "/tf_static"

    # The input callbacks share one mutually exclusive callback group: they run one at a time, in order, so
    # the frames they keep need no lock between the feed handing them out and adding them to the history.
    def _on_image(self, cam: int, msg) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        with self.lock:
            self.last_receipt[cam] = time.monotonic()
            update = self.feed.add_image(cam, stamp_ns, msg)
            if update.synchronised is not None:
                self.last_synced_wall = time.monotonic()
                self.frame_ready_wall[update.synchronised.stamp_ns] = self.last_synced_wall
        for frame in update.posed:
            self._keep(frame)

    def _on_odom(self, msg: Odometry) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        with self.lock:
            try:
                pose = conv.odometry_to_pose(msg)
            except InputRejected as exc:
                self.feed.reject(exc)
                return
            posed = self.feed.add_odometry(stamp_ns, pose)
        for frame in posed:
            self._keep(frame)

    def _on_lidar(self, msg: PointCloud2) -> None:
        """A LiDAR cloud: x, y, z (non-finite points dropped, counted) moved into base_frame by the static
        transform of its frame_id, kept in the feed by stamp (a forecast takes the one nearest its keyframe)."""
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        try:  # outside the lock: a whole cloud's bytes. /tf_static is written in this callback group.
            points, non_finite = conv.lidar_cloud_points(msg)
            points = cloud_in_base(points, msg.header.frame_id, self.p.base_frame, self.static_tf)
        except InputRejected as exc:
            with self.lock:
                self.feed.reject(exc)
            return
        with self.lock:
            posed = self.feed.add_lidar(stamp_ns, points)  # a keyframe that waited for its cloud
            self.lidar_clouds_received += 1
            self.lidar_points_non_finite += non_finite
        for frame in posed:
            self._keep(frame)

    def _keep(self, frame: SyncedFrame) -> None:
        """A posed frame into the history (through the feed); trigger inference on keyframes. Input callbacks
        only, lock NOT held: a keyframe's JPEGs are decoded outside the lock (tens of ms that must not hold up
        the compute thread or a query)."""
        keyframes = self.p.inference_trigger == "keyframe"
        with self.lock:
            if not self.feed.wants(frame):
                self.frame_ready_wall.pop(frame.stamp_ns, None)
                return
        if keyframes:
            try:  # keyframes are decoded at once (2 Hz), so bad images are counted even during warm-up
                self.engine.decode(frame, self.cameras, self.decode_image)
            except InputRejected as exc:
                with self.lock:
                    self.feed.reject(exc)
                    self.frame_ready_wall.pop(frame.stamp_ns, None)
                return
        with self.lock:
            if self.feed.keep(frame) and keyframes:
                self._trigger_locked()

    # --- inference -----------------------------------------------------------------------------------
    def _trigger(self) -> None:
        with self.lock:
            self._trigger_locked()

    def _trigger_locked(self) -> None:
        if self.worker.trigger():
            self.feed.rejected[RejectReason.INFERENCE_BUSY] += 1

    def _take_work(self) -> WorkItem | None:
        """What the compute thread does next for a trigger (lock held): an inference on the next history, an
        encode of the newest keyframe ahead while the history is too short, or None (nothing new)."""
        frames = self.feed.next_history()
        if frames is None:
            newest = self.feed.history.newest
            if newest is None or not newest.cache.decoded or newest.cache.encoded:
                return None
            return EncodeAhead(newest)
        ready = self.frame_ready_wall.get(frames[-1].stamp_ns, time.monotonic())
        lidar = self.feed.lidar_for(frames[-1]) if self.use_lidar else None
        return InferenceWork(frames, self.cam_to_ego.copy(), list(self.cameras), ready, lidar)

    def _run_work(self, item: WorkItem) -> None:
        if isinstance(item, EncodeAhead):  # too little history yet: encode the newest keyframe now, not all later
            self.engine.encode([item.frame])
        else:
            self._infer_and_publish(item)

    def _on_work_error(self, item: WorkItem | None, exc: Exception) -> bool:
        """Count and log a failed work item; False (stop the compute thread) when rclpy is shutting down."""
        if isinstance(exc, InputRejected) and isinstance(item, InferenceWork):
            with self.lock:
                self.feed.reject(exc)
                self._drop_undecodable(item.frames)
            return True
        if item is not None and not self.context.ok():  # Ctrl-C mid-inference: rclpy shut down under a publish
            return False
        with self.lock:
            self.feed.rejected[RejectReason.INFERENCE_FAILED] += 1
        self.get_logger().error(f"inference failed: {type(exc).__name__}: {exc}", throttle_duration_sec=2.0)
        return True

    def _drop_undecodable(self, frames: list[SyncedFrame]) -> None:
        """Remove the first frame that failed to decode from the history (decoding stops there). Lock held."""
        bad = [f for f in frames if not f.cache.decoded]
        for f in bad[:1]:
            if f in self.feed.history.frames:
                self.feed.history.frames.remove(f)

    def _infer_and_publish(self, work: InferenceWork) -> None:
        fallback = [c for c, src in zip(self.camera_labels, self.extrinsics_source) if src == "parameter"]
        if fallback and not self._warned_extrinsics:  # once: a /tf_static that never arrived is no silent fallback
            self._warned_extrinsics = True
            self.get_logger().warning(
                f"no /tf_static transform {self.p.base_frame} -> camera frame for {', '.join(fallback)} (looked for "
                f"{', '.join(self.camera_names[self.camera_labels.index(c)] for c in fallback)}): using parameter "
                f"camera_extrinsics (a bag played without transient-local /tf_static, or no tf2_msgs?)")
        engine, run_jobs = self.engine, self.worker.run_jobs
        stages: dict[str, float] = {}
        t0 = time.monotonic()
        for f in work.frames:
            engine.decode(f, work.cameras, self.decode_image)
        stages["decode"] = time.monotonic() - t0
        # The work is done in steps (encode, refine, one splat per horizon); between steps the compute thread
        # answers pending query-service calls first, so that a query waits for at most one step, not a whole
        # inference.
        run_jobs()
        stages["encode"] = 0.0
        for f in work.frames:  # normally only the newest is new; after a start or a reset, one step per frame
            if not f.cache.encoded:
                t0 = time.monotonic()
                engine.encode([f])
                stages["encode"] += time.monotonic() - t0
                run_jobs()
        run_jobs()
        t0 = time.monotonic()
        forecast = engine.forecast(work.frames, work.cam_to_ego, None if work.lidar is None else work.lidar.points)
        stages["refine"] = time.monotonic() - t0
        with self.lock:
            self.forecast = forecast
            self.forecast_ready_wall = work.ready_wall
            self.lidar_points_last, self.lidar_anchors_last = forecast.lidar_points, forecast.lidar_anchors
            self.lidar_offset_last = None if work.lidar is None else \
                (work.lidar.stamp_ns - forecast.observation_ns) / NS
        header = Header(frame_id=self.p.base_frame, stamp=conv.ns_to_stamp(forecast.observation_ns))
        cloud_header = Header(frame_id=self.p.output_frame, stamp=header.stamp)
        frame = OccupancyFrame.ODOM if self.p.output_frame != self.p.base_frame else OccupancyFrame.OBSERVATION
        wanted = [(h, pub) for h, pub in zip(self.p.horizons, self.cloud_pubs) if self._wanted(pub)]
        stages["splat"] = stages["publish"] = 0.0
        for h, pub in wanted:  # each cloud goes out as soon as it is ready
            run_jobs()
            t0 = time.monotonic()
            vox, = engine.occupancy(forecast, [h], self.p.min_probability, min_alpha=self.p.splat_min_alpha,
                                    frame=frame)
            t1 = time.monotonic()
            # Published here, not handed to another thread: the splat keeps both cores busy, so a second thread
            # only slows it (measured: splat +12 %, publish 2x, end to end no better).
            pub.publish(conv.occupancy_cloud(cloud_header, vox.centres, vox.labels, vox.probability))
            stages["splat"] += t1 - t0
            stages["publish"] += time.monotonic() - t1
        latency = time.monotonic() - work.ready_wall
        self.plan_pub.publish(conv.plan_path(header, engine.plan_poses(forecast)))
        outputs = [f"occupancy/{horizon_topic_suffix(h)}" for h, _ in wanted] + ["plan"]
        if self.world_pub is not None and self._wanted(self.world_pub):
            self.world_pub.publish(conv.gaussian_world_msg(header, forecast.world, forecast.horizon))
            outputs.append("gaussians")
        if self.p.publish_markers and self.marker_pub is not None and self._wanted(self.marker_pub):
            self.marker_pub.publish(conv.gaussian_markers(header, forecast.world, self.p.max_markers))
            outputs.append("gaussian_markers")
        every = self.p.memory_trim_every
        if every > 0 and (self.inferences + 1) % every == 0:  # the outputs are out: not in the latency
            t0 = time.monotonic()
            release_freed_memory()
            stages["trim"] = time.monotonic() - t0
        with self.lock:
            self.last_outputs = outputs
            self.last_stages = stages
            self.inferences += 1
            self.latencies = (self.latencies + [latency])[-50:]
            for stamp in [s for s in self.frame_ready_wall if s <= forecast.observation_ns]:
                del self.frame_ready_wall[stamp]

    def _wanted(self, pub) -> bool:
        """Whether to compute and publish on ``pub`` now (always, unless lazy_publishing and nobody listens)."""
        return not self.p.lazy_publishing or pub.get_subscription_count() > 0

    # --- service ---------------------------------------------------------------------------------------
    def _on_query(self, request, response):
        called = time.monotonic()
        with self.lock:
            forecast = self.forecast
        response.success = False
        if forecast is None:
            response.message = "no world yet: no forecast has been made (waiting for synchronised camera frames " \
                               "and odometry)"
            return response
        stale_world = self._stale_world()
        if stale_world:
            response.message = stale_world
            return response
        if request.use_absolute_stamp:
            t = (conv.stamp_to_ns(request.stamp) - forecast.observation_ns) / NS
        else:
            t = float(request.time_from_observation)
        if not math.isfinite(t) or t < 0.0 or t > forecast.horizon + 1e-9:
            response.message = (f"time {t:.3f} s after the observation is outside the forecast horizon "
                                 f"[0, {forecast.horizon}] s")
            return response
        classes = [int(c) for c in request.classes]
        bad = [c for c in classes if not 0 <= c <= 16]
        if bad:
            response.message = f"bad class index {bad}: classes must be Occ3D indices 0..16"
            return response
        min_p = float(request.min_probability) or self.p.min_probability
        if not 0.0 < min_p <= 1.0:
            response.message = f"min_probability {min_p} must be in (0, 1]"
            return response
        engine, min_alpha, frame = self.engine, self.p.splat_min_alpha, self.p.output_frame
        where = OccupancyFrame.ODOM if frame != self.p.base_frame else OccupancyFrame.OBSERVATION
        def answer() -> tuple:
            started = time.monotonic()
            voxels = engine.occupancy(forecast, [t], min_p, classes or None, min_alpha=min_alpha, frame=where)[0]
            return voxels, engine.plan_pose(forecast, t), started, time.monotonic()

        job = self.worker.submit(answer)
        try:
            (centres, labels, prob), pose, started, computed = job.result(timeout=self.p.query_timeout)
        except TimeoutError:
            job.cancel()
            response.message = f"the compute thread did not answer within query_timeout = {self.p.query_timeout} s"
            return response
        except Exception as exc:  # shutting down, or the slice failed: an answer, never a crashed executor
            response.message = f"query failed: {type(exc).__name__}: {exc}"
            return response
        header = Header(frame_id=self.p.base_frame, stamp=conv.ns_to_stamp(forecast.observation_ns))
        response.occupancy = conv.occupancy_cloud(Header(frame_id=frame, stamp=header.stamp), centres, labels, prob)
        response.planned_pose = conv.pose_stamped(header, *pose)
        response.observation_stamp = header.stamp
        response.stamp = conv.ns_to_stamp(forecast.observation_ns + int(round(t * NS)))
        response.time_from_observation = t
        response.success = True
        response.message = ""
        # where a query's time goes (ms): waiting for the compute thread, slicing + splatting, the reply's cloud
        self.last_query_ms = {"wait": (started - called) * 1e3, "compute": (computed - started) * 1e3,
                              "reply": (time.monotonic() - computed) * 1e3}
        return response

    # --- freshness -------------------------------------------------------------------------------------
    def world_age(self) -> float | None:
        """s (wall clock) since the kept world's newest frame was complete; None before the first forecast."""
        ready = self.forecast_ready_wall
        return None if ready is None else time.monotonic() - ready

    def _no_frame_reason(self) -> str:
        """Why no new forecast is being made, as far as the inputs tell (stale or unsynchronised cameras)."""
        with self.lock:
            stale = self.stale_cameras()
            out_of_sync = self.feed.sync.out_of_sync()
        if stale:
            return f"stale cameras {', '.join(stale)}"
        if out_of_sync:
            return "cameras out of sync: " + ", ".join(
                f"{self.camera_labels[c]} {off / 1e6:+.0f} ms" for c, off in out_of_sync.items())
        return "no new synchronised keyframe with odometry"

    def _stale_world(self) -> str:
        """The refusal of a query on a world older than max_world_age ("" when it is fresh enough)."""
        age = self.world_age()
        if age is None or age <= self.p.max_world_age:
            return ""
        return (f"the kept world is {age:.1f} s old (max_world_age {self.p.max_world_age:g} s): "
                f"{self._no_frame_reason()}")

    # --- diagnostics (gem_ros.diagnostics builds the statuses) ----------------------------------------
    def stale_cameras(self) -> list[str]:
        """Cameras without a message for ``camera_timeout`` seconds (wall clock)."""
        now = time.monotonic()
        out = []
        for cam, last in enumerate(self.last_receipt):
            ref = self.started if last is None else last
            if now - ref > self.p.camera_timeout:
                out.append(self.camera_labels[cam])
        return out

    def _snapshot(self) -> PipelineSnapshot:
        """The state diagnostics report, read at one moment."""
        stale_world = self._stale_world()
        age = self.world_age()
        with self.lock:
            feed, sync = self.feed, self.feed.sync
            rejected = dict(feed.rejected)
            by_camera = dict(feed.rejected_by_camera)
            # the synchroniser's drops, per camera (messages never used in a frame)
            for cam, count in sync.unsynchronised.items():
                by_camera[(cam, RejectReason.UNSYNCHRONISED)] = count
            rejected[RejectReason.UNSYNCHRONISED] = sum(sync.unsynchronised.values())
            lat = list(self.latencies)
            now = time.monotonic()
            values = {
                "inferences": str(self.inferences),
                "history_frames": str(len(feed.history)),
                "history_resets": str(feed.resets),
                "world_observation_stamp": "" if self.forecast is None else f"{self.forecast.observation_ns / NS:.9f}",
                "last_latency_ms": f"{lat[-1] * 1e3:.1f}" if lat else "",
                "mean_latency_ms": f"{sum(lat) / len(lat) * 1e3:.1f}" if lat else "",
                "stale_cameras": ",".join(self.stale_cameras()),
                "last_outputs": ",".join(self.last_outputs),
                "last_stage_ms": ",".join(f"{k}={v * 1e3:.0f}" for k, v in self.last_stages.items()),
                "last_query_ms": ",".join(f"{k}={v:.1f}" for k, v in self.last_query_ms.items()),
                "encoder_dtype": str(self.engine.encoder_dtype).removeprefix("torch."),
                "encoder_runtime": self.engine.encoder_runtime,
                "encoder_runtime_reason": self.engine.encoder_note,
                "network_runtime": self.engine.runtime,
                "network_runtime_reason": self.engine.runtime_note,
                "lidar_topic": self.p.lidar_topic if self.use_lidar else "",
                "lidar_clouds_received": str(self.lidar_clouds_received),
                "lidar_points_non_finite": str(self.lidar_points_non_finite),
                "lidar_points_last_forecast": str(self.lidar_points_last),
                "lidar_anchors_last_forecast": str(self.lidar_anchors_last),
                "lidar_offset_ms_last_forecast": "" if self.lidar_offset_last is None
                else f"{self.lidar_offset_last * 1e3:+.1f}",
                "python_switch_interval_s": f"{sys.getswitchinterval():g}",
                "extrinsics": ",".join(f"{c}:{s}" for c, s in zip(self.camera_labels, self.extrinsics_source)),
                "odom_relocalisations": str(feed.gate.relocalisations),
                "seconds_since_synchronised_frame": f"{now - (self.last_synced_wall or self.started):.1f}",
                "checkpoint": self.p.checkpoint,
                "checkpoint_sha256": self.checkpoint_sha256,
                "model_card": self.model_card,
            }
            return PipelineSnapshot(
                now=now, uptime=now - self.started, stale_cameras=self.stale_cameras(),
                all_cameras_seen=all(t is not None for t in self.last_receipt), rejected=rejected,
                rejected_by_camera=by_camera, out_of_sync=sync.out_of_sync(), sync_offsets_ns=list(sync.offset_ns),
                since_sync=now - (self.last_synced_wall or self.started), inferences=self.inferences,
                has_forecast=self.forecast is not None, world_age=age, last_latency=lat[-1] if lat else None,
                stale_world=stale_world, values=values)

    def _publish_diagnostics(self) -> None:
        p = self.p
        limits = DiagnosticLimits(
            window_s=p.diagnostics_window, camera_timeout=p.camera_timeout, sync_tolerance=p.sync_tolerance,
            expected_hz=p.keyframe_rate if p.inference_trigger == "keyframe" else p.inference_rate,
            max_world_age=p.max_world_age, max_output_latency=p.max_output_latency)
        statuses = [_status_msg(s) for s in self.diagnostics.statuses(self._snapshot(), limits)]
        self.diag_pub.publish(DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=statuses))

    # --- shutdown --------------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the compute thread (waits for a running inference to finish; pending queries fail)."""
        self.worker.close()


def _status_msg(status: Status) -> DiagnosticStatus:
    """A :class:`gem_ros.diagnostics.Status` as the message."""
    return DiagnosticStatus(level=bytes([status.level]), name=status.name, message=status.message,
                            hardware_id=status.hardware_id,
                            values=[KeyValue(key=k, value=v) for k, v in status.values.items()])


def main(args: list[str] | None = None) -> int:
    """Entry point of ``gem_node``: returns 0 on a clean shutdown, 2 on bad parameters or checkpoint."""
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = GemNode()
        except (ParameterError, ValueError, FileNotFoundError) as exc:
            print(f"gem_node: error: {exc}", file=sys.stderr, flush=True)
            return 2
        if node.p.python_switch_interval > 0:
            sys.setswitchinterval(node.p.python_switch_interval)
        executor = MultiThreadedExecutor(num_threads=3)
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown(timeout_sec=1.0)
        return 0
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
