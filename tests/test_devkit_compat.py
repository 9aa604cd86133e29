"""gem-synth writes all 13 nuScenes tables: the official nuscenes-devkit loads them, and its boxes,
velocities and renders agree with the synthetic world.

The devkit needs numpy<2, so it runs in an interpreter of its own: ``GEM_DEVKIT_PYTHON`` or
``/tmp/devkit-venv/bin/python`` (``python3 -m venv /tmp/devkit-venv && /tmp/devkit-venv/bin/pip install
nuscenes-devkit==1.2.0``); the devkit tests are skipped when neither imports ``nuscenes``. The
project's own reader never imports the devkit.
"""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from gem_core.data import NuScenesTables
from gem_core.data.synth import SynthConfig, SynthScene, scene_seed
from gem_core.data.synth.writer import global_offset, make_token
from gem_core.synth_cli import main as synth_main

VERSION = "v1.0-synth"
SEED = 5
CHECK = Path(__file__).parent / "devkit" / "check_synth.py"
TINY = SynthConfig(duration=6.0, image_size=(36, 64), camera_hz=4.0, lidar_azimuths=180)


def devkit_python() -> str | None:
    for candidate in (os.environ.get("GEM_DEVKIT_PYTHON"), "/tmp/devkit-venv/bin/python"):
        if candidate and Path(candidate).is_file():
            ok = subprocess.run([candidate, "-c", "import nuscenes.nuscenes"], capture_output=True, timeout=60)
            if ok.returncode == 0:
                return candidate
    return None


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth13") / "ds"
    assert synth_main(["--scenes", "1", "--out", str(out), "--seed", str(SEED), "--duration", "6", "--image-size",
                       "36", "64", "--camera-hz", "4", "--workers", "1", "--no-progress",
                       "--lidar-azimuths", "180"]) == 0
    return out


@pytest.fixture(scope="module")
def scene():
    return SynthScene(scene_seed(SEED, 0), TINY, "synth-0000")


def test_all_thirteen_tables_and_sweeps_point_to_the_following_keyframe(root):
    tables = NuScenesTables(root, VERSION)
    for name in ("category", "attribute", "visibility", "instance", "sample_annotation", "map"):
        assert tables.tables.get(name), f"{name}.json missing or empty"
    samples = {s["token"]: s for s in tables.tables["sample"]}
    sweeps = [sd for sd in tables.tables["sample_data"] if not sd["is_key_frame"]]
    assert sweeps
    for sd in sweeps:
        nxt = samples[sd["sample_token"]]
        assert nxt["timestamp"] > sd["timestamp"], "a sweep's sample_token must be the FOLLOWING keyframe"
        assert nxt["prev"] and samples[nxt["prev"]]["timestamp"] < sd["timestamp"]
    for rec in tables.tables["map"]:
        assert (root / rec["filename"]).is_file()
        assert all(t in {lg["token"] for lg in tables.tables["log"]} for t in rec["log_tokens"])
    anns = tables.tables["sample_annotation"]
    inst = {i["token"]: i for i in tables.tables["instance"]}
    assert sum(i["nbr_annotations"] for i in inst.values()) == len(anns)
    assert {a["visibility_token"] for a in anns} <= {"1", "2", "3", "4"}
    assert any(a["num_lidar_pts"] > 0 for a in anns)


@pytest.mark.skipif(devkit_python() is None, reason="nuscenes-devkit not importable (see the module docstring)")
def test_official_devkit_loads_boxes_velocities_renders(root, scene, tmp_path):
    proc = subprocess.run([devkit_python(), str(CHECK), str(root), VERSION, str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    assert report["tables"]["sample_annotation"] > 0 and report["tables"]["map"] == 1
    offset = global_offset(scene)
    times = {make_token(SEED, "synth-0000", "sample", k): k / TINY.keyframe_hz for k in range(TINY.num_keyframes)}
    agent_of = {make_token(SEED, "synth-0000", "instance", f"agent-{i}"): i for i in range(len(scene.agents))}
    # Velocities: the devkit's centre differences over prev/next equal the agents' velocities.
    errors, moving_attrs = [], set()
    for ann in report["annotations"]:
        if ann["instance"] in agent_of and not np.isnan(ann["velocity"][0]):
            truth = scene.agent_velocity(agent_of[ann["instance"]], times[ann["sample"]])
            errors.append(np.linalg.norm(np.asarray(ann["velocity"]) - truth))
            moving_attrs.update(ann["attributes"])
        elif ann["instance"] not in agent_of and not np.isnan(ann["velocity"][0]):
            assert np.linalg.norm(ann["velocity"]) < 1e-6  # parked cars, barriers, cones stand still
    # (chord vs tangent on bends and one-sided differences at a track's ends make a few larger)
    assert len(errors) > 10 and np.median(errors) < 0.1 and np.percentile(errors, 90) < 0.5
    assert moving_attrs & {"vehicle.moving", "pedestrian.moving"}
    # Sweep boxes: the devkit interpolates between the previous keyframe and the sweep's (following) one.
    ann_by_token = {a["token"]: a for a in report["annotations"]}
    t0_us = min(s["timestamp"] for s in report["sweeps"]) - int(1e6 / TINY.camera_hz)
    sweep_err = []
    for sw in report["sweeps"]:
        t = (sw["timestamp"] - t0_us) * 1e-6
        for box in sw["boxes"]:
            inst = ann_by_token[box["token"]]["instance"]
            if inst in agent_of:
                x, y, _ = scene.agent_pose(agent_of[inst], t)
                sweep_err.append(np.hypot(box["center"][0] - x - offset[0], box["center"][1] - y - offset[1]))
    assert len(sweep_err) > 10 and np.median(sweep_err) < 0.1
    for channel, info in report["renders"].items():
        assert info["boxes"] > 0 and Path(info["path"]).stat().st_size > 10_000, channel
