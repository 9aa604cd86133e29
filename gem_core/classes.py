"""The 18 Occ3D-nuScenes semantic classes: order, names, colours and the dynamic set.

The order is the one of the Occ3D-nuScenes ``labels.npz`` files (index 17 = free). Note that some old
copies of the occupancy challenge's metric file list the nuScenes *detection* order instead; that
order is wrong for Occ3D labels.
"""

from __future__ import annotations

CLASS_NAMES: tuple[str, ...] = (
    "others",                # 0
    "barrier",               # 1
    "bicycle",               # 2
    "bus",                   # 3
    "car",                   # 4
    "construction_vehicle",  # 5
    "motorcycle",            # 6
    "pedestrian",            # 7
    "traffic_cone",          # 8
    "trailer",               # 9
    "truck",                 # 10
    "driveable_surface",     # 11
    "other_flat",            # 12
    "sidewalk",              # 13
    "terrain",               # 14
    "manmade",               # 15
    "vegetation",            # 16
    "free",                  # 17
)
NUM_CLASSES: int = len(CLASS_NAMES)  # 18, free included
FREE: int = 17
NUM_SEMANTIC: int = 17  # classes 0-16, the ones averaged by mIoU

CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}

# Classes whose primitives may move on their own (velocity decomposition weight α).
DYNAMIC_CLASS_NAMES: tuple[str, ...] = (
    "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "trailer", "truck",
)
DYNAMIC_CLASSES: tuple[int, ...] = tuple(sorted(CLASS_INDEX[n] for n in DYNAMIC_CLASS_NAMES))

# RGB colours (0-255) in the palette commonly used for Occ3D visualisations.
CLASS_COLORS: tuple[tuple[int, int, int], ...] = (
    (0, 0, 0),        # others
    (255, 120, 50),   # barrier
    (255, 192, 203),  # bicycle
    (255, 255, 0),    # bus
    (0, 150, 245),    # car
    (0, 255, 255),    # construction_vehicle
    (200, 180, 0),    # motorcycle
    (255, 0, 0),      # pedestrian
    (255, 240, 150),  # traffic_cone
    (135, 60, 0),     # trailer
    (160, 32, 240),   # truck
    (255, 0, 255),    # driveable_surface
    (139, 137, 137),  # other_flat
    (75, 0, 75),      # sidewalk
    (150, 240, 80),   # terrain
    (230, 230, 250),  # manmade
    (0, 175, 0),      # vegetation
    (255, 255, 255),  # free
)

__all__ = [
    "CLASS_NAMES", "NUM_CLASSES", "FREE", "NUM_SEMANTIC", "CLASS_INDEX",
    "DYNAMIC_CLASS_NAMES", "DYNAMIC_CLASSES", "CLASS_COLORS",
]
