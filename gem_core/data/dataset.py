"""`OccDataset`: Occ3D-nuScenes (or a `gem-synth` world in the same format) as a torch Dataset of `Sample`.

Each item is one keyframe ("now") of a scene with ``num_history`` keyframes of history (itself
included, 2 Hz) and ``num_future`` future keyframes; only keyframes with the whole window inside their
scene are items. Ego frame of a keyframe = ego body at its LIDAR_TOP sample_data (CAM_FRONT when the
dataset has no LIDAR_TOP).
"""

from __future__ import annotations

import gc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.data.images import ImageConfig, load_image
from gem_core.data.index import KeyframeIndex
from gem_core.data.nuscenes import NuScenesTables
from gem_core.sensors import CAMERA_CHANNELS
from gem_core.data.occ3d import Occ3DLocator, load_labels
from gem_core.data.sample import Sample
from gem_core.data.splits import resolve_split
from gem_core.memory import release_freed_memory


@dataclass(frozen=True)
class DatasetConfig:
    """What an `OccDataset` item holds.

    Attributes:
        image: network image size and crop.
        num_history: history keyframes T, newest included (5 = 2 s at 2 Hz).
        num_future: future keyframes K with labels and waypoints (6 = 0.5 ... 3 s).
        cameras: camera channels, in output order.
        load_lidar: read LIDAR_TOP points (None in the Sample when False or absent).
        grid: the label grid (shape checked when loading labels).
        split_file: optional JSON split file, overriding ``<occ3d root>/annotations.json``.
        load_boxes: give each Sample the future keyframes' agent boxes (vehicles, pedestrians) from
            sample_annotation, for the box-based collision rate (None in the Sample when the tables have none).
    """

    image: ImageConfig = field(default_factory=ImageConfig)
    num_history: int = 5
    num_future: int = 6
    cameras: tuple[str, ...] = CAMERA_CHANNELS
    load_lidar: bool = True
    grid: GridConfig = OCC3D_GRID
    split_file: str | None = None
    load_boxes: bool = False

    def __post_init__(self) -> None:
        if self.num_history < 1 or self.num_future < 0:
            raise ValueError(f"need num_history >= 1 and num_future >= 0, got {self.num_history}, {self.num_future}")
        if not self.cameras:
            raise ValueError("cameras must name at least one channel")


def _planar(rel: np.ndarray) -> np.ndarray:
    """(x, y, yaw) of transforms [..., 4, 4]."""
    return np.stack([rel[..., 0, 3], rel[..., 1, 3], np.arctan2(rel[..., 1, 0], rel[..., 0, 0])], axis=-1)


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def load_lidar_points(path: Path) -> np.ndarray:
    """[P, 5] float32 (x, y, z, intensity, ring) of a nuScenes ``.pcd.bin`` (sensor frame).

    Raises:
        FileNotFoundError / ValueError naming the file when missing or not a multiple of 5 floats.
    """
    if not path.is_file():
        raise FileNotFoundError(f"lidar file {path} does not exist")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 5:
        raise ValueError(f"lidar file {path} holds {raw.size} float32 values, not a multiple of 5 (x,y,z,i,ring)")
    return raw.reshape(-1, 5)


