"""Training: warm-up/cosine schedule, checkpoints (safe loading, preset mismatch), and the overfit Done-when.

The overfit test trains SMALL's network with CPU-sized inputs (one camera, two history frames, 32 x 64
images, 2,048 Gaussians) on two samples of a tiny ``gem-synth`` dataset generated once per session,
supervised on a 1.6 m grid (``--grid-voxel 1.6``: 50 x 50 x 4 voxels, labels coarsened with
``coarsen_labels``) to stay fast on a 2-core CPU; it asserts that the loss falls at least 10x and that
mIoU on those samples reaches 0.8.
"""

from __future__ import annotations

import os
from dataclasses import replace

import pytest
import torch

from gem_core.checkpoint import (config_differences, load_checkpoint, load_model, model_config_from_dict,
                                 model_config_to_dict, save_checkpoint)
from gem_core.config import PAPER, SMALL, TrainConfig
from gem_core.train import coarse_grid, coarsening_factor, configs_from_args, build_parser, warmup_cosine

TINY = replace(SMALL, num_gaussians=512, num_cameras=2, image_size=(64, 96), grid=coarse_grid(SMALL.grid, 1.6))


def test_warmup_cosine_schedule():
    assert warmup_cosine(0, 10, 100) == pytest.approx(0.1)
    assert warmup_cosine(9, 10, 100) == pytest.approx(1.0)
    assert warmup_cosine(10, 10, 100) == pytest.approx(1.0)
    assert warmup_cosine(55, 10, 100) == pytest.approx(0.5)
    assert warmup_cosine(100, 10, 100) == pytest.approx(0.0, abs=1e-12)
    assert warmup_cosine(0, 0, 4) == pytest.approx(1.0)


def test_coarsening_factor():
    assert coarsening_factor(SMALL.grid, TINY.grid) == 4
    assert coarsening_factor(SMALL.grid, SMALL.grid) == 1
    with pytest.raises(ValueError, match="not an integer coarsening"):
        coarsening_factor(SMALL.grid, replace(SMALL.grid, x_range=(-20.0, 20.0)))  # another extent
    assert coarsening_factor(SMALL.grid, coarse_grid(SMALL.grid, 0.8)) == 2


def test_cli_overrides_become_configs():
    args = build_parser().parse_args(["--data", "x", "--preset", "SMALL", "--num-gaussians", "64", "--image-size",
                                      "64", "96", "--grid-voxel", "1.6", "--lr", "1e-3", "--seed", "3"])
    model_cfg, train_cfg = configs_from_args(args)
    assert model_cfg.num_gaussians == 64 and model_cfg.image_size == (64, 96) and model_cfg.grid.voxel_size == 1.6
    assert model_cfg.embed_dim == SMALL.embed_dim
    assert train_cfg.lr == 1e-3 and train_cfg.seed == 3 and train_cfg.weight_decay == 0.01
    assert train_cfg.ce_weight == 6.0 and train_cfg.use_camera_mask


def test_model_config_dict_round_trip():
    for cfg in (PAPER, SMALL, TINY):
        d = model_config_to_dict(cfg)
        assert isinstance(d["grid"], dict) and isinstance(d["image_size"], list)
        assert model_config_from_dict(d) == cfg
    assert any(line.startswith("num_gaussians") for line in config_differences(PAPER, SMALL))


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    from gem_core.model import GEM

    torch.manual_seed(0)
    model = GEM(TINY)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(__import__("gem_core.model", fromlist=["GEMInput"]).GEMInput.example(TINY)).waypoints.sum().backward()
    opt.step()
    path = save_checkpoint(tmp_path / "ck.pt", model, TINY, train_config=TrainConfig(lr=1e-3), optimizer=opt,
                           epoch=2, step=17, metrics={"loss": 1.5})
    ck = load_checkpoint(path)
    assert ck.epoch == 2 and ck.step == 17 and ck.metrics == {"loss": 1.5}
    assert ck.model_config == TINY and ck.train_config == TrainConfig(lr=1e-3)
    assert ck.optimizer_state is not None
    loaded, cfg = load_model(path, expected_cfg=TINY)
    assert cfg == TINY and not loaded.training
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        torch.testing.assert_close(a, b, msg=k)
    with pytest.raises(ValueError, match="num_gaussians"):
        load_model(path, expected_cfg=SMALL)
    # A state dict that does not fit its stated config (shape mismatch) is refused with a clear message.
    raw = torch.load(path, weights_only=True)
    raw["model_config"]["embed_dim"] = 32
    raw["model_config"]["ego_hidden_dim"] = 32
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="does not fit"):
        load_model(tmp_path / "bad.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


# --- end-to-end on a tiny gem-synth dataset --------------------------------------------------------------

# Tiny enough for a loaded 2-core CPU: one camera, two history frames, 32 x 64 images, 1.6 m grid.
OVERFIT = replace(SMALL, num_gaussians=2048, num_cameras=1, num_history=2, image_size=(32, 64),
                  grid=coarse_grid(SMALL.grid, 1.6))


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory):
    """One 6 s synthetic scene (13 keyframes, cameras at 2 Hz), generated once per session."""
    from gem_core.data.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("synth") / "data"
    generate_dataset(root, 1, seed=0, config=SynthConfig(duration=6.0, image_size=(64, 112), camera_hz=2.0),
                     workers=1, progress=False)
    return root


