"""3D ground truth: voxel semantics from the primitives, visibility masks by ray traversal.

Rules (also in docs/FORMAT.md):
- a voxel is occupied by a solid primitive if the open primitive and the open voxel cube intersect
  (exact tests: separating axes for yaw boxes, closest point for cylinders and ellipsoids);
- the ground is a surface, not a solid: the one voxel layer containing z = 0 is the ground layer, and
  each of its voxels takes the majority region class (driveable_surface, other_flat, sidewalk, terrain)
  of a 4 x 4 sampling of its footprint; sidewalk slabs (kerbs) belong to that layer; voxels below are free;
- where several classes meet in a voxel, the first class of ``PRIORITY`` wins (small and thin things
  first, so that a pedestrian next to a car or a pole in a canopy does not vanish); ground-layer
  stuff loses against every object;
- a ray observes every voxel it passes through up to and including the voxel of its first surface hit
  (DDA traversal, exact); voxels behind the hit are unobserved.
"""

from __future__ import annotations

import numpy as np

from h3o.core.geometry import GridConfig
from h3o.data.synthetic.raycast import _expand, prim_corners
from h3o.data.synthetic.scene import (
    BARRIER,
    BICYCLE,
    BOX,
    BUS,
    CAR,
    CONE,
    CONSTRUCTION,
    CYL,
    MANMADE,
    MOTORCYCLE,
    OTHERS,
    PEDESTRIAN,
    SIDEWALK,
    TRAILER,
    TRUCK,
    VEGETATION,
    Scene,
)

FREE = 17
PRIORITY = [PEDESTRIAN, CONE, BICYCLE, MOTORCYCLE, BARRIER, OTHERS, CAR, TRUCK, TRAILER, BUS, CONSTRUCTION,
            MANMADE, VEGETATION]
"""Class precedence inside one voxel, highest first; ground classes come after all of these."""
_RANK = np.full(256, 200, np.uint8)
_RANK[PRIORITY] = np.arange(len(PRIORITY))
GROUND_RANK = 100


def ground_layer(grid: GridConfig) -> int:
    """Index of the voxel layer that contains the ground surface z = 0."""
    k = (0.0 - grid.range_min[2]) / grid.voxel_size
    if not 0 <= k < grid.shape[2] or abs(k - round(k)) < 1e-6:
        raise ValueError(f"grid z range {grid.range_min[2]}..{grid.range_max[2]}: z = 0 must lie strictly inside a voxel layer")
    return int(np.floor(k))


def voxelise(scene: Scene, grid: GridConfig):
    """Semantics (X, Y, Z) uint8 (17 = free) and the object id (X, Y, Z) int32 (0 = stuff) of every voxel."""
    X, Y, Z = grid.shape
    vs = grid.voxel_size
    lo = np.asarray(grid.range_min, np.float64)
    sem = np.full((X, Y, Z), FREE, np.uint8)
    rank = np.full((X, Y, Z), 255, np.uint8)
    obj = np.zeros((X, Y, Z), np.int32)

    k = ground_layer(grid)
    s = 4
    fx = lo[0] + (np.arange(X * s) + 0.5) * vs / s
    fy = lo[1] + (np.arange(Y * s) + 0.5) * vs / s
    gx, gy = np.meshgrid(fx, fy, indexing="ij")
    cls = scene.ground.regions(gx.ravel(), gy.ravel())[0].reshape(X, s, Y, s)
    ids = np.arange(11, 15)  # driveable, other_flat, sidewalk, terrain
    votes = np.stack([(cls == c).sum((1, 3)) for c in ids])
    sem[:, :, k] = ids[np.argmax(votes, 0)]
    rank[:, :, k] = GROUND_RANK

    pr = scene.prims
    corners = prim_corners(pr)
    a = vs / 2
    dims = np.array([X, Y, Z])
    i0 = np.clip(np.floor((corners.min(1) - lo) / vs).astype(int), 0, dims)
    i1 = np.clip(np.ceil((corners.max(1) - lo) / vs).astype(int), 0, dims)
    for p in range(len(pr["kind"])):
        if pr["cls"][p] == SIDEWALK or (i1[p] <= i0[p]).any():
            continue
        cx = lo[0] + (np.arange(i0[p, 0], i1[p, 0]) + 0.5) * vs - pr["centre"][p, 0]
        cy = lo[1] + (np.arange(i0[p, 1], i1[p, 1]) + 0.5) * vs - pr["centre"][p, 1]
        cz = lo[2] + (np.arange(i0[p, 2], i1[p, 2]) + 0.5) * vs - pr["centre"][p, 2]
        dx, dy, dz = cx[:, None, None], cy[None, :, None], cz[None, None, :]
        hx, hy, hz = pr["half"][p]
        kind = pr["kind"][p]
        if kind == BOX:
            c, sn = abs(np.cos(pr["yaw"][p])), abs(np.sin(pr["yaw"][p]))
            cs, ss = np.cos(pr["yaw"][p]), np.sin(pr["yaw"][p])
            xy = (
                (np.abs(dx) < a + hx * c + hy * sn) & (np.abs(dy) < a + hx * sn + hy * c)
                & (np.abs(dx * cs + dy * ss) < hx + a * (c + sn)) & (np.abs(-dx * ss + dy * cs) < hy + a * (c + sn))
            )
            hit = xy & (np.abs(dz) < hz + a)
        elif kind == CYL:
            ex, ey = np.maximum(np.abs(dx) - a, 0), np.maximum(np.abs(dy) - a, 0)
            hit = (ex * ex + ey * ey < hx * hx) & (np.abs(dz) < hz + a)
        else:
            ex = np.maximum(np.abs(dx) - a, 0) / hx
            ey = np.maximum(np.abs(dy) - a, 0) / hy
            ez = np.maximum(np.abs(dz) - a, 0) / hz
            hit = ex * ex + ey * ey + ez * ez < 1
        sl = tuple(slice(i0[p, j], i1[p, j]) for j in range(3))
        r = _RANK[pr["cls"][p]]
        win = hit & (r < rank[sl])
        sem[sl][win] = pr["cls"][p]
        rank[sl][win] = r
        obj[sl][win] = pr["obj"][p]
    return sem, obj


