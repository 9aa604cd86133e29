"""The Gaussian refiner: spatio-temporal sampling, adaptive mixing, induced attention, anchor rectification.

One `RefinerBlock` updates the Gaussian features f_G [B, Q, D] and anchors (μ_s, μ_t):

(a) adaptive spatio-temporal sampling: each Gaussian emits P points offset around its anchor in space
    and time (offsets from its feature, bounded by ``offset_scale`` m / ``offset_time_scale`` s); each
    point is moved to every history frame's time t_k by the very slicing the splat uses,
    p_k = (μ_s + Δs) + v (t_k − (μ_t + Δt)) with v the full velocity (ego-induced + α·dynamic), which puts
    it in the ego frame at t_k, where the world draws it (`GaussianWorld.slice_at`); it is then projected
    into frame k's cameras (``cam_to_ego`` of that frame) and bilinearly sampled from the FPN levels
    (invalid projections masked, cameras averaged, levels weighted per point); the P·T samples are then
    mixed SparseBEV-style (`AdaptiveMixing`). With zero offsets a Gaussian is sampled exactly where the
    splat renders it at each history frame's time, so sampling and rendering agree by construction.
    With a depth head (``ModelConfig.depth_bins`` > 0) each camera's sample is weighted by `depth_gate`, the
    probability that the point lies at the depth its pixel sees (the encoder's per-pixel depth distribution,
    trained on LiDAR): a point in front of or behind the seen surface reads little, so a Gaussian on a camera
    ray is told from the one at the surface; the points' mean gates also enter the evidence directly;
(b) global interaction through M learnable latents f_B (induced attention, Set-Transformer ISAB):
    f_Z = MAB(f_B, f_G), f̃_G = MAB(f_G, f_Z), MAB = MHA + residual + LayerNorm + FFN;
(c) residual anchor rectification (Δμ_s, Δμ_t) = MLP(f̃_G), applied in normalised logit space so that
    anchors stay inside the grid and the time span.

Anchors are carried as logits u [B, Q, 4]: μ = low + (high - low) · sigmoid(u) per axis (x, y, z, t).
`sample_image_features_reference` is the slow per-camera loop the vectorised sampler is tested against.
"""

from __future__ import annotations

import math
import re

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from gem_core.backbone import FrameFeatures
from gem_core.config import ModelConfig
from gem_core.geometry import invert_transform, project_points, transform_points


