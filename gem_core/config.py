"""Typed, frozen configuration for GEM: the voxel grid, the model and training.

Presets are named instances (``PAPER``, ``SMALL`` and the ablations); command-line tools override
single fields with ``dataclasses.replace``. ``tests/test_config.py`` diffs the presets so that a silent
change shows.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from gem_core.classes import NUM_CLASSES


@dataclass(frozen=True)
class GridConfig:
    """The Occ3D voxel grid, in the ego frame (x forward, y left, z up; metres).

    Voxel [i, j, k] has its centre at (x_min + (i + 0.5) * voxel_size, ...). Defaults are Occ3D-nuScenes:
    200 x 200 x 16 voxels of 0.4 m over x, y in [-40, 40] m and z in [-1, 5.4] m.
    """

    x_range: tuple[float, float] = (-40.0, 40.0)
    y_range: tuple[float, float] = (-40.0, 40.0)
    z_range: tuple[float, float] = (-1.0, 5.4)
    voxel_size: float = 0.4

    def __post_init__(self) -> None:
        if self.voxel_size <= 0:
            raise ValueError(f"voxel_size must be positive, got {self.voxel_size}")
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not hi > lo:
                raise ValueError(f"{name} must be (low, high) with high > low, got {(lo, hi)}")
            n = (hi - lo) / self.voxel_size
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"{name} {(lo, hi)} is not a whole number of {self.voxel_size} m voxels")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(X, Y, Z) voxel counts."""
        return tuple(
            int(round((hi - lo) / self.voxel_size)) for lo, hi in (self.x_range, self.y_range, self.z_range)
        )  # type: ignore[return-value]

    @property
    def origin(self) -> tuple[float, float, float]:
        """Lower corner (x_min, y_min, z_min) of the grid, metres."""
        return (self.x_range[0], self.y_range[0], self.z_range[0])

    @property
    def num_classes(self) -> int:
        return NUM_CLASSES


OCC3D_GRID = GridConfig()

FORECAST_HORIZONS: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
"""s after the observation: the horizons forecasts are published and scored at by default (the occupancy
forecasting protocol: every 0.5 s keyframe of the 3 s horizon); gem_node's ``horizons``, gem-bag-infer's
``--horizons``, the demo."""

__all__ = ["GridConfig", "OCC3D_GRID", "FORECAST_HORIZONS"]


