"""`KeyframeIndex`: what `OccDataset` needs from the nuScenes tables, as a few compact numpy arrays.

The tables are Python dicts (trainval: ~2.6M sample_data and ego_pose records, several GB as objects).
A DataLoader worker forked from a process holding them copies every page it touches, and CPython
touches them all (reference counts, the cyclic garbage collector), so each worker grows towards the
parent's size. The index resolves, once at start, every keyframe of the selected scenes into flat
arrays (no per-record Python objects), after which the tables are dropped:

- per keyframe f: token, scene, timestamp, the reference ego pose (LIDAR_TOP, else the first camera),
  the label file;
- per keyframe and camera: image file, stored image size, K, camera -> reference-ego transform
  (camera -> ego at the camera's own time -> global -> ego at the keyframe's reference time);
- per keyframe: the LIDAR_TOP file and its sensor -> reference-ego transform (when loaded);
- optionally the keyframe's annotated agent boxes (vehicles and pedestrians) in the global frame.

Keyframes are stored scene by scene in time order, so a scene's window is a contiguous slice.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gem_core.data.nuscenes import NuScenesFormatError, NuScenesTables
from gem_core.sensors import LIDAR_CHANNEL
from gem_core.geometry import pose_matrix_wxyz

# Categories counted as agents by the box-based collision metric (OccWorld / ST-P3: vehicles and pedestrians).
AGENT_CATEGORY_PREFIXES: tuple[str, ...] = ("vehicle.", "human.pedestrian.")


def _strings(values: list[str]) -> np.ndarray:
    """A fixed-width unicode array (one buffer, no Python object per entry)."""
    width = max((len(v) for v in values), default=1)
    return np.asarray(values, dtype=f"<U{max(width, 1)}")


@dataclass(frozen=True)
class KeyframeIndex:
    """Compact per-keyframe arrays (F keyframes, N cameras, S scenes, M boxes).

    Attributes:
        tokens: [F] sample tokens.
        scene_of: [F] int32 scene index of each keyframe; scene_names: [S]; scene_start: [S + 1] int64
            first keyframe of each scene (and F).
        timestamps: [F] int64 µs.
        ref_ego: [F, 4, 4] float64 reference ego body -> global.
        label_files: [F] label file paths (absolute).
        image_files: [F, N] absolute image paths; image_hw: [F, N, 2] int32 stored (height, width).
        intrinsics: [F, N, 3, 3] float64 K of the stored images.
        cam_to_ref: [F, N, 4, 4] float64 camera -> reference ego of the same keyframe.
        lidar_files: [F] absolute LIDAR_TOP paths ("" = none); lidar_to_ref: [F, 4, 4] float64.
        box_start: [F + 1] int64 or None: boxes of keyframe f are rows box_start[f]:box_start[f + 1] of
        boxes: [M, 5] float64 (x, y, yaw, length, width) in the global frame (BEV) or None.
    """

    tokens: np.ndarray
    scene_of: np.ndarray
    scene_names: np.ndarray
    scene_start: np.ndarray
    timestamps: np.ndarray
    ref_ego: np.ndarray
    label_files: np.ndarray
    image_files: np.ndarray
    image_hw: np.ndarray
    intrinsics: np.ndarray
    cam_to_ref: np.ndarray
    lidar_files: np.ndarray
    lidar_to_ref: np.ndarray
    box_start: np.ndarray | None
    boxes: np.ndarray | None

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes held by the arrays."""
        return sum(int(getattr(self, f).nbytes) for f in self.__dataclass_fields__ if getattr(self, f) is not None)

    def boxes_of(self, f: int) -> np.ndarray:
        """[M_f, 5] (x, y, yaw, length, width) global-frame agent boxes of keyframe f (empty without boxes)."""
        if self.box_start is None or self.boxes is None:
            return np.zeros((0, 5))
        return self.boxes[self.box_start[f]: self.box_start[f + 1]]

    @staticmethod
    def build(tables: NuScenesTables, scene_names: list[str], cameras: tuple[str, ...], label_file,
              load_lidar: bool, load_boxes: bool) -> KeyframeIndex:
        """Resolve every keyframe of ``scene_names`` (in that order).

        Args:
            tables: the loaded tables (key frames suffice).
            scene_names: scenes to index.
            cameras: camera channels, in output order.
            label_file: ``(scene_name, sample_token) -> Path`` of the keyframe's Occ3D labels.
            load_lidar: index LIDAR_TOP where the keyframe has it.
            load_boxes: index the agents' boxes from sample_annotation (None arrays when the table is absent).

        Raises:
            NuScenesFormatError: a keyframe lacks a camera or a reference sensor (naming the file).
        """
        sd_table = tables.table_dir / "sample_data.json"
        tokens, scene_of, stamps, labels, lidar_files = [], [], [], [], []
        starts = [0]
        n_cam = len(cameras)
        ref_ego, cam_to_ref, lidar_to_ref, intr, hw, image_files = [], [], [], [], [], []
        have_boxes = load_boxes and "sample_annotation" in tables.tables and "instance" in tables.tables \
            and "category" in tables.tables
        box_rows: list[np.ndarray] = []
        box_start = [0]
        for si, name in enumerate(scene_names):
            scene = tables.scene_by_name(name)
            for token in scene["sample_tokens"]:
                sample = tables.get("sample", token)
                data = sample["data"]
                ref_channel = LIDAR_CHANNEL if LIDAR_CHANNEL in data else cameras[0]
                if ref_channel not in data:
                    raise NuScenesFormatError(f"{sd_table}: keyframe {token} has neither {LIDAR_CHANNEL} nor "
                                              f"{cameras[0]}")
                ego = tables.ego_pose_matrix(data[ref_channel])
                global_to_ref = np.linalg.inv(ego)
                tokens.append(token)
                scene_of.append(si)
                stamps.append(int(sample["timestamp"]))
                labels.append(str(label_file(name, token)))
                ref_ego.append(ego)
                row_k = np.empty((n_cam, 3, 3))
                row_t = np.empty((n_cam, 4, 4))
                row_hw = np.empty((n_cam, 2), np.int32)
                row_f = []
                for ni, channel in enumerate(cameras):
                    sd_token = tables.keyframe_data(token, channel)
                    sd = tables.get("sample_data", sd_token)
                    row_hw[ni] = (int(sd.get("height", 900)), int(sd.get("width", 1600)))
                    row_k[ni] = tables.camera_intrinsic(sd_token)
                    row_t[ni] = global_to_ref @ tables.ego_pose_matrix(sd_token) @ tables.sensor_to_ego_matrix(sd_token)
                    row_f.append(str(tables.sample_data_path(sd_token)))
                intr.append(row_k)
                cam_to_ref.append(row_t)
                hw.append(row_hw)
                image_files.append(row_f)
                if load_lidar and LIDAR_CHANNEL in data:
                    sd_token = data[LIDAR_CHANNEL]
                    lidar_files.append(str(tables.sample_data_path(sd_token)))
                    lidar_to_ref.append(global_to_ref @ tables.ego_pose_matrix(sd_token)
                                        @ tables.sensor_to_ego_matrix(sd_token))
                else:
                    lidar_files.append("")
                    lidar_to_ref.append(np.eye(4))
                if have_boxes:
                    rows = []
                    for ann_token in sample["anns"]:
                        ann = tables.get("sample_annotation", ann_token)
                        inst = tables.get("instance", ann["instance_token"])
                        category = tables.get("category", inst["category_token"])["name"]
                        if not category.startswith(AGENT_CATEGORY_PREFIXES):
                            continue
                        m = pose_matrix_wxyz(ann["translation"], ann["rotation"])
                        w, length = float(ann["size"][0]), float(ann["size"][1])
                        rows.append((m[0, 3], m[1, 3], np.arctan2(m[1, 0], m[0, 0]), length, w))
                    box_rows.append(np.asarray(rows, dtype=np.float64).reshape(-1, 5))
                    box_start.append(box_start[-1] + len(rows))
            starts.append(len(tokens))
        f = len(tokens)
        return KeyframeIndex(
            tokens=_strings(tokens), scene_of=np.asarray(scene_of, np.int32), scene_names=_strings(list(scene_names)),
            scene_start=np.asarray(starts, np.int64), timestamps=np.asarray(stamps, np.int64),
            ref_ego=np.asarray(ref_ego, np.float64).reshape(f, 4, 4), label_files=_strings(labels),
            image_files=_strings([p for row in image_files for p in row]).reshape(f, n_cam),
            image_hw=np.asarray(hw, np.int32).reshape(f, n_cam, 2),
            intrinsics=np.asarray(intr, np.float64).reshape(f, n_cam, 3, 3),
            cam_to_ref=np.asarray(cam_to_ref, np.float64).reshape(f, n_cam, 4, 4),
            lidar_files=_strings(lidar_files), lidar_to_ref=np.asarray(lidar_to_ref, np.float64).reshape(f, 4, 4),
            box_start=np.asarray(box_start, np.int64) if have_boxes else None,
            boxes=np.concatenate(box_rows) if have_boxes and box_rows else (np.zeros((0, 5)) if have_boxes else None),
        )


__all__ = ["KeyframeIndex", "AGENT_CATEGORY_PREFIXES"]