def anchor_bounds(cfg: ModelConfig, device: torch.device | None = None,
                  dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """(low [4], high [4]) of the anchor box (x, y, z in metres from the grid; t in seconds)."""
    g = cfg.grid
    low = torch.tensor([g.x_range[0], g.y_range[0], g.z_range[0], cfg.time_span[0]], device=device, dtype=dtype)
    high = torch.tensor([g.x_range[1], g.y_range[1], g.z_range[1], cfg.time_span[1]], device=device, dtype=dtype)
    return low, high


def anchors_from_logits(u: Tensor, low: Tensor, high: Tensor) -> tuple[Tensor, Tensor]:
    """Anchor logits u [B, Q, 4] -> (μ_s [B, Q, 3] m, μ_t [B, Q] s)."""
    a = low + (high - low) * torch.sigmoid(u)
    return a[..., :3], a[..., 3]


def logits_from_anchors(anchors: Tensor, low: Tensor, high: Tensor, eps: float = 1e-4) -> Tensor:
    """Inverse of `anchors_from_logits`: anchors [..., 4] (x, y, z m; t s) -> logits [..., 4]."""
    unit = ((anchors - low) / (high - low)).clamp(eps, 1 - eps)
    return torch.logit(unit)


def _pixel_to_grid(uv: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Pixel coordinates (pixel centres at integers) -> grid_sample coordinates in [-1, 1] (align_corners=False)."""
    h, w = image_size
    scale = uv.new_tensor([2.0 / w, 2.0 / h])
    return (uv + 0.5) * scale - 1.0


def project_to_frame(points: Tensor, intrinsics: Tensor, cam_to_ego: Tensor, ego_to_current: Tensor | None,
                     image_size: tuple[int, int], with_depth: bool = False) -> tuple[Tensor, ...]:
    """Project points into the N cameras of one history frame.

    Args:
        points: [B, S, 3] m: in that frame's ego body (``ego_to_current`` None, as the sampler calls it: the
            world sliced at the frame's time is there), or in the current ego frame (``ego_to_current``
            given: they are first taken into the frame's ego body by its inverse).
        intrinsics: [B, N, 3, 3] pixels.
        cam_to_ego: [B, N, 4, 4] camera -> ego of this frame.
        ego_to_current: [B, 4, 4] ego of this frame -> current ego, or None (see ``points``).
        image_size: (H, W) pixels.
        with_depth: also return each point's depth along every camera's optical axis.

    Returns:
        (grid [B, N, S, 2] in [-1, 1] for grid_sample, valid [B, N, S] bool: in front and inside the image),
        and with ``with_depth`` depth [B, N, S] m (the camera-frame z).
    """
    cam_from_ego = invert_transform(cam_to_ego)  # [B, N, 4, 4]
    if ego_to_current is not None:
        cam_from_ego = cam_from_ego @ invert_transform(ego_to_current)[:, None]
    pts_cam = transform_points(cam_from_ego, points[:, None])  # [B, N, S, 3]
    uv, in_front = project_points(pts_cam, intrinsics)
    h, w = image_size
    inside = (uv[..., 0] > -0.5) & (uv[..., 0] < w - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < h - 0.5)
    grid = _pixel_to_grid(uv, image_size)
    valid = in_front & inside
    # Keep invalid coordinates finite and far outside so they cannot leak through bilinear taps.
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))
    if with_depth:
        return grid, valid, pts_cam[..., 2]
    return grid, valid


def depth_gate(depth_probs: Tensor, grid: Tensor, depth: Tensor, depth_range: tuple[float, float]) -> Tensor:
    """How likely each projected point lies on the surface its pixel sees: min(1, 2·p), p the probability
    mass of the pixel's depth distribution at the point's depth (bilinear in the image, linear across bins).

    Args:
        depth_probs: [B, N, NB, H, W] per-pixel depth distributions (`FrameFeatures.depth`), uniform bins over
            ``depth_range``.
        grid: [B, N, S, 2] grid_sample coordinates of the points (`project_to_frame`).
        depth: [B, N, S] m, the points' camera depths.

    Returns:
        [B, N, S] in [0, 1]; zero outside the image and outside ``depth_range``.
    """
    b, n, nb, h, w = depth_probs.shape
    s = grid.shape[2]
    lo, hi = depth_range
    z = (depth - lo) * (2.0 / (hi - lo)) - 1.0
    coords = torch.cat([grid, z[..., None]], dim=-1).reshape(b * n, s, 1, 1, 3)
    p = F.grid_sample(depth_probs.reshape(b * n, 1, nb, h, w), coords, mode="bilinear", padding_mode="zeros",
                      align_corners=False).view(b, n, s)
    return (2.0 * p).clamp(max=1.0)


def sample_image_features(features: FrameFeatures, grid: Tensor, valid: Tensor, level_weights: Tensor,
                          gate: Tensor | None = None) -> Tensor:
    """Bilinear samples of the FPN levels, averaged over the cameras that see each point, levels weighted.

    Without autograd (inference) the samples are taken only where a camera sees the point
    (:func:`sample_visible_features`: each point is seen by one or two of six cameras, so ~5x fewer bilinear
    taps, the same values up to float rounding); with autograd every camera is sampled (below).

    Args:
        features: levels [B, N, C, H_l, W_l].
        grid: [B, N, S, 2] grid_sample coordinates.
        valid: [B, N, S] bool.
        level_weights: [B, S, L] per point (e.g. a softmax over the L levels).
        gate: optional [B, N, S] factor on each camera's sample (`depth_gate`).

    Returns:
        [B, C, S] (channels first) Σ_l w_l · mean over valid cameras of the (gated) bilinear sample; zero where
        no camera sees the point.
    """
    if not torch.is_grad_enabled():
        return sample_visible_features(features, grid, valid, level_weights, gate)
    b, n, s, _ = grid.shape
    mask = valid.to(grid.dtype)  # [B, N, S]
    camera_weight = mask / mask.sum(1, keepdim=True).clamp_min(1.0)  # [B, N, S]
    if gate is not None:
        camera_weight = camera_weight * gate
    g = grid.reshape(b * n, s, 1, 2)
    out: Tensor | None = None
    for li, level in enumerate(features.levels):
        c = level.shape[2]
        sampled = F.grid_sample(level.reshape(b * n, c, *level.shape[-2:]), g, mode="bilinear",
                                padding_mode="zeros", align_corners=False).view(b, n, c, s)
        w = (camera_weight * level_weights[:, None, :, li]).unsqueeze(2)  # [B, N, 1, S]
        term = (sampled * w).sum(1)
        out = term if out is None else out + term
    assert out is not None
    return out


def sample_visible_features(features: FrameFeatures, grid: Tensor, valid: Tensor, level_weights: Tensor,
                            gate: Tensor | None = None) -> Tensor:
    """`sample_image_features` sampling only the (camera, point) pairs where the camera sees the point.

    The B·N camera images of a level are stacked into one tall image, each followed by one zero row (so that a
    bilinear tap past a camera's bottom edge reads zero, as grid_sample's zero padding does, not the next
    camera's top row), and the visible pairs are sampled from it in one grid_sample call; each sample, weighted
    by its camera share and level weight, is summed into its point (``index_add_``). Same arguments and result.
    """
    b, n, s, _ = grid.shape
    mask = valid.to(grid.dtype)
    camera_weight = (mask / mask.sum(1, keepdim=True).clamp_min(1.0)).reshape(-1)  # [B·N·S]
    pair = valid.reshape(-1).nonzero().squeeze(1)                                   # [V] into B·N·S
    image = torch.div(pair, s, rounding_mode="floor")                               # [V] b·N + camera
    point = torch.div(image, n, rounding_mode="floor") * s + pair % s               # [V] b·S + point
    g = grid.reshape(-1, 2).index_select(0, pair)                                   # [V, 2]
    w_cam = camera_weight.index_select(0, pair)                                     # [V]
    if gate is not None:
        w_cam = w_cam * gate.reshape(-1).index_select(0, pair)
    w_level = level_weights.reshape(b * s, -1).index_select(0, point)                # [V, L]
    total: Tensor | None = None                                                     # [C, V] over the levels
    for li, level in enumerate(features.levels):
        c, hl, wl = level.shape[2:]
        rows = hl + 1
        tall = F.pad(level.reshape(b * n, c, hl, wl), (0, 0, 0, 1))                # [B·N, C, H_l + 1, W_l]
        tall = tall.transpose(0, 1).reshape(1, c, b * n * rows, wl)
        # the row in the camera's own level, clamped to [-1, H_l] (beyond, every tap is zero padding either
        # way), then moved into its band of the tall image
        y = ((g[:, 1] + 1.0) * (hl / 2.0) - 0.5).clamp(-1.0, float(hl)) + image.to(g.dtype) * rows
        gy = (y + 0.5) * (2.0 / (b * n * rows)) - 1.0
        taps = F.grid_sample(tall, torch.stack([g[:, 0], gy], -1).view(1, 1, -1, 2), mode="bilinear",
                             padding_mode="zeros", align_corners=False).view(c, -1)   # [C, V]
        term = taps * (w_cam * w_level[:, li])
        total = term if total is None else total + term
    assert total is not None
    out = grid.new_zeros(b * s, total.shape[0]).index_add_(0, point, total.t())      # [B·S, C]
    return out.view(b, s, -1).permute(0, 2, 1)                                      # [B, C, S]


def sample_image_features_reference(features: FrameFeatures, grid: Tensor, valid: Tensor,
                                    level_weights: Tensor, gate: Tensor | None = None) -> Tensor:
    """Slow reference of `sample_image_features`: explicit loops and hand-written bilinear taps."""
    b, n, s, _ = grid.shape
    out = torch.zeros(b, features.levels[0].shape[2], s, dtype=grid.dtype, device=grid.device)
    for li, level in enumerate(features.levels):
        hl, wl = level.shape[-2:]
        for bi in range(b):
            for si in range(s):
                acc = torch.zeros(level.shape[2], dtype=grid.dtype, device=grid.device)
                cnt = 0
                for ni in range(n):
                    if not bool(valid[bi, ni, si]):
                        continue
                    cnt += 1
                    x = (float(grid[bi, ni, si, 0]) + 1) * wl / 2 - 0.5
                    y = (float(grid[bi, ni, si, 1]) + 1) * hl / 2 - 0.5
                    x0, y0 = math.floor(x), math.floor(y)
                    for xi, yi in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
                        wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
                        if gate is not None:
                            wgt = wgt * float(gate[bi, ni, si])
                        if 0 <= xi < wl and 0 <= yi < hl:
                            acc = acc + wgt * level[bi, ni, :, yi, xi]
                out[bi, :, si] += level_weights[bi, si, li] * acc / max(cnt, 1)
    return out


class AdaptiveMixing(nn.Module):
    """SparseBEV-style adaptive mixing: channel then point mixing with weights generated per Gaussian.

    Args:
        embed_dim: D.
        channels: C of the sampled features.
        in_points: P_in = P·T sampled points per Gaussian.
        out_points: P_out after point mixing.
        groups: G channel groups (each with C/G channels and its own mixing matrices).
    """

    def __init__(self, embed_dim: int, channels: int, in_points: int, out_points: int, groups: int) -> None:
        super().__init__()
        self.groups = groups
        self.group_channels = channels // groups
        self.in_points = in_points
        self.out_points = out_points
        self.channel_params = groups * self.group_channels ** 2
        self.point_params = groups * in_points * out_points
        self.generator = nn.Linear(embed_dim, self.channel_params + self.point_params)
        self.out_proj = nn.Linear(groups * out_points * self.group_channels, embed_dim)
        nn.init.zeros_(self.generator.weight)  # start from the static (bias) mixing
        with torch.no_grad():
            bound = 1.0 / self.group_channels ** 0.5
            self.generator.bias[: self.channel_params].uniform_(-bound, bound)
            bound = 1.0 / in_points ** 0.5
            self.generator.bias[self.channel_params:].uniform_(-bound, bound)

    def forward(self, query: Tensor, sampled: Tensor) -> Tensor:
        """query: [B, Q, D]; sampled: [B, Q, P_in, C] -> mixed [B, Q, D]."""
        b, q, p, c = sampled.shape
        g, cg = self.groups, self.group_channels
        params = self.generator(query)
        m_channel = params[..., : self.channel_params].reshape(b * q * g, cg, cg)
        m_point = params[..., self.channel_params:].reshape(b * q * g, self.out_points, p)
        x = sampled.reshape(b, q, p, g, cg).permute(0, 1, 3, 2, 4).reshape(b * q * g, p, cg)
        x = torch.bmm(x, m_channel)                       # channel mixing  [BQG, P_in, Cg]
        x = F.relu(F.layer_norm(x, x.shape[-2:]))
        x = torch.bmm(m_point, x)                         # point mixing    [BQG, P_out, Cg]
        x = F.relu(F.layer_norm(x, x.shape[-2:]))
        return self.out_proj(x.reshape(b, q, g * self.out_points * cg))


class SpatioTemporalSampler(nn.Module):
    """Adaptive spatio-temporal sampling (offsets, temporal warping, projection, sampling) + mixing."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.num_points = cfg.num_points
        self.num_levels = len(cfg.fpn_strides)
        self.checkpointing = cfg.sampler_checkpointing
        self.offsets = nn.Linear(cfg.embed_dim, cfg.num_points * 4)
        self.level_weights = nn.Linear(cfg.embed_dim, cfg.num_points * self.num_levels)
        self.register_buffer("offset_bound", torch.tensor(
            [cfg.offset_scale] * 3 + [cfg.offset_time_scale]), persistent=False)
        self.mixing = AdaptiveMixing(cfg.embed_dim, cfg.fpn_channels, cfg.num_points * cfg.num_history,
                                     cfg.mixing_out_points, cfg.mixing_groups)
        # Depth-aware sampling: each camera's sample is weighted by `depth_gate`, and the points' mean gates
        # (how much seen surface each of the T·P points found) enter the evidence through a zero-initialised map.
        self.depth_range = tuple(cfg.depth_range)
        self.gate_proj = None
        if cfg.depth_bins:
            self.gate_proj = nn.Linear(cfg.num_points * cfg.num_history, cfg.embed_dim)
            nn.init.zeros_(self.gate_proj.weight)
            nn.init.zeros_(self.gate_proj.bias)
        nn.init.uniform_(self.offsets.weight, -0.01, 0.01)
        nn.init.uniform_(self.offsets.bias, -1.0, 1.0)
        nn.init.zeros_(self.level_weights.weight)
        nn.init.zeros_(self.level_weights.bias)

    def sampling_points(self, query: Tensor, means: Tensor, t_anchor: Tensor) -> tuple[Tensor, Tensor]:
        """query [B, Q, D], μ_s [B, Q, 3], μ_t [B, Q] -> (points [B, Q, P, 3] m, times [B, Q, P] s).

        Each point is a spatio-temporal anchor (μ_s + Δs at μ_t + Δt) on the Gaussian's trajectory's frame.
        """
        b, q, _ = query.shape
        off = torch.tanh(self.offsets(query).reshape(b, q, self.num_points, 4)) * self.offset_bound
        return means[:, :, None] + off[..., :3], t_anchor[:, :, None] + off[..., 3]

    @staticmethod
    def points_at_frame(points: Tensor, times: Tensor, velocity: Tensor, frame_time: Tensor) -> Tensor:
        """The sampling points moved to a frame's time by the splat's slicing, p + v (t_k − t).

        Args:
            points: [B, Q, P, 3] m; times: [B, Q, P] s (from `sampling_points`).
            velocity: [B, Q, 3] m/s, the full velocity the world slices with (ego-induced + α·dynamic).
            frame_time: [B] s, t_k.

        Returns:
            [B, Q, P, 3] m in the ego frame at t_k (where `GaussianWorld.slice_at(t_k)` puts the Gaussian).
        """
        dt = frame_time[:, None, None] - times
        return points + velocity[:, :, None] * dt[..., None]

    def forward(self, query: Tensor, means: Tensor, t_anchor: Tensor, velocity: Tensor,
                features: list[FrameFeatures], intrinsics: Tensor, cam_to_ego: Tensor,
                frame_times: Tensor) -> Tensor:
        """Sample the history's image features around each Gaussian and mix them.

        Args:
            query: [B, Q, D] Gaussian features (+ positional embedding).
            means: [B, Q, 3] μ_s, m: the Gaussian's position at t = μ_t, in the ego frame at μ_t.
            t_anchor: [B, Q] μ_t, s.
            velocity: [B, Q, 3] m/s, the full velocity estimate the world slices with (ego-induced scene motion
                + α·dynamic), ego axes.
            features: T `FrameFeatures` (one per history frame, oldest first).
            intrinsics: [B, T, N, 3, 3]; cam_to_ego: [B, T, N, 4, 4]; frame_times: [B, T] s.

        Returns:
            [B, Q, D] aggregated image evidence.
        """
        b, q, _ = query.shape
        p = self.num_points
        points, times = self.sampling_points(query, means, t_anchor)
        lw = torch.softmax(self.level_weights(query).reshape(b, q * p, self.num_levels), dim=-1)
        gated = self.gate_proj is not None
        per_frame, gates = [], []
        for k, feats in enumerate(features):
            if gated and feats.depth is None:
                raise ValueError(f"this model samples with depth (depth_bins > 0) but features[{k}] has no depth")

            def sample_frame(points: Tensor, times: Tensor, velocity: Tensor, lw: Tensor,
                             k: int = k, feats: FrameFeatures = feats) -> tuple[Tensor, Tensor | None]:
                moved = self.points_at_frame(points, times, velocity, frame_times[:, k])  # ego frame at t_k
                proj = project_to_frame(moved.reshape(b, q * p, 3), intrinsics[:, k], cam_to_ego[:, k],
                                        None, feats.image_size, with_depth=gated)
                grid, valid = proj[0], proj[1]
                if not gated:
                    return sample_image_features(feats, grid, valid, lw), None      # [B, C, Q·P]
                gate = depth_gate(feats.depth, grid, proj[2], self.depth_range) * valid
                seen = gate.sum(1) / valid.sum(1).clamp_min(1)                      # [B, Q·P] mean gate
                return sample_image_features(feats, grid, valid, lw, gate), seen

            if self.checkpointing and torch.is_grad_enabled():
                # Recompute the [B, N, C, Q·P] per-camera samples in backward instead of storing them.
                sampled, seen = checkpoint(sample_frame, points, times, velocity, lw, use_reentrant=False)
            else:
                sampled, seen = sample_frame(points, times, velocity, lw)
            per_frame.append(sampled)
            gates.append(seen)
        c = per_frame[0].shape[1]
        stacked = torch.stack(per_frame, dim=2).view(b, c, len(features), q, p)
        stacked = stacked.permute(0, 3, 2, 4, 1).reshape(b, q, len(features) * p, c)  # [B, Q, T·P, C]
        evidence = self.mixing(query, stacked)
        if gated:
            seen = torch.stack(gates, dim=1).view(b, len(features), q, p).permute(0, 2, 1, 3)  # [B, Q, T, P]
            evidence = evidence + self.gate_proj(seen.reshape(b, q, len(features) * p))
        return evidence


class MultiheadAttentionBlock(nn.Module):
    """MAB(X, Y) = LN(H + FFN(H)), H = LN(X + MHA(X, Y, Y)) (Set Transformer)."""

    def __init__(self, dim: int, heads: int, ffn_dim: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.GELU(), nn.Linear(ffn_dim, dim))
        self.norm2 = nn.LayerNorm(dim)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """x: [B, Lx, D] queries, y: [B, Ly, D] keys/values -> [B, Lx, D]."""
        h = self.norm1(x + self.attn(x, y, y, need_weights=False)[0])
        return self.norm2(h + self.ffn(h))


class InducedAttention(nn.Module):
    """Global interaction through M learnable latents f_B: f_Z = MAB(f_B, f_G), f̃_G = MAB(f_G, f_Z)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, cfg.embed_dim) * 0.02)  # f_B [M, D]
        self.gather = MultiheadAttentionBlock(cfg.embed_dim, cfg.num_heads, cfg.ffn_dim)
        self.broadcast = MultiheadAttentionBlock(cfg.embed_dim, cfg.num_heads, cfg.ffn_dim)

    def forward(self, f: Tensor) -> Tensor:
        """f: [B, Q, D] -> f̃_G [B, Q, D] (cost O(Q·M), not O(Q²))."""
        z = self.gather(self.latents.expand(f.shape[0], -1, -1), f)  # f_Z [B, M, D]
        return self.broadcast(f, z)


GATE_PARAMETER = re.compile(r"(^|\.)blocks\.\d+\.gate_(features|anchors)$")
"""Names of the gated refiner blocks' gates (a DDP wrapper's ``module.`` prefix allowed; not the sampler's
``gate_proj`` of depth-aware models)."""


class RefinerBlock(nn.Module):
    """One refiner block: (a) sampling + mixing, (b) induced attention, (c) anchor rectification.

    A *gated* block (``gated=True``; the last ``cfg.gated_blocks`` blocks of a GEM) adds its update through
    learnable gates that start at zero, ReZero / LayerScale style: f ← f + γ_f ⊙ (f̃ − f) with γ_f ∈ R^D and
    u ← u + γ_u Δu with one γ_u per anchor coordinate. At γ = 0 the block is the identity, so a block appended
    to a trained model (``tools/grow_blocks.py``) leaves its outputs unchanged until training opens the gates.
    """

    def __init__(self, cfg: ModelConfig, gated: bool = False) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.pos_embed = nn.Sequential(nn.Linear(4, d), nn.ReLU(inplace=True), nn.Linear(d, d))
        self.sampler = SpatioTemporalSampler(cfg)
        self.norm = nn.LayerNorm(d)
        self.interaction = InducedAttention(cfg)
        self.rectify = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, 4))
        self.rectify_scale = cfg.rectify_scale
        nn.init.zeros_(self.rectify[-1].weight)
        nn.init.zeros_(self.rectify[-1].bias)
        low, high = anchor_bounds(cfg)
        self.register_buffer("low", low, persistent=False)
        self.register_buffer("high", high, persistent=False)
        self.gated = gated
        if gated:
            self.gate_features = nn.Parameter(torch.zeros(d))
            self.gate_anchors = nn.Parameter(torch.zeros(4))

    def forward(self, f: Tensor, anchor_logits: Tensor, velocity: Tensor, features: list[FrameFeatures],
                intrinsics: Tensor, cam_to_ego: Tensor, frame_times: Tensor) -> tuple[Tensor, Tensor]:
        """Refine features and anchors.

        Args:
            f: [B, Q, D] Gaussian features f_G.
            anchor_logits: [B, Q, 4] anchor logits u (see module docstring).
            velocity: [B, Q, 3] m/s, the current estimate of the full velocity the world slices with.
            features, intrinsics, cam_to_ego, frame_times: see `SpatioTemporalSampler`.

        Returns:
            (f̃_G [B, Q, D], rectified anchor logits [B, Q, 4]).
        """
        means, t_anchor = anchors_from_logits(anchor_logits, self.low, self.high)
        query = f + self.pos_embed(torch.sigmoid(anchor_logits))
        evidence = self.sampler(query, means, t_anchor, velocity, features, intrinsics, cam_to_ego, frame_times)
        refined = self.interaction(self.norm(query + evidence))
        delta = torch.tanh(self.rectify(refined)) * self.rectify_scale  # (Δμ_s, Δμ_t) in logit units
        if self.gated:
            return f + self.gate_features * (refined - f), anchor_logits + self.gate_anchors * delta
        return refined, anchor_logits + delta


__all__ = [
    "anchor_bounds", "anchors_from_logits", "logits_from_anchors", "project_to_frame", "depth_gate",
    "sample_image_features",
    "sample_visible_features",
    "sample_image_features_reference", "AdaptiveMixing", "SpatioTemporalSampler", "MultiheadAttentionBlock",
    "InducedAttention", "RefinerBlock", "GATE_PARAMETER",
]