@dataclass(frozen=True)
class ModelConfig:
    """The GEM network. Field meanings follow the paper's symbols (Q Gaussians, D channels, M latents).

    Owned by gem_core/model.py and friends; extend with new fields (with defaults), never rename silently.
    The defaults are the paper's setting (``PAPER``); ``SMALL`` is the CPU-trainable one.
    """

    num_gaussians: int = 25_600          # Q
    embed_dim: int = 256                 # D
    num_latents: int = 1_280             # M, induced-attention latents
    num_blocks: int = 3                  # refiner blocks
    num_heads: int = 8
    backbone_depth: int = 50             # ResNet 18 / 34 / 50
    image_size: tuple[int, int] = (256, 704)   # (H, W) network input
    num_cameras: int = 6
    num_history: int = 5                 # keyframes, 2 s at 2 Hz
    frame_dt: float = 0.5                # s between keyframes
    horizon: float = 3.0                 # s, forecast horizon
    num_waypoints: int = 6               # planning steps, frame_dt apart
    velocity_mode: str = "decoupled"     # "decoupled" (v_scene + α v_dyn) or "unified"
    covariance: str = "structured"       # "structured" (Σ_{s|t}, σ_t) or "full4d"
    anchor_init: str = "random"          # "random", "lidar" or "depth" (the depth head's surface points)
    anchor_init_limit: int = 0           # at most this many anchors start at those points (0: up to Q)
    grid: GridConfig = field(default_factory=GridConfig)
    # --- backbone / FPN -------------------------------------------------------------------------
    fpn_channels: int = 256              # C, channels of every FPN level
    fpn_strides: tuple[int, ...] = (8, 16, 32)   # FPN levels used by the sampler (subset of 8/16/32)
    backbone_frozen_bn: bool = False     # keep ResNet BatchNorm in eval mode (statistics frozen)
    # --- refiner ---------------------------------------------------------------------------------
    num_points: int = 4                  # P sampling points per Gaussian (each seen in all T frames)
    offset_scale: float = 2.0            # m, bound of the spatial sampling offsets around μ_s
    offset_time_scale: float = 0.5       # s, bound of the temporal sampling offsets around μ_t
    mixing_groups: int = 8               # channel groups of the adaptive mixing
    mixing_out_points: int = 16          # points after adaptive point mixing
    ffn_dim: int = 512                   # hidden width of the refiner FFN
    rectify_scale: float = 1.0           # bound of one block's anchor step (logit units, normalised)
    gated_blocks: int = 0                # the last N blocks add their update through gates that start at 0
    time_span: tuple[float, float] = (-2.0, 3.0)   # s, range of the temporal anchors μ_t
    sampler_checkpointing: bool = True   # recompute per-camera samples in backward (saves GPU memory)
    # --- depth-aware sampling (off with depth_bins = 0) --------------------------------------------
    depth_bins: int = 0                  # bins of the per-pixel depth distribution predicted at stride 8
    depth_range: tuple[float, float] = (1.0, 61.0)  # m, camera depth the (uniform) bins cover
    # --- heads -----------------------------------------------------------------------------------
    scale_range: tuple[float, float] = (0.05, 2.0)  # m, bounds of the spatial scales
    sigma_t_min: float = 0.05            # s, lower bound of the temporal scale σ_t
    max_dynamic_speed: float = 30.0      # m/s, bound of |v_dyn| per axis (tanh)
    ego_hidden_dim: int = 256            # width of the ego-state encoders

    def __post_init__(self) -> None:
        if self.velocity_mode not in ("decoupled", "unified"):
            raise ValueError(f"velocity_mode must be 'decoupled' or 'unified', got {self.velocity_mode!r}")
        if self.covariance not in ("structured", "full4d"):
            raise ValueError(f"covariance must be 'structured' or 'full4d', got {self.covariance!r}")
        if self.anchor_init not in ("random", "lidar", "depth"):
            raise ValueError(f"anchor_init must be 'random', 'lidar' or 'depth', got {self.anchor_init!r}")
        if self.backbone_depth not in (18, 34, 50):
            raise ValueError(f"backbone_depth must be 18, 34 or 50, got {self.backbone_depth}")
        positive = ("num_gaussians", "embed_dim", "num_latents", "num_blocks", "num_heads", "num_cameras",
                    "num_history", "num_waypoints", "fpn_channels", "num_points", "mixing_groups",
                    "mixing_out_points", "ffn_dim", "ego_hidden_dim")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.gated_blocks <= self.num_blocks:
            raise ValueError(f"ModelConfig.gated_blocks must be in [0, num_blocks={self.num_blocks}], "
                             f"got {self.gated_blocks}")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"ModelConfig.embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        if self.fpn_channels % self.mixing_groups:
            raise ValueError(
                f"ModelConfig.fpn_channels {self.fpn_channels} is not divisible by mixing_groups {self.mixing_groups}")
        if not self.fpn_strides or any(s not in (8, 16, 32) for s in self.fpn_strides) \
                or len(set(self.fpn_strides)) != len(self.fpn_strides):
            raise ValueError(f"ModelConfig.fpn_strides must be distinct values from (8, 16, 32), got {self.fpn_strides}")
        h, w = self.image_size
        if h < 32 or w < 32:
            raise ValueError(f"ModelConfig.image_size {self.image_size} must be at least 32 x 32 pixels")
        lo, hi = self.scale_range
        if not 0 < lo < hi:
            raise ValueError(f"ModelConfig.scale_range must be (low, high) with 0 < low < high, got {self.scale_range}")
        if not self.time_span[1] > self.time_span[0]:
            raise ValueError(f"ModelConfig.time_span must be (low, high) with high > low, got {self.time_span}")
        if self.depth_bins < 0:
            raise ValueError(f"ModelConfig.depth_bins must be >= 0 (0 = no depth head), got {self.depth_bins}")
        if self.anchor_init_limit < 0:
            raise ValueError(f"ModelConfig.anchor_init_limit must be >= 0 (0 = up to Q), got {self.anchor_init_limit}")
        if self.anchor_init == "depth" and not self.depth_bins:
            raise ValueError("ModelConfig.anchor_init 'depth' starts the anchors at the depth head's surface points: "
                             "it needs depth_bins > 0")
        if self.depth_bins and 8 not in self.fpn_strides:
            raise ValueError(f"ModelConfig.depth_bins needs the stride-8 FPN level, fpn_strides is {self.fpn_strides}")
        if not 0 <= self.depth_range[0] < self.depth_range[1]:
            raise ValueError(f"ModelConfig.depth_range must be (low, high) with 0 <= low < high, got {self.depth_range}")
        for name in ("frame_dt", "horizon", "sigma_t_min", "max_dynamic_speed", "offset_scale",
                     "offset_time_scale", "rectify_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ModelConfig.{name} must be positive, got {getattr(self, name)}")

    @property
    def history_span(self) -> float:
        """s, time covered by the history frames ((num_history - 1) * frame_dt)."""
        return (self.num_history - 1) * self.frame_dt


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and supervision (paper defaults)."""

    lr: float = 2e-4
    weight_decay: float = 0.01
    epochs: int = 20
    batch_size: int = 1
    warmup_iters: int = 500
    grad_clip: float = 35.0
    ce_weight: float = 6.0
    lovasz_weight: float = 1.0
    plan_weight: float = 1.0
    use_camera_mask: bool = True
    seed: int = 0
    # Per-class weights of the cross-entropy (18 values, Occ3D order); () = unweighted (the paper).
    # gem-train --class-weights balanced computes them from the training labels.
    class_weights: tuple[float, ...] = ()
    # Supervise the present (t = 0, the keyframe's own labels) with the future times, as the paper
    # supervises every training timestamp.
    supervise_present: bool = True
    # Deep supervision: the worlds of the earlier refiner blocks get the same occupancy loss (weighted
    # ``deep_supervision_weight`` each; GaussianFormer / SparseBEV style). The plan reads the last block only.
    # Off by default: measured worse at the same budget (held-out car IoU at 1 s 7.1 vs 8.2 %; models/MODEL_CARD.md).
    deep_supervision: bool = False
    deep_supervision_weight: float = 1.0
    # Lovász on at most this many supervised voxels, drawn uniformly at random each step (0 = all of them).
    # Its sort is most of a step on the 0.4 m grid (1.7 M supervised voxels over 7 times: ~9 s of 14 on one
    # CPU thread); a uniform subset keeps the Jaccard ratios it is built on in expectation. CE uses all voxels.
    lovasz_max_voxels: int = 0
    # Weight of the depth loss (models with a depth head, ``ModelConfig.depth_bins`` > 0): cross-entropy of the
    # keyframe's per-pixel depth distribution against its LIDAR_TOP points projected into the cameras.
    depth_weight: float = 1.0
    # Leash on the opacity/scale heads' sigmoid pre-activations of the last block: weight times
    # mean relu(|z| - margin)² (GaussianHeads.saturation_penalty); 0 = off (every model up to stage 5).
    saturation_weight: float = 0.0
    saturation_margin: float = 4.0
    # Learning-rate multiplier of the gates of gated refiner blocks (``ModelConfig.gated_blocks``). Adam moves a
    # parameter by about lr per step whatever its gradient's size, so gates that start at 0 would take ~1/lr
    # steps to open; they get lr x this (and no weight decay, which would pull them back to the identity).
    # 25 measured: at 1 the third block grown from stage 5 had |γ_f| 0.002 after 200 steps (lr 4e-4); at 25 the
    # gates opened to 0.13 (features, mean) and 0.04-0.45 (anchors) over 1,400 steps (models/MODEL_CARD.md).
    gate_lr_scale: float = 25.0

    def __post_init__(self) -> None:
        if self.class_weights and (len(self.class_weights) != 18 or min(self.class_weights) <= 0):
            raise ValueError(f"TrainConfig.class_weights must be 18 positive values (or empty), "
                             f"got {self.class_weights}")
        for name in ("ce_weight", "lovasz_weight", "plan_weight", "deep_supervision_weight", "depth_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not self.saturation_weight >= 0 or not self.saturation_margin > 0:
            raise ValueError(f"TrainConfig.saturation_weight must be >= 0 and saturation_margin > 0, got "
                             f"{self.saturation_weight} / {self.saturation_margin}")
        if not self.gate_lr_scale > 0:
            raise ValueError(f"TrainConfig.gate_lr_scale must be > 0, got {self.gate_lr_scale}")
        if self.lovasz_max_voxels < 0:
            raise ValueError(f"TrainConfig.lovasz_max_voxels must be >= 0 (0 = all), got {self.lovasz_max_voxels}")



# --- presets ---------------------------------------------------------------------------------------
PAPER = ModelConfig()
"""The paper's setting: Q 25,600, D 256, M 1,280, 3 blocks, ResNet-50, 256x704, 6 cameras, 5 frames."""

