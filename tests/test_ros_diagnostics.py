"""/diagnostics on the real graph says how things are now: OK while frames flow, STALE when the cameras stop,
OK again when they resume; WARN after a rejected input and OK once diagnostics_window has passed without one;
an output-rate status. Also: a REP 103 /tf_static chain gives every camera's extrinsics; run-time parameters
refuse read-only ones and bad values; Ctrl-C during an inference exits 0 without an error."""

from __future__ import annotations

import signal
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.msg import Path
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters

from gem_core.ingest.sync import NS
from gem_core.geometry import pose_matrix_xyzw, quat_wxyz_from_rotation
from gem_ros.conversions import ns_to_stamp
from gem_tools.harness import TINY_MODEL_ARGS, GraphProbe, NodeProcess, SyntheticCameras, private_domain_id
from gem_ros.params import PARAMETERS
from gem_ros.topics import CAMERA_NAMES
from gem_core.ingest.tf_tree import OPTICAL_IN_BODY, OPTICAL_IN_BODY_WXYZ

T0 = 700 * NS
HALF = NS // 2
PIPELINE = "gem_node: pipeline"


def status(probe: GraphProbe, name: str = PIPELINE) -> DiagnosticStatus | None:
    msgs = probe.received["/diagnostics"]
    for st in (msgs[-1].status if msgs else []):
        if st.name == name:
            return st
    return None


def level_of(probe: GraphProbe, name: str = PIPELINE) -> int | None:
    st = status(probe, name)
    return None if st is None else st.level[0]


def publish_rep103_tf_static(probe: GraphProbe, stamp_ns: int) -> None:
    """/tf_static as a converted bag has it (REP 103): base_link -> cam_x (body) -> cam_x_optical_frame, built
    from the node's nominal (optical) extrinsics, on a latched publisher."""
    from geometry_msgs.msg import TransformStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from tf2_msgs.msg import TFMessage

    ext = np.array(PARAMETERS["camera_extrinsics"].default).reshape(-1, 7)
    transforms = []
    for c, (x, y, z, qx, qy, qz, qw) in zip(CAMERA_NAMES, ext):
        optical = pose_matrix_xyzw((x, y, z), (qx, qy, qz, qw))
        bw, bx, by, bz = quat_wxyz_from_rotation(optical[:3, :3] @ OPTICAL_IN_BODY.T).tolist()
        for parent, child, t, (w, qx_, qy_, qz_) in (
                ("base_link", c, (x, y, z), (bw, bx, by, bz)),
                (c, f"{c}_optical_frame", (0.0, 0.0, 0.0), OPTICAL_IN_BODY_WXYZ)):
            tr = TransformStamped()
            tr.header.stamp, tr.header.frame_id, tr.child_frame_id = ns_to_stamp(stamp_ns), parent, child
            tr.transform.translation.x, tr.transform.translation.y, tr.transform.translation.z = t
            r = tr.transform.rotation
            r.w, r.x, r.y, r.z = float(w), float(qx_), float(qy_), float(qz_)
            transforms.append(tr)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL, reliability=ReliabilityPolicy.RELIABLE)
    probe.tf_static_pub = probe.node.create_publisher(TFMessage, "/tf_static", latched)
    probe.tf_static_pub.publish(TFMessage(transforms=transforms))


def set_param(probe: GraphProbe, name: str, value: ParameterValue):
    req = SetParameters.Request(parameters=[ParameterMsg(name=name, value=value)])
    return probe.call(SetParameters, "/gem_node/set_parameters", req, timeout=20.0).results[0]


def test_levels_recover_after_faults_end_and_ctrl_c_is_clean():
    domain = private_domain_id()
    args = (*TINY_MODEL_ARGS, "-p", "diagnostics_period:=0.25", "-p", "camera_timeout:=1.0",
            "-p", "diagnostics_window:=2.0")
    node = NodeProcess(domain, args)
    probe = GraphProbe(domain)
    try:
        probe.subscribe(Path, "/gem_node/plan")
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(40.0), node.output()
        rig = SyntheticCameras()
        publish_rep103_tf_static(probe, T0)
        probe.publish_camera_infos(rig, T0)
        time.sleep(0.3)
        stamp = T0

        def feed_until(predicate, timeout: float) -> bool:
            """Publish a frame every 0.5 s (real time, as a rig does) until ``predicate()``; False on timeout."""
            nonlocal stamp
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                probe.publish_frame(rig, stamp)
                stamp += HALF
                if probe.wait_for(predicate, 0.5):
                    return True
            return False

        # frames flow until a forecast exists, then for longer than the window: OK (early no_camera_info gone)
        assert feed_until(lambda: probe.count("/gem_node/plan") >= 1, 40.0), node.output()
        assert feed_until(lambda: level_of(probe) == 0, 10.0), (status(probe).message, node.output()[-2000:])
        values = {kv.key: kv.value for kv in status(probe).values}
        assert values["extrinsics"] == ",".join(f"{c}:/tf_static" for c in CAMERA_NAMES), values
        rate = status(probe, "gem_node: output rate")
        assert rate is not None and float({kv.key: kv.value for kv in rate.values}["expected_hz"]) == 2.0

        # the cameras stop: STALE; they resume: OK again
        assert probe.wait_for(lambda: level_of(probe) == DiagnosticStatus.STALE[0], 10.0), status(probe)
        assert level_of(probe, "gem_node: camera cam_front") == DiagnosticStatus.STALE[0]
        assert feed_until(lambda: level_of(probe) == 0, 10.0), status(probe)

        # one undecodable JPEG: WARN, and OK again once 2 s (diagnostics_window) pass without another
        probe.publish_frame(rig, stamp, images={0: rig.image_msg(0, stamp, data=b"\xff\xd8 not a jpeg")})
        stamp += HALF
        assert probe.wait_for(lambda: level_of(probe) == DiagnosticStatus.WARN[0], 10.0), status(probe)
        assert level_of(probe, "gem_node: camera cam_front") == DiagnosticStatus.WARN[0]
        t_warn = time.monotonic()
        assert feed_until(lambda: level_of(probe) == 0 and level_of(probe, "gem_node: camera cam_front") == 0,
                          10.0), status(probe)
        assert time.monotonic() - t_warn > 1.0                       # WARN held for (most of) the window
        totals = {kv.key: kv.value for kv in status(probe).values}
        assert int(totals["rejected.undecodable_image"]) >= 1          # the counter itself still tells the history

        # run-time parameters: a safe one changes, a read-only one and an out-of-range value are refused
        ok = set_param(probe, "min_probability", ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=0.3))
        assert ok.successful, ok.reason
        ro = set_param(probe, "preset", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="PAPER"))
        assert not ro.successful
        bad = set_param(probe, "splat_min_alpha", ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=0.7))
        assert not bad.successful
        frame = set_param(probe, "output_frame", ParameterValue(type=ParameterType.PARAMETER_STRING, string_value="map"))
        assert not frame.successful and "output_frame" in frame.reason

        # Ctrl-C right after a keyframe completes the history (the node is inferring): exit 0, no error logged
        plans = probe.count("/gem_node/plan")
        probe.publish_frame(rig, stamp)
        time.sleep(0.05)
        node.proc.send_signal(signal.SIGINT)
        assert node.wait(timeout=20.0) == 0, node.output()[-3000:]
        out = node.output()
        assert "[ERROR]" not in out and "Traceback" not in out, out[-3000:]
        assert plans >= 1
    finally:
        probe.close()
        node.stop()
