"""gem-bag-infer over a converted fixture bag, and the pure-python synchroniser / history."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from bags import messages as m
from bags.convert_nuscenes import main as convert_main
from bags.infer import main as infer_main
from bags.sync import FrameHistory, KeyframeSynchroniser, SyncedFrame
from bags.topics import GEM_GAUSSIANS_TOPIC, GEM_PLAN_TOPIC, occupancy_topic
from bags.typestore import bag_typestore
from gem_core.config import SMALL
from test_bags_fixture import VERSION, write_nuscenes_fixture

MS = 1_000_000


def test_synchroniser_groups_within_slop_and_drops_stragglers() -> None:
    sync = KeyframeSynchroniser(["a", "b", "c"], slop_ns=30 * MS)
    assert sync.add("a", 0, "a0") is None
    assert sync.add("a", 100 * MS, "a1") is None
    assert sync.add("b", 110 * MS, "b1") is None
    frame = sync.add("c", 120 * MS, "c1")
    assert frame is not None and frame.payloads == {"a": "a1", "b": "b1", "c": "c1"}
    assert frame.stamp_ns == 120 * MS
    assert all(not q for q in sync.queues.values())  # a0 was dropped as unmatched
    assert sync.add("a", 200 * MS, "a2") is None and sync.add("b", 300 * MS, "b3") is None
    assert sync.add("c", 301 * MS, "c3") is None  # a2 too far from the others: dropped, a3 awaited
    assert sync.add("a", 305 * MS, "a3").payloads == {"a": "a3", "b": "b3", "c": "c3"}


def test_history_selects_frames_half_a_second_apart() -> None:
    hist = FrameHistory(num_frames=5, frame_dt=0.5, tolerance=0.05)
    for i in range(30):  # 12 Hz
        hist.push(SyncedFrame(int(i * 1e9 / 12), {}, {}))
        if i == 20:
            assert hist.select() is None  # 1.67 s: not yet 2 s of history
    picked = hist.select()
    assert picked is not None
    stamps = np.array([f.stamp_ns for f in picked]) * 1e-9
    np.testing.assert_allclose(np.diff(stamps), 0.5, atol=0.05)
    assert hist.frames[-1].stamp_ns - hist.frames[0].stamp_ns <= hist.span_ns
    hist.push(SyncedFrame(0, {}, {}))  # time went backwards (a looped bag): history restarts
    assert len(hist.frames) == 1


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
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "1 forecasts" in out
    assert "Occupancy forecasting" in out and "mIoU" in out  # gem-eval's tables: the bag holds GT
    result = tmp_path / f"{bag.name}_gem"
    msgs: dict[str, list] = {}
    with AnyReader([result], default_typestore=bag_typestore()) as reader:
        for conn, ts, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((ts, reader.deserialize(raw, conn.msgtype)))
    assert set(msgs) == {occupancy_topic(0.5), occupancy_topic(1.0), GEM_PLAN_TOPIC, GEM_GAUSSIANS_TOPIC}
    assert all(len(v) == 1 for v in msgs.values())
    ts, cloud = msgs[occupancy_topic(1.0)][0]
    assert m.stamp_to_ns(cloud.header.stamp) == ts and cloud.header.frame_id == "base_link"
    pts = m.parse_pointcloud2(cloud)
    assert pts.dtype.names == ("x", "y", "z", "label", "probability")
    assert len(pts) > 0 and (pts["label"] < 17).all() and ((pts["probability"] >= 0) & (pts["probability"] <= 1)).all()
    _, plan = msgs[GEM_PLAN_TOPIC][0]
    assert len(plan.poses) == SMALL.num_waypoints
    assert m.stamp_to_ns(plan.poses[0].header.stamp) == ts + int(SMALL.frame_dt * 1e9)
    _, world = msgs[GEM_GAUSSIANS_TOPIC][0]
    arrays = m.parse_gaussian_world(world)
    assert world.num_gaussians == SMALL.num_gaussians and arrays["means"].shape == (SMALL.num_gaussians, 3)
    np.testing.assert_allclose(arrays["class_probs"].sum(1), 1.0, rtol=1e-4)


def test_bag_infer_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert infer_main([str(tmp_path / "missing"), "--out", str(tmp_path)]) == 1
    assert "not a rosbag2 folder" in capsys.readouterr().err
