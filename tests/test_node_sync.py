"""gem_core.ingest.sync (synchroniser, pose buffer, history selection) and gem_ros.conversions, without a ROS graph."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import Header

from gem_core.data.images import ImageConfig
from gem_ros import conversions as conv
from gem_ros.conversions import InputRejected, RejectReason
from gem_core.ingest.sync import NS, CameraSynchroniser, FrameHistory, PoseBuffer, SyncedFrame


def test_synchroniser_forms_frames_within_tolerance_and_counts_leftovers():
    sync = CameraSynchroniser(3, tolerance_s=0.05)
    assert sync.add(0, 1 * NS, "a0") is None
    assert sync.add(1, 1 * NS + 20_000_000, "b0") is None
    frame = sync.add(2, 1 * NS + 40_000_000, "c0")
    assert frame is not None and frame.messages == ("a0", "b0", "c0") and frame.stamp_ns == 1 * NS + 40_000_000
    # camera 0 runs ahead: its older message is left over once a newer set forms
    sync.add(0, 2 * NS, "a1")
    sync.add(0, 3 * NS, "a2")
    sync.add(1, 3 * NS, "b2")
    assert sync.add(2, 3 * NS + 10_000_000, "c2").messages == ("a2", "b2", "c2")
    assert sync.unsynchronised[0] == 1
    # spread too large: no frame
    sync.add(0, 4 * NS, "a3")
    sync.add(1, 4 * NS, "b3")
    assert sync.add(2, 4 * NS + 80_000_000, "c3") is None


def test_synchroniser_rejects_out_of_order():
    sync = CameraSynchroniser(2, tolerance_s=0.05)
    sync.add(0, 2 * NS, "x")
    with pytest.raises(InputRejected) as err:
        sync.add(0, 2 * NS, "dup")
    assert err.value.reason is RejectReason.OUT_OF_ORDER


def test_pose_buffer_nearest_within_tolerance():
    buf = PoseBuffer()
    for k in range(5):
        pose = np.eye(4)
        pose[0, 3] = k
        buf.add(k * NS // 10, pose)
    assert buf.nearest(int(0.26 * NS), 0.05)[0, 3] == 3
    assert buf.nearest(int(0.9 * NS), 0.05) is None
    with pytest.raises(InputRejected):
        buf.add(0, np.eye(4))


def test_history_selects_frames_frame_dt_apart_and_is_bounded():
    hist = FrameHistory(span_s=2.0, frame_dt=0.5, num_frames=5, tolerance_s=0.1)
    for k in range(30):  # 12 Hz frames over 2.5 s
        hist.add(SyncedFrame(stamp_ns=k * NS // 12, camera_stamps_ns=(), messages=()))
        if k == 12:
            assert hist.select() is None  # only 1 s of history yet
    chosen = hist.select()
    assert chosen is not None and len(chosen) == 5
    gaps = np.diff([f.stamp_ns for f in chosen]) / NS
    assert np.allclose(gaps, 0.5, atol=0.05)
    assert (hist.newest.stamp_ns - hist.frames[0].stamp_ns) / NS <= 2.1


def test_decode_compressed_resizes_and_adjusts_intrinsics():
    src = np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)
    msg = CompressedImage(format="jpeg", data=cv2.imencode(".jpg", src)[1].tobytes())
    rgb, tf = conv.decode_compressed_image(msg, (90, 160), ImageConfig(image_size=(64, 112)))
    assert rgb.shape == (64, 112, 3) and rgb.dtype == np.uint8
    k = tf.adjust_intrinsics(np.array([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]]))
    assert k[0, 0] == pytest.approx(100.0 * tf.scale)
    with pytest.raises(InputRejected) as err:
        conv.decode_compressed_image(CompressedImage(format="jpeg", data=b"junk"), (90, 160), ImageConfig((64, 112)))
    assert err.value.reason is RejectReason.UNDECODABLE_IMAGE
    with pytest.raises(InputRejected) as err:
        conv.decode_compressed_image(msg, (900, 1600), ImageConfig((64, 112)))
    assert err.value.reason is RejectReason.BAD_SIZE


def test_decode_raw_bgr_matches_rgb_and_rejects_bad_encoding():
    rgb = np.random.default_rng(1).integers(0, 255, (64, 112, 3), dtype=np.uint8)
    as_rgb = Image(height=64, width=112, encoding="rgb8", step=112 * 3, data=rgb.tobytes())
    as_bgr = Image(height=64, width=112, encoding="bgr8", step=112 * 3, data=rgb[..., ::-1].copy().tobytes())
    cfg = ImageConfig(image_size=(64, 112))
    a, _ = conv.decode_raw_image(as_rgb, (64, 112), cfg)
    b, _ = conv.decode_raw_image(as_bgr, (64, 112), cfg)
    np.testing.assert_array_equal(a, rgb)
    np.testing.assert_array_equal(b, rgb)
    with pytest.raises(InputRejected) as err:
        conv.decode_raw_image(Image(height=64, width=112, encoding="32FC1", step=448, data=bytes(448 * 64)), (64, 112), cfg)
    assert err.value.reason is RejectReason.BAD_ENCODING


def test_occupancy_cloud_round_trip():
    centres = np.array([[1.0, 2.0, 0.2], [-3.0, 0.5, 1.0]], np.float32)
    cloud = conv.occupancy_cloud(Header(frame_id="base_link"), centres, np.array([4, 11]), np.array([0.7, 0.9]))
    back = conv.read_occupancy_cloud(cloud)
    np.testing.assert_allclose(back["xyz"], centres)
    assert back["label"].tolist() == [4, 11]
    np.testing.assert_allclose(back["probability"], [0.7, 0.9], rtol=1e-6)


def test_odometry_nan_is_rejected():
    from nav_msgs.msg import Odometry
    msg = Odometry()
    msg.pose.pose.orientation.w = 1.0
    assert conv.odometry_to_pose(msg)[3, 3] == 1.0
    msg.pose.pose.position.y = float("inf")
    with pytest.raises(InputRejected) as err:
        conv.odometry_to_pose(msg)
    assert err.value.reason is RejectReason.ODOM_NON_FINITE


def test_markers_show_each_gaussian_at_the_observation_with_its_own_motion():
    """~/gaussian_markers are stamped base_link at the observation: a parked box anchored at μ_t = 1 s (μ_s in the
    ego frame of that time) is drawn where it was at t = 0, with no arrow (the ego-induced velocity only moves
    the static world between ego frames); a car's arrow is α·v_dyn."""
    import torch
    from std_msgs.msg import Header

    from gem_core.gaussians import GaussianWorld
    from gem_ros.conversions import gaussian_markers

    t = lambda *rows: torch.tensor(rows, dtype=torch.float32)[None]  # noqa: E731
    world = GaussianWorld(means=t([5.0, 2.0, 0.5], [4.0, 0.0, 0.0]), t_anchor=t(1.0, 0.5),
                          vel_ego=t([-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]), vel_dyn=t([0.0, 0.0, 0.0], [8.0, 1.0, 0.0]),
                          alpha=t(0.0, 0.75), scales=t([1.0, 1.0, 1.0], [1.0, 1.0, 1.0]),
                          quats=t([1.0, 0, 0, 0], [1.0, 0, 0, 0]), sigma_t=t(1.0, 1.0), opacity=t(0.9, 0.8),
                          logits=torch.zeros(1, 2, 18))
    markers = gaussian_markers(Header(frame_id="base_link"), world, max_markers=2).markers
    spheres = [m for m in markers if m.type == m.SPHERE]
    arrows = [m for m in markers if m.type == m.ARROW and m.action == m.ADD]  # (DELETEALL has type 0 too)
    assert [(m.pose.position.x, m.pose.position.y) for m in spheres] == [(10.0, 2.0), (3.5, -0.375)]
    assert len(arrows) == 1
    tip, tail = arrows[0].points[1], arrows[0].points[0]
    assert (tip.x - tail.x, tip.y - tail.y) == (6.0, 0.75)
