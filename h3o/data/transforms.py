"""Image pipeline on raw samples: resize, crop, horizontal flip and colour jitter, keeping geometry consistent.

Every transform takes and returns a raw sample dict (see ``h3o.data.prepared.load_raw_sample``):
images (N, H, W, 3) uint8 with ``intrinsics`` (N, 3, 3) at that size, ``cam2ego`` (N, 4, 4), the 3D
grids ``occ`` / ``mask_camera`` / ``mask_lidar`` (X, Y, Z) and, when present, the 2D label maps of
the enabled heads (``depth`` / ``semantics`` (N, h, w), ``normals`` (N, 3, h, w), ...: one per
``LabelSpec``, see ``h3o.data.aux_labels``) with their own ``label_intrinsics``.

Why resize and crop touch only ``intrinsics``: they change how the image samples the world, not the
world. The renderer casts rays from the 2D labels' own ``label_intrinsics`` and ``cam2ego``, so the
labels stay valid as they are. A horizontal flip is different: to stay a true 3D scene it mirrors the
world in ego y (grids flipped along y, which needs a y range symmetric about 0), every image and label
map horizontally, ``cam2ego' = Fy @ cam2ego @ Fx`` (Fy = diag(1, -1, 1, 1) in ego, Fx = diag(-1, 1, 1,
1) in the camera; det stays +1), ``cx' = W - 1 - cx`` (pixel-centre convention) and each label map
as its spec says (``LabelSpec.flip``: mirrored, camera-x components such as the normals' negated).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from h3o.core.geometry import scale_intrinsics
from h3o.data.aux_labels import DEFAULT_LABELS, label_keys

FLIP_EGO = np.diag([1.0, -1.0, 1.0, 1.0]).astype(np.float32)
FLIP_CAM = np.diag([-1.0, 1.0, 1.0, 1.0]).astype(np.float32)


@dataclass
class TransformConfig:
    """Input image pipeline. The defaults do no augmentation apart from the resize to ``image_size``."""

    image_size: list[int] = field(default_factory=lambda: [0, 0])
    """(H, W) the images are resized to before the backbone; [0, 0] keeps the stored size."""
    keep_aspect: bool = False
    """False: stretch to ``image_size`` exactly. True: scale uniformly so the image covers
    ``image_size``, then crop at ``crop_anchor`` (BEVDet style: 900x1600 -> 396x704 -> 352x704)."""
    crop_anchor: list[float] = field(default_factory=lambda: [1.0, 0.5])
    """(vertical, horizontal) place of the crop window in the resized image: 0 = top/left,
    1 = bottom/right. The default keeps the bottom (road) and centres horizontally."""
    resize_range: list[float] = field(default_factory=lambda: [1.0, 1.0])
    """Training only: an extra random scale factor drawn uniformly per camera from this range;
    an image smaller than ``image_size`` is padded with black."""
    random_crop: bool = False
    """Training only: place the crop window uniformly at random instead of at ``crop_anchor``."""
    flip_prob: float = 0.0
    """Training only: probability of the 3D horizontal flip (mirrors the world in ego y)."""
    brightness: float = 0.0
    """Training only: colour jitter, brightness factor uniform in [1 - b, 1 + b], per camera."""
    contrast: float = 0.0
    """Training only: contrast factor uniform in [1 - c, 1 + c] around the mean grey, per camera."""
    saturation: float = 0.0
    """Training only: saturation factor uniform in [1 - s, 1 + s], per camera."""
    seed: int | None = None
    """None: fresh randomness on every call. An int: augmentation drawn from (seed, epoch, index),
    reproducible; call ``Transform.set_epoch`` each epoch to vary it."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        for name in ("image_size", "crop_anchor", "resize_range"):
            if len(getattr(self, name)) != 2:
                raise ValueError(f"{name} takes 2 values, got {list(getattr(self, name))}")
        if not 0.0 <= self.flip_prob <= 1.0:
            raise ValueError(f"flip_prob must be in [0, 1], got {self.flip_prob}")
        if any(v < 0 for v in self.image_size) or not 0 < self.resize_range[0] <= self.resize_range[1]:
            raise ValueError(f"image_size must be >= 0 and resize_range 0 < lo <= hi, got {list(self.image_size)}, {list(self.resize_range)}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")


