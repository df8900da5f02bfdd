"""What a viewer page shows, as plain data: ``scene_payload`` turns one sample's label grids (and
optionally its cameras) into a JSON-able dict that ``h3o.viz.viewer_page`` embeds in the HTML.

numpy only (plus the metric and colour helpers of h3o); nothing here draws. Voxels are listed once, as
the union of those occupied in the ground truth or the prediction, each with its linear index, both
classes, its error code (``h3o.viz.figures.bev_errors``: 1 correct, 2 false occupied, 3 missed, 4 wrong class)
and whether it is scored (inside ``mask_camera`` and not unknown); the page groups them into layers.

Ground truth 255 (``IGNORE_INDEX``: unknown, e.g. SemanticKITTI's invalid voxels) is not drawn as a class:
such a voxel counts as outside the mask, as the metrics ignore it, and is listed only where the prediction
occupies it.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from h3o.data.classes import IGNORE_INDEX
from h3o.data.colours import as_numpy, palette
from h3o.metrics.occ3d import confusion_matrix, iou_from_confusion
from h3o.viz.figures import ERROR_NAMES, ERROR_RGB, bev_errors

FORMAT_VERSION = 1
"""Version of the payload the page's script reads (``h3o/viz/viewer_static/viewer.js``)."""


@dataclass
class ViewerConfig:
    """How a sample is drawn in the viewer page."""

    frustum_depth: float = 4.0
    """Length of the drawn camera frustums in metres (the camera images sit on their far ends)."""
    image_width: int = 320
    """Embedded camera images are scaled down to at most this width in pixels."""
    jpeg_quality: int = 80
    """JPEG quality of the embedded camera images (1-95)."""
    ego_box: tuple[float, float, float, float, float, float] = (-1.0, 3.1, -0.9, 0.9, 0.0, 1.6)
    """The ego car as a box (x0, x1, y0, y1, z0, z1) in metres, ego frame (the nuScenes data car, whose
    origin is on the ground under the rear axle)."""

    def check(self) -> None:
        if not self.frustum_depth > 0:
            raise ValueError(f"viewer.frustum_depth must be > 0, got {self.frustum_depth}")
        if self.image_width < 16:
            raise ValueError(f"viewer.image_width must be >= 16, got {self.image_width}")
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f"viewer.jpeg_quality must be in [1, 95], got {self.jpeg_quality}")
        x0, x1, y0, y1, z0, z1 = self.ego_box
        if not (x0 < x1 and y0 < y1 and z0 < z1):
            raise ValueError(f"viewer.ego_box must be (x0, x1, y0, y1, z0, z1) with each lower < upper, got {self.ego_box}")


def b64(a: np.ndarray) -> str:
    """Little-endian bytes of an array as base64 text (the page decodes it into a typed array)."""
    return base64.b64encode(np.ascontiguousarray(a).astype(a.dtype.newbyteorder("<"), copy=False).tobytes()).decode("ascii")


