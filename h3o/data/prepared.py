"""The prepared-dataset format: one on-disk layout written by every converter, read by one reader.

Layout (documented for users in ``docs/FORMAT.md``)::

    ROOT/
      meta.json                  dataset-wide facts (see ``DatasetMeta``)
      splits/<split>.txt         one sample token per line
      samples/<token>/
        sample.json              cameras (image path, cam2img, cam2ego, image size) and label paths
        labels.npz               3D labels, Occ3D layout (may live elsewhere: ``occ_path``; absent when
                                 sample.json's "occ" is null: a sample with 2D labels only)
        labels2d.npz             2D labels of every camera: depth, semantics, normals, label_intrinsics
                                 (and the label of any further head, under its ``LabelSpec.key``)
        <images>                 one image per camera (may live elsewhere: absolute paths)

Paths inside ``sample.json`` are relative to the sample folder unless absolute, so converters of real
datasets can point at the user's own copies instead of duplicating them. A sample folder is complete
once its ``sample.json`` exists: it is written last and atomically, which makes converters resumable.

Reading a split as tensors: ``h3o.data.dataset.PreparedDataset``, which returns ``load_raw_sample``'s
samples through ``h3o.data.contract.to_contract``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from h3o.core.geometry import check_cam2ego, grid_shape
from h3o.core.io import atomic_write_json, atomic_write_text, load_npz, save_npz_atomic
from h3o.data.aux_labels import DEFAULT_LABELS, DEPTH_LABELS, NORMAL_LABELS, SEMANTIC_LABELS, label_keys
from h3o.data.classes import IGNORE_INDEX

FORMAT_VERSION = 1


@dataclass
class DatasetMeta:
    """Dataset-wide facts stored in ``meta.json``."""

    name: str
    class_names: list[str]
    free_id: int
    range_min: list[float]
    range_max: list[float]
    voxel_size: float
    camera_names: list[str]
    ignore_id: int = IGNORE_INDEX
    format_version: int = FORMAT_VERSION
    extra: dict = field(default_factory=dict)

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return grid_shape(self.range_min, self.range_max, self.voxel_size)

    @property
    def num_classes(self) -> int:
        return len(self.class_names)


def write_meta(root: str | Path, meta: DatasetMeta) -> None:
    atomic_write_json(Path(root) / "meta.json", asdict(meta))


def read_meta(root: str | Path) -> DatasetMeta:
    path = Path(root) / "meta.json"
    if not path.is_file():
        raise FileNotFoundError(
            f"{root}: not a prepared dataset (no meta.json); run a converter or "
            f"`python -m h3o.data.synthetic --out {root}` first"
        )
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt JSON ({e})") from e
    if d.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {d.get('format_version')}, expected {FORMAT_VERSION}")
    return DatasetMeta(**d)


def write_split(root: str | Path, split: str, tokens: list[str]) -> None:
    atomic_write_text(Path(root) / "splits" / f"{split}.txt", "".join(t + "\n" for t in tokens))


def read_split(root: str | Path, split: str) -> list[str]:
    path = Path(root) / "splits" / f"{split}.txt"
    if not path.is_file():
        have = sorted(p.stem for p in (Path(root) / "splits").glob("*.txt"))
        raise FileNotFoundError(f"{path}: no split '{split}' (available: {have})")
    return [t for t in path.read_text().split() if t]


def sample_dir(root: str | Path, token: str) -> Path:
    return Path(root) / "samples" / token


def is_sample_complete(root: str | Path, token: str) -> bool:
    return (sample_dir(root, token) / "sample.json").is_file()


def write_labels2d(path: str | Path, depth, semantics, normals, label_intrinsics) -> None:
    """Write the 2D labels of the paper's three heads for N cameras.

    Args:
        depth: (N, h, w) float32 camera-z metres, 0 = no label.
        semantics: (N, h, w) uint8 class ids, 255 = no label.
        normals: (N, 3, h, w) unit normals in the camera frame (facing the camera), 0 = no label;
            stored as float16.
        label_intrinsics: (N, 3, 3) intrinsics at the label resolution.
    """
    save_labels2d(path, {"depth": depth, "semantics": semantics, "normals": normals}, label_intrinsics,
                  (DEPTH_LABELS, SEMANTIC_LABELS, NORMAL_LABELS))


def save_labels2d(path: str | Path, maps: dict, label_intrinsics, labels=DEFAULT_LABELS) -> None:
    """Write ``labels2d.npz``: each spec's map ``maps[spec.key]`` in its ``stored_dtype`` and the
    (N, 3, 3) ``label_intrinsics`` (float32), atomically."""
    keys = label_keys(labels)
    if set(maps) != set(keys):
        raise ValueError(f"{path}: label maps {sorted(maps)} do not match the label specs {keys}")
    arrays = {s.key: s.to_stored(maps[s.key]) for s in labels}
    save_npz_atomic(path, **arrays, label_intrinsics=np.asarray(label_intrinsics, np.float32))


def save_neighbours(path: str | Path, views: dict, labels=DEFAULT_LABELS) -> None:
    """Write ``neighbours.npz``: the 2D labels of K neighbouring poses of a sample (docs/FORMAT.md):
    ``offsets`` (K,) int64 frame offsets (-1 = the previous frame), ``cam2ego`` (K, N, 4, 4) float32 each
    neighbour camera's pose in the *current* sample's ego frame, ``label_intrinsics`` (K, N, 3, 3) float32,
    and each spec's map (K, N, [C,] h, w) in its ``stored_dtype``, atomically."""
    keys = label_keys(labels)
    missing = [k for k in keys + ["offsets", "cam2ego", "label_intrinsics"] if k not in views]
    if missing:
        raise ValueError(f"{path}: neighbour views lack {missing}")
    K = len(views["offsets"])
    for k in keys + ["cam2ego", "label_intrinsics"]:
        if len(views[k]) != K:
            raise ValueError(f"{path}: neighbour '{k}' holds {len(views[k])} views, offsets {K}")
    save_npz_atomic(path, offsets=np.asarray(views["offsets"], np.int64), cam2ego=np.asarray(views["cam2ego"], np.float32),
                    label_intrinsics=np.asarray(views["label_intrinsics"], np.float32),
                    **{spec.key: spec.to_stored(views[spec.key]) for spec in labels})


