"""Builds a tiny nuScenes-format dataroot (JSON tables, samples/ layout) from the real fixture keyframe.

Used by the nuScenes and transform tests. Tables store quaternions [w, x, y, z] and translations, as nuScenes does; the quaternions are derived
from the fixture's matrices. Images and the LiDAR sweep are symlinked, the Occ3D fixture labels are
placed at G/scene-0061/<token>/labels.npz.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch
from kornia.geometry.conversions import rotation_matrix_to_quaternion

from h3o.data.nuscenes.converter import CAMERAS
from h3o.data.nuscenes.tables import LIDARSEG_INDEX_ORDER

FIXTURES = Path(__file__).resolve().parent / "fixtures"
NUSC = FIXTURES / "nuscenes_sample"
OCC3D = FIXTURES / "occ3d_sample" / "labels.npz"
TOKEN = "ca9a282c9e77460f8360f564131a8af5"
VERSION = "v1.0-mini"


def matrix_to_quat(R) -> list[float]:
    """Quaternion [w, x, y, z] (w >= 0) of a rotation matrix (3, 3); re-orthonormalised via SVD first.

    kornia returns either of q and -q; the sign is fixed here so that equal rotations give equal records.
    """
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64)[:3, :3])
    q = rotation_matrix_to_quaternion(torch.from_numpy(U @ Vt)).numpy()
    return (q if q[0] >= 0 else -q).tolist()


def fixture_json() -> dict:
    return json.loads((NUSC / "sample.json").read_text())


def _pose(tok: str, M) -> dict:
    M = np.asarray(M, np.float64)
    return {"token": tok, "translation": M[:3, 3].tolist(), "rotation": matrix_to_quat(M[:3, :3])}


def lidar_points() -> np.ndarray:
    fx = fixture_json()
    return np.fromfile(NUSC / fx["lidar"]["path"], dtype=np.float32).reshape(-1, 5)


def synthetic_lidarseg(points: np.ndarray) -> np.ndarray:
    """Made-up lidarseg indices (the fixture has none): ground by height, else manmade/vegetation."""
    z = points[:, 2]
    idx = np.where(z < -1.4, LIDARSEG_INDEX_ORDER.index("flat.driveable_surface"),
                   np.where(points[:, 0] > 0, LIDARSEG_INDEX_ORDER.index("static.manmade"),
                            LIDARSEG_INDEX_ORDER.index("static.vegetation")))
    return idx.astype(np.uint8)


def build(tmp: Path, lidarseg: bool = True, occ3d: bool = True, version: str = VERSION):
    """Returns (nusc_root, occ3d_gts)."""
    fx = fixture_json()
    root, gts = tmp / "nuscenes", tmp / "gts"
    tdir = root / version
    tdir.mkdir(parents=True)
    sensors, calibs, poses, sds = [], [], [], []

    def add(channel, modality, src_name, calib, ego2global, ts, extra_calib=None):
        sensors.append({"token": f"sensor_{channel}", "channel": channel, "modality": modality})
        c = _pose(f"calib_{channel}", calib)
        c.update(sensor_token=f"sensor_{channel}", camera_intrinsic=extra_calib or [])
        calibs.append(c)
        poses.append(_pose(f"ego_{channel}", ego2global) | {"timestamp": ts})
        rel = f"samples/{channel}/{src_name}"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).symlink_to(NUSC / src_name)
        sd = {"token": f"sd_{channel}", "sample_token": TOKEN, "ego_pose_token": f"ego_{channel}",
              "calibrated_sensor_token": f"calib_{channel}", "timestamp": ts, "fileformat":
              "jpg" if modality == "camera" else "pcd", "is_key_frame": True, "filename": rel,
              "prev": "", "next": "", "width": 1600 if modality == "camera" else 0,
              "height": 900 if modality == "camera" else 0}
        sds.append(sd)

    ts = int(fx["timestamp"] * 1e6)
    add("LIDAR_TOP", "lidar", fx["lidar"]["path"], fx["lidar"]["lidar2ego"], fx["ego2global"], ts)
    for ch in CAMERAS:
        c = fx["cameras"][ch]
        add(ch, "camera", c["path"], c["cam2ego"], c["ego2global"], int(c["timestamp"] * 1e6), c["cam2img"])
    tables = {
        "scene": [{"token": "scene_tok", "name": "scene-0061", "first_sample_token": TOKEN,
                   "last_sample_token": TOKEN, "nbr_samples": 1, "log_token": "log", "description": ""}],
        "sample": [{"token": TOKEN, "timestamp": ts, "scene_token": "scene_tok", "prev": "", "next": ""}],
        "sample_data": sds, "calibrated_sensor": calibs, "ego_pose": poses, "sensor": sensors,
        "category": [{"token": f"cat{i}", "name": n, "description": "", "index": i}
                     for i, n in enumerate(LIDARSEG_INDEX_ORDER)],
    }
    if lidarseg:
        rel = f"lidarseg/{version}/sd_LIDAR_TOP_lidarseg.bin"
        (root / rel).parent.mkdir(parents=True)
        synthetic_lidarseg(lidar_points()).tofile(root / rel)
        tables["lidarseg"] = [{"token": "sd_LIDAR_TOP", "sample_data_token": "sd_LIDAR_TOP", "filename": rel}]
    for name, recs in tables.items():
        (tdir / f"{name}.json").write_text(json.dumps(recs))
    gts.mkdir()
    if occ3d:
        (gts / "scene-0061" / TOKEN).mkdir(parents=True)
        shutil.copy(OCC3D, gts / "scene-0061" / TOKEN / "labels.npz")
    return root, gts


def test_built_tables_reproduce_the_fixture(tmp_path):
    """The quaternion tables give back the fixture's matrices, and the chain to lidar2cam closes."""
    from h3o.data.nuscenes.tables import NuScenesTables, inv_rigid

    fx = fixture_json()
    root, _ = build(tmp_path)
    t = NuScenesTables(root, VERSION)
    l2e, e2g = t.sd_pose(t.keyframe_sd[(TOKEN, "LIDAR_TOP")])
    assert np.abs(l2e - np.asarray(fx["lidar"]["lidar2ego"])).max() < 1e-5
    for ch in CAMERAS:
        c2e, c_e2g = t.sd_pose(t.keyframe_sd[(TOKEN, ch)])
        lidar2cam = inv_rigid(c2e) @ inv_rigid(c_e2g) @ e2g @ l2e
        assert np.abs(lidar2cam - np.asarray(fx["cameras"][ch]["lidar2cam"])).max() < 1e-4, ch
