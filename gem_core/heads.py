"""Output heads of GEM: Gaussian attributes, velocity decomposition (ego motion) and planning.

- `GaussianHeads`: per-Gaussian semantic logits (18), opacity o (sigmoid), bounded scales (sigmoid
  mapped to ``scale_range`` m), unit quaternion, dynamic planar velocity v_dyn (z = 0, tanh-bounded),
  temporal scale σ_t = softplus(·) + ``sigma_t_min``; for ``velocity_mode="unified"`` one velocity per
  primitive; for ``covariance="full4d"`` 4D scales and a left/right quaternion pair.
- `EgoMotionHead`: a 3-layer MLP encodes (ego_state, ego_history) into a scene query that cross-attends
  to the Gaussian features and predicts the ego's planar rigid motion over the horizon (v_x, v_y, ω).
  The ego-induced velocity of a static point p seen from the moving ego is
  v_scene(p) = −v_ego − ω × p (`ego_induced_velocity`); the primitive's velocity is v_scene + α·v_dyn with
  α = Σ_{c ∈ dynamic} softmax(logits)_c (`dynamic_weight`).
- `PlanningHead`: a second ego encoder makes the trajectory query, which cross-attends to *detached*
  Gaussian features; an MLP gives K incremental planar displacements (residuals on the measured
  constant-velocity step), summed into waypoints.
  `plan_pose_at` interpolates the planned pose (x, y, yaw) at any t in [0, K·dt].
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gem_core.classes import DYNAMIC_CLASSES, NUM_CLASSES
from gem_core.config import ModelConfig


def ego_induced_velocity(means: Tensor, ego_motion: Tensor) -> Tensor:
    """Apparent velocity of static points in the moving ego frame: v_scene(p) = −v_ego − ω × p.

    Args:
        means: [B, Q, 3] points p, metres, current ego frame.
        ego_motion: [B, 3] ego planar rigid motion (v_x m/s, v_y m/s, ω rad/s about +z).

    Returns:
        [B, Q, 3] m/s, z = 0: (−v_x + ω·p_y, −v_y − ω·p_x, 0).
    """
    if ego_motion.shape[-1] != 3 or means.shape[-1] != 3:
        raise ValueError(f"ego_induced_velocity needs means [B, Q, 3] and ego_motion [B, 3], got "
                         f"{tuple(means.shape)} and {tuple(ego_motion.shape)}")
    vx, vy, omega = (ego_motion[:, None, i] for i in range(3))
    px, py = means[..., 0], means[..., 1]
    return torch.stack([-vx + omega * py, -vy - omega * px, torch.zeros_like(px)], dim=-1)


def dynamic_weight(logits: Tensor) -> Tensor:
    """α = summed softmax probability of the dynamic classes: logits [B, Q, 18] -> [B, Q] in [0, 1]."""
    probs = torch.softmax(logits, dim=-1)
    return probs[..., list(DYNAMIC_CLASSES)].sum(-1)


def plan_pose_at(waypoints: Tensor, t: float | Tensor, dt: float = 0.5) -> Tensor:
    """Planned planar pose at time t, interpolating the polyline origin → waypoint 1 → ... → waypoint K.

    Args:
        waypoints: [B, K, 2] cumulative (x, y) metres in the current ego frame, waypoint k at t = (k+1)·dt.
        t: seconds in [0, K·dt]; a float or a [B] tensor.
        dt: seconds between waypoints.

    Returns:
        [B, 3] (x m, y m, yaw rad); yaw is the direction of the path segment containing t (0 for a
        zero-length segment).

    Raises:
        ValueError: if t lies outside [0, K·dt] or waypoints is not [B, K, 2].
    """
    if waypoints.dim() != 3 or waypoints.shape[-1] != 2:
        raise ValueError(f"waypoints must be [B, K, 2], got {tuple(waypoints.shape)}")
    b, k, _ = waypoints.shape
    horizon = k * dt
    tt = torch.as_tensor(t, dtype=waypoints.dtype, device=waypoints.device).reshape(-1).expand(b)
    if bool(((tt < -1e-6) | (tt > horizon + 1e-6)).any()):
        raise ValueError(f"plan_pose_at: t must lie in [0, {horizon}] s, got {tt.tolist()}")
    path = torch.cat([waypoints.new_zeros(b, 1, 2), waypoints], dim=1)      # [B, K+1, 2]
    s = (tt / dt).clamp(0, k)
    i = s.floor().long().clamp(max=k - 1)
    frac = (s - i.to(s.dtype))[:, None]
    start = path[torch.arange(b), i]
    seg = path[torch.arange(b), i + 1] - start
    xy = start + frac * seg
    yaw = torch.atan2(seg[:, 1], seg[:, 0])
    return torch.cat([xy, yaw[:, None]], dim=-1)


class EgoEncoder(nn.Module):
    """3-layer MLP over (ego_state [B, 5], ego_history [B, T, 3]) -> a query [B, 1, D]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.num_history = cfg.num_history
        h = cfg.ego_hidden_dim
        self.mlp = nn.Sequential(nn.Linear(5 + 3 * cfg.num_history, h), nn.ReLU(inplace=True),
                                 nn.Linear(h, h), nn.ReLU(inplace=True), nn.Linear(h, cfg.embed_dim))

    def forward(self, ego_state: Tensor, ego_history: Tensor) -> Tensor:
        b = ego_state.shape[0]
        return self.mlp(torch.cat([ego_state, ego_history.reshape(b, -1)], dim=-1))[:, None]