def union_voxels(gt, pred, free_id: int, mask=None) -> dict[str, np.ndarray]:
    """The voxels occupied in ``gt`` or ``pred``, in C order of the grid.

    Args:
        gt, pred: (X, Y, Z) class ids; ``gt`` may hold 255 (unknown).
        mask: optional (X, Y, Z) bool (``mask_camera``); None counts every voxel as inside.
    Returns:
        ``index`` (V,) uint32 linear index ``(x * Y + y) * Z + z``, ``gt`` and ``pred`` (V,) uint8
        classes, ``error`` (V,) uint8 codes of ``bev_errors`` (never 0), ``mask`` (V,) uint8 0/1: 1 where
        the voxel is scored (inside ``mask`` and its GT known). An unknown GT voxel is listed with GT
        ``free_id`` (nothing drawn in the GT layer) and mask 0, and only where ``pred`` occupies it.
    """
    gt, pred = as_numpy(gt).astype(np.int64), as_numpy(pred).astype(np.int64)
    if gt.ndim != 3 or pred.shape != gt.shape:
        raise ValueError(f"union_voxels: gt and pred must both be (X, Y, Z), got {gt.shape} and {pred.shape}")
    mask = np.ones(gt.shape, bool) if mask is None else as_numpy(mask).astype(bool)
    if mask.shape != gt.shape:
        raise ValueError(f"union_voxels: mask must be {gt.shape}, got {mask.shape}")
    for name, a in (("gt", gt), ("pred", pred)):
        if a.size and (a.min() < 0 or a.max() > 255):
            raise ValueError(f"union_voxels: {name} class ids must be in [0, 255], got [{a.min()}, {a.max()}]")
    unknown = gt == IGNORE_INDEX
    gt = np.where(unknown, free_id, gt)
    index = np.flatnonzero((gt != free_id) | (pred != free_id))
    g, p = gt.reshape(-1)[index], pred.reshape(-1)[index]
    return {
        "index": index.astype(np.uint32),
        "gt": g.astype(np.uint8),
        "pred": p.astype(np.uint8),
        "error": bev_errors(p, g, free_id).astype(np.uint8),
        "mask": (mask & ~unknown).reshape(-1)[index].astype(np.uint8),
    }


def sample_iou(gt, pred, num_classes: int, free_id: int, mask=None) -> tuple[float, list[float | None]]:
    """This sample's Occ3D mIoU and per-class IoU (percent, inside ``mask``, GT 255 ignored; None for a class
    in neither grid), from the evaluation's own confusion matrix. gt, pred, mask: (X, Y, Z)."""
    g, p = torch.as_tensor(as_numpy(gt)).long(), torch.as_tensor(as_numpy(pred)).long()
    valid = g != IGNORE_INDEX  # unknown: ignored, as Occ3DMIoU does
    if mask is not None:
        valid &= torch.as_tensor(as_numpy(mask)).bool()
    iou = iou_from_confusion(confusion_matrix(p, g, num_classes, valid)) * 100
    per_class = [None if torch.isnan(v) else round(float(v), 2) for v in iou]
    kept = [v for i, v in enumerate(per_class) if i != free_id and v is not None]
    return (round(float(np.mean(kept)), 2) if kept else float("nan")), per_class


def frustum_corners(cam2ego, intrinsics, image_size, depth: float) -> np.ndarray:
    """Each camera's centre and the corners of its image at camera-z ``depth``, in the ego frame.

    Args:
        cam2ego: (N, 4, 4) camera (x right, y down, z forward) to ego.
        intrinsics: (N, 3, 3) pinhole matrices in pixels of images of ``image_size`` (H, W).
    Returns:
        (N, 5, 3) float64: the centre, then the corners top-left, top-right, bottom-right, bottom-left
        (pixel-centre convention: the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]).
    """
    c2e, K = np.asarray(as_numpy(cam2ego), np.float64), np.asarray(as_numpy(intrinsics), np.float64)
    if c2e.ndim != 3 or c2e.shape[1:] != (4, 4) or K.shape != (c2e.shape[0], 3, 3):
        raise ValueError(f"frustum_corners: expected cam2ego (N, 4, 4) and intrinsics (N, 3, 3), got {c2e.shape} and {K.shape}")
    H, W = image_size
    uv1 = np.array([[-0.5, -0.5, 1], [W - 0.5, -0.5, 1], [W - 0.5, H - 0.5, 1], [-0.5, H - 0.5, 1]], np.float64)
    rays = np.einsum("nij,kj->nki", np.linalg.inv(K), uv1)  # (N, 4, 3) at camera z = 1
    pts = np.concatenate([np.zeros((len(K), 1, 3)), rays * depth], axis=1)  # (N, 5, 3) camera frame
    return np.einsum("nij,nkj->nki", c2e[:, :3, :3], pts) + c2e[:, None, :3, 3]


