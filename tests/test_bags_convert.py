"""gem-nuscenes-to-bag: convert the fixture, read it back with rosbags AnyReader, and bad input."""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from bags import messages as m
from bags.convert_nuscenes import main as convert_main
from bags.ego_motion import ego_track
from gem_core.sensors import CAMERA_CHANNELS
from gem_ros.topics import (LIDAR_TOPIC, OCC3D_GT_TOPIC, ODOM_TOPIC, TF_STATIC_TOPIC, TF_TOPIC, camera_info_topic,
                            compressed_image_topic, raw_image_topic)
from bags.typestore import bag_typestore
from gem_core.data.nuscenes import NuScenesTables
from gem_core.data.occ3d import dense_ground_truth, load_labels, voxel_centres
from gem_core.geometry import pose_matrix_wxyz
from test_bags_fixture import VERSION, write_nuscenes_fixture


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_nuscenes_fixture(tmp_path_factory.mktemp("nuscenes"), num_scenes=2, duration_s=1.5)


def read_bag(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = defaultdict(list)
    with AnyReader([path], default_typestore=bag_typestore()) as reader:
        for conn, ts, raw in reader.messages():
            out[conn.topic].append((ts, reader.deserialize(raw, conn.msgtype)))
    return out


def convert(dataset: Path, out: Path, *extra: str) -> int:
    return convert_main([str(dataset), "--version", VERSION, "--out", str(out), "--quiet", *extra])


@pytest.fixture(scope="module")
def compressed_bag(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bags")
    assert convert(dataset, out, "--scenes", "scene-0002") == 0
    return out / "scene-0002"


def scene_sample_data(tables: NuScenesTables, scene: str) -> list[dict]:
    tokens = set(tables.scene_by_name(scene)["sample_tokens"])
    return [sd for sd in tables.tables["sample_data"] if sd["sample_token"] in tokens]


def test_compressed_bag_topics_counts_and_stamps(dataset: Path, compressed_bag: Path) -> None:
    tables = NuScenesTables(dataset, VERSION)
    sds = scene_sample_data(tables, "scene-0002")
    per_channel = Counter(sd["channel"] for sd in sds)
    msgs = read_bag(compressed_bag)
    expected = {TF_STATIC_TOPIC, TF_TOPIC, ODOM_TOPIC, LIDAR_TOPIC, OCC3D_GT_TOPIC}
    expected |= {compressed_image_topic(c) for c in CAMERA_CHANNELS} | {camera_info_topic(c) for c in CAMERA_CHANNELS}
    assert set(msgs) == expected
    for ch in CAMERA_CHANNELS:
        assert len(msgs[compressed_image_topic(ch)]) == per_channel[ch]
        assert len(msgs[camera_info_topic(ch)]) == per_channel[ch]
    assert len(msgs[LIDAR_TOPIC]) == per_channel["LIDAR_TOP"]
    assert len(msgs[OCC3D_GT_TOPIC]) == len(tables.scene_by_name("scene-0002")["sample_tokens"])
    assert len(msgs[ODOM_TOPIC]) == len({sd["timestamp"] for sd in sds}) == len(msgs[TF_TOPIC])
    assert len(msgs[TF_STATIC_TOPIC]) == 1
    first = min(sd["timestamp"] for sd in sds) * 1000
    for topic, items in msgs.items():
        stamps = [ts for ts, _ in items]
        assert stamps == sorted(stamps), topic
        for ts, msg in items:
            hdr = msg.transforms[0].header if topic in (TF_TOPIC, TF_STATIC_TOPIC) else msg.header
            assert m.stamp_to_ns(hdr.stamp) == ts, topic
        assert stamps[0] >= first
    assert msgs[TF_STATIC_TOPIC][0][0] == first


def test_frames_and_images_match_the_source(dataset: Path, compressed_bag: Path) -> None:
    tables = NuScenesTables(dataset, VERSION)
    msgs = read_bag(compressed_bag)
    by_stamp = {(sd["channel"], sd["timestamp"] * 1000): sd for sd in scene_sample_data(tables, "scene-0002")}
    for ch in CAMERA_CHANNELS:
        ts, img = msgs[compressed_image_topic(ch)][3]
        sd = by_stamp[(ch, ts)]
        assert img.header.frame_id == f"{ch.lower()}_optical_frame" and img.format == "jpeg"
        assert bytes(img.data) == (dataset / sd["filename"]).read_bytes()  # unchanged JPEG bytes
        _, info = msgs[camera_info_topic(ch)][3]
        np.testing.assert_allclose(m.camera_info_matrix(info), tables.camera_intrinsic(sd["token"]))
        assert (info.width, info.height, info.distortion_model) == (sd["width"], sd["height"], "plumb_bob")
        np.testing.assert_allclose(np.asarray(info.p).reshape(3, 4)[:, :3], m.camera_info_matrix(info))
    for _, odom in msgs[ODOM_TOPIC]:
        assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
    _, cloud = msgs[LIDAR_TOPIC][0]
    assert cloud.header.frame_id == "lidar_top"
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity", "ring"]


def test_static_transforms_equal_calibrated_sensor(dataset: Path, compressed_bag: Path) -> None:
    """REP 103: base_link -> cam_x (body: x forward, y left, z up) -> cam_x_optical_frame; the composed chain is
    nuScenes' calibrated_sensor pose (its camera coordinates are optical); the lidar hangs off base_link."""
    from gem_core.ingest.tf_tree import OPTICAL_IN_BODY, StaticTransforms

    tables = NuScenesTables(dataset, VERSION)
    msgs = read_bag(compressed_bag)
    (_, tf_static), = msgs[TF_STATIC_TOPIC]
    by_child = {t.child_frame_id: t for t in tf_static.transforms}
    cams = {c.lower() for c in CAMERA_CHANNELS}
    assert set(by_child) == cams | {f"{c}_optical_frame" for c in cams} | {"lidar_top"}
    tree = StaticTransforms()
    for t in tf_static.transforms:
        tree.add(t.header.frame_id, t.child_frame_id, m.transform_to_matrix(t))
    for cs in tables.tables["calibrated_sensor"]:
        channel = tables.get("sensor", cs["sensor_token"])["channel"].lower()
        frame = f"{channel}_optical_frame" if channel in cams else channel
        assert by_child[channel].header.frame_id == "base_link"
        expected = pose_matrix_wxyz(cs["translation"], cs["rotation"])
        np.testing.assert_allclose(tree.lookup("base_link", frame), expected, atol=1e-9)
        if channel in cams:
            assert by_child[frame].header.frame_id == channel
            body = tree.lookup("base_link", channel)[:3, :3]
            np.testing.assert_allclose(body @ OPTICAL_IN_BODY, expected[:3, :3], atol=1e-9)
            # the body frame's x axis is the optical z axis (the viewing direction)
            np.testing.assert_allclose(body[:, 0], expected[:3, 2], atol=1e-9)
    for ch in CAMERA_CHANNELS:
        (_, img), (_, info) = msgs[compressed_image_topic(ch)][0], msgs[camera_info_topic(ch)][0]
        assert img.header.frame_id == info.header.frame_id == f"{ch.lower()}_optical_frame"


def test_odometry_twist_is_the_body_frame_velocity(dataset: Path, compressed_bag: Path) -> None:
    odoms = read_bag(compressed_bag)[ODOM_TOPIC]
    # the fixture ego drives 5 m/s forward while yawing at 0.2 rad/s
    for _, odom in odoms[2:-2]:
        lin, ang = odom.twist.twist.linear, odom.twist.twist.angular
        np.testing.assert_allclose([lin.x, lin.y, lin.z], [5.0, 0.0, 0.0], atol=0.02)
        np.testing.assert_allclose([ang.x, ang.y, ang.z], [0.0, 0.0, 0.2], atol=1e-3)


def test_ego_track_dedupes_and_sorts() -> None:
    track = ego_track([30, 10, 10, 20], [[3, 0, 0], [1, 0, 0], [9, 9, 9], [2, 0, 0]], [[1, 0, 0, 0]] * 4)
    assert track.stamps_ns.tolist() == [10_000, 20_000, 30_000]
    np.testing.assert_allclose(track.translations[:, 0], [1, 2, 3])


def test_occ3d_ground_truth_cloud(dataset: Path, compressed_bag: Path) -> None:
    tables = NuScenesTables(dataset, VERSION)
    token = tables.scene_by_name("scene-0002")["sample_tokens"][1]
    ts, cloud = read_bag(compressed_bag)[OCC3D_GT_TOPIC][1]
    lidar_sd = tables.get("sample_data", tables.get("sample", token)["data"]["LIDAR_TOP"])
    assert ts == lidar_sd["timestamp"] * 1000 and cloud.header.frame_id == "base_link"
    pts = m.parse_pointcloud2(cloud)
    assert pts.dtype.names == ("x", "y", "z", "label", "visible")
    labels = load_labels(dataset / "gts" / "scene-0002" / token / "labels.npz")
    listed = (labels.semantics != 17) | labels.mask_camera
    assert len(pts) == listed.sum() and (pts["label"] != 17).sum() == (labels.semantics != 17).sum()
    centres = voxel_centres()[listed]
    np.testing.assert_allclose(np.stack([pts["x"], pts["y"], pts["z"]], 1), centres, atol=1e-5)
    np.testing.assert_array_equal(pts["label"], labels.semantics[listed])
    np.testing.assert_array_equal(pts["visible"], labels.mask_camera[listed])
    semantics, mask = dense_ground_truth(pts)
    np.testing.assert_array_equal(semantics, labels.semantics)
    np.testing.assert_array_equal(mask, labels.mask_camera)


def test_raw_images_sqlite3_pixels_equal_the_jpeg(dataset: Path, tmp_path: Path) -> None:
    assert convert(dataset, tmp_path, "--scenes", "scene-0001", "--raw-images", "--storage", "sqlite3") == 0
    bag = tmp_path / "scene-0001"
    assert list(bag.glob("*.db3"))
    tables = NuScenesTables(dataset, VERSION)
    by_stamp = {(sd["channel"], sd["timestamp"] * 1000): sd for sd in scene_sample_data(tables, "scene-0001")}
    msgs = read_bag(bag)
    assert not any(t.endswith("/compressed") for t in msgs)
    for ch in ("CAM_FRONT", "CAM_BACK_LEFT"):
        ts, img = msgs[raw_image_topic(ch)][2]
        assert img.encoding == "bgr8"
        pixels = m.image_to_bgr(img)
        source = cv2.imread(str(dataset / by_stamp[(ch, ts)]["filename"]), cv2.IMREAD_COLOR)
        assert pixels.shape == source.shape
        np.testing.assert_array_equal(pixels[5, 7], source[5, 7])
        np.testing.assert_array_equal(pixels, source)


def test_pointcloud_and_gaussian_world_round_trip() -> None:
    rng = np.random.default_rng(0)
    pts = m.occupancy_points(rng.normal(size=(7, 3)), rng.integers(0, 17, 7), probability=rng.uniform(size=7))
    back = m.parse_pointcloud2(m.deserialize(m.serialize(m.pointcloud2(123, "base_link", pts)),
                                             "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(back, pts)
    q = 5
    quats = rng.normal(size=(q, 4))
    arrays = {"means": rng.normal(size=(q, 3)), "t_anchor": rng.uniform(size=q), "vel_ego": rng.normal(size=(q, 3)),
              "vel_dyn": rng.normal(size=(q, 3)), "alpha": rng.uniform(size=q), "scales": rng.uniform(size=(q, 3)),
              "rotations": quats / np.linalg.norm(quats, axis=1, keepdims=True), "sigma_t": rng.uniform(size=q),
              "opacity": rng.uniform(size=q), "class_probs": rng.dirichlet(np.ones(18), size=q)}
    msg = m.gaussian_world(5, "base_link", arrays, 3.0, [f"c{i}" for i in range(18)])
    np.testing.assert_allclose(np.asarray(msg.rotations).reshape(q, 4)[:, 3], arrays["rotations"][:, 0], rtol=1e-6)
    back = m.parse_gaussian_world(m.deserialize(m.serialize(msg), "gem_msgs/msg/GaussianWorld"))
    for k, v in arrays.items():
        np.testing.assert_allclose(back[k], v.astype(np.float32), rtol=1e-6, err_msg=k)


# ------------------------------------------------------------------------------------------ bad input
def _leftovers(out: Path) -> list[Path]:
    return list(out.iterdir()) if out.exists() else []


def test_missing_image_file_is_named_and_leaves_no_bag(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = write_nuscenes_fixture(tmp_path / "ns", duration_s=1.0, with_occ3d=False)
    victim = sorted((root / "sweeps" / "CAM_BACK").iterdir())[2]
    victim.unlink()
    assert convert(root, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert str(victim) in err and "does not exist" in err
    assert _leftovers(tmp_path / "out") == []


def test_truncated_jpeg_with_raw_images(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = write_nuscenes_fixture(tmp_path / "ns", duration_s=1.0, with_occ3d=False)
    victim = sorted((root / "samples" / "CAM_FRONT").iterdir())[1]
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    assert convert(root, tmp_path / "out", "--raw-images") == 1
    err = capsys.readouterr().err
    assert str(victim) in err and "truncated" in err
    assert _leftovers(tmp_path / "out") == []  # the partial bag was removed


def test_dangling_ego_pose_token(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = write_nuscenes_fixture(tmp_path / "ns", duration_s=1.0, with_occ3d=False)
    table = root / VERSION / "sample_data.json"
    records = json.loads(table.read_text())
    records[4]["ego_pose_token"] = "feedbeef"
    table.write_text(json.dumps(records))
    assert convert(root, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert records[4]["token"] in err and "feedbeef" in err and "ego_pose.json" in err
    assert _leftovers(tmp_path / "out") == []


def test_unknown_scene_and_existing_bag(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert convert(dataset, tmp_path, "--scenes", "scene-9999") == 1
    assert "scene-9999" in capsys.readouterr().err
    assert convert(dataset, tmp_path, "--scenes", "scene-0001") == 0
    assert convert(dataset, tmp_path, "--scenes", "scene-0001") == 1
    assert "exists already" in capsys.readouterr().err
    assert convert(dataset, tmp_path, "--scenes", "scene-0001", "--overwrite") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene-0001"]


def test_metadata_offers_the_recorded_qos(compressed_bag: Path) -> None:
    """ros2 bag play republishes with the offered QoS of metadata.yaml: /tf_static must be transient local
    (else RViz, tf2 and gem_node, all transient-local subscribers, never receive it), the rest reliable."""
    import yaml

    meta = yaml.safe_load((compressed_bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    offered = {}
    for entry in meta["topics_with_message_count"]:
        qos = entry["topic_metadata"]["offered_qos_profiles"]
        offered[entry["topic_metadata"]["name"]] = yaml.safe_load(qos) if isinstance(qos, str) else qos
    assert set(offered) >= {TF_STATIC_TOPIC, TF_TOPIC, ODOM_TOPIC}
    for topic, profiles in offered.items():
        assert len(profiles) == 1, (topic, profiles)
        (p,) = profiles
        assert p["reliability"] == "reliable" and p["history"] == "keep_last", (topic, p)
        assert p["durability"] == ("transient_local" if topic == TF_STATIC_TOPIC else "volatile"), (topic, p)
    # rosbags reads the offer back as a Qos (what a player sees)
    with AnyReader([compressed_bag], default_typestore=bag_typestore()) as reader:
        (conn,) = [c for c in reader.connections if c.topic == TF_STATIC_TOPIC]
        assert conn.ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
