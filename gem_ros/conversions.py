"""Messages <-> numpy arrays / tensors at the ROS boundary.

Inputs: CompressedImage / Image -> resized RGB uint8 (gem_core.data.images: the one decoder), CameraInfo -> K, Odometry -> pose,
TransformStamped / parameter lists -> camera extrinsics, a LiDAR PointCloud2 -> x, y, z (gem_core.ingest.lidar). Outputs: occupancy PointCloud2 (x, y, z float32,
label uint8, probability float32), nav_msgs/Path, gem_msgs/GaussianWorld, visualization_msgs/MarkerArray.

Quaternions are (x, y, z, w) in messages and (w, x, y, z) inside gem_core; the conversion happens here.
Bad input raises :class:`InputRejected` carrying a :class:`RejectReason`, which the node counts (both are
defined ROS-free in :mod:`gem_core.ingest.errors` and re-exported here).
"""

from __future__ import annotations

import array
import math

import numpy as np
import torch
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from gem_core.classes import CLASS_COLORS, CLASS_NAMES, FREE
from gem_core.data.images import ImageConfig, ResizeCrop, decode_network_image, raw_network_image
from gem_core.gaussians import GaussianWorld
from gem_core.geometry import pose_matrix_xyzw, quat_wxyz_from_yaw, xyzw_from_wxyz
from gem_core.ingest.errors import InputRejected, RejectReason  # re-exported: defined ROS-free in gem_core.ingest.errors
from gem_core.ingest.lidar import CloudField, CloudPoints, xyz_points
from gem_core.ingest.sync import NS

# --- time ------------------------------------------------------------------------------------------


