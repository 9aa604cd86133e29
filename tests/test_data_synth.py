"""gem-synth: the generated dataset reads back, its ground truth is consistent and deterministic."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from gem_core.classes import CLASS_INDEX, FREE
from gem_core.config import OCC3D_GRID
from gem_core.data import DatasetConfig, ImageConfig, OccDataset, load_labels
from gem_core.data.synth import SynthConfig, SynthScene, generate_dataset, scene_seed
from gem_core.data.synth.writer import COMPLETE_MARKER
from gem_core.synth_cli import main as synth_main

TINY = SynthConfig(duration=6.0, image_size=(36, 64), camera_hz=4.0, lidar_azimuths=180)
VERSION = "v1.0-synth"


def voxel_of(p):
    """Voxel index (i, j, k) of an ego-frame point [3] or None outside the grid."""
    lo = np.asarray(OCC3D_GRID.origin)
    idx = np.floor((np.asarray(p) - lo) / OCC3D_GRID.voxel_size).astype(int)
    return tuple(idx) if np.all(idx >= 0) and np.all(idx < OCC3D_GRID.shape) else None


def to_ego(scene, t, p_world):
    return (np.linalg.inv(scene.ego_pose(t)) @ np.append(p_world, 1.0))[:3]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "ds"
    rc = synth_main(["--scenes", "1", "--out", str(root), "--seed", "5", "--duration", "6", "--image-size", "36", "64",
                     "--camera-hz", "4", "--workers", "1", "--no-progress", "--lidar-azimuths", "180"])
    assert rc == 0
    return root


def test_layout_and_reader(dataset_root):
    assert (dataset_root / COMPLETE_MARKER).is_file()
    ann = json.loads((dataset_root / "annotations.json").read_text())
    assert ann["train_split"] == ["synth-0000"] and ann["val_split"] == []
    sd = json.loads((dataset_root / VERSION / "sample_data.json").read_text())
    cams = [r for r in sd if r["filename"].endswith(".jpg")]
    assert len(cams) == 6 * 25 and sum(r["is_key_frame"] for r in cams) == 6 * 13
    assert all(r["width"] == 64 and r["height"] == 36 for r in cams)
    ds = OccDataset(dataset_root, VERSION, split="train", config=DatasetConfig(image=ImageConfig((32, 64))))
    assert len(ds) == 13 - 4 - 6
    s = ds[0]
    assert s.images.shape == (5, 6, 3, 32, 64) and s.future_labels.shape == (6, 200, 200, 16)
    torch.testing.assert_close(s.frame_times, torch.tensor([-2.0, -1.5, -1.0, -0.5, 0.0]))
    torch.testing.assert_close(s.future_times, torch.arange(1, 7, dtype=torch.float32) * 0.5)
    assert s.images.std() > 0.05  # real visual content, not blank frames
    assert s.lidar_points is not None and s.lidar_points.shape[0] > 500
    # Lidar ground returns lie on the ground plane z = 0 in the ego frame.
    near = s.lidar_points[s.lidar_points[:, :2].norm(dim=1) < 8]
    assert near.numel() and near[:, 2].abs().min() < 0.05
    assert (s.current_labels != FREE).any() and s.current_mask.any() and not s.current_mask.all()


def test_written_labels_equal_ground_truth_api(dataset_root):
    scene = SynthScene(scene_seed(5, 0), TINY, "synth-0000")
    ds = OccDataset(dataset_root, VERSION, split="all", config=DatasetConfig(image=ImageConfig((32, 64)), num_history=1,
                                                                             num_future=0, load_lidar=False))
    token = ds.sample_tokens[3]  # keyframe 3, t = 1.5 s
    written = load_labels(dataset_root / "gts" / "synth-0000" / token / "labels.npz")
    gt = scene.ground_truth(1.5)
    np.testing.assert_array_equal(written.semantics, gt.semantics)
    np.testing.assert_array_equal(written.mask_camera, gt.mask_camera)
    np.testing.assert_array_equal(written.mask_lidar, gt.mask_lidar)
    np.testing.assert_array_equal(gt.semantics, scene.semantics_at(1.5))
    # Camera-visible voxels include the ground in front of the ego but not the layer under it.
    i, j, _ = voxel_of([8.0, -0.0, 0.0])
    assert gt.mask_camera[i, j, 2] and not gt.mask_camera[i, j, 0]


def test_static_point_lands_on_same_class_after_ego_motion(dataset_root):
    ds = OccDataset(dataset_root, VERSION, split="all", config=DatasetConfig(image=ImageConfig((32, 64))))
    s = ds[0]
    cur = s.current_labels.numpy()
    fut = s.future_labels[5].numpy()
    x, y, yaw = s.future_waypoints[5].double().numpy()
    future_from_current = np.linalg.inv(np.array([[np.cos(yaw), -np.sin(yaw), 0, x], [np.sin(yaw), np.cos(yaw), 0, y],
                                                  [0, 0, 1, 0], [0, 0, 0, 1]]))
    static = [CLASS_INDEX[c] for c in ("manmade", "vegetation", "sidewalk", "driveable_surface", "terrain")]
    checked = 0
    rng = np.random.default_rng(0)
    # Voxels whose 8 horizontal neighbours share their class: for a convex primitive the whole voxel is then
    # inside it (the voxel-centre convention labels a voxel by its centre only).
    same = np.isin(cur, static)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            same[1:-1, 1:-1] &= cur[1 + di:cur.shape[0] - 1 + di, 1 + dj:cur.shape[1] - 1 + dj] == cur[1:-1, 1:-1]
    same[[0, -1]] = False
    same[:, [0, -1]] = False
    idx = np.argwhere(same)
    for i, j, k in idx[rng.permutation(len(idx))[:1000]]:
        # A random point well inside the current voxel (z at the centre: props and ground are vertical).
        u = np.append(rng.uniform(0.2, 0.8, 2), 0.5)
        point = np.asarray(OCC3D_GRID.origin) + (np.array([i, j, k]) + u) * OCC3D_GRID.voxel_size
        p = (future_from_current @ np.append(point, 1))[:3]
        v = voxel_of(p)
        # Voxel boundaries resample: compare only points well inside a voxel of the future grid too.
        frac = (p - np.asarray(OCC3D_GRID.origin)) / OCC3D_GRID.voxel_size % 1
        if v is None or np.any(np.abs(frac[:2] - 0.5) > 0.3):
            continue
        checked += 1
        assert fut[v] == cur[i, j, k] or fut[v] in [CLASS_INDEX[c] for c in ("car", "truck", "bus", "bicycle",
                                                                               "pedestrian")]
    assert checked > 20


def test_moving_agent_ground_truth_follows_kinematics():
    scene = SynthScene(scene_seed(5, 0), TINY, "synth-0000")
    found = 0
    for a, agent in enumerate(scene.agents):
        if agent.speed < 1.0:
            continue
        ok = True
        poses = []
        for t in (1.0, 2.0):
            x, y, _ = scene.agent_pose(a, t)
            p = to_ego(scene, t, [x, y, 0.5])
            v = voxel_of(p)
            if v is None or np.hypot(*p[:2]) > 30:
                ok = False
                break
            if scene.semantics_at(t)[v] != agent.label:
                ok = False
                break
            poses.append((x, y))
        if ok:
            found += 1
            moved = np.hypot(poses[1][0] - poses[0][0], poses[1][1] - poses[0][1])
            assert moved == pytest.approx(agent.speed, rel=0.05)  # 1 s apart along a (nearly) straight lane
            vel = scene.agent_velocity(a, 1.0)
            assert np.linalg.norm(vel) == pytest.approx(agent.speed, rel=0.05)
    assert found >= 1


def test_same_seed_gives_identical_labels(tmp_path, dataset_root):
    out = generate_dataset(tmp_path / "again", 1, seed=5, config=TINY, workers=1, progress=False)
    a = sorted((dataset_root / "gts").rglob("labels.npz"))
    b = sorted((out / "gts").rglob("labels.npz"))
    assert len(a) == len(b) == 13
    for pa, pb in zip(a, b):
        assert pa.relative_to(dataset_root) == pb.relative_to(out)
        assert pa.read_bytes() == pb.read_bytes()
    for table in ("sample.json", "sample_data.json", "ego_pose.json"):
        assert (dataset_root / VERSION / table).read_bytes() == (out / VERSION / table).read_bytes()
    other = SynthScene(scene_seed(6, 0), TINY).semantics_at(0.0)
    assert not np.array_equal(other, load_labels(a[0]).semantics)


def test_keyframes_do_not_depend_on_the_camera_rate(tmp_path, dataset_root):
    """A keyframe-rate-only dataset (camera_hz = keyframe_hz, no sweeps) holds the same keyframe images, LiDAR and
    labels as the 4 Hz one: what the held-out scoring scenes rely on to skip rendering sweeps."""
    keyframes_only = replace(TINY, camera_hz=TINY.keyframe_hz)
    out = generate_dataset(tmp_path / "keyframes", 1, seed=5, config=keyframes_only, workers=1, progress=False)
    assert not [p for p in (out / "sweeps").rglob("*") if p.is_file()]
    for folder in ("samples", "gts"):
        a = sorted(p for p in (dataset_root / folder).rglob("*") if p.is_file())
        b = sorted(p for p in (out / folder).rglob("*") if p.is_file())
        assert [p.relative_to(dataset_root) for p in a] == [p.relative_to(out) for p in b] and a
        for pa, pb in zip(a, b):
            assert pa.read_bytes() == pb.read_bytes(), pa.relative_to(dataset_root)


def test_existing_output_is_not_clobbered(tmp_path):
    out = tmp_path / "x"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=str(out)):
        generate_dataset(out, 1, config=TINY, progress=False)
    assert (out / "keep.txt").read_text() == "mine"
    assert not list(tmp_path.glob("x.partial-*"))
    assert synth_main(["--scenes", "1", "--out", str(out), "--no-progress"]) == 2


def test_scene_kinematics_are_plausible():
    for seed in range(4):
        scene = SynthScene(seed, SynthConfig(duration=20.0))
        t = np.arange(0.0, 20.0, 0.5)
        v = scene.ego.speed(t)
        assert v.min() >= 0 and v.max() <= 16
        for agent in scene.agents:
            if agent.label == CLASS_INDEX["pedestrian"]:
                assert 1.0 <= agent.speed <= 1.8 and 10 < abs(agent.offset) < 12.5  # sidewalk
            elif agent.label in (CLASS_INDEX["car"], CLASS_INDEX["truck"], CLASS_INDEX["bus"]):
                assert 5.0 <= agent.speed <= 15.0
