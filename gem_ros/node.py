"""``gem_node``: six cameras + odometry in; future occupancy, the planned path and a query service out.

Data path: camera messages -> :class:`~gem_core.ingest.sync.CameraSynchroniser` (6-camera frame) + nearest
odometry pose -> :class:`~gem_core.ingest.sync.FrameHistory` (2 s) -> on each keyframe (or at a fixed rate) a
compute thread runs :class:`ForecastRunner` (decode + encode only the frames not yet cached, then GEM's
forward) -> the Gaussian world is kept -> per horizon ``slice_at`` + ``splat_sparse`` -> PointCloud2;
plan -> Path; world -> gem_msgs/GaussianWorld + MarkerArray. ``~/query_occupancy`` slices the kept world
at any t in the horizon without re-running the encoder.

Time: forecast t is seconds after the newest synchronised camera stamp (the observation); outputs carry
header.stamp = the observation, and every output is expressed in the frame its header names at that stamp:
the clouds in ``output_frame`` (``base_frame`` at the observation, or ``odom_frame``), the plan and markers
in ``base_frame`` (docs/interfaces.md "gem_node's outputs").

Run: ``ros2 run gem_ros gem_node --ros-args --params-file gem_ros/config/gem_node.yaml`` or
``gem_node`` / ``python -m gem_ros.node`` with the same arguments.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import importlib.util
import math
import sys
import threading
import time
from collections import Counter
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path as FilePath  # nav_msgs' Path is the message
from typing import Any, Callable

import numpy as np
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

from gem_core.config import GridConfig, ModelConfig
from gem_core.data.dataset import ego_state_from_history
from gem_core.data.images import ImageConfig
from gem_core.gaussians import GaussianWorld
from gem_core.geometry import planar_pose_delta
from gem_core.heads import plan_pose_at
from gem_core.splat import splat_sparse
from gem_ros import conversions as conv
from gem_ros.conversions import InputRejected, RejectReason
from gem_core.ingest.odometry import OdometryGate, OdometryLimits
from gem_core.ingest.sync import NS, CameraSynchroniser, FrameHistory, PoseBuffer, SyncedFrame
from gem_core.ingest.tf_tree import StaticTransforms, planar_pose_matrix, transform_points
from gem_ros.diagnostics import CounterWindow, pipeline_level, rate_level
from gem_ros.param_declarations import declare_node_params
from gem_ros.params import (NodeParams, ParameterError, apply_runtime_changes, is_shipped_config, model_config,
                            output_grid)
from gem_ros.topics import horizon_topic_suffix

_HAVE_TF2_MSGS = importlib.util.find_spec("tf2_msgs") is not None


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


def _release_free_memory() -> None:
    """Hand freed heap pages back to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    Every inference allocates and frees tens of MB in sizes that vary with the forecast (clouds of
    different lengths, from several threads); glibc keeps such freed chunks in its per-thread arenas, so
    without a trim the resident size ratchets up with each new high-water mark although nothing is
    leaked. ~3 ms on a 600 MiB process (parameter ``memory_trim_every``).
    """
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)


_LIBC = None


@dataclass(frozen=True)
class Forecast:
    """One inference result, kept by the node until the next one (immutable once published).

    Attributes:
        world: the Gaussian world, batch size 1, on the model's device (ego frame at the observation).
        waypoints: [1, K, 2] planned positions, metres, waypoint k at (k + 1) * frame_dt.
        observation_ns: stamp of the newest frame it was inferred from (t = 0), ns.
        horizon: s, the largest valid query time.
        observation_pose: [4, 4] float64 base -> odom pose at the observation (from odometry), or None.
    """

    world: GaussianWorld
    waypoints: torch.Tensor
    observation_ns: int
    horizon: float
    observation_pose: np.ndarray | None = None


class ForecastRunner:
    """GEM behind one call: frames (with poses) in, :class:`Forecast` out. Caches per-frame encoder features.

    Args:
        cfg: the model configuration.
        checkpoint: path of a gem-train checkpoint, or "" for a randomly initialised model.
        device: torch device string.
        splat_backend: gem_core splat backend ("auto", "cpp", "torch").
        grid: the grid of the clouds and queries (default: the model's).
        encoder_precision: "float32", "bfloat16" or "auto" (see gem_core.backbone.encoder_inference_dtype).
        runtime: "eager", or "torchscript" (gem_core.runtime.TracedStreamer: traced at construction and
            checked against eager; if tracing or the check fails, eager is used and ``runtime_note`` says why).

    Raises:
        ValueError / FileNotFoundError: the checkpoint does not exist or does not match ``cfg``, or the
            encoder precision is unknown or unsupported here.
    """

    def __init__(self, cfg: ModelConfig, checkpoint: str, device: str, splat_backend: str = "auto",
                 grid: GridConfig | None = None, encoder_precision: str = "float32", runtime: str = "eager") -> None:
        from gem_core.backbone import encoder_inference_dtype
        from gem_core.model import GEM

        self.cfg = cfg
        self.device = torch.device(device)
        self.image_cfg = ImageConfig(image_size=cfg.image_size)
        if checkpoint:
            from gem_core.checkpoint import load_model
            self.model, _ = load_model(checkpoint, expected_cfg=cfg, device=self.device)
        else:
            torch.manual_seed(0)
            self.model = GEM(cfg).to(self.device)
        self.model.eval()
        self.encoder_dtype = encoder_inference_dtype(encoder_precision, self.device)
        self.model.encoder.set_inference_dtype(self.encoder_dtype)
        self.randomly_initialised = not checkpoint
        self.traced = None
        self.runtime, self.runtime_note = "eager", ""
        if runtime == "torchscript":
            from gem_core.runtime import TracedStreamer
            try:
                self.traced = TracedStreamer(self.model)
                self.runtime = "torchscript"
            except (RuntimeError, ValueError) as exc:  # the tracer's errors, or traced != eager
                self.runtime_note = f"TorchScript unavailable ({type(exc).__name__}: {exc}); running eager"
        elif runtime != "eager":
            raise ValueError(f"unknown network runtime {runtime!r}: 'torchscript' or 'eager'")
        self.splat_backend = splat_backend
        self.grid = grid or cfg.grid

    @torch.inference_mode()
    def warm_up(self) -> None:
        """Splat a one-Gaussian world once (builds the C++ splat kernel now rather than on the first keyframe)."""
        one = lambda *shape: torch.ones(1, 1, *shape, device=self.device)  # noqa: E731
        world = GaussianWorld(means=one(3) * 0.2, t_anchor=one(), vel_ego=one(3) * 0, vel_dyn=one(3) * 0,
                              alpha=one() * 0.5, scales=one(3), quats=torch.tensor([[[1.0, 0, 0, 0]]], device=self.device),
                              sigma_t=one(), opacity=one() * 0.5, logits=one(18))
        splat_sparse(world.slice_at(0.0), self.grid, backend=self.splat_backend)

    def decode(self, frame: SyncedFrame, infos: list[tuple[np.ndarray, tuple[int, int]] | None],
               raw: bool) -> None:
        """Decode and resize the frame's images into ``frame.cache``: "rgb" (N RGB uint8 [H, W, 3] arrays) and
        "intrinsics" ([N, 3, 3] tensor). OpenCV and numpy only, no torch op: safe on any thread.

        Raises:
            InputRejected: NO_CAMERA_INFO or the decoder's reasons; ``detail`` names the camera index.
        """
        if "rgb" in frame.cache:
            return
        images, ks = [], []
        for cam, msg in enumerate(frame.messages):
            info = infos[cam]
            if info is None:
                raise InputRejected(RejectReason.NO_CAMERA_INFO, f"camera {cam}: no CameraInfo received yet")
            k, src_size = info
            try:
                rgb, tf = (conv.decode_raw_image if raw else conv.decode_compressed_image)(msg, src_size, self.image_cfg)
            except InputRejected as exc:
                raise InputRejected(exc.reason, f"camera {cam}: {exc.detail}") from None
            images.append(rgb)
            ks.append(tf.adjust_intrinsics(k))
        frame.cache["rgb"] = images
        frame.cache["intrinsics"] = torch.from_numpy(np.stack(ks).astype(np.float32))

    @torch.inference_mode()
    def encode(self, frames: list[SyncedFrame]) -> None:
        """Encoder features of every decoded frame not encoded yet, into ``frame.cache["features"]``."""
        for f in frames:
            if "features" not in f.cache:
                images = torch.stack([conv.image_to_tensor(rgb) for rgb in f.cache["rgb"]])[None].to(self.device)
                f.cache["features"] = (self.traced or self.model).encode(images)

    @torch.inference_mode()
    def forecast(self, frames: list[SyncedFrame], cam_to_ego: np.ndarray) -> Forecast:
        """Run GEM on T frames (oldest first, each decoded and with a pose); encodes only uncached frames.

        Args:
            frames: T frames, the newest last; ``frame.pose`` = [4, 4] base -> odom.
            cam_to_ego: [N, 4, 4] camera (optical) -> base transforms, the same for every frame.
        """
        from gem_core.model import GEMInput

        t_count, n = len(frames), len(frames[0].messages)
        self.encode(frames)
        now = frames[-1]
        poses = torch.from_numpy(np.stack([f.pose for f in frames]))                       # [T, 4, 4] float64
        ego_to_current = torch.linalg.inv(poses[-1]) @ poses                                 # [T, 4, 4]
        times = np.array([(f.stamp_ns - now.stamp_ns) / NS for f in frames])                 # [T] s
        history = planar_pose_delta(poses[-1].expand(t_count, 4, 4), poses).numpy()          # [T, 3] (x, y, yaw)
        ego_state = ego_state_from_history(history, times)                                    # [5]
        h, w = self.cfg.image_size
        f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=self.device)[None]  # noqa: E731
        inp = GEMInput(
            images=torch.zeros(1, 1, 1, 1, 1, 1, device=self.device).expand(1, t_count, n, 3, h, w),
            intrinsics=torch.stack([f.cache["intrinsics"] for f in frames]).to(self.device)[None],
            cam_to_ego=f32(np.broadcast_to(cam_to_ego, (t_count, n, 4, 4))),
            ego_to_current=f32(ego_to_current.numpy()), frame_times=f32(times), ego_state=f32(ego_state),
            ego_history=f32(history))
        features = [f.cache["features"] for f in frames]
        if self.traced is not None:
            world, waypoints = self.traced.forward(inp, features)
        else:
            out = self.model(inp, features=features)
            world, waypoints = out.world, out.waypoints
        return Forecast(world=world, waypoints=waypoints, observation_ns=now.stamp_ns,
                        horizon=min(self.cfg.horizon, self.cfg.num_waypoints * self.cfg.frame_dt),
                        observation_pose=np.asarray(now.pose, dtype=np.float64))

    @torch.inference_mode()
    def occupancy(self, forecast: Forecast, times_s: list[float], min_probability: float,
                  classes: list[int] | None = None, min_alpha: float = 0.0, in_odom: bool = False
                  ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Occupied voxels at each query time: per time (centres [P, 3] m, labels [P], probability [P]).

        The centres are in the ego frame *at the observation* (t = 0; base_frame at the forecast's stamp), or
        with ``in_odom`` in the odom frame (through the odometry pose at the observation): the frame and stamp
        the published header names, for every t. With decoupled velocities the world is sliced there directly
        (``GaussianWorld.slice_at(t, frame_time=0.0)``: the grid box stays around the observed ego); a model
        with one unified velocity (or full 4D covariances) cannot tell its static world from the ego's motion,
        so its ego-frame-at-t voxels are moved by the planned ego pose at t instead.

        min_alpha: gem_core.splat.splat_sparse's approximation (0 = exact).
        """
        times = torch.tensor([times_s], dtype=torch.float32, device=self.device)
        direct = isinstance(forecast.world, GaussianWorld) and self.cfg.velocity_mode == "decoupled"
        sliced = forecast.world.slice_at(times, frame_time=0.0) if direct else forecast.world.slice_at(times)
        occ = splat_sparse(sliced, self.grid, min_probability=min_probability, classes=classes,
                           backend=self.splat_backend, min_alpha=min_alpha)
        t_index = occ.indices[:, 1].cpu().numpy()
        centres, labels, prob = occ.centres.cpu().numpy(), occ.labels.cpu().numpy(), occ.probability.cpu().numpy()
        # The voxels come ordered by time index: cut them into per-time views, no masks over all of them.
        bounds = np.searchsorted(t_index, np.arange(len(times_s) + 1))
        out = [(centres[a:b], labels[a:b], prob[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
        if not direct:
            out = [(transform_points(planar_pose_matrix(*self.plan_pose(forecast, t)), c), lab, p)
                   for t, (c, lab, p) in zip(times_s, out)]
        if in_odom:
            if forecast.observation_pose is None:
                raise ValueError("output in the odom frame needs the odometry pose of the observation")
            out = [(transform_points(forecast.observation_pose, c), lab, p) for c, lab, p in out]
        return out

    @torch.inference_mode()
    def plan_pose(self, forecast: Forecast, t: float) -> tuple[float, float, float]:
        """Planned (x, y, yaw) at time t, ego frame at the observation."""
        x, y, yaw = plan_pose_at(forecast.waypoints, t, dt=self.cfg.frame_dt)[0].tolist()
        return x, y, yaw


class GemNode(Node):
    """The live GEM node (see the module docstring). Raises ParameterError / ValueError at construction."""

    def __init__(self, **kwargs) -> None:  # kwargs: rclpy Node options (parameter_overrides, ...)
        super().__init__("gem_node", **kwargs)
        self.p: NodeParams = declare_node_params(self)
        self.cfg = model_config(self.p)
        log = self.get_logger()
        if self.p.num_threads:
            torch.set_num_threads(self.p.num_threads)
        # One compute thread owns the model and runs every torch call of the node (see _work_loop); it builds
        # the runner first, and a bad checkpoint is raised here.
        self.lock = threading.Lock()
        self._wake = threading.Condition(self.lock)
        self._jobs: list[tuple[Callable[[], Any], Future]] = []   # work handed to the compute thread
        self._work_pending = False
        self._stopping = False
        self._last_inferred_ns: int | None = None
        self.runner: ForecastRunner | None = None
        self._started = Future()
        self._worker = threading.Thread(target=self._work_loop, name="gem_compute", daemon=True)
        self._worker.start()
        self._started.result()  # re-raises the runner's ValueError / FileNotFoundError
        if self.runner.runtime_note:
            log.warning(self.runner.runtime_note)
        if self.runner.randomly_initialised:
            why = ("the shipped model models/gem_small_synth.pt is not installed" if is_shipped_config(self.p)
                   else f"the shipped model fits only preset SMALL without overrides (this node: preset "
                        f"{self.p.preset}, Q={self.cfg.num_gaussians}, image {list(self.cfg.image_size)})")
            for line in ("!" * 72, f"gem_node: no checkpoint given and {why}:",
                         "running a RANDOMLY INITIALISED GEM. Its occupancy and plan are meaningless;",
                         "pass checkpoint:=<file from gem-train>.", "!" * 72):
                log.warning(line)
        n = self.cfg.num_cameras
        self.camera_names = [str(f) for f in self.p.camera_frames]                   # TF frames (optical)
        self.camera_labels = [f.removesuffix("_optical_frame") for f in self.camera_names]  # in logs, diagnostics
        self.static_tf = StaticTransforms()
        self._warned_extrinsics = False
        self.cam_to_ego = conv.extrinsics_from_list(self.p.camera_extrinsics, n)
        self.extrinsics_source = ["parameter"] * n
        self.infos: list[tuple[np.ndarray, tuple[int, int]] | None] = [None] * n

        self.sync = CameraSynchroniser(n, self.p.sync_tolerance)
        self.poses = PoseBuffer(span_s=max(5.0, 2 * self.p.history_length))
        self.history = FrameHistory(self.p.history_length, self.cfg.frame_dt, self.cfg.num_history,
                                    self.p.history_tolerance)
        self.odom_gate = OdometryGate(OdometryLimits(self.p.odom_max_position, self.p.odom_max_speed,
                                                     self.p.odom_max_yaw_rate, self.p.odom_relocalise_after))
        self.last_synced_wall: float | None = None    # monotonic time the last synchronised frame completed
        self.forecast_ready_wall: float | None = None  # monotonic time the kept world's newest frame completed
        self.pending: list[SyncedFrame] = []      # synchronised frames waiting for odometry
        self.last_kept_ns: int | None = None
        self.newest_seen_ns: int | None = None
        self.rejected: Counter[RejectReason] = Counter()
        self.rejected_by_camera: Counter[tuple[int, RejectReason]] = Counter()
        self.last_receipt = [None] * n            # monotonic time of each camera's last message
        self.frame_ready_wall: dict[int, float] = {}  # frame stamp -> monotonic time it was complete
        self.started = time.monotonic()
        self.inferences = 0
        self.latencies: list[float] = []
        self.resets = 0
        self.forecast: Forecast | None = None
        self.last_outputs: list[str] = []         # what the last inference computed and published
        self.last_stages: dict[str, float] = {}   # seconds per stage of the last inference
        # /diagnostics levels say how things are now: counters are looked at over the last diagnostics_window
        self.reject_window = CounterWindow(self.p.diagnostics_window)
        self.output_window = CounterWindow(self.p.diagnostics_window)
        self.camera_window = CounterWindow(self.p.diagnostics_window)
        self.checkpoint_sha256 = _file_sha256(self.p.checkpoint)
        self.model_card = _model_card(self.p.checkpoint)

        inputs = MutuallyExclusiveCallbackGroup()
        services = MutuallyExclusiveCallbackGroup()
        timers = MutuallyExclusiveCallbackGroup()
        raw = self.p.image_transport == "raw"
        for cam, topic in enumerate(self.p.camera_topics):
            self.create_subscription(Image if raw else CompressedImage, topic,
                                     lambda msg, cam=cam: self._on_image(cam, msg), qos_profile_sensor_data,
                                     callback_group=inputs)
        for cam, topic in enumerate(self.p.camera_info_topics):
            self.create_subscription(CameraInfo, topic, lambda msg, cam=cam: self._on_camera_info(cam, msg),
                                     qos_profile_sensor_data, callback_group=inputs)
        self.create_subscription(Odometry, self.p.odom_topic, self._on_odom, qos_profile_sensor_data,
                                 callback_group=inputs)
        if _HAVE_TF2_MSGS:
            from tf2_msgs.msg import TFMessage
            latched = QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                                 reliability=ReliabilityPolicy.RELIABLE)
            self.create_subscription(TFMessage, "/tf_static", self._on_tf_static, latched, callback_group=inputs)
        else:
            log.info("tf2_msgs is not installed: camera extrinsics come from parameter 'camera_extrinsics'")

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
        log.info(f"gem_node ready: preset {self.p.preset} (Q={self.cfg.num_gaussians}, image {self.cfg.image_size}), "
                 f"device {self.p.device} (encoder {str(self.runner.encoder_dtype).removeprefix('torch.')}, "
                 f"{self.runner.runtime}), "
                 f"trigger {self.p.inference_trigger}, horizons {list(self.p.horizons)} s")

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

    # --- bookkeeping ---------------------------------------------------------------------------------
    def _reject(self, exc: InputRejected, camera: int | None = None) -> None:
        """Count and log (throttled) one rejected input. Call with ``self.lock`` held."""
        self.rejected[exc.reason] += 1
        where = "odometry" if camera is None else self.camera_labels[camera]
        if camera is not None:
            self.rejected_by_camera[(camera, exc.reason)] += 1
        self.get_logger().warning(f"rejected input from {where}: {exc} (total {exc.reason.value}: "
                                  f"{self.rejected[exc.reason]})", throttle_duration_sec=2.0)

    def _check_time(self, stamp_ns: int) -> None:
        """Detect time jumping backwards (bag loop): reset the pipeline. Call with the lock held."""
        if self.newest_seen_ns is not None and stamp_ns < self.newest_seen_ns - self.p.time_jump_threshold * NS:
            self.rejected[RejectReason.TIME_JUMP_BACK] += 1
            self.resets += 1
            self.get_logger().warning(
                f"time jumped back from {self.newest_seen_ns / NS:.3f} s to {stamp_ns / NS:.3f} s: history reset")
            self._reset_pipeline()
            self.newest_seen_ns = stamp_ns
        elif self.newest_seen_ns is None or stamp_ns > self.newest_seen_ns:
            self.newest_seen_ns = stamp_ns

    def _reset_pipeline(self) -> None:
        """Forget every frame, pose and queued message (a time jump, a relocalisation). Lock held."""
        self.sync.reset()
        self.poses.reset()
        self.odom_gate.reset()
        self.history.reset()
        self.pending.clear()
        self.frame_ready_wall.clear()
        self.last_kept_ns = None
        self._last_inferred_ns = None

    # --- input callbacks -----------------------------------------------------------------------------
    def _on_camera_info(self, cam: int, msg: CameraInfo) -> None:
        try:
            info = conv.camera_info_to_k(msg)
        except InputRejected as exc:
            with self.lock:
                self._reject(exc, cam)
            return
        self.infos[cam] = info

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
    # the frames they keep need no lock between taking them from ``pending`` and adding them to the history.
    def _on_image(self, cam: int, msg) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        with self.lock:
            self.last_receipt[cam] = time.monotonic()
            self._check_time(stamp_ns)
            try:
                frame = self.sync.add(cam, stamp_ns, msg)
            except InputRejected as exc:
                self._reject(exc, cam)
                return
            if frame is None:
                return
            self.last_synced_wall = time.monotonic()
            self.frame_ready_wall[frame.stamp_ns] = self.last_synced_wall
            self.pending.append(frame)
            posed = self._resolve_pending()
        for f in posed:
            self._keep(f)

    def _on_odom(self, msg: Odometry) -> None:
        stamp_ns = conv.stamp_to_ns(msg.header.stamp)
        with self.lock:
            try:
                pose = conv.odometry_to_pose(msg)
            except InputRejected as exc:
                self._reject(exc)
                return
            self._check_time(stamp_ns)
            try:  # physically implausible jumps are dropped; one that persists resets the history
                relocalised = self.odom_gate.check(stamp_ns, pose)
            except InputRejected as exc:
                self._reject(exc)
                return
            if relocalised:
                self.resets += 1
                self.get_logger().warning(
                    f"odometry jumped and stayed there for odom_relocalise_after = {self.p.odom_relocalise_after} s "
                    f"(relocalisation {self.odom_gate.relocalisations}): history reset, the new poses are used")
                self._reset_pipeline()
            try:
                self.poses.add(stamp_ns, pose)
            except InputRejected as exc:
                self._reject(exc)
                return
            self.odom_gate.accept(stamp_ns, pose)
            posed = self._resolve_pending()
        for f in posed:
            self._keep(f)

    def _resolve_pending(self) -> list[SyncedFrame]:
        """Give waiting frames their nearest odometry pose once it is decided; returns them, oldest first, for
        :meth:`_keep`. Lock held."""
        posed: list[SyncedFrame] = []
        newest = self.poses.newest_ns
        while self.pending:
            frame = self.pending[0]
            decided = newest is not None and newest >= frame.stamp_ns
            if not decided and len(self.pending) <= 3:
                break
            self.pending.pop(0)
            pose = self.poses.nearest(frame.stamp_ns, self.p.odom_tolerance)
            if pose is None:
                self._reject(InputRejected(RejectReason.NO_ODOMETRY,
                                           f"no odometry within {self.p.odom_tolerance} s of frame "
                                           f"{frame.stamp_ns / NS:.3f} s"))
                continue
            frame.pose = pose
            posed.append(frame)
        return posed

    def _keep(self, frame: SyncedFrame) -> None:
        """Store a posed frame in the history; trigger inference on keyframes. Input callbacks only, lock NOT
        held: a keyframe's JPEGs are decoded outside the lock (tens of ms that must not hold up the inference
        worker or a query)."""
        keyframes = self.p.inference_trigger == "keyframe"
        if keyframes:
            spacing_ns = NS / self.p.keyframe_rate - self.p.sync_tolerance * NS
            with self.lock:
                if self.last_kept_ns is not None and frame.stamp_ns - self.last_kept_ns < spacing_ns:
                    self.frame_ready_wall.pop(frame.stamp_ns, None)
                    return
            try:  # keyframes are decoded at once (2 Hz), so bad images are counted even during warm-up
                self.runner.decode(frame, self.infos, self.p.image_transport == "raw")
            except InputRejected as exc:
                with self.lock:
                    self._reject(exc, self._camera_of(exc))
                    self.frame_ready_wall.pop(frame.stamp_ns, None)
                return
        with self.lock:
            try:
                self.history.add(frame)
            except InputRejected as exc:
                self._reject(exc)
                return
            self.last_kept_ns = frame.stamp_ns
            if keyframes:
                self._trigger_locked()

    # --- inference -----------------------------------------------------------------------------------
    def _trigger(self) -> None:
        with self.lock:
            self._trigger_locked()

    def _trigger_locked(self) -> None:
        if self._work_pending:
            self.rejected[RejectReason.INFERENCE_BUSY] += 1
        self._work_pending = True
        self._wake.notify()

    # The compute thread. libgomp (torch's OpenMP) gives every thread that starts a parallel region its own
    # team of worker threads, and once a process has more such threads than CPUs it stops spinning between
    # regions (each op then waits to wake its team: measured 1.5-2x slower encoder, refiner and splat on the
    # 2-core CI machine). So one thread runs all of the node's torch work, with the full team: it builds the
    # runner, infers, and answers the query service's slices (handed over with _submit); input callbacks only
    # decode with OpenCV / numpy.
    def _work_loop(self) -> None:
        try:
            self.runner = ForecastRunner(self.cfg, self.p.checkpoint, self.p.device, self.p.splat_backend,
                                         output_grid(self.p), self.p.encoder_precision, self.p.network_runtime)
            self.runner.warm_up()
        except BaseException as exc:  # handed to __init__, which raises it
            self._started.set_exception(exc)
            return
        self._started.set_result(None)
        while True:
            with self.lock:
                while not self._work_pending and not self._jobs and not self._stopping:
                    self._wake.wait(timeout=0.5)
                if self._stopping:
                    jobs, self._jobs = self._jobs, []
                    break
                try:
                    work = self._take_work() if self._work_pending and not self._jobs else None
                except Exception as exc:  # a bug here must not end the compute thread
                    work = None
                    self.rejected[RejectReason.INFERENCE_FAILED] += 1
                    self.get_logger().error(f"inference failed: {type(exc).__name__}: {exc}", throttle_duration_sec=2.0)
            self._run_jobs()
            if work is None:
                continue
            frames, early, context = work
            try:
                if early is not None:  # too little history yet: encode the newest keyframe now, not all later
                    self.runner.encode([early])
                else:
                    self._infer_and_publish(frames, *context)
            except InputRejected as exc:
                with self.lock:
                    self._reject(exc, self._camera_of(exc))
                    self._drop_frames(frames)
            except Exception as exc:  # the node must keep running; the failure is counted and logged
                if not self.context.ok():  # Ctrl-C mid-inference: rclpy shut down under a publish; just stop
                    with self.lock:
                        jobs, self._jobs = self._jobs, []
                    break
                with self.lock:
                    self.rejected[RejectReason.INFERENCE_FAILED] += 1
                self.get_logger().error(f"inference failed: {type(exc).__name__}: {exc}", throttle_duration_sec=2.0)
        for _, future in jobs:
            future.set_exception(RuntimeError("gem_node is shutting down"))

    def _take_work(self) -> tuple[list[SyncedFrame], SyncedFrame | None, tuple] | None:
        """What the compute thread does next for a trigger (lock held): (frames, None, (cam_to_ego, infos,
        ready)) to infer, ([newest], newest, ()) to encode the newest keyframe ahead while the history is too
        short, or None (nothing new)."""
        self._work_pending = False
        frames = self.history.select()
        if frames is None:
            newest = self.history.newest
            return None if newest is None or "rgb" not in newest.cache or "features" in newest.cache else \
                ([newest], newest, ())
        if frames[-1].stamp_ns == self._last_inferred_ns:
            return None
        self._last_inferred_ns = frames[-1].stamp_ns
        ready = self.frame_ready_wall.get(frames[-1].stamp_ns, time.monotonic())
        return frames, None, (self.cam_to_ego.copy(), list(self.infos), ready)

    def _submit(self, fn: Callable[[], Any]) -> Future:
        """Run ``fn`` on the compute thread, before its next inference step; returns its Future."""
        future: Future = Future()
        with self.lock:
            if self._stopping:
                future.set_exception(RuntimeError("gem_node is shutting down"))
                return future
            self._jobs.append((fn, future))
            self._wake.notify()
        return future

    def _run_jobs(self) -> None:
        """Run the submitted jobs (compute thread only). Called between inference steps, so that a query waits
        for at most one step (an encode, the refiner or one horizon's splat), not a whole inference."""
        with self.lock:
            jobs, self._jobs = self._jobs, []
        for fn, future in jobs:
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn())
                except BaseException as exc:
                    future.set_exception(exc)

    def _camera_of(self, exc: InputRejected) -> int | None:
        if exc.detail.startswith("camera "):
            return int(exc.detail.split()[1].rstrip(":"))
        return None

    def _drop_frames(self, frames: list[SyncedFrame]) -> None:
        """Remove frames that failed to decode from the history. Lock held."""
        bad = [f for f in frames if "rgb" not in f.cache]
        for f in bad[:1]:  # the first undecodable one (decoding stops there)
            if f in self.history.frames:
                self.history.frames.remove(f)

    def _infer_and_publish(self, frames: list[SyncedFrame], cam_to_ego: np.ndarray,
                           infos: list, ready_wall: float) -> None:
        fallback = [c for c, src in zip(self.camera_labels, self.extrinsics_source) if src == "parameter"]
        if fallback and not self._warned_extrinsics:  # once: a /tf_static that never arrived is no silent fallback
            self._warned_extrinsics = True
            self.get_logger().warning(
                f"no /tf_static transform {self.p.base_frame} -> camera frame for {', '.join(fallback)} (looked for "
                f"{', '.join(self.camera_names[self.camera_labels.index(c)] for c in fallback)}): using parameter "
                f"camera_extrinsics (a bag played without transient-local /tf_static, or no tf2_msgs?)")
        raw = self.p.image_transport == "raw"
        stages: dict[str, float] = {}
        t0 = time.monotonic()
        for f in frames:
            self.runner.decode(f, infos, raw)
        stages["decode"] = time.monotonic() - t0
        # The work is done in steps (encode, refine, one splat per horizon); between steps the compute thread
        # answers pending query-service calls first, so that a query waits for at most one step, not a whole
        # inference.
        self._run_jobs()
        stages["encode"] = 0.0
        for f in frames:  # normally only the newest is new; after a start or a reset, one step per frame
            if "features" not in f.cache:
                t0 = time.monotonic()
                self.runner.encode([f])
                stages["encode"] += time.monotonic() - t0
                self._run_jobs()
        self._run_jobs()
        t0 = time.monotonic()
        forecast = self.runner.forecast(frames, cam_to_ego)
        stages["refine"] = time.monotonic() - t0
        with self.lock:
            self.forecast = forecast
            self.forecast_ready_wall = ready_wall
        header = Header(frame_id=self.p.base_frame, stamp=conv.ns_to_stamp(forecast.observation_ns))
        cloud_header = Header(frame_id=self.p.output_frame, stamp=header.stamp)
        in_odom = self.p.output_frame != self.p.base_frame
        wanted = [(h, pub) for h, pub in zip(self.p.horizons, self.cloud_pubs) if self._wanted(pub)]
        stages["splat"] = stages["publish"] = 0.0
        for h, pub in wanted:  # each cloud goes out as soon as it is ready
            self._run_jobs()
            t0 = time.monotonic()
            (centres, labels, prob), = self.runner.occupancy(forecast, [h], self.p.min_probability,
                                                             min_alpha=self.p.splat_min_alpha, in_odom=in_odom)
            t1 = time.monotonic()
            # Published here, not handed to another thread: the splat keeps both cores busy, so a second thread
            # only slows it (measured: splat +12 %, publish 2x, end to end no better).
            pub.publish(conv.occupancy_cloud(cloud_header, centres, labels, prob))
            stages["splat"] += t1 - t0
            stages["publish"] += time.monotonic() - t1
        latency = time.monotonic() - ready_wall
        plan_times = [k * self.cfg.frame_dt for k in range(self.cfg.num_waypoints + 1)]
        poses = np.array([self.runner.plan_pose(forecast, t) for t in plan_times])
        self.plan_pub.publish(conv.plan_path(header, poses))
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
            _release_free_memory()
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
        runner, min_alpha, frame = self.runner, self.p.splat_min_alpha, self.p.output_frame
        in_odom = frame != self.p.base_frame
        job = self._submit(lambda: (runner.occupancy(forecast, [t], min_p, classes or None, min_alpha=min_alpha,
                                                     in_odom=in_odom)[0],
                                    runner.plan_pose(forecast, t)))
        try:
            (centres, labels, prob), pose = job.result(timeout=self.p.query_timeout)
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
            out_of_sync = self.sync.out_of_sync()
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

    def _freshness_status(self) -> DiagnosticStatus:
        """ERROR while the world is older than max_world_age (queries are refused), WARN when the last
        inference's outputs came later than max_output_latency after its frame, else OK."""
        age = self.world_age()
        with self.lock:
            lat = self.latencies[-1] if self.latencies else None
        level, message = DiagnosticStatus.OK, "fresh"
        if age is None:
            message = "no world yet"
        elif age > self.p.max_world_age:
            level, message = DiagnosticStatus.ERROR, self._stale_world()
        elif lat is not None and lat > self.p.max_output_latency:
            level, message = DiagnosticStatus.WARN, (f"output latency {lat * 1e3:.0f} ms > max_output_latency "
                                                     f"{self.p.max_output_latency * 1e3:.0f} ms")
        values = {"world_age_s": "" if age is None else f"{age:.3f}", "max_world_age_s": f"{self.p.max_world_age:g}",
                  "last_latency_ms": "" if lat is None else f"{lat * 1e3:.1f}",
                  "max_output_latency_ms": f"{self.p.max_output_latency * 1e3:.0f}"}
        return DiagnosticStatus(level=level, name="gem_node: output freshness", message=message,
                                hardware_id="gem_node", values=[KeyValue(key=k, value=v) for k, v in values.items()])

    # --- diagnostics -----------------------------------------------------------------------------------
    def stale_cameras(self) -> list[str]:
        """Cameras without a message for ``camera_timeout`` seconds (wall clock)."""
        now = time.monotonic()
        out = []
        for cam, last in enumerate(self.last_receipt):
            ref = self.started if last is None else last
            if now - ref > self.p.camera_timeout:
                out.append(self.camera_labels[cam])
        return out

    def _publish_diagnostics(self) -> None:
        with self.lock:
            stale = self.stale_cameras()
            rejected = dict(self.rejected)
            by_camera = dict(self.rejected_by_camera)
            # the synchroniser's drops, per camera (messages never used in a frame) and which cameras are off
            for cam, count in self.sync.unsynchronised.items():
                by_camera[(cam, RejectReason.UNSYNCHRONISED)] = count
            rejected[RejectReason.UNSYNCHRONISED] = sum(self.sync.unsynchronised.values())
            out_of_sync = self.sync.out_of_sync()
            offsets = list(self.sync.offset_ns)
            since_sync = time.monotonic() - (self.last_synced_wall or self.started)
            lat = list(self.latencies)
            values = {
                "inferences": str(self.inferences),
                "history_frames": str(len(self.history)),
                "history_resets": str(self.resets),
                "world_observation_stamp": "" if self.forecast is None else f"{self.forecast.observation_ns / NS:.9f}",
                "last_latency_ms": f"{lat[-1] * 1e3:.1f}" if lat else "",
                "mean_latency_ms": f"{sum(lat) / len(lat) * 1e3:.1f}" if lat else "",
                "stale_cameras": ",".join(stale),
                "last_outputs": ",".join(self.last_outputs),
                "last_stage_ms": ",".join(f"{k}={v * 1e3:.0f}" for k, v in self.last_stages.items()),
                "encoder_dtype": str(self.runner.encoder_dtype).removeprefix("torch."),
                "network_runtime": self.runner.runtime,
                "python_switch_interval_s": f"{sys.getswitchinterval():g}",
                "extrinsics": ",".join(f"{c}:{s}" for c, s in zip(self.camera_labels, self.extrinsics_source)),
                "odom_relocalisations": str(self.odom_gate.relocalisations),
                "seconds_since_synchronised_frame": f"{since_sync:.1f}",
            }
            values["checkpoint"] = self.p.checkpoint
            values["checkpoint_sha256"] = self.checkpoint_sha256
            values["model_card"] = self.model_card
            inferences, has_forecast = self.inferences, self.forecast is not None
        for reason in RejectReason:
            values[f"rejected.{reason.value}"] = str(rejected.get(reason, 0))
        now = time.monotonic()
        recent = self.reject_window.update(now, {r.value: c for r, c in rejected.items()})
        level, message = pipeline_level(stale, len(self.camera_names), recent, has_forecast, self.p.diagnostics_window)
        if not stale and since_sync > self.p.camera_timeout and all(t is not None for t in self.last_receipt):
            # every camera sends, yet no frame forms: their stamps disagree (named when one camera is off)
            level, message = max(level, 1), (
                f"no synchronised frame for {since_sync:.1f} s: " + (", ".join(
                    f"{self.camera_labels[c]} stamps {off / 1e6:+.0f} ms off the others" for c, off in out_of_sync.items())
                    or "the camera stamps do not agree") + f" (sync_tolerance {self.p.sync_tolerance * 1e3:.0f} ms)")
        produced = self.output_window.update(now, {"forecasts": inferences}).get("forecasts", 0)
        window = min(self.p.diagnostics_window, max(now - self.started, 1e-3))
        expected = self.p.keyframe_rate if self.p.inference_trigger == "keyframe" else self.p.inference_rate
        rate, rate_message, hz = rate_level(produced, window, expected, len(stale) < len(self.camera_names))
        statuses = [DiagnosticStatus(level=bytes([level]), name="gem_node: pipeline", message=message,
                                     hardware_id="gem_node",
                                     values=[KeyValue(key=k, value=v) for k, v in values.items()]),
                    DiagnosticStatus(level=bytes([rate]), name="gem_node: output rate", message=rate_message,
                                     hardware_id="gem_node",
                                     values=[KeyValue(key="forecast_hz", value=f"{hz:.2f}"),
                                             KeyValue(key="expected_hz", value=f"{expected:g}"),
                                             KeyValue(key="window_s", value=f"{window:g}")])]
        recent_by_camera = self.camera_window.update(now, {f"{ci}:{r.value}": c for (ci, r), c in by_camera.items()})
        for cam, name in enumerate(self.camera_labels):
            cam_counts = {r.value: c for (ci, r), c in by_camera.items() if ci == cam and c}   # since start
            cam_recent = [k for k in recent_by_camera if k.startswith(f"{cam}:")]
            is_stale = name in stale
            off = out_of_sync.get(cam)
            message = ("stale: no messages" if is_stale else
                       f"out of sync: stamps {off / 1e6:+.0f} ms from the others (sync_tolerance "
                       f"{self.p.sync_tolerance * 1e3:.0f} ms)" if off is not None else
                       f"inputs rejected in the last {self.p.diagnostics_window:g} s" if cam_recent else "ok")
            statuses.append(DiagnosticStatus(
                level=DiagnosticStatus.STALE if is_stale else (DiagnosticStatus.WARN if (cam_recent or off is not None)
                                                               else DiagnosticStatus.OK),
                name=f"gem_node: camera {name}", hardware_id=name, message=message,
                values=[KeyValue(key=f"rejected.{k}", value=str(v)) for k, v in cam_counts.items()]
                + [KeyValue(key="stale", value=str(is_stale).lower()),
                   KeyValue(key="sync_offset_ms", value="" if offsets[cam] is None else f"{offsets[cam] / 1e6:+.1f}")]))
        statuses.append(self._freshness_status())
        self.diag_pub.publish(DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()), status=statuses))

    # --- shutdown --------------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the compute thread (waits for a running inference to finish; pending queries fail)."""
        with self.lock:
            self._stopping = True
            self._wake.notify_all()
        self._worker.join(timeout=10.0)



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
