"""Image pipeline on raw samples: resize (and, later, crop/flip/colour jitter) keeping geometry consistent.

Every transform takes and returns a raw sample dict (see ``h3o.data.prepared.load_raw_sample``):
images (N, H, W, 3) uint8 with intrinsics (N, 3, 3) at that size.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from h3o.geometry import scale_intrinsics


@dataclass
class TransformConfig:
    """Input image pipeline."""

    image_size: list[int] = field(default_factory=lambda: [0, 0])
    """(H, W) the images are resized to before the backbone; [0, 0] keeps the stored size."""


def resize_images(raw: dict, size: tuple[int, int]) -> dict:
    """Resize all images of a raw sample to ``size`` (H, W), updating the intrinsics."""
    H0, W0 = raw["images"].shape[1:3]
    H, W = size
    if (H, W) == (H0, W0):
        return raw
    x = torch.from_numpy(np.ascontiguousarray(raw["images"])).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False, antialias=True)
    out = dict(raw)
    out["images"] = x.round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
    K = torch.as_tensor(np.asarray(raw["intrinsics"], np.float32))
    out["intrinsics"] = scale_intrinsics(K, W / W0, H / H0).numpy()
    return out


class Transform:
    """The configured pipeline as a callable ``(raw, index) -> raw``."""

    def __init__(self, cfg: TransformConfig, train: bool):
        self.cfg = cfg
        self.train = train

    def __call__(self, raw: dict, index: int) -> dict:
        if self.cfg.image_size[0] > 0:
            raw = resize_images(raw, tuple(self.cfg.image_size))
        return raw
