"""``make demo``: GEM forecasting a scene end to end, on this machine, with no nuScenes, GPU or download.

    python -m gem_tools.demo --out out/demo [--checkpoint PATH] [--bag PATH] [--publish-images docs/images]

Steps (every ROS piece is a real process on a private, localhost-only graph):

1. ``gem_node`` starts (subprocess, ``ROS_DOMAIN_ID`` random in 100..230) with the shipped model
   ``models/gem_small_synth.pt`` (the node's default, see :func:`gem_ros.params.shipped_checkpoint`) or
   ``--checkpoint``; the demo waits until it subscribes to the cameras and offers ``~/query_occupancy``.
2. ``gem-replay`` (subprocess) plays the sample bag (``bags/sample/synth_sample``, ``make sample``) into it
   at ``--rate`` (slower than real time, so that a 2-core CPU keeps up; the node skips keyframes when
   inference lags, which the summary shows).
3. A recorder node keeps every forecast (``~/occupancy/t0500ms`` ... ``t3000ms``, ``~/plan``,
   ``~/gaussians``), the bag's ``/odom`` and the node's ``/diagnostics``. The bag's ``/occ3d/ground_truth``
   is read from the bag file, not played: its ~5 MB clouds, published at the keyframe instants, made the
   node lose camera frames (and so keyframes) on a loaded 2-core machine.
4. After the bag, ``~/query_occupancy`` is called at t = 0.8, 1.37 and 2.6 s on the node's latest world.
5. ``<out>/`` receives the pictures and the numbers (see :data:`OUTPUT_FILES`): forecast vs ground truth
   per horizon (ground truth = the ``/occ3d/ground_truth`` stamped observation + t, in the ego frame at that
   time: each cloud, published in base_link at the observation, is moved there through the recorded odometry,
   :func:`in_forecast_frames`; scored in the camera-visible voxels that the published grid covers), the
   Gaussian primitives with velocity arrows, the plan over the forecast, the service answers, ``summary.md``
   and ``metrics.json``.

The picture and scoring functions (the first half of this module) need no ROS graph and are tested in
``tests/test_demo.py``. Exit status: 0 = done; 1 = the demo failed (the message says why: the node died,
no forecast arrived in time, the bag is missing, ...).
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from gem_core import visualize as vis
from gem_core.classes import DYNAMIC_CLASSES, FREE
from gem_core.config import FORECAST_HORIZONS, OCC3D_GRID, GridConfig
from gem_core.data.occ3d import GT_MATCH_NS, dense_ground_truth, dense_labels
from gem_core.geometry import yaw_from_quat_wxyz
from gem_core.ingest.sync import NS
from gem_core.sensors import CAMERA_CHANNELS
from gem_core.metrics import OccupancyMetrics, confusion_matrix, geometry_iou, mean_iou
from gem_ros.topics import OCC3D_GT_TOPIC, ODOM_TOPIC, camera_info_topic, horizon_topic_suffix, occupancy_topic

REPO = Path(__file__).resolve().parents[1]
DEFAULT_BAG = REPO / "bags" / "sample" / "synth_sample"
QUERY_TIMES: tuple[float, ...] = (0.8, 1.37, 2.6)

OUTPUT_FILES: dict[str, str] = {
    "forecast_tNNNNms.png": "forecast (left) vs ground truth (right) at each horizon, camera-visible voxels, "
                            "caption with t and that picture's IoU / mIoU",
    "gaussians.png": "the Gaussian primitives of the world (1-sigma footprints coloured by class, arrows = "
                     "object velocity over 1 s) over the observed ground truth",
    "plan.png": "the planned path (green) and the true ego path (white dots) over the 3 s forecast",
    "queries.png": "~/query_occupancy answers at t = 0.8, 1.37, 2.6 s on the latest world, with latency",
    "summary.md": "the metrics as a table (per-horizon IoU / mIoU, keyframes forecast, query latency)",
    "metrics.json": "the same numbers for machines",
}
PUBLISHED_IMAGES = ("forecast_t1000ms.png", "forecast_t3000ms.png", "gaussians.png", "plan.png", "queries.png")
"""The pictures ``--publish-images`` copies (the README shows them)."""


class DemoError(RuntimeError):
    """The demo cannot go on; the message says why (printed, exit status 1)."""


# =============================================================================================== scoring
def score_pair(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """(geometry IoU, mIoU) of one forecast against its ground truth, counting the voxels in ``mask``."""
    conf = confusion_matrix(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(mask))
    return geometry_iou(conf), mean_iou(conf)


def match_stamp(stamps: Sequence[int], target_ns: int, tolerance_ns: int = GT_MATCH_NS) -> int | None:
    """The stamp in ``stamps`` nearest to ``target_ns`` if within ``tolerance_ns``, else None."""
    if not len(stamps):
        return None
    best = min(stamps, key=lambda s: abs(int(s) - target_ns))
    return int(best) if abs(int(best) - target_ns) <= tolerance_ns else None


@dataclass
class Forecast:
    """What the node published for one observation (decoded)."""

    observation_ns: int
    clouds: dict[float, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # t -> (xyz [P,3], labels [P])
    plan: np.ndarray | None = None           # [K + 1, 3] (x, y, yaw), t = 0, dt, ..., horizon
    gaussians: dict[str, np.ndarray] | None = None  # bags.messages.parse_gaussian_world arrays
    # t -> [X, Y, Z] bool: voxels (of the grid the cloud is given in) that the published grid covers; none = all
    coverage: dict[float, np.ndarray] = field(default_factory=dict)


@dataclass
class HorizonScore:
    """Scores of one horizon over every forecast that has its ground truth."""

    horizon: float
    pairs: int
    iou: float
    miou: float
    copy_last_iou: float
    copy_last_miou: float


def score_forecasts(forecasts: Sequence[Forecast], truth: dict[int, tuple[np.ndarray, np.ndarray]],
                    horizons: Sequence[float] = FORECAST_HORIZONS,
                    grid: GridConfig = OCC3D_GRID) -> list[HorizonScore]:
    """Dataset-style IoU / mIoU per horizon (confusion matrices summed over every forecast, camera mask on, and
    where a forecast gives one, only the voxels its published grid covers), and the copy-last baseline (the ground truth at the observation, copied to the future) on the same pairs.

    Args:
        forecasts: the decoded forecasts.
        truth: GT stamp ns -> (labels, camera mask), from :func:`dense_ground_truth`.
    """
    k = len(horizons)
    model, copy_last = OccupancyMetrics(k), OccupancyMetrics(k)
    pairs = [0] * k
    stamps = sorted(truth)
    for fc in forecasts:
        now = match_stamp(stamps, fc.observation_ns)
        for i, h in enumerate(horizons):
            gt_ns = match_stamp(stamps, fc.observation_ns + int(round(h * NS)))
            if gt_ns is None or h not in fc.clouds:
                continue
            gt, mask = truth[gt_ns]
            xyz, labels = fc.clouds[h]
            if h in fc.coverage:  # only where the published grid reaches (copy-last scored on the same voxels)
                mask = mask & fc.coverage[h]
            g, m = torch.from_numpy(gt), torch.from_numpy(mask)
            model.update(torch.from_numpy(dense_labels(xyz, labels, grid)), g, m, step=i)
            if now is not None:
                copy_last.update(torch.from_numpy(truth[now][0]), g, m, step=i)
            pairs[i] += 1
    out = []
    for i, h in enumerate(horizons):
        cm, cc = model.confusion[i], copy_last.confusion[i]
        out.append(HorizonScore(h, pairs[i], geometry_iou(cm), mean_iou(cm), geometry_iou(cc), mean_iou(cc)))
    return out


def plan_l2(plan: np.ndarray, true_xy: np.ndarray) -> list[float]:
    """L2 distance (m) between planned and true ego positions, per step (both [K, 2+], same times)."""
    n = min(len(plan), len(true_xy))
    return [float(np.hypot(*(plan[i, :2] - true_xy[i, :2]))) for i in range(n)]


# ============================================================================================== pictures
def hstack(images: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images side by side (padded to the tallest), ``gap`` dark pixels between them."""
    height = max(im.shape[0] for im in images)
    parts = []
    for n, im in enumerate(images):
        if im.shape[0] < height:
            im = np.concatenate([im, np.full((height - im.shape[0], im.shape[1], 3), 40, np.uint8)], 0)
        parts.append(im)
        if n + 1 < len(images):
            parts.append(np.full((height, gap, 3), 40, np.uint8))
    return np.concatenate(parts, axis=1)


