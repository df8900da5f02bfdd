"""Exact, vectorised ray casting against the analytic primitives of a scene.

Rays are bucketed into *cells* (a pixel of a camera, or a (beam, azimuth) bin of the LiDAR); each
primitive is tested only against the rays of the cells its bounding box covers, so the cost grows
with the projected area of the objects rather than with rays x primitives.
"""

from __future__ import annotations

import numpy as np

from h3o.data.synthetic.scene import BOX, CYL, ELL, Scene

EPS = 1e-6
_EDGES = np.array([[i, j] for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])
"""The 12 edges of a box whose corners are numbered by their (x, y, z) sign bits."""


def prim_corners(prims: dict) -> np.ndarray:
    """(P, 8, 3) corners of every primitive's bounding box (an oriented box for boxes), ego frame."""
    c, h, yaw = prims["centre"], prims["half"], prims["yaw"]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    local = signs[None] * h[:, None, :]  # (P, 8, 3)
    cs, sn = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = cs * local[..., 0] - sn * local[..., 1]
    y = sn * local[..., 0] + cs * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + c[:, None, :]


def camera_rects(corners: np.ndarray, cam2ego: np.ndarray, K: np.ndarray, image_size, margin: int = 2):
    """Pixel rectangles covered by each primitive in each camera.

    Args:
        corners: (P, 8, 3) bounding-box corners; cam2ego: (N, 4, 4); K: (N, 3, 3) at ``image_size`` (H, W).
    Returns:
        (cam, prim, r0, r1, c0, c1) int arrays, rows [r0, r1) and columns [c0, c1), one entry per
        (camera, primitive) pair that can be seen.
    """
    H, W = image_size
    zn = 0.05
    out = []
    for n in range(len(cam2ego)):
        R, t = cam2ego[n, :3, :3], cam2ego[n, :3, 3]
        pc = (corners - t) @ R  # (P, 8, 3) camera frame: R^T (p - t)
        # box edges that cross the near plane contribute their crossing point: the projected hull of
        # the part in front of the camera is then exact, also for objects beside the camera
        a, b = pc[:, _EDGES[:, 0]], pc[:, _EDGES[:, 1]]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (zn - a[..., 2]) / (b[..., 2] - a[..., 2])
        cross = (s > 0) & (s < 1)
        xing = a + np.where(cross, s, 0)[..., None] * (b - a)
        pts = np.concatenate([pc, xing], 1)
        ok = np.concatenate([pc[..., 2] >= zn, cross], 1)
        z = np.where(ok, np.maximum(pts[..., 2], zn), 1.0)
        u = (K[n, 0, 0] * pts[..., 0] + K[n, 0, 1] * pts[..., 1]) / z + K[n, 0, 2]
        v = K[n, 1, 1] * pts[..., 1] / z + K[n, 1, 2]
        big = 1e9
        u0 = np.floor(np.where(ok, u, big).min(1)) - margin
        u1 = np.ceil(np.where(ok, u, -big).max(1)) + margin + 1
        v0 = np.floor(np.where(ok, v, big).min(1)) - margin
        v1 = np.ceil(np.where(ok, v, -big).max(1)) + margin + 1
        u0, u1 = np.clip(u0, 0, W), np.clip(u1, 0, W)
        v0, v1 = np.clip(v0, 0, H), np.clip(v1, 0, H)
        keep = np.nonzero(ok.any(1) & (u1 > u0) & (v1 > v0))[0]
        out.append(np.stack([np.full(len(keep), n), keep, v0[keep], v1[keep], u0[keep], u1[keep]], 1))
    a = np.concatenate(out).astype(np.int64)
    return tuple(a.T)


