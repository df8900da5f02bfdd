"""SemanticKITTI SSC reader and converter -> the prepared format.

    python -m h3o.data.semantickitti --root R --out PREPARED [--label-size 192 640]
        [--normals-dir D] [--neighbours K] [--neighbour-step S] [--skip-bad] [--workers K] [--limit N]

``R`` is the folder holding ``sequences/XX/{image_2/, calib.txt, poses.txt, voxels/, velodyne/,
labels/}`` (KITTI odometry colour images + calibration merged with SemanticKITTI's voxels and
labels). One sample per voxelised frame (``voxels/NNNNNN.label``); token ``XX_NNNNNN``.

The "ego" frame of h3o is the velodyne frame of frame NNNNNN, the frame of the voxel grid:
256 x 256 x 32 voxels of 0.2 m over [0, -25.6, -2] .. [51.2, 25.6, 4.4] m, indexed [x, y, z].
The camera is the left colour camera (image_2): ``cam2img = P2[:, :3]``, ``cam2ego = inv(T2 @ Tr)``
with ``Tr`` velodyne -> rectified camera 0 and ``T2 = [I | inv(K2) P2[:, 3]]`` rectified camera 0 ->
camera 2.

Neighbours (``--neighbours K``): ``neighbours.npz`` holds the 2D labels of the K scans nearest to the
frame, ``--neighbour-step`` S frames apart (offsets -S, +S, -2S, ... in frames; near a sequence's start
or end the other side makes up the K). Each is that frame's velodyne scan and point labels projected into
its own image_2 camera, whose pose in the current velodyne frame is ``inv(P_i @ Tr) @ P_j @ Tr @ cam2ego``
with ``P`` the camera-0 poses of ``poses.txt``.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from h3o.data.aux_labels import DEPTH_LABELS, NORMAL_LABELS, SEMANTIC_LABELS
from h3o.data.classes import IGNORE_INDEX, SEMANTICKITTI_CLASSES, SEMANTICKITTI_FREE
from h3o.data.convert import (
    SampleError,
    add_conversion_args,
    convert_splits,
    image_size,
    nearest_offsets,
    neighbour_views,
    run_cli,
)
from h3o.data.lidar2d import estimate_normals, label_intrinsics_for, load_normal_map, project_lidar_labels
from h3o.data.prepared import (
    DatasetMeta,
    sample_dir,
    save_neighbours,
    write_labels2d,
    write_meta,
    write_occ_labels,
    write_sample_json,
)

log = logging.getLogger("h3o.data.semantickitti")

GRID_SHAPE = (256, 256, 32)
RANGE_MIN = [0.0, -25.6, -2.0]
RANGE_MAX = [51.2, 25.6, 4.4]
VOXEL = 0.2
SPLITS = {"train": ["00", "01", "02", "03", "04", "05", "06", "07", "09", "10"], "val": ["08"]}
DEFAULT_LABEL_SIZE = (192, 640)

LEARNING_MAP: dict[int, int] = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8, 40: 9, 44: 10,
    48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17, 80: 18, 81: 19, 99: 0,
    252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}
"""semantic-kitti.yaml ``learning_map``: raw label id -> 20 SSC classes (0 = empty / unlabelled)."""


def learning_lut() -> np.ndarray:
    """(65536,) uint8 lookup of ``LEARNING_MAP`` as is; ids not in the map give 255."""
    lut = np.full(1 << 16, IGNORE_INDEX, np.uint8)
    for k, v in LEARNING_MAP.items():
        lut[k] = v
    return lut


def completion_lut() -> np.ndarray:
    """(65536,) uint8 raw id -> SSC target of semantic-kitti-api's ``evaluate_completion.py``.

    For voxels, class 0 means "empty", not "unlabelled": only raw id 0 stays 0, and every other id that
    ``learning_map`` sends to 0 (1 outlier, 52 other-structure, 99 other-object) becomes 255 = ignored,
    like ids outside the map. (The official script: ``remap_lut[remap_lut == 0] = 255; remap_lut[0] = 0``.)
    """
    lut = learning_lut()
    lut[lut == 0] = IGNORE_INDEX
    lut[0] = 0
    return lut


_LUT = completion_lut()


def read_packed(path: Path, what: str = "") -> np.ndarray:
    """A bit-packed voxel file (.bin occupancy / .invalid), most significant bit first -> (256, 256, 32) uint8."""
    n = int(np.prod(GRID_SHAPE))
    if not path.is_file():
        raise SampleError(f"{what}missing file {path}")
    raw = np.fromfile(path, dtype=np.uint8)
    if raw.size != n // 8:
        raise SampleError(f"{what}{path} has {raw.size} bytes, expected {n // 8} (bit-packed {GRID_SHAPE})")
    return np.unpackbits(raw).reshape(GRID_SHAPE)


def read_voxel_label(path: Path, what: str = "") -> np.ndarray:
    """A voxel ``.label`` (uint16 raw ids) -> (256, 256, 32) SSC targets (``completion_lut``: 0 empty only
    for raw 0, 255 for the other ids the learning map sends to 0). ``.invalid`` is applied by the caller."""
    n = int(np.prod(GRID_SHAPE))
    if not path.is_file():
        raise SampleError(f"{what}missing file {path}")
    raw = np.fromfile(path, dtype=np.uint16)
    if raw.size != n:
        raise SampleError(f"{what}{path} has {raw.size} uint16 labels, expected {n}")
    return _LUT[raw].reshape(GRID_SHAPE)


def read_scan(path: Path, what: str = "") -> np.ndarray:
    """velodyne ``.bin``: float32 (x, y, z, remission) -> (P, 4)."""
    if not path.is_file():
        raise SampleError(f"{what}missing file {path}")
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size == 0 or raw.size % 4:
        raise SampleError(f"{what}{path} has {raw.size} floats, not a multiple of 4 (x, y, z, remission)")
    return raw.reshape(-1, 4)


def read_point_labels(path: Path, n_points: int, what: str = "") -> np.ndarray:
    """Point ``.label`` (uint32: semantic id in the lower 16 bits) -> (P,) SSC classes; unlabelled -> 255."""
    if not path.is_file():
        raise SampleError(f"{what}missing file {path}")
    raw = np.fromfile(path, dtype=np.uint32)
    if raw.size != n_points:
        raise SampleError(f"{what}{path} has {raw.size} labels for {n_points} points")
    cls = _LUT[raw & 0xFFFF]
    # a LiDAR return is never "empty": unlabelled (raw 0) has no 2D class either
    cls[cls == 0] = IGNORE_INDEX
    return cls


def read_calib(path: Path) -> dict[str, np.ndarray]:
    """``calib.txt`` -> {"P0".."P3": (3, 4), "Tr": (4, 4)}."""
    if not path.is_file():
        raise FileNotFoundError(f"missing calibration {path}")
    out = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, vals = line.split(":", 1)
        try:
            v = np.array([float(x) for x in vals.split()])
        except ValueError as e:
            raise ValueError(f"{path}: bad line {line!r}") from e
        if v.size != 12:
            raise ValueError(f"{path}: {key} has {v.size} values, expected 12")
        out[key.strip()] = v.reshape(3, 4)
    for k in ("P2", "Tr"):
        if k not in out:
            raise ValueError(f"{path}: no {k} line")
    Tr = np.eye(4)
    Tr[:3] = out["Tr"]
    out["Tr"] = Tr
    return out


def read_poses(path: Path) -> np.ndarray:
    """``poses.txt`` -> (F, 4, 4) camera-0 poses (frame -> first frame)."""
    if not path.is_file():
        raise FileNotFoundError(f"missing poses {path}")
    v = np.loadtxt(path, ndmin=2)
    if v.shape[1] != 12:
        raise ValueError(f"{path}: {v.shape[1]} values per line, expected 12")
    T = np.tile(np.eye(4), (len(v), 1, 1))
    T[:, :3] = v.reshape(-1, 3, 4)
    return T


def camera_from_calib(calib: dict) -> tuple[np.ndarray, np.ndarray]:
    """(cam2img (3, 3), cam2ego (4, 4)) of the left colour camera, ego = velodyne frame."""
    P2 = calib["P2"]
    K = P2[:, :3]
    T2 = np.eye(4)
    T2[:3, 3] = np.linalg.solve(K, P2[:, 3])
    velo2cam = T2 @ calib["Tr"]
    cam2ego = np.linalg.inv(velo2cam)
    return K, cam2ego


@dataclass
class KittiConverter:
    """Converts one frame; ``__call__(token) -> notes`` for ``run_conversion``."""

    root: Path
    out: Path
    label_size: tuple[int, int] = DEFAULT_LABEL_SIZE
    normals_dir: Path | None = None
    neighbours: int = 0
    """Write ``neighbours.npz``: the 2D labels of this many nearest scans of the sequence (0: none)."""
    neighbour_step: int = 1
    """Frames between two neighbour scans (offsets -step, +step, -2 step, ...)."""

    def scan_labels2d(self, seq: str, frame: str, K: np.ndarray, cam2ego: np.ndarray, image_hw, notes: list[str]):
        """The 2D labels of frame ``frame``'s scan (and point labels) in its own image_2 camera (``K`` (3, 3),
        ``cam2ego`` (4, 4) to its velodyne frame, images ``image_hw`` (H, W)): ``maps`` {depth (1, h, w),
        semantics (1, h, w), normals (1, 3, h, w)}, the label intrinsics (1, 3, 3) and the points per camera (1,)."""
        sdir = self.root / "sequences" / seq
        what = f"sample {seq}_{frame}: "
        scan = read_scan(sdir / "velodyne" / f"{frame}.bin", what)
        lpath = sdir / "labels" / f"{frame}.label"
        if lpath.is_file():
            labels = read_point_labels(lpath, len(scan), what)
        else:
            labels = np.full(len(scan), IGNORE_INDEX, np.uint8)
            notes.append("no point labels: 2D semantics are 255 (depth only)")
        LK = label_intrinsics_for(K[None], image_hw, self.label_size)
        depth, sem, counts = project_lidar_labels(scan[:, :3], labels, cam2ego[None], LK, self.label_size)
        if self.normals_dir is None:
            notes.append("normals estimated from densified LiDAR depth (weaker than foundation-model normals)")
            normals = estimate_normals(depth, LK)
        else:
            stem = self.normals_dir / "sequences" / seq / "image_2" / frame
            cand = [stem.with_suffix(".npy"), stem.with_suffix(".png")]
            path = next((p for p in cand if p.is_file()), cand[0])
            try:
                normals = load_normal_map(path, self.label_size, what)[None]
            except (FileNotFoundError, ValueError) as e:
                raise SampleError(str(e)) from e
        return {"depth": depth, "semantics": sem, "normals": normals}, LK, counts

    def neighbour_views(self, seq: str, frame: str, calib: dict, K: np.ndarray, cam2ego: np.ndarray, image_hw,
                        notes: list[str]) -> dict | None:
        """The ``save_neighbours`` arrays of frame ``frame``: the scans ``neighbour_step`` frames apart nearest
        to it (``nearest_offsets``, offsets in frames), each projected into its own camera as the frame's own
        labels are, that camera's pose carried into this frame's velodyne frame through ``poses.txt``:
        ``inv(P_i @ Tr) @ P_j @ Tr @ cam2ego``. None when the sequence has no other frame."""
        what = f"sample {seq}_{frame}: "
        try:
            poses = read_poses(self.root / "sequences" / seq / "poses.txt")
        except (FileNotFoundError, ValueError) as e:
            raise SampleError(f"{what}--neighbours needs the poses: {e}") from e
        i, S = int(frame), self.neighbour_step
        if i >= len(poses):
            raise SampleError(f"{what}poses.txt has {len(poses)} poses, none for frame {i}")
        steps = nearest_offsets(self.neighbours, i // S, (len(poses) - 1 - i) // S)
        if len(steps) < self.neighbours:
            notes.append(f"sequence with fewer than --neighbours {self.neighbours} other scans: fewer neighbour views")
        elif steps != nearest_offsets(self.neighbours, self.neighbours, self.neighbours):
            notes.append("frame near a sequence's start or end: the other side makes up its neighbours")
        if not steps:
            return None
        Tr = calib["Tr"]
        key_inv = np.linalg.inv(poses[i] @ Tr)
        cams, intrinsics, maps = [], [], []
        for o in steps:
            j = i + o * S
            nb_notes: list[str] = []
            try:
                m, LK, _ = self.scan_labels2d(seq, f"{j:0{len(frame)}d}", K, cam2ego, image_hw, nb_notes)
            except SampleError as e:
                raise SampleError(f"{what}neighbour scan {o * S:+d}: {e}") from e
            notes.extend(sorted({f"neighbour scan: {n}" for n in nb_notes}))
            cams.append((key_inv @ poses[j] @ Tr @ cam2ego)[None])
            intrinsics.append(LK)
            maps.append(m)
        return neighbour_views([o * S for o in steps], cams, intrinsics, maps)

    def __call__(self, token: str) -> list[str]:
        seq, frame = token.split("_")
        sdir = self.root / "sequences" / seq
        what = f"sample {token}: "
        notes: list[str] = []
        try:
            calib = read_calib(sdir / "calib.txt")
        except (FileNotFoundError, ValueError) as e:
            raise SampleError(what + str(e)) from e
        K, cam2ego = camera_from_calib(calib)
        occ = read_voxel_label(sdir / "voxels" / f"{frame}.label", what)
        invalid = read_packed(sdir / "voxels" / f"{frame}.invalid", what)
        occ = occ.copy()
        occ[invalid == 1] = IGNORE_INDEX
        valid = (invalid == 0).astype(np.uint8)
        img = (sdir / "image_2" / f"{frame}.png").resolve()
        W, H = image_size(img, what)
        maps, LK, counts = self.scan_labels2d(seq, frame, K, cam2ego, (H, W), notes)
        views = self.neighbour_views(seq, frame, calib, K, cam2ego, (H, W), notes) if self.neighbours else None
        d = sample_dir(self.out, token)
        # SSC protocol (evaluate_completion.py's get_eval_mask): voxels whose target is 255 or that are
        # invalid are ignored; both masks = "not invalid" (no camera-visibility mask in SemanticKITTI)
        write_occ_labels(d / "labels.npz", occ, valid, valid)
        write_labels2d(d / "labels2d.npz", maps["depth"], maps["semantics"], maps["normals"], LK)
        if views is not None:
            save_neighbours(d / "neighbours.npz", views, (DEPTH_LABELS, SEMANTIC_LABELS, NORMAL_LABELS))
        cams = [{"name": "image_2", "image": str(img), "image_size": [H, W], "cam2img": K.tolist(),
                 "cam2ego": cam2ego.tolist(), "lidar_points": int(counts[0])}]
        extra = {"sequence": seq, "frame": frame}
        poses_path = sdir / "poses.txt"
        if poses_path.is_file():
            poses = read_poses(poses_path)
            i = int(frame)
            if i < len(poses):
                Tr = calib["Tr"]
                extra["velo2world"] = (np.linalg.inv(Tr) @ poses[i] @ Tr).tolist()
        if views is not None:
            extra["neighbour_offsets"] = views["offsets"].tolist()
        write_sample_json(self.out, token, cams, occ_path="labels.npz", labels2d_path="labels2d.npz", extra=extra,
                          neighbours_path="neighbours.npz" if views is not None else None)
        return notes


def list_frames(root: Path, seq: str) -> list[str]:
    vdir = root / "sequences" / seq / "voxels"
    return sorted(p.stem for p in vdir.glob("*.label"))


def convert(root, out, label_size=DEFAULT_LABEL_SIZE, normals_dir=None, skip_bad=False, workers=1, limit=0,
            neighbours=0, neighbour_step=1):
    """Prepare SemanticKITTI SSC; returns the ``Summary``. ``neighbours`` K > 0 also writes each frame's
    ``neighbours.npz``: the 2D labels of the K scans nearest to it, ``neighbour_step`` frames apart
    (``KittiConverter.neighbour_views``)."""
    if neighbours < 0 or neighbour_step < 1:
        raise ValueError(f"--neighbours {neighbours} --neighbour-step {neighbour_step}: a count >= 0 and a step >= 1")
    root, out = Path(root), Path(out)
    if not (root / "sequences").is_dir():
        raise FileNotFoundError(f"--root {root}: no sequences/ folder")
    splits: dict[str, list[str]] = {}
    for split, seqs in SPLITS.items():
        toks = []
        for seq in seqs:
            if (root / "sequences" / seq).is_dir():
                toks += [f"{seq}_{f}" for f in list_frames(root, seq)]
            else:
                log.warning("sequence %s (%s) not found under %s", seq, split, root / "sequences")
        splits[split] = toks
    if limit:
        kept = set([t for s in splits.values() for t in s][:limit])
        splits = {k: [t for t in v if t in kept] for k, v in splits.items()}
    write_meta(out, DatasetMeta(
        name="semantickitti", class_names=list(SEMANTICKITTI_CLASSES), free_id=SEMANTICKITTI_FREE,
        range_min=RANGE_MIN, range_max=RANGE_MAX, voxel_size=VOXEL, camera_names=["image_2"],
        extra={"label_size": list(label_size), "normals": "precomputed" if normals_dir else "estimated_from_lidar",
               "neighbours": neighbours, "neighbour_step": neighbour_step,
               "root": str(root.resolve()), "masks": "mask_camera = mask_lidar = not invalid"},
    ))
    conv = KittiConverter(root, out, tuple(label_size), Path(normals_dir) if normals_dir else None, neighbours, neighbour_step)
    return convert_splits(splits, conv, out, skip_bad=skip_bad, workers=workers, desc="SemanticKITTI",
                          estimated_normals=normals_dir is None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m h3o.data.semantickitti", description=__doc__.split("\n")[0])
    p.add_argument("--root", required=True, help="folder with sequences/XX/...")
    p.add_argument("--out", required=True)
    p.add_argument("--neighbours", type=int, default=0, help="also write neighbours.npz: the 2D labels of the K nearest "
                   "scans of the sequence, their camera in the current velodyne frame (needs poses.txt)")
    p.add_argument("--neighbour-step", type=int, default=1, help="frames between neighbour scans")
    add_conversion_args(p, DEFAULT_LABEL_SIZE, "D/sequences/XX/image_2/NNNNNN.npy|png")
    a = p.parse_args(argv)
    return run_cli(lambda: convert(a.root, a.out, tuple(a.label_size), a.normals_dir, a.skip_bad, a.workers, a.limit,
                                   a.neighbours, a.neighbour_step), a.verbose)


if __name__ == "__main__":
    raise SystemExit(main())
