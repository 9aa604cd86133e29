"""Every parameter of ``gem_node`` in one list, ROS-free: the fields of :class:`NodeParams` (name, type,
default, description, and for the few that ``ros2 param set`` may change, their range).

From that list come the rclpy declarations (:func:`gem_ros.param_declarations.declare_node_params`), the
shipped ``gem_ros/config/gem_node.yaml`` (:func:`defaults_yaml`: ``python -m gem_ros.params >
gem_ros/config/gem_node.yaml``; ``tests/test_node_params.py`` fails when the file is not current) and the
defaults gem-bag-infer shares with the node (:data:`NODE_DEFAULTS`). Values are validated (:func:`validate`)
and mapped into gem_core's :class:`~gem_core.config.ModelConfig` (:func:`model_config`) here, once.

Nothing here imports rclpy (``tests/test_foundation.py`` imports it with ROS blocked), so the bag tools may
use it. Topic defaults follow the project's ROS names (:mod:`gem_ros.topics`), so a converted bag plays
straight into the node. Descriptions say what a value does, with its unit; measurements behind a default
(speed, memory) are in the README's "Speed and memory", with the CPU they were taken on.
"""

from __future__ import annotations

import math
import re
import sys
import textwrap
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch

from gem_core.backbone import encoder_inference_dtype
from gem_core.config import FORECAST_HORIZONS, PRESETS, GridConfig, ModelConfig
from gem_core.data.synth.rig import make_cameras
from gem_core.geometry import quat_wxyz_from_rotation, xyzw_from_wxyz
from gem_core.ingest.feed import FeedConfig
from gem_core.ort_encoder import ENCODER_RUNTIMES, choose_encoder_runtime
from gem_core.ingest.odometry import OdometryLimits
from gem_ros.topics import (BASE_FRAME, CAMERA_NAMES, LIDAR_TOPIC, ODOM_FRAME, ODOM_TOPIC, camera_info_topic,
                            compressed_image_topic, horizon_topic_suffix, optical_frame_id, raw_image_topic)

IMAGE_TRANSPORTS = ("compressed", "raw")
INFERENCE_TRIGGERS = ("keyframe", "fixed_rate")
DEVICES = ("cpu", "cuda")
SPLAT_BACKENDS = ("auto", "cpp", "torch")
NETWORK_RUNTIMES = ("torchscript", "eager")
DEFAULT_PRESET = "SMALL"

READ_ONLY_REASON = "read-only: fixed at start-up (model, topics, threads); restart gem_node to change it"

ParameterValue = bool | int | float | str | list[bool] | list[int] | list[float] | list[str]
"""A parameter value as ROS holds it (arrays as lists)."""


class ParameterError(ValueError):
    """A parameter value that the node cannot run with; the message names the parameter."""


def _nominal_extrinsics() -> tuple[float, ...]:
    """The synthetic (nuScenes-like) rig of ``gem_core.data.synth.rig``: per camera (x, y, z, qx, qy, qz, qw),
    base_link -> camera optical frame (x right, y down, z forward).

    Used only for cameras whose transform /tf_static does not provide.
    """
    out: list[float] = []
    for cam in make_cameras(1600, 900):
        out += [float(v) for v in cam.cam_to_ego[:3, 3]]
        out += xyzw_from_wxyz(quat_wxyz_from_rotation(cam.cam_to_ego[:3, :3])).tolist()
    return tuple(out)


def _param(default: object, description: str, *, runtime: bool = False,
           value_range: tuple[float, float] | None = None) -> Any:
    """A :class:`NodeParams` field: its default and, in its metadata, what :class:`ParameterSpec` needs."""
    return field(default=default, metadata={"description": description, "runtime": runtime,
                                            "value_range": value_range})


