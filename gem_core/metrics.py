"""Occupancy forecasting and planning metrics.

Occupancy (Occ3D / OccWorld protocol):
    * an 18 × 18 confusion matrix (rows = ground truth, columns = prediction) summed over the whole
      dataset, one per future step, optionally restricted to camera-visible voxels;
    * IoU_c = TP / (row_c + col_c − TP); mIoU = nan-mean over classes 0–16 (free stays in the matrix
      but not in the mean; a class absent from both GT and prediction is NaN and skipped);
    * geometry IoU: the IoU of "occupied" (label ≠ 17), derived from the same matrix;
    * "1 s / 2 s / 3 s" = future step indices 1, 3, 5 (0-based, 0.5 s apart); Avg = mean of the three.
    * by range (:class:`RangeOccupancyMetrics`): the same matrices per band of horizontal distance from the
      ego (voxel column centre to the ego origin; bands 0-10, 10-20, 20-30 and >= 30 m by default), so a
      score can be told apart by how far away the scene is (the bands' matrices sum to the whole one).

Planning (ST-P3 convention, as OccWorld's ``metric_stp3.py``; and the per-step "_single" one):
    * L2 at X s: ST-P3 = mean over the steps up to X of the per-step L2; single = the L2 at that step;
    * collision rate at X s, same two conventions. The official collision metric needs the GT agents'
      future boxes, which an Occ3D user does not have; :func:`occupancy_collisions` implements the
      occupancy-based variant instead: the ego box (1.85 m × 4.084 m, centre 0.5 m ahead of the
      waypoint, oriented along the path heading) against the occupied dynamic-class voxels of the GT
      occupancy at that step. Steps where the GT trajectory itself collides are excluded. Numbers are
      therefore not comparable one-to-one with box-based collision rates in papers.
    * box-based collision (:func:`box_collisions`, the paper's Table 2, OccWorld and ST-P3): the same
      ego box against the GT agents' boxes (vehicles and pedestrians from sample_annotation) at that
      step, both rasterised on a 200 × 200 BEV grid of 0.5 m cells (±50 m; a cell belongs to a box when
      its centre lies inside it); a step where the GT path itself collides is not a hit, and the rate
      divides by *all* samples (OccWorld's denominator). The occupancy variant divides by the samples
      whose GT path does not collide at that step; reports name both denominators.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from gem_core.classes import DYNAMIC_CLASSES, FREE, NUM_CLASSES, NUM_SEMANTIC
from gem_core.config import OCC3D_GRID, GridConfig

__all__ = [
    "HORIZON_STEPS",
    "EGO_LENGTH",
    "EGO_WIDTH",
    "EGO_CENTER_OFFSET",
    "HorizonScores",
    "confusion_matrix",
    "per_class_iou",
    "mean_iou",
    "geometry_iou",
    "at_horizons",
    "OccupancyMetrics",
    "RANGE_EDGES_M",
    "range_bands",
    "RangeOccupancyMetrics",
    "waypoint_l2",
    "path_headings",
    "ego_box_corners",
    "occupancy_collisions",
    "box_collisions",
    "BEV_CELL",
    "BEV_HALF_EXTENT",
    "PlanningMetrics",
]

HORIZON_STEPS: tuple[int, int, int] = (1, 3, 5)  # 0-based future step indices of 1 s, 2 s, 3 s
EGO_LENGTH: float = 4.084  # m
EGO_WIDTH: float = 1.85    # m
EGO_CENTER_OFFSET: float = 0.5  # m, box centre ahead of the waypoint along the heading
BEV_CELL: float = 0.5           # m, cell of the box-based collision raster
BEV_HALF_EXTENT: float = 50.0   # m, the raster covers [-50, 50) m in x and y
RANGE_EDGES_M: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)  # lower edges of the range bands; the last is open


class HorizonScores(NamedTuple):
    """A metric at 1 s, 2 s, 3 s and their mean (floats; NaN where undefined)."""

    s1: float
    s2: float
    s3: float
    avg: float


def at_horizons(per_step: Tensor | list[float], steps: tuple[int, int, int] = HORIZON_STEPS) -> HorizonScores:
    """Pick the 1 s / 2 s / 3 s values (step indices ``steps``) of a per-step metric [K]; Avg = their mean."""
    values = [float(per_step[i]) for i in steps]
    return HorizonScores(values[0], values[1], values[2], sum(values) / 3.0)


def confusion_matrix(pred: Tensor, gt: Tensor, mask: Tensor | None = None, num_classes: int = NUM_CLASSES) -> Tensor:
    """Confusion matrix of labels (rows = ground truth, columns = prediction).

    Args:
        pred: [...] int predicted labels in [0, num_classes).
        gt: [...] int ground-truth labels, same shape.
        mask: [...] bool, True = counted (e.g. ``mask_camera``); None = every voxel.
        num_classes: C.

    Returns:
        [C, C] int64 counts.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must have the same shape")
    if mask is not None and mask.shape != gt.shape:
        raise ValueError(f"mask {tuple(mask.shape)} must have the labels' shape {tuple(gt.shape)}")
    p = pred.reshape(-1).long()
    g = gt.reshape(-1).long()
    if mask is not None:
        keep = mask.reshape(-1).bool()
        p, g = p[keep], g[keep]
    _check_labels(p, g, num_classes)
    return torch.bincount(g * num_classes + p, minlength=num_classes * num_classes).reshape(num_classes, num_classes)


