"""End to end on the real graph: synthetic camera frames + odometry into a gem_node subprocess; a cloud
for every horizon, a Path, the Gaussian world and markers come out; the query service answers at any t
inside the horizon (1.37 s, 2.9 s, by absolute stamp) and refuses times outside it and bad classes."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from gem_msgs.msg import GaussianWorld
from gem_msgs.srv import QueryOccupancy
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from gem_core.ingest.sync import NS
from gem_ros.conversions import ns_to_stamp, read_occupancy_cloud, stamp_to_ns
from gem_tools.harness import TINY_MODEL_ARGS, GraphProbe, NodeProcess, SyntheticCameras, private_domain_id

HORIZON_TOPICS = [f"/gem_node/occupancy/t{ms:04d}ms" for ms in (500, 1000, 1500, 2000, 2500, 3000)]
T0 = 1_000 * NS  # stamps start at 1000 s


@pytest.fixture(scope="module")
def running():
    """A node fed 6 keyframes (0.5 s apart): the last 5 make one full history -> at least one forecast."""
    domain = private_domain_id()
    # the queries below run long after the last frame: allow that world's age (max_world_age, tested in
    # tests/test_faults_odometry.py)
    node = NodeProcess(domain, (*TINY_MODEL_ARGS, "-p", "min_probability:=0.05", "-p", "max_world_age:=600.0"))
    probe = GraphProbe(domain)
    try:
        for topic in HORIZON_TOPICS:
            probe.subscribe(PointCloud2, topic)
        probe.subscribe(Path, "/gem_node/plan")
        probe.subscribe(GaussianWorld, "/gem_node/gaussians")
        probe.subscribe(MarkerArray, "/gem_node/gaussian_markers")
        assert probe.wait_for_inputs_matched(40.0), node.output()
        rig = SyntheticCameras()
        probe.publish_camera_infos(rig, T0)
        time.sleep(0.3)
        stamps = [T0 + k * NS // 2 for k in range(6)]
        for stamp in stamps:
            probe.publish_frame(rig, stamp)
            time.sleep(0.15)
        def has_last(topic: str) -> bool:
            return any(stamp_to_ns((m.markers[0] if isinstance(m, MarkerArray) else m).header.stamp) == stamps[-1]
                       for m in probe.received[topic])
        outputs = [*HORIZON_TOPICS, "/gem_node/plan", "/gem_node/gaussians", "/gem_node/gaussian_markers"]
        ok = probe.wait_for(lambda: all(has_last(t) for t in outputs), timeout=90.0)
        assert ok, f"outputs: { {t: probe.count(t) for t in probe.received} }\n{node.output()}"
        yield node, probe, stamps
    finally:
        probe.close()
        node.stop()


def test_cloud_for_every_horizon_and_plan(running):
    node, probe, stamps = running
    for topic in HORIZON_TOPICS:
        cloud = probe.received[topic][-1]
        assert cloud.header.frame_id == "base_link"
        assert stamp_to_ns(cloud.header.stamp) == stamps[-1]  # the observation stamp
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "label", "probability"]
        pts = read_occupancy_cloud(cloud)
        assert pts["xyz"].shape == (cloud.width, 3)
        if cloud.width:
            assert (pts["probability"] >= 0.05 - 1e-6).all() and (pts["label"] <= 16).all()
            assert (np.abs(pts["xyz"][:, :2]) <= 40).all()
    path = probe.received["/gem_node/plan"][-1]
    assert path.header.frame_id == "base_link" and stamp_to_ns(path.header.stamp) == stamps[-1]
    assert len(path.poses) == 7  # t = 0, 0.5, ..., 3.0 s
    assert path.poses[0].pose.position.x == 0.0 and path.poses[0].pose.position.y == 0.0
    world = probe.received["/gem_node/gaussians"][-1]
    assert world.num_gaussians == 256 and len(world.means) == 3 * 256 and len(world.class_probs) == 18 * 256
    assert world.horizon == pytest.approx(3.0)
    assert np.allclose(np.asarray(world.class_probs).reshape(256, 18).sum(-1), 1.0, atol=1e-4)
    markers = probe.received["/gem_node/gaussian_markers"][-1]
    spheres = [m for m in markers.markers if m.type == m.SPHERE]
    assert len(spheres) == 50  # max_markers


@pytest.mark.parametrize("t", [1.37, 2.9])
def test_query_inside_horizon(running, t):
    node, probe, stamps = running
    resp = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                      QueryOccupancy.Request(time_from_observation=t, min_probability=0.05), timeout=20.0)
    assert resp.success, resp.message
    assert resp.time_from_observation == pytest.approx(t)
    assert stamp_to_ns(resp.observation_stamp) == stamps[-1]
    assert stamp_to_ns(resp.stamp) == stamps[-1] + round(t * NS)
    assert resp.occupancy.header.frame_id == "base_link"
    assert resp.planned_pose.header.frame_id == "base_link"
    assert math.isfinite(resp.planned_pose.pose.position.x)


def test_query_by_absolute_stamp_matches_relative(running):
    node, probe, stamps = running
    rel = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                     QueryOccupancy.Request(time_from_observation=1.37, min_probability=0.05), timeout=20.0)
    ab = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                    QueryOccupancy.Request(use_absolute_stamp=True, stamp=ns_to_stamp(stamps[-1] + round(1.37 * NS)),
                                           min_probability=0.05), timeout=20.0)
    assert ab.success, ab.message
    assert ab.time_from_observation == pytest.approx(1.37)
    assert bytes(ab.occupancy.data) == bytes(rel.occupancy.data)
    assert ab.planned_pose.pose == rel.planned_pose.pose


@pytest.mark.parametrize("request_kwargs, reason", [
    ({"time_from_observation": 3.5}, "outside the forecast horizon"),
    ({"time_from_observation": -0.2}, "outside the forecast horizon"),
    ({"time_from_observation": 1.0, "classes": [4, 17]}, "bad class"),
])
def test_query_refused(running, request_kwargs, reason):
    node, probe, stamps = running
    resp = probe.call(QueryOccupancy, "/gem_node/query_occupancy", QueryOccupancy.Request(**request_kwargs),
                      timeout=20.0)
    assert resp.success is False
    assert reason in resp.message


def test_query_class_filter(running):
    node, probe, stamps = running
    resp = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                      QueryOccupancy.Request(time_from_observation=1.0, classes=[4, 11], min_probability=0.05),
                      timeout=20.0)
    assert resp.success, resp.message
    assert set(read_occupancy_cloud(resp.occupancy)["label"].tolist()) <= {4, 11}