def save_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB picture as a maximally compressed PNG (the README's copies stay small)."""
    import cv2

    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise DemoError(f"could not write {path}")


def _fmt(x: float) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def crop_to(labels: np.ndarray, grid: GridConfig, half_extent: float) -> tuple[np.ndarray, GridConfig]:
    """The central ``[-half_extent, half_extent]`` m (x and y) of a label grid: (labels [X', Y', Z], its grid)."""
    sub = GridConfig(x_range=(-half_extent, half_extent), y_range=(-half_extent, half_extent),
                     z_range=grid.z_range, voxel_size=grid.voxel_size)
    i0 = int(round((-half_extent - grid.x_range[0]) / grid.voxel_size))
    j0 = int(round((-half_extent - grid.y_range[0]) / grid.voxel_size))
    nx, ny, _ = sub.shape
    if i0 < 0 or j0 < 0 or i0 + nx > grid.shape[0] or j0 + ny > grid.shape[1]:
        raise ValueError(f"half_extent {half_extent} m does not fit inside the grid {grid}")
    return labels[i0:i0 + nx, j0:j0 + ny], sub


def bev_seen(labels: np.ndarray, mask: np.ndarray, grid: GridConfig = OCC3D_GRID, scale: int = 2) -> np.ndarray:
    """Top-down picture: camera-visible voxels (``mask``) in full colour, the rest dimmed to 35 %."""
    dim = (vis.bev_from_labels(labels, grid, scale).astype(np.float32) * 0.35).astype(np.uint8)
    seen = vis.bev_from_labels(labels, grid, scale, mask)
    empty = np.all(seen == vis.bev_from_labels(np.full(grid.shape, FREE), grid, scale), axis=-1)
    seen[empty] = dim[empty]
    return seen


def forecast_picture(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, t: float, grid: GridConfig = OCC3D_GRID,
                     scale: int = 2, title: str = "") -> tuple[np.ndarray, float, float]:
    """Forecast (left) vs ground truth (right) with a legend; the camera-visible voxels (the scored ones) in
    full colour, the others dimmed.

    Args:
        pred, gt: [X, Y, Z] int labels; mask: [X, Y, Z] bool camera mask; t: s after the observation.

    Returns:
        (RGB image, IoU, mIoU of this pair).
    """
    iou, miou = score_pair(pred, gt, mask)
    left = vis.caption(vis.draw_path(bev_seen(pred, mask, grid, scale), np.zeros((0, 2)), grid, scale),
                       f"GEM forecast  t = +{t:.2f} s")
    right = vis.caption(vis.draw_path(bev_seen(gt, mask, grid, scale), np.zeros((0, 2)), grid, scale),
                        "ground truth (dimmed: not camera-visible)")
    body = hstack([left, right, vis.legend(left.shape[0])])
    head = f"t = {t:.2f} s   IoU {_fmt(iou)}   mIoU {_fmt(miou)}" + (f"   {title}" if title else "")
    return vis.caption(body, head), iou, miou


def gaussians_picture(world: dict[str, np.ndarray], background: np.ndarray | None, grid: GridConfig = OCC3D_GRID,
                      scale: int = 3, max_primitives: int = 400, min_opacity: float = 0.1,
                      half_extent: float | None = 24.0) -> np.ndarray:
    """The world's primitives: 1σ footprints coloured by their most likely non-free class, white arrows =
    object velocity α·v_dyn over 1 s (the ego-motion part v_ego is left out: it moves the whole scene).
    Dynamic-class primitives are always drawn first; the most opaque others fill up to ``max_primitives``.

    Args:
        world: arrays of ``bags.messages.parse_gaussian_world`` (means [Q, 3], scales, rotations (w, x, y, z),
            opacity [Q], alpha [Q], vel_dyn [Q, 3], class_probs [Q, C]).
        background: optional [X, Y, Z] labels on ``grid`` drawn dimmed underneath (e.g. the observed GT).
        max_primitives: the most opaque ones drawn (of those inside the picture).
        half_extent: show only the central +-half_extent m (x and y) at ``scale``; None = the whole grid.
    """
    if half_extent is not None:
        if background is not None:
            background, grid = crop_to(background, grid, half_extent)
        else:
            grid = crop_to(np.full(grid.shape, FREE), grid, half_extent)[1]
    if background is not None:
        img = (vis.bev_from_labels(background, grid, scale).astype(np.float32) * 0.35).astype(np.uint8)
    else:
        img = np.full((grid.shape[1] * scale, grid.shape[0] * scale, 3), 24, np.uint8)
    opacity = world["opacity"]
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    mu = world["means"]
    inside = (mu[:, 0] >= x0) & (mu[:, 0] < x1) & (mu[:, 1] >= y0) & (mu[:, 1] < y1) & (opacity >= min_opacity)
    probs = world["class_probs"].copy()
    probs[:, FREE] = -1.0
    all_labels = probs.argmax(1)
    order = np.flatnonzero(inside)
    # dynamic-class primitives (cars, pedestrians, ...) first, then the most opaque others
    dynamic = np.isin(all_labels[order], DYNAMIC_CLASSES)
    order = order[np.lexsort((-opacity[order], ~dynamic))][:max_primitives]
    labels = all_labels[order]
    velocity = world["alpha"][order, None] * world["vel_dyn"][order]
    vis.draw_gaussians(img, world["means"][order], world["scales"][order], yaw_from_quat_wxyz(world["rotations"][order]),
                       labels, velocity, grid, scale)
    vis.draw_path(img, np.zeros((0, 2)), grid, scale)
    moving = int((np.hypot(velocity[:, 0], velocity[:, 1]) > 0.3).sum())
    return vis.caption(hstack([img, vis.legend(img.shape[0])]),
                       f"{len(order)}/{len(opacity)} Gaussians, +-{x1:.0f} m; {moving} moving (arrow = 1 s)")


def plan_picture(pred: np.ndarray, plan: np.ndarray, true_xy: np.ndarray | None, horizon: float,
                 grid: GridConfig = OCC3D_GRID, scale: int = 4, l2: Sequence[float] = (),
                 half_extent: float | None = 24.0) -> np.ndarray:
    """The planned path (green, [K, 2+] m from t = frame_dt) over the forecast at ``horizon`` (labels [X, Y, Z]
    on ``grid``); the true ego positions ([K, 2] m, same times) as white dots; the central +-half_extent m."""
    if half_extent is not None:
        pred, grid = crop_to(pred, grid, half_extent)
    img = vis.bev_from_labels(pred, grid, scale)
    vis.draw_path(img, plan[:, :2], grid, scale)
    if true_xy is not None and len(true_xy):
        vis.draw_points(img, np.asarray(true_xy)[:, :2], grid, scale, radius=3)
    text = f"plan (green) over the forecast at t = +{horizon:.1f} s; true ego path: white dots"
    if len(l2):
        text += f"; L2 at {0.5 * len(l2):.1f} s {l2[-1]:.2f} m"
    return vis.caption(hstack([img, vis.legend(img.shape[0])]), text)


def queries_picture(answers: Sequence[dict[str, Any]], grid: GridConfig = OCC3D_GRID, scale: int = 2) -> np.ndarray:
    """One panel per service answer: its occupancy and planned pose; caption t and latency.

    Args:
        answers: dicts with ``t`` (s), ``latency_ms``, ``xyz`` [P, 3], ``labels`` [P], ``pose`` (x, y, yaw).
    """
    panels = []
    for a in answers:
        img = vis.bev_from_points(a["xyz"], a["labels"], grid, scale)
        x, y, yaw = a["pose"]
        ahead = [x + 2.0 * math.cos(yaw), y + 2.0 * math.sin(yaw)]
        vis.draw_path(img, np.array([[x, y], ahead]), grid, scale, colour=(0, 255, 0))
        panels.append(vis.caption(img, f"query t = {a['t']:.2f} s  ({a['latency_ms']:.0f} ms, "
                                       f"{len(a['labels'])} voxels)"))
    return vis.caption(hstack(panels + [vis.legend(panels[0].shape[0])]),
                       "~/query_occupancy on the latest world: occupancy and planned pose (green) at any t")


# ============================================================================================== summary
def summarise(scores: Sequence[HorizonScore], queries: Sequence[dict[str, Any]], info: dict[str, Any]) -> dict:
    """The metrics.json content (NaN -> None)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float) and math.isnan(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        return v

    per_h = {f"{s.horizon:.1f}": {"pairs": s.pairs, "iou": s.iou, "miou": s.miou, "copy_last_iou": s.copy_last_iou,
                                  "copy_last_miou": s.copy_last_miou} for s in scores}
    lat = [q["latency_ms"] for q in queries]
    return clean({
        **info,
        "camera_mask": True,
        "horizons": per_h,
        "queries": [{k: q[k] for k in ("t", "latency_ms", "success", "message", "voxels", "pose")} for q in queries],
        "query_latency_ms": {"mean": float(np.mean(lat)) if lat else math.nan,
                             "max": float(np.max(lat)) if lat else math.nan},
    })


def summary_markdown(metrics: dict) -> str:
    """summary.md: the numbers of :func:`summarise` as tables."""
    f = lambda v: "n/a" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))  # noqa: E731
    lines = [
        "# GEM demo summary", "",
        f"- model: `{metrics.get('checkpoint', '?')}`",
        f"- bag: `{metrics.get('bag', '?')}` ({metrics.get('bag_keyframes', '?')} keyframes, replayed at rate "
        f"{metrics.get('rate', '?')})",
        f"- keyframes forecast by the node: **{metrics.get('keyframes_forecast', '?')}** "
        f"(of {metrics.get('keyframes_possible', '?')} with 2 s of history; the node skips keyframes while it "
        f"is busy)",
        f"- node inference latency (frame complete -> outputs published, mean of the last 50): "
        f"{f(metrics.get('node_mean_latency_ms'))} ms; inputs the node dropped: "
        f"{metrics.get('node_rejected') or 'none'}",
        f"- wall time of the demo: {f(metrics.get('wall_time_s'))} s", "",
        "## Occupancy forecast vs ground truth (camera-visible voxels, summed over all forecasts)", "",
        "| t (s) | pairs | IoU | mIoU | copy-last IoU | copy-last mIoU |", "|---|---|---|---|---|---|",
    ]
    for h, s in metrics["horizons"].items():
        lines.append(f"| {h} | {s['pairs']} | {f(s['iou'])} | {f(s['miou'])} | {f(s['copy_last_iou'])} | "
                     f"{f(s['copy_last_miou'])} |")
    lines += ["", "Copy-last = the ground truth at the observation copied to every future time (no motion).", "",
              "## Query service on the latest world", "", "| t (s) | latency (ms) | voxels | planned (x, y, yaw) |",
              "|---|---|---|---|"]
    for q in metrics["queries"]:
        pose = ", ".join(f"{v:.2f}" for v in q["pose"]) if q["pose"] else ""
        lines.append(f"| {q['t']} | {f(q['latency_ms'])} | {q['voxels']} | {pose} |")
    if metrics.get("plan_l2_m"):
        lines += ["", "Plan L2 to the true ego path (m), per 0.5 s step, mean over forecasts: "
                  + ", ".join(f(v) for v in metrics["plan_l2_m"])]
    return "\n".join(lines) + "\n"


# ================================================================================== the live ROS graph
def _tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


class Processes:
    """Subprocesses of the demo, each in its own session; all stopped (SIGINT, then SIGKILL) on close/exit."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: dict[str, tuple[subprocess.Popen, Path]] = {}
        atexit.register(self.close)

    def start(self, name: str, cmd: list[str], env: dict[str, str]) -> subprocess.Popen:
        log = self.log_dir / f"{name}.log"
        with open(log, "w") as fh:
            proc = subprocess.Popen(cmd, cwd=str(REPO), env=env, stdout=fh, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        self.procs[name] = (proc, log)
        return proc

    def check_alive(self, name: str) -> None:
        proc, log = self.procs[name]
        if proc.poll() is not None:
            raise DemoError(f"{name} exited with code {proc.returncode}; the end of its log {log}:\n{_tail(log)}")

    def check_not_failed(self, name: str) -> None:
        """Raise DemoError if the process exited with a non-zero code (a clean exit is fine)."""
        proc, log = self.procs[name]
        if proc.poll() not in (None, 0):
            raise DemoError(f"{name} failed with exit code {proc.returncode}; the end of its log {log}:\n{_tail(log)}")

    def stop(self, name: str, timeout: float = 10.0) -> None:
        proc, _ = self.procs[name]
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGINT)
                proc.wait(timeout=timeout)
            except (subprocess.TimeoutExpired, ProcessLookupError):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=5.0)

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)