def _check_labels(p: Tensor, g: Tensor, num_classes: int) -> None:
    if p.numel() and (p.min() < 0 or p.max() >= num_classes or g.min() < 0 or g.max() >= num_classes):
        raise ValueError(f"labels must lie in [0, {num_classes}); got pred range [{p.min()}, {p.max()}], "
                         f"gt range [{g.min()}, {g.max()}]")


def _add_steps(num_steps: int, pred: Tensor, gt: Tensor, mask: Tensor | None, step: int | None, add) -> None:
    """The step convention of the accumulators' ``update``: everything to ``step`` when given, else [B, K, ...]
    split over the K steps; ``add(k, pred, gt, mask)`` counts one step."""
    if step is not None:
        if not 0 <= step < num_steps:
            raise ValueError(f"step {step} outside [0, {num_steps})")
        add(step, pred, gt, mask)
        return
    if pred.dim() != 5 or pred.shape[1] != num_steps:
        raise ValueError(f"pred must be [B, {num_steps}, X, Y, Z] without step=, got {tuple(pred.shape)}")
    for k in range(num_steps):
        add(k, pred[:, k], gt[:, k], None if mask is None else mask[:, k])


def per_class_iou(conf: Tensor) -> Tensor:
    """IoU per class from a [C, C] confusion matrix -> [C] float64, NaN where row + col = 0."""
    conf = conf.double()
    tp = conf.diagonal()
    denom = conf.sum(1) + conf.sum(0) - tp
    return torch.where(denom > 0, tp / denom.clamp_min(1), torch.full_like(tp, math.nan))


def mean_iou(conf: Tensor, num_semantic: int = NUM_SEMANTIC) -> float:
    """mIoU: nan-mean of the per-class IoU over classes 0 .. num_semantic − 1 (free excluded)."""
    iou = per_class_iou(conf)[:num_semantic]
    valid = ~torch.isnan(iou)
    return float(iou[valid].mean()) if valid.any() else math.nan


def geometry_iou(conf: Tensor, free: int = FREE) -> float:
    """IoU of the occupied class (label ≠ free) from an 18 × 18 confusion matrix; NaN if undefined."""
    occ = [c for c in range(conf.shape[0]) if c != free]
    conf = conf.double()
    tp = conf[occ][:, occ].sum()
    fp = conf[free, occ].sum()
    fn = conf[occ, free].sum()
    denom = tp + fp + fn
    return float(tp / denom) if denom > 0 else math.nan


