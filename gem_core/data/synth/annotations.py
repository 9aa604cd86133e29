"""The nuScenes annotation tables of a synthetic scene: category, attribute, visibility, instance,
sample_annotation and map (the six tables beside the seven sensor tables; see ``writer``).

Every agent (moving vehicles, bicycles, pedestrians) and every parked vehicle, barrier and traffic
cone whose centre lies within `ANNOTATION_RANGE` of the ego at a keyframe gets a ``sample_annotation``
there, as in nuScenes:

- ``translation`` = box centre (x, y, z) in the global frame, ``size`` = (width, length, height) m,
  ``rotation`` = yaw quaternion (w, x, y, z); consecutive annotations of one instance are linked by
  prev/next, so the devkit's ``box_velocity`` (centre difference over prev/next) recovers the agent's
  velocity;
- ``num_lidar_pts`` = points of that keyframe's LIDAR_TOP scan inside the box; ``num_radar_pts`` = 0;
- ``visibility_token`` = nuScenes' bins ("1": 0-40 %, "2": 40-60 %, "3": 60-80 %, "4": 80-100 %) of
  the fraction of the box's camera-facing surface points that no nearer surface hides in the rendered
  depth of the six cameras;
- ``attribute_tokens``: vehicle.moving / vehicle.parked, cycle.with_rider, pedestrian.moving; none for
  barriers and cones (as nuScenes' movable objects).

The map table holds one record per scene (its log): ``maps/<token>.png``, the semantic prior
(driveable surface and sidewalk = 255) at 0.1 m per pixel, origin at the global frame's (0, 0) in the
bottom-left corner, as the devkit's ``MapMask`` reads it. The writer shifts the world so that the
global frame starts there (`global_offset`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from gem_core.classes import CLASS_INDEX
from gem_core.data.synth.primitives import GROUND_RESOLUTION, GroundMap
from gem_core.data.synth.rig import rotz
from gem_core.geometry import quat_wxyz_from_rotation

ANNOTATION_RANGE = 60.0   # m, ego-centre to box-centre distance of annotated boxes
MAP_RESOLUTION = 0.1      # m per pixel of the map PNG (the devkit's default)

# The 23 nuScenes categories (v1.0), in the devkit's order.
CATEGORY_NAMES: tuple[str, ...] = (
    "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.wheelchair",
    "human.pedestrian.stroller", "human.pedestrian.personal_mobility", "human.pedestrian.police_officer",
    "human.pedestrian.construction_worker", "animal", "vehicle.car", "vehicle.motorcycle", "vehicle.bicycle",
    "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.truck", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.trailer", "movable_object.barrier",
    "movable_object.trafficcone", "movable_object.pushable_pullable", "movable_object.debris",
    "static_object.bicycle_rack",
)
ATTRIBUTE_NAMES: tuple[str, ...] = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
    "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving",
)
VISIBILITY_LEVELS: tuple[tuple[str, str], ...] = (
    ("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"),
)
# Occ3D class of a synthetic box -> nuScenes category.
LABEL_CATEGORY: dict[int, str] = {
    CLASS_INDEX["car"]: "vehicle.car", CLASS_INDEX["truck"]: "vehicle.truck", CLASS_INDEX["bus"]: "vehicle.bus.rigid",
    CLASS_INDEX["bicycle"]: "vehicle.bicycle", CLASS_INDEX["pedestrian"]: "human.pedestrian.adult",
    CLASS_INDEX["barrier"]: "movable_object.barrier", CLASS_INDEX["traffic_cone"]: "movable_object.trafficcone",
}


def dataset_tables(token: Any) -> dict[str, list[dict[str, Any]]]:
    """The dataset-wide tables category, attribute and visibility; ``token(*parts)`` makes tokens."""
    return {
        "category": [{"token": token("category", n), "name": n, "description": f"nuScenes category {n}"}
                     for n in CATEGORY_NAMES],
        "attribute": [{"token": token("attribute", n), "name": n, "description": f"nuScenes attribute {n}"}
                      for n in ATTRIBUTE_NAMES],
        "visibility": [{"token": t, "level": level,
                        "description": f"visibility of whole object is between {level[1:].replace('-', ' and ')} %"}
                       for t, level in VISIBILITY_LEVELS],
    }


def visibility_token(fraction: float) -> str:
    """nuScenes visibility bin of a visible fraction in [0, 1]."""
    return "1" if fraction < 0.4 else "2" if fraction < 0.6 else "3" if fraction < 0.8 else "4"


@dataclass(frozen=True)
class KeyframeBox:
    """One annotatable box at one keyframe (world frame).

    Attributes:
        instance: stable key of the object within the scene ("agent-3", "static-17").
        label: Occ3D class.
        centre: [3] box centre (x, y, z) m; size: [3] (length, width, height) m; yaw: radians.
        attribute: nuScenes attribute name or None.
    """

    instance: str
    label: int
    centre: np.ndarray
    size: np.ndarray
    yaw: float
    attribute: str | None


def keyframe_boxes(scene: Any, t: float) -> list[KeyframeBox]:
    """The annotatable boxes of a `SynthScene` at time t within `ANNOTATION_RANGE` of the ego."""
    ego_xy = scene.ego_pose_xyyaw(t)[:2]
    out: list[KeyframeBox] = []
    st = scene.static_boxes
    for i in range(len(st)):
        label = int(st.labels[i])
        if label not in LABEL_CATEGORY or np.hypot(*(st.centres[i, :2] - ego_xy)) > ANNOTATION_RANGE:
            continue
        centre = st.centres[i].copy()
        centre[2] += 0.5 * st.sizes[i, 2]
        vehicle = LABEL_CATEGORY[label].startswith("vehicle.")
        out.append(KeyframeBox(f"static-{i}", label, centre, st.sizes[i].copy(), float(st.yaws[i]),
                               "vehicle.parked" if vehicle else None))
    s_lo, s_hi = scene.centreline.s_range
    for i, agent in enumerate(scene.agents):
        s = float(agent.arc_length(t))
        if not s_lo + agent.size[0] < s < s_hi - agent.size[0]:  # off the road's ends (as dynamic_boxes_at)
            continue
        x, y, yaw = agent.pose(scene.centreline, t)
        if np.hypot(x - ego_xy[0], y - ego_xy[1]) > ANNOTATION_RANGE:
            continue
        name = LABEL_CATEGORY[agent.label]
        attribute = ("pedestrian.moving" if name.startswith("human.") else
                     "cycle.with_rider" if name == "vehicle.bicycle" else "vehicle.moving")
        out.append(KeyframeBox(f"agent-{i}", agent.label, np.array([x, y, 0.5 * agent.size[2]]),
                               np.asarray(agent.size, dtype=np.float64), float(yaw), attribute))
    return out


def _box_local(points: np.ndarray, box: KeyframeBox) -> np.ndarray:
    """World points [P, 3] in the box frame (x along the length)."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    d = points - box.centre
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def points_in_box(points: np.ndarray, box: KeyframeBox) -> int:
    """How many world points [P, 3] lie inside the box."""
    r = 0.5 * float(np.hypot(box.size[0], box.size[1]))
    near = points[(np.abs(points[:, 0] - box.centre[0]) <= r) & (np.abs(points[:, 1] - box.centre[1]) <= r)]
    local = _box_local(near, box)
    return int(np.all(np.abs(local) <= 0.5 * box.size, axis=1).sum())