def _resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (h, w, 3) uint8, bilinear with antialiasing."""
    if img.shape[:2] == tuple(size):
        return img
    x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    return x[0].round().clamp(0, 255).byte().permute(1, 2, 0).numpy()


def _crop(img: np.ndarray, y0: int, x0: int, size: tuple[int, int]) -> np.ndarray:
    """Window [y0, y0 + h) x [x0, x0 + w) of ``img``, zero-padded where it leaves the image."""
    h, w = size
    out = np.zeros((h, w, img.shape[2]), img.dtype)
    H, W = img.shape[:2]
    sy, sx = max(0, y0), max(0, x0)
    ey, ex = min(H, y0 + h), min(W, x0 + w)
    if ey > sy and ex > sx:
        out[sy - y0:ey - y0, sx - x0:ex - x0] = img[sy:ey, sx:ex]
    return out


def resize_crop_camera(img: np.ndarray, K: np.ndarray, size, scale: tuple[float, float], offset: tuple[int, int]):
    """Resize one image by ``scale`` (sx, sy) then crop a ``size`` (h, w) window at ``offset`` (y0, x0).

    Returns the new image and intrinsics (pixel-centre convention: u' = (u + 0.5) * sx - 0.5 - x0).
    """
    H0, W0 = img.shape[:2]
    newH, newW = max(1, round(H0 * scale[1])), max(1, round(W0 * scale[0]))
    out = _crop(_resize(img, (newH, newW)), offset[0], offset[1], size)
    Kt = scale_intrinsics(torch.as_tensor(np.asarray(K, np.float64)), newW / W0, newH / H0).numpy()
    Kt[0, 2] -= offset[1]
    Kt[1, 2] -= offset[0]
    return out, Kt.astype(np.float32)


def resize_images(raw: dict, size: tuple[int, int]) -> dict:
    """Resize all images of a raw sample to ``size`` (H, W), updating the intrinsics (stretching)."""
    H0, W0 = raw["images"].shape[1:3]
    if tuple(size) == (H0, W0):
        return raw
    out = dict(raw)
    ims, Ks = zip(*[resize_crop_camera(im, K, size, (size[1] / W0, size[0] / H0), (0, 0))
                    for im, K in zip(raw["images"], raw["intrinsics"])])
    out["images"], out["intrinsics"] = np.stack(ims), np.stack(Ks)
    return out


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics (..., 3, 3) of the horizontally mirrored image: cx' = W - 1 - cx, skew negated."""
    K = np.array(K, np.float32, copy=True)
    K[..., 0, 2] = width - 1 - K[..., 0, 2]
    K[..., 0, 1] = -K[..., 0, 1]
    return K


RAW_KEYS = frozenset({"token", "images", "intrinsics", "cam2ego", "occ", "mask_camera", "mask_lidar", "has_occ", "label_intrinsics"})
"""The keys of a raw sample other than its 2D label maps."""


def flip_sample(raw: dict, labels=DEFAULT_LABELS) -> dict:
    """The 3D horizontal flip: mirror the world in ego y and every image / label map horizontally.
    A sample with neighbour views is refused (their poses and maps are not mirrored).

    ``labels``: the specs of the raw sample's 2D label maps; a map of a key no spec names is refused
    (it would stay unflipped, out of step with its image)."""
    if raw.get("neighbours") is not None:
        raise ValueError(f"flip_sample: sample {raw.get('token')} holds neighbour views, which the flip does not mirror "
                         "(data.transform.flip_prob=0 with data.neighbour_views)")
    specs = {s.key: s for s in labels}
    unknown = sorted(set(raw) - RAW_KEYS - set(specs) - {"neighbours"})
    if unknown:
        raise ValueError(f"flip_sample: sample {raw.get('token')} holds {unknown}, which no LabelSpec of {sorted(specs)} "
                         f"says how to flip; pass the heads' specs")
    out = dict(raw)
    out["images"] = np.ascontiguousarray(raw["images"][:, :, ::-1])
    out["intrinsics"] = flip_intrinsics(raw["intrinsics"], raw["images"].shape[2])
    out["cam2ego"] = (FLIP_EGO @ np.asarray(raw["cam2ego"], np.float32) @ FLIP_CAM).astype(np.float32)
    for k in ("occ", "mask_camera", "mask_lidar"):
        out[k] = np.ascontiguousarray(np.asarray(raw[k])[:, ::-1, :])
    present = [s for k, s in specs.items() if k in raw]
    for s in present:
        out[s.key] = np.ascontiguousarray(s.flip(raw[s.key]))
    if "label_intrinsics" in raw and present:
        out["label_intrinsics"] = flip_intrinsics(raw["label_intrinsics"], raw[present[0].key].shape[-1])
    return out


def colour_jitter(img: np.ndarray, brightness: float, contrast: float, saturation: float) -> np.ndarray:
    """Apply brightness, contrast and saturation factors (1 = unchanged) to one (H, W, 3) uint8 image."""
    x = img.astype(np.float32) * brightness
    grey = x @ np.array([0.299, 0.587, 0.114], np.float32)
    x = (x - grey.mean()) * contrast + grey.mean()
    grey = (x @ np.array([0.299, 0.587, 0.114], np.float32))[..., None]
    x = grey + (x - grey) * saturation
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


class Transform:
    """The configured pipeline as a callable ``(raw, index) -> raw``.

    Args:
        cfg: the pipeline settings.
        train: apply the random augmentations (evaluation only resizes / crops at ``crop_anchor``).
        grid_range: optional ``(range_min, range_max)`` of the 3D grid; with it, a flip on a grid
            whose y range is not symmetric about 0 is refused (the flip mirrors y about 0).
        labels: the ``LabelSpec`` of each 2D label map of the samples (the enabled heads'), which
            say how the flip changes them.
    """

    def __init__(self, cfg: TransformConfig, train: bool, grid_range=None, labels=DEFAULT_LABELS):
        self.cfg = cfg
        self.labels = tuple(labels)
        label_keys(self.labels)
        self.train = train
        self.epoch = 0
        if len(cfg.image_size) != 2 or len(cfg.crop_anchor) != 2 or len(cfg.resize_range) != 2:
            raise ValueError(f"TransformConfig: image_size, crop_anchor and resize_range take 2 values, got {cfg}")
        if not 0.0 <= cfg.flip_prob <= 1.0:
            raise ValueError(f"TransformConfig.flip_prob must be in [0, 1], got {cfg.flip_prob}")
        if grid_range is not None and train and cfg.flip_prob > 0:
            lo, hi = float(grid_range[0][1]), float(grid_range[1][1])
            if abs(lo + hi) > 1e-6:
                raise ValueError(f"flip_prob > 0 needs a grid y range symmetric about 0, got [{lo}, {hi}]")

    def is_random(self) -> bool:
        """Whether a call may return another result for the same sample (a training augmentation is on)."""
        c = self.cfg
        return self.train and (list(c.resize_range) != [1.0, 1.0] or c.random_crop or c.flip_prob > 0
                               or bool(c.brightness or c.contrast or c.saturation))

    def set_epoch(self, epoch: int) -> None:
        """Vary the seeded augmentations per epoch."""
        self.epoch = int(epoch)

    def _rng(self, index: int) -> np.random.Generator:
        if self.cfg.seed is None:
            return np.random.default_rng()
        return np.random.default_rng([self.cfg.seed, self.epoch, int(index)])

    def _geometry(self, raw: dict, rng: np.random.Generator) -> dict:
        c = self.cfg
        N, H0, W0 = raw["images"].shape[:3]
        Ht, Wt = (c.image_size if c.image_size[0] > 0 else (H0, W0))
        aug = self.train and (list(c.resize_range) != [1.0, 1.0] or c.random_crop)
        if not aug and not c.keep_aspect:
            return resize_images(raw, (Ht, Wt))
        ims, Ks = [], []
        for im, K in zip(raw["images"], raw["intrinsics"]):
            if c.keep_aspect:
                sx = sy = max(Ht / H0, Wt / W0)
            else:
                sx, sy = Wt / W0, Ht / H0
            if self.train:
                r = rng.uniform(*c.resize_range)
                sx, sy = sx * r, sy * r
            dy, dx = round(H0 * sy) - Ht, round(W0 * sx) - Wt
            if self.train and c.random_crop:
                y0 = int(rng.integers(min(0, dy), max(0, dy) + 1))
                x0 = int(rng.integers(min(0, dx), max(0, dx) + 1))
            else:
                y0, x0 = round(c.crop_anchor[0] * dy), round(c.crop_anchor[1] * dx)
            im2, K2 = resize_crop_camera(im, K, (Ht, Wt), (sx, sy), (y0, x0))
            ims.append(im2)
            Ks.append(K2)
        out = dict(raw)
        out["images"], out["intrinsics"] = np.stack(ims), np.stack(Ks)
        return out

    def __call__(self, raw: dict, index: int) -> dict:
        c = self.cfg
        rng = self._rng(index)
        raw = self._geometry(raw, rng)
        if not self.train:
            return raw
        if c.flip_prob > 0 and rng.random() < c.flip_prob:
            raw = flip_sample(raw, self.labels)
        if c.brightness or c.contrast or c.saturation:
            def factor(a):
                return float(rng.uniform(1 - a, 1 + a)) if a else 1.0
            raw = dict(raw)
            raw["images"] = np.stack([
                colour_jitter(im, factor(c.brightness), factor(c.contrast), factor(c.saturation))
                for im in raw["images"]
            ])
        return raw
