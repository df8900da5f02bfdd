"""Class sets of the supported benchmarks, and Occ3D's grid."""

OCC3D_CLASSES: list[str] = [
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle",
    "pedestrian", "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat",
    "sidewalk", "terrain", "manmade", "vegetation", "free",
]
"""Occ3D-nuScenes: 18 ids, 17 = free."""
OCC3D_FREE = 17

OCC3D_RANGE_MIN = (-40.0, -40.0, -1.0)
OCC3D_RANGE_MAX = (40.0, 40.0, 5.4)
OCC3D_VOXEL_SIZE = 0.4
"""Occ3D-nuScenes' grid (metres): its lower and upper corners and its voxel edge, 200 x 200 x 16 voxels."""

SEMANTICKITTI_CLASSES: list[str] = [
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
]
"""SemanticKITTI SSC: 20 ids, 0 = empty."""
SEMANTICKITTI_FREE = 0

IGNORE_INDEX = 255
"""Label value meaning "no label" in every 2D and 3D label map."""

MOVABLE_CLASSES = frozenset({
    "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian", "trailer", "truck",  # Occ3D
    "other-vehicle", "person", "bicyclist", "motorcyclist",  # SemanticKITTI
})
"""Classes whose objects may move between two frames: a neighbouring pose's label of them need not be
where the current frame's volume holds the object (``data.neighbour_drop_dynamic``)."""


def movable_ids(class_names: list[str]) -> list[int]:
    """The ids of ``class_names`` that name a movable class (``MOVABLE_CLASSES``)."""
    return [i for i, name in enumerate(class_names) if name in MOVABLE_CLASSES]
