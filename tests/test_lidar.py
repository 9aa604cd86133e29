"""The LiDAR input of a LiDAR-initialised GEM (issue 20, part 4), without ROS: a PointCloud2's bytes -> x, y, z
(bad clouds refused with the reason, non-finite points dropped and counted), the static transform into the
base frame, the feed's nearest-cloud rule and its ego-motion step, the node's parameter checks, and the engine:
the cloud reaches ``GEM.initial_anchors`` (the world's Gaussians start at its points) and a LiDAR model runs
eager, not traced."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from gem_core.config import SMALL, SMALL_LIDAR
from gem_core.data.synth.rig import make_cameras
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.feed import FeedConfig, KeyframeFeed
from gem_core.ingest.lidar import (CloudField, LidarBuffer, LidarCloud, cloud_at_observation, cloud_in_base,
                                   xyz_points)
from gem_core.ingest.sync import NS, SyncedFrame
from gem_core.ingest.tf_tree import StaticTransforms, planar_pose_matrix
from gem_core.streaming import StreamingEngine
from gem_ros.params import default_values, lidar_notes, uses_lidar, validate

FLOAT32, FLOAT64, UINT8 = 7, 8, 2
XYZI = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
TINY_LIDAR = replace(SMALL_LIDAR, num_gaussians=64, image_size=(64, 112))


def _fields(dtype: np.dtype, codes: dict[str, int] | None = None) -> list[CloudField]:
    codes = codes or {}
    return [CloudField(n, dtype.fields[n][1], codes.get(n, FLOAT64 if dtype.fields[n][0].itemsize == 8 else FLOAT32), 1)
            for n in dtype.names]


def _structured(points: np.ndarray, dtype: np.dtype = XYZI) -> np.ndarray:
    arr = np.zeros(len(points), dtype)
    for i, n in enumerate("xyz"):
        arr[n] = points[:, i]
    return arr


def test_xyz_is_read_from_float32_float64_and_organised_clouds_non_finite_dropped() -> None:
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [4.0, -5.0, 0.5], [0.0, np.inf, 1.0]], np.float32)
    arr = _structured(pts)
    got = xyz_points(arr.tobytes(), _fields(XYZI), 1, 4, XYZI.itemsize, XYZI.itemsize * 4, False)
    np.testing.assert_array_equal(got.points, pts[[0, 2]])
    assert got.points.dtype == np.float32 and got.non_finite == 2
    # float64 fields in another order, big-endian
    f64 = np.dtype([("ring", ">u2"), ("z", ">f8"), ("y", ">f8"), ("x", ">f8")])
    arr64 = _structured(pts[[0, 2]].astype(np.float64), f64)
    got = xyz_points(arr64.tobytes(), _fields(f64, {"ring": 4}), 1, 2, f64.itemsize, f64.itemsize * 2, True)
    np.testing.assert_array_equal(got.points, pts[[0, 2]])
    # organised 2 x 2 cloud with 3 padding bytes at the end of each row
    row = XYZI.itemsize * 2 + 3
    rows = [np.frombuffer(_structured(pts[[0, 2]]).tobytes() + b"\0\0\0", np.uint8) for _ in range(2)]
    got = xyz_points(np.concatenate(rows), _fields(XYZI), 2, 2, XYZI.itemsize, row, False)
    np.testing.assert_array_equal(got.points, pts[[0, 2, 0, 2]])
    empty = xyz_points(b"", _fields(XYZI), 1, 0, XYZI.itemsize, 0, False)
    assert empty.points.shape == (0, 3) and empty.non_finite == 0


@pytest.mark.parametrize("change, message", [
    (dict(fields=[CloudField("y", 4, FLOAT32, 1), CloudField("z", 8, FLOAT32, 1)]), "no field x"),
    (dict(fields=[CloudField("x", 0, UINT8, 1), CloudField("y", 4, FLOAT32, 1), CloudField("z", 8, FLOAT32, 1)]),
     "x, y, z must be FLOAT32 or FLOAT64"),
    (dict(point_step=8, row_step=8 * 3), "field 'z' at byte 8 does not fit in point_step 8"),
    (dict(row_step=10), "row_step 10 is less than width 3 x point_step 16"),
    (dict(cut=5), "holds 43 bytes, its header says height x row_step = 48"),
])
def test_bad_clouds_are_refused_with_the_reason(change: dict, message: str) -> None:
    arr = _structured(np.ones((3, 3), np.float32))
    args = dict(fields=_fields(XYZI), point_step=XYZI.itemsize, row_step=XYZI.itemsize * 3)
    cut = change.pop("cut", 0)
    args.update(change)
    data = arr.tobytes()[:len(arr.tobytes()) - cut]
    with pytest.raises(InputRejected, match=message) as exc:
        xyz_points(data, args["fields"], 1, 3, args["point_step"], args["row_step"], False)
    assert exc.value.reason is RejectReason.BAD_POINT_CLOUD and exc.value.camera is None


def test_cloud_in_base_composes_static_transforms_and_refuses_unknown_frames() -> None:
    tf = StaticTransforms()
    mount = planar_pose_matrix(0.94, 0.0, -math.pi / 2)   # nuScenes LIDAR_TOP: yawed -90 deg, 1.84 m up
    mount[2, 3] = 1.84
    tf.add("base_link", "lidar_top", mount)
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, -1.0]], np.float32)
    np.testing.assert_allclose(cloud_in_base(pts, "/lidar_top", "base_link", tf),
                               [[0.94, -1.0, 1.84], [2.94, 0.0, 0.84]], atol=1e-6)
    np.testing.assert_array_equal(cloud_in_base(pts, "base_link", "base_link", tf), pts)
    with pytest.raises(InputRejected, match="no /tf_static transform base_link -> velodyne") as exc:
        cloud_in_base(pts, "velodyne", "base_link", tf)
    assert exc.value.reason is RejectReason.NO_TRANSFORM


def test_buffer_keeps_the_newest_clouds_by_stamp() -> None:
    buf = LidarBuffer(capacity=3)
    for stamp in (300, 100, 500, 400, 200):  # out of order: placed by stamp; the oldest beyond capacity go
        buf.add(LidarCloud(stamp, np.full((1, 3), stamp, np.float32)))
    assert len(buf) == 3
    assert buf.nearest(120, 50) is None and buf.nearest(210, 50) is None  # 100 and 200: not among the 3 newest
    assert buf.nearest(290, 50).stamp_ns == 300
    assert buf.nearest(420, 50).stamp_ns == 400 and buf.nearest(480, 50).stamp_ns == 500
    assert buf.nearest(560, 50) is None
    buf.add(LidarCloud(400, np.zeros((2, 3), np.float32)))  # the same stamp again replaces it
    assert len(buf) == 3 and buf.nearest(400, 0).points.shape == (2, 3)
    buf.reset()
    assert buf.nearest(400, 1000) is None


def _pose(x: float) -> np.ndarray:
    return planar_pose_matrix(x, 0.0, 0.0)


def test_feed_hands_the_nearest_cloud_moved_into_the_keyframe_ego_frame() -> None:
    """Ego at 10 m/s along x; a cloud 50 ms before the keyframe: its points are 0.5 m nearer in the keyframe's
    ego frame. A cloud beyond lidar_tolerance (0.1 s) is not used; a reset forgets the clouds."""
    feed = KeyframeFeed(FeedConfig())
    t0 = 100 * NS
    for k in range(-4, 3):  # odometry at 20 Hz around the keyframe
        feed.add_odometry(t0 + k * NS // 20, _pose(10.0 * (100 + k / 20)))
    frame = SyncedFrame(t0, (t0,) * 6, (None,) * 6, pose=_pose(1000.0))
    feed.add_lidar(t0 - NS // 20, np.array([[20.0, 1.0, 0.5]], np.float32))
    feed.add_lidar(t0 - 3 * NS // 20, np.array([[99.0, 0.0, 0.0]], np.float32))  # farther: not chosen
    cloud = feed.lidar_for(frame)
    assert cloud is not None and cloud.stamp_ns == t0 - NS // 20
    np.testing.assert_allclose(cloud.points, [[19.5, 1.0, 0.5]], atol=1e-4)
    late = SyncedFrame(t0 + 3 * NS // 10, (t0,) * 6, (None,) * 6, pose=_pose(1003.0))
    assert feed.lidar_for(late) is None  # nearest cloud 0.35 s away
    feed.reset("test")
    assert feed.lidar_for(frame) is None
    # without odometry near the cloud the points are taken as they are
    np.testing.assert_array_equal(cloud_at_observation(np.ones((1, 3)), None, _pose(5.0)), np.ones((1, 3)))


def test_a_keyframe_waits_for_its_cloud_while_the_lidar_is_live() -> None:
    """As for its odometry, a keyframe is posed once a cloud stamped at or after it is in (so that the nearest
    cloud is known), unless no LiDAR ever sent, the LiDAR is silent for more than frame_dt, or the frame is no
    keyframe."""
    feed = KeyframeFeed(FeedConfig())
    pts = np.zeros((4, 3), np.float32)

    def frame_at(stamp: int) -> list[SyncedFrame]:
        return [f for cam in range(6) for f in feed.add_image(cam, stamp, None).posed]

    def keep(posed: list[SyncedFrame]) -> list[int]:
        for f in posed:
            if feed.wants(f):
                feed.keep(f)
        return [f.stamp_ns for f in posed]

    t0 = 100 * NS
    assert frame_at(t0) == [] and keep(feed.add_odometry(t0, _pose(1000.0))) == [t0]   # no LiDAR yet: no wait
    assert feed.add_lidar(t0, pts) == []
    t1 = t0 + NS // 2
    assert frame_at(t1) == [] and feed.add_odometry(t1, _pose(1005.0)) == []          # waits for its cloud
    posed = feed.add_lidar(t1 + NS // 100, pts)
    assert keep(posed) == [t1] and feed.lidar_for(posed[0]).stamp_ns == t1 + NS // 100
    between = t1 + NS // 12                                                            # no keyframe: no wait
    assert frame_at(between) == [] and keep(feed.add_odometry(between, _pose(1005.8))) == [between]
    t2 = t1 + 2 * NS                                                                   # LiDAR silent 2 s
    assert frame_at(t2) == [] and keep(feed.add_odometry(t2, _pose(1015.0))) == [t2]
    assert feed.lidar_for(SyncedFrame(t2, (t2,) * 6, (None,) * 6, pose=_pose(1015.0))) is None


def test_parameters_warn_and_decide_the_subscription() -> None:
    defaults = default_values()
    plain = validate(defaults)
    assert plain.lidar_topic == "" and not uses_lidar(plain) and lidar_notes(plain) == []
    lidar_model = validate({**defaults, "preset": "SMALL_LIDAR"})        # a warning, not an error
    assert not uses_lidar(lidar_model)
    assert "'lidar_topic' is empty: every forecast starts from the learned anchors" in lidar_notes(lidar_model)[0]
    unused = validate({**defaults, "lidar_topic": "/lidar_top/points"})
    assert not uses_lidar(unused) and "is unused: preset SMALL is camera-only" in lidar_notes(unused)[0]
    both = validate({**defaults, "preset": "SMALL_LIDAR", "lidar_topic": "/lidar_top/points"})
    assert uses_lidar(both) and lidar_notes(both) == []
    with pytest.raises(ValueError, match="'lidar_topic' '/odom' is also a camera, camera_info or odometry topic"):
        validate({**defaults, "preset": "SMALL_LIDAR", "lidar_topic": "/odom"})
    with pytest.raises(ValueError, match="lidar_tolerance"):
        validate({**defaults, "lidar_tolerance": 0.0})


def _frames(cfg, seed: int = 0) -> tuple[list[SyncedFrame], np.ndarray]:
    """T decoded, posed frames of the synthetic rig at the model's image size (ego at 5 m/s along x)."""
    h, w = cfg.image_size
    cams = make_cameras(w, h)
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(cfg.num_history):
        stamp = (10 + k) * NS // 2
        f = SyncedFrame(stamp, (stamp,) * 6, (None,) * 6, pose=_pose(5.0 * stamp / NS))
        f.cache.rgb = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for _ in cams]
        f.cache.intrinsics = np.stack([c.intrinsic for c in cams]).astype(np.float32)
        frames.append(f)
    return frames, np.stack([c.cam_to_ego for c in cams])


