"""One streaming path: the sample bag replayed into a live gem_node (real rclpy graph over DDS, private
ROS_DOMAIN_ID, localhost; ``gem-replay`` at the bag's rate) and the same bag through ``gem-bag-infer``
(:func:`bags.infer.run_inference`, no DDS) give the same forecasts: the same occupied voxels, labels and
probabilities at every horizon, the same plan (K + 1 poses with yaw, every pose stamped at the observation)
and the same Gaussian world.

Both run the same model (the test harness's tiny SMALL: 256 Gaussians, 64 x 112 images, seed-0 weights,
float32 encoder run by ONNX Runtime (the default where a CPU has no AMX, so that every machine runs it in a
live node once), eager, torch splat, one thread, the node's default splat approximation ``splat_min_alpha``
0.05, passed to gem-bag-infer as ``--splat-min-alpha``) through :class:`gem_core.streaming.StreamingEngine` and the same ingestion policy
(:class:`gem_core.ingest.feed.KeyframeFeed`). Replay timing decides only which
keyframes the live node gets to forecast (it skips a keyframe when the previous inference is still running,
INFERENCE_BUSY), not which frames are keyframes: so the node's forecasts are matched to the offline ones by
observation stamp, every live observation must be one the offline tool forecast too, and at least half of
the offline keyframes must have a live twin. For matched stamps the numbers must be equal, bit for bit: the
same code on the same inputs (measured: 12 of the 13 keyframes forecast live, every voxel, probability, plan
pose and Gaussian mean identical).
"""

from __future__ import annotations

import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from rosbags.highlevel import AnyReader

from bags import messages as m
from bags.infer import InferOptions, run_inference
from bags.topics import GEM_GAUSSIANS_TOPIC, GEM_PLAN_TOPIC, gem_occupancy_topic
from bags.typestore import bag_typestore
from gem_core.config import SMALL, GridConfig
from gem_core.streaming import StreamingEngine
from gem_ros.conversions import read_occupancy_cloud, stamp_to_ns
from gem_ros.params import NodeParams
from gem_core.config import FORECAST_HORIZONS as HORIZONS
from gem_tools.demo import Recorder, replay_topics
from gem_tools.harness import REPO, TINY_MODEL_ARGS, NodeProcess, private_domain_id, ros_env

BAG = REPO / "bags" / "sample" / "synth_sample"
MIN_PROBABILITY = 0.05
# the model and grid TINY_MODEL_ARGS give the node (model_num_gaussians, model_image_size, output_grid, splat_backend)
TINY_CFG = replace(SMALL, num_gaussians=256, image_size=(64, 112))
TINY_GRID = GridConfig(x_range=(-16.0, 16.0), y_range=(-16.0, 16.0), z_range=(-1.0, 5.4), voxel_size=0.8)
NODE_ARGS = (*TINY_MODEL_ARGS, "-p", "encoder_precision:=float32", "-p", "network_runtime:=eager",
             "-p", "encoder_runtime:=onnxruntime",
             "-p", f"min_probability:={MIN_PROBABILITY}", "-p", "publish_markers:=false",
             "-p", "max_world_age:=600.0")

pytestmark = pytest.mark.skipif(not (BAG / "metadata.yaml").is_file(),
                                reason="needs the sample bag (make sample: python -m bags.make_sample)")


