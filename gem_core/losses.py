"""Supervision for GEM: voxel cross-entropy, Lovász-softmax and planning MSE.

The occupancy terms are computed on the splatted class probabilities of every supervised future time
(``splat_to_voxels(world.slice_at(future_times))``: [B, T, X, Y, Z, 18], summing to 1 over the last
dim, index 17 = free). Voxels outside the camera-visibility mask are ignored when
``TrainConfig.use_camera_mask`` is true. The total is

    L = w_ce · CE + w_lovasz · Lovász + w_plan · MSE        (paper: 6.0, 1.0, 1.0)

with the weights taken from :class:`gem_core.config.TrainConfig`.

:func:`lovasz_softmax` is the fast, vectorised path (Berman et al., "The Lovász-Softmax loss", CVPR
2018); :func:`lovasz_softmax_reference` is a slow per-class reference that evaluates the Lovász
extension of the Jaccard loss through its threshold-integral definition, used by the tests.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from gem_core.classes import FREE, NUM_CLASSES
from gem_core.config import TrainConfig

__all__ = [
    "LossTerms",
    "occupancy_cross_entropy",
    "lovasz_softmax",
    "lovasz_softmax_reference",
    "jaccard_loss_of_set",
    "planning_mse",
    "gem_loss",
    "coarsen_labels",
    "lidar_depth_targets",
    "depth_cross_entropy",
]


class LossTerms(NamedTuple):
    """The total loss and its (unweighted) terms, all scalar tensors."""

    total: Tensor   # weighted sum, differentiable
    ce: Tensor      # voxel cross-entropy (mean NLL over supervised voxels)
    lovasz: Tensor  # Lovász-softmax over supervised voxels
    plan: Tensor    # planning MSE, m²
    depth: Tensor | None = None  # depth-bin cross-entropy (models with a depth head), else None
    saturation: Tensor | None = None  # head pre-activation leash (TrainConfig.saturation_weight > 0), else None


def _check_occupancy_inputs(probs: Tensor, labels: Tensor, mask: Tensor | None) -> None:
    if probs.dim() < 2:
        raise ValueError(f"probs must be [..., C], got shape {tuple(probs.shape)}")
    if tuple(probs.shape[:-1]) != tuple(labels.shape):
        raise ValueError(
            f"probs {tuple(probs.shape)} and labels {tuple(labels.shape)} disagree: probs must be labels' shape + [C]"
        )
    if mask is not None and tuple(mask.shape) != tuple(labels.shape):
        raise ValueError(f"mask {tuple(mask.shape)} must have the labels' shape {tuple(labels.shape)}")
    if labels.dtype in (torch.float16, torch.float32, torch.float64, torch.bfloat16):
        raise ValueError(f"labels must be an integer tensor of class indices, got {labels.dtype}")


def _flatten_supervised(probs: Tensor, labels: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor]:
    """[..., C], [...], [...] -> ([P, C], [P]) keeping supervised voxels only."""
    c = probs.shape[-1]
    flat_p = probs.reshape(-1, c)
    flat_l = labels.reshape(-1).long()
    if mask is not None:
        keep = mask.reshape(-1).bool()
        flat_p = flat_p[keep]
        flat_l = flat_l[keep]
    return flat_p, flat_l


def occupancy_cross_entropy(probs: Tensor, labels: Tensor, mask: Tensor | None = None, eps: float = 1e-6,
                            class_weights: Tensor | None = None) -> Tensor:
    """Voxel cross-entropy on splatted probabilities: mean of −log(p_label) over supervised voxels.

    With ``class_weights`` [C] it is the weighted mean Σ w_label·(−log p_label) / Σ w_label (as
    ``torch.nn.functional.cross_entropy(weight=...)``).

    Args:
        probs: [..., C] class probabilities (e.g. [B, T, X, Y, Z, 18]); not logits.
        labels: [...] int64 class indices in [0, C).
        mask: [...] bool, True = supervised (camera-visible); None = every voxel.
        eps: probabilities are clamped to at least ``eps`` before the log.

    Returns:
        Scalar tensor; 0 (still attached to the graph) when no voxel is supervised.
    """
    _check_occupancy_inputs(probs, labels, mask)
    flat_p, flat_l = _flatten_supervised(probs, labels, mask)
    if flat_l.numel() == 0:
        return probs.sum() * 0.0
    p_true = flat_p.gather(1, flat_l[:, None])[:, 0]
    nll = -torch.log(p_true.clamp_min(eps))
    if class_weights is None:
        return nll.mean()
    if class_weights.shape != (probs.shape[-1],):
        raise ValueError(f"class_weights must be [{probs.shape[-1]}], got {tuple(class_weights.shape)}")
    w = class_weights.to(device=nll.device, dtype=nll.dtype)[flat_l]
    return (w * nll).sum() / w.sum()


def lovasz_softmax(probs: Tensor, labels: Tensor, mask: Tensor | None = None, classes: str = "present",
                   max_voxels: int = 0) -> Tensor:
    """Lovász-softmax loss (Berman et al. 2018), all classes processed at once.

    For every class c: fg = (label == c), errors e = |fg − p_c| sorted in decreasing order, and
    loss_c = ⟨e_sorted, ∇Δ_J(fg_sorted)⟩ where ∇Δ_J are the first differences of the Jaccard loss
    1 − (|fg| − cumsum(fg)) / (|fg| + cumsum(1 − fg)). The result is the mean of loss_c over classes.

    Args:
        probs: [..., C] class probabilities (after softmax / splatting).
        labels: [...] int64 class indices.
        mask: [...] bool, True = supervised; None = every voxel.
        classes: "present" (classes that appear in the supervised labels; Berman's default) or "all".
        max_voxels: > 0: the loss of a uniform random subset of that many supervised voxels (torch's global
            generator) when there are more; 0 = all of them.

    Returns:
        Scalar tensor; 0 (attached to the graph) when no voxel is supervised.
    """
    _check_occupancy_inputs(probs, labels, mask)
    if classes not in ("present", "all"):
        raise ValueError(f"classes must be 'present' or 'all', got {classes!r}")
    if max_voxels < 0:
        raise ValueError(f"max_voxels must be >= 0 (0 = all), got {max_voxels}")
    flat_p, flat_l = _flatten_supervised(probs, labels, mask)
    if 0 < max_voxels < flat_l.numel():
        keep = torch.randperm(flat_l.numel(), device=flat_l.device)[:max_voxels]
        flat_p, flat_l = flat_p[keep], flat_l[keep]
    if flat_l.numel() == 0:
        return probs.sum() * 0.0
    c = flat_p.shape[1]
    fg = torch.nn.functional.one_hot(flat_l, c).to(flat_p.dtype)  # [P, C]
    if classes == "present":
        # Only the present classes enter the mean: sort just their columns (the sort is most of the cost).
        present_cols = torch.bincount(flat_l, minlength=c) > 0
        fg, flat_p = fg[:, present_cols], flat_p[:, present_cols]
    errors = (fg - flat_p).abs()                                  # [P, C']
    errors_sorted, perm = torch.sort(errors, dim=0, descending=True, stable=True)
    fg_sorted = fg.gather(0, perm)                                # [P, C]
    gts = fg_sorted.sum(0, keepdim=True)                          # [1, C]
    intersection = gts - fg_sorted.cumsum(0)
    union = gts + (1.0 - fg_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union                          # [P, C]; union >= 1 everywhere
    grad = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)
    per_class = (errors_sorted * grad).sum(0)                     # [C'] (present classes, or all C)
    return per_class.mean()


def jaccard_loss_of_set(mispredicted: Tensor, fg: Tensor) -> float:
    """Jaccard loss Δ_J(M) = 1 − |fg \\ M| / |fg ∪ M| of a set M of mispredicted voxels.

    Args:
        mispredicted: [P] bool, the set M.
        fg: [P] bool, voxels whose label is the class.

    Returns:
        Δ_J(M) as a float; 0 for M = ∅.
    """
    m = mispredicted.bool()
    f = fg.bool()
    if not m.any():
        return 0.0
    inter = (f & ~m).sum().item()
    union = (f | m).sum().item()
    return 1.0 - inter / union


def lovasz_softmax_reference(probs: Tensor, labels: Tensor, mask: Tensor | None = None, classes: str = "present") -> Tensor:
    """Slow reference for :func:`lovasz_softmax`, straight from the definition of the Lovász extension.

    For errors m ∈ [0, 1]^P the Lovász extension of a set function Δ with Δ(∅) = 0 is
    f(m) = ∫_0^1 Δ({i : m_i ≥ θ}) dθ. Between consecutive distinct error values the level set is
    constant, so the integral is an exact finite sum; Δ_J is evaluated on each level set directly
    (:func:`jaccard_loss_of_set`). Loops over classes and level sets in Python: tiny inputs only.
    Differentiable with respect to ``probs`` (the level sets are constants for the gradient).
    """
    _check_occupancy_inputs(probs, labels, mask)
    flat_p, flat_l = _flatten_supervised(probs, labels, mask)
    if flat_l.numel() == 0:
        return probs.sum() * 0.0
    losses = []
    for cls in range(flat_p.shape[1]):
        fg = flat_l == cls
        if classes == "present" and not fg.any():
            continue
        errors = (fg.to(flat_p.dtype) - flat_p[:, cls]).abs()
        detached = errors.detach()
        levels = sorted(set(detached.tolist()), reverse=True)  # distinct error values, high to low
        # One representative element per level carries the (differentiable) value of that level.
        level_values = [errors[(detached == level).nonzero()[0, 0]] for level in levels]
        total = errors.sum() * 0.0
        for idx, level in enumerate(levels):
            # For θ in (next level, this level] the level set {i : m_i >= θ} is {i : m_i >= level}.
            below = level_values[idx + 1] if idx + 1 < len(levels) else 0.0
            members = detached >= level
            total = total + (level_values[idx] - below) * jaccard_loss_of_set(members, fg)
        losses.append(total)
    return torch.stack(losses).mean()


def planning_mse(pred: Tensor, target: Tensor) -> Tensor:
    """Mean squared error of planned waypoints (mean over batch, steps and the x, y coordinates).

    Args:
        pred: [B, K, 2] predicted waypoints (x, y), metres, current ego frame.
        target: [B, K, 2] or [B, K, 3] ground-truth waypoints (x, y[, yaw]); yaw is ignored.

    Returns:
        Scalar tensor, m².
    """
    if pred.dim() != 3 or pred.shape[-1] != 2:
        raise ValueError(f"pred waypoints must be [B, K, 2], got {tuple(pred.shape)}")
    if target.dim() != 3 or target.shape[:2] != pred.shape[:2] or target.shape[-1] < 2:
        raise ValueError(f"target waypoints must be [B, K, 2 or 3] matching pred {tuple(pred.shape)}, got {tuple(target.shape)}")
    return torch.nn.functional.mse_loss(pred, target[..., :2].to(pred.dtype))


def gem_loss(
    probs: Tensor,
    labels: Tensor,
    mask: Tensor | None,
    waypoints: Tensor | None,
    target_waypoints: Tensor | None,
    cfg: TrainConfig,
) -> LossTerms:
    """The GEM training objective: w_ce·CE + w_lovasz·Lovász + w_plan·MSE.

    Args:
        probs: [B, T, X, Y, Z, 18] splatted class probabilities at the T supervised future times.
        labels: [B, T, X, Y, Z] int64 Occ3D labels of those times (each in the ego frame at its time).
        mask: [B, T, X, Y, Z] bool camera-visibility mask, used only when ``cfg.use_camera_mask``.
        waypoints: [B, K, 2] predicted plan, metres; None to skip the planning term.
        target_waypoints: [B, K, 2|3] ground-truth future ego poses; None to skip.
        cfg: weights and the mask switch.

    Returns:
        :class:`LossTerms` (total and the unweighted terms).
    """
    if probs.shape[-1] != NUM_CLASSES:
        raise ValueError(f"probs must have {NUM_CLASSES} classes in the last dim, got {tuple(probs.shape)}")
    use_mask = mask if cfg.use_camera_mask else None
    weights = torch.tensor(cfg.class_weights, dtype=probs.dtype, device=probs.device) if cfg.class_weights else None
    ce = occupancy_cross_entropy(probs, labels, use_mask, class_weights=weights)
    lov = lovasz_softmax(probs, labels, use_mask, max_voxels=cfg.lovasz_max_voxels)
    if waypoints is not None and target_waypoints is not None:
        plan = planning_mse(waypoints, target_waypoints)
    else:
        plan = probs.new_zeros(())
    total = cfg.ce_weight * ce + cfg.lovasz_weight * lov + cfg.plan_weight * plan
    return LossTerms(total=total, ce=ce, lovasz=lov, plan=plan)


def coarsen_labels(labels: Tensor, mask: Tensor | None, factor: int) -> tuple[Tensor, Tensor | None]:
    """Supervision targets on a grid ``factor`` times coarser in every axis (for quick runs).

    A coarse voxel takes the most frequent *occupied* class among its factor³ fine voxels (ties to the
    lower index), or free (17) when all of them are free; it is visible when any fine voxel is.

    Args:
        labels: [..., X, Y, Z] int64 labels; X, Y, Z divisible by ``factor``.
        mask: [..., X, Y, Z] bool or None.
        factor: integer ≥ 1.

    Returns:
        (labels [..., X/f, Y/f, Z/f] int64, mask of the same shape or None).
    """
    if factor == 1:
        return labels, mask
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    *lead, x, y, z = labels.shape
    if x % factor or y % factor or z % factor:
        raise ValueError(f"grid {(x, y, z)} is not divisible by the coarsening factor {factor}")
    f = factor
    n_lead = len(lead)
    # [..., X/f, f, Y/f, f, Z/f, f] -> [..., X/f, Y/f, Z/f, f, f, f]
    to_blocks = [*range(n_lead), n_lead, n_lead + 2, n_lead + 4, n_lead + 1, n_lead + 3, n_lead + 5]
    blocks = labels.reshape(*lead, x // f, f, y // f, f, z // f, f).permute(to_blocks)
    blocks = blocks.reshape(-1, f * f * f).long()                    # [N coarse voxels, f³]
    n = blocks.shape[0]
    owner = torch.arange(n, device=labels.device)[:, None].expand_as(blocks)
    counts = torch.bincount((owner * NUM_CLASSES + blocks).reshape(-1), minlength=n * NUM_CLASSES)
    occupied_counts = counts.reshape(n, NUM_CLASSES)[:, :FREE]
    best = occupied_counts.argmax(-1)  # first maximum: ties go to the lower class index
    coarse = torch.where(occupied_counts.sum(-1) > 0, best, torch.full_like(best, FREE))
    coarse = coarse.reshape(*lead, x // f, y // f, z // f)
    coarse_mask = None
    if mask is not None:
        mb = mask.reshape(*lead, x // f, f, y // f, f, z // f, f).permute(to_blocks)
        coarse_mask = mb.reshape(*lead, x // f, y // f, z // f, f * f * f).any(-1)
    return coarse, coarse_mask


def lidar_depth_targets(points: Tensor, intrinsics: Tensor, cam_to_ego: Tensor, image_size: tuple[int, int],
                        stride: int, bins: int, depth_range: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """Depth-bin targets of one frame's cameras from a LiDAR cloud: per stride-``stride`` cell the nearest point.

    Args:
        points: [P, 3] m, the cloud in the frame's ego body (``Sample.lidar_points``: the keyframe's).
        intrinsics: [N, 3, 3] pixels; cam_to_ego: [N, 4, 4] of that frame.
        image_size: (H, W) pixels; stride: cell size in pixels (the depth head's, 8).
        bins, depth_range: the uniform depth bins (``ModelConfig.depth_bins`` / ``depth_range``).

    Returns:
        (target [N, bins, H/stride, W/stride]: the nearest point's depth as two-hot weights on the two nearest
        bin centres, has [N, H/stride, W/stride] bool: cells that a point inside ``depth_range`` projects to).
    """
    from gem_core.geometry import invert_transform, project_points, transform_points

    n = intrinsics.shape[0]
    h, w = image_size[0] // stride, image_size[1] // stride
    pts_cam = transform_points(invert_transform(cam_to_ego), points[None].to(intrinsics.dtype))  # [N, P, 3]
    uv, in_front = project_points(pts_cam, intrinsics)
    d = pts_cam[..., 2]
    lo, hi = depth_range
    col = torch.floor(uv[..., 0] / stride)
    row = torch.floor(uv[..., 1] / stride)
    ok = in_front & (col >= 0) & (col < w) & (row >= 0) & (row < h) & (d >= lo) & (d < hi)
    cell = (torch.arange(n, device=d.device)[:, None] * (h * w) + row.clamp(0, h - 1).long() * w
            + col.clamp(0, w - 1).long())
    nearest = torch.full((n * h * w,), float("inf"), dtype=d.dtype, device=d.device)
    nearest = nearest.scatter_reduce(0, cell[ok], d[ok], reduce="amin")
    has = torch.isfinite(nearest)
    pos = ((nearest.clamp(lo, hi) - lo) / ((hi - lo) / bins) - 0.5).clamp(0, bins - 1)  # in bin-centre units
    low_bin = pos.floor().long().clamp(max=bins - 1)
    frac = pos - low_bin
    target = torch.zeros(n * h * w, bins, dtype=d.dtype, device=d.device)
    target.scatter_(1, low_bin[:, None], (1 - frac)[:, None])
    target.scatter_add_(1, (low_bin + 1).clamp(max=bins - 1)[:, None], frac[:, None])
    target = target * has[:, None]
    return target.view(n, h, w, bins).permute(0, 3, 1, 2).contiguous(), has.view(n, h, w)


def depth_cross_entropy(probs: Tensor, target: Tensor, has: Tensor, eps: float = 1e-6) -> Tensor:
    """Mean over the cells with a target of −Σ_bins target · log p.

    Args:
        probs: [..., NB, H, W] predicted depth distributions; target: alike (`lidar_depth_targets`);
        has: [..., H, W] bool.

    Returns:
        scalar; zero (still differentiable) where no cell has a target.
    """
    nll = -(target * torch.log(probs.clamp_min(eps))).sum(-3)
    return (nll * has).sum() / has.sum().clamp_min(1)