@dataclass(frozen=True)
class NodeParams:
    """The node's parameters: each field is one ROS parameter (the order of declaration and of the YAML file),
    its default the field's, its description, run-time changeability and range in the field's metadata
    (read as :data:`PARAMETERS`). An instance built by :func:`validate` holds checked values."""

    camera_topics: tuple[str, ...] = _param(
        tuple(compressed_image_topic(c) for c in CAMERA_NAMES),
        "Camera image topics, one per camera in the model's camera order (front, front_right, front_left, back, "
        "back_left, back_right). CompressedImage or Image per image_transport; with image_transport 'raw' these "
        "defaults become /<channel>/image_raw.")
    camera_info_topics: tuple[str, ...] = _param(
        tuple(camera_info_topic(c) for c in CAMERA_NAMES),
        "sensor_msgs/CameraInfo topics, same order as camera_topics (K of the source image).")
    camera_frames: tuple[str, ...] = _param(
        tuple(optical_frame_id(c) for c in CAMERA_NAMES),
        "TF frame ids of the cameras' optical frames (REP 103: x right, y down, z forward), same order as "
        "camera_topics; looked up on /tf_static as base_frame -> camera frame, chains composed (base_frame -> "
        "cam_x -> cam_x_optical_frame). A frame whose name ends in _optical_frame but that is not published is "
        "taken from its body name (bags of converter version 1).")
    camera_extrinsics: tuple[float, ...] = _param(
        _nominal_extrinsics(),
        "Fallback base_frame -> camera transforms, 7 numbers per camera (x, y, z [m], qx, qy, qz, qw) in camera "
        "order; replaced per camera by /tf_static when it arrives.")
    image_transport: str = _param(
        "compressed", "'compressed' (sensor_msgs/CompressedImage, JPEG/PNG) or 'raw' (sensor_msgs/Image: rgb8, "
        "bgr8, rgba8, bgra8, mono8).")
    odom_topic: str = _param(ODOM_TOPIC, "nav_msgs/Odometry topic: pose of base_frame in the odom frame.")
    odom_tolerance: float = _param(
        FeedConfig.odom_tolerance, "s: the odometry sample nearest to a frame's stamp must be at most this far away.")
    odom_wait: float = _param(
        FeedConfig.odom_wait, "s: a frame waits for an odometry sample stamped at or after it (a keyframe for its "
        "LiDAR cloud too) until a frame this much younger is complete; then it takes the nearest sample there is "
        "(no_odometry without one). Bounds the frames held, not the latency.")
    odom_max_position: float = _param(
        OdometryLimits.max_position, "m: odometry with |x|, |y| or |z| above this is rejected (odom_implausible).")
    odom_max_speed: float = _param(
        OdometryLimits.max_speed, "m/s: odometry implying a faster motion since the last accepted pose is "
        "rejected (odom_implausible; a jump, not a drive).")
    odom_max_yaw_rate: float = _param(
        OdometryLimits.max_yaw_rate, "rad/s: odometry implying a faster turn since the last accepted pose is "
        "rejected (odom_implausible).")
    odom_relocalise_after: float = _param(
        OdometryLimits.relocalise_after, "s: rejected odometry that stays consistent with itself this long is a "
        "relocalisation: the history is reset and the new poses are used (no forecast mixes poses from both "
        "sides of the jump).")
    lidar_topic: str = _param(
        "", "sensor_msgs/PointCloud2 topic of a LiDAR (e.g. " + LIDAR_TOPIC + "; float x, y, z fields, metres), "
        "used only by a LiDAR-initialised model (a preset with anchor_init 'lidar', e.g. SMALL_LIDAR): each "
        "forecast starts its anchors at the cloud nearest its newest keyframe (within lidar_tolerance; of the "
        "clouds received when the forecast starts), moved "
        "into base_frame by the /tf_static transform of the cloud's frame_id and into the ego frame at the "
        "keyframe by the odometry. Empty (default) = no LiDAR: the node uses six cameras and odometry only. A "
        "LiDAR model without it, or without a cloud near the keyframe, starts from its learned anchors; with a "
        "camera-only model the topic is not subscribed (a start-up warning says so).")
    lidar_tolerance: float = _param(
        FeedConfig.lidar_tolerance, "s: a LiDAR cloud's stamp must be at most this far from the newest keyframe's "
        "stamp to start that forecast's anchors.")
    checkpoint: str = _param(
        "", "GEM checkpoint (.pt from gem-train). Empty = the shipped model models/gem_small_synth.pt when it "
        "exists and the configuration is preset SMALL without overrides, else a randomly initialised model "
        "(outputs are meaningless; a warning is logged).")
    preset: str = _param(DEFAULT_PRESET, "Model configuration preset: " + ", ".join(PRESETS) + ".")
    model_num_gaussians: int = _param(0, "Override of the preset's number of Gaussians Q (0 = preset value).")
    model_image_size: tuple[int, ...] = _param(
        (0, 0), "Override of the preset's network input size [H, W] pixels ([0, 0] = preset).")
    device: str = _param("cpu", "Torch device: 'cpu' or 'cuda' (optionally 'cuda:N').")
    encoder_precision: str = _param(
        "auto", "Image encoder compute dtype: 'auto' (bfloat16 on CPUs with AMX, else float32), 'float32' or "
        "'bfloat16'. The refiner, heads and splat always run in float32.")
    encoder_runtime: str = _param(
        "auto", "What runs the image encoder: 'auto' (ONNX Runtime on a CPU without AMX when the encoder runs "
        "float32, else PyTorch; the choice and its reason are in the start-up log and /diagnostics), 'torch' "
        "(the model's encoder, run as network_runtime says) or 'onnxruntime' (float32, CPU; checked against "
        "PyTorch at start-up).")
    network_runtime: str = _param(
        "torchscript", "How the network runs: 'torchscript' (encoder and refiner traced once at start-up, a few "
        "seconds, and checked against eager; they then run in C++ without taking Python's GIL per op) or "
        "'eager' (plain PyTorch, the reference).")
    splat_backend: str = _param(
        "auto", "gem_core splat backend: 'auto' (the C++ CPU kernel when it builds, else torch), 'cpp' or "
        "'torch'. The kernel is compiled (once) at start-up.")
    output_grid: tuple[float, ...] = _param(
        (0.0,), "Grid of the published clouds and the query service: [x_min, x_max, y_min, y_max, z_min, z_max, "
        "voxel_size] metres; [0.0] = the model's grid (Occ3D 200x200x16, 0.4 m). A smaller or coarser grid "
        "makes splatting cheaper.")
    num_threads: int = _param(0, "torch.set_num_threads for CPU inference (0 = torch's default).")
    python_switch_interval: float = _param(
        0.0001, "s, sys.setswitchinterval of the gem_node process (0 = Python's default, 0.005). The compute "
        "thread gives up and retakes the GIL around each Python-level torch call (slicing, splat set-up; every "
        "network op with network_runtime 'eager'); with the executor's threads busy in Python each retake can "
        "wait up to this long. Set by gem_node's main, not by a GemNode built in another process.")
    memory_trim_every: int = _param(
        1, "Inferences between glibc malloc_trim calls, made after the clouds are out (0 = never; a no-op "
        "without glibc). Each inference frees buffers whose sizes vary with the forecast, and glibc keeps "
        "freed pages in its per-thread arenas: trimming returns them, so the resident size stays flat.")
    horizons: tuple[float, ...] = _param(
        FORECAST_HORIZONS, "s after the observation: one occupancy topic ~/occupancy/tNNNNms per value, each "
        "inside (0, model horizon].")
    inference_trigger: str = _param(
        "keyframe", "'keyframe': run on each synchronised keyframe (keyframe_rate, on the camera stamps); "
        "'fixed_rate': run at inference_rate Hz (wall clock) on the newest synchronised frame.")
    keyframe_rate: float = _param(
        1.0 / PRESETS[DEFAULT_PRESET].frame_dt,
        "Hz of keyframes on the camera stamps (the model's history spacing is 1 / frame_dt).")
    inference_rate: float = _param(2.0, "Hz of the wall-clock timer when inference_trigger is 'fixed_rate'.")
    base_frame: str = _param(BASE_FRAME, "Ego frame id: output clouds, plan and markers are in it.")
    odom_frame: str = _param(ODOM_FRAME, "Frame id of the odometry pose (the frame output_frame may select).")
    output_frame: str = _param(
        BASE_FRAME, "Frame of the occupancy clouds and the query service's cloud, always at the observation "
        "stamp their header carries: base_frame (default: the ego frame at the observation, the frame the plan "
        "is in; static voxels stay put over the horizon, only moving objects move) or odom_frame (the same "
        "points moved by the odometry pose at the observation). Either way TF draws every horizon where it "
        "belongs.", runtime=True)
    sync_tolerance: float = _param(
        FeedConfig.sync_tolerance, "s: the 6 camera stamps of a synchronised frame span at most this.")
    history_length: float = _param(
        FeedConfig.history_length, "s of history kept (frames older than newest - history_length are dropped); "
        "must cover the model's (num_history - 1) * frame_dt.")
    history_tolerance: float = _param(
        FeedConfig.history_tolerance, "s: a history frame may be this far from its ideal time newest - k * frame_dt.")
    min_probability: float = _param(
        0.5, "Occupancy probability threshold of the published clouds and the default of the query service.",
        runtime=True, value_range=(0.0, 1.0))
    splat_min_alpha: float = _param(
        0.05, "Splat approximation of the clouds and the query service: a Gaussian's contribution to a voxel "
        "below this is left out (each voxel's occupancy moves by at most the sum of what is left out). At 0.05 "
        "the held-out IoU / mIoU are no lower than exact (tools/min_alpha_study.py); 1/255 is 3D Gaussian "
        "Splatting's rule; 0 = exact, as gem-bag-infer and gem-eval.", runtime=True, value_range=(0.0, 0.5))
    publish_gaussians: bool = _param(True, "Publish ~/gaussians (gem_msgs/GaussianWorld) after each inference.")
    publish_markers: bool = _param(
        True, "Publish ~/gaussian_markers (visualization_msgs/MarkerArray).", runtime=True)
    max_markers: int = _param(
        500, "Ellipsoids drawn: the top-N Gaussians by opacity (plus one velocity arrow each).",
        runtime=True, value_range=(0, 100_000))
    lazy_publishing: bool = _param(
        True, "Compute an occupancy cloud, ~/gaussians or ~/gaussian_markers only while the topic has "
        "subscribers (as image_transport does); the plan, the diagnostics and the world kept for the query "
        "service are always updated. false = always publish everything.", runtime=True)
    query_timeout: float = _param(
        5.0, "s a ~/query_occupancy call waits for the compute thread (which answers between the steps of an "
        "inference) before it fails with a message saying so.")
    camera_timeout: float = _param(1.0, "s (wall clock) without a message before a camera is reported stale.")
    max_world_age: float = _param(
        5.0, "s (wall clock) since the kept world's newest frame was complete after which ~/query_occupancy "
        "answers success = false with the age (cameras stale or unsynchronised, inference stuck) and "
        "/diagnostics reports ERROR.")
    max_output_latency: float = _param(
        1.0, "s: /diagnostics warns when an inference's outputs came later than this after its frame was "
        "complete.")
    time_jump_threshold: float = _param(
        FeedConfig.time_jump_threshold, "s: a stamp this far behind the newest one seen is a time jump backwards "
        "(e.g. a bag loop): the history is reset.")
    diagnostics_period: float = _param(1.0, "s between /diagnostics messages.")
    diagnostics_window: float = _param(
        10.0, "s of the past that /diagnostics levels judge (rejected inputs, output rate): a fault raises WARN "
        "and the level returns to OK once this long has passed without it, as diagnostic_updater's windowed "
        "statuses do.")


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter of gem_node as it is declared to ROS (read from a :class:`NodeParams` field).

    Attributes:
        name: the ROS parameter name (= the NodeParams field).
        default: the default as ROS holds it (arrays as lists).
        description: what the value does, with its unit.
        runtime: whether ``ros2 param set`` may change it while the node runs; every other parameter is
            read-only (it shapes the model, the subscriptions or the threads built at start-up).
        value_range: (from, to), inclusive, declared to ROS for a run-time number; None = no range.
    """

    name: str
    default: ParameterValue
    description: str
    runtime: bool = False
    value_range: tuple[float, float] | None = None


def _ros_value(value: object) -> ParameterValue:
    """A NodeParams value as ROS holds it: tuples become lists."""
    return list(value) if isinstance(value, tuple) else value  # type: ignore[return-value]


PARAMETERS: dict[str, ParameterSpec] = {
    f.name: ParameterSpec(f.name, _ros_value(f.default), **f.metadata) for f in fields(NodeParams)}
"""name -> :class:`ParameterSpec`, in the order of declaration: the one list, read from NodeParams."""

RUNTIME_PARAMETERS: frozenset[str] = frozenset(name for name, spec in PARAMETERS.items() if spec.runtime)
"""Parameters that ``ros2 param set`` may change while the node runs; they take effect from the next inference
or query. Every other parameter is read-only (restart the node to change it)."""

NODE_DEFAULTS = NodeParams()
"""The defaults as values (the checkpoint unresolved: :func:`validate` resolves it); gem-bag-infer uses the
node's ingestion defaults (sync, history, odometry tolerances) from here."""


