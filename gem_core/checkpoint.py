"""Saving and loading GEM checkpoints (safe: ``torch.load(weights_only=True)`` only).

A checkpoint is a ``torch.save``-d dict of plain types and tensors::

    {"format": "gem-checkpoint", "format_version": 1,
     "model": state_dict, "model_config": {ModelConfig fields, grid as a dict},
     "train_config": {TrainConfig fields} | None,
     "optimizer": state_dict | None, "scheduler": state_dict | None,
     "epoch": int, "step": int, "metrics": {str: float}}

:func:`load_model` rebuilds the network from the stored :class:`ModelConfig` and refuses (ValueError
naming the file and the differing fields) a checkpoint whose configuration or tensor shapes do not
match the preset the caller expects; the ROS node relies on that.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from gem_core.config import GridConfig, ModelConfig, TrainConfig

__all__ = [
    "CHECKPOINT_FORMAT",
    "Checkpoint",
    "model_config_to_dict",
    "model_config_from_dict",
    "config_differences",
    "save_checkpoint",
    "load_checkpoint",
    "load_model",
    "export_release",
]

CHECKPOINT_FORMAT = "gem-checkpoint"
_FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    """The content of a checkpoint file (tensors on the device given to :func:`load_checkpoint`)."""

    model_state: dict[str, torch.Tensor]
    model_config: ModelConfig
    train_config: TrainConfig | None
    optimizer_state: dict[str, Any] | None
    scheduler_state: dict[str, Any] | None
    epoch: int
    step: int
    metrics: dict[str, float]


def _plain(value: Any) -> Any:
    """Tuples -> lists recursively (plain, JSON-like values)."""
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def model_config_to_dict(cfg: ModelConfig) -> dict[str, Any]:
    """A :class:`ModelConfig` as a dict of plain values (the grid as a nested dict, tuples as lists)."""
    return _plain(dataclasses.asdict(cfg))


def _dataclass_from_dict(cls: type, data: dict[str, Any], source: str) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{source}: unknown {cls.__name__} fields {unknown} (checkpoint from a newer version?)")
    kwargs = {}
    for name, value in data.items():
        if isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[name] = value
    return cls(**kwargs)


def model_config_from_dict(data: dict[str, Any], source: str = "model_config") -> ModelConfig:
    """Inverse of :func:`model_config_to_dict`; fields absent from ``data`` take their defaults."""
    data = dict(data)
    if "grid" in data and isinstance(data["grid"], dict):
        data["grid"] = _dataclass_from_dict(GridConfig, data["grid"], source + ".grid")
    return _dataclass_from_dict(ModelConfig, data, source)


def config_differences(a: ModelConfig, b: ModelConfig) -> list[str]:
    """Human-readable 'field: a != b' lines for the fields where two configs differ."""
    da, db = model_config_to_dict(a), model_config_to_dict(b)
    return [f"{k}: {da[k]!r} != {db[k]!r}" for k in da if da[k] != db.get(k)]


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    model_config: ModelConfig,
    *,
    train_config: TrainConfig | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    epoch: int = 0,
    step: int = 0,
    metrics: dict[str, float] | None = None,
) -> Path:
    """Write a checkpoint atomically (``<path>.tmp`` then rename).

    Args:
        path: output file (parents created).
        model: the network (a DistributedDataParallel wrapper is unwrapped).
        model_config: its configuration.
        train_config, optimizer, scheduler: optional training state for resuming.
        epoch: epochs completed; step: optimiser steps completed.
        metrics: scalar metrics to keep with the weights.

    Returns:
        The path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module = model.module if hasattr(model, "module") and isinstance(model.module, nn.Module) else model
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": _FORMAT_VERSION,
        "model": {k: v.detach().cpu() for k, v in module.state_dict().items()},
        "model_config": model_config_to_dict(model_config),
        "train_config": _plain(dataclasses.asdict(train_config)) if train_config is not None else None,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "epoch": int(epoch),
        "step": int(step),
        "metrics": {k: float(v) for k, v in (metrics or {}).items()},
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint with ``torch.load(weights_only=True)``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a GEM checkpoint, unreadable / malformed, or its weights hold NaN / inf (the
            message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        raw = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError ... for bad files
        raise ValueError(f"checkpoint {path} cannot be read safely (weights_only=True): {exc}") from exc
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path} is not a GEM checkpoint (missing format={CHECKPOINT_FORMAT!r})")
    for key in ("model", "model_config"):
        if key not in raw:
            raise ValueError(f"checkpoint {path} lacks the {key!r} entry")
    _check_finite_weights(raw["model"], path)
    train_cfg = None
    if raw.get("train_config") is not None:
        train_cfg = _dataclass_from_dict(TrainConfig, raw["train_config"], f"checkpoint {path}: train_config")
    return Checkpoint(
        model_state=raw["model"],
        model_config=model_config_from_dict(raw["model_config"], f"checkpoint {path}: model_config"),
        train_config=train_cfg,
        optimizer_state=raw.get("optimizer"),
        scheduler_state=raw.get("scheduler"),
        epoch=int(raw.get("epoch", 0)),
        step=int(raw.get("step", 0)),
        metrics=dict(raw.get("metrics", {})),
    )


