"""Occ3D-nuScenes ground truth: ``labels.npz`` files, ``annotations.json`` and the voxel grid.

Layout: ``<root>/gts/<scene_name>/<sample_token>/labels.npz`` with keys ``semantics``, ``mask_lidar``,
``mask_camera``, each uint8 [200, 200, 16] in axis order (x, y, z), in the ego frame at the keyframe's
LIDAR_TOP timestamp. Voxel [i, j, k] has its centre at
(x_min + (i + 0.5) v, y_min + (j + 0.5) v, z_min + (k + 0.5) v) (see ``GridConfig``).
``<root>/annotations.json`` (Occ3D) holds ``train_split``, ``val_split`` and ``scene_infos``
(``scene_infos[scene][token]['gt_path']`` names each keyframe's label file, relative to the Occ3D root).

Occ3D-nuScenes ships as its own folder (``gts/``, ``annotations.json``, ``imgs/``); the tools take it
as ``--occ3d-root`` (default: the nuScenes root, for a copy with ``gts/`` inside it).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gem_core.classes import FREE, NUM_CLASSES
from gem_core.config import OCC3D_GRID, GridConfig
from gem_core.data.paths import UnsafePathError, path_inside, safe_component

LABEL_KEYS: tuple[str, ...] = ("semantics", "mask_lidar", "mask_camera")

GT_MATCH_NS = 100_000_000
"""ns: the ground-truth cloud (``/occ3d/ground_truth``, 2 Hz keyframes) within 0.1 s of observation + t is the
one a forecast for t is scored against (gem-bag-infer, the demo)."""


class Occ3DFormatError(ValueError):
    """An Occ3D file is missing keys, has the wrong shape/dtype or values; the message names the file."""


@dataclass(frozen=True)
class Occ3DLabels:
    """The content of one ``labels.npz``.

    Attributes:
        semantics: [X, Y, Z] uint8 class indices 0..17 (17 = free).
        mask_lidar: [X, Y, Z] bool lidar-visibility mask.
        mask_camera: [X, Y, Z] bool camera-visibility mask.
    """

    semantics: np.ndarray
    mask_lidar: np.ndarray
    mask_camera: np.ndarray


def label_path(root: str | Path, scene_name: str, sample_token: str) -> Path:
    """``<root>/gts/<scene_name>/<sample_token>/labels.npz``.

    Raises:
        UnsafePathError: the scene name or token would lead outside ``<root>/gts`` (gem_core.data.paths).
    """
    return path_inside(Path(root) / "gts", safe_component(scene_name, "Occ3D scene name"),
                       safe_component(sample_token, "Occ3D sample token"), "labels.npz",
                       what="Occ3D label path of scene/token")


def load_labels(path: str | Path, grid: GridConfig = OCC3D_GRID) -> Occ3DLabels:
    """Read and validate one ``labels.npz``.

    Raises:
        FileNotFoundError: the file does not exist (message names it).
        Occ3DFormatError: unreadable file, missing key, wrong shape or out-of-range class.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Occ3D label file {path} does not exist")
    try:
        with np.load(path) as data:
            arrays = {}
            for key in LABEL_KEYS:
                if key not in data.files:
                    raise Occ3DFormatError(f"Occ3D label file {path} lacks key {key!r} (has {data.files})")
                arrays[key] = data[key]
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        if isinstance(exc, Occ3DFormatError):
            raise
        raise Occ3DFormatError(f"Occ3D label file {path} cannot be read: {exc}") from exc
    for key, arr in arrays.items():
        if arr.shape != grid.shape:
            raise Occ3DFormatError(f"Occ3D label file {path}: {key} has shape {arr.shape}, expected {grid.shape}")
    sem = arrays["semantics"]
    if sem.size and int(sem.max()) >= NUM_CLASSES:
        raise Occ3DFormatError(f"Occ3D label file {path}: semantics holds class {int(sem.max())} >= {NUM_CLASSES}")
    return Occ3DLabels(
        semantics=sem.astype(np.uint8, copy=False),
        mask_lidar=arrays["mask_lidar"].astype(bool),
        mask_camera=arrays["mask_camera"].astype(bool),
    )