class _QueryReadout(nn.Module):
    """One query cross-attends to the Gaussian features, then an MLP reads it out."""

    def __init__(self, cfg: ModelConfig, out_dim: int) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.encoder = EgoEncoder(cfg)
        self.attn = nn.MultiheadAttention(d, cfg.num_heads, batch_first=True)
        self.norm = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True), nn.Linear(d, out_dim))

    def forward(self, gaussian_features: Tensor, ego_state: Tensor, ego_history: Tensor) -> Tensor:
        q = self.encoder(ego_state, ego_history)
        q = self.norm(q + self.attn(q, gaussian_features, gaussian_features, need_weights=False)[0])
        return self.mlp(q[:, 0])


class EgoMotionHead(nn.Module):
    """Scene query -> the ego's planar rigid motion over the horizon (v_x m/s, v_y m/s, ω rad/s)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.readout = _QueryReadout(cfg, 3)

    def forward(self, gaussian_features: Tensor, ego_state: Tensor, ego_history: Tensor) -> Tensor:
        """gaussian_features [B, Q, D], ego_state [B, 5], ego_history [B, T, 3] -> [B, 3].

        The measured (v_x, v_y, yaw_rate) of ``ego_state`` is the prior; the head predicts a residual.
        """
        prior = ego_state[:, [0, 1, 4]]
        return prior + self.readout(gaussian_features, ego_state, ego_history)


class PlanningHead(nn.Module):
    """Trajectory query on stop-gradient Gaussian features -> K cumulative planar waypoints.

    Each incremental displacement is the constant-velocity step (v_x, v_y)·dt of the measured ego state
    plus a learned residual, so that an untrained head already plans "keep going".
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.num_waypoints = cfg.num_waypoints
        self.dt = cfg.frame_dt
        self.readout = _QueryReadout(cfg, 2 * cfg.num_waypoints)

    def forward(self, gaussian_features: Tensor, ego_state: Tensor, ego_history: Tensor) -> Tensor:
        """gaussian_features [B, Q, D] (detached here), ego_state [B, 5], ego_history [B, T, 3]
        -> waypoints [B, K, 2] metres, cumulative, current ego frame."""
        residual = self.readout(gaussian_features.detach(), ego_state, ego_history)
        steps = residual.reshape(-1, self.num_waypoints, 2) + ego_state[:, None, :2] * self.dt
        return torch.cumsum(steps, dim=1)


