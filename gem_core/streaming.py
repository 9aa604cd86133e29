"""The one streaming engine: synchronised frames with poses in, forecasts (occupancy at any t, the plan) out.

gem_node (:mod:`gem_ros.node`), gem-bag-infer (:mod:`bags.infer`), and through the node the demo and
``bench/node.py``, all drive GEM through :class:`StreamingEngine`, so the same frames give the same forecast
live and offline. Per frame it decodes the camera images once (:func:`gem_core.data.images`' decoder, the
dataset reader's) and encodes them once (the features stay in ``frame.cache``, a
:class:`gem_core.ingest.sync.FrameCache`); per forecast it builds GEM's input from the T frames as training
does (:func:`gem_core.data.dataset.ego_state_from_history` for the ego state) and runs the refiner + heads
on the cached features, eager or as TorchScript graphs (:class:`gem_core.runtime.TracedStreamer`). A
LiDAR-initialised model (``ModelConfig.anchor_init == "lidar"``) takes one cloud per forecast ([P, 3] metres,
ego frame at the observation; :mod:`gem_core.ingest.lidar` says which) into ``GEMInput.lidar_points`` and
runs eager: the traced refine graph has no cloud input.

Frames and times (DESIGN.md "Conventions"): the forecast's t = 0 is the newest frame's stamp (the
observation); the world and the plan are in the ego frame at the observation. :meth:`StreamingEngine.occupancy`
gives occupied voxels in the ego frame at the observation (what the node's clouds and gem-bag-infer's
clouds are stamped with), in the odom frame, or in the ego frame at each t (where Occ3D's ground truth
lives, for scoring). :func:`plan_poses` gives the plan as K + 1 poses (x, y, yaw) at t = 0, dt, ..., K·dt.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from gem_core.backbone import encoder_inference_dtype
from gem_core.checkpoint import load_model
from gem_core.config import GridConfig, ModelConfig
from gem_core.classes import FREE
from gem_core.data.dataset import ego_state_from_history
from gem_core.data.images import ImageConfig, ResizeCrop
from gem_core.gaussians import FullGaussianWorld, GaussianWorld
from gem_core.geometry import planar_pose_delta
from gem_core.heads import plan_pose_at
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.sync import NS, SyncedFrame
from gem_core.ingest.tf_tree import planar_pose_matrix, transform_points
from gem_core.model import GEM, GEMInput
from gem_core.ort_encoder import OnnxEncoder, choose_encoder_runtime
from gem_core.runtime import TracedStreamer
from gem_core.splat import splat_sparse

RUNTIMES = ("eager", "torchscript")

ImageDecoder = Callable[[Any, tuple[int, int], ImageConfig], tuple[np.ndarray, ResizeCrop]]
"""(image message, source (h, w), network image config) -> (RGB [H, W, 3] uint8, the transform applied): the
caller's message -> pixels step around :mod:`gem_core.data.images` (``gem_ros.conversions.decode_*_image``,
``bags.messages.network_image``). Raises InputRejected."""


class SourceCamera(NamedTuple):
    """A camera's calibration as its CameraInfo gives it.

    Attributes:
        k: [3, 3] float64 camera matrix of the source image, pixels.
        size: (h, w) pixels of the source image.
    """

    k: np.ndarray
    size: tuple[int, int]


class OccupancyFrame(enum.Enum):
    """The frame occupied voxels are expressed in."""

    OBSERVATION = "observation"   # the ego frame at the observation (t = 0), for every t: the published clouds
    ODOM = "odom"                 # the odom frame, through the odometry pose at the observation
    EGO_AT_TIME = "ego_at_time"   # the ego frame at each query time t (Occ3D's future labels; scoring)


class OccupiedVoxels(NamedTuple):
    """Occupied voxels at one query time.

    Attributes:
        centres: [P, 3] float32 voxel centres, metres, in the requested :class:`OccupancyFrame`.
        labels: [P] int64 Occ3D class indices (0..16).
        probability: [P] float32 occupancy in [min_probability, 1].
    """

    centres: np.ndarray
    labels: np.ndarray
    probability: np.ndarray


@dataclass(frozen=True)
class Forecast:
    """One inference result (immutable once made; the node keeps the newest until the next).

    Attributes:
        world: the Gaussian world, batch size 1, on the engine's device (ego frame at the observation).
        waypoints: [1, K, 2] planned positions, metres, ego frame at the observation, waypoint k at (k + 1)·dt.
        observation_ns: stamp of the newest frame it was inferred from (t = 0), ns.
        horizon: s, the largest valid query time.
        observation_pose: [4, 4] float64 base -> odom pose at the observation (odometry), or None.
        frame_stamps_ns: the stamps of the T frames it was inferred from, oldest first.
        lidar_points: points of the LiDAR cloud handed to the model (0: none, the learned anchors).
        lidar_anchors: anchors started at LiDAR points (the cloud's in-grid points, at most Q; 0: none).
    """

    world: GaussianWorld | FullGaussianWorld
    waypoints: torch.Tensor
    observation_ns: int
    horizon: float
    observation_pose: np.ndarray | None = None
    frame_stamps_ns: tuple[int, ...] = ()
    lidar_points: int = 0
    lidar_anchors: int = 0


def plan_poses(waypoints: torch.Tensor, frame_dt: float) -> np.ndarray:
    """The plan as poses at t = 0, dt, ..., K·dt: what gem_node's ``~/plan`` and gem-bag-infer's ``/gem/plan``
    carry (all stamped at the observation, in the ego frame at the observation).

    Args:
        waypoints: [1, K, 2] metres (the planning head's output), waypoint k at (k + 1)·dt.
        frame_dt: s between waypoints.

    Returns:
        [K + 1, 3] float64 (x m, y m, yaw rad); pose 0 is the origin, yaw the direction of the path segment
        that starts there (:func:`gem_core.heads.plan_pose_at`).
    """
    if waypoints.dim() != 3 or waypoints.shape[0] != 1 or waypoints.shape[-1] != 2:
        raise ValueError(f"plan_poses: waypoints must be [1, K, 2], got {list(waypoints.shape)}")
    k = waypoints.shape[1]
    with torch.inference_mode():
        return np.array([plan_pose_at(waypoints, i * frame_dt, dt=frame_dt)[0].tolist() for i in range(k + 1)],
                        dtype=np.float64)


def images_to_tensor(rgb: Sequence[np.ndarray]) -> torch.Tensor:
    """N RGB uint8 [H, W, 3] images -> float32 [N, 3, H, W] in [0, 1] (what GEM's encoder takes)."""
    return torch.stack([torch.from_numpy(np.ascontiguousarray(im)).permute(2, 0, 1) for im in rgb]).float().div_(255.0)


class StreamingEngine:
    """GEM behind a streaming interface (see the module docstring).

    Args:
        model: the model, on its device; put in eval mode here. Its encoder precision is set beforehand
            (:meth:`load` does it).
        grid: the grid of :meth:`occupancy` (default: the model's).
        splat_backend: gem_core splat backend ("auto", "cpp", "torch").
        runtime: "eager", or "torchscript" (traced at construction and checked against eager; if tracing
            or the check fails, or the model is LiDAR-initialised (its cloud is no input of the traced graph),
            eager is used and ``runtime_note`` says why).
        encoder_runtime: "torch" (the model's encoder, run as ``runtime`` says), "onnxruntime"
            (:class:`gem_core.ort_encoder.OnnxEncoder`, float32 CPU, checked against PyTorch at construction)
            or "auto" (:func:`gem_core.ort_encoder.choose_encoder_runtime`: ONNX Runtime on CPUs without AMX).
            ``encoder_runtime`` / ``encoder_note`` say what runs and why; an ONNX encoder that fails its
            export or check falls back to PyTorch, and the note says so.

    Raises:
        ValueError: an unknown runtime, or an encoder runtime that cannot run here (see choose_encoder_runtime).
    """

    def __init__(self, model: GEM, grid: GridConfig | None = None, splat_backend: str = "auto",
                 runtime: str = "eager", encoder_runtime: str = "torch") -> None:
        if runtime not in RUNTIMES:
            raise ValueError(f"unknown network runtime {runtime!r}: 'torchscript' or 'eager'")
        self.model = model.eval()
        self.cfg: ModelConfig = model.cfg
        self.device = next(model.parameters()).device
        self.encoder_dtype: torch.dtype = model.encoder.inference_dtype
        self.image_cfg = ImageConfig(image_size=self.cfg.image_size)
        self.grid = grid or self.cfg.grid
        self.splat_backend = splat_backend
        self.randomly_initialised = False
        self.onnx_encoder: OnnxEncoder | None = None
        self.encoder_runtime, self.encoder_note = choose_encoder_runtime(encoder_runtime, self.device,
                                                                         self.encoder_dtype)
        if self.encoder_runtime == "onnxruntime":
            try:
                self.onnx_encoder = OnnxEncoder(self.model.encoder, self.cfg.num_cameras, self.cfg.image_size)
            except (RuntimeError, ValueError, ImportError) as exc:  # export / session errors, or ONNX != torch
                self.encoder_runtime = "torch"
                self.encoder_note = f"ONNX Runtime encoder unavailable ({type(exc).__name__}: {exc}); running torch"
        self.traced: TracedStreamer | None = None
        self.runtime, self.runtime_note = "eager", ""
        if runtime == "torchscript" and self.cfg.anchor_init != "random":
            self.runtime_note = (f"TorchScript not used: the model starts its anchors at points (anchor_init "
                                 f"{self.cfg.anchor_init!r}), which the traced refine graph does not; running eager")
        elif runtime == "torchscript":
            try:
                # the encoder is traced only when it runs in torch (not on ONNX Runtime)
                self.traced = TracedStreamer(self.model, trace_encoder=self.onnx_encoder is None)
                self.runtime = "torchscript"
            except (RuntimeError, ValueError) as exc:  # the tracer's errors, or traced != eager
                self.runtime_note = f"TorchScript unavailable ({type(exc).__name__}: {exc}); running eager"

    @property
    def uses_lidar(self) -> bool:
        """Whether the model starts its anchors at a LiDAR cloud (``anchor_init == "lidar"``)."""
        return self.cfg.anchor_init == "lidar"

    @classmethod
    def load(cls, cfg: ModelConfig, checkpoint: str, device: str, encoder_precision: str = "float32",
             grid: GridConfig | None = None, splat_backend: str = "auto", runtime: str = "eager",
             encoder_runtime: str = "torch") -> StreamingEngine:
        """The engine of a gem-train checkpoint, or of a randomly initialised GEM (seed 0) for ``checkpoint=""``.

        Args:
            cfg: the model configuration the checkpoint must match.
            checkpoint: path, or "" (``randomly_initialised`` is then True).
            device: torch device string.
            encoder_precision: "float32", "bfloat16" or "auto" (gem_core.backbone.encoder_inference_dtype).
            grid, splat_backend, runtime, encoder_runtime: as for the constructor.

        Raises:
            ValueError / FileNotFoundError: the checkpoint does not exist or does not match ``cfg``, or the
                encoder precision is unknown or unsupported here.
        """
        dev = torch.device(device)
        if checkpoint:
            model, _ = load_model(checkpoint, expected_cfg=cfg, device=dev)
        else:
            torch.manual_seed(0)
            model = GEM(cfg).to(dev)
        model.encoder.set_inference_dtype(encoder_inference_dtype(encoder_precision, dev))
        engine = cls(model, grid, splat_backend, runtime, encoder_runtime)
        engine.randomly_initialised = not checkpoint
        return engine

    @torch.inference_mode()
    def warm_up(self) -> None:
        """Splat a one-Gaussian world once (builds the C++ splat kernel now rather than on the first keyframe)."""
        one = lambda *shape: torch.ones(1, 1, *shape, device=self.device)  # noqa: E731
        world = GaussianWorld(means=one(3) * 0.2, t_anchor=one(), vel_ego=one(3) * 0, vel_dyn=one(3) * 0,
                              alpha=one() * 0.5, scales=one(3), quats=torch.tensor([[[1.0, 0, 0, 0]]], device=self.device),
                              sigma_t=one(), opacity=one() * 0.5, logits=one(18))
        splat_sparse(world.slice_at(0.0), self.grid, backend=self.splat_backend)

    # --- per frame -------------------------------------------------------------------------------------
    def decode(self, frame: SyncedFrame, cameras: Sequence[SourceCamera | None], decode_image: ImageDecoder) -> None:
        """Decode and resize the frame's images into ``frame.cache`` (``rgb``, ``intrinsics``), once. OpenCV and
        numpy only, no torch op: safe on any thread.

        Args:
            frame: N image messages, in camera order.
            cameras: per camera its calibration (None: no CameraInfo yet).
            decode_image: message -> network-size RGB (see :data:`ImageDecoder`).

        Raises:
            InputRejected: NO_CAMERA_INFO or the decoder's reasons, ``camera`` set.
        """
        if frame.cache.decoded:
            return
        images, ks = [], []
        for cam, msg in enumerate(frame.messages):
            info = cameras[cam]
            if info is None:
                raise InputRejected(RejectReason.NO_CAMERA_INFO, "no CameraInfo received yet", cam)
            try:
                rgb, tf = decode_image(msg, info.size, self.image_cfg)
            except InputRejected as exc:
                raise exc.for_camera(cam) from None
            images.append(rgb)
            ks.append(tf.adjust_intrinsics(info.k))
        frame.cache.intrinsics = np.stack(ks).astype(np.float32)
        frame.cache.rgb = images

    @torch.inference_mode()
    def encode(self, frames: Sequence[SyncedFrame]) -> None:
        """Encoder features of every decoded frame not encoded yet, into ``frame.cache.features``."""
        for f in frames:
            if not f.cache.encoded:
                if not f.cache.decoded:
                    raise ValueError(f"frame {f.stamp_ns / NS:.3f} s is not decoded: call decode() first")
                images = images_to_tensor(f.cache.rgb)[None].to(self.device)            # [1, N, 3, H, W]
                f.cache.features = (self.onnx_encoder or self.traced or self.model).encode(images)

    # --- per forecast ----------------------------------------------------------------------------------
    def model_input(self, frames: Sequence[SyncedFrame], cam_to_ego: np.ndarray,
                    lidar_points: np.ndarray | None = None) -> GEMInput:
        """GEM's input (B = 1, images left out: the features are cached) from T decoded frames with poses, as
        training builds it (gem_core.data.dataset).

        Args:
            frames: T frames, the newest last; ``frame.pose`` = [4, 4] float64 base -> odom.
            cam_to_ego: [N, 4, 4] camera (optical) -> base transforms, the same for every frame.
            lidar_points: [P, 3] metres, ego frame at the observation (the newest frame): the cloud a
                LiDAR-initialised model starts its anchors at; None = its learned anchors.

        Returns:
            GEMInput with intrinsics [1, T, N, 3, 3], cam_to_ego [1, T, N, 4, 4], ego_to_current [1, T, 4, 4]
            (frame -> newest ego), frame_times [1, T] s (<= 0), ego_history [1, T, 3] (x, y, yaw in the newest
            ego frame), ego_state [1, 5] (vx, vy, ax, ay, yaw rate), lidar_points None or one [P, 3] cloud;
            float32 on the engine's device.

        Raises:
            ValueError: frames not decoded or posed, cam_to_ego of the wrong shape, or a cloud that is not
                [P, 3] finite metres or is given to a camera-only model (which would ignore it).
        """
        t_count, n = len(frames), len(frames[0].messages)
        if any(f.pose is None for f in frames) or any(not f.cache.decoded for f in frames):
            raise ValueError("model_input needs every frame decoded and with its odometry pose")
        cam_to_ego = np.asarray(cam_to_ego, dtype=np.float64)
        if cam_to_ego.shape != (n, 4, 4):
            raise ValueError(f"cam_to_ego must be [{n}, 4, 4] (one per camera), got {list(cam_to_ego.shape)}")
        now = frames[-1]
        poses = torch.from_numpy(np.stack([np.asarray(f.pose, dtype=np.float64) for f in frames]))  # [T, 4, 4]
        ego_to_current = torch.linalg.inv(poses[-1]) @ poses                                          # [T, 4, 4]
        times = np.array([(f.stamp_ns - now.stamp_ns) / NS for f in frames])                          # [T] s
        history = planar_pose_delta(poses[-1].expand(t_count, 4, 4), poses).numpy()                   # [T, 3]
        ego_state = ego_state_from_history(history, times)                                             # [5]
        h, w = self.cfg.image_size
        f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=self.device)[None]  # noqa: E731
        clouds = None
        if lidar_points is not None:
            if not self.uses_lidar:
                raise ValueError(f"a LiDAR cloud was given to a camera-only model (anchor_init "
                                 f"{self.cfg.anchor_init!r}), which would ignore it")
            pts = np.asarray(lidar_points, dtype=np.float32)
            if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
                raise ValueError(f"lidar_points must be [P, 3] finite metres, got shape {list(pts.shape)}")
            clouds = [f32(pts)[0]]
        return GEMInput(
            images=torch.zeros(1, 1, 1, 1, 1, 1, device=self.device).expand(1, t_count, n, 3, h, w),
            intrinsics=f32(np.stack([f.cache.intrinsics for f in frames])),
            cam_to_ego=f32(np.broadcast_to(cam_to_ego, (t_count, n, 4, 4))),
            ego_to_current=f32(ego_to_current.numpy()), frame_times=f32(times), ego_state=f32(ego_state),
            ego_history=f32(history), lidar_points=clouds)

    @torch.inference_mode()
    def forecast(self, frames: Sequence[SyncedFrame], cam_to_ego: np.ndarray,
                 lidar_points: np.ndarray | None = None) -> Forecast:
        """Run GEM on T decoded frames with poses (oldest first); encodes only the uncached frames.

        Args: as for :meth:`model_input` (``lidar_points``: the LiDAR-initialised model's cloud, [P, 3] metres,
            ego frame at the observation; ``Forecast.lidar_points`` / ``lidar_anchors`` say what it gave).
        """
        self.encode(frames)
        inp = self.model_input(frames, cam_to_ego, lidar_points)
        features = [f.cache.features for f in frames]
        cloud = None if inp.lidar_points is None else inp.lidar_points[0]
        anchors = 0 if cloud is None else int(self.model.lidar_anchor_positions(cloud).shape[0])
        if self.traced is not None:  # never for a LiDAR model (see the constructor)
            world, waypoints = self.traced.forward(inp, features)
        else:
            out = self.model(inp, features=features)
            world, waypoints = out.world, out.waypoints
        now = frames[-1]
        return Forecast(world=world, waypoints=waypoints, observation_ns=now.stamp_ns,
                        horizon=min(self.cfg.horizon, self.cfg.num_waypoints * self.cfg.frame_dt),
                        observation_pose=np.asarray(now.pose, dtype=np.float64),
                        frame_stamps_ns=tuple(f.stamp_ns for f in frames),
                        lidar_points=0 if cloud is None else int(cloud.shape[0]), lidar_anchors=anchors)

    # --- outputs ---------------------------------------------------------------------------------------
    def slices_in_observation_frame(self, forecast: Forecast) -> bool:
        """Whether the world slices straight into the ego frame at the observation (decoupled velocities).

        A model with one unified velocity (or full 4D covariances) cannot tell its static world from the ego's
        motion: its ego-frame-at-t voxels are moved by the planned ego pose at t instead.
        """
        return isinstance(forecast.world, GaussianWorld) and self.cfg.velocity_mode == "decoupled"

    @torch.inference_mode()
    def occupancy(self, forecast: Forecast, times_s: Sequence[float], min_probability: float,
                  classes: Sequence[int] | None = None, min_alpha: float = 0.0,
                  frame: OccupancyFrame = OccupancyFrame.OBSERVATION, grid: GridConfig | None = None
                  ) -> list[OccupiedVoxels]:
        """Occupied voxels at each query time (one splat for all of them).

        Args:
            forecast: from :meth:`forecast`.
            times_s: query times, s after the observation, in [0, horizon].
            min_probability: occupancy threshold in [0, 1].
            classes: keep only these Occ3D labels; None keeps all.
            min_alpha: gem_core.splat.splat_sparse's approximation (0 = exact).
            frame: the frame of the centres (:class:`OccupancyFrame`). OBSERVATION slices a decoupled world
                there directly (``GaussianWorld.slice_at(t, frame_time=0.0)``: the grid box stays around the
                observed ego); other worlds are sliced in the ego frame at t and moved by the plan's pose at t.
            grid: the voxel grid (default: the engine's).

        Returns:
            One :class:`OccupiedVoxels` per query time.
        """
        times = torch.tensor([list(times_s)], dtype=torch.float32, device=self.device)
        direct = self.slices_in_observation_frame(forecast)
        at_time = frame is OccupancyFrame.EGO_AT_TIME
        sliced = forecast.world.slice_at(times, frame_time=0.0) if direct and not at_time \
            else forecast.world.slice_at(times)
        occ = splat_sparse(sliced, grid or self.grid, min_probability=min_probability, classes=classes,
                           backend=self.splat_backend, min_alpha=min_alpha)
        t_index = occ.indices[:, 1].cpu().numpy()
        centres, labels, prob = occ.centres.cpu().numpy(), occ.labels.cpu().numpy(), occ.probability.cpu().numpy()
        # The voxels come ordered by time index: cut them into per-time views, no masks over all of them.
        bounds = np.searchsorted(t_index, np.arange(len(times_s) + 1))
        out = [OccupiedVoxels(centres[a:b], labels[a:b], prob[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
        if not direct and not at_time:
            out = [OccupiedVoxels(transform_points(planar_pose_matrix(*self.plan_pose(forecast, t)), v.centres),
                                  v.labels, v.probability) for t, v in zip(times_s, out)]
        if frame is OccupancyFrame.ODOM:
            if forecast.observation_pose is None:
                raise ValueError("output in the odom frame needs the odometry pose of the observation")
            out = [OccupiedVoxels(transform_points(forecast.observation_pose, v.centres), v.labels, v.probability)
                   for v in out]
        return out

    def dense_labels(self, forecast: Forecast, times_s: Sequence[float], min_probability: float = 0.5,
                     grid: GridConfig | None = None) -> np.ndarray:
        """Predicted labels on a whole grid in the ego frame at each time (as Occ3D's future labels; scoring).

        Args:
            grid: the ground truth's grid (default: the model's, Occ3D's for the presets).

        Returns:
            [S, X, Y, Z] int64: the argmax label where occupancy >= ``min_probability``, else FREE.
        """
        grid = grid or self.cfg.grid
        out = np.full((len(times_s), *grid.shape), FREE, np.int64)
        origin = np.asarray(grid.origin, dtype=np.float64)
        shape = np.asarray(grid.shape)
        for s, vox in enumerate(self.occupancy(forecast, times_s, min_probability, frame=OccupancyFrame.EGO_AT_TIME,
                                               grid=grid)):
            idx = np.floor((vox.centres.astype(np.float64) - origin) / grid.voxel_size).astype(np.int64)
            idx = np.clip(idx, 0, shape - 1)
            out[s, idx[:, 0], idx[:, 1], idx[:, 2]] = vox.labels
        return out

    @torch.inference_mode()
    def plan_pose(self, forecast: Forecast, t: float) -> tuple[float, float, float]:
        """Planned (x m, y m, yaw rad) at time t (s after the observation), ego frame at the observation."""
        x, y, yaw = plan_pose_at(forecast.waypoints, t, dt=self.cfg.frame_dt)[0].tolist()
        return x, y, yaw

    def plan_poses(self, forecast: Forecast) -> np.ndarray:
        """[K + 1, 3] (x, y, yaw) at t = 0, dt, ..., K·dt (:func:`plan_poses`)."""
        return plan_poses(forecast.waypoints, self.cfg.frame_dt)


__all__ = ["StreamingEngine", "Forecast", "OccupiedVoxels", "OccupancyFrame", "SourceCamera", "ImageDecoder",
           "plan_poses", "images_to_tensor", "RUNTIMES"]
