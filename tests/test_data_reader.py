"""OccDataset / NuScenesTables on the hand-made fixture (tests/fixtures/tiny_nuscenes), field by field."""

import json
import math
import shutil
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch

from gem_core.data import (Batch, DatasetConfig, ImageConfig, NuScenesFormatError, NuScenesTables, OccDataset,
                           Occ3DFormatError, Sample, collate_samples)
from gem_core.data.images import resize_crop_for
from gem_core.data.splits import deterministic_split

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_nuscenes"
VERSION = "v1.0-mini"
CFG = DatasetConfig(image=ImageConfig((9, 16)), num_history=2, num_future=1)


def pose(x, y, yaw):
    out = np.eye(4)
    out[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    out[:2, 3] = (x, y)
    return out


def cam_to_ego_matrix(i):
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    out = np.eye(4)
    out[:3, :3] = pose(0, 0, math.radians(60 * i))[:3, :3] @ base
    out[:3, 3] = (1.0 + 0.1 * i, 0.0, 1.5)
    return out


@pytest.fixture()
def ds():
    return OccDataset(FIXTURE, VERSION, split="all", config=CFG)


def test_tables_rebuild_devkit_indexes():
    t = NuScenesTables(FIXTURE, VERSION)
    sample = t.get("sample", t.scenes[0]["first_sample_token"])
    assert set(sample["data"]) == {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                                   "CAM_BACK_RIGHT", "LIDAR_TOP"}
    sd = t.get("sample_data", sample["data"]["LIDAR_TOP"])
    assert sd["channel"] == "LIDAR_TOP" and sd["sensor_modality"] == "lidar"
    assert len(t.scenes[0]["sample_tokens"]) == 4


def test_sample_fields_match_hand_made_values(ds):
    assert len(ds) == 2  # keyframes 1 and 2 have 1 past and 1 future keyframe
    s = ds[1]
    assert isinstance(s, Sample) and s.scene_name == "scene-0061" and s.sample_token.startswith("sample02")
    assert s.timestamp_us == 1_500_000_000_000_000 + 2 * 500_000
    assert s.images.shape == (2, 6, 3, 9, 16) and s.images.dtype == torch.float32
    # Left half coloured RGB (200, 20 k, 40 i)/255, right half black (JPEG: small errors).
    for ti, k in enumerate((1, 2)):
        for i in range(6):
            left = s.images[ti, i, :, 2:7, 1:6].mean(dim=(1, 2))
            torch.testing.assert_close(left, torch.tensor([200.0, 20.0 * k, 40.0 * i]) / 255, atol=0.04, rtol=0)
            assert s.images[ti, i, :, :, 10:].max() < 0.06
    k_expected = torch.tensor([[10.0, 0.0, 8.0], [0.0, 10.0, 4.5], [0.0, 0.0, 1.0]])
    torch.testing.assert_close(s.intrinsics, k_expected.expand(2, 6, 3, 3))
    e = {k: pose(10 + 5 * k, 2, 0.1 * k) for k in range(4)}
    e_cam = {k: pose(10.1 + 5 * k, 2, 0.1 * k) for k in range(4)}
    inv2 = np.linalg.inv(e[2])
    torch.testing.assert_close(s.ego_to_current, torch.tensor(np.stack([inv2 @ e[1], np.eye(4)]), dtype=torch.float32),
                               atol=1e-5, rtol=0)
    for ti, k in enumerate((1, 2)):
        for i in range(6):
            want = np.linalg.inv(e[k]) @ e_cam[k] @ cam_to_ego_matrix(i)
            torch.testing.assert_close(s.cam_to_ego[ti, i], torch.tensor(want, dtype=torch.float32), atol=1e-5, rtol=0)
    torch.testing.assert_close(s.frame_times, torch.tensor([-0.5, 0.0]))
    torch.testing.assert_close(s.future_times, torch.tensor([0.5]))
    rel1 = inv2 @ e[1]
    torch.testing.assert_close(s.ego_history, torch.tensor([[rel1[0, 3], rel1[1, 3], -0.1], [0, 0, 0]],
                                                           dtype=torch.float32), atol=1e-5, rtol=0)
    rel3 = inv2 @ e[3]
    torch.testing.assert_close(s.future_waypoints, torch.tensor([[rel3[0, 3], rel3[1, 3], 0.1]], dtype=torch.float32),
                               atol=1e-5, rtol=0)
    v = (-rel1[:2, 3]) / 0.5
    torch.testing.assert_close(s.ego_state[:2], torch.tensor(v, dtype=torch.float32), atol=1e-5, rtol=0)
    torch.testing.assert_close(s.ego_state[4], torch.tensor(0.2), atol=1e-5, rtol=0)
    assert s.ego_state[2:4].abs().max() < 1e-4  # only 2 history frames: no acceleration estimate
    assert s.current_labels.dtype == torch.int64 and s.current_labels.shape == (200, 200, 16)
    assert s.current_labels[102, 100, 2] == 4 and (s.current_labels == 17).sum() == 200 * 200 * 16 - 1
    assert s.future_labels[0, 103, 100, 2] == 4
    assert s.current_mask.dtype == torch.bool and s.current_mask.sum() == 2 and s.future_mask[0, 103, 100, 2]
    # LIDAR_TOP at (0, 0, 2), identity rotation; the lidar's ego pose is the current frame.
    want_pts = torch.tensor([[1, 0, 0], [0, 2, 0], [0, 0, -1]], dtype=torch.float32) + torch.tensor([2.0, 0, 2.0])
    torch.testing.assert_close(s.lidar_points, want_pts)


def test_collate_and_batch_to(ds):
    b = collate_samples([ds[0], ds[1]])
    assert isinstance(b, Batch) and b.batch_size == 2
    assert {f.name for f in fields(Sample)} == {f.name for f in fields(Batch)}
    assert b.images.shape == (2, 2, 6, 3, 9, 16) and b.future_labels.shape == (2, 1, 200, 200, 16)
    assert b.scene_name == ["scene-0061"] * 2 and len(b.lidar_points) == 2
    moved = b.to("cpu")
    torch.testing.assert_close(moved.cam_to_ego, b.cam_to_ego)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate_samples)
    assert next(iter(loader)).images.shape[0] == 2


