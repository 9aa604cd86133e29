"""The procedural driving world: a road with its surroundings, static props, moving agents and the ego.

`SynthScene` is the value tests and evaluation use: ``ego_pose(t)``, ``boxes_at(t)``, the agents'
kinematics (``agents``, ``agent_pose(i, t)``) and the exact ground truth ``ground_truth(t)``.

Layout across the road (lateral offset d from the centreline, metres; right-hand traffic):
|d| < 7 two lanes each way (ego in the right lane at d = -1.75), 7-9.5 parking strip
(driveable_surface), 9.5-12.5 sidewalk, 12.5-17 terrain with trees, buildings (manmade) beyond.
The ground is the plane z = 0 (nuScenes ego poses have z = 0, so the ego frame's z is the world's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gem_core.classes import CLASS_COLORS, CLASS_INDEX
from gem_core.data.synth.kinematics import Centreline, EgoTrajectory, LaneAgent, SpeedProfile
from gem_core.data.occ3d import Occ3DLabels
from gem_core.data.synth.groundtruth import voxelise
from gem_core.data.synth.primitives import BoxSet, GroundMap
from gem_core.data.synth.sensors import SensorSuite

EGO_LANE_OFFSET = -1.75      # m

_C = CLASS_INDEX


@dataclass(frozen=True)
class SynthConfig:
    """How one synthetic scene is generated and sensed.

    Attributes:
        duration: scene length, s (keyframes at 0, 0.5, ..., duration).
        image_size: (H, W) rendered camera images, pixels (nuScenes' 900x1600 scaled).
        camera_hz: camera frame rate; keyframes are every ``camera_hz / keyframe_hz``-th frame.
        keyframe_hz: keyframe (sample) rate.
        lidar_rings, lidar_azimuths: simulated LIDAR_TOP resolution.
        jpeg_quality: JPEG quality of the written images.
    """

    duration: float = 20.0
    image_size: tuple[int, int] = (180, 320)
    camera_hz: float = 12.0
    keyframe_hz: float = 2.0
    lidar_rings: int = 32
    lidar_azimuths: int = 300
    jpeg_quality: int = 85

    def __post_init__(self) -> None:
        if self.duration < 0.5:
            raise ValueError(f"duration must be at least 0.5 s, got {self.duration}")
        ratio = self.camera_hz / self.keyframe_hz
        if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
            raise ValueError(f"camera_hz ({self.camera_hz}) must be a whole multiple of keyframe_hz ({self.keyframe_hz})")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")

    @property
    def frames_per_keyframe(self) -> int:
        return int(round(self.camera_hz / self.keyframe_hz))

    @property
    def num_keyframes(self) -> int:
        return int(np.floor(self.duration * self.keyframe_hz + 1e-9)) + 1


def _jitter(rng: np.random.Generator, label: int, amount: int = 25) -> tuple[int, int, int]:
    base = np.asarray(CLASS_COLORS[label], dtype=np.int64)
    return tuple(int(v) for v in np.clip(base + rng.integers(-amount, amount + 1, 3), 0, 255))


def _route(rng: np.random.Generator, ego_distance: float) -> list[tuple[float, float]]:
    """Straights and 45°/90° turns (radius 25-45 m) covering the ego's path plus 150 m of margin."""
    segs = [(150.0, 0.0)]  # behind the start (the centreline starts at s = -150)
    covered = -150.0 + 150.0
    style = rng.integers(0, 3)  # 0 straight road, 1 one turn, 2 turns
    first = float(rng.uniform(20, 60)) if style else ego_distance + 200
    segs.append((first, 0.0))
    covered += first
    while covered < ego_distance + 160:
        radius = float(rng.uniform(25, 45))
        angle = float(rng.choice([np.pi / 4, np.pi / 2])) * (1 if rng.random() < 0.5 else -1)
        segs.append((abs(angle) * radius, np.sign(angle) / radius))
        straight = float(rng.uniform(40, 90)) if style == 2 else ego_distance + 200
        segs.append((straight, 0.0))
        covered += abs(angle) * radius + straight
    return segs


def _speed_profile(rng: np.random.Generator, duration: float) -> SpeedProfile:
    """Cruise, speed up, slow down, or stop-and-go (varied per scene)."""
    kind = rng.integers(0, 4)
    v0 = float(rng.uniform(4.0, 11.0))
    if kind == 0:      # cruise
        return SpeedProfile((0.0,), (0.0,), v0)
    if kind == 1:      # accelerate then cruise
        t1 = float(rng.uniform(2, 8))
        return SpeedProfile((0.0, t1, t1 + 4.0), (0.0, 1.2, 0.0), v0)
    if kind == 2:      # slow down then cruise
        t1 = float(rng.uniform(2, 8))
        return SpeedProfile((0.0, t1, t1 + 3.0), (0.0, -0.8, 0.0), v0 + 3.0)
    t_stop = float(rng.uniform(3, max(3.5, duration - 12)))  # stop and go
    brake = v0 / 2.5
    t_go = t_stop + 2.5 + float(rng.uniform(1.5, 4))
    return SpeedProfile((0.0, t_stop, t_go, t_go + 5.0), (0.0, -brake, 1.5, 0.0), v0)


_VEHICLES = {  # label: (length, width, height) ranges' centres
    "car": (4.5, 1.9, 1.6), "truck": (7.0, 2.5, 3.0), "bus": (11.0, 2.9, 3.3),
}


class SynthScene:
    """One procedural scene, generated deterministically from ``seed``.

    Args:
        seed: all randomness of the scene.
        config: duration and sensing.
        name: the nuScenes scene name.
    """

    def __init__(self, seed: int, config: SynthConfig = SynthConfig(), name: str = "synth-0000") -> None:
        self.seed = seed
        self.config = config
        self.name = name
        rng = np.random.default_rng(seed)
        self.speed_profile = _speed_profile(rng, config.duration)
        _, _, s_tab = self.speed_profile.table(config.duration + 1.0)
        self.ego_distance = float(s_tab[-1])
        self.centreline = Centreline(_route(rng, self.ego_distance), start_s=-150.0)
        self.ego = EgoTrajectory(self.centreline, EGO_LANE_OFFSET, self.speed_profile, config.duration)
        self.ground = GroundMap(self.centreline, seed=seed + 1)
        self.static_boxes = self._static_props(rng)
        self.agents: tuple[LaneAgent, ...] = self._agents(rng)
        self._sensors: SensorSuite | None = None

    # --------------------------------------------------------------------------------- generation
    def _static_props(self, rng: np.random.Generator) -> BoxSet:
        cl = self.centreline
        s_lo, s_hi = cl.s_range
        rows: list[tuple] = []  # (s, offset, (l, w, h), z_bottom, label, colour)

        for side in (-1.0, 1.0):
            s = s_lo + float(rng.uniform(0, 10))
            while s < s_hi:  # buildings
                length, depth, height = rng.uniform(10, 25), rng.uniform(8, 18), rng.uniform(6, 20)
                offset = side * (17.5 + depth / 2 + rng.uniform(0, 3))
                rows.append((s + length / 2, offset, (length, depth, height), 0.0, _C["manmade"]))
                s += length + rng.uniform(2, 12)
            s = s_lo + float(rng.uniform(0, 8))
            while s < s_hi:  # trees: trunk + canopy
                offset = side * rng.uniform(13.5, 16.0)
                canopy, top = rng.uniform(2.2, 3.6), rng.uniform(4.5, 6.5)
                rows.append((s, offset, (0.4, 0.4, top - canopy + 0.3), 0.0, _C["vegetation"]))
                rows.append((s, offset, (canopy, canopy, canopy), top - canopy, _C["vegetation"]))
                s += rng.uniform(7, 20)
            s = s_lo + float(rng.uniform(0, 30))
            while s < s_hi:  # poles
                rows.append((s, side * 10.0, (0.25, 0.25, 5.0), 0.0, _C["manmade"]))
                s += rng.uniform(25, 45)
            s = s_lo + float(rng.uniform(0, 6))
            while s < s_hi:  # parking strip: parked vehicles, barrier rows, cone groups, gaps
                kind = rng.choice(4, p=[0.35, 0.1, 0.1, 0.45])
                if kind == 0:
                    label = "truck" if rng.random() < 0.15 else "car"
                    l, w, h = (np.asarray(_VEHICLES[label]) * rng.uniform(0.9, 1.1, 3))
                    rows.append((s + l / 2, side * 8.25, (l, min(w, 2.2), h), 0.0, _C[label]))
                    s += l + rng.uniform(1, 3)
                elif kind == 1:
                    for _ in range(int(rng.integers(3, 7))):
                        rows.append((s + 1.0, side * 8.6, (2.0, 0.4, 1.0), 0.0, _C["barrier"]))
                        s += 2.1
                elif kind == 2:
                    for _ in range(int(rng.integers(3, 7))):
                        rows.append((s, side * rng.uniform(7.6, 9.0), (0.4, 0.4, 0.7), 0.0, _C["traffic_cone"]))
                        s += rng.uniform(1.5, 3.0)
                else:
                    s += rng.uniform(4, 15)

        s_arr = np.array([r[0] for r in rows])
        off = np.array([r[1] for r in rows])
        pose = cl.pose(s_arr, off)
        sizes = np.array([r[2] for r in rows], dtype=np.float64)
        zb = np.array([r[3] for r in rows])
        labels = np.array([r[4] for r in rows], dtype=np.int64)
        colours = np.array([_jitter(rng, int(lb)) for lb in labels], dtype=np.uint8)
        # Drop props that a bend pushed onto the road or sidewalk (buildings, trees) or off the ground map.
        keep = np.ones(len(rows), bool)
        for i in range(len(rows)):
            if labels[i] in (_C["manmade"], _C["vegetation"]) and abs(off[i]) > 12:
                c, sn = np.cos(pose[i, 2]), np.sin(pose[i, 2])
                hl, hw = sizes[i, 0] / 2, sizes[i, 1] / 2
                corners = np.array([[pose[i, 0] + c * a - sn * b, pose[i, 1] + sn * a + c * b]
                                    for a in (-hl, 0, hl) for b in (-hw, 0, hw)])
                cls = self.ground.classes_at(corners)
                if np.any((cls == _C["driveable_surface"]) | (cls == _C["sidewalk"])):
                    keep[i] = False
        centres = np.stack([pose[:, 0], pose[:, 1], zb], axis=1)
        return BoxSet(centres[keep], sizes[keep], pose[keep, 2], labels[keep], colours[keep])

    def _agents(self, rng: np.random.Generator) -> tuple[LaneAgent, ...]:
        agents: list[LaneAgent] = []
        far = self.ego_distance + 120.0

        def lane(offset: float, direction: int, count: int, s_min: float, s_max: float) -> None:
            speed = float(rng.uniform(5.0, 15.0))
            s = s_min + float(rng.uniform(0, 20))
            for _ in range(count):
                if s > s_max:
                    break
                label = str(rng.choice(["car", "car", "car", "car", "truck", "bus"]))
                l, w, h = np.asarray(_VEHICLES[label]) * rng.uniform(0.9, 1.1, 3)
                agents.append(LaneAgent(_C[label], (float(l), float(min(w, 2.9)), float(h)), offset,
                                        float(s), float(speed), direction, _jitter(rng, _C[label])))
                s += l + rng.uniform(12, 40)

        lane(-5.25, +1, int(rng.integers(2, 6)), -60.0, far)        # same direction, outer lane
        lane(1.75, -1, int(rng.integers(2, 7)), 0.0, far + 100)     # oncoming
        lane(5.25, -1, int(rng.integers(1, 5)), 0.0, far + 100)
        for _ in range(int(rng.integers(1, 4))):                     # bicycles at the kerb
            side = 1 if rng.random() < 0.5 else -1
            agents.append(LaneAgent(_C["bicycle"], (1.8, 0.6, 1.6), side * 6.6, float(rng.uniform(-20, far)),
                                    float(rng.uniform(3, 6)), -side, _jitter(rng, _C["bicycle"])))
        for _ in range(int(rng.integers(6, 14))):                    # pedestrians on the sidewalks
            side = 1 if rng.random() < 0.5 else -1
            agents.append(LaneAgent(_C["pedestrian"], (0.6, 0.6, float(rng.uniform(1.6, 1.9))),
                                    side * float(rng.uniform(10.3, 11.8)), float(rng.uniform(-30, far)),
                                    float(rng.uniform(1.1, 1.7)), 1 if rng.random() < 0.5 else -1,
                                    _jitter(rng, _C["pedestrian"])))
        return tuple(agents)

    # ------------------------------------------------------------------------------------ queries
    def ego_pose_xyyaw(self, t: float) -> np.ndarray:
        """[3] (x, y, yaw) of the ego in the world at time t, s."""
        return self.ego.pose(float(t))

    def ego_pose(self, t: float) -> np.ndarray:
        """[4, 4] float64 ego body -> world at time t (z = 0, yaw only)."""
        x, y, yaw = self.ego_pose_xyyaw(t)
        out = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        out[:2, :2] = [[c, -s], [s, c]]
        out[:2, 3] = (x, y)
        return out

    def agent_pose(self, index: int, t: float) -> np.ndarray:
        """[3] (x, y, yaw) of agent ``index`` in the world at time t."""
        return self.agents[index].pose(self.centreline, float(t))

    def agent_velocity(self, index: int, t: float) -> np.ndarray:
        """[2] world velocity (m/s) of agent ``index`` at time t."""
        return self.agents[index].velocity(self.centreline, float(t))

    def dynamic_boxes_at(self, t: float) -> BoxSet:
        """The agents' boxes at time t (agents driven off the ends of the road are dropped)."""
        if not self.agents:
            return BoxSet(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64),
                          np.zeros((0, 3), np.uint8))
        s_lo, s_hi = self.centreline.s_range
        poses, keep = [], []
        for a in self.agents:
            s = float(a.arc_length(t))
            keep.append(s_lo + a.size[0] < s < s_hi - a.size[0])
            poses.append(a.pose(self.centreline, t))
        keep_arr = np.asarray(keep)
        poses_arr = np.asarray(poses)
        centres = np.concatenate([poses_arr[:, :2], np.zeros((len(poses), 1))], axis=1)
        return BoxSet(centres[keep_arr], np.asarray([a.size for a in self.agents])[keep_arr],
                      poses_arr[keep_arr, 2], np.asarray([a.label for a in self.agents], np.int64)[keep_arr],
                      np.asarray([a.colour for a in self.agents], np.uint8)[keep_arr])

    def boxes_at(self, t: float) -> BoxSet:
        """Static props and agents at time t, world frame (static first)."""
        return BoxSet.concat([self.static_boxes, self.dynamic_boxes_at(t)])

    @property
    def sensors(self) -> SensorSuite:
        """The scene's sensor suite (built on first use; shared by all queries)."""
        if self._sensors is None:
            self._sensors = SensorSuite(self.config)
        return self._sensors

    def ground_truth(self, t: float) -> Occ3DLabels:
        """Exact Occ3D-style labels (semantics, mask_lidar, mask_camera) in the ego frame at time t, s."""
        return self.sensors.ground_truth(self, t)

    def semantics_at(self, t: float) -> np.ndarray:
        """[200, 200, 16] uint8 semantics only (no rendering) in the ego frame at time t."""
        return voxelise(self.ground, self.boxes_at(t), self.ego_pose(t))


__all__ = ["SynthConfig", "SynthScene", "EGO_LANE_OFFSET"]
