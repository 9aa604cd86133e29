"""GEM, the Gaussian Evolution Model: camera history -> 4D semantic Gaussian world + ego plan.

Data flow (top to bottom)::

    images [B, T, N, 3, H, W] --encode (per frame, cacheable)--> FrameFeatures x T
    Q anchors (μ_s, μ_t) + features f_G [Q, D]  (learned random init, or LiDAR points)
    for each of num_blocks RefinerBlocks:
        sampling + adaptive mixing over all T frames -> induced attention -> anchor rectification
        heads -> GaussianWorld (its velocity steers the next block's temporal sampling)
    EgoMotionHead (decoupled) -> v_scene(p) = −v_ego − ω × p;  v = v_scene + α v_dyn
    PlanningHead (detached f_G) -> waypoints [B, K, 2]

A streaming caller encodes only the newest frame (`GEM.encode`) and passes the cached `FrameFeatures`
of the history to `GEM.forward(inp, features=...)`; the result equals the uncached forward (in eval mode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

import torch
from torch import Tensor, nn

from gem_core.backbone import FrameFeatures, ImageEncoder
from gem_core.config import ModelConfig
from gem_core.gaussians import FullGaussianWorld, GaussianWorld
from gem_core.geometry import make_transform, transform_points
from gem_core.heads import (EgoMotionHead, GaussianAttributes, GaussianHeads, PlanningHead, dynamic_weight,
                            ego_induced_velocity)
from gem_core.refiner import RefinerBlock, anchor_bounds, anchors_from_logits, logits_from_anchors

_INPUT_FIELDS = ("images", "intrinsics", "cam_to_ego", "ego_to_current", "frame_times", "ego_state",
                 "ego_history")


class GEMInputLike(Protocol):
    """Anything with the `GEMInput` fields (``gem_core.data.Batch`` qualifies)."""

    images: Tensor
    intrinsics: Tensor
    cam_to_ego: Tensor
    ego_to_current: Tensor
    frame_times: Tensor
    ego_state: Tensor
    ego_history: Tensor


@dataclass
class GEMInput:
    """The network's input, the model-facing subset of ``gem_core.data.Batch`` (same field names).

    Attributes:
        images: [B, T, N, 3, H, W] float RGB in [0, 1] (oldest frame first, newest last).
        intrinsics: [B, T, N, 3, 3] pixels, for these images.
        cam_to_ego: [B, T, N, 4, 4] camera (x right, y down, z forward) -> ego body of that frame.
        ego_to_current: [B, T, 4, 4] ego body of each frame -> ego body of the newest frame.
        frame_times: [B, T] s relative to the newest frame (-2.0 ... 0.0).
        ego_state: [B, 5] (v_x, v_y, a_x, a_y, yaw_rate), current ego frame; m/s, m/s², rad/s.
        ego_history: [B, T, 3] past (x, y, yaw) in the current ego frame; m, rad.
        lidar_points: optional, B clouds [P_b, 3] (list, or a [B, P, 3] tensor), current ego frame, metres;
            used only by ``anchor_init="lidar"``.
    """

    images: Tensor
    intrinsics: Tensor
    cam_to_ego: Tensor
    ego_to_current: Tensor
    frame_times: Tensor
    ego_state: Tensor
    ego_history: Tensor
    lidar_points: Sequence[Tensor | None] | Tensor | None = None

    @classmethod
    def example(cls, cfg: ModelConfig, batch_size: int = 1, image_size: tuple[int, int] | None = None,
                speed: float = 5.0, seed: int = 0) -> GEMInput:
        """A well-formed input with random images: a ring of ``cfg.num_cameras`` outward-looking pinhole
        cameras (70° horizontal field of view, 1.6 m high; the first looks forward, then alternately
        right/left, as nuScenes orders them) on an ego driving straight ahead at ``speed`` m/s.

        Args:
            cfg: gives T (num_history), N (num_cameras), frame_dt and the default image size.
            batch_size: B.
            image_size: (H, W) pixels; defaults to ``cfg.image_size``.
            speed: m/s along +x.
            seed: seed of the random images.
        """
        h, w = image_size or cfg.image_size
        b, t, n = batch_size, cfg.num_history, cfg.num_cameras
        gen = torch.Generator().manual_seed(seed)
        images = torch.rand(b, t, n, 3, h, w, generator=gen)
        focal = (w / 2) / math.tan(math.radians(35.0))
        k = torch.tensor([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]])
        yaws = [0.0] + [math.pi * (1 + i // 2) / 3 * (-1 if i % 2 == 0 else 1) for i in range(n - 1)]
        cams = []
        for yaw in yaws:
            c, s = math.cos(yaw), math.sin(yaw)
            # columns: camera x (right), y (down), z (forward) expressed in the ego frame
            rot = torch.tensor([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
            cams.append(make_transform(rot, torch.tensor([0.0, 0.0, 1.6])))
        cam_to_ego = torch.stack(cams).expand(b, t, n, 4, 4).clone()
        times = torch.tensor([-(t - 1 - i) * cfg.frame_dt for i in range(t)])
        ego_to_current = make_transform(torch.eye(3).expand(t, 3, 3),
                                        torch.stack([speed * times, torch.zeros(t), torch.zeros(t)], -1))
        history = torch.stack([speed * times, torch.zeros(t), torch.zeros(t)], -1)
        return cls(images=images, intrinsics=k.expand(b, t, n, 3, 3).clone(), cam_to_ego=cam_to_ego,
                   ego_to_current=ego_to_current.expand(b, t, 4, 4).clone(),
                   frame_times=times.expand(b, t).clone(),
                   ego_state=torch.tensor([speed, 0.0, 0.0, 0.0, 0.0]).expand(b, 5).clone(),
                   ego_history=history.expand(b, t, 3).clone())

    def to(self, device: torch.device | str) -> GEMInput:
        clouds = self.lidar_points
        if isinstance(clouds, Tensor):
            clouds = clouds.to(device)
        elif clouds is not None:
            clouds = [None if p is None else p.to(device) for p in clouds]
        return GEMInput(*(getattr(self, n).to(device) for n in _INPUT_FIELDS), lidar_points=clouds)


@dataclass
class GEMOutput:
    """Everything GEM predicts for one batch.

    Attributes:
        world: the final `GaussianWorld` (or `FullGaussianWorld` for ``covariance="full4d"``).
        waypoints: [B, K, 2] metres, cumulative planned ego positions at t = dt, 2·dt, ... (current ego frame).
        ego_motion: [B, 3] predicted ego planar motion over the horizon (v_x m/s, v_y m/s, ω rad/s); None in
            ``velocity_mode="unified"``.
        intermediate_worlds: worlds after each earlier refiner block (for deep supervision), oldest first.
        gaussian_features: [B, Q, D] final f̃_G.
        frame_features: the T `FrameFeatures` used (cache them to stream).
    """

    world: GaussianWorld | FullGaussianWorld
    waypoints: Tensor
    ego_motion: Tensor | None
    intermediate_worlds: tuple[GaussianWorld | FullGaussianWorld, ...]
    gaussian_features: Tensor
    frame_features: tuple[FrameFeatures, ...]


def _check_input(inp: GEMInputLike, cfg: ModelConfig) -> tuple[int, int, int]:
    """Validate shapes; returns (B, T, N). Raises ValueError naming the field."""
    for name in _INPUT_FIELDS:
        if not isinstance(getattr(inp, name, None), Tensor):
            raise ValueError(f"GEM input is missing tensor field {name!r} (see gem_core.model.GEMInput)")
    img = inp.images
    if img.dim() != 6 or img.shape[3] != 3:
        raise ValueError(f"GEM input images must be [B, T, N, 3, H, W], got {tuple(img.shape)}")
    if not img.is_floating_point():
        raise ValueError(f"GEM input images must be float RGB in [0, 1], got dtype {img.dtype}")
    b, t, n = img.shape[:3]
    if t != cfg.num_history:
        raise ValueError(f"GEM input has {t} history frames but ModelConfig.num_history is {cfg.num_history}")
    expected = {"intrinsics": (b, t, n, 3, 3), "cam_to_ego": (b, t, n, 4, 4), "ego_to_current": (b, t, 4, 4),
                "frame_times": (b, t), "ego_state": (b, 5), "ego_history": (b, t, 3)}
    for name, shape in expected.items():
        got = tuple(getattr(inp, name).shape)
        if got != shape:
            raise ValueError(f"GEM input {name} must have shape {shape} (from images {tuple(img.shape)}), got {got}")
    return b, t, n


DEPTH_ANCHOR_MIN_MASS = 0.3
"""A depth cell gives an anchor when its mode bin and the two beside it hold at least this probability mass
(the head spreads its mass where it sees no surface, e.g. sky, which it was never supervised on)."""


def depth_surface_points(depth_probs: Tensor, intrinsics: Tensor, cam_to_ego: Tensor, image_size: tuple[int, int],
                         depth_range: tuple[float, float], min_mass: float = DEPTH_ANCHOR_MIN_MASS) -> Tensor:
    """One point per confident depth cell of one frame's cameras: the cell's centre ray at its decoded depth.

    The depth of a cell is the probability-weighted mean of the centres of its mode bin and the two beside it
    (sub-bin precision where the two-hot training targets put a surface between two centres).

    Args:
        depth_probs: [N, NB, h, w] per-cell depth distributions over uniform bins of ``depth_range``.
        intrinsics: [N, 3, 3] pixels, for images of ``image_size`` (H, W); cam_to_ego: [N, 4, 4].
        min_mass: cells whose three bins hold less mass are dropped.

    Returns:
        [P, 3] metres in the frame's ego body.
    """
    n, nb, h, w = depth_probs.shape
    lo, hi = depth_range
    step = (hi - lo) / nb
    probs = depth_probs.float()
    mode = probs.argmax(1, keepdim=True)                                           # [N, 1, h, w]
    window = (mode + torch.arange(-1, 2, device=probs.device).view(1, 3, 1, 1)).clamp(0, nb - 1)
    mass = probs.gather(1, window)                                                 # [N, 3, h, w]
    if nb > 1:  # at the first / last bin the clamped window repeats the mode: count it once
        mass[:, 0] = torch.where(mode[:, 0] == 0, torch.zeros_like(mass[:, 0]), mass[:, 0])
        mass[:, 2] = torch.where(mode[:, 0] == nb - 1, torch.zeros_like(mass[:, 2]), mass[:, 2])
    total = mass.sum(1)                                                            # [N, h, w]
    depth = lo + ((window.to(probs.dtype) + 0.5) * step * mass).sum(1) / total.clamp_min(1e-9)
    stride_y, stride_x = image_size[0] / h, image_size[1] / w
    v, u = torch.meshgrid((torch.arange(h, device=probs.device, dtype=probs.dtype) + 0.5) * stride_y,
                          (torch.arange(w, device=probs.device, dtype=probs.dtype) + 0.5) * stride_x, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, h * w, 3)         # [1, hw, 3]
    rays = pix @ torch.linalg.inv(intrinsics.to(probs.dtype)).transpose(-1, -2)     # [N, hw, 3], z = 1
    pts_cam = rays * depth.reshape(n, h * w, 1)
    pts = transform_points(cam_to_ego.to(probs.dtype), pts_cam)                     # [N, hw, 3]
    keep = (total >= min_mass).reshape(n, h * w)
    return pts[keep]


class GEM(nn.Module):
    """The Gaussian Evolution Model.

    Args:
        cfg: the model configuration (a preset such as ``gem_core.config.SMALL`` or ``PAPER``).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        q, d = cfg.num_gaussians, cfg.embed_dim
        self.encoder = ImageEncoder(cfg)
        low, high = anchor_bounds(cfg)
        self.register_buffer("anchor_low", low, persistent=False)
        self.register_buffer("anchor_high", high, persistent=False)
        # Learnable random initial anchors, uniform over the grid and the time span (stored as logits).
        self.anchor_logits = nn.Parameter(torch.logit(torch.rand(q, 4).clamp(0.01, 0.99)))
        self.gaussian_embed = nn.Parameter(torch.randn(q, d) * 0.02)  # initial f_G
        self.blocks = nn.ModuleList(RefinerBlock(cfg, gated=k >= cfg.num_blocks - cfg.gated_blocks)
                                    for k in range(cfg.num_blocks))
        self.heads = GaussianHeads(cfg)
        self.ego_motion_head = EgoMotionHead(cfg) if cfg.velocity_mode == "decoupled" else None
        self.planning_head = PlanningHead(cfg)

    # ------------------------------------------------------------------------------------------------
    def encode(self, images: Tensor) -> FrameFeatures:
        """Image features of one frame: images [B, N, 3, H, W] RGB in [0, 1] -> `FrameFeatures`."""
        return self.encoder(images)

    def encode_history(self, images: Tensor) -> list[FrameFeatures]:
        """All T frames in one backbone pass: images [B, T, N, 3, H, W] -> T `FrameFeatures`."""
        b, t, n = images.shape[:3]
        feats = self.encoder(images.reshape(b, t * n, *images.shape[3:]))
        return [FrameFeatures(tuple(lv[:, k * n:(k + 1) * n] for lv in feats.levels), feats.strides,
                              feats.image_size, None if feats.depth is None else feats.depth[:, k * n:(k + 1) * n])
                for k in range(t)]

    def initial_anchors(self, batch_size: int, lidar_points: Sequence[Tensor | None] | Tensor | None) -> Tensor:
        """Anchor logits [B, Q, 4]: the learned random anchors, or (``anchor_init="lidar"`` / ``"depth"``: the
        LiDAR cloud / the depth head's surface points) in-grid points spread over space (deterministic,
        :meth:`lidar_anchor_positions`) with the remainder padded by the learned random anchors; μ_t of those
        anchors is 0 (the keyframe's time). A missing cloud (None) gives all random anchors."""
        u = self.anchor_logits[None].expand(batch_size, -1, -1)
        if self.cfg.anchor_init == "random" or lidar_points is None:
            return u
        if isinstance(lidar_points, Tensor):
            if lidar_points.dim() != 3 or lidar_points.shape[-1] != 3 or lidar_points.shape[0] != batch_size:
                raise ValueError(f"lidar_points must be [B, P, 3] or a list of B [P_b, 3] tensors, got "
                                 f"{tuple(lidar_points.shape)}")
            lidar_points = list(lidar_points)
        if len(lidar_points) != batch_size:
            raise ValueError(f"lidar_points has {len(lidar_points)} clouds for a batch of {batch_size}")
        rows = []
        for b, cloud in enumerate(lidar_points):
            if cloud is None:
                rows.append(u[b])
                continue
            if cloud.dim() != 2 or cloud.shape[1] != 3:
                raise ValueError(f"lidar_points[{b}] must be [P, 3], got {tuple(cloud.shape)}")
            points = self.lidar_anchor_positions(cloud.to(u.dtype))
            count = points.shape[0]
            if count == 0:
                rows.append(u[b])
                continue
            anchors = torch.cat([points, torch.zeros(count, 1, device=cloud.device, dtype=u.dtype)], -1)
            lidar_u = logits_from_anchors(anchors, self.anchor_low, self.anchor_high)
            rows.append(torch.cat([lidar_u, u[b, count:]], dim=0))
        return torch.stack(rows)

    @torch.no_grad()
    def depth_anchor_clouds(self, keyframe: FrameFeatures, intrinsics: Tensor, cam_to_ego: Tensor,
                            ego_to_current: Tensor) -> list[Tensor]:
        """The surface points the depth head sees in the keyframe's cameras (``anchor_init="depth"``): per
        stride-8 cell of every camera with a confident depth, the point at that depth on the cell's centre ray,
        in the current ego frame. :meth:`initial_anchors` spreads them over space as it does a LiDAR cloud.

        Args:
            keyframe: the newest frame's `FrameFeatures` (with ``depth``).
            intrinsics, cam_to_ego: [B, N, 3, 3] / [B, N, 4, 4] of that frame; ego_to_current: [B, 4, 4].

        Returns:
            B clouds [P_b, 3] metres (no gradient: the anchors' placement is not learned through the depth).
        """
        if keyframe.depth is None:
            raise ValueError("anchor_init 'depth' needs the depth head's distributions (FrameFeatures.depth)")
        return [transform_points(ego_to_current[b], depth_surface_points(
                    keyframe.depth[b], intrinsics[b], cam_to_ego[b], keyframe.image_size, self.cfg.depth_range))
                for b in range(keyframe.depth.shape[0])]

    def lidar_anchor_positions(self, cloud: Tensor) -> Tensor:
        """The points a cloud's anchors start at: its points strictly inside the grid, at most
        ``cfg.anchor_init_limit`` (0: Q) of them, spread over space rather than over the scan (deterministic).
        The cloud is a LiDAR scan or the depth head's surface points (:meth:`depth_anchor_clouds`).

        A spinning LiDAR puts most of its returns on the road near the ego, so taking every k-th point of
        the scan spends the anchors there (the first ``SMALL_LIDAR`` run: 2,048 anchors mostly on road).
        With more in-grid points than the limit, the points are merged per occupancy voxel (``cfg.grid.voxel_size``;
        the anchor is the mean of the voxel's points), and when more voxels than that remain they are taken
        round-robin over 4x-coarser cells: first one voxel of every coarse cell, then a second, ... so every
        region the scan reached gets anchors before any region gets many.

        Args:
            cloud: [P, 3] metres, current ego frame.

        Returns:
            [min(P_inside, limit), 3] metres (the first anchors of :meth:`initial_anchors`, in order); with at
            most ``limit`` points inside (limit = anchor_init_limit or Q), those points in their order.
        """
        lo, hi = self.anchor_low[:3], self.anchor_high[:3]
        inside = cloud[((cloud > lo) & (cloud < hi)).all(-1)]
        q = min(self.cfg.num_gaussians, self.cfg.anchor_init_limit or self.cfg.num_gaussians)
        if inside.shape[0] <= q:
            return inside
        voxel = float(self.cfg.grid.voxel_size)
        cells = ((inside - lo) / voxel).floor().long()                       # [P, 3] voxel indices, >= 0
        dims = ((hi - lo) / voxel).ceil().long() + 1
        key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        uniq, inverse = torch.unique(key, return_inverse=True)                # sorted voxel keys
        sums = torch.zeros(uniq.shape[0], 3, dtype=inside.dtype, device=inside.device).index_add_(0, inverse, inside)
        counts = torch.zeros(uniq.shape[0], dtype=inside.dtype, device=inside.device).index_add_(
            0, inverse, torch.ones_like(inside[:, 0]))
        centres = sums / counts[:, None]                                      # [V, 3] one point per voxel
        if centres.shape[0] <= q:
            return centres
        vc = torch.stack([uniq // (dims[1] * dims[2]), (uniq // dims[2]) % dims[1], uniq % dims[2]], -1) // 4
        coarse = (vc[:, 0] * dims[1] + vc[:, 1]) * dims[2] + vc[:, 2]
        order = torch.argsort(coarse, stable=True)                            # voxels grouped by coarse cell
        sorted_coarse = coarse[order]
        group_first = torch.searchsorted(sorted_coarse, sorted_coarse)      # index of each cell's first voxel
        rank = torch.empty_like(order)
        rank[order] = torch.arange(order.shape[0], device=order.device) - group_first   # k-th voxel of its cell
        pick = torch.argsort(rank * (coarse.max() + 1) + coarse, stable=True)[:q]
        return centres[pick.sort().values]

    # ------------------------------------------------------------------------------------------------
    def _sampling_velocity(self, world: GaussianWorld | FullGaussianWorld) -> Tensor:
        """The full velocity [B, Q, 3] m/s the world slices with: where the next block samples each Gaussian."""
        if isinstance(world, FullGaussianWorld):
            cov = world.covariance  # [B, Q, 4, 4] (x, y, z, t): the slice's mean moves by Σ_st / Σ_tt
            apparent = cov[..., :3, 3] / cov[..., 3, 3, None]
            return torch.cat([apparent[..., :2], torch.zeros_like(apparent[..., 2:])], -1)
        return world.velocity

    def _assemble(self, f: Tensor, anchor_logits: Tensor, ego_motion: Tensor | None) -> GaussianWorld | FullGaussianWorld:
        attrs: GaussianAttributes = self.heads(f)
        means, t_anchor = anchors_from_logits(anchor_logits, self.anchor_low, self.anchor_high)
        if self.cfg.covariance == "full4d":
            return FullGaussianWorld(
                means=torch.cat([means, t_anchor[..., None]], dim=-1),
                scales=torch.cat([attrs.scales, attrs.sigma_t[..., None]], dim=-1),
                q_left=attrs.quats, q_right=attrs.q_right, opacity=attrs.opacity, logits=attrs.logits)
        alpha = dynamic_weight(attrs.logits)
        if ego_motion is None:  # unified: one velocity per primitive, no decomposition
            vel_ego, vel_dyn = attrs.velocity, torch.zeros_like(attrs.velocity)
        else:
            vel_ego, vel_dyn = ego_induced_velocity(means, ego_motion), attrs.velocity
        return GaussianWorld(means=means, t_anchor=t_anchor, vel_ego=vel_ego, vel_dyn=vel_dyn, alpha=alpha,
                             scales=attrs.scales, quats=attrs.quats, sigma_t=attrs.sigma_t,
                             opacity=attrs.opacity, logits=attrs.logits)

    def forward(self, inp: GEMInputLike, features: Sequence[FrameFeatures] | None = None) -> GEMOutput:
        """Predict the Gaussian world and the plan.

        Args:
            inp: `GEMInput` or a ``gem_core.data.Batch`` (fields images, intrinsics, cam_to_ego,
                ego_to_current, frame_times, ego_state, ego_history; lidar_points optional).
            features: T cached `FrameFeatures` (oldest first), one per history frame, or None to encode
                ``inp.images`` here. With features given, ``inp.images`` is only shape-checked.

        Returns:
            `GEMOutput`.
        """
        b, t, n = _check_input(inp, self.cfg)
        if features is None:
            features = self.encode_history(inp.images)
        else:
            features = list(features)
            if len(features) != t:
                raise ValueError(f"features has {len(features)} FrameFeatures but the input has {t} history frames")
            for k, ff in enumerate(features):
                if ff.batch_size != b or ff.num_cameras != n:
                    raise ValueError(f"features[{k}] is for B={ff.batch_size}, N={ff.num_cameras}; "
                                     f"the input has B={b}, N={n}")
        if self.cfg.anchor_init == "depth":
            clouds = self.depth_anchor_clouds(features[-1], inp.intrinsics[:, -1], inp.cam_to_ego[:, -1],
                                              inp.ego_to_current[:, -1])
        else:
            clouds = getattr(inp, "lidar_points", None)
        anchor_logits = self.initial_anchors(b, clouds)
        f = self.gaussian_embed[None].expand(b, -1, -1)
        # Before any world exists, every Gaussian moves as the static scene does under the measured ego motion.
        means0, _ = anchors_from_logits(anchor_logits, self.anchor_low, self.anchor_high)
        velocity = ego_induced_velocity(means0, inp.ego_state[:, [0, 1, 4]])
        worlds = []
        ego_motion = None
        for block in self.blocks:
            f, anchor_logits = block(f, anchor_logits, velocity, features, inp.intrinsics, inp.cam_to_ego,
                                     inp.frame_times)
            ego_motion = None if self.ego_motion_head is None else self.ego_motion_head(
                f, inp.ego_state, inp.ego_history)
            world = self._assemble(f, anchor_logits, ego_motion)
            worlds.append(world)
            velocity = self._sampling_velocity(world)
        waypoints = self.planning_head(f, inp.ego_state, inp.ego_history)
        return GEMOutput(world=worlds[-1], waypoints=waypoints, ego_motion=ego_motion,
                         intermediate_worlds=tuple(worlds[:-1]), gaussian_features=f,
                         frame_features=tuple(features))

    def num_parameters(self) -> int:
        """Number of parameters (the backbone's unused ImageNet ``fc`` excluded)."""
        fc = sum(p.numel() for p in self.encoder.resnet.fc.parameters())
        return sum(p.numel() for p in self.parameters()) - fc


__all__ = ["GEMInputLike", "GEMInput", "GEMOutput", "GEM"]
