"""`OccDataset`: Occ3D-nuScenes (or a `gem-synth` world in the same format) as a torch Dataset of `Sample`.

Each item is one keyframe ("now") of a scene with ``num_history`` keyframes of history (itself
included, 2 Hz) and ``num_future`` future keyframes; only keyframes with the whole window inside their
scene are items. Ego frame of a keyframe = ego body at its LIDAR_TOP sample_data (CAM_FRONT when the
dataset has no LIDAR_TOP).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.data.images import ImageConfig, load_image
from gem_core.data.nuscenes import CAMERA_CHANNELS, LIDAR_CHANNEL, NuScenesFormatError, NuScenesTables
from gem_core.data.occ3d import label_path, load_labels
from gem_core.data.sample import Sample
from gem_core.data.splits import resolve_split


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
        split_file: optional JSON split file, overriding ``<root>/annotations.json``.
    """

    image: ImageConfig = field(default_factory=ImageConfig)
    num_history: int = 5
    num_future: int = 6
    cameras: tuple[str, ...] = CAMERA_CHANNELS
    load_lidar: bool = True
    grid: GridConfig = OCC3D_GRID
    split_file: str | None = None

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

    Args:
        root: dataset root holding ``<version>/*.json``, ``samples/``, ``gts/`` (and ``annotations.json``).
        version: table folder, e.g. "v1.0-trainval", "v1.0-mini", "v1.0-synth".
        split: "train", "val", "mini_train", "mini_val" or "all" (see ``gem_core.data.splits``).
        config: what to load.

    Raises:
        NuScenesFormatError: broken tables (message names the file).
        ValueError: no split source for ``split``.
    """

    def __init__(self, root: str | Path, version: str = "v1.0-trainval", split: str = "train",
                 config: DatasetConfig = DatasetConfig()) -> None:
        self.root = Path(root)
        self.config = config
        self.tables = NuScenesTables(self.root, version)
        names = [s["name"] for s in self.tables.scenes]
        self.scene_names = resolve_split(self.root, version, split, names, config.split_file)
        # Items: (scene record, index of "now" within the scene's keyframes).
        self.items: list[tuple[dict, int]] = []
        h, k = config.num_history, config.num_future
        for name in self.scene_names:
            scene = self.tables.scene_by_name(name)
            n = len(scene["sample_tokens"])
            self.items.extend((scene, i) for i in range(h - 1, n - k))

    def __len__(self) -> int:
        return len(self.items)

    @property
    def sample_tokens(self) -> list[str]:
        """The "now" keyframe token of every item, in item order."""
        return [scene["sample_tokens"][i] for scene, i in self.items]

    def reference_data(self, sample_token: str) -> str:
        """The sample_data token whose ego pose defines a keyframe's ego frame (LIDAR_TOP, else CAM_FRONT)."""
        data = self.tables.get("sample", sample_token)["data"]
        for channel in (LIDAR_CHANNEL, self.config.cameras[0]):
            if channel in data:
                return data[channel]
        raise NuScenesFormatError(f"{self.tables.table_dir / 'sample_data.json'}: keyframe {sample_token} has "
                                  f"neither {LIDAR_CHANNEL} nor {self.config.cameras[0]}")

    def __getitem__(self, index: int) -> Sample:
        if not 0 <= index < len(self.items):
            raise IndexError(f"OccDataset index {index} out of range [0, {len(self.items)})")
        cfg = self.config
        tables = self.tables
        scene, now = self.items[index]
        tokens = scene["sample_tokens"]
        hist = tokens[now - cfg.num_history + 1: now + 1]
        fut = tokens[now + 1: now + 1 + cfg.num_future]
        now_token = tokens[now]
        ts_now = tables.get("sample", now_token)["timestamp"]
        ego_now = tables.ego_pose_matrix(self.reference_data(now_token))
        global_to_now = np.linalg.inv(ego_now)

        t_count, n_count = len(hist), len(cfg.cameras)
        out_h, out_w = cfg.image.image_size
        images = np.empty((t_count, n_count, out_h, out_w, 3), np.uint8)
        intrinsics = np.empty((t_count, n_count, 3, 3))
        cam_to_ego = np.empty((t_count, n_count, 4, 4))
        ego_to_current = np.empty((t_count, 4, 4))
        frame_times = np.empty(t_count)
        for ti, token in enumerate(hist):
            ego_t = tables.ego_pose_matrix(self.reference_data(token))
            ego_to_current[ti] = global_to_now @ ego_t
            frame_times[ti] = (tables.get("sample", token)["timestamp"] - ts_now) * 1e-6
            global_to_t = np.linalg.inv(ego_t)
            for ni, channel in enumerate(cfg.cameras):
                sd_token = tables.keyframe_data(token, channel)
                sd = tables.get("sample_data", sd_token)
                size = (int(sd.get("height", 900)), int(sd.get("width", 1600)))
                images[ti, ni], tf = load_image(tables.sample_data_path(sd_token), size, cfg.image)
                intrinsics[ti, ni] = tf.adjust_intrinsics(tables.camera_intrinsic(sd_token))
                # camera -> ego at the camera's own time -> global -> ego at the frame's reference time.
                cam_to_ego[ti, ni] = global_to_t @ tables.ego_pose_matrix(sd_token) @ tables.sensor_to_ego_matrix(sd_token)

        ego_history = _planar(ego_to_current)
        ego_state = ego_state_from_history(ego_history, frame_times)

        fut_rel = np.stack([global_to_now @ tables.ego_pose_matrix(self.reference_data(t)) for t in fut]) \
            if fut else np.zeros((0, 4, 4))
        future_waypoints = _planar(fut_rel) if fut else np.zeros((0, 3))
        future_times = np.array([(tables.get("sample", t)["timestamp"] - ts_now) * 1e-6 for t in fut])

        scene_name = scene["name"]
        cur = load_labels(label_path(self.root, scene_name, now_token), cfg.grid)
        fut_labels = [load_labels(label_path(self.root, scene_name, t), cfg.grid) for t in fut]
        grid_shape = cfg.grid.shape
        future_labels = np.stack([lb.semantics for lb in fut_labels]) if fut else np.zeros((0, *grid_shape), np.uint8)
        future_mask = np.stack([lb.mask_camera for lb in fut_labels]) if fut else np.zeros((0, *grid_shape), bool)

        lidar = None
        data = tables.get("sample", now_token)["data"]
        if cfg.load_lidar and LIDAR_CHANNEL in data:
            sd_token = data[LIDAR_CHANNEL]
            pts = load_lidar_points(tables.sample_data_path(sd_token))[:, :3].astype(np.float64)
            to_now = global_to_now @ tables.ego_pose_matrix(sd_token) @ tables.sensor_to_ego_matrix(sd_token)
            lidar = torch.from_numpy((pts @ to_now[:3, :3].T + to_now[:3, 3]).astype(np.float32))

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
            sample_token=now_token,
            timestamp_us=int(ts_now),
        )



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


__all__ = ["DatasetConfig", "OccDataset", "ego_state_from_history", "load_lidar_points"]
