"""The clouds tell TF the truth: gem_node with the shipped model, fed the sample bag's first five keyframes,
publishes a 3 s forecast whose static voxels match the ground truth of the frame and stamp in its header
(base_link at the observation) better than any other keyframe's ground truth (the old clouds, drawn in the
ego frame at observation + 3 s, matched that later keyframe). The query service answers in the same frame,
and with output_frame odom (changed at run time) the same points arrive moved by the observation's pose."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from sensor_msgs.msg import PointCloud2

from gem_core.classes import DYNAMIC_CLASSES, FREE
from gem_core.config import OCC3D_GRID
from gem_msgs.srv import QueryOccupancy
from gem_ros.conversions import odometry_to_pose, read_occupancy_cloud, stamp_to_ns
from gem_ros.demo import points_to_labels, read_ground_truth
from gem_ros.harness import REPO, GraphProbe, NodeProcess, private_domain_id
from gem_ros.params import CAMERA_CHANNELS, shipped_checkpoint

BAG = REPO / "bags" / "sample" / "synth_sample"
CLOUD = "/gem_node/occupancy/t3000ms"
NS = 1_000_000_000
STATIC = np.array([c for c in range(FREE) if c not in DYNAMIC_CLASSES])

pytestmark = pytest.mark.skipif(not (BAG / "metadata.yaml").is_file() or shipped_checkpoint() is None,
                                reason="needs the sample bag (make sample) and the shipped model")


def read_inputs(bag: Path, until_ns: int) -> dict[str, list[tuple[int, bytes]]]:
    """Raw CDR of the camera images, camera infos and odometry of ``bag`` up to bag time ``until_ns``."""
    from rosbags.highlevel import AnyReader

    from bags.typestore import bag_typestore

    wanted = {f"/{c}/image_raw/compressed" for c in CAMERA_CHANNELS} | {f"/{c}/camera_info" for c in CAMERA_CHANNELS}
    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([bag], default_typestore=bag_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in wanted | {"/odom"}]
        for conn, t, raw in reader.messages(connections=conns):
            if t <= until_ns:
                out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


def static_iou(pred: np.ndarray, gt: np.ndarray) -> float:
    """IoU of the static-class occupied voxels of two dense label grids (every voxel)."""
    a, b = np.isin(pred, STATIC), np.isin(gt, STATIC)
    return float((a & b).sum() / max((a | b).sum(), 1))


def static_miou(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Occ3D's protocol on the static classes: the mean over the static classes present in ``gt`` of each class's
    IoU on the camera-visible voxels (``mask``). Dense [X, Y, Z] label grids."""
    ious = []
    for c in STATIC:
        a, b = (pred == c) & mask, (gt == c) & mask
        if b.any():
            ious.append((a & b).sum() / (a | b).sum())
    return float(np.mean(ious))


def feed_keyframes(probe: GraphProbe, inputs: dict, keyframes: list[int]) -> None:
    """Publish the bag's keyframes as a rig would: odometry around each, then CameraInfo + image per camera."""
    for cam, c in enumerate(CAMERA_CHANNELS):                        # K before the first image
        probe.info_pubs[cam].publish(inputs[f"/{c}/camera_info"][0][1])
    time.sleep(0.3)
    for stamp in keyframes:
        for t, raw in inputs["/odom"]:
            if stamp - NS // 2 < t <= stamp + NS // 4:               # the pose at (and just after) the frame
                probe.odom_pub.publish(raw)
        for cam, c in enumerate(CAMERA_CHANNELS):                   # as recorded: CameraInfo beside each image
            probe.info_pubs[cam].publish(dict(inputs[f"/{c}/camera_info"])[stamp])
            probe.image_pubs[cam].publish(dict(inputs[f"/{c}/image_raw/compressed"])[stamp])
            time.sleep(0.01)
        time.sleep(0.3)


