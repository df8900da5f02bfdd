"""Occ3D-nuScenes converter: nuScenes JSON tables + Occ3D ground truth -> the prepared format.

    python -m h3o.data.nuscenes --nusc-root R --occ3d-gts G --version v1.0-trainval --out PREPARED \
        [--label-size 225 400] [--normals-dir D] [--seg-dir D] [--sweeps K] [--neighbours K] [--skip-bad] \
        [--workers K] [--limit N]

Reads nuScenes' own tables (``R/<version>/{scene,sample,sample_data,calibrated_sensor,ego_pose,
sensor,category,lidarseg}.json``) without nuscenes-devkit. Images and the Occ3D ``labels.npz`` are
referenced in place (absolute paths in ``sample.json``); only the 2D labels are written.

Frames: the 3D grid of Occ3D lives in the ego frame at the keyframe's LiDAR timestamp, so each
camera's ``cam2ego`` is ``inv(ego2global_lidar) @ ego2global_cam @ cam2ego_calib`` (the cameras fire
up to ~40 ms apart from the LiDAR while the car moves). See docs/DATASETS.md.

Neighbours (``--neighbours K``): ``neighbours.npz`` holds the 2D labels of the K keyframes of the scene
nearest to the sample (offsets -1, +1, -2, +2, ... along ``sample.prev`` / ``sample.next``; near a
scene's start or end the other side makes up the K, and a scene with fewer than K other keyframes gives
fewer views, no file when it has none). Each is made as that keyframe's own ``labels2d.npz`` is, its
cameras' ``cam2ego`` carried into the current ego frame: ``inv(ego2global_key) @ ego2global_nb @
cam2ego_nb``, both ego2global those of the keyframes' LIDAR_TOP.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from h3o.core.io import load_npz
from h3o.data.aux_labels import DEFAULT_LABELS, DENSE_SEMANTIC_LABELS
from h3o.data.classes import IGNORE_INDEX, OCC3D_CLASSES, OCC3D_FREE
from h3o.data.convert import (
    SampleError,
    convert_splits,
    image_size,
    nearest_offsets,
    neighbour_views,
)
from h3o.data.lidar2d import (
    estimate_normals,
    label_intrinsics_for,
    load_label_map,
    load_normal_map,
    project_lidar_labels,
)
from h3o.data.nuscenes.splits import VERSION_SPLITS, split_of_scene
from h3o.data.nuscenes.tables import NuScenesTables, inv_rigid
from h3o.data.prepared import (
    DatasetMeta,
    sample_dir,
    save_labels2d,
    save_neighbours,
    write_meta,
    write_sample_json,
)

log = logging.getLogger("h3o.data.nuscenes.converter")

CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
OCC3D_RANGE_MIN = [-40.0, -40.0, -1.0]
OCC3D_RANGE_MAX = [40.0, 40.0, 5.4]
OCC3D_VOXEL = 0.4
OCC3D_SHAPE = (200, 200, 16)
DEFAULT_LABEL_SIZE = (225, 400)

def _load_points(path: Path, token: str) -> np.ndarray:
    if not path.is_file():
        raise SampleError(f"sample {token}: missing LiDAR file {path}")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0 or raw.size % 5:
        raise SampleError(f"sample {token}: LiDAR file {path} has {raw.size} floats, not a multiple of 5 "
                          "(x, y, z, intensity, ring)")
    return raw.reshape(-1, 5)


def _transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def camera_maps(folder: Path, token: str, cams: list[dict], suffixes: tuple[str, ...], load) -> np.ndarray:
    """One precomputed map per camera, stacked: ``<folder>/<sample_data filename without suffix><suffix>``,
    the first of ``suffixes`` that exists, read by ``load(path, what)``; a missing or bad file is a
    ``SampleError`` naming the sample and the file."""
    maps = []
    for c in cams:
        stem = folder / Path(c["_filename"]).with_suffix("")
        cand = [stem.with_suffix(s) for s in suffixes]
        path = next((p for p in cand if p.is_file()), cand[0])
        try:
            maps.append(load(path, f"sample {token}: "))
        except (FileNotFoundError, ValueError) as e:
            raise SampleError(str(e)) from e
    return np.stack(maps)


@dataclass
class NuScenesConverter:
    """Converts one keyframe; ``__call__(token) -> notes`` for ``run_conversion``."""

    tables: NuScenesTables
    occ3d_gts: Path
    out: Path
    scene_of: dict
    label_size: tuple[int, int] = DEFAULT_LABEL_SIZE
    normals_dir: Path | None = None
    sweeps: int = 0
    seg_dir: Path | None = None
    neighbours: int = 0
    """Write ``neighbours.npz``: the 2D labels of this many nearest keyframes of the scene (0: none)."""

    def occ_path(self, token: str) -> Path:
        return self.occ3d_gts / self.scene_of[token] / token / "labels.npz"

    def check_occ(self, token: str) -> Path:
        path = self.occ_path(token)
        if not path.is_file():
            raise SampleError(f"sample {token}: not in the Occ3D folder (no {path})")
        try:
            occ = load_npz(path, ["semantics", "mask_lidar", "mask_camera"], f"sample {token}: ")
        except (KeyError, ValueError) as e:
            raise SampleError(str(e)) from e
        for k, v in occ.items():
            if v.shape != OCC3D_SHAPE or v.dtype != np.uint8:
                raise SampleError(f"sample {token}: {path} array '{k}' is {v.dtype} {v.shape}, "
                                  f"expected uint8 {OCC3D_SHAPE}")
        return path

    def points(self, token: str, lidar_sd: str, notes: list[str]):
        """Points in the keyframe ego frame, their Occ3D labels and whether they may set semantics."""
        T = self.tables
        sd = T.sample_data[lidar_sd]
        pts = _load_points(T.root / sd["filename"], token)
        l2e, e2g = T.sd_pose(lidar_sd)
        labels = np.full(len(pts), IGNORE_INDEX, np.uint8)
        if lidar_sd in T.lidarseg:
            lpath = T.root / T.lidarseg[lidar_sd]
            if not lpath.is_file():
                raise SampleError(f"sample {token}: missing lidarseg file {lpath}")
            raw = np.fromfile(lpath, dtype=np.uint8)
            if raw.size != len(pts):
                raise SampleError(f"sample {token}: lidarseg {lpath} has {raw.size} labels for "
                                  f"{len(pts)} points")
            labels = T.lidarseg_lut[raw]
            keep = raw != T.lidarseg_ego_index
            pts, labels = pts[keep], labels[keep]
        else:
            notes.append("no lidarseg: 2D semantics are 255 (depth only)")
        xyz = [_transform(l2e, pts[:, :3])]
        lab = [labels]
        g2key = inv_rigid(e2g)
        prev = sd["prev"]
        for _ in range(self.sweeps):
            if not prev:
                notes.append("fewer sweeps than --sweeps before this keyframe")
                break
            s = T.sample_data[prev]
            sp = _load_points(T.root / s["filename"], token)
            sp = sp[np.hypot(sp[:, 0], sp[:, 1]) > 1.0]  # the car's own body
            s_l2e, s_e2g = T.sd_pose(prev)
            xyz.append(_transform(g2key @ s_e2g @ s_l2e, sp[:, :3]))
            lab.append(np.full(len(sp), IGNORE_INDEX, np.uint8))
            prev = s["prev"]
        return np.concatenate(xyz), np.concatenate(lab)

    def camera_pose(self, token: str, ch: str, ref_e2g: np.ndarray) -> dict:
        """Camera ``ch`` of keyframe ``token`` without its image: ``name``, ``cam2img`` (3, 3), ``cam2ego``
        (4, 4) to the ego frame whose ego2global is ``ref_e2g`` (4, 4), ``image_size`` [H, W] as
        sample_data records it, ``sample_data_token``, ``timestamp`` and ``_filename``."""
        T = self.tables
        sd_tok = T.keyframe_sd.get((token, ch))
        if sd_tok is None:
            raise SampleError(f"sample {token}: no keyframe sample_data for {ch}")
        sd = T.sample_data[sd_tok]
        cs = T.calib[sd["calibrated_sensor_token"]]
        K = np.asarray(cs.get("camera_intrinsic") or [], np.float64)
        if K.shape != (3, 3):
            raise SampleError(f"sample {token}: calibrated_sensor {cs['token']} ({ch}) camera_intrinsic "
                              f"has shape {K.shape}, expected (3, 3)")
        c2e, c_e2g = T.sd_pose(sd_tok)
        cam2refego = inv_rigid(ref_e2g) @ c_e2g @ c2e
        size = [sd["height"], sd["width"]] if sd.get("width") and sd.get("height") else None
        return {"name": ch, "image_size": size, "cam2img": K.tolist(), "cam2ego": cam2refego.tolist(),
                "sample_data_token": sd_tok, "timestamp": sd["timestamp"], "_filename": sd["filename"]}

    def camera(self, token: str, ch: str, key_e2g: np.ndarray) -> dict:
        """``camera_pose`` with the image: its absolute path, and its size read from the file (checked
        against sample_data)."""
        c = self.camera_pose(token, ch, key_e2g)
        path = (self.tables.root / c["_filename"]).resolve()
        W, H = image_size(path, f"sample {token}: ")
        if c["image_size"] and c["image_size"] != [H, W]:
            raise SampleError(f"sample {token}: image {path} is {W}x{H}, sample_data says "
                              f"{c['image_size'][1]}x{c['image_size'][0]}")
        name, rest = c.pop("name"), c
        return {"name": name, "image": str(path), **rest, "image_size": [H, W]}

    def normals(self, token, cams, depth, label_K, notes) -> np.ndarray:
        if self.normals_dir is None:
            notes.append("normals estimated from densified LiDAR depth (weaker than foundation-model normals)")
            return estimate_normals(depth, label_K)
        return camera_maps(self.normals_dir, token, cams, (".npy", ".png"), lambda p, what: load_normal_map(p, self.label_size, what))

    def dense_semantics(self, token, cams) -> np.ndarray:
        """(N, h, w) uint8 segmenter maps from ``seg_dir``, laid out like ``normals_dir``: one
        ``<seg_dir>/<sample_data filename without suffix>.png|.npy`` per camera, in Occ3D classes."""
        return camera_maps(self.seg_dir, token, cams, (".png", ".npy"),
                           lambda p, what: load_label_map(p, self.label_size, OCC3D_FREE, what))

    def lidar_pose(self, token: str) -> tuple[str, np.ndarray]:
        """(LIDAR_TOP keyframe sample_data token, its ego2global (4, 4)) of keyframe ``token``."""
        lidar_sd = self.tables.keyframe_sd.get((token, "LIDAR_TOP"))
        if lidar_sd is None:
            raise SampleError(f"sample {token}: no LIDAR_TOP keyframe in sample_data.json")
        return lidar_sd, self.tables.sd_pose(lidar_sd)[1]

    def labels2d(self, token: str, lidar_sd: str, cams: list[dict], notes: list[str]):
        """The 2D labels of keyframe ``token`` in its cameras ``cams`` (their ``cam2ego`` in the ego frame
        of its LiDAR): ``maps`` (every spec's (N, [C,] h, w) map), ``label_K`` (N, 3, 3), the specs and the
        LiDAR points per camera (N,)."""
        xyz, labels = self.points(token, lidar_sd, notes)
        cam2ego = np.stack([np.asarray(c["cam2ego"]) for c in cams])
        sizes = [c["image_size"] or self.image_size_of(token, c) for c in cams]
        label_K = np.stack([label_intrinsics_for(c["cam2img"], hw, self.label_size) for c, hw in zip(cams, sizes)])
        depth, sem, counts = project_lidar_labels(xyz, labels, cam2ego, label_K, self.label_size)
        normals = self.normals(token, cams, depth, label_K, notes)
        maps = {"depth": depth, "semantics": sem, "normals": normals}
        specs = DEFAULT_LABELS
        if self.seg_dir is not None:
            maps["semantics_dense"] = self.dense_semantics(token, cams)
            specs = (*DEFAULT_LABELS, DENSE_SEMANTIC_LABELS)
        return maps, label_K, specs, counts

    def image_size_of(self, token: str, cam: dict) -> list[int]:
        """[H, W] of a camera whose sample_data record gives no size: read from its image."""
        W, H = image_size((self.tables.root / cam["_filename"]).resolve(), f"sample {token}: ")
        return [H, W]

    def scene_neighbours(self, token: str) -> list[tuple[int, str]]:
        """(offset, keyframe token) of the ``neighbours`` keyframes of ``token``'s scene nearest to it,
        along the samples' ``prev`` / ``next`` chain (``nearest_offsets``), in ascending offset."""
        chains = {}
        for side, key in ((-1, "prev"), (1, "next")):
            chain, tok = [], self.tables.samples[token][key]
            while tok and len(chain) < self.neighbours:
                if tok not in self.tables.samples:
                    raise SampleError(f"sample {token}: its {key} chain names {tok}, not in sample.json")
                chain.append(tok)
                tok = self.tables.samples[tok][key]
            chains[side] = chain
        offsets = nearest_offsets(self.neighbours, len(chains[-1]), len(chains[1]))
        return [(o, chains[1 if o > 0 else -1][abs(o) - 1]) for o in offsets]

    def neighbour_views(self, token: str, key_e2g: np.ndarray, notes: list[str]) -> dict | None:
        """The ``save_neighbours`` arrays of keyframe ``token`` (ego2global ``key_e2g`` (4, 4)): each
        neighbouring keyframe's LiDAR (and lidarseg) projected into its own cameras as its own 2D labels are,
        with its cameras' ``cam2ego`` (N, 4, 4) carried into ``token``'s ego frame through both ego poses.
        None when the scene has no other keyframe."""
        picked = self.scene_neighbours(token)
        if len(picked) < self.neighbours:
            notes.append(f"scene with fewer than --neighbours {self.neighbours} other keyframes: fewer neighbour views")
        elif [o for o, _ in picked] != nearest_offsets(self.neighbours, self.neighbours, self.neighbours):
            notes.append("keyframe near a scene's start or end: the other side makes up its neighbours")
        if not picked:
            return None
        poses, intrinsics, maps = [], [], []
        for offset, nb in picked:
            nb_lidar, nb_e2g = self.lidar_pose(nb)
            cams = [self.camera_pose(nb, ch, nb_e2g) for ch in CAMERAS]
            nb_notes: list[str] = []
            try:
                m, label_K, _, _ = self.labels2d(nb, nb_lidar, cams, nb_notes)
            except SampleError as e:
                raise SampleError(f"sample {token}: neighbour keyframe {offset:+d}: {e}") from e
            notes.extend(sorted({f"neighbour keyframe: {n}" for n in nb_notes}))
            nb2key = inv_rigid(key_e2g) @ nb_e2g
            poses.append(np.stack([nb2key @ np.asarray(c["cam2ego"]) for c in cams]))
            intrinsics.append(label_K)
            maps.append(m)
        return neighbour_views([o for o, _ in picked], poses, intrinsics, maps)

    def __call__(self, token: str) -> list[str]:
        T = self.tables
        notes: list[str] = []
        occ_path = self.check_occ(token)
        lidar_sd, key_e2g = self.lidar_pose(token)
        cams = [self.camera(token, ch, key_e2g) for ch in CAMERAS]
        maps, label_K, specs, counts = self.labels2d(token, lidar_sd, cams, notes)
        save_labels2d(sample_dir(self.out, token) / "labels2d.npz", maps, label_K, specs)
        views = self.neighbour_views(token, key_e2g, notes) if self.neighbours else None
        if views is not None:
            save_neighbours(sample_dir(self.out, token) / "neighbours.npz", views, specs)
        for c, n in zip(cams, counts):
            c.pop("_filename")
            c["lidar_points"] = int(n)
        sample = T.samples[token]
        extra = {"scene": self.scene_of[token], "timestamp": sample["timestamp"],
                 "lidar_sample_data_token": lidar_sd, "sweeps": self.sweeps,
                 "lidarseg": lidar_sd in T.lidarseg,
                 "normals": "precomputed" if self.normals_dir else "estimated_from_lidar",
                 "semantics_dense": self.seg_dir is not None}
        if views is not None:
            extra["neighbour_offsets"] = views["offsets"].tolist()
        write_sample_json(self.out, token, cams, occ_path=str(occ_path.resolve()), labels2d_path="labels2d.npz",
                          extra=extra, neighbours_path="neighbours.npz" if views is not None else None)
        return notes


def collect_samples(tables: NuScenesTables) -> tuple[dict[str, list[str]], dict[str, str]]:
    """Prepared split -> sample tokens (scene order, then time order), and token -> scene name."""
    splits: dict[str, list[str]] = {s: [] for s in VERSION_SPLITS[tables.version]}
    scene_of: dict[str, str] = {}
    outside = []
    for scene in sorted(tables.scenes, key=lambda s: s["name"]):
        split = split_of_scene(tables.version, scene["name"])
        if split is None:
            outside.append(scene["name"])
            continue
        for tok in tables.scene_samples(scene):
            splits[split].append(tok)
            scene_of[tok] = scene["name"]
    if outside:
        log.warning("%d scenes are in no official split of %s and are left out: %s",
                    len(outside), tables.version, outside[:10])
    return splits, scene_of


def convert(nusc_root, occ3d_gts, version, out, label_size=DEFAULT_LABEL_SIZE, normals_dir=None,
            sweeps=0, skip_bad=False, workers=1, limit=0, seg_dir=None, neighbours=0):
    """Prepare Occ3D-nuScenes; returns the ``Summary``. Raises ``ConversionError`` on a bad sample
    unless ``skip_bad``. ``neighbours`` K > 0 also writes each keyframe's ``neighbours.npz``: the 2D
    labels of the K keyframes of its scene nearest to it (``NuScenesConverter.neighbour_views``)."""
    if neighbours < 0:
        raise ValueError(f"--neighbours {neighbours}: a count >= 0")
    if version not in VERSION_SPLITS:
        raise ValueError(f"unknown --version {version!r}; expected one of {sorted(VERSION_SPLITS)}")
    occ3d_gts = Path(occ3d_gts)
    if not occ3d_gts.is_dir():
        raise FileNotFoundError(f"--occ3d-gts {occ3d_gts} is not a folder (expected G/scene-*/<token>/labels.npz)")
    if normals_dir is not None and not Path(normals_dir).is_dir():
        raise FileNotFoundError(f"--normals-dir {normals_dir} is not a folder")
    if seg_dir is not None and not Path(seg_dir).is_dir():
        raise FileNotFoundError(f"--seg-dir {seg_dir} is not a folder")
    out = Path(out)
    tables = NuScenesTables(nusc_root, version)
    splits, scene_of = collect_samples(tables)
    if limit:
        kept = set([t for s in splits.values() for t in s][:limit])
        splits = {k: [t for t in v if t in kept] for k, v in splits.items()}
    write_meta(out, DatasetMeta(
        name="occ3d-nuscenes", class_names=list(OCC3D_CLASSES), free_id=OCC3D_FREE,
        range_min=OCC3D_RANGE_MIN, range_max=OCC3D_RANGE_MAX, voxel_size=OCC3D_VOXEL,
        camera_names=list(CAMERAS),
        extra={"version": version, "label_size": list(label_size), "sweeps": sweeps, "neighbours": neighbours,
               "normals": "precomputed" if normals_dir else "estimated_from_lidar",
               "semantics_dense": "seg_dir" if seg_dir else None,
               "nusc_root": str(Path(nusc_root).resolve()), "occ3d_gts": str(occ3d_gts.resolve())},
    ))
    conv = NuScenesConverter(tables, occ3d_gts, out, scene_of, tuple(label_size),
                             Path(normals_dir) if normals_dir else None, sweeps, Path(seg_dir) if seg_dir else None,
                             neighbours)
    return convert_splits(splits, conv, out, skip_bad=skip_bad, workers=workers, desc="nuScenes",
                          estimated_normals=normals_dir is None)