class OccupancyMetrics:
    """Dataset-wide confusion matrices per future step.

    Args:
        num_steps: K future steps.
        use_camera_mask: count only voxels with mask = True when a mask is given to :meth:`update`.
    """

    def __init__(self, num_steps: int, use_camera_mask: bool = True) -> None:
        self.num_steps = num_steps
        self.use_camera_mask = use_camera_mask
        self.confusion = torch.zeros(num_steps, NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)

    def update(self, pred: Tensor, gt: Tensor, mask: Tensor | None = None, step: int | None = None) -> None:
        """Add predictions.

        Args:
            pred: [B, K, X, Y, Z] int labels (or [B, X, Y, Z] / [X, Y, Z] with ``step`` given).
            gt: same shape as pred.
            mask: same shape, bool camera mask (ignored unless ``use_camera_mask``).
            step: when given, everything is added to that step's matrix.
        """
        def add(k: int, p: Tensor, g: Tensor, m: Tensor | None) -> None:
            self.confusion[k] += confusion_matrix(p, g, m).cpu()

        _add_steps(self.num_steps, pred, gt, mask if self.use_camera_mask else None, step, add)

    def merge(self, other: "OccupancyMetrics") -> None:
        """Add another accumulator's counts (e.g. from another process)."""
        self.confusion += other.confusion

    def miou_per_step(self) -> list[float]:
        return [mean_iou(self.confusion[k]) for k in range(self.num_steps)]

    def iou_per_step(self) -> list[float]:
        return [geometry_iou(self.confusion[k]) for k in range(self.num_steps)]

    def class_iou_per_step(self) -> Tensor:
        """[K, 18] float64 per-class IoU."""
        return torch.stack([per_class_iou(self.confusion[k]) for k in range(self.num_steps)])

    def miou(self) -> HorizonScores:
        """mIoU at 1 s / 2 s / 3 s / Avg (needs K ≥ 6)."""
        return at_horizons(self.miou_per_step())

    def iou(self) -> HorizonScores:
        """Geometry IoU at 1 s / 2 s / 3 s / Avg (needs K ≥ 6)."""
        return at_horizons(self.iou_per_step())


def range_bands(grid: GridConfig = OCC3D_GRID, edges: tuple[float, ...] = RANGE_EDGES_M) -> Tensor:
    """The range band of every voxel column: [X, Y] int64, band b holds the columns whose centre lies at a
    horizontal distance d from the ego origin with edges[b] <= d < edges[b + 1] (the last band is open).

    Raises:
        ValueError: edges not strictly increasing from 0.
    """
    if not edges or edges[0] != 0.0 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise ValueError(f"range band edges must increase strictly from 0, got {edges}")
    nx, ny, _ = grid.shape
    xs = grid.x_range[0] + (torch.arange(nx, dtype=torch.float64) + 0.5) * grid.voxel_size
    ys = grid.y_range[0] + (torch.arange(ny, dtype=torch.float64) + 0.5) * grid.voxel_size
    dist = torch.hypot(xs[:, None], ys[None, :])
    return torch.bucketize(dist, torch.tensor(edges[1:], dtype=torch.float64), right=True)


