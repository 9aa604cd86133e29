"""A procedural driving world written as nuScenes + Occ3D (see ``writer`` for the layout)."""

from gem_core.data.synth.kinematics import Centreline, EgoTrajectory, LaneAgent, SpeedProfile
from gem_core.data.synth.primitives import BoxSet, GroundMap
from gem_core.data.synth.sensors import SensorSuite
from gem_core.data.synth.world import SynthConfig, SynthScene
from gem_core.data.synth.writer import DEFAULT_VERSION, generate_dataset, scene_name, scene_seed, write_scene

__all__ = [
    "SynthConfig", "SynthScene", "SensorSuite", "BoxSet", "GroundMap", "Centreline", "EgoTrajectory",
    "LaneAgent", "SpeedProfile", "generate_dataset", "write_scene", "scene_seed", "scene_name", "DEFAULT_VERSION",
]