def _options(root, out, **kw):
    from gem_core.data.synth import DEFAULT_VERSION
    from gem_core.train import RunOptions

    base = dict(data=str(root), version=DEFAULT_VERSION, split="all", out=str(out), progress=False,
                checkpoint_every=0)
    base.update(kw)
    return RunOptions(**base)


def _overfit(root, out, cfg, steps, lr, samples):
    from gem_core.evaluate import evaluate_model
    from gem_core.train import build_dataset, train

    options = _options(root, out, max_steps=steps, samples=samples)
    dataset = build_dataset(options, cfg)
    result = train(cfg, TrainConfig(lr=lr, warmup_iters=10, seed=0), options, dataset=dataset)
    model, loaded_cfg = load_model(result.final_checkpoint, expected_cfg=cfg)
    report = evaluate_model(model, dataset, grid=loaded_cfg.grid, label_grid=SMALL.grid).to_dict()
    return result, report


def test_balanced_class_weights_and_cli(synth_root, tmp_path):
    """--class-weights balanced: inverse sqrt frequency of the visible training labels, free = 1, in [1, 20]."""
    from gem_core.classes import FREE
    from gem_core.train import balanced_class_weights, build_dataset, build_parser, configs_from_args

    options = _options(synth_root, tmp_path / "run", samples=4)
    dataset = build_dataset(options, OVERFIT)
    w = balanced_class_weights(dataset, options.label_grid, OVERFIT.grid, every=1)
    assert len(w) == 18 and w[FREE] == 1.0 and all(1.0 <= x <= 20.0 for x in w), w
    assert max(w) > 2.0, w  # some occupied class is rarer than free space
    args = build_parser().parse_args(["--data", "x", "--class-weights", ",".join(["2"] * 18)])
    assert configs_from_args(args)[1].class_weights == tuple([2.0] * 18)
    with pytest.raises(SystemExit):
        configs_from_args(build_parser().parse_args(["--data", "x", "--class-weights", "heavy"]))


def test_short_run_learns_deterministically(synth_root, tmp_path):
    """The fast tier's learning check: 30 seeded AdamW steps on two samples (512 Gaussians, OVERFIT's CPU-sized
    inputs) cut the loss and the CE by a wide margin, and a second run from the same seeds retraces the first.

    The bar is half of what this run reaches on an AVX-512 Xeon (loss and CE both fall ~4-6x; see the closing
    note of issue 15), so that AVX2-only CPUs, whose float rounding differs, pass with room to spare. The
    overfit to mIoU 0.8 is the slow tier's (``make test-slow``).
    """
    from gem_core.train import build_dataset, train

    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        cfg = replace(OVERFIT, num_gaussians=512)
        options = _options(synth_root, tmp_path / "a", max_steps=30, samples=2)
        dataset = build_dataset(options, cfg)
        tc = TrainConfig(lr=5e-3, warmup_iters=5, seed=0)
        first = train(cfg, tc, options, dataset=dataset)
        again = train(cfg, tc, _options(synth_root, tmp_path / "b", max_steps=3, samples=2), dataset=dataset)
    finally:
        torch.use_deterministic_algorithms(False)
    h = first.history
    loss0, loss1 = h[0]["total"], sum(r["total"] for r in h[-3:]) / 3
    ce0, ce1 = h[0]["ce"], sum(r["ce"] for r in h[-3:]) / 3
    print(f"short run: loss {loss0:.3f} -> {loss1:.3f} ({loss0 / loss1:.1f}x), CE {ce0:.3f} -> {ce1:.3f} "
          f"({ce0 / ce1:.1f}x) in {first.seconds:.1f} s")
    assert loss0 / loss1 >= 2.0, f"loss fell only {loss0 / loss1:.2f}x ({loss0:.3f} -> {loss1:.3f})"
    assert ce0 / ce1 >= 2.0, f"CE fell only {ce0 / ce1:.2f}x ({ce0:.3f} -> {ce1:.3f})"
    # Determinism on one machine: the same seeds give the same first steps (LR schedules differ in length,
    # so only step 0 -- the untrained loss -- and step 1 are comparable).
    assert again.history[0]["total"] == pytest.approx(h[0]["total"], rel=1e-5)