class RangeOccupancyMetrics:
    """:class:`OccupancyMetrics` per range band (:func:`range_bands`): confusion [K, R, 18, 18].

    Args:
        num_steps: K steps.
        grid: the grid the labels are on (it fixes each voxel's band).
        use_camera_mask: count only mask = True voxels when a mask is given.
        edges: the bands' lower edges in metres.
    """

    def __init__(self, num_steps: int, grid: GridConfig = OCC3D_GRID, use_camera_mask: bool = True,
                 edges: tuple[float, ...] = RANGE_EDGES_M) -> None:
        self.num_steps = num_steps
        self.use_camera_mask = use_camera_mask
        self.edges = tuple(float(e) for e in edges)
        self.band = range_bands(grid, self.edges)
        self.confusion = torch.zeros(num_steps, len(self.edges), NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)

    def _add(self, k: int, pred: Tensor, gt: Tensor, mask: Tensor | None) -> None:
        if pred.shape != gt.shape or tuple(gt.shape[-3:-1]) != tuple(self.band.shape):
            raise ValueError(f"pred {tuple(pred.shape)} and gt {tuple(gt.shape)} must be [..., X, Y, Z] on the "
                             f"grid's {tuple(self.band.shape)} columns")
        band = self.band.to(gt.device)[..., None].expand(gt.shape)
        p, g, r = pred.reshape(-1).long(), gt.reshape(-1).long(), band.reshape(-1)
        if mask is not None and self.use_camera_mask:
            keep = mask.reshape(-1).bool()
            p, g, r = p[keep], g[keep], r[keep]
        _check_labels(p, g, NUM_CLASSES)
        c = NUM_CLASSES
        counts = torch.bincount((r * c + g) * c + p, minlength=len(self.edges) * c * c)
        self.confusion[k] += counts.reshape(len(self.edges), c, c).cpu()

    def update(self, pred: Tensor, gt: Tensor, mask: Tensor | None = None, step: int | None = None) -> None:
        """Add predictions; the same shapes and ``step`` convention as :meth:`OccupancyMetrics.update`."""
        _add_steps(self.num_steps, pred, gt, mask, step, self._add)

    def total(self) -> OccupancyMetrics:
        """The whole grid's scores: the bands' matrices summed (each voxel lies in exactly one band)."""
        whole = OccupancyMetrics(self.num_steps, use_camera_mask=self.use_camera_mask)
        whole.confusion = self.confusion.sum(dim=1)
        return whole

    def merge(self, other: "RangeOccupancyMetrics") -> None:
        """Add another accumulator's counts (same bands)."""
        if other.edges != self.edges:
            raise ValueError(f"range bands differ: {self.edges} vs {other.edges}")
        self.confusion += other.confusion

    def to_dict(self) -> list[dict]:
        """One entry per band: its edges (``to_m`` None = open), mIoU, IoU and class IoU per step (fractions)."""
        out = []
        for b, lo in enumerate(self.edges):
            conf = self.confusion[:, b]
            out.append({
                "from_m": lo, "to_m": self.edges[b + 1] if b + 1 < len(self.edges) else None,
                "voxels_per_step": conf.sum(dim=(-1, -2)).tolist(),
                "miou_per_step": [mean_iou(conf[k]) for k in range(self.num_steps)],
                "iou_per_step": [geometry_iou(conf[k]) for k in range(self.num_steps)],
                "class_iou_per_step": torch.stack([per_class_iou(conf[k]) for k in range(self.num_steps)]).tolist(),
            })
        return out


def waypoint_l2(pred: Tensor, gt: Tensor) -> Tensor:
    """Per-step L2 distance of waypoints: pred [B, K, 2(+)] and gt [B, K, 2(+)] metres -> [B, K] metres."""
    if pred.shape[:2] != gt.shape[:2] or pred.shape[-1] < 2 or gt.shape[-1] < 2:
        raise ValueError(f"waypoints must be [B, K, 2] alike, got pred {tuple(pred.shape)} and gt {tuple(gt.shape)}")
    return (pred[..., :2].double() - gt[..., :2].double()).norm(dim=-1)


def path_headings(waypoints: Tensor, min_step: float = 1e-3) -> Tensor:
    """Heading of a path at each waypoint: direction from the previous waypoint (the origin before the first).

    Where the ego barely moves (step < ``min_step`` m) the previous heading is kept (0 = +x at the start).

    Args:
        waypoints: [B, K, 2] metres, current ego frame (the ego is at the origin facing +x at t = 0).

    Returns:
        [B, K] radians.
    """
    b, k, _ = waypoints.shape
    prev = torch.cat([waypoints.new_zeros(b, 1, 2), waypoints[:, :-1, :2]], dim=1)
    delta = waypoints[..., :2] - prev
    raw = torch.atan2(delta[..., 1], delta[..., 0])
    moving = delta.norm(dim=-1) >= min_step
    out = torch.zeros(b, k, dtype=waypoints.dtype, device=waypoints.device)
    last = torch.zeros(b, dtype=waypoints.dtype, device=waypoints.device)
    for i in range(k):
        last = torch.where(moving[:, i], raw[:, i], last)
        out[:, i] = last
    return out


