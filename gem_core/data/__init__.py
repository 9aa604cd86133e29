"""nuScenes + Occ3D reading (`OccDataset` of `Sample`) and, in ``synth``, a procedural world in that format."""

from gem_core.data.dataset import DatasetConfig, OccDataset
from gem_core.data.images import ImageConfig
from gem_core.data.nuscenes import NuScenesFormatError, NuScenesTables
from gem_core.sensors import CAMERA_CHANNELS, LIDAR_CHANNEL
from gem_core.data.occ3d import Occ3DFormatError, Occ3DLabels, load_labels, save_labels
from gem_core.data.sample import Batch, Sample, collate_samples

__all__ = [
    "Sample", "Batch", "collate_samples", "OccDataset", "DatasetConfig", "ImageConfig",
    "NuScenesTables", "NuScenesFormatError", "CAMERA_CHANNELS", "LIDAR_CHANNEL",
    "Occ3DLabels", "Occ3DFormatError", "load_labels", "save_labels",
]