def load_neighbours(root: str | Path, token: str, count: int, labels=DEFAULT_LABELS) -> dict | None:
    """The ``count`` neighbouring poses of a sample nearest in time (by |offset|, the earlier first at a tie),
    read from its ``neighbours.npz``: ``offsets`` (K,), ``cam2ego`` (K, N, 4, 4), ``label_intrinsics``
    (K, N, 3, 3) and the map of every spec of ``labels`` (K, N, [C,] h, w). None for ``count`` 0.

    Raises FileNotFoundError / ValueError naming the sample when it has no neighbour file, fewer than
    ``count`` neighbours, or a file that does not match its cameras."""
    if count <= 0:
        return None
    sdir, sj = _sample_json(root, token)
    if not sj.get("neighbours"):
        raise FileNotFoundError(f"sample {token}: data.neighbour_views={count} but the sample has no neighbour views "
                                f"(sample.json names no \"neighbours\" file; the synthetic generator writes them with "
                                f"data.synthetic.neighbours, the nuScenes and SemanticKITTI converters with --neighbours K)")
    path = _resolve(sdir, sj["neighbours"])
    keys = label_keys(labels)
    nb = _read_npz(path, keys + ["offsets", "cam2ego", "label_intrinsics"], token)
    offsets = nb["offsets"]
    if len(offsets) < count:
        raise ValueError(f"sample {token}: data.neighbour_views={count} but {path} holds {len(offsets)} neighbour views")
    pick = sorted(range(len(offsets)), key=lambda i: (abs(int(offsets[i])), int(offsets[i])))[:count]
    out = {k: v[pick] for k, v in nb.items()}
    n = len(sj["cameras"])
    if out["cam2ego"].shape != (count, n, 4, 4) or out["label_intrinsics"].shape != (count, n, 3, 3):
        raise ValueError(f"sample {token}: {path}: cam2ego {out['cam2ego'].shape} / label_intrinsics "
                         f"{out['label_intrinsics'].shape} do not hold ({count}, {n}) views")
    for spec in labels:
        for k in range(count):
            spec.check(out[spec.key][k], n, f"sample {token}: {path}: ")
    return out


def write_occ_labels(path: str | Path, semantics, mask_lidar, mask_camera) -> None:
    """Write 3D labels in the Occ3D layout: uint8 (X, Y, Z) arrays indexed [x, y, z]."""
    save_npz_atomic(
        path,
        semantics=np.asarray(semantics, np.uint8),
        mask_lidar=np.asarray(mask_lidar, np.uint8),
        mask_camera=np.asarray(mask_camera, np.uint8),
    )


