"""Colours of ray hits: per-class albedo with procedural texture, Lambertian sun + sky light, sky dome."""

from __future__ import annotations

import numpy as np

from h3o.data.synthetic.scene import (
    DRIVEABLE,
    OTHER_FLAT,
    SIDEWALK,
    T_BARK,
    T_BUS,
    T_FACADE,
    T_FOLIAGE,
    T_GLASS,
    T_PAVING,
    T_STRIPES,
    T_VEHICLE,
    TERRAIN,
    Scene,
)


def value_noise(p: np.ndarray, cell: float, seed: int = 0) -> np.ndarray:
    """Deterministic hash noise in [0, 1) per cubic cell of size ``cell`` of points (K, 3)."""
    q = np.floor(p / cell).astype(np.int64)
    h = (q[:, 0] * 73856093) ^ (q[:, 1] * 19349663) ^ (q[:, 2] * 83492791) ^ (seed * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float64) / 65536.0


def ground_albedo(scene: Scene, p: np.ndarray) -> np.ndarray:
    cls, mark = scene.ground.regions(p[:, 0], p[:, 1])
    n1 = value_noise(p, 0.35)[:, None]
    n2 = value_noise(p, 2.0, 1)[:, None]
    col = np.broadcast_to(scene.ground.tint, p.shape) * (0.85 + 0.2 * n1 + 0.1 * n2)
    col = np.where((cls == TERRAIN)[:, None], np.array([0.3, 0.42, 0.16]) * (0.6 + 0.5 * n1 + 0.3 * n2), col)
    col = np.where((cls == OTHER_FLAT)[:, None], np.array([0.5, 0.46, 0.4]) * (0.8 + 0.3 * n1), col)
    col = np.where((cls == SIDEWALK)[:, None], np.array([0.6, 0.58, 0.55]) * (0.85 + 0.2 * n1), col)
    col = np.where(((mark == 1) & (cls == DRIVEABLE))[:, None], np.array([0.85, 0.85, 0.8]), col)
    col = np.where(((mark == 2) & (cls == DRIVEABLE))[:, None], np.array([0.9, 0.9, 0.88]), col)
    return col


def prim_albedo(scene: Scene, prim: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    pr = scene.prims
    base = pr["colour"][prim].astype(np.float64)
    tex = pr["tex"][prim]
    c = pr["centre"][prim]
    zrel = p[:, 2] - (c[:, 2] - pr["half"][prim, 2])  # height above the primitive's bottom
    noise = value_noise(p, 0.2, 2)[:, None]
    col = base * (0.92 + 0.16 * noise)
    dark = np.array([0.06, 0.06, 0.07])
    glass = np.array([0.12, 0.15, 0.2])
    side = np.abs(n[:, 2]) < 0.5
    m = (tex == T_VEHICLE) & (zrel < 0.35)  # wheels and the shadow under the body
    col[m] = dark
    m = (tex == T_GLASS) & side & (zrel > 0.08)
    col[m] = glass
    m = (tex == T_BUS) & side & (zrel > 1.2) & (zrel < 2.5)
    col[m] = glass
    # facades: floors of 3 m with windows along the wall; the along-wall coordinate is x + y
    s = p[:, 0] + p[:, 1]
    m = (tex == T_FACADE) & side & (np.mod(zrel, 3.0) > 1.0) & (np.mod(zrel, 3.0) < 2.3) & (np.mod(s, 2.6) < 1.6)
    col[m] = glass * (0.8 + 0.6 * noise[m])
    m = tex == T_FOLIAGE
    col[m] = base[m] * (0.55 + 0.9 * value_noise(p[m], 0.3, 3)[:, None])
    m = tex == T_BARK
    col[m] = base[m] * (0.7 + 0.5 * value_noise(p[m], 0.1, 4)[:, None])
    m = (tex == T_STRIPES) & (np.mod(zrel + s * 0.3, 0.3) < 0.12)
    col[m] = np.array([0.95, 0.95, 0.95])
    m = (tex == T_PAVING) & ~side & ((np.mod(p[:, 0], 0.6) < 0.04) | (np.mod(p[:, 1], 0.6) < 0.04))
    col[m] *= 0.75
    m = (tex == T_PAVING) & side
    col[m] *= 0.8
    return col


def shade(scene: Scene, hit: dict, d: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(R, 3) RGB in [0, 1] of rays with hits ``hit`` (from ``raycast.cast``) and directions ``d``."""
    R = len(d)
    prim, p, n = hit["prim"], hit["point"], hit["normal"]
    alb = np.zeros((R, 3))
    g = prim == -1
    alb[g] = ground_albedo(scene, p[g])
    s = prim >= 0
    alb[s] = prim_albedo(scene, prim[s], p[s], n[s])
    lam = np.clip(n @ scene.sun, 0, None)[:, None]
    sky_light = 0.35 + 0.15 * n[:, 2:3]
    col = alb * (sky_light + 0.85 * lam)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    up = np.clip(dn[:, 2:3], 0, 1) ** 0.5
    sky = scene.sky[0] * (1 - up) + scene.sky[1] * up
    sky = sky + 0.5 * np.clip(dn @ scene.sun, 0, 1)[:, None] ** 64
    dist = np.where(np.isfinite(hit["t"]), hit["t"], 0.0) * np.linalg.norm(d, axis=1)
    haze = (1 - np.exp(-dist / 250.0))[:, None]
    col = col * (1 - haze) + scene.sky[0] * haze
    col = np.where((prim == -2)[:, None], sky, col)
    col = col + rng.normal(0, 0.01, col.shape)
    return np.clip(col, 0, 1)