# Surface samples of a unit box: a 3x3 grid on each of the 6 faces, with the faces' outward normals.
_GRID = np.array([-0.6, 0.0, 0.6])
_FACE_SAMPLES, _FACE_NORMALS = [], []
for _axis in range(3):
    for _sign in (-1.0, 1.0):
        _others = [a for a in range(3) if a != _axis]
        for _u in _GRID:
            for _v in _GRID:
                p = np.zeros(3)
                p[_axis] = _sign
                p[_others[0]], p[_others[1]] = _u, _v
                _FACE_SAMPLES.append(0.5 * p)
                n = np.zeros(3)
                n[_axis] = _sign
                _FACE_NORMALS.append(n)
_FACE_SAMPLES_ARR, _FACE_NORMALS_ARR = np.asarray(_FACE_SAMPLES), np.asarray(_FACE_NORMALS)


def visible_fraction(box: KeyframeBox, cameras: Any, ego_to_world: np.ndarray, depths: list[np.ndarray],
                     tolerance: float = 0.25) -> float:
    """Fraction of the box's camera-facing surface samples that the rendered depth does not hide.

    Args:
        box: the box.
        cameras: the rig's cameras (``cam_to_ego``, ``intrinsic``, ``width``, ``height``).
        ego_to_world: [4, 4] ego pose at the keyframe.
        depths: per camera [H, W] rendered depth (camera z, m; inf = sky).
        tolerance: m a sample may lie behind the rendered surface and still count as seen.

    Returns:
        In [0, 1]; 0 when no camera sees any face.
    """
    rot = rotz(box.yaw)
    world = (_FACE_SAMPLES_ARR * box.size) @ rot.T + box.centre      # [S, 3]
    normals = _FACE_NORMALS_ARR @ rot.T
    seen = np.zeros(len(world), bool)
    facing_any = np.zeros(len(world), bool)
    for cam, depth in zip(cameras, depths):
        cam_to_world = ego_to_world @ cam.cam_to_ego
        origin = cam_to_world[:3, 3]
        facing = np.einsum("ij,ij->i", normals, origin - world) > 0
        pc = (world - origin) @ cam_to_world[:3, :3]                   # world -> camera (x right, y down, z fwd)
        z = pc[:, 2]
        ok = facing & (z > 0.1)
        uv = (pc[:, :2] / np.where(ok, z, 1.0)[:, None]) * np.diag(cam.intrinsic)[:2] + cam.intrinsic[:2, 2]
        u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        ok &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        facing_any |= ok
        idx = np.flatnonzero(ok)
        seen[idx] |= depth[v[idx], u[idx]] >= z[idx] - tolerance
    total = int(facing_any.sum())
    return float(seen.sum()) / total if total else 0.0