def offline_forecasts(out: Path, cfg=TINY_CFG) -> dict[int, dict]:
    """gem-bag-infer's forecasts of the sample bag, by observation stamp: clouds per horizon, plan, world."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the node (num_threads:=1): the same reduction order in every kernel
    try:
        engine = StreamingEngine.load(cfg, "", "cpu", "float32", grid=TINY_GRID, splat_backend="torch",
                                      encoder_runtime="onnxruntime")
        # the node's default splat approximation (splat_min_alpha 0.05), given to gem-bag-infer too
        opts = InferOptions(HORIZONS, MIN_PROBABILITY, progress=False, score=False,
                            splat_min_alpha=NodeParams.splat_min_alpha)
        _, count, _ = run_inference(BAG, out, engine, opts)
    finally:
        torch.set_num_threads(threads)
    assert count >= 10, f"gem-bag-infer made {count} forecasts of the sample bag"
    found: dict[int, dict] = {}
    with AnyReader([out / f"{BAG.name}_gem"], default_typestore=bag_typestore()) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            entry = found.setdefault(m.stamp_to_ns(msg.header.stamp), {})
            if conn.topic == GEM_PLAN_TOPIC:
                entry["plan"] = plan_arrays(msg.poses, lambda p: m.stamp_to_ns(p.header.stamp))
            elif conn.topic == GEM_GAUSSIANS_TOPIC:
                entry["means"] = m.parse_gaussian_world(msg)["means"]
            else:
                pts = m.parse_pointcloud2(msg)
                xyz = np.stack([pts["x"], pts["y"], pts["z"]], 1)
                entry[conn.topic] = sorted_voxels(xyz, pts["label"], pts["probability"])
    return found


def live_forecasts(rec: Recorder) -> dict[int, dict]:
    """The node's forecasts as the recorder received them, by observation stamp (the same layout)."""
    found: dict[int, dict] = {}
    with rec.lock:
        messages = {t: list(v) for t, v in rec.messages.items()}
    for h, topic in rec.cloud_topics.items():
        for msg in messages[topic]:
            cloud = read_occupancy_cloud(msg)
            found.setdefault(stamp_to_ns(msg.header.stamp), {})[gem_occupancy_topic(h)] = sorted_voxels(
                cloud["xyz"], cloud["label"], cloud["probability"])
    for msg in messages[rec.plan_topic]:
        found.setdefault(stamp_to_ns(msg.header.stamp), {})["plan"] = plan_arrays(
            msg.poses, lambda p: stamp_to_ns(p.header.stamp))
    for msg in messages[rec.world_topic]:
        means = np.asarray(msg.means, dtype=np.float32).reshape(-1, 3)
        found.setdefault(stamp_to_ns(msg.header.stamp), {})["means"] = means
    return found


def sorted_voxels(xyz: np.ndarray, labels: np.ndarray, prob: np.ndarray) -> tuple[np.ndarray, ...]:
    """(centres [P, 3], labels [P], probability [P]) in lexicographic order of the centres."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    order = np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))
    return xyz[order], np.asarray(labels, dtype=np.int64)[order], np.asarray(prob, dtype=np.float32)[order]


def plan_arrays(poses, stamp_of) -> tuple[np.ndarray, np.ndarray]:
    """([K + 1, 4] (x, y, z, yaw), [K + 1] stamps ns) of a Path's poses."""
    rows = [[p.pose.position.x, p.pose.position.y, p.pose.position.z,
             2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w)] for p in poses]
    return np.array(rows), np.array([stamp_of(p) for p in poses], dtype=np.int64)