def default_values() -> dict[str, ParameterValue]:
    """name -> default, as ROS holds them (fresh lists): what :func:`validate` takes."""
    return {name: list(spec.default) if isinstance(spec.default, list) else spec.default
            for name, spec in PARAMETERS.items()}


def camera_topics_for_transport(topics: list[str], transport: str) -> list[str]:
    """The image topics to subscribe to for ``image_transport`` (image_transport's naming: the raw image on
    ``<base>``, the compressed one on ``<base>/compressed``).

    The default topics are the compressed ones; with ``image_transport: raw`` and the default topics the node
    subscribes to ``/<channel>/image_raw`` (where ``gem-nuscenes-to-bag --raw-images`` writes). Topics given
    explicitly that contradict the transport are refused.

    Raises:
        ParameterError: raw transport on ``.../compressed`` topics, or compressed transport on the raw defaults.
    """
    compressed_defaults = [compressed_image_topic(c) for c in CAMERA_NAMES]
    raw_defaults = [raw_image_topic(c) for c in CAMERA_NAMES]
    if transport == "raw":
        if topics == compressed_defaults:
            return raw_defaults
        wrong = [t for t in topics if t.rstrip("/").endswith("/compressed")]
        if wrong:
            raise ParameterError(f"parameter 'camera_topics' names compressed topics {wrong} but 'image_transport' is "
                                 "'raw' (sensor_msgs/Image): give the raw topics (e.g. /cam_front/image_raw) or "
                                 "image_transport:=compressed")
    elif transport == "compressed":
        wrong = [t for t in topics if t in raw_defaults]
        if wrong:
            raise ParameterError(f"parameter 'camera_topics' names raw image topics {wrong} but 'image_transport' "
                                 "is 'compressed' (sensor_msgs/CompressedImage on <topic>/compressed): give "
                                 "image_transport:=raw or the .../compressed topics")
    return topics


