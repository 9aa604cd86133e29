"""Write synthetic scenes as a nuScenes + Occ3D dataset that `OccDataset` reads unchanged.

Output (``version`` defaults to ``v1.0-synth``)::

    <out>/v1.0-synth/{scene,sample,sample_data,ego_pose,calibrated_sensor,sensor,log}.json
    <out>/v1.0-synth/{category,attribute,visibility,instance,sample_annotation,map}.json   boxes, map
    <out>/maps/<map token>.png                                 semantic prior of each scene (0.1 m/px)
    <out>/samples/CAM_*/<scene>__<CHANNEL>__<timestamp>.jpg    key frames (2 Hz)
    <out>/sweeps/CAM_*/...jpg                                  the other camera frames (12 Hz in all)
    <out>/samples/LIDAR_TOP/...pcd.bin                         float32 (x, y, z, intensity, ring), key frames
    <out>/gts/<scene>/<sample_token>/labels.npz                Occ3D labels at every key frame
    <out>/annotations.json                                     Occ3D-style train_split/val_split/scene_infos
    <out>/SYNTH_COMPLETE                                       written last

The dataset is assembled in ``<out>.partial-*`` and renamed into place at the end, so an interrupted
run never leaves a complete-looking ``<out>``. Everything derives from ``seed``: the same seed and
config give byte-identical label files (and tables and images on the same library versions).
All sensors of a key frame share its timestamp; camera frames are 1/camera_hz apart; a sweep's
``sample_token`` is the keyframe that follows it (as nuScenes). The global frame is the scene's world
shifted so that its ground raster starts at (0, 0) (the map PNG's origin, see ``annotations``). The
13 tables load in the official nuscenes-devkit (``NuScenes(version, dataroot)``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from gem_core.sensors import CAMERA_CHANNELS, LIDAR_CHANNEL
from gem_core.data.occ3d import save_labels
from gem_core.data.synth.annotations import (box_record_fields, dataset_tables, keyframe_boxes, map_png,
                                             points_in_box, visibility_token, visible_fraction, LABEL_CATEGORY)
from gem_core.data.splits import deterministic_split
from gem_core.data.synth.rig import rotz
from gem_core.geometry import quat_wxyz_from_rotation
from gem_core.data.synth.world import SynthConfig, SynthScene

DEFAULT_VERSION = "v1.0-synth"
COMPLETE_MARKER = "SYNTH_COMPLETE"
_BASE_TIMESTAMP_US = 1_600_000_000_000_000
_SCENE_SPACING_US = 1_000_000_000  # 1000 s between scene starts
SCENE_TABLES: tuple[str, ...] = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "log",
                                 "instance", "sample_annotation", "map")


def make_token(*parts: object) -> str:
    """A deterministic 32-hex-digit token (nuScenes tokens are 32 hex digits)."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset generated with ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


def scene_name(index: int) -> str:
    return f"synth-{index:04d}"


def _pose_record(token: str, timestamp: int, xyyaw: np.ndarray, offset: np.ndarray) -> dict[str, Any]:
    """An ego_pose record from a world pose (x, y, yaw); global = world + offset."""
    return {"token": token, "timestamp": int(timestamp),
            "rotation": quat_wxyz_from_rotation(rotz(float(xyyaw[2]))).tolist(),
            "translation": [float(xyyaw[0] + offset[0]), float(xyyaw[1] + offset[1]), 0.0]}


def global_offset(scene: SynthScene) -> np.ndarray:
    """[2] world -> global shift of a scene: its ground raster (and map PNG) starts at global (0, 0)."""
    return -np.asarray(scene.ground.origin, dtype=np.float64)


def sensor_records(dataset_seed: int) -> list[dict[str, Any]]:
    """The sensor table: six cameras and LIDAR_TOP."""
    return [{"token": make_token(dataset_seed, "sensor", ch), "channel": ch,
             "modality": "lidar" if ch == LIDAR_CHANNEL else "camera"}
            for ch in (*CAMERA_CHANNELS, LIDAR_CHANNEL)]


