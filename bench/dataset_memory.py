"""Resident memory of ``gem-train --workers 4``-style forked data loading on trainval-sized tables.

Writes a synthetic nuScenes root whose 13 tables have v1.0-trainval's record counts times ``--scale``
(850 scenes, 34,149 samples, 2,631,083 sample_data and ego_pose, 1,166,187 sample_annotation, 64,386
instances, 10,200 calibrated_sensor at scale 1; six cameras, LIDAR_TOP and five radars per keyframe,
sweeps in between) and an Occ3D ``annotations.json`` with one frame entry per sample (camera_sensor,
ego_pose, gt_path). Keyframe images and label files point at a handful of small real files, so that
``__getitem__`` runs for real; the tables' strings are as long as nuScenes' own.

Then, each in a fresh process: build the training dataset (``OccDataset``, 6 cameras, 5 history + 6 future
keyframes), start a DataLoader with 4 forked workers (batch 1, shuffled), draw ``--batches`` batches and
read every process's memory from ``/proc/<pid>/smaps_rollup``: RSS, PSS (shared pages split between
the processes that map them: their sum is what the loading really costs) and USS (private pages). Two modes:

* ``compact``: the project's ``OccDataset`` (key frames only parsed, everything resolved into numpy
  arrays of a ``KeyframeIndex``, tables dropped);
* ``tables``: the same dataset plus the complete ``NuScenesTables`` held on it and read in every
  ``__getitem__`` the way the previous reader did (``ego_pose_matrix``, ``sensor_to_ego_matrix``,
  ``camera_intrinsic``, ``sample_data_path`` of each camera of each history keyframe): the reader before
  the compact index.

Usage::

    nice -n 15 python bench/dataset_memory.py [--scale 0.25] [--batches 200] [--workers 4] [--root DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gem_core.sensors import CAMERA_CHANNELS, LIDAR_CHANNEL  # noqa: E402

TRAINVAL = {"scene": 850, "sample": 34_149, "sample_data": 2_631_083, "ego_pose": 2_631_083,
            "sample_annotation": 1_166_187, "instance": 64_386, "calibrated_sensor": 10_200, "log": 68}
RADARS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")
CHANNELS = (*CAMERA_CHANNELS, LIDAR_CHANNEL, *RADARS)
# Sweeps between two keyframes per channel (cameras 12 Hz, lidar 20 Hz, radar ~13 Hz at 2 Hz keyframes):
# 6 x 5 + 9 + 5 x 5 = 64, plus the 12 keyframe records = 76 sample_data per sample (trainval: 77.0).
SWEEPS = {**{c: 5 for c in CAMERA_CHANNELS}, LIDAR_CHANNEL: 9, **{r: 5 for r in RADARS}}
VERSION = "v1.0-trainval"
REAL_FILES = 8


def _tok(*parts: object) -> str:
    import hashlib

    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def _quat(yaw: float) -> list[float]:
    return [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def write_root(root: Path, scale: float) -> dict[str, int]:
    """Write the scaled trainval-like root; returns the record counts."""
    import cv2

    from gem_core.data.occ3d import empty_labels, save_labels

    rng = np.random.default_rng(0)
    tables: dict[str, list] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor",
                                               "log", "sensor", "instance", "sample_annotation", "category",
                                               "attribute", "visibility", "map")}
    n_scenes = max(1, round(TRAINVAL["scene"] * scale))
    per_scene = TRAINVAL["sample"] // TRAINVAL["scene"] + 1  # ~40 keyframes, 20 s
    anns_per_sample = TRAINVAL["sample_annotation"] // TRAINVAL["sample"]
    inst_per_scene = max(1, TRAINVAL["instance"] // TRAINVAL["scene"])
    n_logs = max(1, round(TRAINVAL["log"] * scale))
    for ch in CHANNELS:
        tables["sensor"].append({"token": _tok("sensor", ch), "channel": ch,
                                 "modality": "camera" if ch.startswith("CAM") else "lidar" if ch == LIDAR_CHANNEL
                                 else "radar"})
    for d in ("samples", "sweeps"):
        for ch in CHANNELS:
            (root / d / ch).mkdir(parents=True, exist_ok=True)
    (root / VERSION).mkdir(parents=True, exist_ok=True)
    # A few real files the keyframes point at (images, lidar, labels).
    img = cv2.imencode(".jpg", cv2.resize(rng.integers(0, 255, (9, 16, 3), dtype=np.uint8), (1600, 900)))[1].tobytes()
    real_img = {ch: [f"samples/{ch}/real-{i}.jpg" for i in range(REAL_FILES)] for ch in CAMERA_CHANNELS}
    for ch, names in real_img.items():
        for name in names:
            (root / name).write_bytes(img)
    real_lidar = [f"samples/{LIDAR_CHANNEL}/real-{i}.pcd.bin" for i in range(REAL_FILES)]
    for name in real_lidar:
        (root / name).write_bytes(rng.normal(0, 10, (2000, 5)).astype(np.float32).tobytes())
    real_gt = [f"gts/real/{i}/labels.npz" for i in range(REAL_FILES)]
    for name in real_gt:
        save_labels(root / name, empty_labels())
    for i in range(n_logs):
        tables["log"].append({"token": _tok("log", i), "logfile": f"n015-2018-07-24-11-22-45+0800-{i}",
                              "vehicle": "n015", "date_captured": "2018-07-24", "location": "singapore-onenorth"})
    tables["map"].append({"token": _tok("map"), "log_tokens": [lg["token"] for lg in tables["log"]],
                          "category": "semantic_prior", "filename": "maps/none.png"})
    tables["category"] = [{"token": _tok("cat", i), "name": f"vehicle.car{i}", "description": "car"} for i in range(23)]
    tables["attribute"] = [{"token": _tok("attr", i), "name": f"vehicle.moving{i}", "description": "m"}
                           for i in range(8)]
    tables["visibility"] = [{"token": str(i), "level": f"v{i}", "description": "v"} for i in range(1, 5)]
    infos: dict[str, dict] = {}
    ts = 1_532_402_927_647_951
    for s in range(n_scenes):
        name = f"scene-{s:04d}"
        cs = {}
        for ch in CHANNELS:  # calibrations: one per channel per scene (trainval: 10,200 = 850 x 12)
            cs[ch] = _tok("cs", s, ch)
            tables["calibrated_sensor"].append({
                "token": cs[ch], "sensor_token": _tok("sensor", ch), "translation": [1.7, 0.01, 1.5],
                "rotation": _quat(0.1),
                "camera_intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]]
                if ch.startswith("CAM") else []})
        samples = [_tok("sample", s, k) for k in range(per_scene)]
        scene_infos: dict[str, dict] = {}
        prev_sd = {ch: "" for ch in CHANNELS}
        instances = [_tok("inst", s, i) for i in range(inst_per_scene)]
        inst_anns: dict[str, list] = {t: [] for t in instances}
        for k, tok in enumerate(samples):
            t_key = ts + k * 500_000
            tables["sample"].append({"token": tok, "timestamp": t_key, "scene_token": _tok("scene", s),
                                     "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k + 1 < per_scene
                                     else ""})
            for ch in CHANNELS:
                n_sweeps = SWEEPS[ch] if k else 0
                for j in range(n_sweeps + 1):
                    key = j == n_sweeps
                    t = t_key - (n_sweeps - j) * (500_000 // (n_sweeps + 1))
                    sd = _tok("sd", s, k, ch, j)
                    ep = _tok("ep", s, k, ch, j)
                    folder = "samples" if key else "sweeps"
                    ext = "jpg" if ch.startswith("CAM") else "pcd.bin" if ch == LIDAR_CHANNEL else "pcd"
                    filename = f"{folder}/{ch}/n015-2018-07-24-11-22-45+0800__{ch}__{t}.{ext}"
                    if key and ch.startswith("CAM"):
                        filename = real_img[ch][k % REAL_FILES]
                    elif key and ch == LIDAR_CHANNEL:
                        filename = real_lidar[k % REAL_FILES]
                    tables["ego_pose"].append({"token": ep, "timestamp": t, "rotation": _quat(0.01 * k),
                                               "translation": [600.0 + 5 * k, 1600.0 + 0.1 * j, 0.0]})
                    tables["sample_data"].append({
                        "token": sd, "sample_token": tok, "ego_pose_token": ep, "calibrated_sensor_token": cs[ch],
                        "timestamp": t, "fileformat": ext.split(".")[0], "is_key_frame": key,
                        "height": 900 if ch.startswith("CAM") else 0, "width": 1600 if ch.startswith("CAM") else 0,
                        "filename": filename, "prev": prev_sd[ch], "next": ""})
                    if prev_sd[ch]:
                        tables["sample_data"][-2]["next"] = sd
                    prev_sd[ch] = sd
            for a in range(anns_per_sample):
                inst = instances[(k + a) % inst_per_scene]
                ann = {"token": _tok("ann", s, k, a), "sample_token": tok, "instance_token": inst,
                       "visibility_token": "4", "attribute_tokens": [_tok("attr", 0)],
                       "translation": [600.0 + a, 1600.0 + k, 1.0], "size": [1.9, 4.5, 1.6], "rotation": _quat(0.3),
                       "prev": "", "next": "", "num_lidar_pts": 12, "num_radar_pts": 1}
                inst_anns[inst].append(ann)
                tables["sample_annotation"].append(ann)
            scene_infos[tok] = {
                "timestamp": t_key, "gt_path": real_gt[k % REAL_FILES], "prev": samples[k - 1] if k else "",
                "next": samples[k + 1] if k + 1 < per_scene else "",
                "ego_pose": {"translation": [600.0, 1600.0, 0.0], "rotation": _quat(0.0)},
                "camera_sensor": {ch: {"img_path": f"samples/{ch}/n015__{ch}__{t_key}.jpg",
                                       "intrinsic": [[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]],
                                       "extrinsic": {"translation": [1.7, 0.0, 1.5], "rotation": _quat(0.1)},
                                       "ego_pose": {"translation": [600.0, 1600.0, 0.0], "rotation": _quat(0.0)}}
                                  for ch in CAMERA_CHANNELS}}
        for inst, anns in inst_anns.items():
            for x, y in zip(anns[:-1], anns[1:]):
                x["next"], y["prev"] = y["token"], x["token"]
            tables["instance"].append({"token": inst, "category_token": _tok("cat", 0), "nbr_annotations": len(anns),
                                       "first_annotation_token": anns[0]["token"] if anns else "",
                                       "last_annotation_token": anns[-1]["token"] if anns else ""})
        tables["scene"].append({"token": _tok("scene", s), "name": name, "description": "synthetic",
                                "log_token": tables["log"][s % n_logs]["token"], "nbr_samples": per_scene,
                                "first_sample_token": samples[0], "last_sample_token": samples[-1]})
        infos[name] = scene_infos
        ts += 30_000_000
    for key, records in tables.items():
        with open(root / VERSION / f"{key}.json", "w", encoding="utf-8") as f:
            json.dump(records, f)
    names = [s["name"] for s in tables["scene"]]
    with open(root / "annotations.json", "w", encoding="utf-8") as f:
        json.dump({"train_split": names, "val_split": [], "scene_infos": infos}, f)
    return {k: len(v) for k, v in tables.items()}


def _memory(pid: int) -> dict[str, float]:
    """RSS, PSS and USS of one process in MiB (/proc/<pid>/smaps_rollup)."""
    fields: dict[str, float] = {}
    with open(f"/proc/{pid}/smaps_rollup", encoding="ascii") as f:
        for line in f:
            parts = line.split()
            if len(parts) >= 3 and parts[2] == "kB":
                fields[parts[0].rstrip(":")] = int(parts[1]) / 1024
    return {"rss": fields["Rss"], "pss": fields["Pss"],
            "uss": fields.get("Private_Clean", 0.0) + fields.get("Private_Dirty", 0.0)}


class _TablesHeld:
    """The dataset with the complete tables held and read per item the way the previous reader did."""

    def __init__(self, dataset, root: Path) -> None:
        from gem_core.data.nuscenes import NuScenesTables

        self.dataset = dataset
        self.tables = NuScenesTables(root, VERSION)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        ds, t = self.dataset, self.tables
        now = int(ds.items[index])
        for f in range(now - ds.config.num_history + 1, now + 1 + ds.config.num_future):
            token = str(ds.index.tokens[f])
            data = t.get("sample", token)["data"]
            t.ego_pose_matrix(data[LIDAR_CHANNEL])
            for channel in ds.config.cameras:
                sd = t.keyframe_data(token, channel)
                t.get("sample_data", sd).get("height")
                t.sample_data_path(sd), t.camera_intrinsic(sd), t.ego_pose_matrix(sd), t.sensor_to_ego_matrix(sd)
        return ds[index]


def measure(root: Path, mode: str, workers: int, batches: int) -> dict[str, object]:
    """Build the dataset, draw ``batches`` batches through ``workers`` forked workers, read the memory."""
    import torch
    from torch.utils.data import DataLoader

    from gem_core.data import DatasetConfig, ImageConfig, OccDataset, collate_samples

    start = time.perf_counter()
    base_mem = _memory(os.getpid())
    ds = OccDataset(root, VERSION, split="train", config=DatasetConfig(image=ImageConfig((90, 160)), load_lidar=True))
    dataset = ds if mode == "compact" else _TablesHeld(ds, root)
    build_s = time.perf_counter() - start
    built = _memory(os.getpid())
    loader = DataLoader(dataset, batch_size=1, shuffle=True, num_workers=workers, collate_fn=collate_samples,
                        generator=torch.Generator().manual_seed(0), multiprocessing_context="fork")
    it = iter(loader)
    for _ in range(batches):
        next(it)
    procs = {"main": _memory(os.getpid())}
    for i, w in enumerate(it._workers):  # noqa: SLF001 (the loader's worker processes)
        procs[f"worker{i}"] = _memory(w.pid)
    total = {k: sum(p[k] for p in procs.values()) for k in ("rss", "pss", "uss")}
    del it
    return {"mode": mode, "items": len(ds), "keyframes": len(ds.index), "index_mib": ds.index.nbytes / 2**20,
            "build_s": build_s, "main_before_mib": base_mem["rss"], "main_after_build_mib": built["rss"],
            "processes": procs, "total": total, "batches": batches, "workers": workers}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench/dataset_memory.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--scale", type=float, default=0.25, help="fraction of trainval's table sizes (default 0.25)")
    p.add_argument("--batches", type=int, default=200, help="batches drawn before measuring (default 200)")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--root", type=Path, help="where to write the tables (default: a temporary folder, removed)")
    p.add_argument("--modes", nargs="+", default=["compact", "tables"], choices=["compact", "tables"])
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--measure", choices=["compact", "tables"], help=argparse.SUPPRESS)  # child process
    args = p.parse_args(argv)
    if args.measure:
        print(json.dumps(measure(args.root, args.measure, args.workers, args.batches)))
        return 0
    import tempfile

    tmp = None
    root = args.root
    if root is None:
        tmp = tempfile.mkdtemp(prefix="gem-dsmem-")
        root = Path(tmp)
    try:
        start = time.perf_counter()
        counts = write_root(root, args.scale)
        write_s = time.perf_counter() - start
        table_mib = sum(f.stat().st_size for f in (root / VERSION).glob("*.json")) / 2**20
        results = []
        for mode in args.modes:
            out = subprocess.run([sys.executable, __file__, "--measure", mode, "--root", str(root), "--workers",
                                  str(args.workers), "--batches", str(args.batches)],
                                 capture_output=True, text=True, check=False)
            if out.returncode:
                print(out.stderr[-3000:], file=sys.stderr)
                return 1
            results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    report = {"scale": args.scale, "counts": counts, "tables_json_mib": table_mib, "write_s": write_s,
              "results": results}
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"tables at {args.scale:g} x trainval: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()
                                                             if k in TRAINVAL or k == "sample")
          + f"; {table_mib:.0f} MiB of JSON (written in {write_s:.0f} s)")
    for r in results:
        procs = r["processes"]
        workers = [v for k, v in procs.items() if k.startswith("worker")]
        print(f"{r['mode']:>8}: {r['items']:,} items, build {r['build_s']:.1f} s, index {r['index_mib']:.1f} MiB; "
              f"after {r['batches']} batches with {r['workers']} workers: PSS total {r['total']['pss']:.0f} MiB "
              f"(main RSS {procs['main']['rss']:.0f}, PSS {procs['main']['pss']:.0f}; worker RSS "
              f"{np.mean([w['rss'] for w in workers]):.0f}, PSS {np.mean([w['pss'] for w in workers]):.0f}, "
              f"USS {np.mean([w['uss'] for w in workers]):.0f} MiB each)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