class OccDataset(Dataset):
    """Occupancy-forecasting samples from a nuScenes-format root with Occ3D labels.

    At construction the tables are read (key frames only), everything an item needs is resolved into a
    compact `KeyframeIndex` and the tables are dropped, so forked DataLoader workers share a few numpy
    buffers instead of copying millions of Python dicts.

    Args:
        root: nuScenes root holding ``<version>/*.json``, ``samples/`` (and ``gts/`` when Occ3D lies inside it).
        version: table folder, e.g. "v1.0-trainval", "v1.0-mini", "v1.0-synth".
        split: "train", "val", "mini_train", "mini_val" or "all" (see ``gem_core.data.splits``).
        config: what to load.
        occ3d_root: the Occ3D-nuScenes folder (``gts/``, ``annotations.json``); None = ``root``. Label
            files are those that ``annotations.json`` names (``gt_path``), else
            ``<occ3d_root>/gts/<scene>/<token>/labels.npz``.

    Raises:
        NuScenesFormatError: broken tables (message names the file).
        ValueError: no split source for ``split``.
    """

    def __init__(self, root: str | Path, version: str = "v1.0-trainval", split: str = "train",
                 config: DatasetConfig = DatasetConfig(), occ3d_root: str | Path | None = None) -> None:
        self.root = Path(root)
        self.occ3d_root = self.root if occ3d_root is None else Path(occ3d_root)
        self.config = config
        self.version = version
        occ3d = Occ3DLocator(self.occ3d_root)
        tables = NuScenesTables(self.root, version, keyframes_only=True, annotations=config.load_boxes)
        names = [s["name"] for s in tables.scenes]
        self.scene_names = resolve_split(self.occ3d_root, version, split, names, config.split_file,
                                         annotation_splits=occ3d.annotations.splits if occ3d.annotations else None)
        self.index = KeyframeIndex.build(tables, self.scene_names, config.cameras, occ3d.label_file,
                                         load_lidar=config.load_lidar, load_boxes=config.load_boxes)
        self.table_dir = tables.table_dir
        del tables, occ3d
        # Items: the keyframe index f of "now" for every keyframe with its whole window inside its scene.
        h, k = config.num_history, config.num_future
        starts = self.index.scene_start
        self.items = np.concatenate([np.arange(a + h - 1, b - k, dtype=np.int64)
                                     for a, b in zip(starts[:-1], starts[1:])] or [np.zeros(0, np.int64)])
        gc.collect()
        release_freed_memory()

    def __len__(self) -> int:
        return int(self.items.shape[0])

    @property
    def sample_tokens(self) -> list[str]:
        """The "now" keyframe token of every item, in item order."""
        return [str(t) for t in self.index.tokens[self.items]]

    @property
    def has_boxes(self) -> bool:
        """Whether items carry ``future_boxes`` (``load_boxes`` and a sample_annotation table)."""
        return self.index.boxes is not None

    def label_file(self, index: int) -> Path:
        """The Occ3D label file of item ``index``'s "now" keyframe."""
        return Path(str(self.index.label_files[self.items[index]]))

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self.items):
            raise IndexError(f"OccDataset index {index} out of range [0, {len(self.items)})")
        cfg = self.config
        ix = self.index
        now = int(self.items[index])
        hist = range(now - cfg.num_history + 1, now + 1)
        fut = range(now + 1, now + 1 + cfg.num_future)
        ts_now = int(ix.timestamps[now])
        global_to_now = np.linalg.inv(ix.ref_ego[now])

        t_count, n_count = len(hist), len(cfg.cameras)
        out_h, out_w = cfg.image.image_size
        images = np.empty((t_count, n_count, out_h, out_w, 3), np.uint8)
        intrinsics = np.empty((t_count, n_count, 3, 3))
        ego_to_current = global_to_now @ ix.ref_ego[hist.start: hist.stop]
        frame_times = (ix.timestamps[hist.start: hist.stop] - ts_now) * 1e-6
        cam_to_ego = ix.cam_to_ref[hist.start: hist.stop]
        for ti, f in enumerate(hist):
            for ni in range(n_count):
                size = (int(ix.image_hw[f, ni, 0]), int(ix.image_hw[f, ni, 1]))
                images[ti, ni], tf = load_image(Path(str(ix.image_files[f, ni])), size, cfg.image)
                intrinsics[ti, ni] = tf.adjust_intrinsics(ix.intrinsics[f, ni])

        ego_history = _planar(ego_to_current)
        ego_state = ego_state_from_history(ego_history, frame_times)

        fut_rel = global_to_now @ ix.ref_ego[fut.start: fut.stop] if len(fut) else np.zeros((0, 4, 4))
        future_waypoints = _planar(fut_rel) if len(fut) else np.zeros((0, 3))
        future_times = (ix.timestamps[fut.start: fut.stop] - ts_now) * 1e-6

        scene_name = str(ix.scene_names[ix.scene_of[now]])
        cur = load_labels(Path(str(ix.label_files[now])), cfg.grid)
        fut_labels = [load_labels(Path(str(ix.label_files[f])), cfg.grid) for f in fut]
        grid_shape = cfg.grid.shape
        future_labels = np.stack([lb.semantics for lb in fut_labels]) if fut else np.zeros((0, *grid_shape), np.uint8)
        future_mask = np.stack([lb.mask_camera for lb in fut_labels]) if fut else np.zeros((0, *grid_shape), bool)

        lidar = None
        if cfg.load_lidar and ix.lidar_files[now]:
            pts = load_lidar_points(Path(str(ix.lidar_files[now])))[:, :3].astype(np.float64)
            to_now = ix.lidar_to_ref[now]  # the reference frame of "now" is the current ego frame
            lidar = torch.from_numpy((pts @ to_now[:3, :3].T + to_now[:3, 3]).astype(np.float32))

        future_boxes = None
        if ix.boxes is not None:
            future_boxes = torch.from_numpy(future_boxes_in(ix, fut, global_to_now).astype(np.float32))

        f32 = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        return Sample(
            images=torch.from_numpy(images).permute(0, 1, 4, 2, 3).float().div_(255.0),
            intrinsics=f32(intrinsics),
            cam_to_ego=f32(cam_to_ego),
            ego_to_current=f32(ego_to_current),
            frame_times=f32(frame_times),
            ego_state=f32(ego_state),
            ego_history=f32(ego_history),
            future_times=f32(future_times),
            future_labels=torch.from_numpy(future_labels.astype(np.int64)),
            future_mask=torch.from_numpy(future_mask),
            future_waypoints=f32(future_waypoints),
            current_labels=torch.from_numpy(cur.semantics.astype(np.int64)),
            current_mask=torch.from_numpy(cur.mask_camera),
            lidar_points=lidar,
            scene_name=scene_name,
            sample_token=str(ix.tokens[now]),
            timestamp_us=ts_now,
            future_boxes=future_boxes,
        )


