"""2D labels from LiDAR, shared by the nuScenes and SemanticKITTI converters.

Depth and semantics come from projecting labelled LiDAR points into each camera at the label
resolution (nearest point per pixel, camera-z depth). Normals come either from precomputed maps
(e.g. Metric3D v2, as in the paper) or, as a weaker substitute, from the densified LiDAR depth.

All maps follow ``h3o.data.prepared.write_labels2d``: depth 0 / semantics 255 / normals 0 = no label.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d
from kornia.geometry.depth import depth_to_normals
from PIL import Image

from h3o.core.geometry import project_points, scale_intrinsics
from h3o.data.classes import IGNORE_INDEX


def label_intrinsics_for(cam2img: np.ndarray, image_size, label_size) -> np.ndarray:
    """Intrinsics (N, 3, 3) at ``label_size`` (h, w) for images of ``image_size`` (H, W)."""
    H, W = image_size
    h, w = label_size
    K = torch.as_tensor(np.asarray(cam2img, np.float64))
    return scale_intrinsics(K, w / W, h / H).numpy()


def zbuffer(pix: np.ndarray, depth: np.ndarray, values: np.ndarray | None, size: int, fill: int = IGNORE_INDEX):
    """Keep the nearest point per pixel (the one z-buffer of h3o: LiDAR labels and ``viz.project_occupancy``).

    Args:
        pix: (P,) flat pixel index; depth: (P,) camera z; values: optional (P,) per-point value.
        size: number of pixels; fill: value of pixels no point reaches.
    Returns:
        (size,) float32 depth map (0 = no point) and (size,) value map of ``values``' dtype (``fill`` =
        no point) or None. Of equally near points of a pixel the first in input order wins.
    """
    out_d = np.zeros(size, np.float32)
    out_v = np.full(size, fill, values.dtype) if values is not None else None
    if pix.size == 0:
        return out_d, out_v
    order = np.lexsort((depth, pix))  # by pixel, then by depth (stable): first of each pixel is nearest
    p_sorted = pix[order]
    first = np.ones(p_sorted.size, bool)
    first[1:] = p_sorted[1:] != p_sorted[:-1]
    keep = order[first]
    out_d[pix[keep]] = depth[keep]
    if values is not None:
        out_v[pix[keep]] = values[keep]
    return out_d, out_v


def project_lidar_labels(
    points_ego: np.ndarray,
    point_labels: np.ndarray | None,
    cam2ego: np.ndarray,
    label_intrinsics: np.ndarray,
    label_size: tuple[int, int],
    labelled: np.ndarray | None = None,
):
    """LiDAR points -> per-camera depth and semantic maps at the label resolution.

    Args:
        points_ego: (P, 3) points in the ego frame of ``cam2ego``.
        point_labels: (P,) uint8 class per point (255 = unknown), or None (semantics all 255).
        cam2ego: (N, 4, 4); label_intrinsics: (N, 3, 3) at ``label_size`` (h, w).
        labelled: optional (P,) bool, points allowed to set semantics (default: label != 255).
            Depth uses every point; semantics uses the nearest *labelled* point of a pixel, so
            unlabelled sweep points densify depth without hiding the keyframe's labels.
    Returns:
        depth (N, h, w) float32 camera z (0 = none), semantics (N, h, w) uint8 (255 = none),
        points_per_camera (N,) number of points that landed inside each image.
    """
    if points_ego.ndim != 2 or points_ego.shape[1] != 3:
        raise ValueError(f"project_lidar_labels: points must be (P, 3), got {points_ego.shape}")
    h, w = label_size
    pts = torch.as_tensor(np.asarray(points_ego, np.float64))
    uv, valid, z = project_points(
        pts,
        torch.as_tensor(np.asarray(cam2ego, np.float64)),
        torch.as_tensor(np.asarray(label_intrinsics, np.float64)),
        (h, w),
        return_depth=True,
    )
    uv, valid, z = uv.numpy(), valid.numpy(), z.numpy()
    n = cam2ego.shape[0]
    depth = np.zeros((n, h * w), np.float32)
    sem = np.full((n, h * w), IGNORE_INDEX, np.uint8)
    counts = np.zeros(n, np.int64)
    if point_labels is not None:
        point_labels = np.asarray(point_labels, np.uint8)
        if labelled is None:
            labelled = point_labels != IGNORE_INDEX
    for c in range(n):
        m = valid[c]
        counts[c] = int(m.sum())
        # integer pixel = pixel centre, so the pixel of u is floor(u + 0.5)
        col = np.clip(np.floor(uv[c, m, 0] + 0.5).astype(np.int64), 0, w - 1)
        row = np.clip(np.floor(uv[c, m, 1] + 0.5).astype(np.int64), 0, h - 1)
        pix = row * w + col
        depth[c], _ = zbuffer(pix, z[c, m], None, h * w)
        if point_labels is not None:
            lm = labelled[m]
            _, sem[c] = zbuffer(pix[lm], z[c, m][lm], point_labels[m][lm], h * w)
    return depth.reshape(n, h, w), sem.reshape(n, h, w), counts


def densify_depth(depth: np.ndarray, sigma: float = 2.0, min_weight: float = 0.05) -> np.ndarray:
    """Fill sparse depth maps (N, h, w) by normalised Gaussian convolution; 0 where no point is near."""
    d = torch.as_tensor(np.asarray(depth, np.float32)).unsqueeze(1)
    m = (d > 0).float()
    k = 2 * max(1, int(round(3 * sigma))) + 1  # the kernel reaches 3 sigma
    # separable normalised Gaussian with zero padding: pixels beyond the border add no weight
    num, den = (gaussian_blur2d(t, (k, k), (sigma, sigma), border_type="constant") for t in (d * m, m))
    dense = torch.where(den > min_weight, num / den.clamp(min=1e-8), torch.zeros_like(num))
    return dense.squeeze(1).numpy()


def estimate_normals(depth: np.ndarray, label_intrinsics: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    """Camera-frame normals (N, 3, h, w) facing the camera, from densified LiDAR depth.

    A weaker substitute for foundation-model normals: LiDAR is sparse, so the normals are smooth
    over a few pixels and missing (0) far from any point.
    """
    dense = densify_depth(depth, sigma)
    d = torch.as_tensor(dense).unsqueeze(1)
    K = torch.as_tensor(np.asarray(label_intrinsics, np.float32))
    n = depth_to_normals(d, K)  # points away from the camera (kornia's convention)
    n = -n
    # a normal needs valid depth at the pixel and its right/bottom neighbours
    ok = d > 0
    ok = ok & torch.roll(ok, -1, dims=3) & torch.roll(ok, -1, dims=2)
    ok[..., -1, :] = False
    ok[..., :, -1] = False
    n = torch.where(ok & torch.isfinite(n), n, torch.zeros_like(n))
    return n.numpy().astype(np.float32)


def load_normal_map(path: Path, label_size: tuple[int, int], what: str = "") -> np.ndarray:
    """Read one precomputed normal map and resample it to ``label_size``.

    Accepted files: ``.npy`` float (3, H, W) or (H, W, 3) unit normals; ``.png`` 8-bit RGB with
    n = rgb / 255 * 2 - 1 (the usual visualisation encoding, lossy). Convention: camera frame of
    h3o (x right, y down, z forward), pointing towards the camera; zero vectors mean no label.
    Returns (3, h, w) float32.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{what}missing normal map {path}")
    try:
        if path.suffix == ".npy":
            a = np.load(path, allow_pickle=False).astype(np.float32)
        else:
            with Image.open(path) as im:
                a = np.asarray(im.convert("RGB"), np.float32) / 255.0 * 2.0 - 1.0
    except (OSError, ValueError) as e:
        raise ValueError(f"{what}corrupt normal map {path} ({e})") from e
    if a.ndim == 3 and a.shape[-1] == 3 and a.shape[0] != 3:
        a = a.transpose(2, 0, 1)
    if a.ndim != 3 or a.shape[0] != 3:
        raise ValueError(f"{what}normal map {path} has shape {a.shape}, expected (3, H, W) or (H, W, 3)")
    t = torch.as_tensor(a).unsqueeze(0)
    valid = (t.norm(dim=1, keepdim=True) > 0.5).float()
    t = F.interpolate(t, size=tuple(label_size), mode="bilinear", align_corners=False)
    valid = F.interpolate(valid, size=tuple(label_size), mode="nearest")
    norm = t.norm(dim=1, keepdim=True)
    t = torch.where((norm > 1e-3) & (valid > 0), t / norm.clamp(min=1e-3), torch.zeros_like(t))
    return t[0].numpy()