def test_collate_rejects_mismatched_shapes(ds):
    a = ds[0]
    small = OccDataset(FIXTURE, VERSION, split="all", config=DatasetConfig(image=ImageConfig((8, 8)), num_history=2,
                                                                           num_future=1))[0]
    with pytest.raises(ValueError, match="images"):
        collate_samples([a, small])
    with pytest.raises(ValueError):
        collate_samples([])


def test_resize_crop_intrinsics_keep_projection():
    tf = resize_crop_for((900, 1600), ImageConfig((256, 704)))
    assert tf.scaled_size == (396, 704) and tf.top == 140 and tf.left == 0
    k = np.array([[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]])
    p = np.array([3.0, -1.0, 20.0])
    uv = (k @ p)[:2] / p[2]
    uv2 = (tf.adjust_intrinsics(k) @ p)[:2] / p[2]
    np.testing.assert_allclose(uv2, uv * tf.scale - [tf.left, tf.top])


def test_mini_split_and_deterministic_split():
    # The fixture's only scene is scene-0061, in the official mini train split.
    assert len(OccDataset(FIXTURE, VERSION, split="train", config=CFG)) == 2
    with pytest.raises(ValueError, match="none of"):
        OccDataset(FIXTURE, VERSION, split="val", config=CFG)
    names = [f"s{i}" for i in range(8)]
    a = deterministic_split(names)
    assert a == deterministic_split(list(names)) and len(a["val"]) == 2 and set(a["train"]) | set(a["val"]) == set(names)


def copy_fixture(tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(FIXTURE, dst)
    return dst


def test_missing_table_names_file(tmp_path):
    root = copy_fixture(tmp_path)
    (root / VERSION / "ego_pose.json").unlink()
    with pytest.raises(NuScenesFormatError, match="ego_pose.json"):
        OccDataset(root, VERSION, split="all", config=CFG)


def test_corrupt_table_names_file(tmp_path):
    root = copy_fixture(tmp_path)
    (root / VERSION / "sample.json").write_text("[{\"token\": ")
    with pytest.raises(NuScenesFormatError, match="sample.json"):
        NuScenesTables(root, VERSION)
    records = json.loads((FIXTURE / VERSION / "sample_data.json").read_text())
    del records[0]["ego_pose_token"]
    (root / VERSION / "sample.json").write_text((FIXTURE / VERSION / "sample.json").read_text())
    (root / VERSION / "sample_data.json").write_text(json.dumps(records))
    with pytest.raises(NuScenesFormatError, match=r"sample_data.json.*ego_pose_token"):
        NuScenesTables(root, VERSION)


def test_missing_and_corrupt_label_names_file(tmp_path):
    root = copy_fixture(tmp_path)
    ds = OccDataset(root, VERSION, split="all", config=CFG)
    path = root / "gts" / "scene-0061" / ds.sample_tokens[1] / "labels.npz"
    path.write_bytes(b"not a zip")
    with pytest.raises(Occ3DFormatError, match=str(path)):
        ds[1]
    path.unlink()
    with pytest.raises(FileNotFoundError, match=str(path)):
        ds[1]
    bad = root / "gts" / "scene-0061" / ds.sample_tokens[0] / "labels.npz"
    np.savez(bad, semantics=np.zeros((200, 200, 16), np.uint8), mask_lidar=np.zeros((200, 200, 16), np.uint8))
    with pytest.raises(Occ3DFormatError, match="mask_camera"):
        ds[0]


def test_missing_and_corrupt_image_names_file(tmp_path):
    root = copy_fixture(tmp_path)
    ds = OccDataset(root, VERSION, split="all", config=CFG)
    img = sorted((root / "samples" / "CAM_BACK").glob("*.jpg"))[1]
    img.write_bytes(b"\xff\xd8 garbage")
    with pytest.raises(ValueError, match=img.name):
        ds[0]
    img.unlink()
    with pytest.raises(FileNotFoundError, match=img.name):
        ds[0]
