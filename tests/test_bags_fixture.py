"""A tiny nuScenes + Occ3D dataset in the official JSON schema, written by the bag tests themselves.

``write_nuscenes_fixture`` builds scenes with six cameras at 12 Hz (keyframes and sweeps, the cameras
firing a few ms apart as in nuScenes), LIDAR_TOP at 20 Hz, 2 Hz samples, an ego moving forward while
turning, and Occ3D ``labels.npz`` per keyframe. The other tests/test_bags_*.py import it.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np

from gem_core.config import OCC3D_GRID
from gem_core.data.nuscenes import NuScenesTables
from gem_core.data.occ3d import Occ3DLabels, save_labels

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
CAMERA_YAWS_DEG = (0, -55, 55, 180, 110, -110)
IMAGE_W, IMAGE_H = 48, 32
VERSION = "v1.0-fixture"
T0_US = 1_533_151_603_512_404


def _token(*parts: object) -> str:
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def yaw_quat_wxyz(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def camera_rotation_wxyz(yaw_deg: float) -> list[float]:
    """Camera (x right, y down, z forward) -> ego, looking along ego yaw ``yaw_deg``."""
    yaw = math.radians(yaw_deg)
    look = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=float)  # columns: cam x, y, z in ego
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    r = rz @ look
    w = math.sqrt(max(0.0, 1 + np.trace(r))) / 2
    if w > 1e-6:
        return [w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)]
    x = math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2
    return [(r[2, 1] - r[1, 2]) / (4 * x), x, (r[0, 1] + r[1, 0]) / (4 * x), (r[0, 2] + r[2, 0]) / (4 * x)]


def ego_pose_at(t_s: float) -> tuple[list[float], list[float]]:
    """Ego moving at 5 m/s while yawing at 0.2 rad/s (global frame)."""
    yaw = 0.2 * t_s
    u, v = 25.0 * math.sin(yaw), 25.0 * (1 - math.cos(yaw))  # circle of radius v / omega = 25 m
    c, s = math.cos(0.3), math.sin(0.3)                       # initial heading 0.3 rad
    return [100.0 + c * u - s * v, 200.0 + s * u + c * v, 0.0], yaw_quat_wxyz(0.3 + yaw)


def write_nuscenes_fixture(root: Path, num_scenes: int = 1, duration_s: float = 2.0, with_lidar: bool = True,
                           with_occ3d: bool = True, seed: int = 0) -> Path:
    """Write the fixture under ``root`` and return ``root``. Scene names are ``scene-0001``, ..."""
    rng = np.random.default_rng(seed)
    tables: dict[str, list] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                               "sensor", "log")}
    channels = list(CAMERAS) + (["LIDAR_TOP"] if with_lidar else [])
    for ch in channels:
        tables["sensor"].append({"token": _token("sensor", ch), "channel": ch,
                                 "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
    log_token = _token("log")
    tables["log"].append({"token": log_token, "logfile": "fixture", "vehicle": "n000", "date_captured": "2018-08-01",
                          "location": "singapore-onenorth"})
    for ch, yaw in zip(CAMERAS, CAMERA_YAWS_DEG):
        tables["calibrated_sensor"].append({
            "token": _token("cs", ch), "sensor_token": _token("sensor", ch),
            "translation": [1.5 * math.cos(math.radians(yaw)), 0.5 * math.sin(math.radians(yaw)), 1.6],
            "rotation": camera_rotation_wxyz(yaw),
            "camera_intrinsic": [[40.0, 0.0, IMAGE_W / 2], [0.0, 40.0, IMAGE_H / 2], [0.0, 0.0, 1.0]]})
    if with_lidar:
        tables["calibrated_sensor"].append({"token": _token("cs", "LIDAR_TOP"), "sensor_token": _token("sensor", "LIDAR_TOP"),
                                            "translation": [0.94, 0.0, 1.84], "rotation": yaw_quat_wxyz(-math.pi / 2),
                                            "camera_intrinsic": []})
    rates = {ch: 12.0 for ch in CAMERAS} | {"LIDAR_TOP": 20.0}
    for s in range(num_scenes):
        name = f"scene-{s + 1:04d}"
        scene_token = _token("scene", name)
        t_start = T0_US + s * 100_000_000
        n_samples = int(duration_s * 2) + 1
        sample_times = [t_start + i * 500_000 for i in range(n_samples)]
        sample_tokens = [_token(name, "sample", i) for i in range(n_samples)]
        for i, (tok, ts) in enumerate(zip(sample_tokens, sample_times)):
            tables["sample"].append({"token": tok, "timestamp": ts, "scene_token": scene_token,
                                     "prev": sample_tokens[i - 1] if i else "",
                                     "next": sample_tokens[i + 1] if i + 1 < n_samples else ""})
        tables["scene"].append({"token": scene_token, "name": name, "description": "fixture", "log_token": log_token,
                                "nbr_samples": n_samples, "first_sample_token": sample_tokens[0],
                                "last_sample_token": sample_tokens[-1]})
        for c, ch in enumerate(channels):
            offset_us = 0 if ch == "LIDAR_TOP" else 8_000 * c + 3_000  # cameras fire in sequence
            period_us = int(round(1e6 / rates[ch]))
            n = int(duration_s * 1e6 // period_us) + 1
            times = [sample_times[0] + offset_us + i * period_us for i in range(n)]
            # the keyframe of each sample: the frame nearest to the sample time
            key_idx = {int(np.argmin([abs(t - st) for t in times])): j for j, st in enumerate(sample_times)}
            sd_tokens = [_token(name, ch, i) for i in range(n)]
            for i, ts in enumerate(times):
                is_key = i in key_idx
                nearest_sample = key_idx[i] if is_key else int(np.argmin([abs(ts - st) for st in sample_times]))
                folder = "samples" if is_key else "sweeps"
                if ch == "LIDAR_TOP":
                    filename = f"{folder}/{ch}/{name}__{ch}__{ts}.pcd.bin"
                    pts = rng.normal(0, 10, size=(64, 5)).astype(np.float32)
                    pts[:, 3] = rng.uniform(0, 255, 64)
                    pts[:, 4] = np.arange(64) % 32
                    (root / filename).parent.mkdir(parents=True, exist_ok=True)
                    pts.tofile(root / filename)
                    width = height = 0
                    fmt = "pcd"
                else:
                    filename = f"{folder}/{ch}/{name}__{ch}__{ts}.jpg"
                    img = np.zeros((IMAGE_H, IMAGE_W, 3), np.uint8)
                    img[..., 0] = np.linspace(0, 255, IMAGE_W, dtype=np.uint8)[None]
                    img[..., 1] = (40 * c) % 256
                    img[..., 2] = (i * 7) % 256
                    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    assert ok
                    (root / filename).parent.mkdir(parents=True, exist_ok=True)
                    (root / filename).write_bytes(buf.tobytes())
                    width, height, fmt = IMAGE_W, IMAGE_H, "jpg"
                pose_token = _token(name, "ego", ch, i)
                translation, rotation = ego_pose_at((ts - t_start) * 1e-6)
                tables["ego_pose"].append({"token": pose_token, "timestamp": ts, "translation": translation,
                                           "rotation": rotation})
                tables["sample_data"].append({
                    "token": sd_tokens[i], "sample_token": sample_tokens[nearest_sample], "ego_pose_token": pose_token,
                    "calibrated_sensor_token": _token("cs", ch), "timestamp": ts, "fileformat": fmt,
                    "is_key_frame": is_key, "height": height, "width": width, "filename": filename,
                    "prev": sd_tokens[i - 1] if i else "", "next": sd_tokens[i + 1] if i + 1 < n else ""})
        if with_occ3d:
            shape = OCC3D_GRID.shape
            for i, tok in enumerate(sample_tokens):
                sem = np.full(shape, 17, np.uint8)
                sem[:, :, 1] = 11                              # road
                sem[100 + i: 110 + i, 95:105, 2:6] = 4         # a car ahead
                sem[50:52, 150:160, 1:10] = 15                 # a wall
                cam = np.zeros(shape, bool)
                cam[100:140, 80:120, :] = True
                save_labels(root / "gts" / name / tok / "labels.npz",
                            Occ3DLabels(sem, np.ones(shape, bool), cam))
    table_dir = root / VERSION
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(records, indent=0))
    return root


def test_fixture_reads_with_the_project_reader(tmp_path: Path) -> None:
    root = write_nuscenes_fixture(tmp_path / "ns", num_scenes=1, duration_s=1.0)
    tables = NuScenesTables(root, VERSION)
    scene = tables.scene_by_name("scene-0001")
    assert len(scene["sample_tokens"]) == 3
    sample = tables.get("sample", scene["sample_tokens"][1])
    assert set(sample["data"]) == set(CAMERAS) | {"LIDAR_TOP"}
    for ch in CAMERAS:  # every keyframe camera is near the sample time
        sd = tables.get("sample_data", sample["data"][ch])
        assert abs(sd["timestamp"] - sample["timestamp"]) < 60_000