class Recorder:
    """A node in its own rclpy context: keeps the node's outputs and the bag's ground truth and odometry."""

    def __init__(self, domain_id: int, node_name: str = "gem_node") -> None:
        import rclpy
        from gem_msgs.msg import GaussianWorld
        from gem_msgs.srv import QueryOccupancy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry, Path as PathMsg
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import PointCloud2


        self.rclpy = rclpy
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("gem_demo_recorder", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.messages: dict[str, list[Any]] = {}
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        ns = f"/{node_name}"
        self.cloud_topics = {h: occupancy_topic(h, ns) for h in FORECAST_HORIZONS}
        self.plan_topic, self.world_topic = f"{ns}/plan", f"{ns}/gaussians"
        self.odom_topic = ODOM_TOPIC
        subs = [(PointCloud2, t) for t in self.cloud_topics.values()] + [
            (PathMsg, self.plan_topic), (GaussianWorld, self.world_topic), (Odometry, ODOM_TOPIC),
            (DiagnosticArray, "/diagnostics")]
        for msg_type, topic in subs:
            self.messages[topic] = []
            self.node.create_subscription(msg_type, topic, lambda m, t=topic: self._store(t, m), qos)
        self.client = self.node.create_client(QueryOccupancy, f"{ns}/query_occupancy")
        self.srv_type = QueryOccupancy
        self._stop = False
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()

    def prime_camera_info(self, bag: Path, timeout: float = 10.0) -> int:
        """Publish each camera's first CameraInfo of ``bag`` (raw CDR bytes) once the node listens.

        The converter writes a camera's CameraInfo right after its image, so without this the node could not
        use the bag's first frame and its keyframes would sit one camera frame (83 ms) after the ground
        truth's. Returns the number of CameraInfo topics primed.
        """
        from rosbags.highlevel import AnyReader
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo

        from bags.typestore import bag_typestore

        first: dict[str, bytes] = {}
        with AnyReader([bag], default_typestore=bag_typestore()) as reader:
            topics = {camera_info_topic(c) for c in CAMERA_CHANNELS}
            conns = [c for c in reader.connections if c.topic in topics]
            for conn, _, raw in reader.messages(connections=conns):
                first.setdefault(conn.topic, bytes(raw))
                if len(first) == len(conns):
                    break
        pubs = {t: self.node.create_publisher(CameraInfo, t, qos_profile_sensor_data) for t in first}
        deadline = time.monotonic() + timeout
        while not all(p.get_subscription_count() for p in pubs.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
        for _ in range(3):
            for t, p in pubs.items():
                p.publish(first[t])
            time.sleep(0.1)
        return len(pubs)

    def node_diagnostics(self) -> dict[str, str]:
        """Key/values of the node's last "gem_node: pipeline" diagnostics status (empty if none arrived)."""
        with self.lock:
            msgs = list(self.messages["/diagnostics"])
        for msg in reversed(msgs):
            for status in msg.status:
                if status.name == "gem_node: pipeline":
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def _store(self, topic: str, msg: Any) -> None:
        with self.lock:
            self.messages[topic].append(msg)

    def _spin(self) -> None:
        while not self._stop and self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.messages[topic])

    def query(self, t: float, timeout: float = 30.0) -> tuple[Any, float]:
        """Call ~/query_occupancy at t s after the latest observation; (response, latency ms)."""
        req = self.srv_type.Request()
        req.time_from_observation = float(t)
        start = time.perf_counter()
        future = self.client.call_async(req)
        deadline = time.monotonic() + timeout
        while not future.done():
            if time.monotonic() > deadline:
                raise DemoError(f"~/query_occupancy did not answer within {timeout} s (t = {t})")
            time.sleep(0.002)
        return future.result(), (time.perf_counter() - start) * 1e3

    def close(self) -> None:
        self._stop = True
        self._spinner.join(timeout=2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.context)


def _wait(predicate, timeout: float, what: str, procs: Processes, alive: Sequence[str] = ("gem_node",),
          period: float = 0.1) -> None:
    """Poll ``predicate`` until true; DemoError when a process in ``alive`` exits, one of the others fails, or
    ``timeout`` s pass."""
    deadline = time.monotonic() + timeout
    while not predicate():
        for name in procs.procs:
            (procs.check_alive if name in alive else procs.check_not_failed)(name)
        if time.monotonic() > deadline:
            raise DemoError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(period)


def decode_forecasts(rec: Recorder) -> list[Forecast]:
    """Group the recorded outputs by observation stamp (clouds, plan, Gaussian world)."""
    from bags.messages import parse_gaussian_world
    from gem_ros.conversions import read_occupancy_cloud, stamp_to_ns

    out: dict[int, Forecast] = {}
    for h, topic in rec.cloud_topics.items():
        for msg in rec.messages[topic]:
            ns = stamp_to_ns(msg.header.stamp)
            cloud = read_occupancy_cloud(msg)
            out.setdefault(ns, Forecast(ns)).clouds[h] = (cloud["xyz"], cloud["label"].astype(np.int64))
    for msg in rec.messages[rec.plan_topic]:
        ns = stamp_to_ns(msg.header.stamp)
        poses = [(p.pose.position.x, p.pose.position.y,
                  2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w)) for p in msg.poses]
        out.setdefault(ns, Forecast(ns)).plan = np.array(poses, dtype=np.float64).reshape(-1, 3)
    for msg in rec.messages[rec.world_topic]:
        ns = stamp_to_ns(msg.header.stamp)
        out.setdefault(ns, Forecast(ns)).gaussians = parse_gaussian_world(msg)
    return [out[k] for k in sorted(out)]