@pytest.mark.slow
def test_overfit_handful_of_samples_done_when(synth_root, tmp_path):
    """Issue Done-when: a SMALL-architecture GEM overfits two samples: the loss falls >= 10x and the mIoU on
    those samples reaches 0.8 (Avg of 1 s / 2 s / 3 s, the paper's summary; no step below 0.7).

    SMALL's network with CPU-sized inputs (OVERFIT: one camera, two history frames, 32 x 64 images, 1.6 m
    supervision grid) and 2,048 Gaussians; 400 AdamW steps at lr 5e-3 take ~170 s on the 2-core machine.
    (The time is reported, not asserted: speed targets live in bench/.)
    """
    result, report = _overfit(synth_root, tmp_path / "run", OVERFIT, steps=int(os.environ.get("GEM_OVERFIT_STEPS", "400")),
                              lr=5e-3, samples=2)
    h = result.history  # entry 0 = the untrained model's loss
    first, last = h[0]["total"], sum(r["total"] for r in h[-3:]) / 3
    ce_first, ce_last = h[0]["ce"], sum(r["ce"] for r in h[-3:]) / 3
    occ = report["occupancy"]
    miou, avg = occ["miou_per_step"], occ["miou"]["avg"]
    print(f"overfit: loss {first:.3f} -> {last:.3f} in {result.steps} steps, CE {ce_first:.3f} -> {ce_last:.3f}, "
          f"mIoU per step {[round(m, 3) for m in miou]} (Avg 1/2/3 s {avg:.3f}), IoU "
          f"{[round(i, 3) for i in occ['iou_per_step']]}, {result.seconds:.0f} s of training")
    assert first / last >= 10.0, f"loss fell only {first / last:.1f}x ({first:.3f} -> {last:.3f})"
    assert ce_first / ce_last >= 4.0, f"CE fell only {ce_first / ce_last:.1f}x ({ce_first:.3f} -> {ce_last:.3f})"
    assert avg >= 0.8, f"mIoU on the training samples: Avg {avg:.3f}, per step {miou}"
    assert min(miou) >= 0.7, f"mIoU on the training samples per step {miou}"
    assert min(occ["iou_per_step"]) >= 0.8, occ["iou_per_step"]
    assert (tmp_path / "run" / "final.pt").is_file() and (tmp_path / "run" / "history.json").is_file()


def test_resume_continues_where_it_stopped(synth_root, tmp_path):
    from gem_core.train import build_dataset, train

    cfg = replace(OVERFIT, num_gaussians=64)
    tc = TrainConfig(lr=1e-3, warmup_iters=1, seed=1)
    dataset = build_dataset(_options(synth_root, tmp_path, samples=2), cfg)
    straight = train(cfg, tc, _options(synth_root, tmp_path / "a", max_steps=4, samples=2), dataset=dataset)
    part = train(cfg, tc, _options(synth_root, tmp_path / "b", max_steps=4, stop_after=2, samples=2), dataset=dataset)
    assert part.steps == 2 and load_checkpoint(tmp_path / "b" / "last.pt").step == 2
    assert not (tmp_path / "b" / "final.pt").exists()
    resumed = train(cfg, tc, _options(synth_root, tmp_path / "b", max_steps=4, samples=2,
                                      resume=str(tmp_path / "b" / "last.pt")), dataset=dataset)
    assert resumed.steps == 4 and [r["step"] for r in resumed.history] == [3, 4]
    # the resumed steps see the same batches and weights as the uninterrupted run's steps 3 and 4
    assert [r["total"] for r in resumed.history] == pytest.approx([r["total"] for r in straight.history[2:]], rel=1e-4)
    a = load_checkpoint(tmp_path / "a" / "final.pt")
    b = load_checkpoint(tmp_path / "b" / "final.pt")
    assert b.step == 4
    for key in a.model_state:
        torch.testing.assert_close(a.model_state[key], b.model_state[key], msg=key)
    with pytest.raises(ValueError, match="num_gaussians"):
        train(replace(cfg, num_gaussians=32), tc, _options(synth_root, tmp_path / "c", max_steps=3, samples=2,
                                                           resume=str(tmp_path / "b" / "last.pt")), dataset=dataset)


