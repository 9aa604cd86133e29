"""Bad input on the real graph never crashes gem_node and is counted by reason in /diagnostics: undecodable
JPEG, wrong format, wrong size, out-of-order stamps, NaN odometry, a camera that stops (named as stale; no
inference meanwhile), time jumping backwards (history reset).

One gem_node process serves the module (start-up is the slow part); each test injects one fault, waits on
the condition it expects (a counter, a named camera, a new plan), and leaves the node fed with good frames,
so a failure names its fault and the others still run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest
from nav_msgs.msg import Path

from gem_core.ingest.sync import NS
from gem_core.backbone import encoder_inference_dtype
from gem_core.ort_encoder import choose_encoder_runtime
from gem_tools.harness import (TINY_MODEL_DEFAULT_RUNTIME_ARGS, GraphProbe, NodeProcess, SyntheticCameras,
                               diagnostic_values, private_domain_id)
from gem_ros.topics import CAMERA_NAMES

T0 = 500 * NS
HALF = NS // 2
FRAME_PACE_S = 0.15  # wall time between published frames (a camera rig's pacing, not a wait for a result)


@dataclass
class Graph:
    node: NodeProcess
    probe: GraphProbe
    rig: SyntheticCameras
    stamp: int

    def frame(self, **kw) -> None:
        """Publish one frame at the next stamp (0.5 s later) and pace the rig."""
        self.probe.publish_frame(self.rig, self.stamp, **kw)
        self.stamp += HALF
        time.sleep(FRAME_PACE_S)

    def plans(self) -> int:
        return self.probe.count("/gem_node/plan")

    def diag(self, name: str = "gem_node: pipeline") -> dict[str, str]:
        msgs = self.probe.received["/diagnostics"]
        return diagnostic_values(msgs[-1], name) if msgs else {}

    def wait_diag(self, predicate, timeout: float = 30.0, name: str = "gem_node: pipeline") -> dict[str, str]:
        ok = self.probe.wait_for(lambda: bool(self.probe.received["/diagnostics"]) and predicate(self.diag(name)),
                                 timeout)
        assert ok, (self.diag(name), self.node.output())
        return self.diag(name)

    def feed_until_new_plan(self, timeout: float = 90.0, **kw) -> None:
        """Good frames until a plan newer than now arrives (the node forecasts again)."""
        before = self.plans()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.frame(**kw)
            if self.probe.wait_for(lambda: self.plans() > before, 1.0):
                return
        raise AssertionError(f"no new plan within {timeout} s\n{self.node.output()}")


@pytest.fixture(scope="module")
def graph():
    domain = private_domain_id()
    args = (*TINY_MODEL_DEFAULT_RUNTIME_ARGS, "-p", "diagnostics_period:=0.3", "-p", "camera_timeout:=0.8")
    with NodeProcess(domain, args) as node, GraphProbe(domain) as probe:
        probe.subscribe(Path, "/gem_node/plan")
        probe.subscribe_diagnostics()
        assert probe.wait_for_inputs_matched(40.0), node.output()
        rig = SyntheticCameras()
        probe.publish_camera_infos(rig, T0)
        g = Graph(node, probe, rig, T0)
        # A full history (5 keyframes) -> one forecast. A first frame may arrive before DDS has matched every
        # CameraInfo reader (best-effort sensor QoS, on a loaded machine): then it is rejected (no_camera_info)
        # and later frames complete the history.
        g.feed_until_new_plan(timeout=120.0)
        yield g
        assert node.proc.poll() is None, node.output()
        assert "Traceback" not in node.output(), node.output()


def test_startup_settings_are_reported(graph: Graph) -> None:
    # lazy_publishing (default): nobody subscribes to the clouds, ~/gaussians or the markers -> only the plan.
    diag = graph.wait_diag(lambda d: d.get("last_outputs", "") != "")
    assert diag["last_outputs"] == "plan", diag
    # encoder_precision: auto (default) -> bfloat16 exactly where this CPU has AMX, reported as such.
    expected = str(encoder_inference_dtype("auto", "cpu")).removeprefix("torch.")
    assert diag["encoder_dtype"] == expected, diag
    # encoder_runtime: auto (default) -> ONNX Runtime exactly where a float32 encoder runs on a CPU without AMX
    # (its check against PyTorch passed), with the reason.
    expected_runtime, reason = choose_encoder_runtime("auto", "cpu", encoder_inference_dtype("auto", "cpu"))
    assert (diag["encoder_runtime"], diag["encoder_runtime_reason"]) == (expected_runtime, reason), diag
    # python_switch_interval (default 0.1 ms) is applied by gem_node's main to its process.
    assert float(diag["python_switch_interval_s"]) == 0.0001, diag
    # network_runtime: torchscript (default): the traced graphs passed their check against eager.
    assert diag["network_runtime"] == "torchscript", diag
    # memory_trim_every: 1 (default): freed heap handed back after every inference, timed as a stage.
    assert "trim=" in diag["last_stage_ms"], diag
    assert np.isfinite(float(diag.get("mean_latency_ms") or "nan")), diag


@pytest.mark.parametrize("reason,camera,fault", [
    ("undecodable_image", 0, "data"),
    ("bad_encoding", 1, "fmt"),
    ("bad_size", 2, "size"),
])
def test_bad_image_is_counted_for_its_camera_and_the_node_recovers(graph: Graph, reason: str, camera: int,
                                                                    fault: str) -> None:
    rig, stamp = graph.rig, graph.stamp
    before = int(graph.diag().get(f"rejected.{reason}", 0))
    if fault == "data":
        msg = rig.image_msg(camera, stamp, data=b"\xff\xd8 not a jpeg")
    elif fault == "fmt":
        msg = rig.image_msg(camera, stamp, fmt="tiff")
    else:
        msg = rig.image_msg(camera, stamp, data=rig.jpeg(camera, stamp, size=(40, 60)))
    graph.frame(images={camera: msg})
    diag = graph.wait_diag(lambda d: int(d.get(f"rejected.{reason}", 0)) > before)
    assert int(diag[f"rejected.{reason}"]) == before + 1, diag
    name = f"gem_node: camera {CAMERA_NAMES[camera]}"
    cam = graph.wait_diag(lambda d: int(d.get(f"rejected.{reason}", 0)) >= 1, name=name)
    assert int(cam[f"rejected.{reason}"]) >= 1, cam
    graph.feed_until_new_plan()


def test_out_of_order_image_is_counted(graph: Graph) -> None:
    before = int(graph.diag().get("rejected.out_of_order", 0))
    graph.frame()
    # 0.3 s older than that camera's last message
    graph.probe.image_pubs[3].publish(graph.rig.image_msg(3, graph.stamp - HALF - 3 * NS // 10))
    diag = graph.wait_diag(lambda d: int(d.get("rejected.out_of_order", 0)) > before)
    assert int(diag["rejected.out_of_order"]) == before + 1, diag
    graph.feed_until_new_plan()


def test_nan_odometry_is_counted(graph: Graph) -> None:
    before = int(graph.diag().get("rejected.odom_non_finite", 0))
    bad = graph.rig.odom_msg(graph.stamp + NS // 10)
    bad.pose.pose.position.x = float("nan")
    graph.probe.odom_pub.publish(bad)
    diag = graph.wait_diag(lambda d: int(d.get("rejected.odom_non_finite", 0)) > before)
    assert int(diag["rejected.odom_non_finite"]) == before + 1, diag
    graph.feed_until_new_plan()


def test_stopped_camera_is_named_stale_and_stops_inference(graph: Graph) -> None:
    """cam_back_right stops publishing: named stale in /diagnostics, no inference while it is missing."""
    missing = CAMERA_NAMES.index("cam_back_right")
    deadline = time.monotonic() + 30.0
    while "cam_back_right" not in graph.diag().get("stale_cameras", "") and time.monotonic() < deadline:
        graph.frame(skip=(missing,))
    diag = graph.wait_diag(lambda d: "cam_back_right" in d.get("stale_cameras", ""))
    assert diag["stale_cameras"] == "cam_back_right", diag
    status = [s for s in graph.probe.received["/diagnostics"][-1].status if s.name == "gem_node: pipeline"][0]
    assert "cam_back_right" in status.message
    # An inference started before the camera stopped may still publish: wait until the plan count settles
    # (no new plan for 3 s of frames), then 1.5 s more of frames without the camera give no plan.
    settled, last = 0, graph.plans()
    while settled < 3:
        graph.frame(skip=(missing,))
        settled = settled + 1 if graph.plans() == last else 0
        last = graph.plans()
    plans = graph.plans()
    for _ in range(8):
        graph.frame(skip=(missing,))
    assert graph.plans() == plans, "a plan was published while cam_back_right was stale"
    graph.feed_until_new_plan()


def test_time_jump_back_resets_the_history(graph: Graph) -> None:
    """Time jumps back (a bag loop): history reset, counted; the node forecasts again afterwards."""
    before = int(graph.diag().get("history_resets", 0))
    graph.stamp -= 100 * NS
    graph.frame()
    diag = graph.wait_diag(lambda d: int(d.get("rejected.time_jump_back", 0)) >= 1
                           and int(d.get("history_resets", 0)) > before)
    assert int(diag["history_resets"]) > before, diag
    graph.feed_until_new_plan()
