"""gem-nuscenes-to-bag: nuScenes (+ Occ3D ground truth) -> one rosbag2 per scene.

Each bag holds, with header stamps equal to bag timestamps (dataset µs -> ns):
  * ``/<channel>/image_raw/compressed`` (CompressedImage, the stored JPEG bytes, format "jpeg") or, with
    ``--raw-images``, ``/<channel>/image_raw`` (Image bgr8); and ``/<channel>/camera_info`` — for every
    camera sample_data (keyframes and sweeps), in the camera's REP 103 optical frame ``<channel>_optical_frame``;
  * ``/tf_static``: one TFMessage base_link -> every sensor frame (cameras: base_link -> ``<channel>`` body
    frame -> ``<channel>_optical_frame``), stamped at the scene's first time;
  * ``/odom`` (Odometry odom -> base_link, body-frame twist) and ``/tf`` odom -> base_link, from every
    sample_data's ego pose, deduplicated and sorted. nuScenes' ego poses are localised against its maps
    (drift-free, continuous): they serve as odom (REP 105: continuous, locally accurate), and no map frame
    is published, since gem_node only needs a smooth ego pose over its 2 s of history;
  * ``/lidar_top/points`` (PointCloud2 x, y, z, intensity, ring; frame lidar_top) when LIDAR_TOP exists;
  * ``/occ3d/ground_truth`` (PointCloud2 of voxel centres x, y, z float32 + label uint8 + visible uint8 =
    mask_camera; frame base_link; stamped at the keyframe's LIDAR_TOP time) when ``gts/<scene>/`` exists.
    It holds every occupied voxel (label != 17) and also the camera-visible free voxels (label 17), so
    the dense labels and the camera mask can be rebuilt (voxels not listed: free, not visible).
metadata.yaml's custom_data records the source (``gem.scene_name``, ``gem.scene_token``, ...).

Example:
    gem-nuscenes-to-bag /data/nuscenes --version v1.0-mini --out bags_out --scenes scene-0061
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from bags import messages as m
from bags.bag_writer import STORAGE_PLUGINS, AtomicBagWriter
from bags.nuscenes_scene import SceneStreams, SensorFrame, gather_scene
from gem_core.sensors import CAMERA_CHANNELS, LIDAR_CHANNEL
from gem_ros.topics import (BASE_FRAME, LIDAR_TOPIC, OCC3D_GT_TOPIC, ODOM_FRAME, ODOM_TOPIC, TF_STATIC_TOPIC,
                            TF_TOPIC, camera_info_topic, compressed_image_topic, frame_id, optical_frame_id,
                            raw_image_topic)
from gem_core.classes import FREE
from gem_core.geometry import quat_wxyz_from_rotation, rotation_from_quat_wxyz
from gem_core.ingest.tf_tree import OPTICAL_IN_BODY, OPTICAL_IN_BODY_WXYZ
from gem_core.config import OCC3D_GRID
from gem_core.data.nuscenes import NuScenesFormatError, NuScenesTables
from gem_core.data.occ3d import Occ3DFormatError, Occ3DLocator, load_labels, voxel_centres
from gem_core.data.paths import UnsafePathError, safe_component

CONVERTER_VERSION = "2"  # 2: REP 103 optical camera frames, offered QoS in metadata.yaml


class ConversionError(RuntimeError):
    """The input cannot be converted; the message names the file, table or token at fault."""


@dataclass(frozen=True)
class ConvertOptions:
    """How scenes are written.

    Attributes:
        storage: ``"mcap"`` or ``"sqlite3"``.
        raw_images: write decoded sensor_msgs/Image bgr8 instead of CompressedImage.
        overwrite: replace existing bags of the same name.
        progress: show a tqdm progress bar.
    """

    storage: str = "mcap"
    raw_images: bool = False
    overwrite: bool = False
    progress: bool = True


# -------------------------------------------------------------------------------------------- JPEG
def read_jpeg(path: Path) -> bytes:
    """The bytes of a JPEG file, checked for the start-of-image and end-of-image markers.

    Raises:
        ConversionError: unreadable, not a JPEG, or truncated (no EOI marker at the end).
    """
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConversionError(f"camera image {path} cannot be read: {exc}") from exc
    if data[:2] != b"\xff\xd8":
        raise ConversionError(f"camera image {path} is not a JPEG (no SOI marker)")
    if data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise ConversionError(f"camera image {path} is truncated (no JPEG EOI marker at its end)")
    return data


def jpeg_size(data: bytes, path: Path) -> tuple[int, int]:
    """(width, height) pixels from a JPEG's start-of-frame segment, without decoding.

    Raises:
        ConversionError: no SOF segment found.
    """
    i = 2
    n = len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            break
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        seg_len = int.from_bytes(data[i + 2:i + 4], "big")
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            height = int.from_bytes(data[i + 5:i + 7], "big")
            width = int.from_bytes(data[i + 7:i + 9], "big")
            return width, height
        i += 2 + seg_len
    raise ConversionError(f"camera image {path}: no JPEG start-of-frame segment found")


def decode_jpeg(data: bytes, path: Path) -> np.ndarray:
    """[H, W, 3] uint8 BGR pixels of checked JPEG bytes.

    Raises:
        ConversionError: OpenCV cannot decode it.
    """
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ConversionError(f"camera image {path} cannot be decoded as JPEG")
    return img


# ------------------------------------------------------------------------------------------- lidar
def read_lidar_bin(path: Path) -> np.ndarray:
    """[N, 5] float32 (x, y, z, intensity, ring) of a nuScenes ``.pcd.bin``.

    Raises:
        ConversionError: unreadable or a size that is not a multiple of 5 float32.
    """
    try:
        raw = np.fromfile(path, dtype="<f4")
    except OSError as exc:
        raise ConversionError(f"lidar file {path} cannot be read: {exc}") from exc
    if raw.size % 5:
        raise ConversionError(f"lidar file {path} holds {raw.size} float32, not a multiple of 5 "
                              "(x, y, z, intensity, ring)")
    return raw.reshape(-1, 5)


# ------------------------------------------------------------------------------------------ scenes
Event = tuple[int, int, str, Callable[[], Any]]  # (stamp ns, tie-break order, topic, message builder)


def camera_messages(f: SensorFrame, frame: str, k: np.ndarray, raw_images: bool) -> tuple[Any, Any]:
    """(image message, CameraInfo) of one camera sample_data.

    Raises:
        ConversionError: unreadable/truncated JPEG, or a size disagreeing with sample_data.json.
    """
    data = read_jpeg(f.path)
    if raw_images:
        img = decode_jpeg(data, f.path)
        width, height = img.shape[1], img.shape[0]
        image = m.image_bgr8(f.stamp_ns, frame, img)
    else:
        width, height = jpeg_size(data, f.path)
        image = m.compressed_image(f.stamp_ns, frame, data, "jpeg")
    if (f.width and f.width != width) or (f.height and f.height != height):
        raise ConversionError(f"sample_data {f.token}: width/height {f.width}x{f.height} in sample_data.json "
                              f"disagree with the image {f.path} ({width}x{height})")
    return image, m.camera_info(f.stamp_ns, frame, k, width, height)


def _camera_events(streams: SceneStreams, opts: ConvertOptions) -> list[Event]:
    events: list[Event] = []
    for channel, frames in streams.cameras.items():
        frame = optical_frame_id(channel)  # REP 103: images and CameraInfo in the optical frame
        k = streams.extrinsics[channel].camera_intrinsic
        image_topic = raw_image_topic(channel) if opts.raw_images else compressed_image_topic(channel)
        info_topic = camera_info_topic(channel)
        for f in frames:
            pending: dict[str, Any] = {}  # the CameraInfo built with the image, written right after it

            def image_msg(f: SensorFrame = f, pending: dict = pending, frame: str = frame, k: Any = k) -> Any:
                image, pending["info"] = camera_messages(f, frame, k, opts.raw_images)
                return image

            events.append((f.stamp_ns, 0, image_topic, image_msg))
            events.append((f.stamp_ns, 1, info_topic, lambda pending=pending: pending.pop("info")))
    return events


def _ego_events(streams: SceneStreams) -> list[Event]:
    ego = streams.ego
    events: list[Event] = []
    for i in range(len(ego)):
        ns = int(ego.stamps_ns[i])
        events.append((ns, 2, ODOM_TOPIC, lambda i=i, ns=ns: m.odometry(
            ns, ego.translations[i], ego.rotations[i], ego.linear[i], ego.angular[i], ODOM_FRAME, BASE_FRAME)))
        events.append((ns, 3, TF_TOPIC, lambda i=i, ns=ns: m.tf_message([m.transform_stamped(
            ns, ODOM_FRAME, BASE_FRAME, ego.translations[i], ego.rotations[i])])))
    return events


def _lidar_events(streams: SceneStreams) -> list[Event]:
    frame = frame_id(LIDAR_CHANNEL)
    return [(f.stamp_ns, 4, LIDAR_TOPIC,
             lambda f=f: m.pointcloud2(f.stamp_ns, frame, m.lidar_points(read_lidar_bin(f.path))))
            for f in streams.lidar]


def _occ3d_events(streams: SceneStreams) -> list[Event]:
    keyframes = [kf for kf in streams.keyframes if kf.labels_path is not None]
    if not keyframes:
        return []
    centres = voxel_centres(OCC3D_GRID).astype(np.float32)

    def build(path: Path, ns: int) -> Any:
        try:
            labels = load_labels(path, OCC3D_GRID)
        except (Occ3DFormatError, FileNotFoundError) as exc:
            raise ConversionError(str(exc)) from exc
        # occupied voxels, plus the camera-visible free ones (label 17) so that the camera mask is complete
        keep = (labels.semantics != FREE) | labels.mask_camera
        pts = m.occupancy_points(centres[keep], labels.semantics[keep],
                                 visible=labels.mask_camera[keep].astype(np.uint8))
        return m.pointcloud2(ns, BASE_FRAME, pts)

    return [(kf.stamp_ns, 5, OCC3D_GT_TOPIC, lambda kf=kf: build(kf.labels_path, kf.stamp_ns)) for kf in keyframes]


def _static_tf(streams: SceneStreams) -> Any:
    """base_link -> each sensor. A camera's calibrated_sensor pose is its optical frame's (nuScenes camera
    coordinates are x right, y down, z forward): REP 103 hangs it as base_link -> cam_x (body frame: x forward,
    y left, z up) -> cam_x_optical_frame (the fixed OPTICAL_IN_BODY rotation)."""
    ns = streams.first_stamp_ns
    transforms = []
    for ch, ex in sorted(streams.extrinsics.items()):
        if ch not in CAMERA_CHANNELS:
            transforms.append(m.transform_stamped(ns, BASE_FRAME, frame_id(ch), ex.translation, ex.rotation_wxyz))
            continue
        optical = rotation_from_quat_wxyz(ex.rotation_wxyz)
        body = quat_wxyz_from_rotation(optical @ OPTICAL_IN_BODY.T).tolist()
        transforms.append(m.transform_stamped(ns, BASE_FRAME, frame_id(ch), ex.translation, body))
        transforms.append(m.transform_stamped(ns, frame_id(ch), optical_frame_id(ch), (0.0, 0.0, 0.0),
                                              OPTICAL_IN_BODY_WXYZ))
    return m.tf_message(transforms)


def convert_scene(tables: NuScenesTables, scene_name: str, out_dir: Path, opts: ConvertOptions,
                  occ3d: Occ3DLocator | None = None) -> Path:
    """Write the bag of one scene to ``out_dir/<scene_name>`` (atomically) and return its path.

    ``occ3d``: where the Occ3D labels are (None = ``gts/`` inside the nuScenes root).

    Raises:
        ConversionError / NuScenesFormatError: bad input; no bag is left behind.
        UnsafePathError: the scene name is not a plain folder name (``../x``): nothing is written.
        FileExistsError: the bag exists and ``opts.overwrite`` is false.
    """
    safe_component(scene_name, f"scene name in {tables.table_dir / 'scene.json'}")  # it names the bag folder
    streams = gather_scene(tables, scene_name, occ3d)
    events = _camera_events(streams, opts) + _ego_events(streams) + _lidar_events(streams) + _occ3d_events(streams)
    events.sort(key=lambda e: (e[0], e[1]))
    with AtomicBagWriter(out_dir, scene_name, opts.storage, opts.overwrite) as writer:
        writer.set_custom_data("gem.converter_version", CONVERTER_VERSION)
        writer.set_custom_data("gem.dataroot", str(tables.root))
        writer.set_custom_data("gem.nuscenes_version", tables.version)
        writer.set_custom_data("gem.scene_name", streams.name)
        writer.set_custom_data("gem.scene_token", streams.token)
        writer.set_custom_data("gem.image_transport", "raw" if opts.raw_images else "compressed")
        writer.write(TF_STATIC_TOPIC, streams.first_stamp_ns, _static_tf(streams))
        bar = tqdm(events, desc=scene_name, unit="msg", disable=not opts.progress, leave=False)
        for ns, _, topic, make in bar:
            writer.write(topic, ns, make())
    return writer.final_path


def select_scenes(tables: NuScenesTables, names: list[str] | None) -> list[str]:
    """The scene names to convert: ``names`` (checked) or every scene in scene.json order."""
    known = [s["name"] for s in tables.scenes]
    if not names:
        return known
    missing = [n for n in names if n not in known]
    if missing:
        raise ConversionError(f"scene(s) {missing} not in {tables.table_dir / 'scene.json'} (has {known[:10]}"
                              f"{' ...' if len(known) > 10 else ''})")
    return list(names)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gem-nuscenes-to-bag", description=__doc__.split("\n\n")[0])
    p.add_argument("dataroot", type=Path, help="nuScenes root (holds <version>/, samples/, sweeps/, gts/)")
    p.add_argument("--version", default="v1.0-trainval", help="table folder, e.g. v1.0-mini (default %(default)s)")
    p.add_argument("--out", type=Path, required=True, help="output folder; one bag folder per scene")
    p.add_argument("--occ3d-root", type=Path, help="Occ3D-nuScenes folder (gts/, annotations.json) for "
                   "/occ3d/ground_truth (default: the dataroot)")
    p.add_argument("--scenes", nargs="+", metavar="NAME", help="scene names to convert (default: all)")
    p.add_argument("--storage", choices=sorted(STORAGE_PLUGINS), default="mcap", help="rosbag2 storage plugin")
    p.add_argument("--raw-images", action="store_true", help="write decoded sensor_msgs/Image bgr8")
    p.add_argument("--overwrite", action="store_true", help="replace existing bags")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    opts = ConvertOptions(storage=args.storage, raw_images=args.raw_images, overwrite=args.overwrite,
                          progress=not args.quiet)
    try:
        occ3d = Occ3DLocator(args.occ3d_root or args.dataroot)
        tables = NuScenesTables(args.dataroot, args.version)
        names = select_scenes(tables, args.scenes)
        for name in tqdm(names, desc="scenes", unit="scene", disable=opts.progress is False or len(names) < 2):
            t0 = time.perf_counter()
            path = convert_scene(tables, name, args.out, opts, occ3d)
            print(f"{path}  ({time.perf_counter() - t0:.1f} s)", flush=True)
    except (ConversionError, NuScenesFormatError, UnsafePathError, Occ3DFormatError, FileExistsError,
            FileNotFoundError) as exc:
        print(f"gem-nuscenes-to-bag: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