def write_sample_json(
    root: str | Path,
    token: str,
    cameras: list[dict],
    occ_path: str | None = "labels.npz",
    labels2d_path: str | None = "labels2d.npz",
    extra: dict | None = None,
    neighbours_path: str | None = None,
) -> None:
    """Write ``sample.json`` last, atomically: its existence marks the sample complete.

    Each camera dict: ``name``, ``image`` (path), ``image_size`` [H, W], ``cam2img`` 3x3 at that size,
    ``cam2ego`` 4x4 (camera x right, y down, z forward -> ego frame of the 3D labels).
    ``occ_path=None`` writes a sample without 3D labels (2D labels only). ``neighbours_path``: the
    sample's neighbouring-pose labels (``save_neighbours``), if it has them.
    """
    for c in cameras:
        missing = {"name", "image", "image_size", "cam2img", "cam2ego"} - set(c)
        if missing:
            raise ValueError(f"sample {token}: camera entry lacks {sorted(missing)}")
    d = {"token": token, "cameras": cameras, "occ": occ_path, "labels2d": labels2d_path}
    if neighbours_path:
        d["neighbours"] = neighbours_path
    if extra:
        d["extra"] = extra
    atomic_write_json(sample_dir(root, token) / "sample.json", d)


def _resolve(base: Path, p: str) -> Path:
    q = Path(p)
    return q if q.is_absolute() else base / q


def load_image(path: Path, token: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB; errors name the file and the sample."""
    if not path.is_file():
        raise FileNotFoundError(f"sample {token}: missing image {path}")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except (OSError, ValueError) as e:
        raise ValueError(f"sample {token}: corrupt image {path} ({e})") from e


def _sample_json(root: str | Path, token: str) -> tuple[Path, dict]:
    sdir = sample_dir(root, token)
    jpath = sdir / "sample.json"
    if not jpath.is_file():
        raise FileNotFoundError(f"sample {token}: missing {jpath} (incomplete sample?)")
    try:
        return sdir, json.loads(jpath.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"sample {token}: corrupt {jpath} ({e})") from e


def has_occ_labels(root: str | Path, token: str) -> bool:
    """Whether a sample has 3D labels (``sample.json`` "occ" is a path, not null)."""
    return bool(_sample_json(root, token)[1].get("occ"))


def occ_labels_path(root: str | Path, token: str) -> Path | None:
    """The file of a sample's 3D labels as ``sample.json`` names it (it may lie outside the dataset, e.g.
    in the Occ3D ``gts/`` folder), or None for a sample without them."""
    sdir, sj = _sample_json(root, token)
    return _resolve(sdir, sj["occ"]) if sj.get("occ") else None


def unlabelled_occ(meta: DatasetMeta) -> dict[str, np.ndarray]:
    """The 3D "labels" of a sample without them: every voxel 255 (ignored), both masks empty, so the
    occupancy loss counts none of its voxels."""
    shape = meta.grid_shape
    return {
        "semantics": np.full(shape, IGNORE_INDEX, np.uint8),
        "mask_lidar": np.zeros(shape, np.uint8),
        "mask_camera": np.zeros(shape, np.uint8),
    }


def load_occ_labels(root: str | Path, token: str, meta: DatasetMeta) -> dict[str, np.ndarray]:
    """The 3D labels of one sample: ``semantics``, ``mask_lidar``, ``mask_camera`` uint8 (X, Y, Z).
    Raises ValueError naming the sample if it has none (see ``has_occ_labels``)."""
    sdir, sj = _sample_json(root, token)
    if not sj.get("occ"):
        raise ValueError(f"sample {token}: has no 3D labels (sample.json \"occ\" is null)")
    occ = _read_npz(_resolve(sdir, sj["occ"]), ["semantics", "mask_lidar", "mask_camera"], token)
    shape = meta.grid_shape
    for k, v in occ.items():
        if v.shape != shape:
            raise ValueError(f"sample {token}: 3D label '{k}' has shape {v.shape}, grid is {shape}")
    return occ


def load_labels2d(root: str | Path, token: str, keys: list[str]) -> dict[str, np.ndarray] | None:
    """The 2D label maps ``keys`` of one sample (``labels2d.npz``), without reading its images; None if
    the sample has no 2D labels. Raises ValueError naming the sample and file for a missing key."""
    sdir, sj = _sample_json(root, token)
    if not sj.get("labels2d"):
        return None
    return _read_npz(_resolve(sdir, sj["labels2d"]), list(keys), token)


NPZ_SIGNATURE = b"PK\x03\x04"  # .npz files are zip archives


def _read_npz(path: Path, keys: list[str], token: str) -> dict[str, np.ndarray]:
    """``load_npz`` with errors that name the sample and say what is wrong with the file."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise FileNotFoundError(f"sample {token}: missing file {path}") from None
    if head != NPZ_SIGNATURE:
        # np.load would take such a file for a pickle and report "pickled data", which misleads
        raise ValueError(f"sample {token}: {path} is not an .npz file (corrupt or not written by h3o)")
    try:
        return load_npz(path, keys, f"sample {token}: ")
    except KeyError as e:
        raise ValueError(e.args[0] if e.args else f"sample {token}: {path}: missing arrays") from None
    except ValueError:
        raise
    except Exception as e:  # zlib / CRC errors of a truncated archive
        raise ValueError(f"sample {token}: {path}: corrupt or truncated npz ({type(e).__name__}: {e})") from None