def in_forecast_frames(forecasts: Sequence[Forecast], odom: list[tuple[int, np.ndarray]],
                       grid: GridConfig = OCC3D_GRID, tolerance_ns: int = 60_000_000) -> list[Forecast]:
    """The forecasts with each cloud moved from the frame its header names (base_link at the observation) into
    the ego frame at observation + t, where Occ3D's forecasting ground truth lives, through the odometry poses
    at both stamps (scoring converts, the messages don't). A cloud without both poses is left out.

    Each voxel is moved as 2 x 2 x 2 sub-voxel points (a rotated grid otherwise leaves holes), and
    ``coverage[t]`` marks the voxels of the ground truth's grid whose centre lies inside the published grid
    box (the region the cloud speaks for: the rest of the future grid was never splatted).

    Args:
        forecasts: decoded forecasts (clouds in base_link at the observation, splatted in ``grid``).
        odom: [(stamp ns, [4, 4] base -> odom)], sorted (:func:`decode_odometry`).
    """
    stamps = [s for s, _ in odom]
    poses = dict(odom)
    quarter = grid.voxel_size / 4
    sub = np.array([[dx, dy, dz] for dx in (-quarter, quarter) for dy in (-quarter, quarter)
                    for dz in (-quarter, quarter)])                                     # [8, 3] m
    centres = voxel_centres_np(grid)                                                    # [X, Y, Z, 3]
    lo, hi = np.array([grid.x_range[0], grid.y_range[0], grid.z_range[0]]), \
        np.array([grid.x_range[1], grid.y_range[1], grid.z_range[1]])
    out = []
    for fc in forecasts:
        now = match_stamp(stamps, fc.observation_ns, tolerance_ns)
        moved = Forecast(fc.observation_ns, plan=fc.plan, gaussians=fc.gaussians)
        for h, (xyz, labels) in fc.clouds.items():
            later = match_stamp(stamps, fc.observation_ns + int(round(h * NS)), tolerance_ns)
            if now is None or later is None:
                continue
            tf = np.linalg.inv(poses[later]) @ poses[now]              # ego at observation -> ego at obs + t
            pts = (np.asarray(xyz, np.float64)[:, None, :] + sub).reshape(-1, 3)
            moved.clouds[h] = ((pts @ tf[:3, :3].T + tf[:3, 3]).astype(np.float32), np.repeat(labels, len(sub)))
            back = np.linalg.inv(tf)
            seen_from_obs = centres @ back[:3, :3].T + back[:3, 3]
            moved.coverage[h] = np.all((seen_from_obs >= lo) & (seen_from_obs < hi), axis=-1)
        out.append(moved)
    return out