def _check_finite_weights(state: Any, path: Path) -> None:
    """Refuse weights holding NaN or infinity (a diverged training run): such a network answers every input
    with NaN, so a tool that loads it would start as "ready" and then fail every inference.

    Raises:
        ValueError: naming the file and the first tensors at fault.
    """
    if not isinstance(state, dict):
        raise ValueError(f"checkpoint {path}: its 'model' entry is not a state dict")
    bad = [k for k, v in state.items()
           if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise ValueError(f"checkpoint {path} holds non-finite weights (NaN or inf) in {len(bad)} tensor(s), e.g. "
                         f"{', '.join(bad[:3])}: refused (a diverged training run?)")


def load_model(
    path: str | Path,
    expected_cfg: ModelConfig | None = None,
    device: str | torch.device = "cpu",
) -> tuple[nn.Module, ModelConfig]:
    """Build a GEM from a checkpoint and load its weights.

    Args:
        path: checkpoint file written by :func:`save_checkpoint`.
        expected_cfg: the configuration the caller needs (e.g. the node's preset); None accepts the
            stored one.
        device: where the model goes.

    Returns:
        (model in eval mode on ``device``, its ModelConfig).

    Raises:
        ValueError: the stored configuration differs from ``expected_cfg`` (lists the fields), or the
            weights do not fit the network built from it (missing / unexpected keys, shape mismatch).
    """
    from gem_core.model import GEM  # the network module; imported here so that checkpoint I/O stays light

    ckpt = load_checkpoint(path, map_location="cpu")
    cfg = ckpt.model_config
    if expected_cfg is not None and cfg != expected_cfg:
        diffs = "; ".join(config_differences(cfg, expected_cfg))
        raise ValueError(f"checkpoint {path} was trained with another model configuration than the one requested "
                         f"(checkpoint != requested): {diffs}")
    model = GEM(cfg)
    own = model.state_dict()
    missing = sorted(set(own) - set(ckpt.model_state))
    unexpected = sorted(set(ckpt.model_state) - set(own))
    bad_shapes = [f"{k}: {tuple(ckpt.model_state[k].shape)} vs {tuple(v.shape)}"
                  for k, v in own.items() if k in ckpt.model_state and ckpt.model_state[k].shape != v.shape]
    if missing or unexpected or bad_shapes:
        raise ValueError(f"checkpoint {path} does not fit GEM({cfg}): missing {missing[:5]}, "
                         f"unexpected {unexpected[:5]}, shape mismatches {bad_shapes[:5]}")
    model.load_state_dict(ckpt.model_state, strict=True)
    return model.to(device).eval(), cfg


def export_release(
    src: str | Path,
    dst: str | Path,
    *,
    dtype: torch.dtype = torch.float16,
    model_config: ModelConfig | None = None,
    metrics: dict[str, float] | None = None,
) -> Path:
    """Write a compact inference checkpoint: weights only, floating tensors stored as ``dtype``.

    Optimiser and scheduler state are dropped; :func:`load_model` casts the weights back to the
    network's float32 parameters. ``model_config`` replaces the stored configuration, e.g. to put a
    model trained on a coarser supervision grid back on the Occ3D grid it is queried on (the weights do
    not depend on the grid's voxel size, only the configuration's bookkeeping does).

    Args:
        src: a checkpoint written by :func:`save_checkpoint`.
        dst: the release file to write (atomically).
        dtype: storage type of floating-point tensors (float16 halves the size).
        model_config: the configuration to store instead of the checkpoint's own; None keeps it.
        metrics: scalar metrics to store with it (e.g. the evaluation on held-out scenes).

    Returns:
        The path written.
    """
    ckpt = load_checkpoint(src)
    cfg = model_config if model_config is not None else ckpt.model_config
    if model_config is not None:
        from gem_core.model import GEM

        shapes = {k: tuple(v.shape) for k, v in GEM(cfg).state_dict().items()}
        stored = {k: tuple(v.shape) for k, v in ckpt.model_state.items()}
        if shapes != stored:
            raise ValueError(f"checkpoint {src}: its weights do not fit the configuration to export with")
    state = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in ckpt.model_state.items()}
    payload = {
        "format": CHECKPOINT_FORMAT,
        "format_version": _FORMAT_VERSION,
        "model": state,
        "model_config": model_config_to_dict(cfg),
        "train_config": _plain(dataclasses.asdict(ckpt.train_config)) if ckpt.train_config is not None else None,
        "optimizer": None,
        "scheduler": None,
        "epoch": ckpt.epoch,
        "step": ckpt.step,
        "metrics": {k: float(v) for k, v in (metrics if metrics is not None else ckpt.metrics).items()},
    }
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(dst)
    return dst
