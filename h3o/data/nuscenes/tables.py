"""The nuScenes JSON tables, read without nuscenes-devkit: ``NuScenesTables`` (records indexed by token,
poses as 4x4 matrices) and the lidarseg -> Occ3D class map. Used by the converter (``h3o.data.nuscenes.converter``)
and by the RayIoU origins of the evaluation (``h3o.data.nuscenes.poses``).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

from h3o.core.geometry import invert_rigid
from h3o.data.classes import IGNORE_INDEX, OCC3D_CLASSES
from h3o.data.convert import read_json_table

log = logging.getLogger("h3o.data.nuscenes.converter")  # the converter's logger: its warnings land in the conversion log

_O = {name: i for i, name in enumerate(OCC3D_CLASSES)}
LIDARSEG_TO_OCC3D: dict[str, int] = {
    "noise": IGNORE_INDEX,
    "animal": _O["others"],
    "human.pedestrian.adult": _O["pedestrian"],
    "human.pedestrian.child": _O["pedestrian"],
    "human.pedestrian.construction_worker": _O["pedestrian"],
    "human.pedestrian.personal_mobility": _O["others"],
    "human.pedestrian.police_officer": _O["pedestrian"],
    "human.pedestrian.stroller": _O["others"],
    "human.pedestrian.wheelchair": _O["others"],
    "movable_object.barrier": _O["barrier"],
    "movable_object.debris": _O["others"],
    "movable_object.pushable_pullable": _O["others"],
    "movable_object.trafficcone": _O["traffic_cone"],
    "static_object.bicycle_rack": _O["others"],
    "vehicle.bicycle": _O["bicycle"],
    "vehicle.bus.bendy": _O["bus"],
    "vehicle.bus.rigid": _O["bus"],
    "vehicle.car": _O["car"],
    "vehicle.construction": _O["construction_vehicle"],
    "vehicle.emergency.ambulance": _O["others"],
    "vehicle.emergency.police": _O["others"],
    "vehicle.motorcycle": _O["motorcycle"],
    "vehicle.trailer": _O["trailer"],
    "vehicle.truck": _O["truck"],
    "flat.driveable_surface": _O["driveable_surface"],
    "flat.other": _O["other_flat"],
    "flat.sidewalk": _O["sidewalk"],
    "flat.terrain": _O["terrain"],
    "static.manmade": _O["manmade"],
    "static.other": _O["others"],
    "static.vegetation": _O["vegetation"],
    "vehicle.ego": IGNORE_INDEX,
}
"""nuScenes-lidarseg category name (32) -> Occ3D class id (0..16), 255 = no label.

Classes that the 16-class lidarseg benchmark ignores but that are objects (animals, debris,
strollers, bicycle racks, emergency vehicles, static.other) go to Occ3D's ``others`` (general
object); ``noise`` and ``vehicle.ego`` give no label, and ego points are dropped."""

LIDARSEG_INDEX_ORDER = list(LIDARSEG_TO_OCC3D)
"""The lidarseg index order of v1.0 (``category.json`` ``index``), used only when the table lacks it."""


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (3, 3) float64 of a quaternion [w, x, y, z]; normalised first.

    nuScenes stores rotations as pyquaternion's Hamilton quaternions with the real part first, the
    order and convention of kornia's ``quaternion_to_rotation_matrix``.
    """
    q = torch.as_tensor(np.asarray(q, np.float64))
    if q.shape != (4,):
        raise ValueError(f"quaternion must be [w, x, y, z], got shape {tuple(q.shape)}")
    return quaternion_to_rotation_matrix(q).numpy()


def pose_matrix(rec: dict) -> np.ndarray:
    """4x4 transform of a nuScenes record with ``translation`` and ``rotation`` [w, x, y, z]."""
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(rec["rotation"])
    T[:3, 3] = rec["translation"]
    return T


def inv_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse (4, 4) float64 of a rigid transform (4, 4), [R^T | -R^T t] (``h3o.core.geometry.invert_rigid``)."""
    return invert_rigid(torch.as_tensor(np.asarray(T, np.float64))).numpy()


class NuScenesTables:
    """The nuScenes tables this converter needs, indexed by token."""

    def __init__(self, nusc_root: str | Path, version: str):
        self.root = Path(nusc_root)
        tdir = self.root / version
        if not tdir.is_dir():
            raise FileNotFoundError(f"no table folder {tdir} (expected --nusc-root/<version>/*.json)")
        self.version = version

        def load(name):
            return read_json_table(tdir / f"{name}.json")

        self.scenes = load("scene")
        self.samples = {r["token"]: r for r in load("sample")}
        self.sample_data = {r["token"]: r for r in load("sample_data")}
        self.calib = {r["token"]: r for r in load("calibrated_sensor")}
        self.ego_pose = {r["token"]: r for r in load("ego_pose")}
        sensors = {r["token"]: r for r in load("sensor")}
        self.channel_of_calib = {t: sensors[r["sensor_token"]]["channel"] for t, r in self.calib.items()}
        self.keyframe_sd: dict[tuple[str, str], str] = {}
        for t, sd in self.sample_data.items():
            if sd.get("is_key_frame"):
                ch = self.channel_of_calib[sd["calibrated_sensor_token"]]
                self.keyframe_sd[(sd["sample_token"], ch)] = t
        self.lidarseg: dict[str, str] = {}
        self.lidarseg_lut: np.ndarray | None = None
        self.lidarseg_ego_index = LIDARSEG_INDEX_ORDER.index("vehicle.ego")
        lpath = tdir / "lidarseg.json"
        if lpath.is_file():
            self.lidarseg = {r["sample_data_token"]: r["filename"] for r in read_json_table(lpath)}
            self.lidarseg_lut = self._lidarseg_lut(tdir / "category.json")

    def _lidarseg_lut(self, path: Path) -> np.ndarray:
        """(256,) uint8: lidarseg index -> Occ3D class, from ``category.json`` (name + index)."""
        lut = np.full(256, IGNORE_INDEX, np.uint8)
        cats = read_json_table(path) if path.is_file() else []
        indexed = [c for c in cats if "index" in c]
        pairs = [(c["index"], c["name"]) for c in indexed] or list(enumerate(LIDARSEG_INDEX_ORDER))
        if not indexed:
            log.warning("%s has no lidarseg 'index' field; assuming the v1.0 lidarseg order", path)
        for idx, name in pairs:
            if name not in LIDARSEG_TO_OCC3D:
                raise ValueError(f"{path}: unknown lidarseg category {name!r} (index {idx})")
            lut[idx] = LIDARSEG_TO_OCC3D[name]
            if name == "vehicle.ego":
                self.lidarseg_ego_index = idx
        return lut

    def scene_samples(self, scene: dict) -> list[str]:
        """Sample tokens of a scene in time order (following ``next`` from ``first_sample_token``)."""
        out, tok = [], scene["first_sample_token"]
        while tok:
            if tok not in self.samples:
                raise ValueError(f"scene {scene['name']}: sample token {tok} not in sample.json")
            out.append(tok)
            tok = self.samples[tok]["next"]
        return out

    def sd_pose(self, sd_token: str) -> tuple[np.ndarray, np.ndarray]:
        """(sensor2ego, ego2global) 4x4 of a sample_data record."""
        sd = self.sample_data[sd_token]
        return pose_matrix(self.calib[sd["calibrated_sensor_token"]]), pose_matrix(self.ego_pose[sd["ego_pose_token"]])
