"""The nuScenes sensor rig (six cameras + LIDAR_TOP), shipped with the package.

The numbers in ``nuscenes_rig.json`` are the calibrated-sensor records of one nuScenes keyframe:
camera intrinsics at 1600 x 900 and sensor-to-ego extrinsics (camera frame x right, y down, z forward;
ego frame x forward, y left, z up, origin on the ground under the rear axle).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from h3o.core.geometry import scale_intrinsics

RIG_FILE = Path(__file__).with_name("nuscenes_rig.json")


@dataclass
class Rig:
    """Cameras and LiDAR of one sample, intrinsics at ``image_size``."""

    camera_names: list[str]
    """Camera names in the rig's order."""
    image_size: tuple[int, int]
    """(H, W) the intrinsics refer to."""
    cam2img: np.ndarray
    """(N, 3, 3) float64 pinhole intrinsics in pixels of ``image_size``."""
    cam2ego: np.ndarray
    """(N, 4, 4) float64 camera-to-ego transforms."""
    lidar2ego: np.ndarray
    """(4, 4) float64 LiDAR-to-ego transform."""

    def scaled(self, image_size: tuple[int, int]) -> "Rig":
        """The same rig with intrinsics for images resized to ``image_size`` (H, W); x and y scale separately."""
        H0, W0 = self.image_size
        H, W = image_size
        K = scale_intrinsics(torch.from_numpy(self.cam2img), W / W0, H / H0).numpy()
        return Rig(list(self.camera_names), (int(H), int(W)), K, self.cam2ego.copy(), self.lidar2ego.copy())


def nuscenes_rig(image_size: tuple[int, int] | None = None) -> Rig:
    """The nuScenes rig, with intrinsics scaled from 1600 x 900 to ``image_size`` (H, W) if given."""
    if not RIG_FILE.is_file():
        raise FileNotFoundError(f"rig file {RIG_FILE} is missing from the installed package")
    d = json.loads(RIG_FILE.read_text())
    names = list(d["camera_order"])
    rig = Rig(
        camera_names=names,
        image_size=tuple(d["image_size"]),
        cam2img=np.asarray([d["cameras"][n]["cam2img"] for n in names], np.float64),
        cam2ego=np.asarray([d["cameras"][n]["cam2ego"] for n in names], np.float64),
        lidar2ego=np.asarray(d["lidar2ego"], np.float64),
    )
    return rig if image_size is None else rig.scaled(image_size)