def save_labels(path: str | Path, labels: Occ3DLabels) -> None:
    """Write a ``labels.npz`` (uint8 arrays, compressed) byte-identically for identical content.

    The archive is written with fixed zip timestamps so that the same labels give the same bytes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "semantics": np.ascontiguousarray(labels.semantics, dtype=np.uint8),
        "mask_lidar": np.ascontiguousarray(labels.mask_lidar, dtype=np.uint8),
        "mask_camera": np.ascontiguousarray(labels.mask_camera, dtype=np.uint8),
    }
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in LABEL_KEYS:
            buf = io.BytesIO()
            np.lib.format.write_array(buf, arrays[key], allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)


def resolve_gt_path(root: str | Path, gt_path: str) -> Path:
    """The label file that an ``annotations.json`` ``gt_path`` names, under the Occ3D ``root``.

    A relative path is taken from ``root`` (a leading ``./`` dropped); a path naming a folder gets
    ``labels.npz`` appended; a path with a foreign prefix (``data/occ3d/gts/...``) that does not exist
    under ``root`` is retried from its ``gts/`` part.
    """
    root = Path(root)
    raw = Path(gt_path)
    if raw.is_absolute():
        raise UnsafePathError(f"Occ3D gt_path {gt_path!r} is absolute: it must name a file inside {root}")
    path = path_inside(root, str(Path(*[p for p in raw.parts if p != "."])), what="Occ3D gt_path")
    if path.suffix != ".npz":
        path = path / "labels.npz"
    if not path.is_file() and "gts" in path.parts:
        parts = path.parts
        tail = path_inside(root, str(Path(*parts[len(parts) - 1 - parts[::-1].index("gts"):])), what="Occ3D gt_path")
        if tail.is_file():
            return tail
    return path


@dataclass(frozen=True)
class Occ3DAnnotations:
    """What the project reads from an Occ3D ``annotations.json``.

    Attributes:
        splits: {"train": [scene names], "val": [...]}.
        gt_paths: {(scene name, sample token): gt_path as written}; empty when the file has none.
        timestamps: {(scene name, sample token): keyframe timestamp, µs} where the file gives one.
    """

    splits: dict[str, list[str]]
    gt_paths: dict[tuple[str, str], str]
    timestamps: dict[tuple[str, str], int]

    def scene_frames(self, scene: str) -> list[tuple[str, int]]:
        """(token, timestamp µs) of a scene's frames that carry a timestamp, in time order."""
        return sorted(((tok, ts) for (sc, tok), ts in self.timestamps.items() if sc == scene), key=lambda x: x[1])


