"""gem-nuscenes-to-bag and gem-bag-infer with Occ3D in its own folder (--occ3d-root), as Occ3D ships."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from bags.convert_nuscenes import main as convert_main
from bags.infer import main as infer_main
from gem_ros.topics import OCC3D_GT_TOPIC
from bags.typestore import bag_typestore
from test_bags_fixture import VERSION, write_nuscenes_fixture


@pytest.fixture(scope="module")
def split_roots(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A nuScenes root without gts/ and an Occ3D folder (gts/ under other names, annotations.json's gt_path)."""
    nus = write_nuscenes_fixture(tmp_path_factory.mktemp("ns"), duration_s=3.0, with_lidar=True, with_occ3d=True)
    occ = tmp_path_factory.mktemp("occ3d")
    samples = json.loads((nus / VERSION / "sample.json").read_text())
    scenes = {s["token"]: s["name"] for s in json.loads((nus / VERSION / "scene.json").read_text())}
    infos: dict[str, dict] = {}
    for s in samples:
        scene = scenes[s["scene_token"]]
        rel = f"gts/{scene}/kf-{s['timestamp']}/labels.npz"
        (occ / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.move(nus / "gts" / scene / s["token"] / "labels.npz", occ / rel)
        infos.setdefault(scene, {})[s["token"]] = {"timestamp": s["timestamp"], "gt_path": rel,
                                                   "prev": s["prev"], "next": s["next"]}
    shutil.rmtree(nus / "gts")
    (occ / "annotations.json").write_text(json.dumps({"train_split": [], "val_split": list(infos),
                                                      "scene_infos": infos}))
    return nus, occ


def gt_count(bag: Path) -> int:
    with AnyReader([bag], default_typestore=bag_typestore()) as reader:
        return sum(c.msgcount for c in reader.connections if c.topic == OCC3D_GT_TOPIC)


def test_converter_and_bag_infer_read_a_separate_occ3d_folder(split_roots, tmp_path, capsys):
    nus, occ = split_roots
    plain, with_gt = tmp_path / "plain", tmp_path / "gt"
    assert convert_main([str(nus), "--version", VERSION, "--out", str(plain), "--quiet"]) == 0
    assert convert_main([str(nus), "--version", VERSION, "--out", str(with_gt), "--quiet",
                         "--occ3d-root", str(occ)]) == 0
    keyframes = len(json.loads((nus / VERSION / "sample.json").read_text()))
    assert gt_count(plain / "scene-0001") == 0 and gt_count(with_gt / "scene-0001") == keyframes
    capsys.readouterr()
    # gem-bag-infer scores a bag without GT against the Occ3D folder.
    rc = infer_main([str(plain / "scene-0001"), "--out", str(tmp_path / "inf"), "--preset", "SMALL",
                     "--horizons", "0.5", "--max-inferences", "1", "--quiet", "--occ3d-root", str(occ)])
    out = capsys.readouterr().out
    assert rc == 0 and "Occupancy forecasting" in out
    assert convert_main([str(nus), "--version", VERSION, "--out", str(tmp_path / "x"), "--quiet",
                         "--occ3d-root", str(tmp_path / "missing")]) == 1
    assert "missing" in capsys.readouterr().err
