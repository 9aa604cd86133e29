"""Bad input on the real graph never crashes gem_node and is counted by reason in /diagnostics:
undecodable JPEG, wrong format, wrong size, out-of-order stamps, NaN odometry, a camera that stops
(named as stale; no inference meanwhile), time jumping backwards (history reset)."""

from __future__ import annotations

import time

import numpy as np
from nav_msgs.msg import Path

from gem_core.backbone import encoder_inference_dtype
from gem_ros.harness import (TINY_MODEL_ARGS, GraphProbe, NodeProcess, SyntheticCameras, diagnostic_values,
                             private_domain_id)

NS = 1_000_000_000
T0 = 500 * NS
HALF = NS // 2


def _latest_diag(probe: GraphProbe, name: str = "gem_node: pipeline") -> dict[str, str]:
    msgs = probe.received["/diagnostics"]
    return diagnostic_values(msgs[-1], name) if msgs else {}


def _wait_diag(probe: GraphProbe, predicate, timeout: float = 20.0) -> dict[str, str]:
    probe.wait_for(lambda: bool(probe.received["/diagnostics"]) and predicate(_latest_diag(probe)), timeout)
    return _latest_diag(probe)


def test_faults_are_counted_and_the_node_survives():
    domain = private_domain_id()
    args = (*TINY_MODEL_ARGS, "-p", "diagnostics_period:=0.3", "-p", "camera_timeout:=0.8")
    with NodeProcess(domain, args) as node, GraphProbe(domain) as probe:
        probe.subscribe(Path, "/gem_node/plan")
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(40.0), node.output()
        rig = SyntheticCameras()
        probe.publish_camera_infos(rig, T0)
        time.sleep(0.3)
        stamp = T0
        # A full history (5 keyframes) -> one forecast. A first frame may arrive before DDS has matched every
        # CameraInfo reader (best-effort sensor QoS, on a loaded machine): then it is rejected (no_camera_info)
        # and later frames complete the history.
        for k in range(12):
            probe.publish_frame(rig, stamp)
            stamp += HALF
            time.sleep(0.15)
            if k >= 4 and probe.wait_for(lambda: probe.count("/gem_node/plan") >= 1, 5.0 if k < 11 else 90.0):
                break
        assert probe.count("/gem_node/plan") >= 1, node.output()
        # lazy_publishing (default): nobody subscribes to the clouds, ~/gaussians or the markers -> only the plan.
        diag = _wait_diag(probe, lambda d: d.get("last_outputs", "") != "")
        assert diag["last_outputs"] == "plan", diag
        # encoder_precision: auto (default) -> bfloat16 exactly where this CPU has AMX, reported as such.
        expected = str(encoder_inference_dtype("auto", "cpu")).removeprefix("torch.")
        assert diag["encoder_dtype"] == expected, diag
        # python_switch_interval (default 0.1 ms) is applied by gem_node's main to its process.
        assert float(diag["python_switch_interval_s"]) == 0.0001, diag
        # network_runtime: torchscript (default): the traced graphs passed their check against eager.
        assert diag["network_runtime"] == "torchscript", diag
        # memory_trim_every: 1 (default): freed heap handed back after every inference, timed as a stage.
        assert "trim=" in diag["last_stage_ms"], diag

        # Undecodable JPEG, unknown format, wrong size: each on one camera of one keyframe.
        probe.publish_frame(rig, stamp, images={0: rig.image_msg(0, stamp, data=b"\xff\xd8 not a jpeg")})
        stamp += HALF
        time.sleep(0.2)
        probe.publish_frame(rig, stamp, images={1: rig.image_msg(1, stamp, fmt="tiff")})
        stamp += HALF
        time.sleep(0.2)
        probe.publish_frame(rig, stamp, images={2: rig.image_msg(2, stamp, data=rig.jpeg(2, stamp, size=(40, 60)))})
        time.sleep(0.2)
        # Out of order (0.3 s older than that camera's last message), NaN odometry.
        probe.image_pubs[3].publish(rig.image_msg(3, stamp - 3 * NS // 10))
        bad = rig.odom_msg(stamp + NS // 10)
        bad.pose.pose.position.x = float("nan")
        probe.odom_pub.publish(bad)
        stamp += HALF
        diag = _wait_diag(probe, lambda d: all(int(d.get(f"rejected.{r}", 0)) >= 1 for r in (
            "undecodable_image", "bad_encoding", "bad_size", "out_of_order", "odom_non_finite")))
        for reason in ("undecodable_image", "bad_encoding", "bad_size", "out_of_order", "odom_non_finite"):
            assert int(diag.get(f"rejected.{reason}", 0)) >= 1, (reason, diag, node.output())
        cam0 = diagnostic_values(probe.received["/diagnostics"][-1], "gem_node: camera cam_front")
        assert int(cam0.get("rejected.undecodable_image", 0)) >= 1, cam0

        # Good frames again: inference resumes.
        plans = probe.count("/gem_node/plan")
        for _ in range(5):
            probe.publish_frame(rig, stamp)
            stamp += HALF
            time.sleep(0.15)
        assert probe.wait_for(lambda: probe.count("/gem_node/plan") > plans, 60.0), node.output()

        # cam_back_right stops publishing: named stale, no inference meanwhile.
        def publish_without_cam5(seconds: float) -> None:
            nonlocal stamp
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                probe.publish_frame(rig, stamp, skip=(5,))
                stamp += HALF
                time.sleep(0.2)
        publish_without_cam5(1.5)
        diag = _wait_diag(probe, lambda d: "cam_back_right" in d.get("stale_cameras", ""))
        assert diag.get("stale_cameras") == "cam_back_right", diag
        time.sleep(2.0)  # an inference started before the camera stopped may still publish
        plans = probe.count("/gem_node/plan")
        publish_without_cam5(1.5)
        assert probe.count("/gem_node/plan") == plans
        status = [s for s in probe.received["/diagnostics"][-1].status if s.name == "gem_node: pipeline"][0]
        assert "cam_back_right" in status.message

        # Time jumps back (bag loop): history reset, counted; the node still runs afterwards.
        stamp = T0 - 100 * NS
        for _ in range(6):
            probe.publish_frame(rig, stamp)
            stamp += HALF
            time.sleep(0.15)
        diag = _wait_diag(probe, lambda d: int(d.get("rejected.time_jump_back", 0)) >= 1
                          and int(d.get("history_resets", 0)) >= 1)
        assert int(diag["history_resets"]) >= 1, diag
        assert probe.wait_for(lambda: probe.count("/gem_node/plan") > plans, 60.0), node.output()
        assert node.proc.poll() is None, node.output()
        assert "Traceback" not in node.output(), node.output()
    assert np.isfinite(float(diag.get("mean_latency_ms") or "nan"))