class Occ3DLocator:
    """Where the label files of an Occ3D root are: ``gt_path`` of ``annotations.json`` when it names one,
    else ``<root>/gts/<scene>/<token>/labels.npz``.

    Args:
        root: the Occ3D folder (``gts/``, ``annotations.json``); the nuScenes root when Occ3D lies inside it.

    Raises:
        FileNotFoundError: ``root`` does not exist.
        Occ3DFormatError: a broken ``annotations.json``.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"Occ3D root {self.root} does not exist")
        ann = self.root / "annotations.json"
        self.annotations: Occ3DAnnotations | None = load_annotations(ann) if ann.is_file() else None

    def label_file(self, scene_name: str, sample_token: str) -> Path:
        """The labels.npz of one keyframe (not checked for existence)."""
        given = self.annotations.gt_paths.get((scene_name, sample_token)) if self.annotations else None
        return resolve_gt_path(self.root, given) if given else label_path(self.root, scene_name, sample_token)

    def has_scene(self, scene_name: str) -> bool:
        """Whether this root holds ground truth of the scene (annotations.json lists it, or gts/<scene>/ exists)."""
        if self.annotations is not None and any(sc == scene_name for sc, _ in self.annotations.gt_paths):
            return True
        return path_inside(self.root / "gts", safe_component(scene_name, "Occ3D scene name"),
                           what="Occ3D scene folder").is_dir()


def load_annotations(path: str | Path) -> Occ3DAnnotations:
    """Read the splits and every frame's ``gt_path`` of an Occ3D ``annotations.json`` (parsed once).

    Raises:
        Occ3DFormatError: not JSON, splits missing, or ``scene_infos`` not a mapping of mappings.
    """
    path = Path(path)
    ann = _read_annotations_json(path)
    splits = _splits_of(ann, path)
    gt_paths: dict[tuple[str, str], str] = {}
    timestamps: dict[tuple[str, str], int] = {}
    infos = ann.get("scene_infos", {}) if isinstance(ann, dict) else {}
    if not isinstance(infos, dict):
        raise Occ3DFormatError(f"Occ3D annotations {path}: 'scene_infos' must map scene names to frames")
    for scene, frames in infos.items():
        if not isinstance(frames, dict):
            raise Occ3DFormatError(f"Occ3D annotations {path}: scene_infos[{scene!r}] must map tokens to frames")
        for token, frame in frames.items():
            if isinstance(frame, dict) and isinstance(frame.get("gt_path"), str):
                gt_paths[(scene, token)] = frame["gt_path"]
            if isinstance(frame, dict) and isinstance(frame.get("timestamp"), (int, float)):
                timestamps[(scene, token)] = int(frame["timestamp"])
    return Occ3DAnnotations(splits, gt_paths, timestamps)


def voxel_centres(grid: GridConfig = OCC3D_GRID) -> np.ndarray:
    """[X, Y, Z, 3] float64 voxel-centre coordinates in the ego frame, metres."""
    axes = [lo + (np.arange(n) + 0.5) * grid.voxel_size
            for (lo, _), n in zip((grid.x_range, grid.y_range, grid.z_range), grid.shape)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def voxel_indices(points: np.ndarray, grid: GridConfig = OCC3D_GRID) -> tuple[np.ndarray, np.ndarray]:
    """Which voxel holds each point.

    Args:
        points: [P, 3] m in the grid's frame (ego frame).

    Returns:
        (index [P, 3] int64 (i, j, k), inside [P] bool: the index lies in the grid).
    """
    xyz = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    idx = np.floor((xyz - np.array(grid.origin)) / grid.voxel_size).astype(np.int64)
    return idx, np.all((idx >= 0) & (idx < np.array(grid.shape)), axis=1)


def dense_labels(centres: np.ndarray, labels: np.ndarray, grid: GridConfig = OCC3D_GRID) -> np.ndarray:
    """Dense labels from a sparse list of voxels (a cloud of voxel centres, as gem_node and gem-bag-infer
    publish them).

    Args:
        centres: [P, 3] m in the grid's frame; points outside the grid are dropped.
        labels: [P] class indices in [0, NUM_CLASSES) (any integer dtype).
        grid: the voxel grid.

    Returns:
        [X, Y, Z] uint8 (Occ3D's dtype), FREE where no point landed.
    """
    dense = np.full(grid.shape, FREE, dtype=np.uint8)
    idx, inside = voxel_indices(centres, grid)
    i, j, k = idx[inside].T
    dense[i, j, k] = np.asarray(labels).reshape(-1)[inside]
    return dense


def dense_ground_truth(points: np.ndarray, grid: GridConfig = OCC3D_GRID) -> tuple[np.ndarray, np.ndarray]:
    """(semantics [X, Y, Z] uint8, camera mask [X, Y, Z] bool) of an ``/occ3d/ground_truth`` cloud: the
    ``semantics`` and ``mask_camera`` of :class:`Occ3DLabels`, in the same dtypes.

    Args:
        points: [P] structured array with fields x, y, z (float, m, ego frame at the cloud's stamp), label
            (class index) and visible (0/1): every occupied voxel and every camera-visible one, as the
            converter writes it (``bags.messages.parse_pointcloud2`` reads it so). Voxels not listed are free
            and not camera-visible; points outside ``grid`` are dropped.
        grid: the voxel grid of the cloud.
    """
    idx, inside = voxel_indices(np.stack([points["x"], points["y"], points["z"]], 1), grid)
    i, j, k = idx[inside].T
    semantics = np.full(grid.shape, FREE, dtype=np.uint8)
    semantics[i, j, k] = points["label"][inside]
    mask = np.zeros(grid.shape, dtype=bool)
    mask[i, j, k] = points["visible"][inside].astype(bool)
    return semantics, mask


def empty_labels(grid: GridConfig = OCC3D_GRID) -> Occ3DLabels:
    """All-free, unobserved labels."""
    return Occ3DLabels(np.full(grid.shape, FREE, np.uint8), np.zeros(grid.shape, bool), np.zeros(grid.shape, bool))


def load_annotation_splits(path: str | Path) -> dict[str, list[str]]:
    """``{"train": [...scene names], "val": [...]}`` from an Occ3D ``annotations.json``.

    Raises:
        Occ3DFormatError: not JSON, or ``train_split``/``val_split`` missing or not lists of names.
    """
    path = Path(path)
    return _splits_of(_read_annotations_json(path), path)


def _read_annotations_json(path: Path) -> object:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise Occ3DFormatError(f"Occ3D annotations {path} is not valid JSON: {exc}") from exc


def _splits_of(ann: object, path: Path) -> dict[str, list[str]]:
    out = {}
    for split, key in (("train", "train_split"), ("val", "val_split")):
        names = ann.get(key) if isinstance(ann, dict) else None
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise Occ3DFormatError(f"Occ3D annotations {path}: {key!r} must be a list of scene names")
        out[split] = names
    return out


__all__ = [
    "LABEL_KEYS", "GT_MATCH_NS", "Occ3DLabels", "Occ3DFormatError", "label_path", "load_labels", "save_labels",
    "voxel_centres", "voxel_indices", "dense_labels", "dense_ground_truth", "empty_labels", "load_annotation_splits",
    "load_annotations", "Occ3DAnnotations", "resolve_gt_path", "Occ3DLocator",
]
