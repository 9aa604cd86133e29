"""The clouds tell TF the truth: gem_node with the shipped model, fed the sample bag's keyframes, publishes 3 s
forecasts whose static voxels match the ground truth of the frame and stamp in their header (base_link at the
observation) better than any other keyframe's ground truth (the old clouds, in the ego frame at observation +
3 s, did not). The query service answers in the same frame, and with output_frame odom (changed at run time)
the same points arrive moved by the observation's pose. The loaded checkpoint is reported; Ctrl-C during an
inference is clean."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from sensor_msgs.msg import PointCloud2

from gem_core.ingest.sync import NS
from gem_core.classes import DYNAMIC_CLASSES, FREE
from gem_core.config import OCC3D_GRID
from gem_core.data.occ3d import dense_labels
from gem_msgs.srv import QueryOccupancy
from gem_ros.conversions import odometry_to_pose, read_occupancy_cloud, stamp_to_ns
from gem_tools.demo import read_ground_truth
from gem_tools.harness import REPO, GraphProbe, NodeProcess, private_domain_id
from gem_ros.params import shipped_checkpoint
from gem_ros.topics import CAMERA_NAMES

BAG = REPO / "bags" / "sample" / "synth_sample"
CLOUD = "/gem_node/occupancy/t3000ms"
STATIC = np.array([c for c in range(FREE) if c not in DYNAMIC_CLASSES])

pytestmark = pytest.mark.skipif(not (BAG / "metadata.yaml").is_file() or shipped_checkpoint() is None,
                                reason="needs the sample bag (make sample) and the shipped model")


def read_inputs(bag: Path, until_ns: int) -> dict[str, list[tuple[int, bytes]]]:
    """Raw CDR of the camera images, camera infos and odometry of ``bag`` up to bag time ``until_ns``."""
    from rosbags.highlevel import AnyReader

    from bags.typestore import bag_typestore

    wanted = {f"/{c}/image_raw/compressed" for c in CAMERA_NAMES} | {f"/{c}/camera_info" for c in CAMERA_NAMES}
    out: dict[str, list[tuple[int, bytes]]] = {}
    with AnyReader([bag], default_typestore=bag_typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in wanted | {"/odom"}]
        for conn, t, raw in reader.messages(connections=conns):
            if t <= until_ns:
                out.setdefault(conn.topic, []).append((t, bytes(raw)))
    return out


def static_miou(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> float:
    """Occ3D's protocol on the static classes: the mean over the static classes present in ``gt`` of each class's
    IoU on the camera-visible voxels (``mask``). Dense [X, Y, Z] label grids."""
    ious = []
    for c in STATIC:
        a, b = (pred == c) & mask, (gt == c) & mask
        if b.any():
            ious.append((a & b).sum() / (a | b).sum())
    return float(np.mean(ious))


def publish_keyframe(probe: GraphProbe, inputs: dict, stamp: int) -> None:
    """Publish one bag keyframe as a rig would: odometry around it, then CameraInfo + image per camera."""
    for t, raw in inputs["/odom"]:
        if stamp - NS // 2 < t <= stamp + NS // 4:                   # the pose at (and just after) the frame
            probe.odom_pub.publish(raw)
    for cam, c in enumerate(CAMERA_NAMES):                       # as recorded: CameraInfo beside each image
        probe.info_pubs[cam].publish(dict(inputs[f"/{c}/camera_info"])[stamp])
        probe.image_pubs[cam].publish(dict(inputs[f"/{c}/image_raw/compressed"])[stamp])
        time.sleep(0.03)  # six large best-effort images back to back can overrun Fast DDS's shared memory


def feed_keyframes(probe: GraphProbe, inputs: dict, keyframes: list[int]) -> None:
    """Publish the bag's keyframes 0.3 s apart (wall clock), CameraInfo first."""
    for _ in range(3):  # K before the first image, a few times: best effort, and discovery may still be settling
        for cam, c in enumerate(CAMERA_NAMES):
            probe.info_pubs[cam].publish(inputs[f"/{c}/camera_info"][0][1])
        time.sleep(0.2)
    for stamp in keyframes:
        publish_keyframe(probe, inputs, stamp)
        time.sleep(0.3)


def has_cloud(probe: GraphProbe, stamp: int) -> bool:
    return any(stamp_to_ns(m.header.stamp) == stamp for m in probe.received[CLOUD])


