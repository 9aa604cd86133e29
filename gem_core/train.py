"""``gem-train``: train GEM on an Occ3D-nuScenes (or ``gem-synth``) dataset.

AdamW (paper: lr 2e-4, weight decay 0.01), a linear warm-up followed by a cosine decay to zero, gradient
clipping, the loss of :mod:`gem_core.losses` over every future step (0.5 ... 3 s) with the camera mask,
periodic checkpoints (``<out>/last.pt``) and a final one (``<out>/final.pt``), resuming, deterministic
seeds, and multi-GPU through ``torchrun`` (DistributedDataParallel + DistributedSampler when
WORLD_SIZE > 1; ``--ddp`` forces the process group even for one process, e.g. gloo on CPU).

Quick runs may supervise on a coarser grid (``--grid-voxel 1.6``): the model splats on that grid and the
labels are coarsened to it with :func:`gem_core.losses.coarsen_labels` (occupied classes win over free).
A coarse grid teaches coarse occupancy: a coarse voxel is occupied when any of its fine voxels is, so a model
trained only at 0.8 m fills both 0.4 m layers of the one-voxel road (the shipped SMALL model until stage 5:
present IoU 34 % on the 0.4 m grid; 100 steps at 0.4 m: 61 %). Finish on the label grid; there
``--lovasz-max-voxels`` keeps the Lovász sort affordable on a CPU.

Examples::

    gem-train --data /data/nuscenes --version v1.0-trainval --preset PAPER --device cuda --out runs/paper
    torchrun --nproc_per_node 8 -m gem_core.train --data ... --preset PAPER --device cuda --out runs/paper
    gem-train --data /tmp/synth --version v1.0-synth --preset SMALL --samples 4 --max-steps 200 \\
        --grid-voxel 1.6 --out /tmp/overfit
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import os
import random
import sys
import time
import traceback
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, Subset

from gem_core.checkpoint import load_checkpoint, save_checkpoint
from gem_core.classes import FREE, NUM_CLASSES
from gem_core.config import OCC3D_GRID, PRESETS, GridConfig, ModelConfig, TrainConfig
from gem_core.losses import LossTerms, coarsen_labels, gem_loss
from gem_core.refiner import GATE_PARAMETER

__all__ = [
    "RunOptions",
    "TrainResult",
    "balanced_class_weights",
    "coarse_grid",
    "coarsening_factor",
    "supervision_targets",
    "supervised_times",
    "predict_probabilities",
    "compute_loss",
    "warmup_cosine",
    "build_dataset",
    "train",
    "build_parser",
    "main",
]


@dataclass(frozen=True)
class RunOptions:
    """What a training run does besides the optimisation itself (the command line's non-config part).

    Attributes:
        data: dataset root; version: nuScenes table folder; split: dataset split.
        out: output folder (checkpoints, ``history.json``).
        device: "cpu", "cuda" or "cuda:N".
        max_steps: length of the run in optimiser steps, which also sets the LR schedule (None =
            ``epochs`` full passes).
        stop_after: leave this invocation after this many steps of its own (as an interruption would),
            writing ``last.pt``; a later ``resume`` continues the same schedule. None = run to the end.
        samples: use only the first N samples (overfitting / smoke runs); None = all.
        resume: checkpoint to resume from (None = fresh start).
        init_from: checkpoint whose weights initialise the model (fine-tuning, ablations): every tensor
            whose name and shape match is loaded, the rest keep their initialisation; the optimiser and
            schedule start fresh. Ignored when resuming.
        workers: DataLoader worker processes.
        checkpoint_every: optimiser steps between ``last.pt`` checkpoints (0 = epoch ends only).
        label_grid: the grid of the dataset's label files.
        history_grad: backpropagate into the image backbone for every history frame (the paper). False
            encodes the older frames without gradient and trains the backbone through the newest frame
            only, as a streaming model sees them (cached features); about halves a CPU step.
        ddp: force a process group (and DDP) even for WORLD_SIZE = 1.
        progress: show a tqdm bar (rank 0 only).
        log_every: print one line every N steps to stderr (rank 0; medians of those N steps: losses and
            seconds per step) — feedback for an unattended run's log file; 0 = none.
        encoder_precision: "float32" (default), "bfloat16" or "auto": mixed precision for the image encoder
            only (ResNet + FPN under autocast, float32 weights, gradients and features; see
            ``ImageEncoder.set_training_dtype``) — a faster CPU step where the CPU has AMX (a SMALL step at
            256 x 448 on two threads of an AMX Xeon: 5.3 -> 3.5 s). "auto" = bfloat16 exactly where the CPU
            has AMX (as the node's ``encoder_precision: auto``), float32 elsewhere.
        occ3d_root: the Occ3D-nuScenes folder (gts/, annotations.json); None = ``data``.
        backbone_weights: a torchvision-format ResNet state dict (ImageNet) loaded into the image
            backbone before training (strict keys; ignored when resuming); None = Kaiming init.
    """

    data: str
    version: str = "v1.0-trainval"
    split: str = "train"
    out: str = "runs/gem"
    device: str = "cpu"
    max_steps: int | None = None
    stop_after: int | None = None
    samples: int | None = None
    resume: str | None = None
    init_from: str | None = None
    workers: int = 0
    checkpoint_every: int = 500
    label_grid: GridConfig = OCC3D_GRID
    history_grad: bool = True
    ddp: bool = False
    progress: bool = True
    log_every: int = 0
    encoder_precision: str = "float32"
    occ3d_root: str | None = None
    backbone_weights: str | None = None


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    history: list[dict[str, float]]  # one entry per optimiser step: step, total, ce, lovasz, plan, lr
    final_checkpoint: Path
    steps: int
    seconds: float


def coarse_grid(grid: GridConfig, voxel_size: float) -> GridConfig:
    """The same extent as ``grid`` with bigger voxels (must divide every range)."""
    return replace(grid, voxel_size=voxel_size)


def coarsening_factor(label_grid: GridConfig, model_grid: GridConfig) -> int:
    """Integer f with model voxel = f · label voxel over the same extent; ValueError otherwise."""
    f = model_grid.voxel_size / label_grid.voxel_size
    same_extent = (label_grid.x_range, label_grid.y_range, label_grid.z_range) == \
        (model_grid.x_range, model_grid.y_range, model_grid.z_range)
    if not same_extent or abs(f - round(f)) > 1e-6 or round(f) < 1:
        raise ValueError(f"model grid {model_grid} is not an integer coarsening of the label grid {label_grid}")
    factor = int(round(f))
    for n in label_grid.shape:
        if n % factor:
            raise ValueError(f"label grid shape {label_grid.shape} is not divisible by the coarsening factor {factor}")
    return factor


def supervision_targets(batch, label_grid: GridConfig, model_grid: GridConfig,
                        present: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Labels and camera masks on the model's grid: the future times, led by the present when ``present``.

    Args:
        batch: a :class:`gem_core.data.Batch` (future_labels [B, K, X, Y, Z], future_mask alike; current_labels
            and current_mask [B, X, Y, Z]).
        present: put the keyframe's own labels (t = 0) first.

    Returns:
        (labels [B, K(+1), X', Y', Z'] int64, mask [B, K(+1), X', Y', Z'] bool) on ``model_grid``.
    """
    labels, mask = batch.future_labels, batch.future_mask
    if present:
        labels = torch.cat([batch.current_labels[:, None], labels], dim=1)
        mask = torch.cat([batch.current_mask[:, None], mask], dim=1)
    factor = coarsening_factor(label_grid, model_grid)
    labels, mask = coarsen_labels(labels, mask, factor)
    assert mask is not None
    return labels, mask


def supervised_times(batch, present: bool = False) -> torch.Tensor:
    """The times the loss looks at: [B, K] future times, led by 0 (the present) when ``present``."""
    times = batch.future_times
    if present:
        times = torch.cat([torch.zeros_like(times[:, :1]), times], dim=1)
    return times


def _core(model: nn.Module) -> nn.Module:
    """The GEM inside a DistributedDataParallel wrapper, or the model itself."""
    return model.module if hasattr(model, "module") else model


def parameter_groups(model: nn.Module, train_cfg: TrainConfig) -> list[dict]:
    """AdamW parameter groups: every weight at the base rate, the gates of gated refiner blocks
    (`GATE_PARAMETER`) at ``lr x gate_lr_scale`` without weight decay. The group's ``lr`` is the
    multiplier times the base, so the schedule (a LambdaLR) scales both alike."""
    gates, rest = [], []
    for name, p in model.named_parameters():
        (gates if GATE_PARAMETER.search(name) else rest).append(p)
    groups = [{"params": rest}]
    if gates:
        groups.append({"params": gates, "lr": train_cfg.lr * train_cfg.gate_lr_scale, "weight_decay": 0.0})
    return groups


def predict_probabilities(model: nn.Module, batch, grid: GridConfig, static_world: bool = False,
                          history_grad: bool = True, times: torch.Tensor | None = None,
                          all_blocks: bool = False):
    """Run the network and splat its Gaussian world at the batch's future times (or at ``times``).

    Args:
        model: GEM (or a DDP wrapper of it).
        batch: a Batch on the model's device.
        grid: the grid to splat on.
        static_world: zero every velocity (the "motion off" baseline: primitives static in the ego frame).
        history_grad: False encodes all but the newest frame under ``torch.no_grad`` (see RunOptions).
        times: [B, T] seconds to splat at; None = ``batch.future_times``.
        all_blocks: also splat every earlier refiner block's world (deep supervision).

    Returns:
        (probs [B, T, X, Y, Z, 18], output), or with ``all_blocks`` (list of probs, last block's last, output).
    """
    from gem_core.splat import splat_to_voxels

    features = None
    if not history_grad and torch.is_grad_enabled():
        core = _core(model)
        with torch.no_grad():
            features = core.encode_history(batch.images[:, :-1])
        features.append(core.encode(batch.images[:, -1]))
    out = model(batch, features=features)
    times = batch.future_times if times is None else times
    worlds = (*out.intermediate_worlds, out.world) if all_blocks else (out.world,)
    probs = []
    for world in worlds:
        if static_world:
            world = without_motion(world)
        probs.append(splat_to_voxels(world.slice_at(times), grid=grid))
    return (probs if all_blocks else probs[0]), out


def without_motion(world):
    """The world with every velocity zeroed (``vel_ego`` and ``vel_dyn``): static in the ego frame.

    Raises:
        ValueError: for worlds without separate velocities (the full-4D ablation).
    """
    if not (hasattr(world, "vel_ego") and hasattr(world, "vel_dyn")):
        raise ValueError(f"the motion-off baseline needs a GaussianWorld with vel_ego/vel_dyn, got {type(world).__name__}")
    return dataclasses.replace(world, vel_ego=torch.zeros_like(world.vel_ego), vel_dyn=torch.zeros_like(world.vel_dyn))


def compute_loss(model: nn.Module, batch, train_cfg: TrainConfig, model_grid: GridConfig,
                 label_grid: GridConfig, history_grad: bool = True) -> tuple[LossTerms, torch.Tensor, torch.Tensor]:
    """Forward pass and the GEM loss of one batch.

    Supervised at the present (t = 0, ``train_cfg.supervise_present``) and the future times; with
    ``train_cfg.deep_supervision`` every earlier block's world adds its occupancy loss (CE + Lovász) times
    ``deep_supervision_weight`` to ``total`` (the reported ce / lovasz terms are the last block's).

    Returns:
        (loss terms, probs [B, T, X, Y, Z, 18] of the last block, labels [B, T, X, Y, Z] on the model grid).
    """
    present = train_cfg.supervise_present
    times = supervised_times(batch, present)
    deep = train_cfg.deep_supervision and train_cfg.deep_supervision_weight > 0
    probs_all, out = predict_probabilities(model, batch, model_grid, history_grad=history_grad, times=times,
                                           all_blocks=deep)
    probs_all = probs_all if deep else [probs_all]
    labels, mask = supervision_targets(batch, label_grid, model_grid, present=present)
    terms = gem_loss(probs_all[-1], labels, mask, out.waypoints, batch.future_waypoints, train_cfg)
    if deep and len(probs_all) > 1:
        no_plan = dataclasses.replace(train_cfg, plan_weight=0.0)
        extra = sum(gem_loss(p, labels, mask, None, None, no_plan).total for p in probs_all[:-1])
        terms = terms._replace(total=terms.total + train_cfg.deep_supervision_weight * extra)
    depth = keyframe_depth_loss(model, batch, out)
    if depth is not None:
        terms = terms._replace(total=terms.total + train_cfg.depth_weight * depth, depth=depth)
    if train_cfg.saturation_weight > 0:
        leash = _core(model).heads.saturation_penalty(out.gaussian_features, train_cfg.saturation_margin)
        terms = terms._replace(total=terms.total + train_cfg.saturation_weight * leash, saturation=leash)
    return terms, probs_all[-1], labels


def keyframe_depth_loss(model: nn.Module, batch, out) -> torch.Tensor | None:
    """Depth-bin cross-entropy of the keyframe's cameras against its LiDAR points (`lidar_depth_targets`).

    None for a model without a depth head; zero for a batch without LiDAR clouds (nothing to supervise).
    """
    from gem_core.losses import depth_cross_entropy, lidar_depth_targets

    cfg = _core(model).cfg
    probs = out.frame_features[-1].depth
    if not cfg.depth_bins or probs is None:
        return None
    image_size = out.frame_features[-1].image_size
    stride = image_size[0] // probs.shape[-2]   # the level the depth head predicts on (stride 8)
    losses = []
    for b, cloud in enumerate(batch.lidar_points):
        if cloud is None or cloud.shape[0] == 0:
            continue
        target, has = lidar_depth_targets(cloud, batch.intrinsics[b, -1], batch.cam_to_ego[b, -1],
                                          image_size, stride, cfg.depth_bins, cfg.depth_range)
        losses.append(depth_cross_entropy(probs[b], target, has))
    return torch.stack(losses).mean() if losses else probs.sum() * 0.0


def warmup_cosine(step: int, warmup: int, total: int) -> float:
    """LR factor: linear warm-up from 1/warmup to 1 over ``warmup`` steps, then cosine to 0 at ``total``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def build_dataset(options: RunOptions, model_cfg: ModelConfig) -> Dataset:
    """The OccDataset matching the model's cameras, image size, history and future, maybe subset."""
    from gem_core.data import DatasetConfig, ImageConfig, OccDataset
    from gem_core.sensors import CAMERA_CHANNELS

    if model_cfg.num_cameras > len(CAMERA_CHANNELS):
        raise ValueError(f"num_cameras {model_cfg.num_cameras} exceeds the {len(CAMERA_CHANNELS)} nuScenes cameras")
    ds_cfg = DatasetConfig(
        image=ImageConfig(image_size=tuple(model_cfg.image_size)),
        num_history=model_cfg.num_history,
        num_future=model_cfg.num_waypoints,
        cameras=CAMERA_CHANNELS[: model_cfg.num_cameras],
        load_lidar=model_cfg.anchor_init == "lidar" or model_cfg.depth_bins > 0,
        grid=options.label_grid,
    )
    dataset = OccDataset(options.data, version=options.version, split=options.split, config=ds_cfg,
                         occ3d_root=options.occ3d_root)
    if len(dataset) == 0:
        raise ValueError(f"dataset {options.data} ({options.version}, split {options.split!r}) has no samples")
    if options.samples is not None:
        dataset = Subset(dataset, list(range(min(options.samples, len(dataset)))))
    return dataset


def _log_steps(records: list[dict[str, float]], seconds: list[float], step: int, total: int) -> None:
    """One progress line for a log file: the medians of the last steps' loss terms and durations."""
    def med(values: list[float]) -> float:
        return float(np.median(values))

    keys = ("total", "ce", "lovasz", "plan") + tuple(k for k in ("depth", "saturation") if k in records[-1])
    terms = " ".join(f"{k}={med([r[k] for r in records if k in r]):.4f}" for k in keys)
    print(f"gem-train: step {step}/{total} {terms} lr={records[-1]['lr']:.3g} {med(seconds):.2f} s/step "
          f"(medians of {len(records)} steps)", file=sys.stderr, flush=True)


def balanced_class_weights(dataset: Dataset, label_grid: GridConfig, model_grid: GridConfig, every: int = 8,
                           max_weight: float = 20.0) -> tuple[float, ...]:
    """CE class weights from the training labels: w_c = clip(sqrt(f_ref / f_c), 1, max_weight), free = 1.

    f_c is the frequency of class c among the camera-visible voxels of the supervision grid (labels
    coarsened as in training) of every ``every``-th sample's current keyframe; f_ref is the most frequent
    *occupied* class (typically driveable surface, weight 1). Free space and classes never seen get weight
    1. Inverse square-root frequency lifts the rare classes (cars are ~0.5 % of visible voxels, 1/12 of
    the road) without letting them swamp the loss; measuring against the most frequent occupied class
    rather than free space keeps the occupied-versus-free balance of the unweighted loss (weighting every
    occupied class up against free space makes the model over-predict occupancy).

    Args:
        dataset: an OccDataset (or a Subset of one).
        label_grid, model_grid: the label files' grid and the supervision grid.
    """
    from gem_core.data.occ3d import load_labels

    indices = list(getattr(dataset, "indices", range(len(dataset))))
    base = getattr(dataset, "dataset", dataset)
    if not hasattr(base, "label_file"):
        raise TypeError("balanced_class_weights needs an OccDataset (or a Subset of one)")
    factor = coarsening_factor(label_grid, model_grid)
    counts = np.zeros(NUM_CLASSES, dtype=np.float64)
    for index in indices[::max(1, every)]:
        lb = load_labels(base.label_file(index), label_grid)
        labels, mask = coarsen_labels(torch.from_numpy(lb.semantics.astype(np.int64)),
                                      torch.from_numpy(lb.mask_camera.astype(bool)), factor)
        counts += np.bincount(labels[mask].numpy(), minlength=NUM_CLASSES)
    if counts.sum() == 0:
        raise ValueError("balanced_class_weights: no camera-visible voxel in the sampled labels")
    freq = counts / counts.sum()
    occupied = np.arange(NUM_CLASSES) != FREE
    ref = freq[occupied].max()
    if ref == 0:
        raise ValueError("balanced_class_weights: no occupied camera-visible voxel in the sampled labels")
    weights = np.where((freq > 0) & occupied, np.sqrt(ref / np.maximum(freq, 1e-12)), 1.0)
    return tuple(float(round(w, 4)) for w in np.clip(weights, 1.0, max_weight))


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def _distributed_setup(options: RunOptions) -> tuple[bool, int, int]:
    """Initialise torch.distributed from torchrun's environment when needed -> (active, rank, world)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1 and not options.ddp:
        return False, 0, 1
    import torch.distributed as dist

    backend = "nccl" if options.device.startswith("cuda") else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend)
    return True, dist.get_rank(), dist.get_world_size()


def train(model_cfg: ModelConfig, train_cfg: TrainConfig, options: RunOptions,
          dataset: Dataset | None = None) -> TrainResult:
    """Train GEM and write checkpoints to ``options.out``.

    Args:
        model_cfg: the network (its ``grid`` is the supervision grid).
        train_cfg: optimisation and loss settings.
        options: data, output, device, stopping, resuming.
        dataset: an already-built dataset of Samples (default: :func:`build_dataset`).

    Returns:
        :class:`TrainResult` with the per-step loss history.
    """
    from gem_core.data import collate_samples
    from gem_core.model import GEM

    distributed, rank, world = _distributed_setup(options)
    device = torch.device(options.device)
    if device.type == "cuda" and distributed:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    seed_everything(train_cfg.seed)
    coarsening_factor(options.label_grid, model_cfg.grid)  # fail early on an incompatible grid
    if dataset is None:
        dataset = build_dataset(options, model_cfg)

    model = GEM(model_cfg).to(device)
    if options.backbone_weights and not options.resume:
        model.encoder.resnet.load_pretrained(options.backbone_weights)
        if rank == 0:
            print(f"gem-train: image backbone ResNet-{model_cfg.backbone_depth} from {options.backbone_weights}",
                  file=sys.stderr)
    if options.encoder_precision != "float32":
        from gem_core.backbone import encoder_inference_dtype

        encoder_dtype = encoder_inference_dtype(options.encoder_precision, device)
        model.encoder.set_training_dtype(encoder_dtype)
        if rank == 0:
            print(f"gem-train: image encoder in {str(encoder_dtype).removeprefix('torch.')} "
                  f"(--encoder-precision {options.encoder_precision})", file=sys.stderr)
    optimizer = torch.optim.AdamW(parameter_groups(model, train_cfg), lr=train_cfg.lr,
                                  weight_decay=train_cfg.weight_decay)

    sampler = None
    if distributed:
        from torch.utils.data.distributed import DistributedSampler

        sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=train_cfg.seed)
    generator = torch.Generator().manual_seed(train_cfg.seed)
    loader = DataLoader(
        dataset, batch_size=train_cfg.batch_size, shuffle=sampler is None, sampler=sampler,
        num_workers=options.workers, collate_fn=collate_samples, generator=generator,
        worker_init_fn=_worker_init, drop_last=False, pin_memory=device.type == "cuda",
        persistent_workers=options.workers > 0,
    )
    steps_per_epoch = len(loader)
    total_steps = options.max_steps if options.max_steps is not None else train_cfg.epochs * steps_per_epoch
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, train_cfg.warmup_iters, total_steps))

    step, start_epoch, skip_batches = 0, 0, 0
    if options.init_from and not options.resume:
        source = load_checkpoint(options.init_from, map_location="cpu").model_state
        own = model.state_dict()
        matched = {k: v for k, v in source.items() if k in own and own[k].shape == v.shape}
        model.load_state_dict(matched, strict=False)
        if rank == 0:
            print(f"gem-train: initialised {len(matched)}/{len(own)} tensors from {options.init_from}", file=sys.stderr)
    if options.resume:
        ckpt = load_checkpoint(options.resume, map_location="cpu")
        if ckpt.model_config != model_cfg:
            from gem_core.checkpoint import config_differences

            raise ValueError(f"--resume {options.resume}: the checkpoint's model config differs: "
                             f"{'; '.join(config_differences(ckpt.model_config, model_cfg))}")
        model.load_state_dict(ckpt.model_state)
        if ckpt.optimizer_state is not None:
            optimizer.load_state_dict(ckpt.optimizer_state)
        if ckpt.scheduler_state is not None:
            scheduler.load_state_dict(ckpt.scheduler_state)
        step = ckpt.step
        start_epoch = step // steps_per_epoch
        skip_batches = step % steps_per_epoch

    net: nn.Module = model
    if distributed:
        net = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True)

    out_dir = Path(options.out)
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
    history: list[dict[str, float]] = []
    bar = None
    if options.progress and rank == 0:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=step, desc="gem-train", unit="step", dynamic_ncols=True)

    def save(name: str, epoch: int) -> Path:
        metrics = {k: v for k, v in history[-1].items() if k != "step"} if history else {}
        return save_checkpoint(out_dir / name, model, model_cfg, train_config=train_cfg, optimizer=optimizer,
                               scheduler=scheduler, epoch=epoch, step=step, metrics=metrics)

    step_seconds: list[float] = []
    started = time.perf_counter()
    end_step = total_steps if options.stop_after is None else min(total_steps, step + options.stop_after)
    epoch = start_epoch
    model.train()
    while step < end_step:
        if sampler is not None:
            sampler.set_epoch(epoch)
        generator.manual_seed(train_cfg.seed + epoch)  # the same shuffle per epoch after a resume
        batches = iter(loader)
        if skip_batches:
            batches = itertools.islice(batches, skip_batches, None)
            skip_batches = 0
        for batch in batches:
            if step >= end_step:
                break
            t0 = time.perf_counter()
            batch = batch.to(device)
            terms, _, _ = compute_loss(net, batch, train_cfg, model_cfg.grid, options.label_grid,
                                         history_grad=options.history_grad)
            if not torch.isfinite(terms.total):
                raise FloatingPointError(f"non-finite loss at step {step}: {terms}")
            optimizer.zero_grad(set_to_none=True)
            terms.total.backward()
            if train_cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            record = {"step": step, "total": float(terms.total.detach()), "ce": float(terms.ce.detach()),
                      "lovasz": float(terms.lovasz.detach()), "plan": float(terms.plan.detach()),
                      "lr": scheduler.get_last_lr()[0]}
            if terms.depth is not None:
                record["depth"] = float(terms.depth.detach())
            if terms.saturation is not None:
                record["saturation"] = float(terms.saturation.detach())
            history.append(record)
            step_seconds.append(max(time.perf_counter() - t0, 1e-9))
            if rank == 0 and options.log_every and step % options.log_every == 0:
                _log_steps(history[-options.log_every:], step_seconds[-options.log_every:], step, total_steps)
            if bar is not None:
                rate = batch.batch_size * world / step_seconds[-1]
                bar.set_postfix(loss=f"{record['total']:.3f}", ce=f"{record['ce']:.3f}",
                                lov=f"{record['lovasz']:.3f}", plan=f"{record['plan']:.3f}",
                                sps=f"{rate:.2f}", refresh=False)
                bar.update(1)
            if rank == 0 and options.checkpoint_every and step % options.checkpoint_every == 0:
                save("last.pt", epoch)
        epoch += 1
        if rank == 0 and step < end_step:
            save("last.pt", epoch)
    if bar is not None:
        bar.close()
    final = out_dir / ("final.pt" if step >= total_steps else "last.pt")
    if rank == 0:
        if step >= total_steps:
            save("final.pt", epoch)
        save("last.pt", epoch)
        with open(out_dir / "history.json", "w", encoding="utf-8") as f:
            json.dump(history, f)
    if distributed:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return TrainResult(history=history, final_checkpoint=final, steps=step, seconds=time.perf_counter() - started)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gem-train", description="Train GEM on Occ3D-nuScenes or a gem-synth dataset.")
    p.add_argument("--data", required=True, help="dataset root (nuScenes tables, samples/, gts/)")
    p.add_argument("--occ3d-root", help="Occ3D-nuScenes folder (gts/, annotations.json; default: --data)")
    p.add_argument("--backbone-weights", metavar="PATH",
                   help="torchvision ResNet state dict (e.g. resnet50-0676ba61.pth) to start the image backbone from")
    p.add_argument("--version", default="v1.0-trainval", help="nuScenes table folder (v1.0-trainval, v1.0-mini, ...)")
    p.add_argument("--split", default="train", help="dataset split (train, val, mini_train, all, ...)")
    p.add_argument("--preset", default="SMALL", choices=sorted(PRESETS), help="model preset")
    p.add_argument("--num-gaussians", type=int, help="override ModelConfig.num_gaussians")
    p.add_argument("--embed-dim", type=int, help="override ModelConfig.embed_dim")
    p.add_argument("--num-blocks", type=int, help="override ModelConfig.num_blocks")
    p.add_argument("--gated-blocks", type=int,
                   help="override ModelConfig.gated_blocks: the last N blocks start as the identity (gates at 0); "
                        "for blocks appended by tools/grow_blocks.py")
    p.add_argument("--velocity-mode", choices=("decoupled", "unified"), help="override ModelConfig.velocity_mode")
    p.add_argument("--num-cameras", type=int, help="override ModelConfig.num_cameras (the first N nuScenes cameras)")
    p.add_argument("--num-history", type=int, help="override ModelConfig.num_history (keyframes, newest included)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), help="override ModelConfig.image_size")
    p.add_argument("--grid-voxel", type=float, help="supervise on a coarser grid of this voxel size (m), e.g. 1.6")
    p.add_argument("--epochs", type=int, help="override TrainConfig.epochs")
    p.add_argument("--max-steps", type=int, help="run length in optimiser steps (also the LR schedule's length)")
    p.add_argument("--stop-after", type=int, help="leave after N steps of this invocation (resume later)")
    p.add_argument("--samples", type=int, help="use only the first N samples (overfit / smoke runs)")
    p.add_argument("--batch-size", type=int, help="per-process batch size (TrainConfig.batch_size)")
    p.add_argument("--lr", type=float, help="peak learning rate (TrainConfig.lr)")
    p.add_argument("--warmup-iters", type=int, help="warm-up steps (TrainConfig.warmup_iters)")
    p.add_argument("--class-weights", metavar="balanced|W0,...,W17",
                   help="weight the CE per class: 'balanced' (inverse sqrt frequency of the training labels, "
                        "see balanced_class_weights) or 18 comma-separated numbers; default unweighted")
    p.add_argument("--anchor-init", choices=("random", "lidar", "depth"),
                   help="override ModelConfig.anchor_init: 'lidar' starts the anchors at the keyframe's LIDAR_TOP "
                        "points (mu_t = 0), the paper's LiDAR-init row (presets PAPER_LIDAR / SMALL_LIDAR); "
                        "'depth' at the surfaces the model's depth head sees (needs a depth head: SMALL_DEPTH_ANCHORS)")
    p.add_argument("--no-camera-mask", action="store_true", help="supervise every voxel, not only camera-visible ones")
    p.add_argument("--no-present", action="store_true",
                   help="do not supervise the present (t = 0); default: the present and the future times")
    p.add_argument("--lovasz-max-voxels", type=int, metavar="N",
                   help="Lovász on a uniform random subset of at most N supervised voxels per step "
                        "(TrainConfig.lovasz_max_voxels; 0 = all): its sort dominates a step on the 0.4 m grid")
    p.add_argument("--ce-weight", type=float, metavar="W",
                   help="weight of the cross-entropy term (TrainConfig.ce_weight, the paper's 6.0)")
    p.add_argument("--lovasz-weight", type=float, metavar="W",
                   help="weight of the Lovász term (TrainConfig.lovasz_weight, the paper's 1.0)")
    p.add_argument("--depth-weight", type=float, metavar="W",
                   help="weight of the LiDAR depth loss of a model with a depth head (TrainConfig.depth_weight)")
    p.add_argument("--saturation-weight", type=float, metavar="W",
                   help="weight of the leash on the opacity/scale heads' sigmoid pre-activations "
                        "(TrainConfig.saturation_weight, 0 = off): keeps them where their gradient has not vanished")
    p.add_argument("--saturation-margin", type=float, metavar="Z",
                   help="pre-activation magnitude the leash allows for free (TrainConfig.saturation_margin, 4)")
    p.add_argument("--gate-lr-scale", type=float, metavar="K",
                   help="learning-rate multiplier of gated blocks' gates (TrainConfig.gate_lr_scale, 25)")
    p.add_argument("--deep-supervision", action="store_true",
                   help="also supervise every earlier refiner block's world (TrainConfig.deep_supervision)")
    p.add_argument("--no-history-grad", action="store_true",
                   help="train the backbone through the newest frame only (older frames encoded without gradient)")
    p.add_argument("--encoder-precision", choices=("float32", "bfloat16", "auto"), default="float32",
                   help="image encoder compute dtype in training: bfloat16 = mixed precision for the ResNet + "
                        "FPN only (faster on CPUs with AMX); auto = bfloat16 where the CPU has AMX, else "
                        "float32; default %(default)s")
    p.add_argument("--seed", type=int, help="TrainConfig.seed")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--out", default="runs/gem", help="output folder")
    p.add_argument("--init-from", help="initialise matching weights from this checkpoint (fresh optimiser)")
    p.add_argument("--resume", help="checkpoint to resume from ('auto' = <out>/last.pt if present)")
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps between <out>/last.pt checkpoints")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    p.add_argument("--ddp", action="store_true", help="use a process group even with WORLD_SIZE=1 (smoke tests)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    p.add_argument("--log-every", type=int, metavar="N",
                   help="print a line of medians every N steps (default: 50 with --no-progress, else none)")
    p.add_argument("--debug", action="store_true", help="on an error, print the traceback (default: one line)")
    return p


def backbone_weights_error(path: str, depth: int) -> str | None:
    """Why ``path`` cannot start a ResNet-``depth`` backbone (one sentence), or None when it can."""
    from gem_core.backbone import ResNet

    try:
        ResNet(depth).load_pretrained(path)
    except (FileNotFoundError, ValueError) as exc:
        return str(exc)
    return None


def configs_from_args(args: argparse.Namespace) -> tuple[ModelConfig, TrainConfig]:
    """Translate parsed arguments into the two frozen configs (presets + overrides)."""
    model_cfg = PRESETS[args.preset]
    overrides = {}
    for field_name, value in (("num_gaussians", args.num_gaussians), ("embed_dim", args.embed_dim),
                              ("num_blocks", args.num_blocks), ("gated_blocks", args.gated_blocks),
                              ("num_cameras", args.num_cameras),
                              ("num_history", args.num_history), ("velocity_mode", args.velocity_mode),
                              ("anchor_init", getattr(args, "anchor_init", None))):
        if value is not None:
            overrides[field_name] = value
    if args.image_size is not None:
        overrides["image_size"] = tuple(args.image_size)
    if args.grid_voxel is not None:
        overrides["grid"] = coarse_grid(model_cfg.grid, args.grid_voxel)
    model_cfg = replace(model_cfg, **overrides)
    train_over = {}
    for field_name, value in (("epochs", args.epochs), ("batch_size", args.batch_size), ("lr", args.lr),
                              ("warmup_iters", args.warmup_iters), ("seed", args.seed)):
        if value is not None:
            train_over[field_name] = value
    if args.no_camera_mask:
        train_over["use_camera_mask"] = False
    if getattr(args, "no_present", False):
        train_over["supervise_present"] = False
    if getattr(args, "lovasz_max_voxels", None) is not None:
        train_over["lovasz_max_voxels"] = args.lovasz_max_voxels
    for field_name in ("ce_weight", "lovasz_weight", "depth_weight", "saturation_weight", "saturation_margin",
                       "gate_lr_scale"):
        if getattr(args, field_name, None) is not None:
            train_over[field_name] = getattr(args, field_name)
    if getattr(args, "deep_supervision", False):
        train_over["deep_supervision"] = True
    if args.class_weights and args.class_weights != "balanced":
        try:
            train_over["class_weights"] = tuple(float(v) for v in args.class_weights.split(","))
        except ValueError:
            raise SystemExit(f"gem-train: --class-weights {args.class_weights!r}: expected 'balanced' or 18 numbers")
    return model_cfg, replace(TrainConfig(), **train_over)


def main(argv: list[str] | None = None) -> int:
    """``gem-train``: 0 on success; bad data, configuration or checkpoint prints one ``gem-train: error:`` line
    and returns 1 (``--debug``: the traceback too)."""
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (ValueError, OSError, RuntimeError) as exc:  # bad files, configs, checkpoints; torch errors
        if args.debug:
            traceback.print_exc()
        print(f"gem-train: error: {exc}", file=sys.stderr)
        return 1


def _main(args: argparse.Namespace) -> int:
    model_cfg, train_cfg = configs_from_args(args)
    if args.log_every is not None and args.log_every < 0:
        raise SystemExit(f"gem-train: --log-every {args.log_every}: expected N >= 0 (0 = no log lines)")
    resume = args.resume
    if resume == "auto":
        candidate = Path(args.out) / "last.pt"
        resume = str(candidate) if candidate.is_file() else None
    options = RunOptions(
        data=args.data, version=args.version, split=args.split, out=args.out, device=args.device,
        max_steps=args.max_steps, stop_after=args.stop_after, samples=args.samples, resume=resume,
        init_from=args.init_from,
        workers=args.workers,
        checkpoint_every=args.checkpoint_every, history_grad=not args.no_history_grad, ddp=args.ddp,
        encoder_precision=args.encoder_precision,
        progress=not args.no_progress,
        log_every=args.log_every if args.log_every is not None else (50 if args.no_progress else 0),
        occ3d_root=args.occ3d_root, backbone_weights=args.backbone_weights,
    )
    if args.backbone_weights:
        error = backbone_weights_error(args.backbone_weights, model_cfg.backbone_depth)
        if error:
            print(f"gem-train: error: --backbone-weights {error}", file=sys.stderr)
            return 2
    dataset = None
    if args.class_weights == "balanced":
        dataset = build_dataset(options, model_cfg)
        train_cfg = replace(train_cfg, class_weights=balanced_class_weights(dataset, options.label_grid, model_cfg.grid))
        print(f"gem-train: balanced CE class weights {list(train_cfg.class_weights)}", file=sys.stderr)
    result = train(model_cfg, train_cfg, options, dataset=dataset)
    if result.history:
        first, last = result.history[0], result.history[-1]
        print(f"gem-train: {result.steps} steps in {result.seconds:.1f} s; loss {first['total']:.4f} -> "
              f"{last['total']:.4f}; final checkpoint {result.final_checkpoint}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