def test_cli_with_gloo_process_group(synth_root, tmp_path, monkeypatch, capsys):
    """gem-train through DistributedDataParallel + DistributedSampler with gloo, world size 1; the encoder's
    precision "auto" resolves as the node's does (bfloat16 exactly where the CPU has AMX) and is reported."""
    import socket

    from gem_core.backbone import cpu_has_amx
    from gem_core.train import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for k, v in {"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": "0", "WORLD_SIZE": "1",
                 "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(k, v)
    from gem_core.data.synth import DEFAULT_VERSION

    out = tmp_path / "ddp"
    rc = main(["--data", str(synth_root), "--version", DEFAULT_VERSION, "--split", "all", "--preset", "SMALL",
               "--num-gaussians", "64", "--num-cameras", "1", "--num-history", "2", "--image-size", "32", "64",
               "--grid-voxel", "1.6", "--max-steps", "2", "--samples", "2", "--device", "cpu", "--ddp",
               "--out", str(out), "--no-progress", "--log-every", "1", "--encoder-precision", "auto"])
    assert rc == 0
    log = capsys.readouterr().err
    dtype = "bfloat16" if cpu_has_amx() else "float32"
    assert f"gem-train: image encoder in {dtype} (--encoder-precision auto)" in log, log
    for step in (1, 2):  # without a bar, --log-every prints a line of medians per N steps
        assert f"gem-train: step {step}/2 total=" in log and " s/step (medians of 1 steps)" in log, log
    ck = load_checkpoint(out / "final.pt")
    assert ck.step == 2 and ck.model_config.num_gaussians == 64 and not any(k.startswith("module.") for k in ck.model_state)


def test_the_saturation_leash_restores_the_gradient_of_a_saturated_head():
    """GaussianHeads.saturation_penalty: mean relu(|z| - margin)² over the opacity and scale pre-activations;
    where a sigmoid head is saturated (z = 10: sigmoid' = 4.5e-5) the leash's gradient pulls z back inside the margin."""
    from gem_core.heads import GaussianHeads

    heads = GaussianHeads(SMALL)
    with torch.no_grad():
        heads.opacity.weight.zero_()
        heads.scale.weight.zero_()
        heads.opacity.bias.fill_(-3.0)                          # inside the margin: free
        heads.scale.bias.copy_(torch.tensor([10.0, 0.0, -6.0]))  # 6 and 2 beyond it
    f = torch.zeros(1, 5, SMALL.embed_dim)
    penalty = heads.saturation_penalty(f, margin=4.0)
    assert penalty.item() == pytest.approx((36.0 + 4.0) / 4)     # mean over [opacity, 3 scales] of 5 Gaussians
    penalty.backward()
    torch.testing.assert_close(heads.scale.bias.grad, torch.tensor([3.0, 0.0, -1.0]))   # 5 Gaussians x 2·(|z|-m)·sign(z) / 20 entries
    assert float(heads.opacity.bias.grad.abs()) == 0.0
    # The data path alone barely moves the saturated scale: d scale / d z at z = 10 is (2 - 0.05)·sigmoid'(10).
    heads.zero_grad()
    heads(f).scales[..., 0].sum().backward()
    assert 0 < float(heads.scale.bias.grad[0]) < 5e-4 * 5
    assert heads.saturation_penalty(torch.zeros(1, 5, SMALL.embed_dim), margin=11.0).item() == 0.0


def test_the_saturation_leash_enters_the_training_loss(synth_root, tmp_path):
    """--saturation-weight W: the loss adds W x the leash of the last block's heads, and the history records it."""
    from gem_core.train import build_dataset, train

    args = build_parser().parse_args(["--data", "x", "--saturation-weight", "0.5", "--saturation-margin", "3"])
    tc = configs_from_args(args)[1]
    assert (tc.saturation_weight, tc.saturation_margin) == (0.5, 3.0)
    assert TrainConfig().saturation_weight == 0.0   # off unless asked for
    with pytest.raises(ValueError, match="saturation"):
        TrainConfig(saturation_weight=-1.0)
    cfg = replace(OVERFIT, num_gaussians=256)
    options = _options(synth_root, tmp_path / "leash", max_steps=2, samples=1)
    result = train(cfg, TrainConfig(lr=1e-3, warmup_iters=1, seed=0, saturation_weight=0.5, saturation_margin=0.5),
                   options, dataset=build_dataset(options, cfg))
    for r in result.history:
        assert r["saturation"] > 0   # the fresh scale head starts at z ≈ -1.5, beyond a 0.5 margin
        expected = 6.0 * r["ce"] + r["lovasz"] + r["plan"] + 0.5 * r["saturation"]
        assert r["total"] == pytest.approx(expected, rel=1e-4)


def test_loss_weights_from_the_command_line() -> None:
    """--ce-weight / --lovasz-weight set TrainConfig's weights (default the paper's 6 / 1); negatives are refused."""
    args = build_parser().parse_args(["--data", "x", "--ce-weight", "3", "--lovasz-weight", "2.5"])
    tc = configs_from_args(args)[1]
    assert (tc.ce_weight, tc.lovasz_weight, tc.plan_weight) == (3.0, 2.5, 1.0)
    default = configs_from_args(build_parser().parse_args(["--data", "x"]))[1]
    assert (default.ce_weight, default.lovasz_weight) == (6.0, 1.0)
    for name in ("ce_weight", "lovasz_weight", "plan_weight"):
        with pytest.raises(ValueError, match=name):
            TrainConfig(**{name: -1.0})
