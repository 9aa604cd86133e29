"""Real-data readiness: Occ3D in its own folder (--occ3d-root, gt_path honoured), a torchvision ResNet
state dict as the starting backbone (--backbone-weights), and the compact keyframe index."""

from __future__ import annotations

import json
import shutil
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from gem_core.data import DatasetConfig, ImageConfig, OccDataset
from gem_core.data.synth import DEFAULT_VERSION, SynthConfig, generate_dataset

CFG = DatasetConfig(image=ImageConfig((32, 64)), num_history=2, num_future=2, cameras=("CAM_FRONT", "CAM_BACK"))


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    root = tmp_path_factory.mktemp("layout") / "synth"
    generate_dataset(root, 1, seed=11, config=SynthConfig(duration=5.0, image_size=(32, 56), camera_hz=4.0,
                                                          lidar_azimuths=90), progress=False)
    return root


def split_layout(synth: Path, dst: Path, rename: bool = False) -> tuple[Path, Path]:
    """nuScenes root without Occ3D + an Occ3D folder (gts/, annotations.json) beside it, as they ship.

    With ``rename`` the label files live under another name and ``annotations.json``'s gt_path says where.
    """
    nus, occ = dst / "nuscenes", dst / "Occ3D-nuScenes"
    shutil.copytree(synth, nus, ignore=shutil.ignore_patterns("gts", "annotations.json"))
    ann = json.loads((synth / "annotations.json").read_text())
    for scene, frames in ann["scene_infos"].items():
        for token, frame in frames.items():
            src = synth / frame["gt_path"]
            rel = Path("gts") / scene / (f"frame-{token[:8]}" if rename else token) / "labels.npz"
            (occ / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src, occ / rel)
            frame["gt_path"] = f"./{rel}" if rename else str(rel)
    (occ / "annotations.json").write_text(json.dumps(ann))
    return nus, occ


