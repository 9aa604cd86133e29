"""A small reader of the nuScenes JSON schema (the devkit needs numpy<2, so we read the tables ourselves).

Layout read: ``<root>/<version>/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,log}.json``
(other tables such as category/instance/sample_annotation are loaded when present). Names and
conventions are the devkit's: tokens are strings, timestamps are microseconds, quaternions are
(w, x, y, z), calibrated_sensor poses are sensor -> ego body, ego_pose poses are ego body -> global.

Like ``nuscenes.NuScenes.__init__`` the reader rebuilds the indexes that are not stored in the JSON:
``sample_data['channel']``, ``sample_data['sensor_modality']`` and ``sample['data']`` (channel ->
sample_data token of that sample's key frame), plus ``scene['sample_tokens']`` (keyframes in order).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from gem_core.data.paths import UnsafePathError, path_inside
from gem_core.geometry import pose_matrix_wxyz

REQUIRED_TABLES: tuple[str, ...] = (
    "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log",
)
OPTIONAL_TABLES: tuple[str, ...] = ("category", "attribute", "visibility", "instance", "sample_annotation", "map")

_REQUIRED_FIELDS: dict[str, tuple[str, ...]] = {
    "scene": ("token", "name", "log_token", "nbr_samples", "first_sample_token", "last_sample_token"),
    "sample": ("token", "timestamp", "scene_token", "prev", "next"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "filename",
                    "timestamp", "is_key_frame", "prev", "next"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "sensor": ("token", "channel", "modality"),
    "log": ("token",),
}


class NuScenesFormatError(ValueError):
    """A nuScenes table or file does not follow the schema; the message names the file and field."""


class NuScenesTables:
    """The nuScenes tables of one version, indexed by token.

    Args:
        root: dataset root (the folder holding ``<version>/``, ``samples/``, ``sweeps/``, ``gts/``).
        version: e.g. ``"v1.0-trainval"``, ``"v1.0-mini"``, ``"v1.0-synth"``.
        keyframes_only: keep only key-frame sample_data records and the ego poses they use (dropped
            while parsing, so the 2.6M sweep records of trainval never sit in memory together);
            sample_data prev/next may then name dropped records.
        annotations: load category, attribute, visibility, instance and sample_annotation when present
            (False skips them: training from occupancy labels needs no boxes).

    Raises:
        NuScenesFormatError: a required table is missing, is not valid JSON, lacks a field, or a
            token reference is dangling; the message names the file.
    """

    def __init__(self, root: str | Path, version: str = "v1.0-trainval", keyframes_only: bool = False,
                 annotations: bool = True) -> None:
        self.root = Path(root)
        self.version = version
        self.table_dir = self.root / version
        if not self.table_dir.is_dir():
            raise NuScenesFormatError(f"nuScenes table folder {self.table_dir} does not exist")
        self.tables: dict[str, list[dict[str, Any]]] = {}
        keep: dict[str, Any] = {}
        if keyframes_only:
            keep["sample_data"] = lambda rec: "is_key_frame" not in rec or bool(rec["is_key_frame"])
        for name in ("sample_data", *(n for n in REQUIRED_TABLES if n != "sample_data")):
            if name == "ego_pose" and keyframes_only:
                used = {sd.get("ego_pose_token") for sd in self.tables["sample_data"]}
                keep["ego_pose"] = lambda rec, used=used: "token" not in rec or rec["token"] in used
            self.tables[name] = self._load_table(name, required=True, keep=keep.get(name))
        self.tables = {name: self.tables[name] for name in REQUIRED_TABLES}
        for name in OPTIONAL_TABLES:
            if name != "map" and not annotations:
                continue
            if (self.table_dir / f"{name}.json").exists():
                self.tables[name] = self._load_table(name, required=False)
        self._index: dict[str, dict[str, dict[str, Any]]] = {
            name: {rec["token"]: rec for rec in records} for name, records in self.tables.items()
        }
        self._rebuild_devkit_indexes()

    # ----------------------------------------------------------------------------------------- loading
    def _load_table(self, name: str, required: bool, keep: Any = None) -> list[dict[str, Any]]:
        """Parse one table; ``keep(record) -> bool`` drops records while parsing (None keeps all)."""
        path = self.table_dir / f"{name}.json"
        if not path.exists():
            raise NuScenesFormatError(f"nuScenes table {path} is missing")
        hook = None if keep is None else (lambda rec: rec if keep(rec) else None)
        try:
            with open(path, encoding="utf-8") as f:
                records = json.load(f, object_hook=hook)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise NuScenesFormatError(f"nuScenes table {path} is not valid JSON: {exc}") from exc
        if not isinstance(records, list):
            raise NuScenesFormatError(f"nuScenes table {path} must hold a JSON list of records")
        if keep is not None:
            records = [rec for rec in records if rec is not None]
        needed = _REQUIRED_FIELDS.get(name, ("token",))
        for i, rec in enumerate(records):
            if not isinstance(rec, dict):
                raise NuScenesFormatError(f"{path}: record {i} is not a JSON object")
            missing = [k for k in needed if k not in rec]
            if missing:
                raise NuScenesFormatError(f"{path}: record {i} (token {rec.get('token')!r}) lacks field(s) {missing}")
        return records

    def _rebuild_devkit_indexes(self) -> None:
        """Add sample_data['channel'/'sensor_modality'], sample['data'] and scene['sample_tokens']."""
        for sd in self.tables["sample_data"]:
            cs = self._lookup("calibrated_sensor", sd["calibrated_sensor_token"], "sample_data", sd["token"])
            sensor = self._lookup("sensor", cs["sensor_token"], "calibrated_sensor", cs["token"])
            sd["channel"] = sensor["channel"]
            sd["sensor_modality"] = sensor["modality"]
            self._lookup("ego_pose", sd["ego_pose_token"], "sample_data", sd["token"])
        for sample in self.tables["sample"]:
            sample["data"] = {}
            sample["anns"] = []
            self._lookup("scene", sample["scene_token"], "sample", sample["token"])
        for sd in self.tables["sample_data"]:
            if sd["is_key_frame"]:
                sample = self._lookup("sample", sd["sample_token"], "sample_data", sd["token"])
                sample["data"][sd["channel"]] = sd["token"]
        for ann in self.tables.get("sample_annotation", []):
            if ann.get("sample_token") in self._index["sample"]:
                self._index["sample"][ann["sample_token"]]["anns"].append(ann["token"])
        for scene in self.tables["scene"]:
            tokens = []
            token = scene["first_sample_token"]
            while token:
                sample = self._lookup("sample", token, "scene", scene["token"])
                if sample["scene_token"] != scene["token"]:
                    raise NuScenesFormatError(
                        f"{self.table_dir / 'sample.json'}: sample {token} is linked from scene {scene['name']} "
                        f"but has scene_token {sample['scene_token']}")
                tokens.append(token)
                if len(tokens) > len(self.tables["sample"]):
                    raise NuScenesFormatError(f"{self.table_dir / 'sample.json'}: prev/next chain of scene "
                                              f"{scene['name']} loops")
                token = sample["next"]
            scene["sample_tokens"] = tokens

    def _lookup(self, table: str, token: str, from_table: str, from_token: str) -> dict[str, Any]:
        try:
            return self._index[table][token]
        except KeyError:
            raise NuScenesFormatError(
                f"{self.table_dir / (from_table + '.json')}: record {from_token} refers to {table} token "
                f"{token!r}, which is not in {self.table_dir / (table + '.json')}") from None

    # ------------------------------------------------------------------------------------------ access
    def get(self, table: str, token: str) -> dict[str, Any]:
        """The record of ``table`` with ``token`` (as ``NuScenes.get``)."""
        if table not in self._index:
            raise KeyError(f"table {table!r} is not loaded from {self.table_dir}")
        try:
            return self._index[table][token]
        except KeyError:
            raise KeyError(f"token {token!r} is not in {self.table_dir / (table + '.json')}") from None

    @property
    def scenes(self) -> list[dict[str, Any]]:
        return self.tables["scene"]

    def scene_by_name(self, name: str) -> dict[str, Any]:
        for scene in self.tables["scene"]:
            if scene["name"] == name:
                return scene
        raise KeyError(f"scene {name!r} is not in {self.table_dir / 'scene.json'}")

    def sample_data_path(self, sd_token: str) -> Path:
        """Path of a sample_data record's file (under the dataset root).

        Raises:
            NuScenesFormatError: its ``filename`` would lead outside the dataset root.
        """
        filename = self.get("sample_data", sd_token)["filename"]
        try:
            return path_inside(self.root, filename,
                               what=f"{self.table_dir / 'sample_data.json'}: sample_data {sd_token} filename")
        except UnsafePathError as exc:
            raise NuScenesFormatError(str(exc)) from None

    def ego_pose_matrix(self, sd_token: str) -> np.ndarray:
        """[4, 4] float64 ego body -> global at a sample_data's timestamp."""
        pose = self.get("ego_pose", self.get("sample_data", sd_token)["ego_pose_token"])
        return pose_matrix_wxyz(pose["translation"], pose["rotation"])

    def sensor_to_ego_matrix(self, sd_token: str) -> np.ndarray:
        """[4, 4] float64 sensor -> ego body of a sample_data's calibrated sensor."""
        cs = self.get("calibrated_sensor", self.get("sample_data", sd_token)["calibrated_sensor_token"])
        return pose_matrix_wxyz(cs["translation"], cs["rotation"])

    def camera_intrinsic(self, sd_token: str) -> np.ndarray:
        """[3, 3] float64 camera matrix K (pixels of the stored image)."""
        sd = self.get("sample_data", sd_token)
        cs = self.get("calibrated_sensor", sd["calibrated_sensor_token"])
        k = np.asarray(cs["camera_intrinsic"], dtype=np.float64)
        if k.shape != (3, 3):
            raise NuScenesFormatError(
                f"{self.table_dir / 'calibrated_sensor.json'}: camera_intrinsic of {cs['token']} "
                f"(channel {sd['channel']}) must be 3x3, got shape {k.shape}")
        return k

    def keyframe_data(self, sample_token: str, channel: str) -> str:
        """The sample_data token of ``channel`` at a keyframe."""
        sample = self.get("sample", sample_token)
        try:
            return sample["data"][channel]
        except KeyError:
            raise NuScenesFormatError(
                f"{self.table_dir / 'sample_data.json'}: sample {sample_token} has no key-frame "
                f"sample_data for channel {channel}") from None


__all__ = [
    "NuScenesTables", "NuScenesFormatError", "REQUIRED_TABLES",
]