def ego_box_corners(waypoints: Tensor, headings: Tensor) -> Tensor:
    """Corners of the ego footprint at each waypoint: [..., 2] and [...] -> [..., 4, 2] metres (BEV)."""
    c, s = torch.cos(headings), torch.sin(headings)
    fwd = torch.stack([c, s], -1)
    left = torch.stack([-s, c], -1)
    centre = waypoints[..., :2] + EGO_CENTER_OFFSET * fwd
    hl, hw = EGO_LENGTH / 2, EGO_WIDTH / 2
    signs = [(1, 1), (1, -1), (-1, -1), (-1, 1)]
    return torch.stack([centre + a * hl * fwd + b * hw * left for a, b in signs], dim=-2)


def occupancy_collisions(
    waypoints: Tensor,
    labels: Tensor,
    grid: GridConfig = OCC3D_GRID,
    headings: Tensor | None = None,
    classes: tuple[int, ...] = DYNAMIC_CLASSES,
) -> Tensor:
    """Occupancy-based collision test of an ego path (the variant usable without GT boxes).

    At step k the ego footprint (1.85 m × 4.084 m, centre 0.5 m ahead of waypoint k along the heading)
    collides when the BEV centre of any voxel column holding a class in ``classes`` (dynamic classes
    by default) at any height lies inside it, in the GT occupancy of step k.

    Args:
        waypoints: [B, K, 2] metres, current ego frame.
        labels: [B, K, X, Y, Z] int Occ3D labels of each step, each in the ego frame at that step
            (as the labels are; the path is compared in the current frame, as ST-P3 does).
        grid: the labels' voxel grid.
        headings: [B, K] radians; None = :func:`path_headings` of the path.
        classes: the obstacle classes.

    Returns:
        [B, K] bool, True = collision.
    """
    if labels.dim() != 5 or labels.shape[:2] != waypoints.shape[:2]:
        raise ValueError(f"labels must be [B, K, X, Y, Z] with B, K of waypoints {tuple(waypoints.shape)}, "
                         f"got {tuple(labels.shape)}")
    if headings is None:
        headings = path_headings(waypoints)
    obstacle = torch.zeros(labels.shape[:-1], dtype=torch.bool, device=labels.device)  # [B, K, X, Y]
    for c in classes:
        obstacle |= (labels == c).any(-1)
    vs = grid.voxel_size
    x0, y0, _ = grid.origin
    cos = torch.cos(headings.double())
    sin = torch.sin(headings.double())
    centre = waypoints[..., :2].double() + EGO_CENTER_OFFSET * torch.stack([cos, sin], -1)  # [B, K, 2]
    out = torch.zeros(waypoints.shape[:2], dtype=torch.bool, device=labels.device)
    for b, k in obstacle.nonzero(as_tuple=False)[:, :2].unique(dim=0).tolist():
        ij = obstacle[b, k].nonzero(as_tuple=False).double()  # [N, 2]
        pts = torch.stack([x0 + (ij[:, 0] + 0.5) * vs, y0 + (ij[:, 1] + 0.5) * vs], -1) - centre[b, k]
        along = pts[:, 0] * cos[b, k] + pts[:, 1] * sin[b, k]
        across = -pts[:, 0] * sin[b, k] + pts[:, 1] * cos[b, k]
        inside = (along.abs() <= EGO_LENGTH / 2) & (across.abs() <= EGO_WIDTH / 2)
        out[b, k] = bool(inside.any())
    return out


def _inside_box(points: Tensor, centre: Tensor, yaw: Tensor, length: Tensor, width: Tensor) -> Tensor:
    """points [P, 2] inside boxes (centre [M, 2], yaw/length/width [M]) -> [M, P] bool (edges inclusive)."""
    d = points[None, :, :] - centre[:, None, :]
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    along = d[..., 0] * c + d[..., 1] * s
    across = -d[..., 0] * s + d[..., 1] * c
    return (along.abs() <= length[:, None] / 2) & (across.abs() <= width[:, None] / 2)