def voxel_centres_np(grid: GridConfig) -> np.ndarray:
    """[X, Y, Z, 3] float64 voxel centres of ``grid``, metres."""
    axes = [lo + (np.arange(n) + 0.5) * grid.voxel_size
            for (lo, _), n in zip((grid.x_range, grid.y_range, grid.z_range), grid.shape)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def decode_odometry(rec: Recorder) -> list[tuple[int, np.ndarray]]:
    """[(odom stamp ns, [4, 4] base -> odom)] of the recorded /odom, sorted by stamp."""
    from gem_ros.conversions import odometry_to_pose, stamp_to_ns

    return sorted(((stamp_to_ns(m.header.stamp), odometry_to_pose(m)) for m in rec.messages[rec.odom_topic]),
                  key=lambda x: x[0])


def read_ground_truth(bag: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """GT header stamp ns -> (labels, camera mask) of every ``/occ3d/ground_truth`` message in ``bag``."""
    from rosbags.highlevel import AnyReader

    from bags.messages import parse_pointcloud2, stamp_to_ns
    from bags.typestore import bag_typestore

    out = {}
    with AnyReader([bag], default_typestore=bag_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic == OCC3D_GT_TOPIC]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            out[stamp_to_ns(msg.header.stamp)] = dense_ground_truth(parse_pointcloud2(msg))
    return out


def replay_topics(bag: Path) -> list[str]:
    """The bag's topics minus /occ3d/ground_truth (which the demo reads from the file instead)."""
    import yaml


    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return [t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]
            if t["topic_metadata"]["name"] != OCC3D_GT_TOPIC]


def true_path(odom: list[tuple[int, np.ndarray]], now_ns: int, times: Sequence[float]) -> np.ndarray | None:
    """True ego (x, y) at now + t for each t, in the ego frame at ``now`` (None when odometry is missing)."""
    stamps = [s for s, _ in odom]
    base = match_stamp(stamps, now_ns, 60_000_000)
    if base is None:
        return None
    inv = np.linalg.inv(odom[stamps.index(base)][1])
    out = []
    for t in times:
        s = match_stamp(stamps, now_ns + int(round(t * NS)), 60_000_000)
        if s is None:
            return None
        out.append((inv @ odom[stamps.index(s)][1])[:2, 3])
    return np.array(out)


def bag_info(bag: Path) -> tuple[int, float]:
    """(number of /occ3d/ground_truth messages = keyframes, duration s) from the bag's metadata.yaml."""
    import yaml

    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    duration = float(meta["duration"]["nanoseconds"]) / NS
    for t in meta["topics_with_message_count"]:
        if t["topic_metadata"]["name"] == "/occ3d/ground_truth":
            return int(t["message_count"]), duration
    return 0, duration


def run(args: argparse.Namespace) -> dict:
    """The whole demo; returns metrics.json's content. Raises DemoError."""
    from gem_tools.harness import private_domain_id, ros_env
    from gem_ros.params import shipped_checkpoint

    started = time.monotonic()
    bag = Path(args.bag)
    if not (bag / "metadata.yaml").is_file():
        raise DemoError(f"sample bag {bag} not found (no metadata.yaml): run `make sample` "
                        f"(python -m bags.make_sample --out {DEFAULT_BAG.relative_to(REPO)})")
    keyframes, duration = bag_info(bag)
    if duration < 5.0 + 1e-3 or not keyframes:
        raise DemoError(f"bag {bag} is {duration:.1f} s long with {keyframes} ground-truth keyframes; the demo needs "
                        f">= 5 s (2 s of history + 3 s of forecast) and /occ3d/ground_truth: regenerate it with "
                        f"`make sample`")
    if args.checkpoint:
        checkpoint = Path(args.checkpoint)
        if not checkpoint.is_file():
            raise DemoError(f"--checkpoint {checkpoint} does not exist")
    else:
        found = shipped_checkpoint()
        if found is None:
            raise DemoError("no shipped model models/gem_small_synth.pt (and no --checkpoint): the demo would show "
                            "a randomly initialised GEM; pass --checkpoint PATH")
        checkpoint = found
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.png"):
        old.unlink()
    log_dir = out / "logs"
    log_dir.mkdir(exist_ok=True)
    domain = private_domain_id()
    env = ros_env(domain)
    print(f"gem-demo: ROS_DOMAIN_ID={domain} (localhost only), model {checkpoint}, bag {bag}", flush=True)

    procs = Processes(log_dir)
    rec: Recorder | None = None
    try:
        # The demo queries the latest world after the bag has ended, on purpose: allow that world's age.
        node_args = ["-p", f"num_threads:={args.threads}", "-p", "max_world_age:=600.0"]
        if args.checkpoint:  # else the node finds the shipped model itself (its default)
            node_args += ["-p", f"checkpoint:={checkpoint.resolve()}"]
        procs.start("gem_node", [sys.executable, "-m", "gem_ros.node", "--ros-args", *node_args], env)
        rec = Recorder(domain)
        t0 = time.monotonic()
        _wait(lambda: rec.client.service_is_ready(), args.node_timeout, "gem_node to start (~/query_occupancy)",
              procs)
        _wait(lambda: all(rec.node.count_publishers(t) for t in [rec.plan_topic, rec.world_topic,
                                                                 *rec.cloud_topics.values()]),
              20.0, "the recorder to discover gem_node's outputs", procs)
        if "RANDOMLY INITIALISED" in (log_dir / "gem_node.log").read_text(errors="replace"):
            raise DemoError(f"gem_node runs a randomly initialised model instead of {checkpoint} (see its log)")
        print(f"gem-demo: gem_node ready in {time.monotonic() - t0:.1f} s; replaying at rate {args.rate}", flush=True)
        rec.prime_camera_info(bag)

        replay = shutil.which("gem-replay")
        cmd = [replay] if replay else [sys.executable, "-m", "bags.replay"]
        t_replay = time.monotonic()
        procs.start("gem_replay", cmd + [str(bag), "--rate", str(args.rate), "--reliable", "--delay", "3.0",
                                      "--topics", *replay_topics(bag)], env)
        first_timeout = args.forecast_timeout + 2.0 / args.rate + 3.0
        _wait(lambda: rec.count(rec.plan_topic) > 0, first_timeout, "the first forecast (~/plan)", procs)
        print(f"gem-demo: first forecast {time.monotonic() - t_replay:.1f} s after the replay started", flush=True)
        duration = bag_info(bag)[1] / args.rate + 30.0
        _wait(lambda: procs.procs["gem_replay"][0].poll() is not None, duration, "gem-replay to finish", procs)
        procs.check_not_failed("gem_replay")
        # the node may still be inferring on the last keyframes: wait until its outputs settle
        last, since = rec.count(rec.plan_topic), time.monotonic()
        settle_deadline = time.monotonic() + 30.0
        while time.monotonic() - since < 4.0 and time.monotonic() < settle_deadline:
            procs.check_alive("gem_node")
            time.sleep(0.2)
            if rec.count(rec.plan_topic) != last:
                last, since = rec.count(rec.plan_topic), time.monotonic()
        print(f"gem-demo: {last} forecasts received; querying the latest world", flush=True)

        from gem_ros.conversions import read_occupancy_cloud
        queries = []
        for t in QUERY_TIMES:
            resp, ms = rec.query(t)
            if not resp.success:
                raise DemoError(f"~/query_occupancy at t = {t} s failed: {resp.message}")
            cloud = read_occupancy_cloud(resp.occupancy)
            p = resp.planned_pose.pose
            pose = [p.position.x, p.position.y, 2 * math.atan2(p.orientation.z, p.orientation.w)]
            queries.append({"t": t, "latency_ms": ms, "success": bool(resp.success), "message": resp.message,
                            "voxels": int(len(cloud["label"])), "pose": pose, "xyz": cloud["xyz"],
                            "labels": cloud["label"].astype(np.int64)})
        time.sleep(1.2)  # one more /diagnostics period
        diagnostics = rec.node_diagnostics()
        with rec.lock:
            forecasts = decode_forecasts(rec)
            odom = decode_odometry(rec)
    finally:
        procs.close()
        if rec is not None:
            rec.close()

    truth = read_ground_truth(bag)
    print(f"gem-demo: scoring {len(forecasts)} forecasts against {len(truth)} ground-truth keyframes", flush=True)
    if not truth:
        raise DemoError(f"bag {bag} holds no /occ3d/ground_truth message to score against")
    scored = in_forecast_frames(forecasts, odom)
    scores = score_forecasts(scored, truth)
    metrics_info = write_pictures(out, forecasts, truth, odom, queries, scored)
    n_kf = bag_info(bag)[0]
    info = {
        "checkpoint": str(checkpoint), "bag": str(bag), "rate": args.rate, "bag_keyframes": n_kf,
        "keyframes_possible": max(0, n_kf - 4), "keyframes_forecast": len(forecasts),
        "ground_truth_keyframes": len(truth), **metrics_info,
        "clouds_received": {f"{h:.1f}": sum(h in fc.clouds for fc in forecasts) for h in FORECAST_HORIZONS},
        "observations_s": [round((fc.observation_ns - min(truth)) / NS, 3) for fc in forecasts],
        "node_mean_latency_ms": float(diagnostics["mean_latency_ms"]) if diagnostics.get("mean_latency_ms")
        else math.nan,
        "node_rejected": {k.split(".", 1)[1]: int(v) for k, v in diagnostics.items()
                          if k.startswith("rejected.") and v not in ("", "0")},
        "wall_time_s": time.monotonic() - started,
    }
    metrics = summarise(scores, queries, info)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (out / "summary.md").write_text(summary_markdown(metrics))
    return metrics


def write_pictures(out: Path, forecasts: Sequence[Forecast], truth: dict, odom: list,
                   queries: Sequence[dict], scored: Sequence[Forecast] | None = None) -> dict[str, Any]:
    """Write the PNGs; returns extra numbers for metrics.json (picked observation, plan L2).

    ``scored``: the same forecasts with the clouds in the ground truth's frames (:func:`in_forecast_frames`),
    drawn beside the ground truth; the plan picture draws the published cloud, in the plan's frame.
    """
    in_gt_frame = {fc.observation_ns: fc for fc in (scored if scored is not None else forecasts)}
    stamps = sorted(truth)
    complete = [fc for fc in forecasts
                if all(match_stamp(stamps, fc.observation_ns + int(round(h * NS))) is not None for h in FORECAST_HORIZONS)
                and len(fc.clouds) == len(FORECAST_HORIZONS)]
    if not forecasts:
        raise DemoError("no forecast was recorded")
    # the picked forecast: the latest one whose whole 3 s future is in the bag (else the first one)
    pick = complete[-1] if complete else forecasts[0]
    obs_s = (pick.observation_ns - (stamps[0] if stamps else pick.observation_ns)) / NS
    for h in FORECAST_HORIZONS:
        gt_ns = match_stamp(stamps, pick.observation_ns + int(round(h * NS)))
        if gt_ns is None or h not in pick.clouds:
            continue
        gt, mask = truth[gt_ns]
        scored_fc = in_gt_frame[pick.observation_ns]
        if h not in scored_fc.clouds:
            continue
        pred = dense_labels(*scored_fc.clouds[h])
        if h in scored_fc.coverage:
            mask = mask & scored_fc.coverage[h]
        img, _, _ = forecast_picture(pred, gt, mask, h, title=f"(observation at {obs_s:.1f} s of the bag)")
        save_png(out / f"forecast_{horizon_topic_suffix(h)}.png", img)
    if pick.gaussians is not None:
        now = match_stamp(stamps, pick.observation_ns)
        save_png(out / "gaussians.png", gaussians_picture(pick.gaussians, truth[now][0] if now else None))
    l2_all = []
    for fc in forecasts:
        if fc.plan is None:
            continue
        tp = true_path(odom, fc.observation_ns, [0.5 * (k + 1) for k in range(len(fc.plan) - 1)])
        if tp is not None:
            l2_all.append(plan_l2(fc.plan[1:], tp))
    if pick.plan is not None and FORECAST_HORIZONS[-1] in pick.clouds:
        tp = true_path(odom, pick.observation_ns, [0.5 * (k + 1) for k in range(len(pick.plan) - 1)])
        img = plan_picture(dense_labels(*pick.clouds[FORECAST_HORIZONS[-1]]), pick.plan[1:], tp, FORECAST_HORIZONS[-1],
                           l2=plan_l2(pick.plan[1:], tp) if tp is not None else ())
        save_png(out / "plan.png", img)
    if queries:
        save_png(out / "queries.png", queries_picture(queries))
    steps = min((len(x) for x in l2_all), default=0)
    return {"pictured_observation_s": obs_s,
            "plan_l2_m": [float(np.mean([x[k] for x in l2_all])) for k in range(steps)]}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gem_tools.demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="output folder (pictures, summary.md, metrics.json)")
    p.add_argument("--checkpoint", type=Path, help="GEM checkpoint (default: the shipped models/gem_small_synth.pt)")
    p.add_argument("--bag", type=Path, default=DEFAULT_BAG, help="bag to replay (default: the sample bag)")
    p.add_argument("--rate", type=float, default=0.25,
                   help="replay speed factor (default %(default)s: slow enough for CPU inference on 2 cores)")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the node (default %(default)s)")
    p.add_argument("--node-timeout", type=float, default=120.0, help="s to wait for gem_node to start")
    p.add_argument("--forecast-timeout", type=float, default=60.0,
                   help="s to wait for the first forecast once the history is complete")
    p.add_argument("--publish-images", type=Path, metavar="DIR",
                   help=f"also copy {', '.join(PUBLISHED_IMAGES)} to DIR (e.g. docs/images)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwinds through run()'s cleanup
    if not args.rate > 0:
        print("gem-demo: error: --rate must be > 0", file=sys.stderr)
        return 2
    try:
        metrics = run(args)
    except DemoError as exc:
        print(f"gem-demo: error: {exc}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("gem-demo: interrupted", file=sys.stderr)
        return 130
    if args.publish_images:
        args.publish_images.mkdir(parents=True, exist_ok=True)
        for name in PUBLISHED_IMAGES:
            if (args.out / name).is_file():
                shutil.copyfile(args.out / name, args.publish_images / name)
        print(f"gem-demo: copied {len(PUBLISHED_IMAGES)} pictures to {args.publish_images}")
    print(summary_markdown(metrics))
    print(f"gem-demo: done in {metrics['wall_time_s']:.0f} s; pictures and metrics in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