def test_engine_starts_the_anchors_at_the_cloud_and_does_not_trace_a_lidar_model() -> None:
    torch.set_num_threads(1)
    engine = StreamingEngine.load(TINY_LIDAR, "", "cpu", "float32", runtime="torchscript", encoder_runtime="torch")
    assert engine.uses_lidar and engine.runtime == "eager" and engine.traced is None
    assert "anchor_init 'lidar'" in engine.runtime_note and "traced refine graph does not" in engine.runtime_note
    frames, cam_to_ego = _frames(TINY_LIDAR)
    rng = np.random.default_rng(1)
    cloud = np.concatenate([rng.uniform([-30, -30, -0.5], [30, 30, 4.0], (40, 3)),   # in the grid
                            [[90.0, 0.0, 0.0], [0.0, 0.0, 9.0]]]).astype(np.float32)  # outside: not anchors
    with_cloud = engine.forecast(frames, cam_to_ego, cloud)
    assert with_cloud.lidar_points == 42 and with_cloud.lidar_anchors == 40
    means = with_cloud.world.means[0]                                         # [Q, 3] metres at μ_t
    # The cloud reached GEM.initial_anchors: its in-grid points are the first 40 anchors, at μ_t = 0 (a randomly
    # initialised model's rectification is zero: it keeps its anchors), the rest are the learned anchors.
    torch.testing.assert_close(means[:40], torch.from_numpy(cloud[:40]), atol=1e-3, rtol=0)
    torch.testing.assert_close(with_cloud.world.t_anchor[0, :40], torch.zeros(40), atol=1e-3, rtol=0)
    learned = engine.model.initial_anchors(1, None)[0, 40:]
    torch.testing.assert_close(engine.model.initial_anchors(1, [torch.from_numpy(cloud)])[0, 40:], learned)
    without = engine.forecast(frames, cam_to_ego)
    assert without.lidar_points == 0 and without.lidar_anchors == 0
    nearest = torch.cdist(torch.from_numpy(cloud[:40]), without.world.means[0]).min(-1).values
    assert nearest.median() > 1.0, nearest  # learned anchors are nowhere near the cloud
    with pytest.raises(ValueError, match="lidar_points must be"):
        engine.forecast(frames, cam_to_ego, cloud[:, :2])


def test_a_camera_only_engine_refuses_a_cloud_and_still_traces() -> None:
    torch.set_num_threads(1)
    cfg = replace(SMALL, num_gaussians=64, image_size=(64, 112))
    engine = StreamingEngine.load(cfg, "", "cpu", "float32", runtime="torchscript", encoder_runtime="torch")
    assert not engine.uses_lidar and engine.runtime == "torchscript", engine.runtime_note
    frames, cam_to_ego = _frames(cfg)
    with pytest.raises(ValueError, match="camera-only model"):
        engine.forecast(frames, cam_to_ego, np.zeros((3, 3), np.float32))
