"""gem_node with a LiDAR over DDS (issue 20, part 4): a tiny randomly initialised SMALL_LIDAR with
``lidar_topic`` set; camera frames + odometry and a PointCloud2 (frame lidar_top, on /tf_static under base_link
as nuScenes mounts it) at each keyframe stamp.

- a forecast comes out, /diagnostics says the cloud was used (points and anchors of the last forecast > 0, the
  non-finite points counted) and that the network runs eager (a LiDAR model is not traced);
- the cloud reached the model: in the published ~/gaussians every in-grid point of the cloud, moved into
  base_link, has a Gaussian mean on it (μ_s at μ_t = 0, ego frame at the observation), the distinctive cluster
  among them; random anchors would leave metres between them;
- bad clouds (no x field, a point_step too short for z, a frame without a transform) are counted as
  ``rejected.bad_point_cloud`` / ``rejected.no_transform`` and the node keeps forecasting;
- with a camera-only model ``lidar_topic`` is unused: a start-up warning, no subscription.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from gem_msgs.msg import GaussianWorld
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import PointCloud2, PointField

from gem_core.ingest.sync import NS
from gem_core.ingest.tf_tree import planar_pose_matrix, transform_points
from gem_ros.conversions import ns_to_stamp, stamp_to_ns
from gem_tools.harness import (TINY_MODEL_ARGS, GraphProbe, NodeProcess, SyntheticCameras, diagnostic_values,
                               private_domain_id)

LIDAR = "/lidar_top/points"
T0 = 700 * NS
HALF = NS // 2
MOUNT_XYZ, MOUNT_YAW = (0.94, 0.0, 1.84), -math.pi / 2   # nuScenes LIDAR_TOP on base_link
# network_runtime: the node's default, torchscript, which a LiDAR-initialised model falls back from (checked)
NODE_ARGS = (*TINY_MODEL_ARGS, "-p", "preset:=SMALL_LIDAR", "-p", f"lidar_topic:={LIDAR}",
             "-p", "diagnostics_period:=0.3", "-p", "max_world_age:=600.0", "-p", "publish_markers:=false",
             "-p", "network_runtime:=torchscript")


def _mount() -> np.ndarray:
    m = planar_pose_matrix(MOUNT_XYZ[0], MOUNT_XYZ[1], MOUNT_YAW)
    m[2, 3] = MOUNT_XYZ[2]
    return m


def _cloud_points() -> tuple[np.ndarray, np.ndarray]:
    """(points [P, 3] in lidar_top, with NaN rows; the cluster's centre in lidar_top): a tight cluster of 12
    points 13 m to the lidar's left (ahead of the car) plus 20 scattered points, two of them NaN."""
    rng = np.random.default_rng(7)
    centre = np.array([-2.5, 13.0, -0.6])
    cluster = centre + rng.normal(0.0, 0.1, (12, 3))
    scattered = rng.uniform([-14, -14, -2.0], [14, 14, 2.0], (20, 3))
    scattered[[3, 11]] = np.nan
    return np.concatenate([cluster, scattered]).astype(np.float32), centre


def _cloud_msg(points: np.ndarray, stamp_ns: int, frame: str = "lidar_top", drop_x: bool = False,
               point_step: int = 16) -> PointCloud2:
    """x, y, z, intensity float32 (16 bytes a point); ``drop_x`` / a shorter ``point_step`` make it bad."""
    arr = np.zeros((len(points), 4), np.float32)
    arr[:, :3] = points
    names = ["y", "z", "intensity"] if drop_x else ["x", "y", "z", "intensity"]
    offsets = {"x": 0, "y": 4, "z": 8, "intensity": 12}
    msg = PointCloud2(height=1, width=len(points), is_bigendian=False, point_step=point_step,
                      row_step=point_step * len(points), is_dense=False,
                      fields=[PointField(name=n, offset=offsets[n], datatype=PointField.FLOAT32, count=1)
                              for n in names])
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame
    data = arr.tobytes()
    msg.data = data[:point_step * len(points)] if point_step < 16 else data
    return msg


def _tf_static(tf2_msgs):
    from geometry_msgs.msg import TransformStamped

    tr = TransformStamped()
    tr.header.frame_id, tr.child_frame_id = "base_link", "lidar_top"
    tr.header.stamp = ns_to_stamp(T0)
    tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z = MOUNT_XYZ
    tr.transform.rotation.z, tr.transform.rotation.w = math.sin(MOUNT_YAW / 2), math.cos(MOUNT_YAW / 2)
    return tf2_msgs.TFMessage(transforms=[tr])


def _diag(probe: GraphProbe) -> dict[str, str]:
    msgs = probe.received["/diagnostics"]
    return diagnostic_values(msgs[-1]) if msgs else {}


def test_the_cloud_starts_the_anchors_and_bad_clouds_are_counted() -> None:
    tf2_msgs = pytest.importorskip("tf2_msgs.msg")  # the cloud's frame comes from /tf_static
    domain = private_domain_id()
    with NodeProcess(domain, NODE_ARGS) as node, GraphProbe(domain) as probe:
        probe.subscribe(GaussianWorld, "/gem_node/gaussians")
        probe.subscribe_diagnostics()
        lidar_pub = probe.node.create_publisher(PointCloud2, LIDAR, qos_profile_sensor_data)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        tf_pub = probe.node.create_publisher(tf2_msgs.TFMessage, "/tf_static", latched)
        tf_pub.publish(_tf_static(tf2_msgs))
        assert probe.wait_for_inputs_matched(40.0), node.output()
        deadline = time.monotonic() + 20.0
        while lidar_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert lidar_pub.get_subscription_count() > 0, node.output()
        rig = SyntheticCameras()
        probe.publish_camera_infos(rig, T0)
        time.sleep(0.3)
        points, centre = _cloud_points()
        stamp = T0
        for k in range(14):  # a first frame may precede the CameraInfo match (best-effort sensor QoS)
            lidar_pub.publish(_cloud_msg(points, stamp))  # at the keyframe's stamp, just before its images
            probe.publish_frame(rig, stamp)
            stamp += HALF
            time.sleep(0.15)
            if k >= 4 and probe.wait_for(lambda: probe.count("/gem_node/gaussians") >= 1, 3.0 if k < 13 else 40.0):
                break
        assert probe.count("/gem_node/gaussians") >= 1, node.output()
        world = probe.received["/gem_node/gaussians"][-1]
        observed = stamp_to_ns(world.header.stamp)
        assert world.header.frame_id == "base_link"
        assert "TorchScript not used: the model starts its anchors at points (anchor_init 'lidar')" in node.output()

        diag = probe.wait_for(lambda: int(_diag(probe).get("lidar_points_last_forecast", 0) or 0) > 0, 10.0)
        values = _diag(probe)
        assert diag, values
        # best-effort sensor QoS may lose a cloud sent before the match settled: count what arrived
        received = int(values["lidar_clouds_received"])
        assert values["lidar_topic"] == LIDAR and 3 <= received <= k + 1, values
        assert values["lidar_points_last_forecast"] == "30" and values["lidar_anchors_last_forecast"] == "30", values
        assert int(values["lidar_points_non_finite"]) == 2 * received, values  # two NaN points in each cloud
        assert values["lidar_offset_ms_last_forecast"] == "+0.0", values
        assert values["network_runtime"] == "eager" and "anchor_init 'lidar'" in values["network_runtime_reason"], values

        # The cloud reached the model: the ego drives straight at 5 m/s and the cloud carries the keyframe's
        # stamp, so in the ego frame at the observation the points are where the mount puts them.
        means = np.asarray(world.means, np.float32).reshape(-1, 3)
        t_anchor = np.asarray(world.t_anchor, np.float32)
        finite = points[np.isfinite(points).all(1)]
        in_base = transform_points(_mount(), finite)
        gap = np.linalg.norm(in_base[:, None] - means[None], axis=-1).min(1)   # each point -> nearest Gaussian
        assert (gap < 0.05).all(), (observed, gap)
        cluster = transform_points(_mount(), centre[None])[0]
        nearest = np.argmin(np.linalg.norm(means - cluster, axis=1))
        assert np.linalg.norm(means[nearest] - cluster) < 1.0 and abs(t_anchor[nearest]) < 0.05
        # random (learned) anchors: Q = 256 over 80 x 80 x 6.4 m leaves metres between the cloud and them
        others = np.delete(means, np.linalg.norm(in_base[:, None] - means[None], axis=-1).argmin(1), axis=0)
        assert np.median(np.linalg.norm(in_base[:, None] - others[None], axis=-1).min(1)) > 1.0

        # bad clouds: counted, the node keeps forecasting
        for bad in (_cloud_msg(points, stamp, drop_x=True), _cloud_msg(points, stamp, point_step=8),
                    _cloud_msg(points, stamp, frame="velodyne")):
            lidar_pub.publish(bad)
            time.sleep(0.05)
        ok = probe.wait_for(lambda: int(_diag(probe).get("rejected.bad_point_cloud", 0)) >= 2
                            and int(_diag(probe).get("rejected.no_transform", 0)) >= 1, 10.0)
        assert ok, _diag(probe)
        before = probe.count("/gem_node/gaussians")
        for _ in range(3):
            lidar_pub.publish(_cloud_msg(points, stamp))
            probe.publish_frame(rig, stamp)
            stamp += HALF
            time.sleep(0.2)
        assert probe.wait_for(lambda: probe.count("/gem_node/gaussians") > before, 30.0), node.output()
        assert node.proc.poll() is None and "Traceback" not in node.output(), node.output()
        assert "rejected input from lidar: bad_point_cloud" in node.output()


def test_a_camera_only_model_does_not_subscribe_to_lidar_topic() -> None:
    domain = private_domain_id()
    args = (*TINY_MODEL_ARGS, "-p", f"lidar_topic:={LIDAR}", "-p", "network_runtime:=eager")
    with NodeProcess(domain, args) as node, GraphProbe(domain) as probe:
        assert probe.wait_for_inputs_matched(40.0), node.output()
        deadline = time.monotonic() + 20.0
        while "gem_node ready" not in node.output() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # discovery of a subscription created with the others would be done by now
        assert probe.node.count_subscribers(LIDAR) == 0
        out = node.output()
        assert f"parameter 'lidar_topic' ({LIDAR}) is unused: preset SMALL is camera-only" in out, out
        assert node.proc.poll() is None