def map_png(ground: GroundMap, offset: np.ndarray, path: Path) -> None:
    """Write the semantic prior of a scene's ground (driveable surface, sidewalk) as the devkit's map PNG.

    Args:
        ground: the scene's ground raster (world frame, 0.2 m cells from ``ground.origin``).
        offset: [2] world -> global shift (global = world + offset); the PNG's bottom-left pixel is global (0, 0).
        path: the PNG to write.
    """
    prior = np.isin(ground.classes, (CLASS_INDEX["driveable_surface"], CLASS_INDEX["sidewalk"]))
    scale = int(round(GROUND_RESOLUTION / MAP_RESOLUTION))
    mask = np.kron(prior.astype(np.uint8) * 255, np.ones((scale, scale), np.uint8))
    # Pad so that the raster's world origin lands at its global position (>= 0 by construction).
    shift = np.round((ground.origin + offset) / MAP_RESOLUTION).astype(int)
    if np.any(shift < 0):
        raise ValueError(f"map of {path}: the ground raster starts at negative global coordinates {shift}")
    mask = np.pad(mask, ((shift[1], 0), (shift[0], 0)))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(mask[::-1])):  # row 0 = the largest y
        raise RuntimeError(f"could not write the map PNG {path}")


def box_record_fields(box: KeyframeBox, offset: np.ndarray) -> dict[str, Any]:
    """``translation``, ``size`` [w, l, h] and ``rotation`` of a sample_annotation (global frame)."""
    return {"translation": [float(box.centre[0] + offset[0]), float(box.centre[1] + offset[1]), float(box.centre[2])],
            "size": [float(box.size[1]), float(box.size[0]), float(box.size[2])],
            "rotation": quat_wxyz_from_rotation(rotz(box.yaw)).tolist()}


__all__ = [
    "ANNOTATION_RANGE", "MAP_RESOLUTION", "CATEGORY_NAMES", "ATTRIBUTE_NAMES", "VISIBILITY_LEVELS", "LABEL_CATEGORY",
    "KeyframeBox", "keyframe_boxes", "points_in_box", "visible_fraction", "visibility_token", "map_png",
    "dataset_tables", "box_record_fields",
]
