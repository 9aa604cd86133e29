"""The streams of one nuScenes scene, gathered from the tables and checked before a bag is written.

A scene's sample_data are those whose ``sample_token`` is one of the scene's samples (keyframes and
the sweeps attached to them). Everything a bag needs is collected and validated here, so that
inconsistencies surface as one clear error naming the table, the token and the field before any
message is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bags.ego_motion import EgoTrack, ego_track
from gem_core.sensors import CAMERA_CHANNELS, LIDAR_CHANNEL
from gem_core.data.nuscenes import NuScenesFormatError, NuScenesTables
from gem_core.data.occ3d import Occ3DLocator
from gem_core.data.paths import UnsafePathError, safe_component


@dataclass(frozen=True)
class SensorFrame:
    """One sample_data record of a channel."""

    token: str
    stamp_ns: int
    path: Path
    width: int   # pixels, 0 when not given (non-camera or missing in the table)
    height: int
    is_key_frame: bool


@dataclass(frozen=True)
class Extrinsic:
    """A calibrated sensor: sensor -> ego body (translation m, rotation (w, x, y, z)); K for cameras."""

    channel: str
    translation: tuple[float, float, float]
    rotation_wxyz: tuple[float, float, float, float]
    camera_intrinsic: np.ndarray | None  # [3, 3] pixels


@dataclass(frozen=True)
class Keyframe:
    """A scene sample (2 Hz keyframe) and its Occ3D ground truth, if any."""

    sample_token: str
    stamp_ns: int          # the keyframe's LIDAR_TOP timestamp (the sample timestamp without lidar)
    labels_path: Path | None


@dataclass(frozen=True)
class SceneStreams:
    """Everything of one scene a bag is made from, in time order per channel."""

    name: str
    token: str
    cameras: dict[str, list[SensorFrame]]   # channel -> frames (keyframes and sweeps)
    lidar: list[SensorFrame]
    extrinsics: dict[str, Extrinsic]
    ego: EgoTrack
    keyframes: list[Keyframe]

    @property
    def first_stamp_ns(self) -> int:
        stamps = [int(self.ego.stamps_ns[0])] if len(self.ego) else []
        stamps += [frames[0].stamp_ns for frames in self.cameras.values() if frames]
        stamps += [self.lidar[0].stamp_ns] if self.lidar else []
        return min(stamps)


def _table(tables: NuScenesTables, name: str) -> Path:
    return tables.table_dir / f"{name}.json"


def _get(tables: NuScenesTables, table: str, token: str, from_table: str, from_token: str,
         field: str) -> dict[str, Any]:
    try:
        return tables.get(table, token)
    except KeyError:
        raise NuScenesFormatError(
            f"{from_table} token {from_token} points to {table} {token} (field {field!r}) which is not in "
            f"{_table(tables, table)}") from None


def _extrinsic(tables: NuScenesTables, channel: str, cs: dict[str, Any]) -> Extrinsic:
    path = _table(tables, "calibrated_sensor")
    t = np.asarray(cs["translation"], dtype=np.float64)
    q = np.asarray(cs["rotation"], dtype=np.float64)
    if t.shape != (3,) or q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-6:
        raise NuScenesFormatError(f"{path}: calibrated_sensor {cs['token']} ({channel}) needs translation [3] "
                                  f"and a non-zero rotation [4] (w, x, y, z), got {cs['translation']}, {cs['rotation']}")
    k = None
    if channel.startswith("CAM_"):
        k = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
        if k.shape != (3, 3):
            raise NuScenesFormatError(f"{path}: calibrated_sensor {cs['token']} ({channel}) camera_intrinsic must be "
                                      f"3x3, got shape {k.shape}")
    q = q / np.linalg.norm(q)
    return Extrinsic(channel, tuple(float(v) for v in t), tuple(float(v) for v in q), k)  # type: ignore[arg-type]


def gather_scene(tables: NuScenesTables, scene_name: str, occ3d: Occ3DLocator | None = None) -> SceneStreams:
    """Collect and validate the streams of one scene.

    ``occ3d`` says where the Occ3D labels are (None = inside the nuScenes root); a scene it holds must
    have the labels of every keyframe.

    Raises:
        KeyError: no scene of that name.
        NuScenesFormatError: a dangling token, a channel with two calibrations, a missing sensor file.
    """
    scene = tables.scene_by_name(scene_name)
    sample_tokens = list(scene["sample_tokens"])
    in_scene = set(sample_tokens)
    frames: dict[str, list[SensorFrame]] = {}
    extrinsics: dict[str, Extrinsic] = {}
    calib_token: dict[str, str] = {}
    ego_stamps, ego_t, ego_q = [], [], []
    sd_table = _table(tables, "sample_data")
    for sd in tables.tables["sample_data"]:
        if sd["sample_token"] not in in_scene:
            continue
        channel = sd["channel"]
        if channel not in CAMERA_CHANNELS and channel != LIDAR_CHANNEL:
            continue
        cs = _get(tables, "calibrated_sensor", sd["calibrated_sensor_token"], "sample_data", sd["token"],
                  "calibrated_sensor_token")
        if channel not in calib_token:
            calib_token[channel] = cs["token"]
            extrinsics[channel] = _extrinsic(tables, channel, cs)
        elif calib_token[channel] != cs["token"]:
            raise NuScenesFormatError(
                f"{sd_table}: scene {scene_name} channel {channel} uses two calibrated_sensor records "
                f"({calib_token[channel]} and {cs['token']}, sample_data {sd['token']}); a bag holds one static "
                f"extrinsic per sensor")
        pose = _get(tables, "ego_pose", sd["ego_pose_token"], "sample_data", sd["token"], "ego_pose_token")
        ego_stamps.append(int(pose["timestamp"]))
        ego_t.append(pose["translation"])
        ego_q.append(pose["rotation"])
        path = tables.sample_data_path(sd["token"])  # checked to stay inside the dataset root
        if not path.is_file():
            raise NuScenesFormatError(f"{sd_table}: sample_data {sd['token']} ({channel}) file {path} does not exist")
        frames.setdefault(channel, []).append(SensorFrame(
            token=sd["token"], stamp_ns=int(sd["timestamp"]) * 1000, path=path,
            width=int(sd.get("width") or 0), height=int(sd.get("height") or 0),
            is_key_frame=bool(sd["is_key_frame"])))
    for channel_frames in frames.values():
        channel_frames.sort(key=lambda f: (f.stamp_ns, f.token))
    try:
        ego = ego_track(ego_stamps, ego_t, ego_q)
    except ValueError as exc:
        raise NuScenesFormatError(f"{_table(tables, 'ego_pose')}: ego poses of scene {scene_name}: {exc}") from exc

    try:
        safe_component(scene_name, f"scene name in {_table(tables, 'scene')}")  # it names the Occ3D folder
    except UnsafePathError as exc:
        raise NuScenesFormatError(str(exc)) from None
    occ3d = Occ3DLocator(tables.root) if occ3d is None else occ3d
    has_gt = occ3d.has_scene(scene_name)
    keyframes = []
    for token in sample_tokens:
        sample = tables.get("sample", token)
        lidar_token = sample["data"].get(LIDAR_CHANNEL)
        stamp_us = int(tables.get("sample_data", lidar_token)["timestamp"]) if lidar_token else int(sample["timestamp"])
        labels = None
        if has_gt:
            labels = occ3d.label_file(scene_name, token)
            if not labels.is_file():
                raise NuScenesFormatError(f"Occ3D ground truth of scene {scene_name} ({occ3d.root}) lacks keyframe "
                                          f"{token}: {labels} does not exist")
        keyframes.append(Keyframe(token, stamp_us * 1000, labels))
    if not any(frames.get(c) for c in CAMERA_CHANNELS):
        raise NuScenesFormatError(f"{sd_table}: scene {scene_name} has no camera sample_data")
    return SceneStreams(
        name=scene_name, token=scene["token"], cameras={c: frames[c] for c in CAMERA_CHANNELS if c in frames},
        lidar=frames.get(LIDAR_CHANNEL, []), extrinsics=extrinsics, ego=ego, keyframes=keyframes)


__all__ = ["SensorFrame", "Extrinsic", "Keyframe", "SceneStreams", "gather_scene"]
