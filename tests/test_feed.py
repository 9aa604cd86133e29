"""The ingestion policy's wait for odometry (gem_core.ingest.feed.KeyframeFeed, gem_node's and gem-bag-infer's):
a frame waits for an odometry sample stamped at or after it for up to ``odom_wait`` seconds of younger frames, so
odometry that arrives late (a node whose odometry callbacks fall behind its camera callbacks on a loaded CPU)
poses every frame exactly as odometry in stamp order does, and keyframes stay on the same frames."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gem_core.ingest.errors import RejectReason
from gem_core.ingest.feed import FeedConfig, KeyframeFeed
from gem_core.ingest.sync import NS

CAMERA_HZ = 12
FRAME_NS = NS // CAMERA_HZ
CFG = FeedConfig(num_cameras=1)


def pose_at(stamp_ns: int) -> np.ndarray:
    """A pose that names its stamp: x = 10 m/s · t."""
    p = np.eye(4)
    p[0, 3] = 10.0 * stamp_ns / NS
    return p


def run(lag_frames: int, frames: int = 60, cfg: FeedConfig = CFG, odometry: bool = True) -> tuple[KeyframeFeed, dict]:
    """Feed ``frames`` camera frames at 12 Hz with one odometry sample per frame (same stamps) that arrives
    ``lag_frames`` frames after its frame's image. Returns the feed and {stamp of each kept keyframe: pose x}."""
    feed = KeyframeFeed(cfg)
    kept: dict[int, float] = {}
    stamps = [k * FRAME_NS for k in range(frames)]

    def take(posed) -> None:
        for frame in posed:
            if feed.wants(frame) and feed.keep(frame):
                kept[frame.stamp_ns] = float(frame.pose[0, 3])

    for k, stamp in enumerate(stamps):
        take(feed.add_image(0, stamp, None).posed)
        if odometry and k >= lag_frames:
            late = stamps[k - lag_frames]
            take(feed.add_odometry(late, pose_at(late)))
    if odometry:
        for late in stamps[len(stamps) - lag_frames:]:
            take(feed.add_odometry(late, pose_at(late)))
    return feed, kept


def test_odometry_that_arrives_late_poses_the_same_keyframes() -> None:
    _, in_order = run(lag_frames=0)
    assert len(in_order) >= 9 and list(in_order) == [k * 6 * FRAME_NS for k in range(len(in_order))]
    for lag in (1, 3, 6, 11):  # up to 0.92 s late (odom_wait 1 s); the old 3-frame wait lost keyframes from 4 on
        feed, late = run(lag_frames=lag)
        assert late == in_order, f"odometry {lag} frames late"
        assert not feed.rejected, dict(feed.rejected)
    assert all(x == pytest.approx(10.0 * s / NS) for s, x in in_order.items())  # each frame its own sample


def test_frames_without_odometry_are_dropped_after_odom_wait() -> None:
    feed, kept = run(lag_frames=0, frames=40, odometry=False)
    assert not kept
    held = len(feed.pending)
    assert held == CAMERA_HZ * CFG.odom_wait + 1  # the frames within odom_wait of the newest, no more
    assert feed.rejected[RejectReason.NO_ODOMETRY] == 40 - held
    # a shorter wait holds fewer frames, and odometry later than it drops frames as the bag tool would
    short = replace(CFG, odom_wait=0.25)
    feed, kept = run(lag_frames=0, frames=40, cfg=short, odometry=False)
    assert len(feed.pending) == 4
    feed, kept = run(lag_frames=8, cfg=short)  # 0.67 s late: no sample within odom_tolerance when it stops waiting
    assert feed.rejected[RejectReason.NO_ODOMETRY] > 0


def test_odom_wait_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="odom_wait"):
        FeedConfig(odom_wait=-0.1)


def keyframes(frame_ns: float, frames: int, lose: set[int] = frozenset()) -> list[int]:
    """Stamps of the keyframes kept from ``frames`` camera frames ``frame_ns`` apart, each with its odometry;
    a wanted frame whose index is in ``lose`` is lost as a bad image is (rejected instead of kept)."""
    from gem_core.ingest.errors import InputRejected

    feed = KeyframeFeed(CFG)
    kept: list[int] = []
    for k in range(frames):
        stamp = int(round(k * frame_ns))
        posed = feed.add_image(0, stamp, None).posed + feed.add_odometry(stamp, pose_at(stamp))
        for frame in posed:
            if not feed.wants(frame):
                continue
            if k in lose:
                feed.reject(InputRejected(RejectReason.UNDECODABLE_IMAGE, "not a JPEG", camera=0))
            elif feed.keep(frame):
                kept.append(frame.stamp_ns)
    return kept


def test_a_lost_keyframe_does_not_move_the_later_ones() -> None:
    """A keyframe lost to a bad image is stood in for by the next frame; the keyframes after it stay on the
    0.5 s grid (before, each later keyframe moved by one camera frame, and two losses put them more than the
    0.1 s gem-bag-infer matches labels within off the dataset's keyframes)."""
    grid = [k * 6 * FRAME_NS for k in range(10)]
    assert keyframes(FRAME_NS, 60) == grid
    lost = keyframes(FRAME_NS, 60, lose={12, 36})          # the keyframes at 1.0 s and 3.0 s
    assert lost == [s if s not in (grid[2], grid[6]) else s + FRAME_NS for s in grid]
    assert len(keyframes(FRAME_NS, 60, lose={12, 13})) == 10   # two frames lost: the third stands in


def test_keyframes_follow_a_stream_whose_period_drifts() -> None:
    """The grid is phased on the last keyframe kept on its time, so a camera a little slower than 12 Hz (as a
    recorded stream drifts against the nominal rate) keeps every 6th frame, as the rule before the grid did."""
    slow = FRAME_NS * 1.012                                    # 6 frames = 0.506 s
    assert keyframes(slow, 90) == [int(round(k * 6 * slow)) for k in range(15)]
