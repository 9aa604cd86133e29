"""The presets, diffed against a literal table so that any silent change shows."""

from __future__ import annotations

from dataclasses import fields, replace

import pytest

from gem_core.config import (FULL_4D, GAUSSIANS_6400, GAUSSIANS_12800, OCC3D_GRID, PAPER, PAPER_LIDAR, PRESETS, SMALL,
                             SMALL_DEPTH, SMALL_DEPTH_ANCHORS, SMALL_LIDAR,
                             UNIFIED_VELOCITY, GridConfig, ModelConfig, TrainConfig)

PAPER_TABLE = {
    "num_gaussians": 25_600, "embed_dim": 256, "num_latents": 1_280, "num_blocks": 3, "num_heads": 8,
    "backbone_depth": 50, "image_size": (256, 704), "num_cameras": 6, "num_history": 5, "frame_dt": 0.5,
    "horizon": 3.0, "num_waypoints": 6, "velocity_mode": "decoupled", "covariance": "structured",
    "anchor_init": "random", "anchor_init_limit": 0, "grid": GridConfig(), "fpn_channels": 256, "fpn_strides": (8, 16, 32),
    "backbone_frozen_bn": False, "num_points": 4, "offset_scale": 2.0, "offset_time_scale": 0.5,
    "mixing_groups": 8, "mixing_out_points": 16, "ffn_dim": 512, "rectify_scale": 1.0,
    "gated_blocks": 0, "time_span": (-2.0, 3.0), "sampler_checkpointing": True, "scale_range": (0.05, 2.0), "sigma_t_min": 0.05, "max_dynamic_speed": 30.0,
    "ego_hidden_dim": 256,
    "depth_bins": 0, "depth_range": (1.0, 61.0),  # no depth head: the paper's sampler
}

# Each other preset as its differences from PAPER.
DIFFERENCES = {
    "SMALL": {
        "num_gaussians": 2_048, "embed_dim": 64, "num_latents": 64, "num_blocks": 2, "num_heads": 4,
        "backbone_depth": 18, "image_size": (128, 224), "fpn_channels": 64, "fpn_strides": (8, 16),
        "num_points": 2, "mixing_groups": 4, "mixing_out_points": 8, "ffn_dim": 128, "ego_hidden_dim": 64,
        "sampler_checkpointing": False,
    },
    "GAUSSIANS_6400": {"num_gaussians": 6_400},
    "GAUSSIANS_12800": {"num_gaussians": 12_800},
    "UNIFIED_VELOCITY": {"velocity_mode": "unified"},
    "FULL_4D": {"covariance": "full4d"},
}
DIFFERENCES["SMALL_DEPTH"] = {**DIFFERENCES["SMALL"], "depth_bins": 60}
DIFFERENCES["SMALL_DEPTH_ANCHORS"] = {**DIFFERENCES["SMALL_DEPTH"], "anchor_init": "depth", "anchor_init_limit": 1_024}

TRAIN_TABLE = {
    "lr": 2e-4, "weight_decay": 0.01, "epochs": 20, "batch_size": 1, "warmup_iters": 500, "grad_clip": 35.0,
    "ce_weight": 6.0, "lovasz_weight": 1.0, "plan_weight": 1.0, "use_camera_mask": True, "seed": 0,
    "class_weights": (),  # unweighted CE, as the paper
    "supervise_present": True,  # the paper supervises every training timestamp, t = 0 included
    "deep_supervision": False, "deep_supervision_weight": 1.0,
    "lovasz_max_voxels": 0,  # Lovász on every supervised voxel (gem-train --lovasz-max-voxels subsamples)
    "depth_weight": 1.0,  # only for models with a depth head
    "saturation_weight": 0.0, "saturation_margin": 4.0,  # the head leash is off unless asked for (not in the paper)
    "gate_lr_scale": 25.0,  # gated blocks' gates (no preset has any) open at 25x the base rate
}


def _as_table(cfg: object) -> dict:
    return {f.name: getattr(cfg, f.name) for f in fields(cfg)}


def test_paper_matches_the_table() -> None:
    assert _as_table(PAPER) == PAPER_TABLE
    assert PAPER == ModelConfig()


@pytest.mark.parametrize("name", sorted(DIFFERENCES))
def test_preset_differs_from_paper_exactly_as_listed(name: str) -> None:
    preset = PRESETS[name]
    table = _as_table(preset)
    diff = {k: v for k, v in table.items() if v != PAPER_TABLE[k]}
    assert diff == DIFFERENCES[name]


def test_presets_registry_is_complete() -> None:
    assert PRESETS == {"PAPER": PAPER, "SMALL": SMALL, "GAUSSIANS_6400": GAUSSIANS_6400,
                       "GAUSSIANS_12800": GAUSSIANS_12800, "UNIFIED_VELOCITY": UNIFIED_VELOCITY,
                       "FULL_4D": FULL_4D, "PAPER_LIDAR": PAPER_LIDAR, "SMALL_LIDAR": SMALL_LIDAR,
                       "SMALL_DEPTH": SMALL_DEPTH, "SMALL_DEPTH_ANCHORS": SMALL_DEPTH_ANCHORS}


def test_train_config_defaults() -> None:
    assert _as_table(TrainConfig()) == TRAIN_TABLE


def test_grid_is_occ3d() -> None:
    assert OCC3D_GRID.shape == (200, 200, 16) and OCC3D_GRID.origin == (-40.0, -40.0, -1.0)


@pytest.mark.parametrize("change,field", [
    ({"velocity_mode": "split"}, "velocity_mode"), ({"covariance": "diag"}, "covariance"),
    ({"anchor_init": "grid"}, "anchor_init"), ({"backbone_depth": 101}, "backbone_depth"),
    ({"embed_dim": 100}, "num_heads"), ({"fpn_strides": (4,)}, "fpn_strides"),
    ({"scale_range": (2.0, 1.0)}, "scale_range"), ({"num_points": 0}, "num_points"),
    ({"mixing_groups": 3}, "mixing_groups"), ({"sigma_t_min": 0.0}, "sigma_t_min"),
    ({"image_size": (16, 704)}, "image_size"), ({"time_span": (1.0, -1.0)}, "time_span"),
    ({"depth_bins": -1}, "depth_bins"), ({"depth_bins": 8, "fpn_strides": (16, 32)}, "depth_bins"),
    ({"depth_range": (5.0, 1.0)}, "depth_range"),
])
def test_bad_values_are_refused_with_the_field_name(change: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        replace(PAPER, **change)
