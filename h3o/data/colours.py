"""Colours of labels and maps as plain uint8 arrays (shared by ``h3o.viz.figures`` and the label specs' drawing).

numpy only, with matplotlib's colour maps imported where one is needed; no figure is made here.
"""

from __future__ import annotations

import numpy as np
import torch

OCC3D_PALETTE = np.array([
    [0, 0, 0],        # others
    [255, 120, 50],   # barrier
    [255, 192, 203],  # bicycle
    [255, 255, 0],    # bus
    [0, 150, 245],    # car
    [0, 255, 255],    # construction_vehicle
    [200, 180, 0],    # motorcycle
    [255, 0, 0],      # pedestrian
    [255, 240, 150],  # traffic_cone
    [135, 60, 0],     # trailer
    [160, 32, 240],   # truck
    [255, 0, 255],    # driveable_surface
    [175, 0, 75],     # other_flat
    [75, 0, 75],      # sidewalk
    [150, 240, 80],   # terrain
    [230, 230, 250],  # manmade
    [0, 175, 0],      # vegetation
    [255, 255, 255],  # free
], dtype=np.uint8)
"""(18, 3) RGB of the Occ3D-nuScenes classes (the colours of the Occ3D / FB-Occ visualisers)."""
IGNORE_RGB = np.array([128, 128, 128], np.uint8)
"""Colour of "no label" (255) pixels and voxels."""


def palette(num_classes: int) -> np.ndarray:
    """(num_classes, 3) uint8 colours: the Occ3D palette for 18 classes, else matplotlib's tab20."""
    if num_classes == len(OCC3D_PALETTE):
        return OCC3D_PALETTE
    # deferred: matplotlib, only when a palette beyond Occ3D's is drawn (data workers never import it)
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    return (np.array([cmap(i % 20)[:3] for i in range(num_classes)]) * 255).astype(np.uint8)


def as_numpy(x) -> np.ndarray:
    """A tensor (any device) or array-like as a numpy array."""
    return x.detach().cpu().numpy() if torch.is_tensor(x) else np.asarray(x)


def colorize(labels, colours: np.ndarray) -> np.ndarray:
    """Class ids (...) -> RGB (..., 3) uint8; ids outside the palette (255 = no label) are grey."""
    labels = as_numpy(labels).astype(np.int64)
    ok = (labels >= 0) & (labels < len(colours))
    out = np.broadcast_to(IGNORE_RGB, labels.shape + (3,)).copy()
    out[ok] = colours[labels[ok]]
    return out


def normals_rgb(normals) -> np.ndarray:
    """(..., 3) unit normals -> (..., 3) uint8 RGB as (n + 1) / 2; zero vectors (no label) are black."""
    n = as_numpy(normals).astype(np.float32)
    rgb = ((n + 1.0) * 0.5 * 255).clip(0, 255).astype(np.uint8)
    rgb[np.abs(n).sum(-1) == 0] = 0
    return rgb


def scalar_rgba(values, vmin: float | None = None, vmax: float | None = None, mask=None, cmap: str = "turbo") -> np.ndarray:
    """(h, w) values -> (h, w, 4) uint8 RGBA through a matplotlib colour map over [vmin, vmax]
    (None: the map's own min / max; values outside are clipped); ``mask`` (h, w) True = transparent."""
    # deferred: matplotlib, only when a scalar map is drawn (data workers never import it)
    from matplotlib import colormaps

    # deferred: as above
    from matplotlib.colors import Normalize

    v = as_numpy(values).astype(np.float64)
    finite = np.isfinite(v) & (True if mask is None else ~as_numpy(mask).astype(bool))
    lo = vmin if vmin is not None else float(v[finite].min()) if finite.any() else 0.0
    hi = vmax if vmax is not None else float(v[finite].max()) if finite.any() else 1.0
    rgba = colormaps[cmap](Normalize(lo, hi if hi > lo else lo + 1.0, clip=True)(np.where(finite, v, lo)), bytes=True)
    rgba[~finite] = 0
    return rgba