class GaussianAttributes(NamedTuple):
    """Raw per-Gaussian head outputs (before assembling a world).

    logits [B, Q, 18]; opacity [B, Q] in (0, 1); scales [B, Q, 3] m; quats [B, Q, 4] unit (w, x, y, z);
    velocity [B, Q, 3] m/s z = 0 (v_dyn, or the single velocity in unified mode); sigma_t [B, Q] s;
    q_right [B, Q, 4] unit (full4d only, else None).
    """

    logits: Tensor
    opacity: Tensor
    scales: Tensor
    quats: Tensor
    velocity: Tensor
    sigma_t: Tensor
    q_right: Tensor | None


class GaussianHeads(nn.Module):
    """Per-Gaussian attribute heads (one linear layer each over f_G)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.embed_dim
        self.scale_low, self.scale_high = cfg.scale_range
        self.sigma_t_min = cfg.sigma_t_min
        self.max_speed = cfg.max_dynamic_speed
        self.full4d = cfg.covariance == "full4d"
        self.semantic = nn.Linear(d, NUM_CLASSES)
        self.opacity = nn.Linear(d, 1)
        self.scale = nn.Linear(d, 3)
        self.rotation = nn.Linear(d, 8 if self.full4d else 4)
        self.velocity = nn.Linear(d, 2)
        self.sigma_t = nn.Linear(d, 1)
        with torch.no_grad():
            start = (0.5 - self.scale_low) / (self.scale_high - self.scale_low)  # start near 0.5 m
            self.scale.bias.fill_(math.log(start / (1 - start)))
            self.rotation.weight.mul_(0.1)
            self.rotation.bias.zero_()
            self.rotation.bias[0] = 1.0
            if self.full4d:
                self.rotation.bias[4] = 1.0
            self.velocity.weight.mul_(0.1)
            self.velocity.bias.zero_()
            self.sigma_t.bias.fill_(math.log(math.expm1(1.0)))  # σ_t ≈ 1 s + min

    def saturation_penalty(self, f: Tensor, margin: float) -> Tensor:
        """Mean of relu(|z| - margin)² over the opacity and scale pre-activations z of features f [B, Q, D].

        Both heads are sigmoids onto a bounded range, and a sigmoid's gradient vanishes deep in
        saturation (sigmoid'(7) ≈ 1e-3). Gaussians that most of the scene pushes against a bound (the
        ground wants scales beyond ``scale_range``'s top) drag the shared heads there: in the shipped
        SMALL model the car Gaussians' x-scale pre-activation has a median of 7. Added to the loss
        (`TrainConfig.saturation_weight`), this keeps every pre-activation within ``margin``
        (sigmoid(4) = 0.982), where the data still moves it. What it changed on the synthetic world
        (the pre-activations, not car IoU) is in models/MODEL_CARD.md.
        """
        z = torch.cat([self.opacity(f), self.scale(f)], dim=-1)
        return F.relu(z.abs() - margin).square().mean()

    def forward(self, f: Tensor) -> GaussianAttributes:
        """f: [B, Q, D] -> `GaussianAttributes`."""
        scales = self.scale_low + (self.scale_high - self.scale_low) * torch.sigmoid(self.scale(f))
        rot = self.rotation(f)
        quats = F.normalize(rot[..., :4], dim=-1, eps=1e-6)
        q_right = F.normalize(rot[..., 4:], dim=-1, eps=1e-6) if self.full4d else None
        vxy = torch.tanh(self.velocity(f) / self.max_speed) * self.max_speed
        velocity = torch.cat([vxy, torch.zeros_like(vxy[..., :1])], dim=-1)
        sigma_t = F.softplus(self.sigma_t(f))[..., 0] + self.sigma_t_min
        return GaussianAttributes(
            logits=self.semantic(f), opacity=torch.sigmoid(self.opacity(f))[..., 0], scales=scales,
            quats=quats, velocity=velocity, sigma_t=sigma_t, q_right=q_right)


__all__ = [
    "ego_induced_velocity", "dynamic_weight", "plan_pose_at", "EgoEncoder", "EgoMotionHead", "PlanningHead",
    "GaussianAttributes", "GaussianHeads",
]