@pytest.fixture(scope="module")
def forecast_run():
    """The node forecasts five observations (keyframes 4..8, each with its 2 s history); returns their 3 s clouds."""
    truth = read_ground_truth(BAG)                                   # stamp -> (labels, mask), each in its own frame
    keyframes = sorted(truth)
    observations = keyframes[4:9]
    inputs = read_inputs(BAG, observations[-1] + NS // 2)
    domain = private_domain_id()
    # float32 encoder: the same numbers on CPUs with and without AMX (measured margins are small, see below)
    node = NodeProcess(domain, ("-p", "horizons:=[3.0]", "-p", "network_runtime:=eager", "-p", "num_threads:=2",
                                "-p", "encoder_precision:=float32", "-p", "publish_markers:=false",
                                "-p", "publish_gaussians:=false",
                                # the queries below come after all five forecasts; on a loaded machine that can be
                                # more than the default 5 s after the last input (staleness: test_ros_faults.py)
                                "-p", "max_world_age:=120.0"))
    probe = GraphProbe(domain)
    try:
        probe.subscribe(PointCloud2, CLOUD)
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(45.0), node.output()
        feed_keyframes(probe, inputs, keyframes[:4])
        for stamp in observations:      # the next keyframe only once this one's forecast is out (no busy drops)
            publish_keyframe(probe, inputs, stamp)
            assert probe.wait_for(lambda: has_cloud(probe, stamp), 30.0), \
                f"no 3 s cloud of the observation {stamp / NS:.3f} s\n{node.output()}"
        clouds = {stamp_to_ns(m.header.stamp): m for m in probe.received[CLOUD]}
        pose = {t: raw for t, raw in inputs["/odom"]}[observations[-1]]
        yield node, probe, {s: clouds[s] for s in observations}, truth, pose
    finally:
        probe.close()
        node.stop()


def test_forecast_cloud_matches_the_ground_truth_of_its_header(forecast_run):
    """Each 3 s cloud scored against the ground truth k keyframes from its header stamp (k = -4 ... +6, every
    offset all five observations have), averaged over the five: offset 0 must be the best. One observation
    alone is too noisy on this scene, whose straight road repeats every few metres, for a model this small.
    Measured (2026-12-16, stage-4 model): 0.231 at offset 0, 0.227 at -0.5 s, 0.147 at +3 s; the clouds of the
    previous node (ego frame at observation + 3 s) peaked at -2.0 s (0.230) and scored 0.210 at offset 0.
    Stage-5 model (2026-12-18): 0.523 at offset 0, 0.500 at -0.5 s, 0.454 at +0.5 s, 0.288 at +3 s. (A whole-grid
    check, invisible voxels included, was dropped with that model: it predicts nothing where no camera sees, so
    the unobservable volume decided it.)"""
    node, probe, clouds, truth, _ = forecast_run
    offsets = range(-4, 7)                                          # keyframes (0.5 s) from the header stamp
    masked = {k: [] for k in offsets}
    for stamp, cloud in clouds.items():
        assert cloud.header.frame_id == "base_link"
        pts = read_occupancy_cloud(cloud)
        pred = dense_labels(pts["xyz"], pts["label"], OCC3D_GRID)
        for k in offsets:
            labels, mask = truth[stamp + k * NS // 2]
            masked[k].append(static_miou(pred, labels, mask))
    score = {k: float(np.mean(v)) for k, v in masked.items()}
    table = ", ".join(f"{k * 0.5:+.1f}s={v:.3f}" for k, v in score.items())
    print("static mIoU (camera-visible) of the 3 s clouds against the keyframe k from their header:", table)
    assert max(score, key=score.get) == 0, f"static mIoU per offset from the header stamp: {table}"
    # ... and by a clear margin over the ego frame 3 s later, where the old clouds' points were
    assert score[0] > score[6] + 0.05, f"static mIoU per offset from the header stamp: {table}"


def test_query_and_odom_output_frame(forecast_run):
    node, probe, clouds, truth, pose_raw = forecast_run
    observation = max(clouds)
    cloud = clouds[observation]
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

    from gem_tools.harness import diagnostic_values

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
    # the queries below come long after the last frame on purpose: lift the stale-world refusal
    node = NodeProcess(domain, ("-p", "network_runtime:=eager", "-p", "publish_markers:=false",
                                "-p", "publish_gaussians:=false", "-p", "max_world_age:=600.0"))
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
