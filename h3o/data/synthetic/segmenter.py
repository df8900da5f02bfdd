"""Dense 2D semantic maps as a 2D segmenter would produce them, from the exact per-pixel classes.

A camera-only pipeline can label every pixel with a pretrained 2D segmenter instead of the ~7 % of
pixels a projected LiDAR scan labels. Such maps are dense but not exact, in two ways modelled here
(seeded, so a dataset is reproducible):
- **boundaries** are displaced: each camera's map is resampled through a smooth random displacement
  field of up to ``boundary_px`` pixels (drawn on a grid of ``BOUNDARY_CELL`` pixels and interpolated),
  so class boundaries move coherently by a few pixels, as a segmenter's do, instead of flickering;
- **classes are confused** region by region: each object (one instance, in every camera that sees it),
  and each stuff class in each camera, is relabelled with probability ``confusion`` as the class a
  segmenter mistakes it for (``CONFUSED_AS``: car as truck, terrain as vegetation, ...).
Sky stays unlabelled (255): Occ3D has no sky class.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from h3o.data.classes import IGNORE_INDEX
from h3o.data.synthetic.scene import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONE,
    CONSTRUCTION,
    DRIVEABLE,
    MANMADE,
    MOTORCYCLE,
    OTHER_FLAT,
    OTHERS,
    PEDESTRIAN,
    SIDEWALK,
    TERRAIN,
    TRAILER,
    TRUCK,
    VEGETATION,
)

CONFUSED_AS = {
    OTHERS: MANMADE, BARRIER: CONE, BICYCLE: MOTORCYCLE, BUS: TRUCK, CAR: TRUCK, CONSTRUCTION: TRUCK,
    MOTORCYCLE: BICYCLE, PEDESTRIAN: BICYCLE, CONE: BARRIER, TRAILER: TRUCK, TRUCK: CAR,
    DRIVEABLE: OTHER_FLAT, OTHER_FLAT: DRIVEABLE, SIDEWALK: OTHER_FLAT, TERRAIN: VEGETATION,
    MANMADE: VEGETATION, VEGETATION: TERRAIN,
}
"""The class a segmenter mistakes each class for (a visually or semantically close one)."""
BOUNDARY_CELL = 8
"""Pixels between the nodes of the random displacement field."""


def confuse_regions(classes: np.ndarray, objects: np.ndarray, rng: np.random.Generator, rate: float) -> np.ndarray:
    """Relabel whole regions with probability ``rate`` each.

    Args:
        classes: (N, h, w) uint8 exact classes (255 = sky).
        objects: (N, h, w) int object id of each pixel's surface (0 = stuff or sky).
    Returns:
        (N, h, w) uint8: each object, and each (camera, stuff class), relabelled as ``CONFUSED_AS`` of
        its class with probability ``rate``.
    """
    out = classes.copy()
    if rate <= 0:
        return out
    for obj in np.unique(objects[objects > 0]):
        if rng.random() < rate:
            m = objects == obj
            cls = int(np.bincount(classes[m]).argmax())
            out[m] = CONFUSED_AS.get(cls, cls)
    for n in range(classes.shape[0]):
        stuff = (objects[n] == 0) & (classes[n] != IGNORE_INDEX)
        for cls in np.unique(classes[n][stuff]):
            if rng.random() < rate:
                out[n][stuff & (classes[n] == cls)] = CONFUSED_AS.get(int(cls), int(cls))
    return out


def displace_boundaries(labels: np.ndarray, rng: np.random.Generator, max_px: float) -> np.ndarray:
    """(N, h, w) label maps resampled (nearest) at ``p + d(p)``, ``d`` a smooth random field with
    components uniform in [-max_px, max_px] at nodes ``BOUNDARY_CELL`` pixels apart (bilinear in
    between); positions are clipped to the image."""
    if max_px <= 0:
        return labels.copy()
    N, h, w = labels.shape
    nodes = rng.uniform(-max_px, max_px, (N, 2, h // BOUNDARY_CELL + 2, w // BOUNDARY_CELL + 2))
    d = F.interpolate(torch.from_numpy(nodes), size=(h, w), mode="bilinear", align_corners=True).numpy()
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    y = np.clip(np.rint(yy + d[:, 0]), 0, h - 1).astype(np.int64)
    x = np.clip(np.rint(xx + d[:, 1]), 0, w - 1).astype(np.int64)
    return labels[np.arange(N)[:, None, None], y, x]


def segmenter_labels(classes: np.ndarray, objects: np.ndarray, rng: np.random.Generator, boundary_px: float,
                     confusion: float) -> np.ndarray:
    """A segmenter-like dense map (N, h, w) uint8 of exact classes (N, h, w) (255 = sky) and their
    object ids: regions confused first, then boundaries displaced (see the module docstring)."""
    return displace_boundaries(confuse_regions(classes, objects, rng, confusion), rng, boundary_px)
