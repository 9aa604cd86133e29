"""gem_node over DDS (issue 18, items 3, 4 and 6):

- one camera's stamps 125 ms off the others: no frame can form; the synchroniser's drops are counted per
  camera (``rejected.unsynchronised``), the camera is named with its offset, the pipeline says why;
- the query service refuses a world older than ``max_world_age`` with its age and the reason, and the
  output-freshness status goes WARN (latency above ``max_output_latency``) and ERROR (world too old);
- ``image_transport:=raw`` subscribes to ``/<channel>/image_raw`` (where ``gem-nuscenes-to-bag --raw-images``
  writes) and forecasts from sensor_msgs/Image; raw transport on ``.../compressed`` topics is refused at
  start-up.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from diagnostic_msgs.msg import DiagnosticStatus
from gem_msgs.srv import QueryOccupancy
from nav_msgs.msg import Path
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image

from gem_ros.conversions import ns_to_stamp, stamp_to_ns
from gem_tools.harness import (REPO, TINY_MODEL_ARGS, GraphProbe, NodeProcess, SyntheticCameras, diagnostic_values,
                             private_domain_id, ros_env)
from gem_ros.params import ParameterError, default_values, validate
from gem_ros.topics import CAMERA_NAMES
from gem_core.ingest.sync import NS, CameraSynchroniser

HALF = NS // 2
T0 = 500 * NS


def _status(probe: GraphProbe, name: str) -> DiagnosticStatus | None:
    msgs = probe.received["/diagnostics"]
    if not msgs:
        return None
    return next((s for s in msgs[-1].status if s.name == name), None)


def _wait_status(probe: GraphProbe, name: str, predicate, timeout: float = 20.0) -> DiagnosticStatus | None:
    ok = probe.wait_for(lambda: (s := _status(probe, name)) is not None and predicate(s), timeout)
    return _status(probe, name) if ok else None


def _first_plan(probe: GraphProbe, rig: SyntheticCameras, stamp: int, node: NodeProcess, publish=None) -> int:
    publish = publish or (lambda s: probe.publish_frame(rig, s))
    for k in range(14):  # a first frame may precede the CameraInfo match (best-effort sensor QoS)
        publish(stamp)
        stamp += HALF
        time.sleep(0.15)
        if k >= 4 and probe.wait_for(lambda: probe.count("/gem_node/plan") >= 1, 3.0 if k < 13 else 40.0):
            break
    assert probe.count("/gem_node/plan") >= 1, node.output()
    return stamp


@pytest.mark.parametrize("late_cam, offset_ms", [(5, 125), (0, -125), (2, 125)])
def test_synchroniser_names_the_camera_that_is_off(late_cam: int, offset_ms: int) -> None:
    sync = CameraSynchroniser(6, 0.05)
    for k in range(12):  # 2 Hz frames; each frame's six messages arrive one after another, as from a rig
        for cam in range(6):
            sync.add(cam, T0 + k * HALF + (offset_ms * 1_000_000 if cam == late_cam else 0), None)
            if k >= 2:  # mid-frame, a single attempt would blame the cameras already on the next frame
                assert sync.out_of_sync() == {late_cam: offset_ms * 1_000_000}, (k, cam, sync.offset_ns)
    assert sum(sync.unsynchronised.values()) > 0 and sync.unsynchronised[late_cam] > 0
    # a rig that fires 8 ms apart is in sync: frames form, nobody is blamed
    sync, frames = CameraSynchroniser(6, 0.05), 0
    for k in range(12):
        for cam in range(6):
            frames += sync.add(cam, T0 + k * HALF + cam * 8_000_000, None) is not None
            assert sync.out_of_sync() == {}
    assert frames == 12


def test_unsynchronised_camera_is_named_and_a_stale_world_is_refused() -> None:
    domain = private_domain_id()
    args = (*TINY_MODEL_ARGS, "-p", "diagnostics_period:=0.3", "-p", "max_world_age:=4.0",
            "-p", "max_output_latency:=0.001")
    with NodeProcess(domain, args) as node, GraphProbe(domain) as probe:
        probe.subscribe(Path, "/gem_node/plan")
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(40.0), node.output()
        rig = SyntheticCameras()
        probe.publish_camera_infos(rig, T0)
        time.sleep(0.3)
        stamp = _first_plan(probe, rig, T0, node)
        # fresh world: the query answers; latency above the (tiny) bound: the freshness status warns
        resp = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                          QueryOccupancy.Request(time_from_observation=1.0), 20.0)
        assert resp.success, resp.message
        fresh = _wait_status(probe, "gem_node: output freshness", lambda s: s.level == DiagnosticStatus.WARN)
        assert fresh is not None and "output latency" in fresh.message, _status(probe, "gem_node: output freshness")

        # cam_back_right's stamps run 125 ms late (sync_tolerance 50 ms): no frame forms any more.
        late = 125_000_000
        first_late = stamp
        for _ in range(24):
            probe.publish_frame(rig, stamp, images={5: rig.image_msg(5, stamp + late)})
            stamp += HALF
            time.sleep(0.2)
        # nothing forecast from unsynchronised frames (an inference started before may still have published)
        assert all(stamp_to_ns(m.header.stamp) < first_late for m in probe.received["/gem_node/plan"])
        cam = _wait_status(probe, "gem_node: camera cam_back_right", lambda s: "out of sync" in s.message)
        assert cam is not None, _status(probe, "gem_node: camera cam_back_right")
        assert cam.level == DiagnosticStatus.WARN and "+125 ms" in cam.message, cam
        values = {kv.key: kv.value for kv in cam.values}
        assert values["sync_offset_ms"] == "+125.0" and int(values["rejected.unsynchronised"]) > 0, values
        assert values["stale"] == "false"
        front = diagnostic_values(probe.received["/diagnostics"][-1], "gem_node: camera cam_front")
        assert front["sync_offset_ms"] == "+0.0", front  # the others are not blamed
        pipeline = _wait_status(probe, "gem_node: pipeline", lambda s: "no synchronised frame" in s.message)
        assert pipeline is not None and "cam_back_right stamps +125 ms off the others" in pipeline.message, \
            _status(probe, "gem_node: pipeline")
        pv = {kv.key: kv.value for kv in pipeline.values}
        assert int(pv["rejected.unsynchronised"]) > 0 and pv["stale_cameras"] == "", pv

        # the kept world is now older than max_world_age (4 s): refused with its age and the reason
        resp = probe.call(QueryOccupancy, "/gem_node/query_occupancy",
                          QueryOccupancy.Request(time_from_observation=1.0), 20.0)
        assert not resp.success
        assert "s old (max_world_age 4 s)" in resp.message and "cam_back_right +125 ms" in resp.message, resp.message
        old = _wait_status(probe, "gem_node: output freshness", lambda s: s.level == DiagnosticStatus.ERROR)
        assert old is not None and "max_world_age" in old.message, _status(probe, "gem_node: output freshness")
        assert node.proc.poll() is None and "Traceback" not in node.output(), node.output()


def _raw_image(rig: SyntheticCameras, cam: int, stamp_ns: int) -> Image:
    img = rig.base[cam]
    msg = Image(height=img.shape[0], width=img.shape[1], encoding="rgb8", is_bigendian=0, step=img.shape[1] * 3)
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = CAMERA_NAMES[cam]
    msg.data = img.tobytes()
    return msg


def test_raw_transport_subscribes_to_the_raw_topics() -> None:
    domain = private_domain_id()
    with NodeProcess(domain, (*TINY_MODEL_ARGS, "-p", "image_transport:=raw")) as node, GraphProbe(domain) as probe:
        probe.subscribe(Path, "/gem_node/plan")
        raw_pubs = [probe.node.create_publisher(Image, f"/{c}/image_raw", qos_profile_sensor_data)
                    for c in CAMERA_NAMES]
        deadline = time.monotonic() + 40.0
        while time.monotonic() < deadline and not all(p.get_subscription_count() for p in [*raw_pubs, probe.odom_pub]):
            time.sleep(0.05)
        assert all(p.get_subscription_count() for p in raw_pubs), node.output()
        assert not any(p.get_subscription_count() for p in probe.image_pubs)  # not the .../compressed topics
        rig = SyntheticCameras()
        probe.publish_camera_infos(rig, T0)
        time.sleep(0.3)

        def publish(stamp: int) -> None:
            probe.odom_pub.publish(rig.odom_msg(stamp))
            for cam, pub in enumerate(raw_pubs):
                probe.info_pubs[cam].publish(rig.info_msg(cam, stamp))
                pub.publish(_raw_image(rig, cam, stamp))

        _first_plan(probe, rig, T0, node, publish)
        assert "Traceback" not in node.output()


def test_topics_follow_the_transport_and_new_limits_are_checked() -> None:
    defaults = default_values()
    assert validate({**defaults, "image_transport": "raw"}).camera_topics == tuple(
        f"/{c}/image_raw" for c in CAMERA_NAMES)
    custom = [f"/rig/{c}/image" for c in CAMERA_NAMES]
    assert validate({**defaults, "image_transport": "raw", "camera_topics": custom}).camera_topics == tuple(custom)
    with pytest.raises(ParameterError, match="names raw image topics"):
        validate({**defaults, "camera_topics": [f"/{c}/image_raw" for c in CAMERA_NAMES]})
    for name in ("odom_max_speed", "odom_max_yaw_rate", "odom_max_position", "odom_relocalise_after",
                 "max_world_age", "max_output_latency"):
        with pytest.raises(ParameterError, match=name):
            validate({**defaults, name: 0.0})


def test_raw_transport_on_compressed_topics_is_refused_at_start() -> None:
    topics = "[" + ", ".join(f"/{c}/image_raw/compressed" for c in reversed(CAMERA_NAMES)) + "]"
    res = subprocess.run([sys.executable, "-m", "gem_ros.node", "--ros-args", "-p", "image_transport:=raw",
                          "-p", f"camera_topics:={topics}"], cwd=str(REPO), env=ros_env(private_domain_id()),
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1 and "parameter 'camera_topics' names compressed topics" in lines[0], res.stderr
    assert "'image_transport' is 'raw'" in lines[0]
