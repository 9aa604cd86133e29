"""GEM core: the Gaussian Evolution Model in plain PyTorch (no ROS).

The main public names are re-exported here lazily (the submodule is imported on first access), so
``import gem_core`` stays cheap; everything else lives in its own module (``gem_core.refiner``, ...).
Console entry points: ``gem_core.train``, ``gem_core.evaluate``.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    # configuration and presets
    "GridConfig": "config", "OCC3D_GRID": "config", "ModelConfig": "config", "TrainConfig": "config",
    "PAPER": "config", "SMALL": "config", "GAUSSIANS_6400": "config", "GAUSSIANS_12800": "config",
    "UNIFIED_VELOCITY": "config", "FULL_4D": "config", "PRESETS": "config",
    # classes
    "CLASS_NAMES": "classes", "NUM_CLASSES": "classes", "FREE": "classes", "DYNAMIC_CLASSES": "classes",
    # the Gaussian world and splatting
    "GaussianWorld": "gaussians", "FullGaussianWorld": "gaussians", "SlicedGaussians": "gaussians",
    "splat_to_voxels": "splat", "splat_sparse": "splat", "SparseOccupancy": "splat",
    # the network
    "GEM": "model", "GEMInput": "model", "GEMOutput": "model", "FrameFeatures": "backbone",
    "ego_induced_velocity": "heads", "plan_pose_at": "heads",
    # streaming inference (gem_node, gem-bag-infer)
    "StreamingEngine": "streaming", "Forecast": "streaming",
    # training and evaluation
    "gem_loss": "losses", "LossTerms": "losses", "OccupancyMetrics": "metrics", "PlanningMetrics": "metrics",
    "save_checkpoint": "checkpoint", "load_checkpoint": "checkpoint", "load_model": "checkpoint",
    # data
    "Sample": "data", "Batch": "data", "collate_samples": "data", "OccDataset": "data",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'gem_core' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"gem_core.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