def test_occ3d_root_split_layout_reads_the_same_samples(synth, tmp_path):
    ref = OccDataset(synth, DEFAULT_VERSION, split="train", config=CFG)
    nus, occ = split_layout(synth, tmp_path / "a", rename=True)
    with pytest.raises(ValueError, match="occ3d-root"):
        OccDataset(nus, DEFAULT_VERSION, split="train", config=CFG)  # no annotations.json in the nuScenes root
    ds = OccDataset(nus, DEFAULT_VERSION, split="train", config=CFG, occ3d_root=occ)
    assert len(ds) == len(ref) > 0 and ds.sample_tokens == ref.sample_tokens
    assert "frame-" in str(ds.label_file(0))  # the gt_path of annotations.json, not gts/<scene>/<token>
    a, b = ref[len(ref) - 1], ds[len(ds) - 1]
    for name in ("future_labels", "future_mask", "current_labels", "images", "cam_to_ego", "future_waypoints"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(FileNotFoundError, match="nowhere"):
        OccDataset(nus, DEFAULT_VERSION, split="train", config=CFG, occ3d_root=tmp_path / "nowhere")


def test_cli_tools_take_occ3d_root(synth, tmp_path):
    from gem_core.evaluate import main as eval_main

    nus, occ = split_layout(synth, tmp_path / "b")
    out = tmp_path / "copy.json"
    assert eval_main(["--data", str(nus), "--occ3d-root", str(occ), "--version", DEFAULT_VERSION, "--split", "all",
                      "--baseline", "copy-last", "--preset", "SMALL", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["samples"] > 0
    from gem_core.train import build_parser

    args = build_parser().parse_args(["--data", str(nus), "--occ3d-root", str(occ)])
    assert args.occ3d_root == str(occ)


def test_compact_index_holds_no_tables(synth):
    from gem_core.data import NuScenesTables

    full, keys = NuScenesTables(synth, DEFAULT_VERSION), NuScenesTables(synth, DEFAULT_VERSION, keyframes_only=True,
                                                                        annotations=False)
    assert len(keys.tables["sample_data"]) == sum(sd["is_key_frame"] for sd in full.tables["sample_data"])
    assert len(keys.tables["sample_data"]) < len(full.tables["sample_data"])  # sweeps dropped while parsing
    assert {p["token"] for p in keys.tables["ego_pose"]} == {sd["ego_pose_token"] for sd in keys.tables["sample_data"]}
    assert "sample_annotation" not in keys.tables and "sample_annotation" in full.tables
    ds = OccDataset(synth, DEFAULT_VERSION, split="all", config=replace_cfg(load_boxes=True))
    assert not hasattr(ds, "tables")
    ix = ds.index
    for name in ix.__dataclass_fields__:
        value = getattr(ix, name)
        assert value is None or (isinstance(value, np.ndarray) and value.dtype != object), name
    s = ds[0]
    assert s.future_boxes is not None and s.future_boxes.shape[1] == 6
    assert set(s.future_boxes[:, 0].long().tolist()) <= set(range(CFG.num_future))


def replace_cfg(**kw):
    from dataclasses import replace

    return replace(CFG, **kw)


def torchvision_resnet18_state() -> OrderedDict:
    """A state dict with torchvision's ``resnet18()`` keys and shapes, enumerated from its architecture
    (BasicBlock x [2, 2, 2, 2], widths 64-512, downsample on the first block of layers 2-4, fc 512 -> 1000)."""
    g = torch.Generator().manual_seed(0)
    state: OrderedDict = OrderedDict()

    def conv(name, cout, cin, k):
        state[f"{name}.weight"] = torch.randn(cout, cin, k, k, generator=g) * 0.05

    def bn(name, c):
        state[f"{name}.weight"] = torch.rand(c, generator=g) + 0.5
        state[f"{name}.bias"] = torch.randn(c, generator=g) * 0.1
        state[f"{name}.running_mean"] = torch.randn(c, generator=g) * 0.1
        state[f"{name}.running_var"] = torch.rand(c, generator=g) + 0.5
        state[f"{name}.num_batches_tracked"] = torch.tensor(0)

    conv("conv1", 64, 3, 7)
    bn("bn1", 64)
    cin = 64
    for layer, width in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"layer{layer}.{block}"
            conv(f"{p}.conv1", width, cin, 3)
            bn(f"{p}.bn1", width)
            conv(f"{p}.conv2", width, width, 3)
            bn(f"{p}.bn2", width)
            if block == 0 and layer > 1:
                conv(f"{p}.downsample.0", width, cin, 1)
                bn(f"{p}.downsample.1", width)
            cin = width
    state["fc.weight"] = torch.randn(1000, 512, generator=g) * 0.01
    state["fc.bias"] = torch.zeros(1000)
    return state


def test_backbone_weights_and_occ3d_root_in_training(synth, tmp_path, capsys):
    from gem_core.checkpoint import load_checkpoint
    from gem_core.train import main

    state = torchvision_resnet18_state()
    weights = tmp_path / "resnet18-torchvision.pth"
    torch.save(state, weights)
    nus, occ = split_layout(synth, tmp_path / "layout")  # and gem-train reads Occ3D from its own folder
    common = ["--data", str(nus), "--occ3d-root", str(occ), "--version", DEFAULT_VERSION, "--split", "all",
              "--preset", "SMALL",
              "--num-gaussians", "256", "--num-cameras", "1", "--num-history", "2", "--image-size", "32", "64",
              "--grid-voxel", "1.6", "--max-steps", "1", "--lr", "0", "--samples", "1", "--no-progress",
              "--device", "cpu"]
    assert main(common + ["--out", str(tmp_path / "run"), "--backbone-weights", str(weights)]) == 0
    assert "image backbone ResNet-18 from" in capsys.readouterr().err
    model_state = load_checkpoint(tmp_path / "run" / "last.pt").model_state
    for key in ("conv1.weight", "layer3.0.downsample.0.weight", "layer4.1.conv2.weight"):
        torch.testing.assert_close(model_state[f"encoder.resnet.{key}"], state[key])  # lr 0: unchanged
    # A ResNet-50 file (or a truncated one) is refused with one line naming the file and the keys.
    bad = OrderedDict(state)
    bad["layer1.0.conv3.weight"] = torch.zeros(256, 64, 1, 1)
    del bad["fc.bias"]
    torch.save(bad, tmp_path / "wrong.pth")
    assert main(common + ["--out", str(tmp_path / "r2"), "--backbone-weights", str(tmp_path / "wrong.pth")]) == 2
    err = capsys.readouterr().err
    assert "wrong.pth" in err and "fc.bias" in err and "layer1.0.conv3.weight" in err and "ResNet-18" in err
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    assert main(common + ["--out", str(tmp_path / "r3"), "--backbone-weights", str(tmp_path / "junk.pth")]) == 2
    assert "junk.pth" in capsys.readouterr().err
    assert main(common + ["--out", str(tmp_path / "r4"), "--backbone-weights", str(tmp_path / "none.pth")]) == 2
    assert "none.pth" in capsys.readouterr().err