def lidar_rects(corners: np.ndarray, lidar2ego: np.ndarray, elevations: np.ndarray, n_az: int):
    """(beam, azimuth) rectangles covered by each primitive, seen from the LiDAR.

    Beam b has elevation ``elevations[b]`` (descending, uniform); azimuth bin j is 2 pi j / n_az in the
    LiDAR frame. Bounds use the xy bounding circle of the corners, so they are conservative.
    Returns (zero, prim, r0, r1, c0, c1); columns may exceed n_az and wrap around.
    """
    R, t = lidar2ego[:3, :3], lidar2ego[:3, 3]
    q = (corners - t) @ R
    m = q[..., :2].mean(1)
    rad = np.linalg.norm(q[..., :2] - m[:, None], axis=-1).max(1) + 0.05
    dist = np.linalg.norm(m, axis=-1)
    inside = dist <= rad + 0.1
    zmin, zmax = q[..., 2].min(1), q[..., 2].max(1)
    rmin, rmax = np.maximum(dist - rad, 0.05), dist + rad
    emax = np.where(zmax > 0, np.arctan2(zmax, rmin), np.arctan2(zmax, rmax))
    emin = np.where(zmin < 0, np.arctan2(zmin, rmin), np.arctan2(zmin, rmax))
    step = elevations[0] - elevations[1]
    r0 = np.floor((elevations[0] - emax) / step) - 1
    r1 = np.ceil((elevations[0] - emin) / step) + 2
    r0, r1 = np.clip(r0, 0, len(elevations)), np.clip(r1, 0, len(elevations))
    daz = 2 * np.pi / n_az
    az = np.mod(np.arctan2(m[:, 1], m[:, 0]), 2 * np.pi)
    half = np.arcsin(np.clip(rad / np.maximum(dist, 1e-6), 0, 1))
    c0 = np.where(inside, 0, np.floor((az - half) / daz) - 1)
    c1 = np.where(inside, n_az, np.ceil((az + half) / daz) + 2)
    c1 = np.minimum(c1, c0 + n_az)
    keep = np.nonzero(r1 > r0)[0]
    a = np.stack([np.zeros(len(keep)), keep, r0[keep], r1[keep], c0[keep], c1[keep]], 1).astype(np.int64)
    return tuple(a.T)


def _expand(counts: np.ndarray):
    """For ranges of the given lengths: (owner of each element, offset inside its range)."""
    owner = np.repeat(np.arange(len(counts)), counts)
    offs = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, offs


def candidate_pairs(ray_cell: np.ndarray, grid: tuple[int, int, int], rects, wrap: bool = False):
    """(ray, primitive) pairs whose ray lies in a cell covered by the primitive's rectangle.

    Args:
        ray_cell: (R,) flat cell index ``(n * rows + row) * cols + col`` of every ray.
        grid: (N, rows, cols) of the cell grid.
        rects: (n, prim, r0, r1, c0, c1) from ``camera_rects`` / ``lidar_rects``.
        wrap: columns wrap around (LiDAR azimuth).
    """
    N, rows, cols = grid
    n, prim, r0, r1, c0, c1 = rects
    counts = np.bincount(ray_cell, minlength=N * rows * cols)
    starts = np.cumsum(counts) - counts
    order = np.argsort(ray_cell, kind="stable")
    w = c1 - c0
    owner, off = _expand((r1 - r0) * w)
    row = r0[owner] + off // w[owner]
    col = c0[owner] + off % w[owner]
    if wrap:
        col = np.mod(col, cols)
    cell = (n[owner] * rows + row) * cols + col
    owner2, off2 = _expand(counts[cell])
    rays = order[starts[cell[owner2]] + off2]
    return rays, prim[owner[owner2]]