def write_scene(out: Path, index: int, dataset_seed: int, config: SynthConfig, show_progress: bool = False) -> dict[str, list]:
    """Generate scene ``index`` and write its files under ``out``; return its table records."""
    seed = scene_seed(dataset_seed, index)
    name = scene_name(index)
    scene = SynthScene(seed, config, name)
    sensors = scene.sensors
    fpk = config.frames_per_keyframe
    n_key = config.num_keyframes
    n_frames = (n_key - 1) * fpk + 1
    t0_us = _BASE_TIMESTAMP_US + index * _SCENE_SPACING_US
    tables: dict[str, list] = {k: [] for k in SCENE_TABLES}
    offset = global_offset(scene)
    log_token = make_token(dataset_seed, name, "log")
    scene_token = make_token(dataset_seed, name, "scene")
    tables["log"].append({"token": log_token, "logfile": f"{name}-seed{seed}", "vehicle": "synth-ego",
                          "date_captured": "2020-09-13", "location": "synth-town"})
    sample_tokens = [make_token(dataset_seed, name, "sample", k) for k in range(n_key)]
    key_ts = [t0_us + k * int(round(1e6 / config.keyframe_hz)) for k in range(n_key)]
    for k, tok in enumerate(sample_tokens):
        tables["sample"].append({"token": tok, "timestamp": key_ts[k], "scene_token": scene_token,
                                 "prev": sample_tokens[k - 1] if k else "",
                                 "next": sample_tokens[k + 1] if k + 1 < n_key else ""})
    tables["scene"].append({"token": scene_token, "name": name, "description": f"gem-synth seed {seed}",
                            "log_token": log_token, "nbr_samples": n_key, "first_sample_token": sample_tokens[0],
                            "last_sample_token": sample_tokens[-1]})
    cs_tokens = {}
    for cam in sensors.cameras:
        tok = make_token(dataset_seed, name, "calibrated_sensor", cam.channel)
        cs_tokens[cam.channel] = tok
        tables["calibrated_sensor"].append({
            "token": tok, "sensor_token": make_token(dataset_seed, "sensor", cam.channel),
            "translation": cam.cam_to_ego[:3, 3].tolist(),
            "rotation": quat_wxyz_from_rotation(cam.cam_to_ego[:3, :3]).tolist(),
            "camera_intrinsic": cam.intrinsic.tolist()})
    lid = sensors.lidar
    cs_tokens[LIDAR_CHANNEL] = make_token(dataset_seed, name, "calibrated_sensor", LIDAR_CHANNEL)
    tables["calibrated_sensor"].append({
        "token": cs_tokens[LIDAR_CHANNEL], "sensor_token": make_token(dataset_seed, "sensor", LIDAR_CHANNEL),
        "translation": lid.sensor_to_ego[:3, 3].tolist(),
        "rotation": quat_wxyz_from_rotation(lid.sensor_to_ego[:3, :3]).tolist(),
        "camera_intrinsic": []})

    # Boxes: one instance per annotated object, its annotations linked in keyframe order.
    chains: dict[str, list[dict[str, Any]]] = {}
    categories: dict[str, int] = {}

    def annotate(k: int, t: float, lidar_points: np.ndarray, depths: list[np.ndarray]) -> None:
        ego = scene.ego_pose(t)
        world_pts = lidar_points[:, :3].astype(np.float64) @ (ego @ lid.sensor_to_ego)[:3, :3].T \
            + (ego @ lid.sensor_to_ego)[:3, 3]
        for box in keyframe_boxes(scene, t):
            rec = {"token": make_token(dataset_seed, name, "sample_annotation", box.instance, k),
                   "sample_token": sample_tokens[k],
                   "instance_token": make_token(dataset_seed, name, "instance", box.instance),
                   "visibility_token": visibility_token(visible_fraction(box, sensors.cameras, ego, depths)),
                   "attribute_tokens": [make_token(dataset_seed, "attribute", box.attribute)] if box.attribute else [],
                   **box_record_fields(box, offset),
                   "prev": "", "next": "", "num_lidar_pts": points_in_box(world_pts, box), "num_radar_pts": 0}
            chains.setdefault(box.instance, []).append(rec)
            categories[box.instance] = box.label

    sd_token = {}  # (channel, frame) -> token
    infos: dict[str, dict[str, Any]] = {}
    h, w = config.image_size
    frames = tqdm(range(n_frames), desc=name, unit="frame", leave=False) if show_progress else range(n_frames)
    for j in frames:
        t = j / config.camera_hz
        ts = t0_us + int(round(j * 1e6 / config.camera_hz))
        is_key = j % fpk == 0
        k_next = -(-j // fpk)  # a sweep belongs to the keyframe that follows it (nuScenes)
        if is_key:
            ts = key_ts[j // fpk]
        xyyaw = scene.ego_pose_xyyaw(t)
        views = sensors.render_cameras(scene, t, with_colour=True)
        folder = "samples" if is_key else "sweeps"
        for cam, view in zip(sensors.cameras, views):
            ch = cam.channel
            tok = make_token(dataset_seed, name, "sample_data", ch, j)
            sd_token[(ch, j)] = tok
            rel = f"{folder}/{ch}/{name}__{ch}__{ts}.jpg"
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
            if not ok:
                raise RuntimeError(f"JPEG encoding failed for {rel}")
            (out / rel).write_bytes(buf.tobytes())
            pose_tok = make_token(dataset_seed, name, "ego_pose", ch, j)
            tables["ego_pose"].append(_pose_record(pose_tok, ts, xyyaw, offset))
            tables["sample_data"].append({
                "token": tok, "sample_token": sample_tokens[k_next], "ego_pose_token": pose_tok,
                "calibrated_sensor_token": cs_tokens[ch], "timestamp": ts, "fileformat": "jpg",
                "is_key_frame": is_key, "height": h, "width": w, "filename": rel,
                "prev": make_token(dataset_seed, name, "sample_data", ch, j - 1) if j else "",
                "next": make_token(dataset_seed, name, "sample_data", ch, j + 1) if j + 1 < n_frames else ""})
        if not is_key:
            continue
        k = j // fpk
        rng = np.random.default_rng([seed, k, 7])
        points, range_image = sensors.lidar_scan(scene, t, rng)
        rel = f"samples/{LIDAR_CHANNEL}/{name}__{LIDAR_CHANNEL}__{ts}.pcd.bin"
        (out / rel).write_bytes(points.astype(np.float32).tobytes())
        tok = make_token(dataset_seed, name, "sample_data", LIDAR_CHANNEL, k)
        pose_tok = make_token(dataset_seed, name, "ego_pose", LIDAR_CHANNEL, k)
        tables["ego_pose"].append(_pose_record(pose_tok, ts, xyyaw, offset))
        tables["sample_data"].append({
            "token": tok, "sample_token": sample_tokens[k], "ego_pose_token": pose_tok,
            "calibrated_sensor_token": cs_tokens[LIDAR_CHANNEL], "timestamp": ts, "fileformat": "pcd",
            "is_key_frame": True, "height": 0, "width": 0, "filename": rel,
            "prev": make_token(dataset_seed, name, "sample_data", LIDAR_CHANNEL, k - 1) if k else "",
            "next": make_token(dataset_seed, name, "sample_data", LIDAR_CHANNEL, k + 1) if k + 1 < n_key else ""})
        labels = sensors.labels_from_views(scene, t, [v.depth for v in views], range_image)
        gt_rel = f"gts/{name}/{sample_tokens[k]}/labels.npz"
        save_labels(out / gt_rel, labels)
        annotate(k, t, points, [v.depth for v in views])
        ego_rec = _pose_record("", ts, xyyaw, offset)
        infos[sample_tokens[k]] = {
            "timestamp": ts, "ego_pose": {"translation": ego_rec["translation"], "rotation": ego_rec["rotation"]},
            "camera_sensor": {cam.channel: {
                "img_path": f"samples/{cam.channel}/{name}__{cam.channel}__{ts}.jpg",
                "intrinsic": cam.intrinsic.tolist(),
                "extrinsic": {"translation": cam.cam_to_ego[:3, 3].tolist(),
                              "rotation": quat_wxyz_from_rotation(cam.cam_to_ego[:3, :3]).tolist()},
                "ego_pose": {"translation": ego_rec["translation"], "rotation": ego_rec["rotation"]}}
                for cam in sensors.cameras},
            "gt_path": gt_rel, "prev": sample_tokens[k - 1] if k else "",
            "next": sample_tokens[k + 1] if k + 1 < n_key else ""}
    for instance, recs in chains.items():
        for a, b in zip(recs[:-1], recs[1:]):
            a["next"], b["prev"] = b["token"], a["token"]
        tables["sample_annotation"].extend(recs)
        tables["instance"].append({
            "token": recs[0]["instance_token"], "nbr_annotations": len(recs),
            "category_token": make_token(dataset_seed, "category", LABEL_CATEGORY[categories[instance]]),
            "first_annotation_token": recs[0]["token"], "last_annotation_token": recs[-1]["token"]})
    map_token = make_token(dataset_seed, name, "map")
    map_png(scene.ground, offset, out / "maps" / f"{map_token}.png")
    tables["map"].append({"token": map_token, "log_tokens": [log_token], "category": "semantic_prior",
                          "filename": f"maps/{map_token}.png"})
    tables["scene_infos"] = [{name: infos}]
    return tables


def _write_scene_job(args: tuple[Path, int, int, SynthConfig]) -> dict[str, list]:
    return write_scene(*args)


def generate_dataset(out: str | Path, num_scenes: int, seed: int = 0, config: SynthConfig = SynthConfig(),
                     version: str = DEFAULT_VERSION, workers: int = 1, overwrite: bool = False,
                     val_fraction: float = 0.25, progress: bool = True) -> Path:
    """Generate ``num_scenes`` scenes into ``out`` (atomically: built beside it, then renamed).

    Args:
        out: dataset root to create.
        num_scenes: number of scenes (≥ 1).
        seed: dataset seed; scene i uses `scene_seed` (seed, i).
        config: scene length and sensing.
        version: table folder name.
        workers: processes generating scenes in parallel (results identical for any count).
        overwrite: replace an existing ``out``.
        val_fraction: fraction of scenes in annotations.json's val_split (hash of the name).
        progress: show a tqdm bar.

    Returns:
        The dataset root.
    """
    out = Path(out)
    if num_scenes < 1:
        raise ValueError(f"num_scenes must be at least 1, got {num_scenes}")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} exists and is not empty; pass overwrite=True (--overwrite) to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f"{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    for ch in CAMERA_CHANNELS:
        (tmp / "samples" / ch).mkdir(parents=True)
        (tmp / "sweeps" / ch).mkdir(parents=True)
    (tmp / "samples" / LIDAR_CHANNEL).mkdir(parents=True)
    (tmp / version).mkdir()
    (tmp / "maps").mkdir()
    try:
        jobs = [(tmp, i, seed, config) for i in range(num_scenes)]
        if workers <= 1:
            results = [write_scene(tmp, i, seed, config, show_progress=progress)
                       for i in tqdm(range(num_scenes), desc="gem-synth", unit="scene", disable=not progress)]
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                results = list(tqdm(pool.map(_write_scene_job, jobs), total=num_scenes, desc="gem-synth",
                                    unit="scene", disable=not progress))
        merged: dict[str, list] = {k: [] for k in SCENE_TABLES}
        scene_infos: dict[str, Any] = {}
        for res in results:
            for key in merged:
                merged[key].extend(res[key])
            scene_infos.update(res["scene_infos"][0])
        merged["sensor"] = sensor_records(seed)
        merged.update(dataset_tables(lambda *parts: make_token(seed, *parts)))
        for key, records in merged.items():
            with open(tmp / version / f"{key}.json", "w", encoding="utf-8") as f:
                json.dump(records, f, indent=0)
        names = [scene_name(i) for i in range(num_scenes)]
        split = deterministic_split(names, val_fraction)
        with open(tmp / "annotations.json", "w", encoding="utf-8") as f:
            json.dump({"train_split": split["train"], "val_split": split["val"], "scene_infos": scene_infos}, f)
        with open(tmp / COMPLETE_MARKER, "w", encoding="utf-8") as f:
            json.dump({"version": version, "num_scenes": num_scenes, "seed": seed, "config": asdict(config)}, f)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        old = out.parent / f"{out.name}.old-{os.getpid()}"
        os.replace(out, old)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
    return out


__all__ = ["generate_dataset", "write_scene", "make_token", "scene_seed", "scene_name", "DEFAULT_VERSION",
           "COMPLETE_MARKER", "sensor_records", "global_offset", "SCENE_TABLES"]