def stamp_to_ns(stamp: Time) -> int:
    """builtin_interfaces/Time -> integer nanoseconds."""
    return int(stamp.sec) * NS + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (>= 0) -> builtin_interfaces/Time."""
    ns = max(int(ns), 0)
    return Time(sec=ns // NS, nanosec=ns % NS)


# --- images ----------------------------------------------------------------------------------------

def decode_compressed_image(msg: CompressedImage, src_size: tuple[int, int], cfg: ImageConfig
                            ) -> tuple[np.ndarray, ResizeCrop]:
    """A JPEG/PNG CompressedImage decoded, resized and cropped to the network input
    (:func:`gem_core.data.images.decode_network_image` on the message's bytes).

    Args:
        msg: the image message.
        src_size: (h, w) pixels the camera's CameraInfo announces.
        cfg: network image size and crop.

    Returns:
        (RGB image [H, W, 3] uint8, the transform applied; its ``adjust_intrinsics`` maps K).

    Raises:
        InputRejected: BAD_ENCODING (format neither jpeg nor png), UNDECODABLE_IMAGE, BAD_SIZE.
    """
    fmt = msg.format.lower()
    if fmt and not any(tag in fmt for tag in ("jpeg", "jpg", "png")):
        raise InputRejected(RejectReason.BAD_ENCODING, f"CompressedImage format {msg.format!r} is not jpeg or png")
    raw = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    try:
        return decode_network_image(raw, src_size, cfg)
    except InputRejected as exc:
        if exc.reason is RejectReason.UNDECODABLE_IMAGE:
            raise InputRejected(exc.reason, f"{len(msg.data)} bytes of {msg.format!r} do not decode") from None
        raise


def decode_raw_image(msg: Image, src_size: tuple[int, int], cfg: ImageConfig) -> tuple[np.ndarray, ResizeCrop]:
    """A sensor_msgs/Image (:data:`gem_core.data.images.RAW_ENCODINGS`) resized and cropped to the network input
    (:func:`gem_core.data.images.raw_network_image`).

    Returns / raises as :func:`decode_compressed_image` (BAD_ENCODING for other encodings, BAD_SIZE when
    the buffer or the size disagree with the header or the CameraInfo).
    """
    return raw_network_image(bytes(msg.data), msg.height, msg.width, msg.step, msg.encoding, src_size, cfg)


def camera_info_to_k(msg: CameraInfo) -> tuple[np.ndarray, tuple[int, int]]:
    """(K [3, 3] float64 pixels, (h, w) of the source image) of a CameraInfo.

    Raises:
        InputRejected: BAD_CAMERA_INFO for a zero size, non-finite or degenerate K.
    """
    k = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if msg.height == 0 or msg.width == 0 or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
        raise InputRejected(RejectReason.BAD_CAMERA_INFO,
                            f"CameraInfo {msg.width}x{msg.height} with K {k.ravel().tolist()} is unusable")
    return k, (int(msg.height), int(msg.width))


# --- LiDAR -----------------------------------------------------------------------------------------

def lidar_cloud_points(msg: PointCloud2) -> CloudPoints:
    """The finite x, y, z of a LiDAR PointCloud2 (:func:`gem_core.ingest.lidar.xyz_points` on its fields).

    Returns:
        (points [P, 3] float32 metres in ``msg.header.frame_id``, the number of non-finite points dropped).

    Raises:
        InputRejected: BAD_POINT_CLOUD (no float x, y, z field, a field outside point_step, too few bytes).
    """
    fields = [CloudField(f.name, int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields]
    data = np.frombuffer(msg.data, dtype=np.uint8) if isinstance(msg.data, array.array) else bytes(msg.data)
    return xyz_points(data, fields, int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step),
                      bool(msg.is_bigendian))


# --- poses -----------------------------------------------------------------------------------------


def odometry_to_pose(msg: Odometry) -> np.ndarray:
    """odom -> base_link pose of an Odometry message as a [4, 4] float64 transform (base -> odom points).

    Raises:
        InputRejected: ODOM_NON_FINITE for NaN/inf or zero-length orientation.
    """
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    values = (p.x, p.y, p.z, q.x, q.y, q.z, q.w)
    if not all(math.isfinite(v) for v in values):
        raise InputRejected(RejectReason.ODOM_NON_FINITE, f"odometry pose has non-finite values {values}")
    try:
        return pose_matrix_xyzw((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))
    except ValueError as exc:
        raise InputRejected(RejectReason.ODOM_NON_FINITE, f"odometry orientation: {exc}") from exc


def transform_to_matrix(transform) -> np.ndarray:  # geometry_msgs/Transform
    """geometry_msgs/Transform -> [4, 4] float64 (child -> parent points)."""
    tr, q = transform.translation, transform.rotation
    return pose_matrix_xyzw((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w))


def extrinsics_from_list(values: list[float] | tuple[float, ...], num_cameras: int) -> np.ndarray:
    """Flat (x, y, z, qx, qy, qz, qw) per camera -> [N, 4, 4] camera -> base transforms."""
    v = list(values)
    if len(v) != 7 * num_cameras:
        raise ValueError(f"camera extrinsics need 7 values per camera ({7 * num_cameras}), got {len(v)}")
    return np.stack([pose_matrix_xyzw(v[7 * i:7 * i + 3], v[7 * i + 3:7 * i + 7])
                     for i in range(num_cameras)])


# --- outputs ---------------------------------------------------------------------------------------

OCCUPANCY_FIELDS = (
    PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
    PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1),
    PointField(name="z", offset=8, datatype=PointField.FLOAT32, count=1),
    PointField(name="label", offset=16, datatype=PointField.UINT8, count=1),
    PointField(name="probability", offset=12, datatype=PointField.FLOAT32, count=1),
)
_OCCUPANCY_DTYPE = np.dtype({"names": ["x", "y", "z", "probability", "label"],
                             "formats": ["<f4", "<f4", "<f4", "<f4", "u1"],
                             "offsets": [0, 4, 8, 12, 16], "itemsize": 20})


def occupancy_cloud(header: Header, centres: np.ndarray, labels: np.ndarray, probability: np.ndarray) -> PointCloud2:
    """An occupancy PointCloud2 (unorganised, height 1).

    Args:
        header: stamp = the observation, frame_id = the ego frame.
        centres: [P, 3] voxel centres, metres.
        labels: [P] Occ3D class indices (0..16).
        probability: [P] occupancy probability in [0, 1].
    """
    centres = np.asarray(centres, dtype=np.float32).reshape(-1, 3)
    n = centres.shape[0]
    if np.asarray(labels).shape != (n,) or np.asarray(probability).shape != (n,):
        raise ValueError(f"occupancy_cloud: labels {np.shape(labels)} and probability {np.shape(probability)} "
                         f"must be [{n}] like centres")
    arr = np.zeros(n, dtype=_OCCUPANCY_DTYPE)
    arr["x"], arr["y"], arr["z"] = centres[:, 0], centres[:, 1], centres[:, 2]
    arr["label"] = np.asarray(labels, dtype=np.uint8)
    arr["probability"] = np.asarray(probability, dtype=np.float32)
    msg = PointCloud2(header=header, height=1, width=n, fields=list(OCCUPANCY_FIELDS), is_bigendian=False,
                      point_step=_OCCUPANCY_DTYPE.itemsize, row_step=_OCCUPANCY_DTYPE.itemsize * n, is_dense=True)
    data = array.array("B")
    data.frombytes(arr.view(np.uint8))  # one copy into the message's own buffer (tobytes + array() would be two)
    msg.data = data
    return msg


def read_occupancy_cloud(msg: PointCloud2) -> dict[str, np.ndarray]:
    """The fields of a cloud written by :func:`occupancy_cloud`: {"xyz": [P, 3], "label": [P], "probability": [P]}."""
    offsets = {f.name: f.offset for f in msg.fields}
    if set(offsets) != {"x", "y", "z", "label", "probability"} or msg.point_step != _OCCUPANCY_DTYPE.itemsize:
        raise ValueError(f"not an occupancy cloud: fields {sorted(offsets)}, point_step {msg.point_step}")
    arr = np.frombuffer(bytes(msg.data), dtype=_OCCUPANCY_DTYPE, count=msg.width * msg.height)
    return {"xyz": np.stack([arr["x"], arr["y"], arr["z"]], -1), "label": arr["label"].copy(),
            "probability": arr["probability"].copy()}


def pose_stamped(header: Header, x: float, y: float, yaw: float) -> PoseStamped:
    """A planar pose (x, y metres, yaw radians) as PoseStamped (z = 0)."""
    msg = PoseStamped(header=header)
    msg.pose.position.x, msg.pose.position.y = float(x), float(y)
    qx, qy, qz, qw = xyzw_from_wxyz(quat_wxyz_from_yaw(float(yaw))).tolist()
    msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = qx, qy, qz, qw
    return msg


def plan_path(header: Header, poses: np.ndarray) -> Path:
    """The planned path: one pose per planned time (the node sends t = 0, frame_dt, ..., horizon).

    Every pose carries ``header`` (the observation stamp, the ego frame at the observation), so TF resolves.

    Args:
        header: stamp = the observation, frame_id = the ego frame at the observation.
        poses: [K, 3] (x, y, yaw) of the plan, metres / radians.
    """
    path = Path(header=header)
    for x, y, yaw in np.asarray(poses, dtype=np.float64).reshape(-1, 3):
        path.poses.append(pose_stamped(header, x, y, yaw))
    return path


def _flat(x: torch.Tensor) -> array.array:
    """A tensor as array('f') (what rosidl keeps float32[] fields as; no per-element Python conversion)."""
    out = array.array("f")
    out.frombytes(x.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return out


def gaussian_world_msg(header: Header, world: GaussianWorld, horizon: float):  # -> gem_msgs/GaussianWorld
    """gem_msgs/GaussianWorld of batch element 0 of ``world`` (quaternions reordered to x, y, z, w)."""
    from gem_msgs.msg import GaussianWorld as GaussianWorldMsg

    w = world.detach().to("cpu")
    msg = GaussianWorldMsg(header=header, num_gaussians=int(w.num_gaussians), horizon=float(horizon),
                           class_names=list(CLASS_NAMES))
    msg.means = _flat(w.means[0])
    msg.t_anchor = _flat(w.t_anchor[0])
    msg.vel_ego = _flat(w.vel_ego[0])
    msg.vel_dyn = _flat(w.vel_dyn[0])
    msg.alpha = _flat(w.alpha[0])
    msg.scales = _flat(w.scales[0])
    msg.rotations = _flat(w.quats[0][:, [1, 2, 3, 0]])
    msg.sigma_t = _flat(w.sigma_t[0])
    msg.opacity = _flat(w.opacity[0])
    msg.class_probs = _flat(w.class_probs[0])
    return msg


def gaussian_markers(header: Header, world: GaussianWorld, max_markers: int, min_speed: float = 0.1) -> MarkerArray:
    """Ellipsoids (SPHERE markers, diameter 2 σ per axis, rotated by the Gaussian) of the top-``max_markers``
    Gaussians by opacity, coloured by their most likely non-free class (alpha = opacity), plus an ARROW for
    each whose own motion α·v_dyn exceeds ``min_speed`` m/s (tip = position one second later). A DELETEALL
    comes first.

    Positions are where each Gaussian is at the observation (t = 0, ``slice_at(0.0)``), in the ego frame at
    the observation, which is what ``header`` (base_frame, observation stamp) says; the arrows leave out the
    ego-induced velocity, which only moves the static world in later ego frames.
    """
    out = MarkerArray()
    out.markers.append(Marker(header=header, ns="gem_gaussians", action=Marker.DELETEALL))
    w = world.detach().to("cpu")
    if max_markers <= 0:
        return out
    opacity = w.opacity[0]
    count = min(int(max_markers), opacity.shape[0])
    idx = torch.topk(opacity, count).indices
    probs = w.class_probs[0][idx]
    probs[:, FREE] = -1.0
    labels = probs.argmax(-1).tolist()
    means = w.slice_at(0.0).means[0, 0][idx].tolist()                       # at t = 0, ego frame at t = 0
    scales = w.scales[0][idx].tolist()
    quats = w.quats[0][idx].tolist()  # w, x, y, z
    vel = (w.alpha[0, :, None] * w.vel_dyn[0])[idx].tolist()                # own motion, m/s
    ops = opacity[idx].tolist()
    for n, (label, mu, s, q, v, o) in enumerate(zip(labels, means, scales, quats, vel, ops)):
        r, g, b = CLASS_COLORS[label]
        color = ColorRGBA(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=float(max(o, 0.05)))
        m = Marker(header=header, ns="gem_gaussians", id=2 * n, type=Marker.SPHERE, action=Marker.ADD, color=color)
        m.pose.position.x, m.pose.position.y, m.pose.position.z = mu
        m.pose.orientation.w, m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z = q
        m.scale.x, m.scale.y, m.scale.z = (2.0 * c for c in s)
        out.markers.append(m)
        if math.hypot(v[0], v[1]) > min_speed:
            a = Marker(header=header, ns="gem_gaussians", id=2 * n + 1, type=Marker.ARROW, action=Marker.ADD,
                       color=color)
            a.points = [Point(x=mu[0], y=mu[1], z=mu[2]), Point(x=mu[0] + v[0], y=mu[1] + v[1], z=mu[2] + v[2])]
            a.scale.x, a.scale.y, a.scale.z = 0.1, 0.2, 0.2
            a.pose.orientation.w = 1.0
            out.markers.append(a)
    return out


__all__ = [
    "RejectReason", "InputRejected", "stamp_to_ns", "ns_to_stamp", "decode_compressed_image", "decode_raw_image",
    "camera_info_to_k", "lidar_cloud_points", "odometry_to_pose", "transform_to_matrix",
    "extrinsics_from_list", "OCCUPANCY_FIELDS", "occupancy_cloud", "read_occupancy_cloud", "pose_stamped",
    "plan_path", "gaussian_world_msg", "gaussian_markers",
]