def intersect(prims: dict, o: np.ndarray, d: np.ndarray, p: np.ndarray):
    """Nearest entry of ray i into primitive p[i] (rays start outside every solid).

    Args:
        o, d: (K, 3) ray origins and directions (ego frame, any length); p: (K,) primitive ids.
    Returns:
        t: (K,) ray parameter of the hit, inf where missed; n: (K, 3) unit outward normal there.
    """
    t = np.full(len(p), np.inf)
    nrm = np.zeros((len(p), 3))
    kind = prims["kind"][p]
    c, h = prims["centre"][p], prims["half"][p]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        sel = np.nonzero(kind == BOX)[0]
        if len(sel):
            yaw = prims["yaw"][p[sel]]
            cs, sn = np.cos(yaw), np.sin(yaw)
            rel = o[sel] - c[sel]
            ol = np.stack([cs * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + cs * rel[:, 1], rel[:, 2]], 1)
            ds = d[sel]
            dl = np.stack([cs * ds[:, 0] + sn * ds[:, 1], -sn * ds[:, 0] + cs * ds[:, 1], ds[:, 2]], 1)
            inv = 1.0 / dl
            ta, tb = (-h[sel] - ol) * inv, (h[sel] - ol) * inv
            tn, tf = np.fmin(ta, tb), np.fmax(ta, tb)
            ax = np.argmax(tn, 1)
            tmin = np.take_along_axis(tn, ax[:, None], 1)[:, 0]
            tmax = tf.min(1)
            ok = (tmin <= tmax) & (tmin > EPS)
            t[sel[ok]] = tmin[ok]
            nl = np.zeros((len(sel), 3))
            nl[np.arange(len(sel)), ax] = -np.sign(dl[np.arange(len(sel)), ax])
            nrm[sel] = np.stack([cs * nl[:, 0] - sn * nl[:, 1], sn * nl[:, 0] + cs * nl[:, 1], nl[:, 2]], 1)
        sel = np.nonzero(kind == CYL)[0]
        if len(sel):
            r, hz = h[sel, 0], h[sel, 2]
            rel = o[sel] - c[sel]
            ds = d[sel]
            a = ds[:, 0] ** 2 + ds[:, 1] ** 2
            b = rel[:, 0] * ds[:, 0] + rel[:, 1] * ds[:, 1]
            cc = rel[:, 0] ** 2 + rel[:, 1] ** 2 - r * r
            disc = b * b - a * cc
            ts = (-b - np.sqrt(disc)) / a
            zs = rel[:, 2] + ts * ds[:, 2]
            side = (disc >= 0) & (a > 0) & (ts > EPS) & (np.abs(zs) <= hz)
            best = np.where(side, ts, np.inf)
            nz = np.zeros(len(sel))
            for sgn in (1.0, -1.0):  # top and bottom caps
                tc = (sgn * hz - rel[:, 2]) / ds[:, 2]
                px, py = rel[:, 0] + tc * ds[:, 0], rel[:, 1] + tc * ds[:, 1]
                cap = (tc > EPS) & (px * px + py * py <= r * r) & (tc < best)
                best = np.where(cap, tc, best)
                nz = np.where(cap, sgn, nz)
            t[sel] = best
            px, py = rel[:, 0] + best * ds[:, 0], rel[:, 1] + best * ds[:, 1]
            capped = nz != 0
            nrm[sel] = np.stack([np.where(capped, 0, px / r), np.where(capped, 0, py / r), nz], 1)
        sel = np.nonzero(kind == ELL)[0]
        if len(sel):
            rad = h[sel]
            ol = (o[sel] - c[sel]) / rad
            dl = d[sel] / rad
            a = (dl * dl).sum(1)
            b = (ol * dl).sum(1)
            cc = (ol * ol).sum(1) - 1.0
            disc = b * b - a * cc
            te = (-b - np.sqrt(disc)) / a
            ok = (disc >= 0) & (te > EPS)
            t[sel[ok]] = te[ok]
            g = (ol + te[:, None] * dl) / rad
            nrm[sel] = g
    bad = ~np.isfinite(t)
    t[bad] = np.inf
    nrm[bad] = 0.0
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return t, nrm


def cast(scene: Scene, o: np.ndarray, d: np.ndarray, pairs) -> dict:
    """First hit of every ray against the ground plane z = 0 and the candidate primitives.

    Args:
        o, d: (R, 3) origins and directions; the ray is o + t d, t > 0.
        pairs: (ray, prim) candidate arrays from ``candidate_pairs``.
    Returns:
        dict with ``t`` (R,) (inf = no hit), ``prim`` (R,) (-1 ground, -2 nothing), ``normal`` (R, 3)
        unit and facing the ray, ``point`` (R, 3), ``cls`` (R,) uint8 (255 = no hit).
    """
    R = len(o)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where((d[:, 2] < -1e-12) & (o[:, 2] > 0), -o[:, 2] / d[:, 2], np.inf)
    t = tg.copy()
    prim = np.where(np.isfinite(tg), -1, -2)
    normal = np.zeros((R, 3))
    normal[:, 2] = 1.0
    ray, pid = pairs
    if len(ray):
        th, nh = intersect(scene.prims, o[ray], d[ray], pid)
        keep = th < tg[ray]
        ray, pid, th, nh = ray[keep], pid[keep], th[keep], nh[keep]
        order = np.lexsort((pid, th, ray))
        ray, pid, th, nh = ray[order], pid[order], th[order], nh[order]
        first = np.ones(len(ray), bool)
        first[1:] = ray[1:] != ray[:-1]
        ray, pid, th, nh = ray[first], pid[first], th[first], nh[first]
        t[ray], prim[ray], normal[ray] = th, pid, nh
    point = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    flip = (normal * d).sum(1) > 0
    normal[flip] *= -1
    cls = np.full(R, 255, np.uint8)
    g = prim == -1
    cls[g] = scene.ground.regions(point[g, 0], point[g, 1])[0]
    s = prim >= 0
    cls[s] = scene.prims["cls"][prim[s]]
    return {"t": t, "prim": prim, "normal": normal, "point": point, "cls": cls}
