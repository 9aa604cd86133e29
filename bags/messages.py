"""Bag-side message <-> numpy conversions, as rosbags message objects (no rclpy, no DDS).

Every builder takes plain numpy/python values and returns a message of the bag typestore
(:func:`bags.typestore.bag_typestore`); every parser takes such a message (as deserialised by rosbags)
and returns numpy. Stamps are integer nanoseconds. Quaternions are (w, x, y, z) on the numpy side and
(x, y, z, w) in the messages: the conversion happens here and nowhere else in bags/.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

from bags.typestore import bag_typestore
from gem_core.data.images import ImageConfig, ResizeCrop, decode_network_image, raw_network_image
from gem_core.geometry import pose_matrix_wxyz
from gem_core.ingest.errors import InputRejected, RejectReason
from gem_core.ingest.lidar import CloudField, CloudPoints, packed_points, xyz_points
from gem_core.ingest.sync import NS

# sensor_msgs/PointField datatypes <-> numpy dtypes (little endian).
_POINTFIELD_DTYPES: dict[int, np.dtype] = {
    1: np.dtype("i1"), 2: np.dtype("u1"), 3: np.dtype("<i2"), 4: np.dtype("<u2"),
    5: np.dtype("<i4"), 6: np.dtype("<u4"), 7: np.dtype("<f4"), 8: np.dtype("<f8"),
}
_DTYPE_POINTFIELD: dict[str, int] = {dt.str.lstrip("<|"): code for code, dt in _POINTFIELD_DTYPES.items()}


def _types() -> dict[str, Any]:
    return bag_typestore().types


def serialize(msg: Any) -> bytes:
    """CDR bytes (with the encapsulation header, as rosbag2 stores them) of a typestore message."""
    return bytes(bag_typestore().serialize_cdr(msg, msg.__msgtype__))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    """The typestore message of type ``msgtype`` (e.g. ``"nav_msgs/msg/Odometry"``) from CDR bytes."""
    return bag_typestore().deserialize_cdr(data, msgtype)


# ------------------------------------------------------------------------------------------ stamps
def stamp(ns: int) -> Any:
    """builtin_interfaces/Time from integer nanoseconds (>= 0)."""
    ns = int(ns)
    if ns < 0:
        raise ValueError(f"a ROS stamp must be >= 0 ns, got {ns}")
    return _types()["builtin_interfaces/msg/Time"](sec=ns // NS, nanosec=ns % NS)


def stamp_to_ns(time_msg: Any) -> int:
    """Integer nanoseconds of a builtin_interfaces/Time."""
    return int(time_msg.sec) * NS + int(time_msg.nanosec)


def header(ns: int, frame: str) -> Any:
    """std_msgs/Header with a stamp in nanoseconds and a frame id."""
    return _types()["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)


def clock(ns: int) -> Any:
    """rosgraph_msgs/Clock at ``ns`` nanoseconds."""
    return _types()["rosgraph_msgs/msg/Clock"](clock=stamp(ns))


# ------------------------------------------------------------------------------------------ images
def compressed_image(ns: int, frame: str, data: bytes, fmt: str = "jpeg") -> Any:
    """sensor_msgs/CompressedImage holding ``data`` unchanged (e.g. the stored JPEG bytes)."""
    return _types()["sensor_msgs/msg/CompressedImage"](
        header=header(ns, frame), format=fmt, data=np.frombuffer(data, dtype=np.uint8))


def image_bgr8(ns: int, frame: str, bgr: np.ndarray) -> Any:
    """sensor_msgs/Image (encoding bgr8) from ``bgr``: [H, W, 3] uint8, OpenCV channel order."""
    if bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.dtype != np.uint8:
        raise ValueError(f"bgr8 image must be [H, W, 3] uint8, got {bgr.shape} {bgr.dtype}")
    h, w, _ = bgr.shape
    return _types()["sensor_msgs/msg/Image"](
        header=header(ns, frame), height=h, width=w, encoding="bgr8", is_bigendian=0, step=w * 3,
        data=np.ascontiguousarray(bgr).reshape(-1))


def image_to_bgr(msg: Any) -> np.ndarray:
    """[H, W, 3] uint8 BGR pixels of a sensor_msgs/Image (bgr8, rgb8, mono8) or CompressedImage.

    Raises:
        ValueError: unsupported encoding, or compressed data OpenCV cannot decode.
    """
    if msg.__msgtype__ == "sensor_msgs/msg/CompressedImage":
        img = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"CompressedImage ({msg.format!r}, frame {msg.header.frame_id}) cannot be decoded")
        return img
    enc = msg.encoding
    channels = {"bgr8": 3, "rgb8": 3, "mono8": 1}.get(enc)
    if channels is None:
        raise ValueError(f"unsupported Image encoding {enc!r} (frame {msg.header.frame_id}); use bgr8, rgb8 or mono8")
    rows = np.asarray(msg.data, dtype=np.uint8).reshape(msg.height, msg.step)
    img = rows[:, : msg.width * channels].reshape(msg.height, msg.width, channels)
    if enc == "rgb8":
        return np.ascontiguousarray(img[..., ::-1])
    if enc == "mono8":
        return np.repeat(img, 3, axis=2)
    return np.ascontiguousarray(img)


def network_image(msg: Any, src_size: tuple[int, int], cfg: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """A CompressedImage or Image (rosbags) decoded, resized and cropped to the network input by
    :mod:`gem_core.data.images` (the decoder gem_node uses: the same pixels for the same message).

    Args:
        msg: sensor_msgs/CompressedImage (JPEG/PNG) or sensor_msgs/Image (``RAW_ENCODINGS``).
        src_size: (h, w) pixels the camera's CameraInfo announces.
        cfg: network image size and crop.

    Returns:
        (RGB [H, W, 3] uint8, the transform applied).

    Raises:
        InputRejected: BAD_ENCODING, UNDECODABLE_IMAGE, BAD_SIZE.
    """
    if msg.__msgtype__ == "sensor_msgs/msg/CompressedImage":
        fmt = str(msg.format).lower()
        if fmt and not any(tag in fmt for tag in ("jpeg", "jpg", "png")):
            raise InputRejected(RejectReason.BAD_ENCODING, f"CompressedImage format {msg.format!r} is not jpeg or png")
        return decode_network_image(np.asarray(msg.data, dtype=np.uint8), src_size, cfg)
    return raw_network_image(np.asarray(msg.data, dtype=np.uint8), msg.height, msg.width, msg.step, msg.encoding,
                             src_size, cfg)


def camera_info(ns: int, frame: str, k: np.ndarray, width: int, height: int) -> Any:
    """sensor_msgs/CameraInfo of an undistorted pinhole camera (plumb_bob, zero distortion).

    Args:
        k: [3, 3] camera matrix, pixels. P = [K | 0]; R = identity.
        width, height: image size, pixels.
    """
    k = np.asarray(k, dtype=np.float64)
    if k.shape != (3, 3):
        raise ValueError(f"camera matrix must be 3x3, got {k.shape}")
    p = np.zeros((3, 4))
    p[:, :3] = k
    t = _types()
    return t["sensor_msgs/msg/CameraInfo"](
        header=header(ns, frame), height=int(height), width=int(width), distortion_model="plumb_bob",
        d=np.zeros(5), k=k.reshape(-1), r=np.eye(3).reshape(-1), p=p.reshape(-1), binning_x=0, binning_y=0,
        roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def camera_info_matrix(msg: Any) -> np.ndarray:
    """[3, 3] float64 camera matrix K of a sensor_msgs/CameraInfo."""
    return np.asarray(msg.k, dtype=np.float64).reshape(3, 3)


# ----------------------------------------------------------------------------------------- poses
def _vector3(v: Sequence[float]) -> Any:
    return _types()["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quaternion(q_wxyz: Sequence[float]) -> Any:
    w, x, y, z = (float(c) for c in q_wxyz)
    return _types()["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def quaternion_wxyz(q_msg: Any) -> np.ndarray:
    """(w, x, y, z) float64 [4] of a geometry_msgs/Quaternion."""
    return np.array([q_msg.w, q_msg.x, q_msg.y, q_msg.z], dtype=np.float64)


def _pose(translation: Sequence[float], q_wxyz: Sequence[float]) -> Any:
    t = _types()
    return t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=float(translation[0]), y=float(translation[1]),
                                              z=float(translation[2])),
        orientation=_quaternion(q_wxyz))


def transform_stamped(ns: int, parent: str, child: str, translation: Sequence[float],
                      q_wxyz: Sequence[float]) -> Any:
    """geometry_msgs/TransformStamped: the pose of ``child`` in ``parent`` (maps child -> parent points).

    Args:
        translation: [3] m; q_wxyz: [4] rotation (w, x, y, z).
    """
    t = _types()
    return t["geometry_msgs/msg/TransformStamped"](
        header=header(ns, parent), child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](translation=_vector3(translation), rotation=_quaternion(q_wxyz)))


def tf_message(transforms: Sequence[Any]) -> Any:
    """tf2_msgs/TFMessage holding ``transforms`` (TransformStamped)."""
    return _types()["tf2_msgs/msg/TFMessage"](transforms=list(transforms))


def transform_to_matrix(tf_msg: Any) -> np.ndarray:
    """[4, 4] float64 homogeneous matrix (child -> parent) of a TransformStamped."""
    tr = tf_msg.transform.translation
    return pose_matrix_wxyz([tr.x, tr.y, tr.z], quaternion_wxyz(tf_msg.transform.rotation))


def odometry(ns: int, translation: Sequence[float], q_wxyz: Sequence[float], linear: Sequence[float],
             angular: Sequence[float], frame: str, child: str) -> Any:
    """nav_msgs/Odometry: pose of ``child`` in ``frame``; twist (m/s, rad/s) expressed in ``child``."""
    t = _types()
    cov = np.zeros(36)
    return t["nav_msgs/msg/Odometry"](
        header=header(ns, frame), child_frame_id=child,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(translation, q_wxyz), covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=_vector3(linear), angular=_vector3(angular)),
            covariance=cov.copy()))


def odometry_pose(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(translation [3] m, rotation (w, x, y, z) [4]) of a nav_msgs/Odometry's pose."""
    p = msg.pose.pose.position
    return np.array([p.x, p.y, p.z], dtype=np.float64), quaternion_wxyz(msg.pose.pose.orientation)