@pytest.fixture(scope="module")
def forecast_run():
    truth = read_ground_truth(BAG)                                   # stamp -> (labels, mask), each in its own frame
    keyframes = sorted(truth)
    observation = keyframes[4]                                       # 2 s of history: keyframes 0..4
    inputs = read_inputs(BAG, observation + NS // 2)
    domain = private_domain_id()
    node = NodeProcess(domain, ("-p", "horizons:=[3.0]", "-p", "network_runtime:=eager", "-p", "num_threads:=2",
                                "-p", "publish_markers:=false", "-p", "publish_gaussians:=false"))
    probe = GraphProbe(domain)
    try:
        probe.subscribe(PointCloud2, CLOUD)
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(45.0), node.output()
        feed_keyframes(probe, inputs, keyframes[:5])
        odom = inputs["/odom"]
        ok = probe.wait_for(lambda: any(stamp_to_ns(m.header.stamp) == observation for m in probe.received[CLOUD]),
                            timeout=45.0)
        assert ok, f"no 3 s cloud of the observation {observation / NS:.3f} s\n{node.output()}"
        cloud = next(m for m in probe.received[CLOUD] if stamp_to_ns(m.header.stamp) == observation)
        pose = {t: raw for t, raw in odom}[observation]
        yield node, probe, cloud, truth, observation, pose
    finally:
        probe.close()
        node.stop()


def test_forecast_cloud_matches_the_ground_truth_of_its_header(forecast_run):
    node, probe, cloud, truth, observation, _ = forecast_run
    assert cloud.header.frame_id == "base_link"
    pts = read_occupancy_cloud(cloud)
    pred = points_to_labels(pts["xyz"], pts["label"], OCC3D_GRID)
    scores = {stamp: static_miou(pred, labels, mask) for stamp, (labels, mask) in truth.items()}
    best = max(scores, key=scores.get)
    table = ", ".join(f"{(s - observation) / NS:+.1f}s={v:.3f}" for s, v in sorted(scores.items()))
    print("static mIoU of the 3 s cloud against each keyframe (time relative to the header stamp):", table)
    assert best == observation, f"static mIoU per keyframe (relative to the header stamp): {table}"
    # The sample scene repeats along its straight road, so the frame ego-travel later also shares a lot; the
    # static voxels over the whole grid (visible or not) tell the two apart: measured 0.316 (header) vs 0.301
    # (+3 s) for these clouds, 0.281 vs 0.321 for the old clouds drawn in the ego frame at observation + 3 s.
    later = observation + 3 * NS
    occupied = {s: static_iou(pred, truth[s][0]) for s in (observation, later)}
    assert occupied[observation] > occupied[later], (occupied, table)


def test_query_and_odom_output_frame(forecast_run):
    node, probe, cloud, truth, observation, pose_raw = forecast_run
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message

    query = QueryOccupancy.Request(time_from_observation=3.0)
    base = probe.call(QueryOccupancy, "/gem_node/query_occupancy", query, timeout=30.0)
    assert base.success, base.message
    assert base.occupancy.header.frame_id == "base_link"
    assert stamp_to_ns(base.occupancy.header.stamp) == observation
    assert bytes(base.occupancy.data) == bytes(cloud.data)           # the same forecast as the topic
    value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="odom")
    res = probe.call(SetParameters, "/gem_node/set_parameters",
                     SetParameters.Request(parameters=[ParameterMsg(name="output_frame", value=value)]), timeout=20.0)
    assert res.results[0].successful, res.results[0].reason
    odom = probe.call(QueryOccupancy, "/gem_node/query_occupancy", query, timeout=30.0)
    assert odom.success and odom.occupancy.header.frame_id == "odom"
    assert stamp_to_ns(odom.occupancy.header.stamp) == observation
    pose = odometry_to_pose(deserialize_message(pose_raw, Odometry))  # base_link -> odom at the observation
    a, b = read_occupancy_cloud(base.occupancy)["xyz"], read_occupancy_cloud(odom.occupancy)["xyz"]
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(b, a @ pose[:3, :3].T + pose[:3, 3], atol=1e-3)


def test_loaded_checkpoint_in_log_and_diagnostics(forecast_run):
    import hashlib

    from gem_ros.harness import diagnostic_values

    node, probe, *_ = forecast_run
    shipped = shipped_checkpoint()
    digest = hashlib.sha256(shipped.read_bytes()).hexdigest()
    assert probe.wait_for(lambda: bool(probe.received["/diagnostics"]), 20.0)
    values = diagnostic_values(probe.received["/diagnostics"][-1])
    assert values["checkpoint"] == str(shipped) and values["checkpoint_sha256"] == digest, values
    assert values["model_card"].endswith("Model card: `gem_small_synth.pt`"), values
    assert f"gem_node checkpoint: {shipped} (sha256 {digest[:16]})" in node.output()


def test_ctrl_c_during_an_inference_exits_cleanly():
    """SIGINT while the node is still splatting the later horizons (the first cloud is out): exit 0 and no
    "[ERROR] inference failed: RCLError ... context is invalid" (what a publish after rclpy's shutdown gave)."""
    import signal

    keyframes = sorted(read_ground_truth(BAG))
    inputs = read_inputs(BAG, keyframes[4] + NS // 2)
    domain = private_domain_id()
    node = NodeProcess(domain, ("-p", "network_runtime:=eager", "-p", "publish_markers:=false",
                                "-p", "publish_gaussians:=false"))
    probe = GraphProbe(domain)
    try:
        first = "/gem_node/occupancy/t0500ms"
        probe.subscribe(PointCloud2, first)
        probe.subscribe(PointCloud2, CLOUD)
        assert probe.wait_for_inputs_matched(45.0), node.output()
        feed_keyframes(probe, inputs, keyframes[:5])
        assert probe.wait_for(lambda: probe.count(first) > 0, 45.0), node.output()
        node.proc.send_signal(signal.SIGINT)
        assert node.wait(timeout=20.0) == 0, node.output()[-3000:]
        out = node.output()
        assert "[ERROR]" not in out and "Traceback" not in out, out[-3000:]
    finally:
        probe.close()
        node.stop()