def apply_runtime_changes(params: NodeParams, changes: dict[str, object]) -> NodeParams:
    """``params`` with run-time changes applied (names of RUNTIME_PARAMETERS), validated as at start-up.

    Raises:
        ParameterError: a read-only parameter, a value of the wrong type, or a value :func:`validate` refuses.
    """
    values = {name: list(v) if isinstance(v, tuple) else v for name, v in vars(params).items()}
    for name, value in changes.items():
        if name not in PARAMETERS:
            raise ParameterError(f"parameter '{name}' does not exist")
        if name not in RUNTIME_PARAMETERS:
            raise ParameterError(f"parameter '{name}' is {READ_ONLY_REASON}")
        values[name] = coerce_value(name, value, PARAMETERS[name].default)
    return validate(values)


def coerce_value(name: str, value: object, default: object) -> object:
    """Accept ints for doubles (and int arrays for double arrays); reject other type changes."""
    if isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(default, list) and default and isinstance(default[0], float):
        try:
            seq = list(value)  # type: ignore[call-overload]
        except TypeError:
            seq = None
        if seq is not None and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in seq):
            return [float(v) for v in seq]
    elif isinstance(default, list):
        try:
            return list(value)  # type: ignore[call-overload]
        except TypeError:
            pass
    elif type(value) is type(default):
        return value
    if isinstance(default, list) and isinstance(value, list):
        return value
    raise ParameterError(f"parameter '{name}' must be of the type of its default {default!r}, got {value!r}")