def _check_calibration(cams: list[dict], token: str) -> None:
    """Every camera's cam2ego must be a finite rigid transform and cam2img a finite pinhole matrix."""
    for c in cams:
        name = c.get("name", "?")
        try:
            K = np.asarray(c["cam2img"], np.float64)
            check_cam2ego(torch.as_tensor(np.asarray(c["cam2ego"], np.float64)), "cam2ego")
        except (ValueError, TypeError) as e:
            raise ValueError(f"sample {token}: camera {name}: {e}") from None
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"sample {token}: camera {name}: cam2img is not a finite 3x3 pinhole matrix with positive focal lengths")


def load_raw_sample(root: str | Path, token: str, meta: DatasetMeta, drop_occ: bool = False,
                    labels=DEFAULT_LABELS, neighbours: int = 0, neighbour_labels=None) -> dict:
    """Read one sample as stored, before any resizing or normalisation.

    Returns a dict with ``images`` uint8 (N, H, W, 3) numpy, ``intrinsics`` (N, 3, 3),
    ``cam2ego`` (N, 4, 4), ``occ`` / ``mask_camera`` / ``mask_lidar`` (X, Y, Z), ``has_occ`` bool,
    the 2D labels (the map of every spec of ``labels`` under its key, e.g. ``depth``, ``semantics``,
    ``normals``, and ``label_intrinsics``; none when ``labels`` is empty) and ``token``.
    A sample without 3D labels (sample.json "occ" null), or any sample when ``drop_occ`` (a
    3D-label budget), gets ``unlabelled_occ`` and ``has_occ = False``. With ``neighbours`` > 0 it also
    holds ``neighbours``: the labels of that many neighbouring poses (``load_neighbours``), the maps of
    ``neighbour_labels`` (None = ``labels``).
    """
    sdir, sj = _sample_json(root, token)
    cams = sj["cameras"]
    images = [load_image(_resolve(sdir, c["image"]), token) for c in cams]
    for c, im in zip(cams, images):
        if list(im.shape[:2]) != list(c["image_size"]):
            raise ValueError(
                f"sample {token}: image {c['image']} is {im.shape[1]}x{im.shape[0]}, sample.json "
                f"says {c['image_size'][1]}x{c['image_size'][0]}"
            )
    if len({im.shape for im in images}) != 1:
        raise ValueError(f"sample {token}: cameras have different image sizes {[im.shape for im in images]}")
    _check_calibration(cams, token)
    has_occ = bool(sj.get("occ")) and not drop_occ
    occ = load_occ_labels(root, token, meta) if has_occ else unlabelled_occ(meta)
    out = {
        "token": token,
        "images": np.stack(images),
        "intrinsics": np.asarray([c["cam2img"] for c in cams], np.float32),
        "cam2ego": np.asarray([c["cam2ego"] for c in cams], np.float32),
        "occ": occ["semantics"],
        "mask_lidar": occ["mask_lidar"],
        "mask_camera": occ["mask_camera"],
        "has_occ": has_occ,
    }
    if sj.get("labels2d") and labels:
        keys = label_keys(labels)
        l2path = _resolve(sdir, sj["labels2d"])
        l2 = _read_npz(l2path, keys + ["label_intrinsics"], token)
        n = len(cams)
        for spec in labels:
            spec.check(l2[spec.key], n, f"sample {token}: {l2path}: ")
        if l2["label_intrinsics"].shape != (n, 3, 3):
            raise ValueError(f"sample {token}: {l2path}: label_intrinsics has shape {l2['label_intrinsics'].shape}, expected ({n}, 3, 3)")
        sizes = {k: l2[k].shape[-2:] for k in keys}
        if len(set(sizes.values())) != 1:
            raise ValueError(f"sample {token}: {l2path}: 2D label maps of different sizes {sizes}")
        out.update(l2)
    if neighbours:
        out["neighbours"] = load_neighbours(root, token, neighbours, labels if neighbour_labels is None else neighbour_labels)
    return out