def path(ns: int, frame: str, positions: np.ndarray, q_wxyz: np.ndarray | None = None,
         stamps_ns: Sequence[int] | None = None) -> Any:
    """nav_msgs/Path of K poses.

    Args:
        positions: [K, 3] (or [K, 2], z = 0) metres in ``frame``.
        q_wxyz: [K, 4] orientations (w, x, y, z); identity when None.
        stamps_ns: [K] stamps of the poses; all ``ns`` when None.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] not in (2, 3):
        raise ValueError(f"path positions must be [K, 2] or [K, 3], got {positions.shape}")
    if positions.shape[1] == 2:
        positions = np.concatenate([positions, np.zeros((len(positions), 1))], axis=1)
    k = len(positions)
    quats = np.tile([1.0, 0.0, 0.0, 0.0], (k, 1)) if q_wxyz is None else np.asarray(q_wxyz, dtype=np.float64)
    stamps = [ns] * k if stamps_ns is None else list(stamps_ns)
    if quats.shape != (k, 4) or len(stamps) != k:
        raise ValueError(f"path of {k} poses needs [K, 4] quaternions and K stamps, got {quats.shape}, {len(stamps)}")
    t = _types()
    poses = [t["geometry_msgs/msg/PoseStamped"](header=header(s, frame), pose=_pose(p, q))
             for p, q, s in zip(positions, quats, stamps)]
    return t["nav_msgs/msg/Path"](header=header(ns, frame), poses=poses)


def path_positions(msg: Any) -> np.ndarray:
    """[K, 3] float64 positions of a nav_msgs/Path."""
    return np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in msg.poses],
                    dtype=np.float64).reshape(-1, 3)


# ------------------------------------------------------------------------------------ point clouds
def pointcloud2(ns: int, frame: str, points: np.ndarray) -> Any:
    """sensor_msgs/PointCloud2 (unordered: height 1) from a numpy structured array.

    Args:
        points: [N] structured array whose fields become the PointFields, in order, packed (no padding),
            e.g. dtype ``[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")]``.
    """
    if points.dtype.names is None or points.ndim != 1:
        raise ValueError(f"points must be a 1-D structured array, got dtype {points.dtype} shape {points.shape}")
    t = _types()
    fields = []
    for name in points.dtype.names:
        dt, offset = points.dtype.fields[name][:2]
        code = _DTYPE_POINTFIELD.get(dt.str.lstrip("<|"))
        if code is None or dt.byteorder == ">":
            raise ValueError(f"point field {name!r} has unsupported dtype {dt}")
        fields.append(t["sensor_msgs/msg/PointField"](name=name, offset=offset, datatype=code, count=1))
    data = np.ascontiguousarray(points).view(np.uint8).reshape(-1)
    return t["sensor_msgs/msg/PointCloud2"](
        header=header(ns, frame), height=1, width=len(points), fields=fields, is_bigendian=False,
        point_step=points.dtype.itemsize, row_step=points.dtype.itemsize * len(points), data=data,
        is_dense=True)


def parse_pointcloud2(msg: Any) -> np.ndarray:
    """[N] numpy structured array (fields by name, in the message's order) of a sensor_msgs/PointCloud2.

    Raises:
        ValueError: big-endian data, an unknown datatype, or a data size that is not height*row_step.
    """
    if msg.is_bigendian:
        raise ValueError(f"big-endian PointCloud2 (frame {msg.header.frame_id}) is not supported")
    names, formats, offsets = [], [], []
    for f in msg.fields:
        dt = _POINTFIELD_DTYPES.get(int(f.datatype))
        if dt is None:
            raise ValueError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        names.append(f.name)
        formats.append(dt if f.count <= 1 else np.dtype((dt, int(f.count))))
        offsets.append(int(f.offset))
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    raw = np.asarray(msg.data, dtype=np.uint8)
    if raw.size != msg.height * msg.row_step:
        raise ValueError(f"PointCloud2 (frame {msg.header.frame_id}) holds {raw.size} bytes, expected "
                         f"height*row_step = {msg.height * msg.row_step}")
    points = packed_points(raw, int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step))
    return points.view(dtype).copy()


LIDAR_POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")])
OCC3D_GT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1"), ("visible", "u1")])
OCCUPANCY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1"), ("probability", "<f4")])


def lidar_points(xyzir: np.ndarray) -> np.ndarray:
    """LIDAR_TOP points as a structured array (x, y, z, intensity float32; ring uint16).

    Args:
        xyzir: [N, 5] float32 rows of a nuScenes ``.pcd.bin`` (x, y, z m in the lidar frame, intensity,
            ring index).
    """
    out = np.empty(len(xyzir), dtype=LIDAR_POINT_DTYPE)
    for i, name in enumerate(("x", "y", "z", "intensity")):
        out[name] = xyzir[:, i]
    out["ring"] = xyzir[:, 4].astype(np.uint16)
    return out


def lidar_xyz(msg: Any) -> CloudPoints:
    """The finite x, y, z of a LiDAR sensor_msgs/PointCloud2 as gem_node reads them
    (:func:`gem_core.ingest.lidar.xyz_points`): ([P, 3] float32 metres in the cloud's frame, non-finite dropped).

    Raises:
        InputRejected: BAD_POINT_CLOUD (no float x, y, z field, a field outside point_step, too few bytes).
    """
    fields = [CloudField(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]
    return xyz_points(np.asarray(msg.data, dtype=np.uint8), fields, int(msg.height), int(msg.width),
                      int(msg.point_step), int(msg.row_step), bool(msg.is_bigendian))


def occupancy_points(centres: np.ndarray, labels: np.ndarray, **extra: np.ndarray) -> np.ndarray:
    """Occupied voxels as a structured array: x, y, z float32 + label uint8 + one extra field.

    Args:
        centres: [N, 3] voxel centres, m.
        labels: [N] Occ3D class indices.
        extra: exactly one of ``probability=[N] float`` (forecasts, OCCUPANCY_DTYPE) or
            ``visible=[N] bool/uint8`` (Occ3D camera mask, OCC3D_GT_DTYPE).
    """
    if set(extra) == {"probability"}:
        out = np.empty(len(centres), dtype=OCCUPANCY_DTYPE)
        out["probability"] = extra["probability"]
    elif set(extra) == {"visible"}:
        out = np.empty(len(centres), dtype=OCC3D_GT_DTYPE)
        out["visible"] = extra["visible"]
    else:
        raise ValueError(f"give exactly one of probability= or visible=, got {sorted(extra)}")
    centres = np.asarray(centres)
    if centres.shape != (len(labels), 3):
        raise ValueError(f"centres must be [N, 3] with N = {len(labels)} labels, got {centres.shape}")
    out["x"], out["y"], out["z"] = centres[:, 0], centres[:, 1], centres[:, 2]
    out["label"] = labels
    return out


# ---------------------------------------------------------------------------------- Gaussian world
GAUSSIAN_ARRAY_WIDTHS: dict[str, int] = {
    "means": 3, "t_anchor": 1, "vel_ego": 3, "vel_dyn": 3, "alpha": 1, "scales": 3, "rotations": 4,
    "sigma_t": 1, "opacity": 1,
}


def gaussian_world(ns: int, frame: str, arrays: dict[str, np.ndarray], horizon: float,
                   class_names: Sequence[str]) -> Any:
    """gem_msgs/GaussianWorld from arrays of one world (no batch dim).

    Args:
        arrays: ``means [Q, 3]``, ``t_anchor [Q]``, ``vel_ego [Q, 3]``, ``vel_dyn [Q, 3]``, ``alpha [Q]``,
            ``scales [Q, 3]``, ``rotations [Q, 4]`` in (w, x, y, z) (converted to the message's x, y, z, w
            here), ``sigma_t [Q]``, ``opacity [Q]``, ``class_probs [Q, C]``.
        horizon: s, the forecast horizon; class_names: the C names.
    """
    q = len(arrays["means"])
    flat = {}
    for name, width in GAUSSIAN_ARRAY_WIDTHS.items():
        a = np.asarray(arrays[name], dtype=np.float32).reshape(q, width) if name in arrays else None
        if a is None:
            raise ValueError(f"Gaussian world arrays lack {name!r}")
        if name == "rotations":
            a = a[:, [1, 2, 3, 0]]
        flat[name] = np.ascontiguousarray(a).reshape(-1)
    probs = np.asarray(arrays["class_probs"], dtype=np.float32)
    if probs.shape != (q, len(class_names)):
        raise ValueError(f"class_probs must be [Q, C] = [{q}, {len(class_names)}], got {probs.shape}")
    return _types()["gem_msgs/msg/GaussianWorld"](
        header=header(ns, frame), num_gaussians=q, horizon=float(horizon), class_names=list(class_names),
        class_probs=probs.reshape(-1), **flat)


def parse_gaussian_world(msg: Any) -> dict[str, np.ndarray]:
    """The arrays of a gem_msgs/GaussianWorld (shapes as :func:`gaussian_world`; rotations (w, x, y, z))."""
    q = int(msg.num_gaussians)
    out = {}
    for name, width in GAUSSIAN_ARRAY_WIDTHS.items():
        a = np.asarray(getattr(msg, name), dtype=np.float32)
        if a.size != q * width:
            raise ValueError(f"GaussianWorld.{name} holds {a.size} values, expected {q} x {width}")
        a = a.reshape(q, width)
        out[name] = a[:, [3, 0, 1, 2]] if name == "rotations" else (a[:, 0] if width == 1 else a)
    out["class_probs"] = np.asarray(msg.class_probs, dtype=np.float32).reshape(q, len(msg.class_names))
    return out


__all__ = [
    "serialize", "deserialize", "stamp", "stamp_to_ns", "header", "clock", "compressed_image", "image_bgr8",
    "image_to_bgr", "network_image", "camera_info", "camera_info_matrix", "quaternion_wxyz", "transform_stamped", "tf_message",
    "transform_to_matrix", "odometry", "odometry_pose", "path", "path_positions", "pointcloud2",
    "parse_pointcloud2", "LIDAR_POINT_DTYPE", "OCC3D_GT_DTYPE", "OCCUPANCY_DTYPE", "lidar_points", "lidar_xyz",
    "occupancy_points", "gaussian_world", "parse_gaussian_world", "GAUSSIAN_ARRAY_WIDTHS",
]
