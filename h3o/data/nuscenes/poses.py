"""RayIoU ray origins from the nuScenes ego poses, as SparseOcc's evaluation builds them.

SparseOcc (``loaders/ego_pose_dataset.py``) casts the rays of a keyframe from the LiDAR positions of the
keyframes of its scene, expressed in the ego frame of the current keyframe (the frame of the Occ3D grid):

1. the scene's keyframes in time order (all of them, the current one included);
2. for each, its LIDAR_TOP pose ``global_from_lidar = ego2global @ lidar2ego`` (the ego pose and
   calibration of the keyframe's LIDAR_TOP sample_data); the origin is the translation of
   ``inv(global_from_lidar_current) @ global_from_lidar_frame``, rounded to float32 (the current frame
   gives 0), then mapped into the current ego frame with the current ``lidar2ego``;
3. origins with |x| >= 39 m or |y| >= 39 m are dropped;
4. if more than 8 remain, 8 are kept, at indices ``round(linspace(0, n - 1, 8))``.

The tables are read with ``NuScenesTables`` (h3o.data.nuscenes.tables, plain JSON, no nuscenes-devkit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from h3o.data.nuscenes.tables import NuScenesTables, inv_rigid

MAX_ORIGINS = 8
"""SparseOcc keeps at most 8 origins per sample."""
ORIGIN_XY_LIMIT = 39.0
"""SparseOcc keeps origins with |x| < 39 m and |y| < 39 m (ego frame), inside the 40 m grid."""


def find_version(nusc_root) -> str:
    """The table folder name under ``nusc_root`` (e.g. ``v1.0-trainval``): the only subfolder holding
    ``sample.json``; an error names the candidates otherwise."""
    root = Path(nusc_root)
    if not root.is_dir():
        raise FileNotFoundError(f"nuScenes root {root} does not exist")
    found = sorted(p.parent.name for p in root.glob("*/sample.json"))
    if len(found) != 1:
        raise ValueError(
            f"{root}: expected exactly one table folder <version>/sample.json, found {found or 'none'}; "
            "name it with --nusc-version"
        )
    return found[0]


class KeyframeOrigins:
    """SparseOcc's RayIoU origins (metres, current ego frame) per keyframe sample token."""

    def __init__(self, tables: NuScenesTables, max_origins: int = MAX_ORIGINS, xy_limit: float = ORIGIN_XY_LIMIT):
        self.tables = tables
        self.max_origins = max_origins
        self.xy_limit = xy_limit
        self._scene_by_token = {s["token"]: s for s in tables.scenes}
        self._frames: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    @classmethod
    def from_root(cls, nusc_root, version: str | None = None, **kw) -> KeyframeOrigins:
        return cls(NuScenesTables(nusc_root, version or find_version(nusc_root)), **kw)

    def lidar_poses(self, sample_token: str) -> tuple[np.ndarray, np.ndarray]:
        """(lidar2ego, global_from_lidar) 4x4 of a keyframe, from its LIDAR_TOP sample_data."""
        sd = self.tables.keyframe_sd.get((sample_token, "LIDAR_TOP"))
        if sd is None:
            raise ValueError(f"sample {sample_token}: no LIDAR_TOP keyframe in sample_data.json")
        lidar2ego, ego2global = self.tables.sd_pose(sd)
        return lidar2ego, ego2global @ lidar2ego

    def scene_frames(self, sample_token: str) -> tuple[list[str], list[np.ndarray]]:
        """The scene's keyframe tokens in time order and their ``global_from_lidar`` poses."""
        rec = self.tables.samples.get(sample_token)
        if rec is None:
            raise ValueError(f"sample {sample_token} is not in {self.tables.root / self.tables.version}/sample.json")
        scene = self._scene_by_token.get(rec["scene_token"])
        if scene is None:
            raise ValueError(f"sample {sample_token}: scene {rec['scene_token']} not in scene.json")
        tokens = self.tables.scene_samples(scene)
        if scene["token"] not in self._frames:
            self._frames[scene["token"]] = [self.lidar_poses(t)[1] for t in tokens]
        return tokens, self._frames[scene["token"]]

    def __call__(self, sample_token: str) -> np.ndarray:
        """(T, 3) float64 origins, 1 <= T <= max_origins, in the ego frame of ``sample_token``."""
        tokens, poses = self.scene_frames(sample_token)
        ref = tokens.index(sample_token)
        lidar2ego, global_from_lidar = self.lidar_poses(sample_token)
        lidar_from_global = inv_rigid(global_from_lidar)
        out = []
        for i, pose in enumerate(poses):
            # the float32 rounding in the reference LiDAR frame is SparseOcc's
            o = np.zeros(3, np.float32) if i == ref else (lidar_from_global @ pose)[:3, 3].astype(np.float32)
            o_ego = lidar2ego[:3] @ np.append(o.astype(np.float64), 1.0)
            if abs(o_ego[0]) < self.xy_limit and abs(o_ego[1]) < self.xy_limit:
                out.append(o_ego)
        if len(out) > self.max_origins:
            keep = np.round(np.linspace(0, len(out) - 1, self.max_origins)).astype(np.int64)
            out = [out[i] for i in keep]
        return np.stack(out)
