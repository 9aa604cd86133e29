"""gem-bag-infer over a converted fixture bag, and its input path: the live node's ingestion policy
(gem_core.ingest.feed.KeyframeFeed: synchroniser, odometry, keyframes, history; ROS-free), fed as gem_node
feeds it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from bags import messages as m
from bags.convert_nuscenes import main as convert_main
from bags.infer import main as infer_main
from bags.topics import GEM_GAUSSIANS_TOPIC, GEM_PLAN_TOPIC, gem_occupancy_topic
from bags.typestore import bag_typestore
from gem_core.config import SMALL
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.feed import FeedConfig, KeyframeFeed
from gem_core.ingest.sync import NS, CameraSynchroniser, FrameHistory, SyncedFrame
from test_bags_fixture import VERSION, write_nuscenes_fixture

MS = 1_000_000
REPO = Path(__file__).resolve().parents[1]


def test_synchroniser_groups_within_tolerance_and_drops_stragglers() -> None:
    sync = CameraSynchroniser(3, tolerance_s=0.03)
    assert sync.add(0, 0, "a0") is None
    assert sync.add(0, 100 * MS, "a1") is None
    assert sync.add(1, 110 * MS, "b1") is None
    frame = sync.add(2, 120 * MS, "c1")
    assert frame is not None and frame.messages == ("a1", "b1", "c1")
    assert frame.stamp_ns == 120 * MS and frame.camera_stamps_ns == (100 * MS, 110 * MS, 120 * MS)
    assert all(not q for q in sync.queues) and sync.unsynchronised[0] == 1  # a0 was dropped as unmatched
    assert sync.add(0, 200 * MS, "a2") is None and sync.add(1, 300 * MS, "b3") is None
    assert sync.add(2, 301 * MS, "c3") is None  # a2 too far from the others: no frame, a3 awaited
    assert sync.add(0, 305 * MS, "a3").messages == ("a3", "b3", "c3")
    assert sync.unsynchronised[0] == 2  # a2 never made a frame
    with pytest.raises(InputRejected) as exc:  # the node's semantics: a camera's stamps must increase
        sync.add(1, 300 * MS, "b3 again")
    assert exc.value.reason is RejectReason.OUT_OF_ORDER


def test_history_selects_frames_half_a_second_apart() -> None:
    hist = FrameHistory(span_s=2.0, frame_dt=0.5, num_frames=5, tolerance_s=0.05)
    for i in range(30):  # 12 Hz
        hist.add(SyncedFrame(int(i * NS / 12), (), ()))
        if i == 20:
            assert hist.select() is None  # 1.67 s: not yet 2 s of history
    picked = hist.select()
    assert picked is not None and len(picked) == 5 and picked[-1] is hist.newest
    stamps = np.array([f.stamp_ns for f in picked]) * 1e-9
    np.testing.assert_allclose(np.diff(stamps), 0.5, atol=0.05)
    assert hist.frames[-1].stamp_ns - hist.frames[0].stamp_ns <= hist.span_ns + hist.tolerance_ns
    with pytest.raises(InputRejected) as exc:  # the history itself rejects going back; KeyframeFeed resets it
        hist.add(SyncedFrame(0, (), ()))
    assert exc.value.reason is RejectReason.OUT_OF_ORDER


def _feed(num_cameras: int) -> KeyframeFeed:
    return KeyframeFeed(FeedConfig(num_cameras=num_cameras, frame_dt=SMALL.frame_dt, num_history=SMALL.num_history,
                                   keyframe_period=SMALL.frame_dt))


def _offer(feed: KeyframeFeed, posed: list[SyncedFrame]) -> list[list[SyncedFrame]]:
    """The node's (and gem-bag-infer's) keep step for posed frames: keyframes into the history; the new histories."""
    out = []
    for frame in posed:
        if feed.wants(frame) and feed.keep(frame):
            frames = feed.next_history()
            if frames is not None:
                out.append(frames)
    return out


def _feed_12hz(feed: KeyframeFeed, start_s: float, seconds: float, num_cameras: int = 1,
               odometry: bool | None = True) -> list[tuple[float, list[SyncedFrame]]]:
    """Feed 12 Hz camera messages (camera k 5 ms after camera 0) and, before each camera frame, an odometry
    sample at its stamp (``odometry`` may be a predicate of the time, s); returns (time s, frames) per new
    history."""
    out = []
    for i in range(int(round(seconds * 12))):
        t = start_s + i / 12
        if odometry is True or (callable(odometry) and odometry(t)):
            for frames in _offer(feed, feed.add_odometry(int(round(t * NS)) + (num_cameras - 1) * 5 * MS, np.eye(4))):
                out.append((t, frames))
        for k in range(num_cameras):
            for frames in _offer(feed, feed.add_image(k, int(round(t * NS)) + k * 5 * MS, f"{k}@{t:.3f}").posed):
                out.append((t, frames))
    return out


def test_feed_infers_on_keyframes_every_frame_dt_once_the_history_is_full() -> None:
    feed = _feed(6)
    runs = _feed_12hz(feed, 10.0, 4.0, num_cameras=6)
    times = np.array([t for t, _ in runs])
    np.testing.assert_allclose(times, 10.0 + 2.0 + 0.5 * np.arange(len(times)), atol=1e-6)  # 2 s of history first
    assert len(runs) == 4  # keyframes at 12.0, 12.5, 13.0, 13.5 s
    for _, frames in runs:
        assert len(frames) == SMALL.num_history
        assert all(len(f.messages) == 6 for f in frames)
        np.testing.assert_allclose(np.diff([f.stamp_ns for f in frames]) / NS, SMALL.frame_dt, atol=1e-6)
    kept = np.diff([f.stamp_ns for f in feed.history.frames]) / NS  # only keyframes enter the history
    np.testing.assert_allclose(kept, SMALL.frame_dt, atol=1e-6)
    assert not feed.rejected and feed.resets == 0


def test_feed_resets_on_a_looped_bag_and_counts_out_of_order_stamps() -> None:
    feed = _feed(1)
    assert len(_feed_12hz(feed, 10.0, 3.0)) == 2
    assert feed.add_image(0, int(12.5 * NS), "late").posed == []  # 0.42 s back: out of order, counted, no reset
    assert feed.rejected == {RejectReason.OUT_OF_ORDER: 1} and feed.resets == 0
    assert feed.rejected_by_camera == {(0, RejectReason.OUT_OF_ORDER): 1}  # the rejection names its camera
    runs = _feed_12hz(feed, 10.0, 3.0)  # the bag loops: time jumps back 2.9 s
    assert feed.resets == 1 and feed.rejected[RejectReason.TIME_JUMP_BACK] == 1
    assert [round(t, 3) for t, _ in runs] == [12.0, 12.5]  # a fresh 2 s of history before inferring again
    assert all(f.stamp_ns >= 10 * NS for _, frames in runs for f in frames)
    assert len(feed.history) == 5


def test_feed_rejects_frames_without_odometry() -> None:
    feed = _feed(1)
    # odometry only from 11 s on: the frames of the first second find no pose within odom_tolerance (0.25 s)
    runs = _feed_12hz(feed, 10.0, 4.0, odometry=lambda t: t >= 11.0)
    assert feed.rejected[RejectReason.NO_ODOMETRY] == 9  # 10.0 ... 10.67 s (10.75 s on have 11.0 s within 0.25 s)
    assert [round(t, 3) for t, _ in runs] == [12.75, 13.25, 13.75]
    assert all(f.pose is not None for _, frames in runs for f in frames)


def test_bag_infer_needs_no_rclpy() -> None:
    code = ("import sys; sys.modules['rclpy'] = None; sys.modules['sensor_msgs'] = None; "
            "import bags.infer, gem_core.ingest.feed, gem_core.streaming")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True, timeout=120)


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = write_nuscenes_fixture(tmp_path_factory.mktemp("ns"), duration_s=3.0, with_lidar=True, with_occ3d=True)
    out = tmp_path_factory.mktemp("bags")
    assert convert_main([str(root), "--version", VERSION, "--out", str(out), "--quiet"]) == 0
    return out / "scene-0001"


def test_bag_infer_writes_forecasts_and_scores(bag: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    pytest.importorskip("gem_core.model")
    rc = infer_main([str(bag), "--out", str(tmp_path), "--preset", "SMALL", "--horizons", "0.5", "1.0",
                     "--max-inferences", "1", "--quiet", "--min-probability", "0.0"])
    captured = capsys.readouterr()
    out = captured.out
    assert rc == 0, out
    assert "rejected input" not in captured.err  # a clean converted bag: every camera message in order
    assert "1 forecasts" in out
    assert "Occupancy forecasting" in out and "mIoU" in out  # gem-eval's tables: the bag holds GT
    result = tmp_path / f"{bag.name}_gem"
    msgs: dict[str, list] = {}
    with AnyReader([result], default_typestore=bag_typestore()) as reader:
        for conn, ts, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((ts, reader.deserialize(raw, conn.msgtype)))
    assert set(msgs) == {gem_occupancy_topic(0.5), gem_occupancy_topic(1.0), GEM_PLAN_TOPIC, GEM_GAUSSIANS_TOPIC}
    assert all(len(v) == 1 for v in msgs.values())
    ts, cloud = msgs[gem_occupancy_topic(1.0)][0]
    assert m.stamp_to_ns(cloud.header.stamp) == ts and cloud.header.frame_id == "base_link"
    pts = m.parse_pointcloud2(cloud)
    assert pts.dtype.names == ("x", "y", "z", "label", "probability")
    assert len(pts) > 0 and (pts["label"] < 17).all() and ((pts["probability"] >= 0) & (pts["probability"] <= 1)).all()
    _, plan = msgs[GEM_PLAN_TOPIC][0]
    assert len(plan.poses) == SMALL.num_waypoints + 1  # t = 0, dt, ..., K·dt, as gem_node's ~/plan
    assert all(m.stamp_to_ns(p.header.stamp) == ts for p in plan.poses)  # every pose at the observation
    assert m.path_positions(plan)[0].tolist() == [0.0, 0.0, 0.0]
    yaw = [2 * np.arctan2(p.pose.orientation.z, p.pose.orientation.w) for p in plan.poses]
    assert np.isfinite(yaw).all()
    _, world = msgs[GEM_GAUSSIANS_TOPIC][0]
    arrays = m.parse_gaussian_world(world)
    assert world.num_gaussians == SMALL.num_gaussians and arrays["means"].shape == (SMALL.num_gaussians, 3)
    np.testing.assert_allclose(arrays["class_probs"].sum(1), 1.0, rtol=1e-4)


def test_bag_infer_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert infer_main([str(tmp_path / "missing"), "--out", str(tmp_path)]) == 1
    assert "not a rosbag2 folder" in capsys.readouterr().err


def test_written_clouds_are_sliced_in_the_observation_frame() -> None:
    """The engine's clouds carry base_link at the observation: a parked primitive stays where it was observed
    at every horizon, while the scoring frame (ego at each time, as the ground truth) sees it move back."""
    import torch

    from gem_core.gaussians import GaussianWorld
    from gem_core.streaming import Forecast, OccupancyFrame, StreamingEngine

    one = lambda *v: torch.tensor(v, dtype=torch.float32)[None, None]  # noqa: E731
    parked = GaussianWorld(means=one(5.0, 2.0, 0.5), t_anchor=one(1.0)[..., 0], vel_ego=one(-5.0, 0.0, 0.0),
                           vel_dyn=one(0.0, 0.0, 0.0), alpha=one(0.0)[..., 0], scales=one(0.3, 0.3, 0.3),
                           quats=one(1.0, 0.0, 0.0, 0.0), sigma_t=one(10.0)[..., 0], opacity=one(0.99)[..., 0],
                           logits=torch.zeros(1, 1, 18))
    engine = StreamingEngine.load(SMALL, "", "cpu")
    forecast = Forecast(parked, torch.zeros(1, SMALL.num_waypoints, 2), 0, 3.0, np.eye(4))
    observed = engine.occupancy(forecast, [1.0, 3.0], 0.3)
    scored = engine.occupancy(forecast, [0.5, 3.0], 0.3, frame=OccupancyFrame.EGO_AT_TIME)
    centre = lambda v: v.centres.mean(0).tolist()  # noqa: E731
    assert all(len(v.centres) for v in observed + scored)
    np.testing.assert_allclose(centre(observed[0]), [10.0, 2.0, 0.5], atol=0.25)   # observation frame: it stays put
    np.testing.assert_allclose(centre(observed[1]), [10.0, 2.0, 0.5], atol=0.25)
    np.testing.assert_allclose(centre(scored[0]), [7.5, 2.0, 0.5], atol=0.25)      # ego frame at 0.5 s and 3 s
    np.testing.assert_allclose(centre(scored[1]), [-5.0, 2.0, 0.5], atol=0.25)


def test_bag_infer_starts_a_lidar_model_at_the_bags_clouds(bag: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
    """A LiDAR-initialised model (tiny SMALL_LIDAR) reads /lidar_top/points by gem_node's rule: the cloud
    nearest the keyframe (within lidar_tolerance), in base_link by /tf_static, starts the anchors; the
    written world's Gaussians lie on that cloud's in-grid points (a random model keeps its anchors)."""
    from dataclasses import replace

    import torch

    from bags.infer import InferOptions, read_context, run_inference
    from gem_core.config import SMALL_LIDAR
    from gem_core.ingest.tf_tree import StaticTransforms, transform_points
    from gem_core.streaming import StreamingEngine
    from gem_ros.topics import LIDAR_TOPIC, TF_STATIC_TOPIC

    torch.set_num_threads(1)
    cfg = replace(SMALL_LIDAR, num_gaussians=256, image_size=(64, 112))
    engine = StreamingEngine.load(cfg, "", "cpu", "float32", encoder_runtime="torch")
    out, count, _ = run_inference(bag, tmp_path, engine, InferOptions((0.5,), max_inferences=1, progress=False,
                                                                      score=False))
    assert count == 1
    assert f"1 of 1 forecasts started their anchors at {LIDAR_TOPIC} clouds" in capsys.readouterr().err
    with AnyReader([out], default_typestore=bag_typestore()) as reader:
        (conn,) = [c for c in reader.connections if c.topic == GEM_GAUSSIANS_TOPIC]
        ((_, ts, raw),) = list(reader.messages([conn]))
        means = m.parse_gaussian_world(reader.deserialize(raw, conn.msgtype))["means"]
    static, clouds = StaticTransforms(), []
    with AnyReader([bag], default_typestore=bag_typestore()) as reader:
        for conn, _, raw in reader.messages([c for c in reader.connections if c.topic in (LIDAR_TOPIC, TF_STATIC_TOPIC)]):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == TF_STATIC_TOPIC:
                for tf in msg.transforms:
                    static.add(tf.header.frame_id, tf.child_frame_id, m.transform_to_matrix(tf))
            elif abs(m.stamp_to_ns(msg.header.stamp) - ts) <= FeedConfig().lidar_tolerance * NS:
                clouds.append((m.stamp_to_ns(msg.header.stamp), msg.header.frame_id, m.lidar_xyz(msg).points))
        ctx = read_context(reader, bag)
    grid_lo, grid_hi = np.array([-40.0, -40.0, -1.0]), np.array([40.0, 40.0, 5.4])
    gaps = []
    for stamp, frame, pts in clouds:  # the candidates near the observation: the one used lies on the Gaussians
        move = np.linalg.inv(ctx.pose_at(ts)) @ ctx.pose_at(stamp) @ static.lookup("base_link", frame)
        at_observation = transform_points(move, pts)  # lidar_top -> base_link at the cloud -> at the keyframe
        inside = at_observation[((at_observation > grid_lo) & (at_observation < grid_hi)).all(1)]
        gaps.append(np.linalg.norm(inside[:, None] - means[None], axis=-1).min(1).max())
    # every in-grid point of one cloud has a Gaussian on it; random anchors are metres away
    assert clouds and min(gaps) < 0.01 and max(gaps) > 1.0, gaps
