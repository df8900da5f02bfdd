"""Label noise: corrupt training 3D labels the way accumulated-LiDAR labels go wrong.

Four effects, each scaled by ``strength`` in [0, 1] (0 = exact labels):
- dropped objects: thin (few voxels) and far objects vanish with a probability growing with distance;
- bloated or eroded surfaces: free voxels next to a surface take its class, or exposed surface voxels
  become free (one of the two per scene, as accumulation either smears or misses);
- class flips at boundaries: a voxel touching a voxel of another class takes that class;
- holes in occluded areas: spatially coherent blobs of voxels never hit by the LiDAR become free.
The visibility masks are not changed.
"""

from __future__ import annotations

import numpy as np

FREE = 17
_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


def _neighbour(a: np.ndarray, direction: np.ndarray, fill) -> np.ndarray:
    """Value of the neighbour of every voxel in its own ``direction`` (X, Y, Z, index into _DIRS)."""
    out = np.full(a.shape, fill, a.dtype)
    for k, (dx, dy, dz) in enumerate(_DIRS):
        src = [slice(max(s, 0), n + min(s, 0)) for s, n in zip((dx, dy, dz), a.shape)]
        dst = [slice(max(-s, 0), n + min(-s, 0)) for s, n in zip((dx, dy, dz), a.shape)]
        shifted = np.full(a.shape, fill, a.dtype)
        shifted[tuple(dst)] = a[tuple(src)]
        sel = direction == k
        out[sel] = shifted[sel]
    return out


def corrupt(sem: np.ndarray, obj: np.ndarray, mask_lidar: np.ndarray, voxel_centres: np.ndarray, strength: float,
            rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of ``sem`` (X, Y, Z) uint8; ``obj`` gives object ids, ``voxel_centres`` (X, Y, Z, 3)."""
    if strength <= 0:
        return sem
    sem = sem.copy()
    rmax = np.abs(voxel_centres[..., :2]).max()
    dist = np.linalg.norm(voxel_centres[..., :2], axis=-1)
    # 1. dropped thin and far objects
    ids, inv, counts = np.unique(obj, return_inverse=True, return_counts=True)
    inv = inv.reshape(obj.shape)
    mean_d = np.bincount(inv.ravel(), weights=dist.ravel()) / counts
    p_drop = strength * np.clip(0.1 + 0.7 * mean_d / rmax + 0.4 * (counts <= 6), 0, 0.95)
    drop = (rng.random(len(ids)) < p_drop) & (ids > 0)
    sem[drop[inv] & (sem != FREE)] = FREE
    # 2. bloated or eroded surfaces
    occ = sem != FREE
    direction = rng.integers(0, 6, sem.shape)
    nb = _neighbour(sem, direction, FREE)
    if rng.random() < 0.5:
        grow = ~occ & (nb != FREE) & (rng.random(sem.shape) < 0.35 * strength)
        sem[grow] = nb[grow]
    else:
        shrink = occ & (nb == FREE) & (rng.random(sem.shape) < 0.3 * strength)
        sem[shrink] = FREE
    # 3. class flips at boundaries
    direction = rng.integers(0, 6, sem.shape)
    nb = _neighbour(sem, direction, FREE)
    flip = (sem != FREE) & (nb != FREE) & (nb != sem) & (rng.random(sem.shape) < 0.4 * strength)
    sem[flip] = nb[flip]
    # 4. holes in occluded areas: a coarse random field, upsampled, thresholded
    X, Y, Z = sem.shape
    coarse = rng.random(((X + 3) // 4, (Y + 3) // 4, (Z + 1) // 2))
    field = coarse.repeat(4, 0)[:X].repeat(4, 1)[:, :Y].repeat(2, 2)[:, :, :Z]
    hole = (mask_lidar == 0) & (sem != FREE) & (field < 0.6 * strength)
    sem[hole] = FREE
    return sem