def replay_into_node(out: Path, node_args: tuple[str, ...], cfg=TINY_CFG):
    """(offline forecasts, live forecasts, the node): the sample bag through gem-bag-infer and replayed into a
    gem_node started with ``node_args``."""
    domain = private_domain_id()
    node = NodeProcess(domain, node_args)
    rec = replay = None
    try:
        offline = offline_forecasts(out, cfg)  # while the node starts
        rec = Recorder(domain)
        deadline = time.monotonic() + 40.0
        while not rec.client.service_is_ready() or not rec.node.count_publishers(rec.plan_topic):
            assert node.proc.poll() is None and time.monotonic() < deadline, node.output()
            time.sleep(0.1)
        rec.prime_camera_info(BAG)  # as the demo: the node may use the bag's first frame, as gem-bag-infer does
        # --delay: discovery time before the first message; a node that misses the bag's first frames starts its
        # keyframes on another phase of the 12 Hz cameras (measured: 1.5 s was not always enough with two test
        # workers on two cores)
        replay = subprocess.Popen([sys.executable, "-m", "bags.replay", str(BAG), "--reliable", "--delay", "4.0",
                                   "--topics", *replay_topics(BAG)], cwd=str(REPO), env=ros_env(domain),
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        replay_out, _ = replay.communicate(timeout=60.0)
        assert replay.returncode == 0, replay_out
        last, since = rec.count(rec.plan_topic), time.monotonic()
        while time.monotonic() - since < 2.0:  # the node may still be inferring on the last keyframes
            time.sleep(0.1)
            if rec.count(rec.plan_topic) != last:
                last, since = rec.count(rec.plan_topic), time.monotonic()
        live = live_forecasts(rec)
        yield offline, live, node
    finally:
        if replay is not None and replay.poll() is None:
            replay.kill()
        if rec is not None:
            rec.close()
        node.stop()


@pytest.fixture(scope="module")
def both(tmp_path_factory: pytest.TempPathFactory):
    yield from replay_into_node(tmp_path_factory.mktemp("infer"), NODE_ARGS)


def test_live_node_forecasts_the_keyframes_gem_bag_infer_forecasts(both) -> None:
    offline, live, node = both
    assert live, f"the node made no forecast of the replayed bag\n{node.output()[-3000:]}"
    assert set(live) <= set(offline), (f"live observations {sorted(set(live) - set(offline))} are no keyframe of "
                                       f"gem-bag-infer's {sorted(offline)}")
    assert len(live) >= len(offline) // 2, f"only {len(live)} of {len(offline)} keyframes forecast live"


def test_same_occupancy_at_every_horizon(both) -> None:
    offline, live, _ = both
    voxels = 0
    for stamp, got in live.items():
        for h in HORIZONS:
            topic = gem_occupancy_topic(h)
            (xyz_l, lab_l, p_l), (xyz_o, lab_o, p_o) = got[topic], offline[stamp][topic]
            assert xyz_l.shape == xyz_o.shape, f"{stamp}: {topic} has {len(xyz_l)} voxels live, {len(xyz_o)} offline"
            np.testing.assert_array_equal(xyz_l, xyz_o)
            np.testing.assert_array_equal(lab_l, lab_o)
            np.testing.assert_array_equal(p_l, p_o)
            voxels += len(xyz_l)
    assert voxels > 0  # the comparison compared something: occupied voxels at min_probability 0.05


def test_same_plan_poses_yaw_and_stamps(both) -> None:
    offline, live, _ = both
    for stamp, got in live.items():
        (poses_l, stamps_l), (poses_o, stamps_o) = got["plan"], offline[stamp]["plan"]
        assert poses_l.shape == poses_o.shape == (TINY_CFG.num_waypoints + 1, 4)
        assert (stamps_l == stamp).all() and (stamps_o == stamp).all()  # every pose at the observation
        assert poses_l[0, :3].tolist() == [0.0, 0.0, 0.0]  # t = 0: the ego itself
        np.testing.assert_array_equal(poses_l, poses_o)


def test_same_gaussian_world(both) -> None:
    offline, live, _ = both
    for stamp, got in live.items():
        np.testing.assert_array_equal(got["means"], offline[stamp]["means"])


def test_a_lidar_model_gets_the_same_clouds_live_and_offline(tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    """A LiDAR-initialised model (tiny SMALL_LIDAR; the node with lidar_topic:=/lidar_top/points) takes the same
    cloud per keyframe live and offline: the same nearest-cloud rule (gem_core.ingest.feed), so the same
    Gaussian world and plan at every stamp both forecast, and the offline tool used the bag's clouds."""
    from gem_core.config import SMALL_LIDAR

    cfg = replace(SMALL_LIDAR, num_gaussians=256, image_size=(64, 112))
    args = (*NODE_ARGS, "-p", "preset:=SMALL_LIDAR", "-p", "lidar_topic:=/lidar_top/points")
    runs = replay_into_node(tmp_path, args, cfg)
    offline, live, node = next(runs)
    try:
        err = capfd.readouterr().err
        assert f": {len(offline)} of {len(offline)} forecasts started their anchors at /lidar_top/points" in err, err
        assert live and set(live) <= set(offline), (sorted(live), sorted(offline), node.output()[-3000:])
        assert len(live) >= len(offline) // 2, f"only {len(live)} of {len(offline)} keyframes forecast live"
        for stamp, got in live.items():
            np.testing.assert_array_equal(got["means"], offline[stamp]["means"])
            np.testing.assert_array_equal(got["plan"][0], offline[stamp]["plan"][0])
        assert "Traceback" not in node.output()
    finally:
        runs.close()