SMALL = ModelConfig(
    num_gaussians=2_048,
    embed_dim=64,
    num_latents=64,
    num_blocks=2,
    num_heads=4,
    backbone_depth=18,
    image_size=(128, 224),
    fpn_channels=64,
    fpn_strides=(8, 16),
    num_points=2,
    mixing_groups=4,
    mixing_out_points=8,
    ffn_dim=128,
    ego_hidden_dim=64,
    sampler_checkpointing=False,
)
"""CPU-trainable setting; the whole per-frame step fits the 400 ms target on a 2-core CPU."""

GAUSSIANS_6400 = replace(PAPER, num_gaussians=6_400)
GAUSSIANS_12800 = replace(PAPER, num_gaussians=12_800)
UNIFIED_VELOCITY = replace(PAPER, velocity_mode="unified")
FULL_4D = replace(PAPER, covariance="full4d")
PAPER_LIDAR = replace(PAPER, anchor_init="lidar")
"""The paper's LiDAR-initialised row (Table 1): anchors from the keyframe's LIDAR_TOP points, μ_t = 0."""
SMALL_LIDAR = replace(SMALL, anchor_init="lidar")
"""SMALL with LiDAR-initialised anchors."""
SMALL_DEPTH = replace(SMALL, depth_bins=60)
"""SMALL with depth-aware sampling: a per-pixel depth distribution (1 m bins, 1-61 m; trained on the keyframe's
LiDAR, camera-only at inference) weights every image sample by how likely its point lies on the seen surface."""
SMALL_DEPTH_ANCHORS = replace(SMALL_DEPTH, anchor_init="depth", anchor_init_limit=1_024)
"""SMALL_DEPTH with half of its anchors started at the surfaces its own depth head sees in the keyframe
(GaussianFormer-2's depth-based initialisation, μ_t = 0), the other half learned (spread over the time span, as
the forecast needs: the LiDAR-initialised run, all anchors at μ_t = 0, perceived better and forecast worse).
Camera-only: no LiDAR at inference."""

PRESETS: dict[str, ModelConfig] = {
    "PAPER": PAPER, "SMALL": SMALL, "GAUSSIANS_6400": GAUSSIANS_6400, "GAUSSIANS_12800": GAUSSIANS_12800,
    "UNIFIED_VELOCITY": UNIFIED_VELOCITY, "FULL_4D": FULL_4D, "PAPER_LIDAR": PAPER_LIDAR,
    "SMALL_LIDAR": SMALL_LIDAR, "SMALL_DEPTH": SMALL_DEPTH, "SMALL_DEPTH_ANCHORS": SMALL_DEPTH_ANCHORS,
}
"""Named presets, for command-line tools that pick one by name (``--preset SMALL``)."""

__all__ += ["ModelConfig", "TrainConfig", "PAPER", "SMALL", "GAUSSIANS_6400", "GAUSSIANS_12800",
            "UNIFIED_VELOCITY", "FULL_4D", "PAPER_LIDAR", "SMALL_LIDAR", "SMALL_DEPTH",
            "SMALL_DEPTH_ANCHORS", "PRESETS"]