def traverse(o: np.ndarray, d: np.ndarray, t_end: np.ndarray, grid: GridConfig) -> np.ndarray:
    """Flat indices of the voxels that rays o + t d pass through for 0 <= t <= t_end (exact).

    A ray visits its start voxel and, at every crossing of a voxel face, the voxel behind that face,
    so the visited set is found from the face crossings of each axis without marching.

    Args:
        o, d: (R, 3) ego-frame origins and directions; t_end: (R,) end parameter (inf = to the grid edge).
    Returns:
        (M,) int64 flat indices into the (X, Y, Z) grid, with repeats.
    """
    dims = np.array(grid.shape)
    lo = np.asarray(grid.range_min, np.float64)
    o = (o - lo) / grid.voxel_size
    d = d / grid.voxel_size
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (0 - o) * inv, (dims - o) * inv
        tn = np.nanmax(np.fmin(ta, tb), 1)
        tf = np.nanmin(np.fmax(ta, tb), 1)
    ts = np.maximum(tn, 0.0)
    te = np.minimum(tf, t_end)
    act = ts < te
    o, d, ts, te = o[act], d[act], ts[act], te[act]
    i_s = np.clip(np.floor(o + ts[:, None] * d), 0, dims - 1).astype(np.int64)
    i_e = np.clip(np.floor(o + te[:, None] * d), 0, dims - 1).astype(np.int64)

    def flat(ijk):
        ijk = np.clip(ijk, 0, dims - 1)
        return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]

    out = [flat(i_s)]
    for a in range(3):
        owner, off = _expand(np.abs(i_e[:, a] - i_s[:, a]))
        pos = d[owner, a] > 0
        plane = np.where(pos, i_s[owner, a] + 1 + off, i_s[owner, a] - off)
        t = (plane - o[owner, a]) / d[owner, a]
        ijk = np.floor(o[owner] + t[:, None] * d[owner]).astype(np.int64)
        ijk[:, a] = np.where(pos, plane, plane - 1)
        out.append(flat(ijk))
    return np.concatenate(out)


def visibility_mask(grid: GridConfig, *ray_sets) -> np.ndarray:
    """uint8 (X, Y, Z) mask of the voxels observed by any of the ray sets ``(o, d, t_end)``."""
    m = np.zeros(int(np.prod(grid.shape)), np.uint8)
    for o, d, t_end in ray_sets:
        m[traverse(o, d, t_end, grid)] = 1
    return m.reshape(grid.shape)


def point_voxels(points: np.ndarray, grid: GridConfig) -> np.ndarray:
    """Flat voxel index of every point (K, 3) inside the grid, -1 outside."""
    dims = np.array(grid.shape)
    ijk = np.floor((points - np.asarray(grid.range_min)) / grid.voxel_size).astype(np.int64)
    inside = ((ijk >= 0) & (ijk < dims)).all(1)
    flat = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    return np.where(inside, flat, -1)

