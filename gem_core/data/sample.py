"""One training/evaluation sample (`Sample`), its batched form (`Batch`) and `collate_samples`.

A sample is one "now" keyframe of a scene with its 2 s of history and 3 s of future:

- T history keyframes (default 5, at 2 Hz: t = -2.0 ... 0.0 s), N cameras each (default 6, in the order
  of ``gem_core.data.nuscenes.CAMERA_CHANNELS``);
- K future keyframes (default 6: t = 0.5 ... 3.0 s) with Occ3D labels, each in the ego frame *at that
  time*, and the ego's future poses in the current ego frame.

Frames: "ego frame of a keyframe" is the nuScenes ego body frame at that keyframe's LIDAR_TOP
timestamp (CAM_FRONT when a dataset has no LIDAR_TOP), the frame Occ3D labels are in; "current" is
the ego frame of the newest history keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

_TENSOR_FIELDS = (
    "images", "intrinsics", "cam_to_ego", "ego_to_current", "frame_times", "ego_state", "ego_history",
    "future_times", "future_labels", "future_mask", "future_waypoints", "current_labels", "current_mask",
)


@dataclass
class Sample:
    """One sample, no batch dimension (T history frames, N cameras, K future steps, X×Y×Z voxels).

    Attributes:
        images: [T, N, 3, H, W] float32 RGB in [0, 1], resized/cropped (the model normalises).
        intrinsics: [T, N, 3, 3] float32 camera matrices K in pixels of the resized images.
        cam_to_ego: [T, N, 4, 4] float32 camera (x right, y down, z forward) -> ego body of that
            frame. The small ego motion between a camera's own timestamp and the frame's reference
            timestamp is folded in, so this is exact for every camera.
        ego_to_current: [T, 4, 4] float32 ego body at history frame -> ego body at the newest frame.
        frame_times: [T] float32 seconds relative to the newest keyframe (-2.0 ... 0.0).
        ego_state: [5] float32 (vx, vy, ax, ay, yaw_rate) in the current ego frame; m/s, m/s², rad/s,
            from finite differences of the history poses.
        ego_history: [T, 3] float32 past (x, y, yaw) in the current ego frame (last row = 0); m, rad.
        future_times: [K] float32 seconds, 0.5 ... 3.0.
        future_labels: [K, X, Y, Z] int64 Occ3D labels (0..17), each in the ego frame at that time.
        future_mask: [K, X, Y, Z] bool camera-visibility mask.
        future_waypoints: [K, 3] float32 (x, y, yaw) of future ego poses in the current ego frame.
        current_labels: [X, Y, Z] int64 labels at t = 0.
        current_mask: [X, Y, Z] bool camera mask at t = 0.
        lidar_points: [P, 3] float32 LIDAR_TOP points of the newest keyframe in the current ego frame
            (metres), or None when the dataset has no LIDAR_TOP.
        scene_name: the nuScenes scene name.
        sample_token: the newest keyframe's ``sample`` token.
        timestamp_us: the newest keyframe's timestamp, microseconds.
        future_boxes: [M, 6] float32 (step k, x, y, yaw, length, width) of the GT agents' boxes
            (vehicles, pedestrians) at future step k, in the *current* ego frame (m, rad), or None when
            the dataset has no boxes (``DatasetConfig.load_boxes``, sample_annotation).
    """

    images: Tensor
    intrinsics: Tensor
    cam_to_ego: Tensor
    ego_to_current: Tensor
    frame_times: Tensor
    ego_state: Tensor
    ego_history: Tensor
    future_times: Tensor
    future_labels: Tensor
    future_mask: Tensor
    future_waypoints: Tensor
    current_labels: Tensor
    current_mask: Tensor
    lidar_points: Tensor | None
    scene_name: str
    sample_token: str
    timestamp_us: int
    future_boxes: Tensor | None = None

    def __post_init__(self) -> None:
        if self.images.dim() != 5 or self.images.shape[2] != 3:
            raise ValueError(f"Sample.images must be [T, N, 3, H, W], got {tuple(self.images.shape)}")
        t, n = self.images.shape[:2]
        k = self.future_times.shape[0]
        expected = {
            "intrinsics": (t, n, 3, 3), "cam_to_ego": (t, n, 4, 4), "ego_to_current": (t, 4, 4),
            "frame_times": (t,), "ego_state": (5,), "ego_history": (t, 3), "future_waypoints": (k, 3),
        }
        for name, shape in expected.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"Sample.{name} must have shape {shape}, got {got}")
        grid = tuple(self.current_labels.shape)
        for name, shape in (("future_labels", (k, *grid)), ("future_mask", (k, *grid)), ("current_mask", grid)):
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValueError(f"Sample.{name} must have shape {shape}, got {got}")
        if self.lidar_points is not None and (self.lidar_points.dim() != 2 or self.lidar_points.shape[1] != 3):
            raise ValueError(f"Sample.lidar_points must be [P, 3] or None, got {tuple(self.lidar_points.shape)}")
        if self.future_boxes is not None and (self.future_boxes.dim() != 2 or self.future_boxes.shape[1] != 6):
            raise ValueError(f"Sample.future_boxes must be [M, 6] or None, got {tuple(self.future_boxes.shape)}")


@dataclass
class Batch:
    """`Sample` fields with a leading batch dimension B (tensors stacked; strings and clouds in lists).

    ``lidar_points`` is a list of B tensors [P_b, 3] (or None entries): clouds differ in size; so is
    ``future_boxes`` ([M_b, 6] each, see `Sample`).
    """

    images: Tensor            # [B, T, N, 3, H, W]
    intrinsics: Tensor        # [B, T, N, 3, 3]
    cam_to_ego: Tensor        # [B, T, N, 4, 4]
    ego_to_current: Tensor    # [B, T, 4, 4]
    frame_times: Tensor       # [B, T]
    ego_state: Tensor         # [B, 5]
    ego_history: Tensor       # [B, T, 3]
    future_times: Tensor      # [B, K]
    future_labels: Tensor     # [B, K, X, Y, Z] int64
    future_mask: Tensor       # [B, K, X, Y, Z] bool
    future_waypoints: Tensor  # [B, K, 3]
    current_labels: Tensor    # [B, X, Y, Z] int64
    current_mask: Tensor      # [B, X, Y, Z] bool
    lidar_points: list[Tensor | None]
    scene_name: list[str]
    sample_token: list[str]
    timestamp_us: list[int]
    future_boxes: list[Tensor | None] | None = None

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        """A copy with every tensor on ``device``."""
        moved = {name: getattr(self, name).to(device, non_blocking=non_blocking) for name in _TENSOR_FIELDS}
        clouds = [None if p is None else p.to(device, non_blocking=non_blocking) for p in self.lidar_points]
        return Batch(**moved, lidar_points=clouds, scene_name=list(self.scene_name),
                     sample_token=list(self.sample_token), timestamp_us=list(self.timestamp_us),
                     future_boxes=self.future_boxes)

    def pin_memory(self) -> Batch:
        """Pinned-memory copy (called by torch's DataLoader when ``pin_memory=True``)."""
        pinned = {name: getattr(self, name).pin_memory() for name in _TENSOR_FIELDS}
        clouds = [None if p is None else p.pin_memory() for p in self.lidar_points]
        return Batch(**pinned, lidar_points=clouds, scene_name=list(self.scene_name),
                     sample_token=list(self.sample_token), timestamp_us=list(self.timestamp_us),
                     future_boxes=self.future_boxes)


def collate_samples(samples: list[Sample]) -> Batch:
    """Stack samples into a `Batch` (use as ``DataLoader(..., collate_fn=collate_samples)``).

    Raises:
        ValueError: if the list is empty or the samples' shapes differ (naming the field).
    """
    if not samples:
        raise ValueError("collate_samples needs at least one Sample")
    stacked = {}
    for name in _TENSOR_FIELDS:
        values = [getattr(s, name) for s in samples]
        shapes = {tuple(v.shape) for v in values}
        if len(shapes) != 1:
            raise ValueError(f"cannot collate Sample.{name}: shapes differ across the batch: {sorted(shapes)}")
        stacked[name] = torch.stack(values)
    return Batch(
        **stacked,
        lidar_points=[s.lidar_points for s in samples],
        scene_name=[s.scene_name for s in samples],
        sample_token=[s.sample_token for s in samples],
        timestamp_us=[int(s.timestamp_us) for s in samples],
        future_boxes=[s.future_boxes for s in samples] if any(s.future_boxes is not None for s in samples) else None,
    )


__all__ = ["Sample", "Batch", "collate_samples"]
