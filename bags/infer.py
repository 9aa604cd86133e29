"""gem-bag-infer: run GEM over a bag offline (no DDS) and write its forecasts to an output bag.

Reads the cameras (compressed or raw), camera_info, /tf_static and /odom of a converted bag and feeds the
camera and odometry messages (header stamps, in the bag's order) through the live node's ingestion policy
(:class:`gem_core.ingest.feed.KeyframeFeed` with the node's default parameters: sync, nearest odometry,
keyframes every ``frame_dt``, the odometry gate, time-jump and relocalisation resets), and runs GEM through
the node's engine (:class:`gem_core.streaming.StreamingEngine`: the same image decoder, feature cache and
model input), so the same frames give the same forecasts as ``gem_node``
(tests/test_stream_identity.py). A LiDAR-initialised model (``--preset SMALL_LIDAR``, ``PAPER_LIDAR``) also
reads ``/lidar_top/points`` and starts each forecast's anchors at the cloud nearest its newest keyframe, by the
node's rule (:mod:`gem_core.ingest.lidar`: the cloud moved into base_link by /tf_static and into the ego frame
at the keyframe by the odometry, within gem_node's default ``lidar_tolerance``). On every keyframe once the
history is full it writes, stamped at the
observation (the newest camera stamp of the frame), frame base_link:
  * ``/gem/occupancy/tXXXXms`` per horizon: PointCloud2 x, y, z, label, probability (occupied voxels at
    observation + t, in base_link *at the observation*, as gem_node's clouds);
  * ``/gem/plan``: nav_msgs/Path of the plan at t = 0, dt, ..., K·dt (x, y, yaw), every pose stamped at the
    observation, as gem_node's ``~/plan``;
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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from rosbags.highlevel import AnyReader
from tqdm import tqdm

from bags import messages as m
from bags.bag_reader import bag_messages, deserialize, open_bag
from bags.bag_writer import AtomicBagWriter
from bags.topics import GEM_GAUSSIANS_TOPIC, GEM_PLAN_TOPIC, gem_occupancy_topic
from gem_core.backbone import ENCODER_PRECISIONS
from gem_core.classes import CLASS_NAMES
from gem_core.config import FORECAST_HORIZONS, OCC3D_GRID, PRESETS, GridConfig, ModelConfig
from gem_core.data.occ3d import GT_MATCH_NS, Occ3DLocator, dense_ground_truth, load_labels
from gem_core.geometry import pose_matrix_wxyz
from gem_core.sensors import CAMERA_CHANNELS
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.feed import FeedConfig, KeyframeFeed
from gem_core.ingest.lidar import cloud_in_base
from gem_core.ingest.odometry import OdometryGate, OdometryLimits
from gem_core.ingest.sync import NS
from gem_core.ingest.tf_tree import StaticTransforms
from gem_core.metrics import OccupancyMetrics, PlanningMetrics
from gem_core.ort_encoder import ENCODER_RUNTIMES
from gem_core.streaming import SourceCamera, StreamingEngine
from gem_ros.topics import (BASE_FRAME, LIDAR_TOPIC, OCC3D_GT_TOPIC, ODOM_TOPIC, TF_STATIC_TOPIC, camera_info_topic,
                            compressed_image_topic, frame_id, optical_frame_id, raw_image_topic)

EVAL_STEPS = len(FORECAST_HORIZONS)  # future keyframes 0.5 ... 3 s, the forecasting protocol

ODOM_TOLERANCE = FeedConfig().odom_tolerance  # s: gem_node's default (a frame needs an odometry sample this near)
ODOM_LIMITS = OdometryLimits()  # odom_max_position, odom_max_speed, odom_max_yaw_rate, odom_relocalise_after


class BagInputError(ValueError):
    """The bag lacks what inference needs; the message names the topic."""


# ------------------------------------------------------------------------------------ bag contents
@dataclass
class BagContext:
    """The small, non-image content of a bag, read in a first pass."""

    cam_to_ego: dict[str, np.ndarray]        # channel -> [4, 4] camera -> base_link
    intrinsics: dict[str, SourceCamera]      # channel -> K [3, 3] pixels and (h, w) (latest CameraInfo)
    odom_stamps: np.ndarray                  # [P] int64 ns
    odom_poses: np.ndarray                   # [P, 4, 4] base_link -> odom
    gt: dict[int, tuple[np.ndarray, np.ndarray]]  # stamp ns -> (semantics [X, Y, Z] uint8, mask bool)
    odom_rejected: int = 0                   # implausible odometry samples dropped (plausible_odometry)
    relocalisations: tuple[int, ...] = ()    # stamps ns where a persisting jump was taken as a relocalisation
    static_tf: StaticTransforms = field(default_factory=StaticTransforms)  # /tf_static (the LiDAR's frame)

    def pose_at(self, ns: int) -> np.ndarray:
        """[4, 4] base_link -> odom of the odometry sample nearest to ``ns``."""
        return self.odom_poses[self._nearest(ns)]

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
    intrinsics: dict[str, SourceCamera] = {}
    stamps, poses, gt = [], [], {}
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
        elif conn.topic == OCC3D_GT_TOPIC:
            gt[m.stamp_to_ns(msg.header.stamp)] = dense_ground_truth(m.parse_pointcloud2(msg))
        else:
            channel = conn.topic.split("/")[1].upper()
            intrinsics[channel] = SourceCamera(m.camera_info_matrix(msg), (int(msg.height), int(msg.width)))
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
    stamps_sorted, poses_sorted = np.asarray(stamps, np.int64)[order], np.stack(poses)[order]
    keep, relocalisations = plausible_odometry(stamps_sorted, poses_sorted)  # the poses gem_node would use
    return BagContext({c: cam_to_ego[frame_id(c)] for c in CAMERA_CHANNELS}, intrinsics, stamps_sorted[keep],
                      poses_sorted[keep], gt, int((~keep).sum()), relocalisations, static)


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


# ---------------------------------------------------------------------------------- model input
def odometry_sample(msg: Any) -> tuple[int, np.ndarray]:
    """(stamp ns, [4, 4] base_link -> odom) of a nav_msgs/Odometry.

    Raises:
        InputRejected: ODOM_NON_FINITE for NaN/inf or a zero-length orientation (as gem_node).
    """
    t, q = m.odometry_pose(msg)
    values = np.concatenate([t, q])
    if not np.isfinite(values).all() or not np.linalg.norm(q) > 1e-9:
        raise InputRejected(RejectReason.ODOM_NON_FINITE, f"odometry pose has unusable values {values.tolist()}")
    return m.stamp_to_ns(msg.header.stamp), pose_matrix_wxyz(t, q)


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
    """Attributes: horizons (s), min_probability (occupancy threshold), max_inferences (0 = all), progress (a
    progress bar), score (against the bag's ground truth when it has some; a dense splat of the Occ3D grid at
    six times per forecast), splat_min_alpha (the written clouds' splat approximation, gem_core.splat.splat_sparse;
    0 = exact; gem_node's ``splat_min_alpha`` default is 0.05; scoring always splats exactly)."""

    horizons: tuple[float, ...] = FORECAST_HORIZONS
    min_probability: float = 0.5
    max_inferences: int = 0
    progress: bool = True
    score: bool = True
    splat_min_alpha: float = 0.0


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


def feed_config(cfg: ModelConfig) -> FeedConfig:
    """gem_node's ingestion parameters (its defaults) for a model: keyframes every ``frame_dt``."""
    return FeedConfig(num_cameras=len(CAMERA_CHANNELS), frame_dt=cfg.frame_dt, num_history=cfg.num_history,
                      keyframe_period=cfg.frame_dt, odom_limits=ODOM_LIMITS)


def run_inference(bag: Path, out_dir: Path, engine: StreamingEngine, opts: InferOptions,
                  overwrite: bool = False, occ3d: Occ3DLocator | None = None
                  ) -> tuple[Path, int, dict[str, Any] | None]:
    """Run GEM over ``bag``, write ``out_dir/<bag name>_gem``; returns (path, inferences, eval report dict).

    The camera and /odom messages go through :class:`gem_core.ingest.feed.KeyframeFeed` in the bag's order,
    each keyframe is decoded by the engine before it enters the history (a bad image is counted and the
    frame skipped, as in gem_node), and each new history is forecast by ``engine``.

    ``occ3d``: score against this Occ3D folder's labels of the bag's scene instead of the bag's
    ``/occ3d/ground_truth`` topic.
    """
    from gem_core.evaluate import EvalReport

    cfg = engine.cfg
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
        cameras = [ctx.intrinsics[ch] for ch in CAMERA_CHANNELS]
        cam_to_ego = np.stack([ctx.cam_to_ego[ch] for ch in CAMERA_CHANNELS])
        feed = KeyframeFeed(feed_config(cfg))
        lidar_topics = {LIDAR_TOPIC} if engine.uses_lidar else set()
        conns = [c for c in reader.connections if c.topic in cams or c.topic in {ODOM_TOPIC, *lidar_topics}]
        if engine.uses_lidar and not any(c.topic == LIDAR_TOPIC for c in conns):
            print(f"gem-bag-infer: {bag.name}: the model is LiDAR-initialised but the bag has no {LIDAR_TOPIC}: "
                  f"every forecast starts from the learned anchors", file=sys.stderr)
        lidar_forecasts = 0
        eval_times = [cfg.frame_dt * k for k in range(1, EVAL_STEPS + 1)]
        with AtomicBagWriter(out_dir, f"{bag.name}_gem", "mcap", overwrite) as writer:
            writer.set_custom_data("gem.source_bag", str(bag))
            total = sum(c.msgcount for c in conns)
            for conn, _, raw in tqdm(bag_messages(reader, conns, bag), total=total, unit="msg",
                                      disable=not opts.progress, desc=bag.name):
                msg = deserialize(reader, raw, conn.msgtype, bag)
                if conn.topic == LIDAR_TOPIC:  # as gem_node's GemNode._on_lidar
                    try:
                        points = cloud_in_base(m.lidar_xyz(msg).points, msg.header.frame_id, BASE_FRAME,
                                               ctx.static_tf)
                    except InputRejected as exc:
                        feed.reject(exc)
                        continue
                    posed = feed.add_lidar(m.stamp_to_ns(msg.header.stamp), points)
                elif conn.topic == ODOM_TOPIC:
                    try:
                        posed = feed.add_odometry(*odometry_sample(msg))
                    except InputRejected as exc:
                        feed.reject(exc)
                        continue
                else:
                    posed = feed.add_image(camera_index[conn.topic], m.stamp_to_ns(msg.header.stamp), msg).posed
                for frame in posed:  # as gem_node's GemNode._keep
                    if not feed.wants(frame):
                        continue
                    try:
                        engine.decode(frame, cameras, m.network_image)
                    except InputRejected as exc:
                        feed.reject(exc)
                        continue
                    frames = feed.next_history() if feed.keep(frame) else None
                    if frames is None:
                        continue
                    cloud = feed.lidar_for(frames[-1]) if engine.uses_lidar else None
                    forecast = engine.forecast(frames, cam_to_ego, None if cloud is None else cloud.points)
                    lidar_forecasts += forecast.lidar_anchors > 0
                    now = forecast.observation_ns
                    voxels = engine.occupancy(forecast, opts.horizons, opts.min_probability,
                                              min_alpha=opts.splat_min_alpha)
                    for horizon, vox in zip(opts.horizons, voxels):
                        pts = m.occupancy_points(vox.centres, vox.labels, probability=vox.probability)
                        writer.write(gem_occupancy_topic(horizon), now, m.pointcloud2(now, BASE_FRAME, pts))
                    writer.write(GEM_PLAN_TOPIC, now, plan_message(now, engine.plan_poses(forecast)))
                    writer.write(GEM_GAUSSIANS_TOPIC, now, m.gaussian_world(now, BASE_FRAME, world_arrays(forecast.world),
                                                                            cfg.horizon, CLASS_NAMES))
                    gts = future_ground_truth(ctx, now, cfg.frame_dt) if opts.score else []
                    if any(g is not None for g in gts):
                        scored += 1
                        pred = engine.dense_labels(forecast, eval_times, opts.min_probability, OCC3D_GRID)
                        for k, g in enumerate(gts):
                            if g is not None:
                                occ_metrics.update(torch.from_numpy(pred[k]), torch.from_numpy(g[0].astype(np.int64)),
                                                   torch.from_numpy(g[1]), step=k)
                        dt_ns = int(round(cfg.frame_dt * NS))
                        inv_now = np.linalg.inv(ctx.pose_at(now))
                        gt_wp = np.array([(inv_now @ ctx.pose_at(now + (k + 1) * dt_ns))[:2, 3]
                                          for k in range(cfg.num_waypoints)])
                        valid = torch.tensor([[now + (k + 1) * dt_ns <= ctx.odom_stamps[-1]
                                               for k in range(cfg.num_waypoints)]])
                        plan_metrics.update(forecast.waypoints[:, :, :2].cpu().double(), torch.from_numpy(gt_wp)[None],
                                            valid=valid)
                    count += 1
                    if opts.max_inferences and count >= opts.max_inferences:
                        break
                if opts.max_inferences and count >= opts.max_inferences:
                    break
    if engine.uses_lidar:
        print(f"gem-bag-infer: {bag.name}: {lidar_forecasts} of {count} forecasts started their anchors at "
              f"{LIDAR_TOPIC} clouds (the others: at the learned anchors)", file=sys.stderr)
    if feed.rejected:
        counts = ", ".join(f"{r.value} {n}" for r, n in sorted(feed.rejected.items(), key=lambda x: x[0].value))
        print(f"gem-bag-infer: {bag.name}: rejected input: {counts}"
              + (f" ({feed.resets} history resets)" if feed.resets else ""), file=sys.stderr)
    report = None
    if scored:
        report = EvalReport(occ_metrics, plan_metrics, scored, True, "GEM (bag)").to_dict()
    return out_dir / f"{bag.name}_gem", count, report


def plan_message(now_ns: int, poses: np.ndarray) -> Any:
    """nav_msgs/Path of the plan as gem_node publishes it: poses [K + 1, 3] (x, y, yaw) at t = 0, dt, ..., K·dt
    (:func:`gem_core.streaming.plan_poses`), every pose stamped at the observation, frame base_link."""
    poses = np.asarray(poses, dtype=np.float64)
    positions = np.column_stack([poses[:, :2], np.zeros(len(poses))])
    half = poses[:, 2] / 2
    q_wxyz = np.column_stack([np.cos(half), np.zeros(len(poses)), np.zeros(len(poses)), np.sin(half)])
    return m.path(now_ns, BASE_FRAME, positions, q_wxyz)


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
    p.add_argument("--encoder-runtime", choices=ENCODER_RUNTIMES, default="auto",
                   help="what runs the image encoder (default %(default)s: ONNX Runtime on CPUs without AMX for a "
                        "float32 encoder, else PyTorch; as gem_node's parameter encoder_runtime)")
    p.add_argument("--splat-min-alpha", type=float, default=0.0, metavar="A",
                   help="splat approximation of the written clouds (default 0: exact); gem_node's parameter "
                        "splat_min_alpha defaults to 0.05: pass that to get its clouds bit for bit")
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
        if args.checkpoint is None:
            warnings.warn("no --checkpoint: running a randomly initialised GEM (the forecasts are meaningless)",
                          stacklevel=1)
        engine = StreamingEngine.load(cfg, str(args.checkpoint or ""), args.device, args.encoder_precision,
                                      grid=OCC3D_GRID, encoder_runtime=args.encoder_runtime)
        if not 0.0 <= args.splat_min_alpha < 0.5:
            raise ValueError(f"--splat-min-alpha must be in [0, 0.5), got {args.splat_min_alpha}")
        opts = InferOptions(tuple(args.horizons), args.min_probability, args.max_inferences, not args.quiet,
                            splat_min_alpha=args.splat_min_alpha)
        occ3d = Occ3DLocator(args.occ3d_root) if args.occ3d_root is not None else None
        path, count, report = run_inference(args.bag, args.out, engine, opts, args.overwrite, occ3d)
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