def load_label_map(path: Path, label_size: tuple[int, int], num_classes: int, what: str = "") -> np.ndarray:
    """Read one precomputed 2D semantic map (a segmenter's output) and resample it to ``label_size``.

    Accepted files: ``.png`` single-channel 8-bit or ``.npy`` integer (H, W), each pixel a class id in
    ``[0, num_classes)`` or 255 = no label, over the whole camera image. Resampled by nearest
    neighbour at pixel centres (``nearest-exact``), so a class id is never blended. Returns (h, w) uint8.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{what}missing semantic map {path}")
    try:
        if path.suffix == ".npy":
            a = np.load(path, allow_pickle=False)
        else:
            with Image.open(path) as im:
                if im.mode not in ("L", "P", "I", "I;16"):
                    raise ValueError(f"mode {im.mode}, expected a single-channel image of class ids")
                a = np.asarray(im)
    except (OSError, ValueError) as e:
        raise ValueError(f"{what}corrupt semantic map {path} ({e})") from e
    if a.ndim != 2 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what}semantic map {path} is {a.dtype} {a.shape}, expected integer class ids (H, W)")
    bad = (a != IGNORE_INDEX) & ((a < 0) | (a >= num_classes))
    if bad.any():
        raise ValueError(f"{what}semantic map {path} holds class {int(a[bad][0])}, expected 0..{num_classes - 1} or 255")
    t = torch.from_numpy(a.astype(np.int64))[None, None].float()
    return F.interpolate(t, size=tuple(label_size), mode="nearest-exact")[0, 0].numpy().astype(np.uint8)