def _ego_cells(centre: Tensor, heading: Tensor) -> Tensor:
    """Centres [C, 2] of the BEV cells whose centre lies inside the ego box at ``centre`` [2], ``heading`` []."""
    r = math.hypot(EGO_LENGTH, EGO_WIDTH) / 2
    lo = torch.floor((centre - r + BEV_HALF_EXTENT) / BEV_CELL)
    hi = torch.floor((centre + r + BEV_HALF_EXTENT) / BEV_CELL)
    n_cells = int(round(2 * BEV_HALF_EXTENT / BEV_CELL))
    lo, hi = lo.clamp(0, n_cells - 1), hi.clamp(0, n_cells - 1)
    ii = torch.arange(int(lo[0]), int(hi[0]) + 1, dtype=torch.float64)
    jj = torch.arange(int(lo[1]), int(hi[1]) + 1, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(ii, jj, indexing="ij"), -1).reshape(-1, 2)
    pts = -BEV_HALF_EXTENT + (grid + 0.5) * BEV_CELL
    inside = _inside_box(pts, centre[None], heading[None], pts.new_tensor([EGO_LENGTH]), pts.new_tensor([EGO_WIDTH]))[0]
    return pts[inside]


def box_collisions(waypoints: Tensor, boxes: list[Tensor], headings: Tensor | None = None) -> Tensor:
    """Box-based collision test of an ego path against the GT agents' boxes (OccWorld / ST-P3).

    At step k the ego box (1.85 m × 4.084 m, centre 0.5 m ahead of waypoint k along the heading) and
    the agents' boxes of step k are rasterised on the BEV grid (0.5 m cells, ±50 m; a cell is covered
    when its centre lies inside); a collision is a cell covered by both.

    Args:
        waypoints: [B, K, 2] metres, current ego frame.
        boxes: B tensors [M_b, 6] (step k, x, y, yaw, length, width) of the agents in the current ego
            frame (``Sample.future_boxes``).
        headings: [B, K] radians; None = :func:`path_headings` of the path.

    Returns:
        [B, K] bool, True = collision.
    """
    if waypoints.dim() != 3 or waypoints.shape[-1] < 2 or len(boxes) != waypoints.shape[0]:
        raise ValueError(f"waypoints must be [B, K, 2] with one box tensor per sample, got {tuple(waypoints.shape)} "
                         f"and {len(boxes)} box tensors")
    if headings is None:
        headings = path_headings(waypoints[..., :2])
    wp = waypoints[..., :2].detach().double().cpu()
    hd = headings.detach().double().cpu()
    fwd = torch.stack([torch.cos(hd), torch.sin(hd)], -1)
    centres = wp + EGO_CENTER_OFFSET * fwd
    out = torch.zeros(wp.shape[:2], dtype=torch.bool)
    for b, bx in enumerate(boxes):
        bx = bx.detach().double().cpu()
        if bx.dim() != 2 or bx.shape[1] != 6:
            raise ValueError(f"boxes[{b}] must be [M, 6] (step, x, y, yaw, length, width), got {tuple(bx.shape)}")
        for k in range(wp.shape[1]):
            at_k = bx[bx[:, 0].round() == k]
            if not len(at_k):
                continue
            cells = _ego_cells(centres[b, k], hd[b, k])
            if len(cells):
                out[b, k] = bool(_inside_box(cells, at_k[:, 1:3], at_k[:, 3], at_k[:, 4], at_k[:, 5]).any())
    return out


