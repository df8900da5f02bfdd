"""PNG mosaics of generated samples: per camera RGB, LiDAR depth, LiDAR semantics and normals."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from h3o.core.io import atomic_write_bytes
from h3o.data.dataset import PreparedDataset
from h3o.data.synthetic.sample import png_bytes

PALETTE = np.array([
    [0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255], [200, 180, 0],
    [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255], [139, 137, 137], [75, 0, 75],
    [150, 240, 80], [230, 230, 250], [0, 175, 0], [255, 255, 255],
], np.uint8)
"""Occ3D-nuScenes colours per class id (17 = free)."""


def _turbo_like(x: np.ndarray) -> np.ndarray:
    """A small blue-green-red ramp for x in [0, 1] (no matplotlib needed)."""
    r = np.clip(1.5 - np.abs(4 * x - 3), 0, 1)
    g = np.clip(1.5 - np.abs(4 * x - 2), 0, 1)
    b = np.clip(1.5 - np.abs(4 * x - 1), 0, 1)
    return (np.stack([r, g, b], -1) * 255).astype(np.uint8)


def _up(a: np.ndarray, H: int, W: int) -> np.ndarray:
    """Nearest-neighbour resize of (h, w, ...) to (H, W, ...)."""
    h, w = a.shape[:2]
    return a[(np.arange(H) * h // H)[:, None], (np.arange(W) * w // W)[None, :]]


def mosaic(raw: dict, max_depth: float = 50.0) -> np.ndarray:
    """(6 H, 4 W, 3) uint8: one row per camera, columns RGB | depth | semantics | normals."""
    rows = []
    for n in range(len(raw["images"])):
        rgb = raw["images"][n]
        H, W = rgb.shape[:2]
        d = raw["depth"][n]
        dep = np.where((d > 0)[..., None], _turbo_like(np.clip(1 - d / max_depth, 0, 1)), 0).astype(np.uint8)
        s = raw["semantics"][n]
        sem = np.where((s < 255)[..., None], PALETTE[np.minimum(s, 17)], 0).astype(np.uint8)
        nrm = raw["normals"][n].astype(np.float32).transpose(1, 2, 0)
        nrm = np.where((np.abs(nrm).sum(-1) > 0)[..., None], (nrm * -0.5 + 0.5) * 255, 0).astype(np.uint8)
        rows.append(np.concatenate([rgb, _up(dep, H, W), _up(sem, H, W), _up(nrm, H, W)], 1))
    return np.concatenate(rows, 0)


def write_previews(root: str | Path, count: int = 4) -> list[Path]:
    """Write ``root/preview/<token>.png`` for the first ``count`` samples of each split; returns the paths."""
    root = Path(root)
    out = []
    for split in ("train", "val"):
        try:
            ds = PreparedDataset(root, split, limit=count)
        except (FileNotFoundError, ValueError):
            continue
        for i in range(len(ds)):
            raw = ds.raw(i)
            path = root / "preview" / f"{raw['token']}.png"
            atomic_write_bytes(path, png_bytes(mosaic(raw)))
            out.append(path)
    return out
