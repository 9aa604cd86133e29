"""Scene splits: which scenes of a version belong to "train" / "val".

Sources, in the order `resolve_split` tries them:

1. an explicit split file (JSON ``{"train": [...], "val": [...]}`` or an Occ3D-style
   ``{"train_split": [...], "val_split": [...]}``);
2. ``<root>/annotations.json`` (Occ3D-nuScenes ships it; `gem-synth` writes one);
3. the official nuScenes *mini* split (``v1.0-mini``: 8 train / 2 val scenes, from the devkit's
   ``splits.py``).

The official 700/150 trainval lists are not reproduced here (they are long and must be exact): for
``v1.0-trainval`` use Occ3D's ``annotations.json`` (its train_split/val_split are those lists) or a
split file. ``"all"`` selects every scene of the version.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path

from gem_core.data.occ3d import Occ3DFormatError, load_annotation_splits

MINI_TRAIN: tuple[str, ...] = (
    "scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
    "scene-1100",
)
MINI_VAL: tuple[str, ...] = ("scene-0103", "scene-0916")


def deterministic_split(scene_names: Sequence[str], val_fraction: float = 0.25) -> dict[str, list[str]]:
    """Split scene names by a hash of the name (stable across runs and machines).

    Scenes are ranked by SHA-1 of their name; the first ``round(val_fraction * n)`` (at least one when
    there are two or more scenes) form "val". Order inside each split follows ``scene_names``.
    """
    names = list(scene_names)
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(val_fraction * len(names)))
    if len(names) >= 2 and val_fraction > 0:
        n_val = max(1, n_val)
    ranked = sorted(names, key=lambda n: hashlib.sha1(n.encode()).hexdigest())
    val = set(ranked[:n_val])
    return {"train": [n for n in names if n not in val], "val": [n for n in names if n in val]}


def load_split_file(path: str | Path) -> dict[str, list[str]]:
    """Read a split file: ``{"train": [...], "val": [...]}`` or Occ3D's ``train_split``/``val_split``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"split file {path} does not exist")
    with open(path, encoding="utf-8") as f:
        try:
            content = json.load(f)
        except json.JSONDecodeError as exc:
            raise Occ3DFormatError(f"split file {path} is not valid JSON: {exc}") from exc
    if isinstance(content, dict) and "train_split" in content:
        return load_annotation_splits(path)
    if not isinstance(content, dict) or not all(
            isinstance(content.get(k), list) for k in ("train", "val")):
        raise Occ3DFormatError(f"split file {path} must hold lists 'train' and 'val' (or 'train_split'/'val_split')")
    return {"train": list(content["train"]), "val": list(content["val"])}


def resolve_split(root: str | Path, version: str, split: str, available: Sequence[str],
                  split_file: str | Path | None = None,
                  annotation_splits: dict[str, list[str]] | None = None) -> list[str]:
    """Scene names of ``split`` ("train", "val", "mini_train", "mini_val" or "all"), kept in table order.

    Args:
        root: the Occ3D root (where ``annotations.json`` may lie).
        version: table version, e.g. "v1.0-trainval".
        split: the split's name.
        available: scene names present in the version's scene table (table order).
        split_file: optional explicit split file (takes precedence).
        annotation_splits: the splits of ``<root>/annotations.json`` when the caller already parsed it.

    Raises:
        ValueError: unknown split, no source for it, or a listed scene missing from the tables.
    """
    available = list(available)
    if split == "all":
        return available
    if split in ("mini_train", "mini_val"):
        names = list(MINI_TRAIN if split == "mini_train" else MINI_VAL)
        source = "the official nuScenes mini split"
    elif split in ("train", "val"):
        ann = Path(root) / "annotations.json"
        if split_file is not None:
            names, source = load_split_file(split_file)[split], str(split_file)
        elif annotation_splits is not None:
            names, source = list(annotation_splits[split]), str(ann)
        elif ann.is_file():
            names, source = load_annotation_splits(ann)[split], str(ann)
        elif version == "v1.0-mini":
            names = list(MINI_TRAIN if split == "train" else MINI_VAL)
            source = "the official nuScenes mini split"
        else:
            raise ValueError(
                f"no scene split for {version!r} split {split!r}: put Occ3D's annotations.json in {root} "
                "(or pass --occ3d-root), pass a split file, or use split='all'")
    else:
        raise ValueError(f"unknown split {split!r}: use 'train', 'val', 'mini_train', 'mini_val' or 'all'")
    # A split list may name scenes this copy lacks (a partial download, the mini tables with Occ3D's
    # full lists): keep the ones present, in table order, and refuse only an empty result.
    wanted = set(names)
    selected = [n for n in available if n in wanted]
    if names and not selected:
        raise ValueError(f"split {split!r} from {source} names none of the {len(available)} scenes of {version}")
    return selected


__all__ = ["MINI_TRAIN", "MINI_VAL", "deterministic_split", "load_split_file", "resolve_split"]