class PlanningMetrics:
    """Accumulates planning L2 and occupancy-based collisions per future step.

    Args:
        num_steps: K waypoints (0.5 s apart).
    """

    def __init__(self, num_steps: int) -> None:
        self.num_steps = num_steps
        self.l2_sum = torch.zeros(num_steps, dtype=torch.float64)
        self.l2_count = torch.zeros(num_steps, dtype=torch.float64)
        self.collisions = torch.zeros(num_steps, dtype=torch.float64)
        self.collision_count = torch.zeros(num_steps, dtype=torch.float64)
        # Box-based (OccWorld): hits where the GT path is clear, over all samples with boxes.
        self.box_hits = torch.zeros(num_steps, dtype=torch.float64)
        self.box_count = torch.zeros(num_steps, dtype=torch.float64)

    def update(self, pred: Tensor, gt: Tensor, labels: Tensor | None = None, grid: GridConfig = OCC3D_GRID,
               valid: Tensor | None = None) -> None:
        """Add a batch.

        Args:
            pred: [B, K, 2] planned waypoints, metres.
            gt: [B, K, 2|3] ground-truth waypoints (x, y[, yaw]), metres.
            labels: [B, K, X, Y, Z] GT occupancy of the future steps for the collision test; None = L2 only.
            grid: the labels' grid.
            valid: [B, K] bool, steps that exist (e.g. not past the end of a scene); None = all.
        """
        if pred.shape[1] != self.num_steps:
            raise ValueError(f"expected {self.num_steps} waypoints, got pred {tuple(pred.shape)}")
        v = torch.ones(pred.shape[:2], dtype=torch.bool) if valid is None else valid.bool().cpu()
        l2 = waypoint_l2(pred, gt).cpu()
        self.l2_sum += (l2 * v).sum(0)
        self.l2_count += v.sum(0)
        if labels is not None:
            pred_hit = occupancy_collisions(pred[..., :2], labels, grid).cpu()
            gt_hit = occupancy_collisions(gt[..., :2], labels, grid).cpu()
            counted = v & ~gt_hit
            self.collisions += (pred_hit & counted).sum(0)
            self.collision_count += counted.sum(0)

    def update_boxes(self, pred: Tensor, gt: Tensor, boxes: list[Tensor], valid: Tensor | None = None) -> None:
        """Add a batch to the box-based collision rate.

        Args:
            pred: [B, K, 2] planned waypoints, metres; gt: [B, K, 2|3] ground-truth waypoints.
            boxes: B tensors [M_b, 6] of GT agent boxes (``Sample.future_boxes``).
            valid: [B, K] bool, steps that exist; None = all.
        """
        if pred.shape[1] != self.num_steps:
            raise ValueError(f"expected {self.num_steps} waypoints, got pred {tuple(pred.shape)}")
        v = torch.ones(pred.shape[:2], dtype=torch.bool) if valid is None else valid.bool().cpu()
        pred_hit = box_collisions(pred[..., :2], boxes)
        gt_hit = box_collisions(gt[..., :2], boxes)
        self.box_hits += (pred_hit & ~gt_hit & v).sum(0)
        self.box_count += v.sum(0)

    def box_collision_per_step(self) -> list[float]:
        """Box-based collision rate at each step [K]: hits / all samples (NaN without samples)."""
        return (self.box_hits / self.box_count).tolist()

    def box_collision(self) -> HorizonScores:
        """Box-based collision rate at 1/2/3 s, ST-P3 convention."""
        return self._stp3(self.box_collision_per_step())

    def box_collision_single(self) -> HorizonScores:
        """Box-based collision rate at 1/2/3 s, per-step convention."""
        return at_horizons(self.box_collision_per_step())

    def l2_per_step(self) -> list[float]:
        """Mean L2 at each step [K] (metres)."""
        return (self.l2_sum / self.l2_count).tolist()

    def collision_per_step(self) -> list[float]:
        """Collision rate at each step [K] (fraction; NaN without counted samples)."""
        return (self.collisions / self.collision_count).tolist()

    @staticmethod
    def _stp3(per_step: list[float]) -> HorizonScores:
        """ST-P3: the value at X s is the mean over steps 0 .. index(X)."""
        cum = [sum(per_step[: i + 1]) / (i + 1) for i in HORIZON_STEPS]
        return HorizonScores(cum[0], cum[1], cum[2], sum(cum) / 3.0)

    def l2(self) -> HorizonScores:
        """L2 at 1/2/3 s, ST-P3 convention (mean over the steps up to the horizon)."""
        return self._stp3(self.l2_per_step())

    def l2_single(self) -> HorizonScores:
        """L2 at 1/2/3 s, per-step ("_single") convention."""
        return at_horizons(self.l2_per_step())

    def collision(self) -> HorizonScores:
        """Collision rate at 1/2/3 s, ST-P3 convention."""
        return self._stp3(self.collision_per_step())

    def collision_single(self) -> HorizonScores:
        """Collision rate at 1/2/3 s, per-step convention."""
        return at_horizons(self.collision_per_step())
