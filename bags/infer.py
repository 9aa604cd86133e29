"""gem-bag-infer: run GEM over a bag offline (no DDS) and write its forecasts to an output bag.

Reads the cameras (compressed or raw), camera_info, /tf_static and /odom of a converted bag and feeds the
camera messages (header stamps) through the live node's input path (:class:`KeyframeFeed`: the node's
:class:`gem_core.ingest.sync.CameraSynchroniser` and :class:`gem_core.ingest.sync.FrameHistory` with the node's default
parameters, keyframes every ``frame_dt``, a time jump back resets the history), so frames are grouped and
history frames picked exactly as ``gem_node`` does. On every keyframe once the history is full it runs GEM
and writes, stamped at the observation (the newest camera stamp of the frame), frame base_link:
  * ``/gem/occupancy/tXXXXms`` per horizon: PointCloud2 x, y, z, label, probability (occupied voxels at
    observation + t, in base_link *at the observation*, as gem_node's clouds);
  * ``/gem/plan``: nav_msgs/Path of the planned waypoints (pose k stamped at observation + k·dt);
  * ``/gem/gaussians``: gem_msgs/GaussianWorld.
When the bag holds ``/occ3d/ground_truth`` the forecasts at 0.5 ... 3 s are scored against the GT of
the keyframes that follow (nearest stamp within 0.1 s) and gem-eval's tables are printed. Predicted
labels for scoring are those of :func:`gem_core.splat.splat_sparse` at occupancy >= 0.5 (else free).

Example:
    gem-bag-infer bags_out/scene-0061 --out forecasts --checkpoint runs/small/best.pt --preset SMALL
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import warnings
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import yaml
from rosbags.highlevel import AnyReader
from tqdm import tqdm

from bags import messages as m
from bags.bag_reader import bag_messages, deserialize, open_bag
from bags.bag_writer import AtomicBagWriter
from bags.topics import GEM_GAUSSIANS_TOPIC, GEM_PLAN_TOPIC, gem_occupancy_topic
from gem_core.sensors import CAMERA_CHANNELS
from gem_ros.topics import (BASE_FRAME, OCC3D_GT_TOPIC, ODOM_TOPIC, TF_STATIC_TOPIC, camera_info_topic,
                            compressed_image_topic, frame_id, optical_frame_id, raw_image_topic)
from gem_core.backbone import ENCODER_PRECISIONS, encoder_inference_dtype
from gem_core.classes import CLASS_NAMES, FREE
from gem_core.config import FORECAST_HORIZONS, OCC3D_GRID, PRESETS, GridConfig, ModelConfig
from gem_core.data.images import ImageConfig, resize_crop_for
from gem_core.geometry import pose_matrix_wxyz
from gem_core.data.occ3d import GT_MATCH_NS, Occ3DLocator, dense_ground_truth, load_labels
from gem_core.gaussians import GaussianWorld, SlicedGaussians
from gem_core.heads import plan_pose_at
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.odometry import OdometryGate, OdometryLimits
from gem_core.ingest.sync import NS, CameraSynchroniser, FrameHistory, SyncedFrame
from gem_core.metrics import OccupancyMetrics, PlanningMetrics
from gem_core.ingest.tf_tree import StaticTransforms, planar_pose_matrix, transform_points
from gem_ros.params import NODE_DEFAULTS

EVAL_STEPS = len(FORECAST_HORIZONS)  # future keyframes 0.5 ... 3 s, the forecasting protocol

# gem_node's ingestion defaults (gem_ros.params, ROS-free), so that bag and node take the same frames
SYNC_TOLERANCE = NODE_DEFAULTS.sync_tolerance            # s: the camera stamps of a synchronised frame span
HISTORY_LENGTH = NODE_DEFAULTS.history_length            # s of frames kept
HISTORY_TOLERANCE = NODE_DEFAULTS.history_tolerance      # s: a history frame's distance from its ideal time
ODOM_TOLERANCE = NODE_DEFAULTS.odom_tolerance            # s: a frame needs an odometry sample this near
TIME_JUMP_THRESHOLD = NODE_DEFAULTS.time_jump_threshold  # s behind the newest stamp: a looped bag, reset
ODOM_LIMITS = OdometryLimits(NODE_DEFAULTS.odom_max_position, NODE_DEFAULTS.odom_max_speed,
                             NODE_DEFAULTS.odom_max_yaw_rate, NODE_DEFAULTS.odom_relocalise_after)


class BagInputError(ValueError):
    """The bag lacks what inference needs; the message names the topic."""


# ------------------------------------------------------------------------------------ bag contents
@dataclass
class BagContext:
    """The small, non-image content of a bag, read in a first pass."""

    cam_to_ego: dict[str, np.ndarray]        # channel -> [4, 4] camera -> base_link
    intrinsics: dict[str, np.ndarray]        # channel -> [3, 3] pixels (latest CameraInfo)
    odom_stamps: np.ndarray                  # [P] int64 ns
    odom_poses: np.ndarray                   # [P, 4, 4] base_link -> odom
    odom_twist: np.ndarray                   # [P, 6] (vx, vy, vz, wx, wy, wz) body frame
    gt: dict[int, tuple[np.ndarray, np.ndarray]]  # stamp ns -> (semantics [X, Y, Z] uint8, mask bool)
    odom_rejected: int = 0                   # implausible odometry samples dropped (plausible_odometry)
    relocalisations: tuple[int, ...] = ()    # stamps ns where a persisting jump was taken as a relocalisation

    def pose_at(self, ns: int) -> np.ndarray:
        """[4, 4] base_link -> odom of the odometry sample nearest to ``ns``."""
        return self.odom_poses[self._nearest(ns)]

    def twist_at(self, ns: int) -> np.ndarray:
        return self.odom_twist[self._nearest(ns)]

    def pose_near(self, ns: int, tolerance_s: float = ODOM_TOLERANCE) -> np.ndarray | None:
        """The pose nearest to ``ns`` if an odometry sample lies within ``tolerance_s``, else None."""
        j = self._nearest(ns)
        return self.odom_poses[j] if abs(int(self.odom_stamps[j]) - ns) <= tolerance_s * NS else None

    def _nearest(self, ns: int) -> int:
        i = int(np.searchsorted(self.odom_stamps, ns))
        cands = [j for j in (i - 1, i) if 0 <= j < len(self.odom_stamps)]
        return min(cands, key=lambda j: abs(int(self.odom_stamps[j]) - ns))


def plausible_odometry(stamps: np.ndarray, poses: np.ndarray, limits: OdometryLimits = ODOM_LIMITS
                       ) -> tuple[np.ndarray, tuple[int, ...]]:
    """Which odometry samples gem_node would use (:class:`gem_core.ingest.odometry.OdometryGate`, its defaults).

    Args:
        stamps: [P] int64 ns, sorted; poses: [P, 4, 4] base_link -> odom.

    Returns:
        (keep [P] bool, stamps ns of the relocalisations: persisting jumps, where the history must restart).
    """
    gate = OdometryGate(limits)
    keep = np.zeros(len(stamps), bool)
    relocalisations = []
    for i, (stamp, pose) in enumerate(zip(stamps.tolist(), poses)):
        if gate.reference is not None and stamp <= gate.reference[0]:
            continue  # a repeated stamp (gem_node rejects it as out of order)
        try:
            relocalised = gate.check(stamp, pose)
        except InputRejected:
            continue
        if relocalised:
            gate.reset()
            relocalisations.append(stamp)
        gate.accept(stamp, pose)
        keep[i] = True
    return keep, tuple(relocalisations)


def read_context(reader: AnyReader, bag: Path | None = None) -> BagContext:
    """First pass over the small topics.

    Raises:
        BagInputError: no /tf_static entry or CameraInfo for a camera, or no /odom.
        BagReadError: the bag is truncated or corrupt.
    """
    bag = bag if bag is not None else Path(str(reader.paths[0]))
    topics = {c.topic: c for c in reader.connections}
    wanted = [topics[t] for t in [TF_STATIC_TOPIC, ODOM_TOPIC, OCC3D_GT_TOPIC] + [camera_info_topic(c)
                                                                               for c in CAMERA_CHANNELS]
              if t in topics]
    static = StaticTransforms()
    intrinsics: dict[str, np.ndarray] = {}
    stamps, poses, twists, gt = [], [], [], {}
    if not wanted:
        raise BagInputError(f"bag {bag} has none of {TF_STATIC_TOPIC}, {ODOM_TOPIC}, the CameraInfo topics")
    for conn, ts, raw in bag_messages(reader, wanted, bag):
        msg = deserialize(reader, raw, conn.msgtype, bag)
        if conn.topic == TF_STATIC_TOPIC:
            for tf in msg.transforms:
                static.add(tf.header.frame_id, tf.child_frame_id, m.transform_to_matrix(tf))
        elif conn.topic == ODOM_TOPIC:
            t, q = m.odometry_pose(msg)
            stamps.append(m.stamp_to_ns(msg.header.stamp))
            poses.append(pose_matrix_wxyz(t, q))
            lin, ang = msg.twist.twist.linear, msg.twist.twist.angular
            twists.append([lin.x, lin.y, lin.z, ang.x, ang.y, ang.z])
        elif conn.topic == OCC3D_GT_TOPIC:
            gt[m.stamp_to_ns(msg.header.stamp)] = dense_ground_truth(m.parse_pointcloud2(msg))
        else:
            channel = conn.topic.split("/")[1].upper()
            intrinsics[channel] = m.camera_info_matrix(msg)
    # REP 103: base_link -> cam_x -> cam_x_optical_frame; bags of converter version 1 had the optical pose
    # directly under the body name
    cam_to_ego: dict[str, np.ndarray] = {}
    for c in CAMERA_CHANNELS:
        found = static.lookup(BASE_FRAME, optical_frame_id(c))
        if found is None and static.lookup(frame_id(c), optical_frame_id(c)) is None:
            found = static.lookup(BASE_FRAME, frame_id(c))
        if found is not None:
            cam_to_ego[frame_id(c)] = found
    missing_tf = [c for c in CAMERA_CHANNELS if frame_id(c) not in cam_to_ego]
    if missing_tf:
        raise BagInputError(f"{TF_STATIC_TOPIC} has no base_link -> {[optical_frame_id(c) for c in missing_tf]} "
                            f"transform")
    missing_k = [c for c in CAMERA_CHANNELS if c not in intrinsics]
    if missing_k:
        raise BagInputError(f"bag has no CameraInfo on {[camera_info_topic(c) for c in missing_k]}")
    if not stamps:
        raise BagInputError(f"bag has no {ODOM_TOPIC} messages (needed for the ego motion)")
    order = np.argsort(stamps, kind="stable")
    stamps_sorted, poses_sorted, twists_sorted = np.asarray(stamps, np.int64)[order], np.stack(poses)[order], \
        np.asarray(twists)[order]
    keep, relocalisations = plausible_odometry(stamps_sorted, poses_sorted)  # as gem_node: no forecast from a jump
    return BagContext({c: cam_to_ego[frame_id(c)] for c in CAMERA_CHANNELS}, intrinsics, stamps_sorted[keep],
                      poses_sorted[keep], twists_sorted[keep], gt, int((~keep).sum()), relocalisations)


def image_topics(reader: AnyReader) -> dict[str, str]:
    """topic -> channel of the camera image topics (compressed preferred over raw)."""
    topics = {c.topic for c in reader.connections}
    out = {}
    for ch in CAMERA_CHANNELS:
        for t in (compressed_image_topic(ch), raw_image_topic(ch)):
            if t in topics:
                out[t] = ch
                break
        else:
            raise BagInputError(f"bag has no image topic for {ch} ({compressed_image_topic(ch)} or {raw_image_topic(ch)})")
    return out


# ------------------------------------------------------------------------------ synchronisation
class KeyframeFeed:
    """gem_node's input path without ROS (its ``keyframe`` trigger): camera message -> synchronised frame
    -> keyframe -> history -> the T frames to infer on.

    As in the node: a stamp more than ``time_jump_threshold`` behind the newest one seen (a looped bag)
    resets the synchroniser and the history (counted as TIME_JUMP_BACK, ``resets``); other stamps that go
    backwards, and frames without odometry, are rejected and counted in ``rejected`` (never raised).
    A synchronised frame is a keyframe when it is at least ``frame_dt - sync_tolerance`` after the last
    kept one; only keyframes enter the history, and each keyframe with a full history is returned once.

    Args:
        cfg: the model (``num_history``, ``frame_dt``).
        num_cameras: cameras per frame, in the model's camera order.
        pose_of: stamp ns -> [4, 4] base -> odom pose, or None when there is no odometry near it
            (the frame is then rejected, NO_ODOMETRY); None = every frame is accepted.
        relocalisations: stamps ns of odometry relocalisations (:func:`plausible_odometry`): a frame after one
            restarts the history (counted in ``resets``), so that no forecast mixes poses across the jump.
    """

    def __init__(self, cfg: ModelConfig, num_cameras: int = len(CAMERA_CHANNELS),
                 pose_of: Callable[[int], np.ndarray | None] | None = None, sync_tolerance: float = SYNC_TOLERANCE,
                 history_length: float = HISTORY_LENGTH, history_tolerance: float = HISTORY_TOLERANCE,
                 time_jump_threshold: float = TIME_JUMP_THRESHOLD, relocalisations: Sequence[int] = ()) -> None:
        self.sync = CameraSynchroniser(num_cameras, sync_tolerance)
        self.history = FrameHistory(history_length, cfg.frame_dt, cfg.num_history, history_tolerance)
        self.pose_of = pose_of
        self.keyframe_spacing_ns = (cfg.frame_dt - sync_tolerance) * NS
        self.time_jump_ns = time_jump_threshold * NS
        self.rejected: Counter[RejectReason] = Counter()
        self.resets = 0
        self.newest_seen_ns: int | None = None
        self.last_kept_ns: int | None = None
        self.last_inferred_ns: int | None = None
        self.relocalisations = sorted(int(r) for r in relocalisations)

    def _check_time(self, stamp_ns: int) -> None:
        if self.newest_seen_ns is not None and stamp_ns < self.newest_seen_ns - self.time_jump_ns:
            self.rejected[RejectReason.TIME_JUMP_BACK] += 1
            self.resets += 1
            self.sync.reset()
            self.history.reset()
            self.last_kept_ns = self.last_inferred_ns = None
            self.newest_seen_ns = stamp_ns
        elif self.newest_seen_ns is None or stamp_ns > self.newest_seen_ns:
            self.newest_seen_ns = stamp_ns

    def add(self, camera: int, stamp_ns: int, msg: Any) -> list[SyncedFrame] | None:
        """Feed one camera message; returns the T history frames (oldest first) when it completes a keyframe
        and the history is full, else None."""
        self._check_time(stamp_ns)
        try:
            frame = self.sync.add(camera, stamp_ns, msg)
        except InputRejected as exc:
            self.rejected[exc.reason] += 1
            return None
        if frame is None:
            return None
        if self.pose_of is not None:
            frame.pose = self.pose_of(frame.stamp_ns)
            if frame.pose is None:
                self.rejected[RejectReason.NO_ODOMETRY] += 1
                return None
        newest = self.history.newest
        if newest is not None and any(newest.stamp_ns < r <= frame.stamp_ns for r in self.relocalisations):
            self.resets += 1  # the odometry relocalised between the history and this frame
            self.history.reset()
            self.last_kept_ns = self.last_inferred_ns = None
        if self.last_kept_ns is not None and frame.stamp_ns - self.last_kept_ns < self.keyframe_spacing_ns:
            return None
        try:
            self.history.add(frame)
        except InputRejected as exc:
            self.rejected[exc.reason] += 1
            return None
        self.last_kept_ns = frame.stamp_ns
        frames = self.history.select()
        if frames is None or frames[-1].stamp_ns == self.last_inferred_ns:
            return None
        self.last_inferred_ns = frames[-1].stamp_ns
        return frames


# ---------------------------------------------------------------------------------- model input
def history_input(frames: Sequence[SyncedFrame], ctx: BagContext, cfg: ModelConfig) -> Any:
    """The GEMInput (B = 1) of T synchronised frames (oldest first); messages are image messages in
    CAMERA_CHANNELS order."""
    from gem_core.model import GEMInput

    image_cfg = ImageConfig(image_size=cfg.image_size)
    now = frames[-1].stamp_ns
    t_now_inv = np.linalg.inv(ctx.pose_at(now))
    images, ks, cams, ego_to_current, times, history = [], [], [], [], [], []
    for f in frames:
        frame_imgs, frame_ks, frame_cams = [], [], []
        for ch, msg in zip(CAMERA_CHANNELS, f.messages, strict=True):
            bgr = m.image_to_bgr(msg)
            tf = resize_crop_for(bgr.shape[:2], image_cfg)
            sh, sw = tf.scaled_size
            bgr = cv2.resize(bgr, (sw, sh), interpolation=cv2.INTER_AREA if sh < bgr.shape[0] else cv2.INTER_LINEAR)
            oh, ow = tf.out_size
            rgb = cv2.cvtColor(bgr[tf.top:tf.top + oh, tf.left:tf.left + ow], cv2.COLOR_BGR2RGB)
            frame_imgs.append(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0)
            frame_ks.append(tf.adjust_intrinsics(ctx.intrinsics[ch]))
            frame_cams.append(ctx.cam_to_ego[ch])
        images.append(frame_imgs)
        ks.append(frame_ks)
        cams.append(frame_cams)
        rel = t_now_inv @ ctx.pose_at(f.stamp_ns)
        ego_to_current.append(rel)
        times.append((f.stamp_ns - now) * 1e-9)
        history.append([rel[0, 3], rel[1, 3], np.arctan2(rel[1, 0], rel[0, 0])])
    twist_now = ctx.twist_at(now)
    dt = cfg.frame_dt
    twist_prev = ctx.twist_at(now - int(dt * 1e9))
    accel = (twist_now[:2] - twist_prev[:2]) / dt
    ego_state = [twist_now[0], twist_now[1], accel[0], accel[1], twist_now[5]]

    def tensor(x: Any) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=torch.float32)[None]

    return GEMInput(images=tensor(images), intrinsics=tensor(ks), cam_to_ego=tensor(cams),
                    ego_to_current=tensor(ego_to_current), frame_times=tensor(times), ego_state=tensor(ego_state),
                    ego_history=tensor(history))


def world_arrays(world: Any) -> dict[str, np.ndarray]:
    """The arrays of batch item 0 of a GaussianWorld, for :func:`bags.messages.gaussian_world`."""
    def a(t: torch.Tensor) -> np.ndarray:
        return t[0].detach().cpu().numpy()

    return {"means": a(world.means), "t_anchor": a(world.t_anchor), "vel_ego": a(world.vel_ego),
            "vel_dyn": a(world.vel_dyn), "alpha": a(world.alpha), "scales": a(world.scales),
            "rotations": a(world.quats), "sigma_t": a(world.sigma_t), "opacity": a(world.opacity),
            "class_probs": a(world.class_probs)}


# --------------------------------------------------------------------------------------- running
@dataclass(frozen=True)
class InferOptions:
    """Attributes: horizons (s), min_probability (occupancy threshold), device, max_inferences (0 = all)."""

    horizons: tuple[float, ...] = FORECAST_HORIZONS
    min_probability: float = 0.5
    device: str = "cpu"
    max_inferences: int = 0
    progress: bool = True


def future_ground_truth(ctx: BagContext, now: int, dt: float) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """GT (semantics, mask) of the keyframes at now + k·dt, k = 1 ... 6 (None where there is none)."""
    if not ctx.gt:
        return [None] * EVAL_STEPS
    stamps = np.array(sorted(ctx.gt), dtype=np.int64)
    out = []
    for k in range(1, EVAL_STEPS + 1):
        target = now + int(round(k * dt * 1e9))
        j = int(np.argmin(np.abs(stamps - target)))
        out.append(ctx.gt[int(stamps[j])] if abs(int(stamps[j]) - target) <= GT_MATCH_NS else None)
    return out


def bag_scene_name(bag: Path) -> str:
    """The nuScenes scene a converted bag holds (metadata ``gem.scene_name``; else the bag folder's name)."""
    try:
        meta = yaml.safe_load((bag / "metadata.yaml").read_text(encoding="utf-8"))
        name = meta["rosbag2_bagfile_information"].get("custom_data", {}).get("gem.scene_name")
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        name = None
    return str(name) if name else bag.name


def occ3d_ground_truth(occ3d: Occ3DLocator, scene: str, grid: GridConfig = OCC3D_GRID
                       ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """stamp ns -> (semantics, camera mask) of a scene's keyframes, read from an Occ3D folder.

    Stamps are the keyframe timestamps of ``annotations.json`` (the keyframe's LIDAR_TOP time, where the
    converter stamps ``/occ3d/ground_truth``).

    Raises:
        BagInputError: the folder has no annotations.json, or no frame of the scene.
    """
    if occ3d.annotations is None:
        raise BagInputError(f"--occ3d-root {occ3d.root} has no annotations.json (needed for the keyframe times)")
    frames = occ3d.annotations.scene_frames(scene)
    if not frames:
        raise BagInputError(f"{occ3d.root / 'annotations.json'} has no timestamped frame of scene {scene!r}")
    out = {}
    for token, ts_us in frames:
        labels = load_labels(occ3d.label_file(scene, token), grid)
        out[int(ts_us) * 1000] = (labels.semantics, labels.mask_camera)
    return out


def observation_frame_slices(world: Any, cfg: ModelConfig) -> bool:
    """Whether ``world`` can be sliced straight into the ego frame at the observation (decoupled velocities)."""
    return isinstance(world, GaussianWorld) and cfg.velocity_mode == "decoupled"


def slice_for_output(world: Any, cfg: ModelConfig, horizons: Sequence[float], eval_times: Sequence[float],
                     device: str) -> SlicedGaussians:
    """One SlicedGaussians for one splat call: first the written horizons in the ego frame at the observation
    (what the clouds' header, base_link at the observation stamp, says; ``slice_at(t, frame_time=0.0)``, or in
    the ego frame at t when the world has no ego-induced velocity, moved afterwards by the plan), then the
    scored times in the ego frame at each time (where Occ3D's ground truth lives)."""
    written = torch.tensor([list(horizons)], dtype=torch.float32, device=device)
    scored = torch.tensor([list(eval_times)], dtype=torch.float32, device=device)
    out = world.slice_at(written, frame_time=0.0) if observation_frame_slices(world, cfg) else world.slice_at(written)
    ego = world.slice_at(scored)
    return SlicedGaussians(means=torch.cat([out.means, ego.means], dim=1), covariances=out.covariances,
                           opacity=torch.cat([out.opacity, ego.opacity], dim=1), class_probs=out.class_probs,
                           times=torch.cat([out.times, ego.times], dim=1))


def run_inference(bag: Path, out_dir: Path, model: torch.nn.Module, cfg: ModelConfig, opts: InferOptions,
                  overwrite: bool = False, occ3d: Occ3DLocator | None = None
                  ) -> tuple[Path, int, dict[str, Any] | None]:
    """Run GEM over ``bag``, write ``out_dir/<bag name>_gem``; returns (path, inferences, eval report dict).

    ``occ3d``: score against this Occ3D folder's labels of the bag's scene instead of the bag's
    ``/occ3d/ground_truth`` topic.
    """
    from gem_core.evaluate import EvalReport
    from gem_core.splat import splat_sparse

    grid = OCC3D_GRID
    occ_metrics = OccupancyMetrics(EVAL_STEPS)
    plan_metrics = PlanningMetrics(cfg.num_waypoints)
    scored = 0
    count = 0
    reader = open_bag(bag)
    with contextlib.closing(reader):
        ctx = read_context(reader, bag)
        if occ3d is not None:
            ctx.gt = occ3d_ground_truth(occ3d, bag_scene_name(bag))
        cams = image_topics(reader)
        camera_index = {topic: CAMERA_CHANNELS.index(ch) for topic, ch in cams.items()}
        feed = KeyframeFeed(cfg, len(CAMERA_CHANNELS), pose_of=ctx.pose_near, relocalisations=ctx.relocalisations)
        if ctx.odom_rejected:
            feed.rejected[RejectReason.ODOM_IMPLAUSIBLE] = ctx.odom_rejected
        conns = [c for c in reader.connections if c.topic in cams]
        eval_times = [cfg.frame_dt * k for k in range(1, EVAL_STEPS + 1)]
        with AtomicBagWriter(out_dir, f"{bag.name}_gem", "mcap", overwrite) as writer:
            writer.set_custom_data("gem.source_bag", str(bag))
            total = sum(c.msgcount for c in conns)
            for conn, _, raw in tqdm(bag_messages(reader, conns, bag), total=total, unit="msg",
                                      disable=not opts.progress, desc=bag.name):
                msg = deserialize(reader, raw, conn.msgtype, bag)
                frames = feed.add(camera_index[conn.topic], m.stamp_to_ns(msg.header.stamp), msg)
                if frames is None:
                    continue
                now = frames[-1].stamp_ns
                inp = history_input(frames, ctx, cfg).to(opts.device)
                with torch.no_grad():
                    out = model(inp)
                    sliced = slice_for_output(out.world, cfg, opts.horizons, eval_times, opts.device)
                    sparse = splat_sparse(sliced, grid, min_probability=opts.min_probability)
                t_idx = sparse.indices[:, 1].cpu().numpy()
                centres = sparse.centres.cpu().numpy()
                labels = sparse.labels.cpu().numpy()
                prob = sparse.probability.cpu().numpy()
                for h, horizon in enumerate(opts.horizons):
                    sel = t_idx == h
                    xyz = centres[sel]
                    if not observation_frame_slices(out.world, cfg):  # ego at t -> ego at the observation
                        pose = plan_pose_at(out.waypoints, float(horizon), dt=cfg.frame_dt)[0].tolist()
                        xyz = transform_points(planar_pose_matrix(*pose), xyz)
                    pts = m.occupancy_points(xyz, labels[sel], probability=prob[sel])
                    writer.write(gem_occupancy_topic(horizon), now, m.pointcloud2(now, BASE_FRAME, pts))
                waypoints = out.waypoints[0].detach().cpu().numpy()
                dt_ns = int(round(cfg.frame_dt * 1e9))
                writer.write(GEM_PLAN_TOPIC, now, m.path(now, BASE_FRAME, waypoints,
                                                         stamps_ns=[now + (k + 1) * dt_ns for k in range(len(waypoints))]))
                writer.write(GEM_GAUSSIANS_TOPIC, now, m.gaussian_world(now, BASE_FRAME, world_arrays(out.world),
                                                                        cfg.horizon, CLASS_NAMES))
                gts = future_ground_truth(ctx, now, cfg.frame_dt)
                if any(g is not None for g in gts):
                    scored += 1
                    idx = sparse.indices.cpu().numpy()
                    for k, g in enumerate(gts):
                        if g is None:
                            continue
                        pred = np.full(grid.shape, FREE, np.int64)
                        sel = t_idx == len(opts.horizons) + k
                        pred[idx[sel, 2], idx[sel, 3], idx[sel, 4]] = labels[sel]
                        occ_metrics.update(torch.from_numpy(pred), torch.from_numpy(g[0].astype(np.int64)),
                                           torch.from_numpy(g[1]), step=k)
                    inv_now = np.linalg.inv(ctx.pose_at(now))
                    gt_wp = np.array([(inv_now @ ctx.pose_at(now + (k + 1) * dt_ns))[:2, 3]
                                      for k in range(cfg.num_waypoints)])
                    valid = torch.tensor([[now + (k + 1) * dt_ns <= ctx.odom_stamps[-1]
                                           for k in range(cfg.num_waypoints)]])
                    plan_metrics.update(out.waypoints[:, :, :2].cpu().double(), torch.from_numpy(gt_wp)[None],
                                        valid=valid)
                count += 1
                if opts.max_inferences and count >= opts.max_inferences:
                    break
    if feed.rejected:
        counts = ", ".join(f"{r.value} {n}" for r, n in sorted(feed.rejected.items(), key=lambda x: x[0].value))
        print(f"gem-bag-infer: {bag.name}: rejected input: {counts}"
              + (f" ({feed.resets} history resets)" if feed.resets else ""), file=sys.stderr)
    report = None
    if scored:
        report = EvalReport(occ_metrics, plan_metrics, scored, True, "GEM (bag)").to_dict()
    return out_dir / f"{bag.name}_gem", count, report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gem-bag-infer", description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path, help="converted rosbag2 folder")
    p.add_argument("--out", type=Path, required=True, help="folder for the output bag <bag name>_gem")
    p.add_argument("--checkpoint", type=Path, help="GEM checkpoint; without one a randomly initialised model runs "
                                                   "(pipeline check only)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="SMALL", help="model preset (default %(default)s)")
    p.add_argument("--horizons", type=float, nargs="+", default=list(FORECAST_HORIZONS), metavar="S",
                   help="forecast times to publish, s")
    p.add_argument("--min-probability", type=float, default=0.5, help="occupancy threshold of the clouds")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--encoder-precision", choices=ENCODER_PRECISIONS, default="float32",
                   help="image encoder dtype (default %(default)s: exact; 'auto' = bfloat16 on CPUs with AMX, "
                        "as the live node does)")
    p.add_argument("--max-inferences", type=int, default=0, help="stop after N forecasts (0 = all)")
    p.add_argument("--occ3d-root", type=Path, help="score against this Occ3D-nuScenes folder's labels of the bag's "
                   "scene (gts/, annotations.json) instead of the bag's /occ3d/ground_truth")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = PRESETS[args.preset]
    bad = [h for h in args.horizons if not 0 <= h <= cfg.horizon]
    if bad:
        print(f"gem-bag-infer: error: horizons {bad} outside [0, {cfg.horizon}] s", file=sys.stderr)
        return 2
    if not (args.bag / "metadata.yaml").is_file():
        print(f"gem-bag-infer: error: {args.bag} is not a rosbag2 folder (no metadata.yaml)", file=sys.stderr)
        return 1
    try:
        if args.checkpoint is not None:
            from gem_core.checkpoint import load_model

            model, cfg = load_model(args.checkpoint, expected_cfg=cfg, device=args.device)
        else:
            from gem_core.model import GEM

            warnings.warn("no --checkpoint: running a randomly initialised GEM (the forecasts are meaningless)",
                          stacklevel=1)
            torch.manual_seed(0)
            model = GEM(cfg).to(args.device).eval()
        model.encoder.set_inference_dtype(encoder_inference_dtype(args.encoder_precision, args.device))
        opts = InferOptions(tuple(args.horizons), args.min_probability, args.device, args.max_inferences,
                            not args.quiet)
        occ3d = Occ3DLocator(args.occ3d_root) if args.occ3d_root is not None else None
        path, count, report = run_inference(args.bag, args.out, model, cfg, opts, args.overwrite, occ3d)
    except (BagInputError, FileExistsError, FileNotFoundError, ValueError) as exc:
        print(f"gem-bag-infer: error: {exc}", file=sys.stderr)
        return 1
    print(f"{path}: {count} forecasts")
    if report is not None:
        from gem_core.evaluate import format_tables

        print(format_tables(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