def future_boxes_in(index: KeyframeIndex, future: range, global_to_now: np.ndarray) -> np.ndarray:
    """[M, 6] (step k, x, y, yaw, length, width) of the agents' boxes at future keyframes, current ego frame.

    Args:
        index: the keyframe index (with boxes).
        future: keyframe indices of the future steps k = 0 .. K-1.
        global_to_now: [4, 4] global -> current ego.
    """
    rows = []
    yaw_now = np.arctan2(global_to_now[1, 0], global_to_now[0, 0])
    for k, f in enumerate(future):
        b = index.boxes_of(f)
        if not len(b):
            continue
        xy = b[:, :2] @ global_to_now[:2, :2].T + global_to_now[:2, 3]
        yaw = _wrap(b[:, 2] + yaw_now)
        rows.append(np.column_stack([np.full(len(b), k, np.float64), xy, yaw, b[:, 3], b[:, 4]]))
    return np.concatenate(rows) if rows else np.zeros((0, 6))


def ego_state_from_history(history: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Ego state (vx, vy, ax, ay, yaw_rate) in the current frame from past poses.

    Args:
        history: [T, 3] past (x, y, yaw) in the current ego frame (last row = now); m, rad.
        times: [T] s relative to now.

    Velocity = displacement over the last interval / its duration (the mean velocity over the
    last 0.5 s); acceleration = change of that velocity over the previous interval; zeros where
    the history is too short.
    """
    out = np.zeros(5)
    if len(times) >= 2:
        dt = times[-1] - times[-2]
        if dt > 0:
            v = (history[-1, :2] - history[-2, :2]) / dt
            out[0:2] = v
            out[4] = _wrap(history[-1, 2] - history[-2, 2]) / dt
            if len(times) >= 3 and times[-2] - times[-3] > 0:
                v_prev = (history[-2, :2] - history[-3, :2]) / (times[-2] - times[-3])
                out[2:4] = (v - v_prev) / (0.5 * (times[-1] - times[-3]))
    return out


__all__ = ["DatasetConfig", "OccDataset", "ego_state_from_history", "load_lidar_points", "future_boxes_in"]