def validate(values: dict[str, object]) -> NodeParams:
    """Check parameter values (a dict keyed like :data:`PARAMETERS`) and build :class:`NodeParams`.

    Raises:
        ParameterError: naming the parameter and the reason.
    """
    v = dict(values)
    preset = str(v["preset"])
    if preset not in PRESETS:
        raise ParameterError(f"parameter 'preset' must be one of {', '.join(PRESETS)}, got {preset!r}")
    num_cameras = PRESETS[preset].num_cameras
    for key in ("camera_topics", "camera_info_topics", "camera_frames"):
        seq = list(v[key])  # type: ignore[call-overload]
        if len(seq) != num_cameras:
            raise ParameterError(f"parameter '{key}' must name {num_cameras} cameras (the model's camera count, "
                                 f"order front, front_right, front_left, back, back_left, back_right), "
                                 f"got {len(seq)}: {seq}")
        if any(not s for s in seq):
            raise ParameterError(f"parameter '{key}' has an empty entry: {seq}")
    if len(set(v["camera_topics"])) != num_cameras:  # type: ignore[arg-type]
        raise ParameterError(f"parameter 'camera_topics' names a topic twice: {list(v['camera_topics'])}")  # type: ignore[call-overload]
    ext = list(v["camera_extrinsics"])  # type: ignore[call-overload]
    if len(ext) != 7 * num_cameras or not all(math.isfinite(x) for x in ext):
        raise ParameterError(f"parameter 'camera_extrinsics' must hold 7 finite numbers per camera "
                             f"(x, y, z, qx, qy, qz, qw) = {7 * num_cameras} values, got {len(ext)}")
    for i in range(num_cameras):
        if math.sqrt(sum(q * q for q in ext[7 * i + 3: 7 * i + 7])) < 1e-6:
            raise ParameterError(f"parameter 'camera_extrinsics': camera {i} has a zero quaternion")
    if v["image_transport"] not in IMAGE_TRANSPORTS:
        raise ParameterError(f"parameter 'image_transport' must be one of {IMAGE_TRANSPORTS}, "
                             f"got {v['image_transport']!r}")
    v["camera_topics"] = camera_topics_for_transport(list(v["camera_topics"]), str(v["image_transport"]))  # type: ignore[call-overload]
    if v["inference_trigger"] not in INFERENCE_TRIGGERS:
        raise ParameterError(f"parameter 'inference_trigger' must be one of {INFERENCE_TRIGGERS}, "
                             f"got {v['inference_trigger']!r}")
    if v["network_runtime"] not in NETWORK_RUNTIMES:
        raise ParameterError(f"parameter 'network_runtime' must be one of {NETWORK_RUNTIMES}, "
                             f"got {v['network_runtime']!r}")
    if v["encoder_runtime"] not in ENCODER_RUNTIMES:
        raise ParameterError(f"parameter 'encoder_runtime' must be one of {ENCODER_RUNTIMES}, "
                             f"got {v['encoder_runtime']!r}")
    if v["splat_backend"] not in SPLAT_BACKENDS:
        raise ParameterError(f"parameter 'splat_backend' must be one of {SPLAT_BACKENDS}, got {v['splat_backend']!r}")
    device = str(v["device"])
    if device.split(":")[0] not in DEVICES:
        raise ParameterError(f"parameter 'device' must be 'cpu' or 'cuda[:N]', got {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ParameterError(f"parameter 'device' is {device!r} but torch sees no CUDA device")
    try:
        encoder_dtype = encoder_inference_dtype(str(v["encoder_precision"]), device)
    except ValueError as exc:
        raise ParameterError(f"parameter 'encoder_precision': {exc}") from None
    try:
        choose_encoder_runtime(str(v["encoder_runtime"]), device, encoder_dtype)
    except ValueError as exc:
        raise ParameterError(f"parameter 'encoder_runtime': {exc}") from None
    for key in ("odom_tolerance", "odom_wait", "keyframe_rate", "inference_rate", "sync_tolerance", "history_length",
                "history_tolerance", "query_timeout", "camera_timeout", "time_jump_threshold", "diagnostics_period",
                "odom_max_position", "odom_max_speed", "odom_max_yaw_rate", "odom_relocalise_after",
                "max_world_age", "max_output_latency", "diagnostics_window", "lidar_tolerance"):
        x = float(v[key])  # type: ignore[arg-type]
        if not (math.isfinite(x) and x > 0):
            raise ParameterError(f"parameter '{key}' must be a positive finite number, got {v[key]!r}")
    p = float(v["min_probability"])  # type: ignore[arg-type]
    if not 0.0 < p <= 1.0:
        raise ParameterError(f"parameter 'min_probability' must be in (0, 1], got {p}")
    si = float(v["python_switch_interval"])  # type: ignore[arg-type]
    if not (math.isfinite(si) and 0.0 <= si <= 0.1):
        raise ParameterError(f"parameter 'python_switch_interval' must be in [0, 0.1] s, got {v['python_switch_interval']!r}")
    a = float(v["splat_min_alpha"])  # type: ignore[arg-type]
    if not 0.0 <= a < 0.5:
        raise ParameterError(f"parameter 'splat_min_alpha' must be in [0, 0.5), got {a}")
    for key in ("max_markers", "model_num_gaussians", "num_threads", "memory_trim_every"):
        if int(v[key]) < 0:  # type: ignore[call-overload]
            raise ParameterError(f"parameter '{key}' must be >= 0, got {v[key]}")
    size = [int(x) for x in v["model_image_size"]]  # type: ignore[union-attr]
    if len(size) != 2 or (size != [0, 0] and min(size) < 32):
        raise ParameterError(f"parameter 'model_image_size' must be [H, W] with H, W >= 32 (or [0, 0] for the "
                             f"preset's), got {size}")
    lidar = str(v["lidar_topic"])
    if lidar and lidar in [*v["camera_topics"], *v["camera_info_topics"], v["odom_topic"]]:  # type: ignore[misc]
        raise ParameterError(f"parameter 'lidar_topic' {lidar!r} is also a camera, camera_info or odometry topic")
    if not v["base_frame"]:
        raise ParameterError("parameter 'base_frame' must not be empty")
    if v["output_frame"] not in (v["base_frame"], v["odom_frame"]):
        raise ParameterError(f"parameter 'output_frame' must be base_frame ({v['base_frame']!r}) or odom_frame "
                             f"({v['odom_frame']!r}), got {v['output_frame']!r}")

    params = NodeParams(**{k: tuple(x) if isinstance(x, list) else x for k, x in v.items()})  # type: ignore[arg-type]
    cfg = model_config(params)  # raises ParameterError for overrides the model rejects
    horizons = list(params.horizons)
    if not horizons:
        raise ParameterError("parameter 'horizons' must list at least one forecast time")
    for h in horizons:
        if not (math.isfinite(h) and 0.0 < h <= cfg.horizon + 1e-9):
            raise ParameterError(f"parameter 'horizons' value {h} s is outside the model's forecast horizon "
                                 f"(0, {cfg.horizon}] s (preset {preset})")
    names = [horizon_topic_suffix(h) for h in horizons]
    if len(set(names)) != len(names):
        raise ParameterError(f"parameter 'horizons' has values that round to the same millisecond: {horizons}")
    output_grid(params)  # raises ParameterError
    if params.history_length + params.history_tolerance < cfg.history_span:
        raise ParameterError(f"parameter 'history_length' {params.history_length} s is shorter than the model's "
                             f"history ({cfg.num_history} frames, {cfg.history_span} s)")
    if params.sync_tolerance >= cfg.frame_dt / 2:
        raise ParameterError(f"parameter 'sync_tolerance' {params.sync_tolerance} s must be below half the "
                             f"keyframe spacing ({cfg.frame_dt / 2} s)")
    return replace(params, checkpoint=resolve_checkpoint(params))


def lidar_notes(params: NodeParams) -> list[str]:
    """Start-up warnings about the LiDAR input (neither stops the node): a LiDAR-initialised preset without
    ``lidar_topic`` (its forecasts use the learned anchors), or ``lidar_topic`` with a camera-only model (not
    subscribed). Empty when the two agree."""
    cfg = model_config(params)
    if cfg.anchor_init == "lidar" and not params.lidar_topic:
        return [f"preset {params.preset} is LiDAR-initialised (anchor_init 'lidar') but parameter 'lidar_topic' is "
                f"empty: every forecast starts from the learned anchors (set lidar_topic:={LIDAR_TOPIC} to use "
                f"the LiDAR)"]
    if cfg.anchor_init != "lidar" and params.lidar_topic:
        return [f"parameter 'lidar_topic' ({params.lidar_topic}) is unused: preset {params.preset} is camera-only "
                f"(anchor_init {cfg.anchor_init!r}); not subscribing to it"]
    return []


def uses_lidar(params: NodeParams) -> bool:
    """Whether the node subscribes to ``lidar_topic``: it is set and the model is LiDAR-initialised."""
    return bool(params.lidar_topic) and model_config(params).anchor_init == "lidar"


SHIPPED_MODEL = "gem_small_synth.pt"
"""File name of the shipped release model (preset SMALL exactly, trained on synthetic scenes)."""


def shipped_checkpoint() -> Path | None:
    """The shipped model ``models/gem_small_synth.pt``, or None when it is not there.

    Looked up in the source tree next to the package (``<repo>/models/``), then in the installed
    ``share/gem_ros/models/`` (via ament_index_python when it is importable). Only checks that a file
    exists; the node loads it (and refuses it when it does not fit the configuration).
    """
    candidates = [Path(__file__).resolve().parents[1] / "models" / SHIPPED_MODEL]
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
    except ImportError:
        pass
    else:
        try:
            candidates.append(Path(get_package_share_directory("gem_ros")) / "models" / SHIPPED_MODEL)
        except (PackageNotFoundError, OSError):  # not installed, or AMENT_PREFIX_PATH unset
            pass
    return next((c for c in candidates if c.is_file()), None)


def is_shipped_config(params: NodeParams) -> bool:
    """Whether the configuration is the shipped model's: preset SMALL without model overrides."""
    return params.preset == "SMALL" and not params.model_num_gaussians and tuple(params.model_image_size) == (0, 0)


def resolve_checkpoint(params: NodeParams) -> str:
    """The checkpoint the node loads: parameter 'checkpoint', or the shipped model when the parameter is
    empty and the configuration is the shipped one (:func:`is_shipped_config`); "" = random model."""
    if params.checkpoint:
        return params.checkpoint
    if not is_shipped_config(params):
        return ""
    found = shipped_checkpoint()
    return str(found) if found is not None else ""


def model_config(params: NodeParams) -> ModelConfig:
    """The gem_core model configuration the node runs: the preset with the node's overrides.

    Raises:
        ParameterError: the overrides make an invalid ModelConfig (the message of gem_core's check).
    """
    cfg = PRESETS[params.preset]
    changes: dict[str, object] = {}
    if params.model_num_gaussians:
        changes["num_gaussians"] = int(params.model_num_gaussians)
    if tuple(params.model_image_size) != (0, 0):
        changes["image_size"] = (int(params.model_image_size[0]), int(params.model_image_size[1]))
    try:
        return replace(cfg, **changes) if changes else cfg
    except ValueError as exc:
        raise ParameterError(f"parameters model_num_gaussians / model_image_size: {exc}") from exc


def output_grid(params: NodeParams) -> GridConfig:
    """The grid the node splats into: parameter 'output_grid', or the model's grid.

    Raises:
        ParameterError: not 7 numbers, or a grid gem_core rejects.
    """
    g = [float(x) for x in params.output_grid]
    if g == [0.0]:
        return model_config(params).grid
    if len(g) != 7:
        raise ParameterError(f"parameter 'output_grid' must be [x_min, x_max, y_min, y_max, z_min, z_max, voxel_size] "
                             f"or [0.0], got {g}")
    try:
        return GridConfig(x_range=(g[0], g[1]), y_range=(g[2], g[3]), z_range=(g[4], g[5]), voxel_size=g[6])
    except ValueError as exc:
        raise ParameterError(f"parameter 'output_grid': {exc}") from exc


def _yaml_scalar(value: object) -> str:
    """A scalar in YAML that PyYAML and rclpy read back as the same Python value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        text = repr(value)
        mantissa, e, exponent = text.partition("e")
        if e:  # YAML 1.1 floats need a '.' in the mantissa and a signed exponent: 1e-05 -> 1.0e-05
            mantissa = mantissa if "." in mantissa else mantissa + ".0"
            text = f"{mantissa}e{exponent if exponent[0] in '+-' else '+' + exponent}"
        return text
    if isinstance(value, int):
        return str(value)
    text = str(value)
    plain = re.fullmatch(r"[A-Za-z_/][A-Za-z0-9_./-]*", text) is not None
    if plain and text.lower() not in ("true", "false", "yes", "no", "on", "off", "null", "y", "n", "~"):
        return text
    return "'" + text.replace("'", "''") + "'"


def _yaml_entry(name: str, value: ParameterValue) -> list[str]:
    """The lines of one parameter under ``ros__parameters`` (4-space indent)."""
    if not isinstance(value, list):
        return [f"    {name}: {_yaml_scalar(value)}"]
    if value and isinstance(value[0], str):
        return [f"    {name}:"] + [f"      - {_yaml_scalar(v)}" for v in value]
    if len(value) <= 8:
        return [f"    {name}: [{', '.join(_yaml_scalar(v) for v in value)}]"]
    rows = [", ".join(f"{v:.6f}" for v in value[i:i + 7]) for i in range(0, len(value), 7)]
    return [f"    {name}: ["] + [f"      {row}," for row in rows[:-1]] + [f"      {rows[-1]}", "    ]"]


def defaults_yaml(node_name: str = "gem_node") -> str:
    """The shipped ``gem_ros/config/gem_node.yaml``: every parameter with its default, its description as a
    comment and, for the run-time ones, that ``ros2 param set`` may change them."""
    lines = [
        f"# Default parameters of {node_name} (ros2 run gem_ros gem_node --ros-args --params-file <this file>).",
        "# Generated from gem_ros/params.py (NodeParams): python -m gem_ros.params > gem_ros/config/gem_node.yaml",
        "# (tests/test_node_params.py fails when this file is not what NodeParams gives).",
        f"{node_name}:",
        "  ros__parameters:",
    ]
    for spec in PARAMETERS.values():
        note = spec.description
        if spec.runtime:
            bounds = "" if spec.value_range is None else f", in [{spec.value_range[0]}, {spec.value_range[1]}]"
            note += f" Run-time: ros2 param set may change it{bounds}."
        lines += textwrap.wrap(note, width=110, initial_indent="    # ", subsequent_indent="    # ",
                               break_on_hyphens=False)
        lines += _yaml_entry(spec.name, spec.default)
    return "\n".join(lines) + "\n"


__all__ = ["NodeParams", "ParameterSpec", "ParameterError", "PARAMETERS", "RUNTIME_PARAMETERS", "NODE_DEFAULTS",
           "READ_ONLY_REASON", "ParameterValue", "default_values", "coerce_value", "apply_runtime_changes",
           "camera_topics_for_transport", "validate", "model_config", "output_grid", "lidar_notes", "uses_lidar",
           "SHIPPED_MODEL",
           "shipped_checkpoint", "resolve_checkpoint", "is_shipped_config", "defaults_yaml"]


if __name__ == "__main__":
    sys.stdout.write(defaults_yaml())