def jpeg_data_url(image: np.ndarray, max_width: int, quality: int) -> str:
    """(H, W, 3) uint8 RGB -> a ``data:image/jpeg;base64,...`` URL, scaled down to at most ``max_width``."""
    im = Image.fromarray(np.asarray(image, np.uint8))
    if im.width > max_width:
        im = im.resize((max_width, max(1, round(im.height * max_width / im.width))), Image.BILINEAR)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def camera_payload(cam2ego, intrinsics, image_size, names=None, images=None, cfg: ViewerConfig | None = None) -> list[dict]:
    """The cameras of a sample for ``scene_payload``: name, frustum corners and optionally the image.

    Args:
        cam2ego: (N, 4, 4); intrinsics: (N, 3, 3) for images of ``image_size`` (H, W).
        names: N camera names (default ``cam0``, ...).
        images: optional (N, H, W, 3) uint8 RGB, embedded as JPEG.
    """
    cfg = cfg or ViewerConfig()
    corners = frustum_corners(cam2ego, intrinsics, image_size, cfg.frustum_depth)
    names = list(names) if names is not None else [f"cam{i}" for i in range(len(corners))]
    if len(names) != len(corners) or (images is not None and len(images) != len(corners)):
        raise ValueError(f"camera_payload: {len(corners)} cameras, {len(names)} names, {None if images is None else len(images)} images")
    return [{"name": str(n), "corners": np.round(c, 4).tolist(),
             "image": None if images is None else jpeg_data_url(images[i], cfg.image_width, cfg.jpeg_quality)}
            for i, (n, c) in enumerate(zip(names, corners))]


def scene_payload(gt, pred, *, class_names, free_id: int, range_min, voxel_size: float, token: str, mask=None,
                  cameras: list[dict] | None = None, source: str = "", cfg: ViewerConfig | None = None) -> dict:
    """Everything the page needs for one sample, JSON-able.

    Args:
        gt, pred: (X, Y, Z) class ids (ground truth and prediction). ``gt`` None: a sample without ground
            truth (``h3o.predict --frames``): the page shows the prediction only, with no error layer, mask
            switch or IoU (``has_gt`` False).
        class_names: all class names by id, free included.
        range_min: (3,) grid corner in metres; voxel ``[i, j, k]`` has its centre at
            ``range_min + ([i, j, k] + 0.5) * voxel_size``.
        mask: optional (X, Y, Z) bool ``mask_camera`` (None: every voxel is scored; the page offers a mask
            switch only where some voxel is not, outside ``mask`` or of unknown GT 255).
        cameras: from ``camera_payload``, or None.
        source: one line saying where the prediction came from (checkpoint, folder).
    """
    cfg = cfg or ViewerConfig()
    cfg.check()
    names = list(class_names)
    if not 0 <= free_id < len(names):
        raise ValueError(f"scene_payload: free_id {free_id} is not a class id of {len(names)} classes")
    has_gt = gt is not None
    if not has_gt:
        gt, mask = np.full(as_numpy(pred).shape, free_id, np.uint8), None
    vox = union_voxels(gt, pred, free_id, mask)
    miou, per_class = sample_iou(gt, pred, len(names), free_id, mask) if has_gt else (float("nan"), [None] * len(names))
    shape = as_numpy(gt).shape
    return {
        "format_version": FORMAT_VERSION,
        "token": str(token),
        "source": source,
        "grid": {"shape": [int(s) for s in shape], "range_min": [float(v) for v in range_min], "voxel_size": float(voxel_size)},
        "classes": {"names": names, "colours": palette(len(names)).tolist(), "free_id": int(free_id)},
        "errors": {"codes": [1, 2, 3, 4], "names": [ERROR_NAMES[c] for c in (1, 2, 3, 4)],
                   "colours": [ERROR_RGB[c].tolist() for c in (1, 2, 3, 4)]},
        "has_gt": has_gt,
        "has_mask": mask is not None or bool((as_numpy(gt) == IGNORE_INDEX).any()),
        "voxels": {"count": int(len(vox["index"])), **{k: b64(v) for k, v in vox.items()}},
        "miou": None if np.isnan(miou) else miou,
        "per_class_iou": per_class,
        "cameras": cameras or [],
        "ego_box": [float(v) for v in cfg.ego_box],
    }
