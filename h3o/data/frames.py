"""A folder of the user's own camera frames: a calibration file and one image per camera per frame, read
into the sample contract for ``python -m h3o.predict --frames DIR``.

Layout (documented for users in ``docs/FORMAT.md``, "Your own frames")::

    DIR/
      calibration.json           or calibration.yaml / .yml: the cameras (see ``read_calibration``)
      <frame>/<camera>.jpg       one image per camera of the calibration (.jpg, .jpeg or .png)

Every sub-folder of DIR is a frame (folders whose name starts with '.' are skipped); other files in DIR
are ignored. The reader checks the whole folder (calibration, every image's presence and size) before any
image is decoded for the model, and every error names the file, the camera or the frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml
from PIL import Image

from h3o.core.geometry import check_cam2ego
from h3o.data.contract import to_contract
from h3o.data.prepared import DatasetMeta, read_split, sample_dir, unlabelled_occ

CALIBRATION_NAMES = ("calibration.json", "calibration.yaml", "calibration.yml")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
CAMERA_KEYS = ("name", "image_size", "intrinsics", "cam2ego")
QUATERNION_TOL = 1e-3
"""How far from 1 a calibration's rotation quaternion may be in norm (the rigidity tolerance of ``check_cam2ego``)."""


class FramesError(ValueError):
    """A frames folder or its calibration is not usable; the message names the file, camera or frame."""


@dataclass
class Camera:
    """One camera of a calibration file."""

    name: str
    """The camera's name: its images are ``<frame>/<name>.<jpg|jpeg|png>``."""
    image_size: tuple[int, int]
    """(H, W) of its images in pixels."""
    intrinsics: np.ndarray
    """(3, 3) float64 pinhole matrix in pixels of those images (OpenCV: integer coordinates are pixel centres)."""
    cam2ego: np.ndarray
    """(4, 4) float64, ``p_ego = cam2ego @ p_cam``; camera x right, y down, z forward; ego x forward, y left, z up."""


def _numbers(value, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape``; ValueError saying what came otherwise."""
    try:
        a = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be numbers of shape {list(shape)}, got {value!r}") from None
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {list(shape)}, got {list(a.shape)}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} holds a non-finite value: {a.tolist()}")
    return a


def quaternion_matrix(q) -> np.ndarray:
    """(3, 3) float64 rotation of a unit Hamilton quaternion ``q`` = [w, x, y, z] (nuScenes' order).

    Raises ValueError for a quaternion that is not 4 finite numbers of norm 1 (to ``QUATERNION_TOL``).
    """
    q = _numbers(q, (4,), "rotation [w, x, y, z]")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_TOL:
        raise ValueError(f"rotation [w, x, y, z] = {q.tolist()} is not a unit quaternion (norm {norm:.6g}): no rotation")
    w, x, y, z = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def parse_intrinsics(value) -> np.ndarray:
    """(3, 3) float64 pinhole matrix of a calibration's ``intrinsics``: ``{fx, fy, cx, cy}`` or a 3x3 matrix
    ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``. Raises ValueError for missing or non-finite values, focal
    lengths <= 0 or a last row other than [0, 0, 1]."""
    if isinstance(value, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in value]
        if missing:
            raise ValueError(f"intrinsics lacks {missing} (give fx, fy, cx, cy or a 3x3 matrix)")
        extra = sorted(set(value) - {"fx", "fy", "cx", "cy"})
        if extra:
            raise ValueError(f"intrinsics has unknown keys {extra} (give fx, fy, cx, cy or a 3x3 matrix)")
        fx, fy, cx, cy = (float(_numbers(value[k], (), f"intrinsics.{k}")) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        K = _numbers(value, (3, 3), "intrinsics")
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or abs(K[1, 0]) > 0:
            raise ValueError(f"intrinsics must be a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"intrinsics: focal lengths must be > 0, got fx {K[0, 0]}, fy {K[1, 1]}")
    return K


def parse_cam2ego(value) -> np.ndarray:
    """(4, 4) float64 camera-to-ego transform of a calibration's ``cam2ego``: a 4x4 matrix (row-major,
    column vectors) or ``{rotation: [w, x, y, z], translation: [x, y, z]}``. Raises ValueError for a
    non-finite value or a rotation that is not one (singular, scaled or mirrored: ``check_cam2ego``)."""
    if isinstance(value, dict):
        missing = [k for k in ("rotation", "translation") if k not in value]
        extra = sorted(set(value) - {"rotation", "translation"})
        if missing or extra:
            raise ValueError(f"cam2ego takes 'rotation' [w, x, y, z] and 'translation' [x, y, z] (or a 4x4 matrix); "
                             f"{f'missing {missing}' if missing else f'unknown keys {extra}'}")
        T = np.eye(4)
        T[:3, :3] = quaternion_matrix(value["rotation"])
        T[:3, 3] = _numbers(value["translation"], (3,), "cam2ego.translation")
    else:
        T = _numbers(value, (4, 4), "cam2ego")
        if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ValueError(f"cam2ego: the last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    check_cam2ego(torch.from_numpy(T), "cam2ego")
    return T


def parse_camera(entry, index: int) -> Camera:
    """One camera entry of a calibration file (a dict of ``CAMERA_KEYS``). ValueError names the camera."""
    if not isinstance(entry, dict):
        raise ValueError(f"camera {index}: expected a mapping with keys {list(CAMERA_KEYS)}, got {type(entry).__name__}")
    name = entry.get("name")
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name.startswith("."):
        raise ValueError(f"camera {index}: 'name' must be a file name stem such as CAM_FRONT, got {name!r}")
    who = f"camera {name}"
    missing = [k for k in CAMERA_KEYS if k not in entry]
    if missing:
        raise ValueError(f"{who}: missing key {', '.join(repr(k) for k in missing)} (a camera has {', '.join(CAMERA_KEYS)})")
    extra = sorted(set(entry) - set(CAMERA_KEYS))
    if extra:
        raise ValueError(f"{who}: unknown key {', '.join(repr(k) for k in extra)} (a camera has {', '.join(CAMERA_KEYS)})")
    size = entry["image_size"]
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise ValueError(f"{who}: image_size must be [H, W], two positive whole numbers of pixels, got {size!r}")
    try:
        K = parse_intrinsics(entry["intrinsics"])
        T = parse_cam2ego(entry["cam2ego"])
    except ValueError as e:
        raise ValueError(f"{who}: {e}") from None
    return Camera(name, (int(size[0]), int(size[1])), K, T)


def calibration_path(folder: str | Path) -> Path:
    """The calibration file of a frames folder (one of ``CALIBRATION_NAMES``); FileNotFoundError when there is
    none, FramesError when there are several."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"--frames {folder}: no such folder")
    found = [folder / n for n in CALIBRATION_NAMES if (folder / n).is_file()]
    if not found:
        raise FileNotFoundError(f"--frames {folder}: no calibration file ({' or '.join(CALIBRATION_NAMES)}); see docs/FORMAT.md")
    if len(found) > 1:
        raise FramesError(f"--frames {folder}: several calibration files ({', '.join(p.name for p in found)}); keep one")
    return found[0]


def read_calibration(path: str | Path) -> list[Camera]:
    """The cameras of a calibration file (JSON, or YAML by its suffix), in the file's order.

    The file holds ``{"cameras": [{name, image_size [H, W], intrinsics, cam2ego}, ...]}`` (docs/FORMAT.md).
    Raises FramesError naming the file and the camera for a malformed file: not JSON / YAML, a missing or
    unknown key, a non-finite value, a non-positive focal length, a rotation that is not one, a repeated name.
    """
    path = Path(path)
    try:
        text = path.read_text()
        if path.suffix == ".json":
            doc = json.loads(text)
        else:
            doc = yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise FramesError(f"{path}: unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    except yaml.YAMLError as e:
        raise FramesError(f"{path}: not valid YAML ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    if not isinstance(doc, dict) or "cameras" not in doc:
        raise FramesError(f"{path}: missing key 'cameras' (a list of cameras, each with {', '.join(CAMERA_KEYS)})")
    extra = sorted(set(doc) - {"cameras"})
    if extra:
        raise FramesError(f"{path}: unknown key {', '.join(repr(k) for k in extra)} (the file holds 'cameras')")
    entries = doc["cameras"]
    if not isinstance(entries, list) or not entries:
        raise FramesError(f"{path}: 'cameras' must be a non-empty list, got {entries!r}")
    try:
        cams = [parse_camera(e, i) for i, e in enumerate(entries)]
    except ValueError as e:
        raise FramesError(f"{path}: {e}") from None
    names = [c.name for c in cams]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise FramesError(f"{path}: camera {', '.join(repeated)} is listed more than once")
    return cams


def image_of(frame_dir: Path, camera: str) -> Path:
    """The image of ``camera`` in a frame folder (``<camera>.jpg``, ``.jpeg`` or ``.png``, any case).
    FileNotFoundError naming the frame and camera when there is none, FramesError when there are several."""
    found = sorted(p for p in frame_dir.iterdir() if p.is_file() and p.stem == camera and p.suffix.lower() in IMAGE_SUFFIXES)
    if not found:
        raise FileNotFoundError(f"frame {frame_dir.name}: no image of camera {camera} ({frame_dir}/{camera}.jpg, .jpeg or .png)")
    if len(found) > 1:
        raise FramesError(f"frame {frame_dir.name}: camera {camera} has several images ({', '.join(p.name for p in found)}); keep one")
    return found[0]


def stored_size(path: Path) -> tuple[int, int]:
    """(H, W) of an image file from its header (no decoding); FramesError naming the file if it is not an image."""
    try:
        with Image.open(path) as im:
            return im.height, im.width
    except (OSError, ValueError) as e:
        raise FramesError(f"{path}: not a readable image ({e})") from None


def decode(path: Path, frame: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file as stored (no EXIF rotation); FramesError naming the frame and file."""
    try:
        with Image.open(path) as im:
            return np.array(im.convert("RGB"))  # writable: the resize reads it through torch.from_numpy
    except (OSError, ValueError) as e:
        raise FramesError(f"frame {frame}: corrupt image {path} ({e})") from None


@dataclass
class FrameFolder:
    """A checked frames folder: its cameras and, per frame, the image path of each camera."""

    root: Path
    calibration: Path
    cameras: list[Camera]
    frames: list[str]
    """Frame names (the sub-folder names), sorted."""
    images: dict[str, list[Path]]
    """Per frame, one image per camera in the order of ``cameras``."""


def scan_frames(folder: str | Path) -> FrameFolder:
    """Read the calibration of a frames folder and check every frame: each camera's image is there and has
    the calibration's size. Nothing is decoded. Raises FileNotFoundError / FramesError naming the file,
    camera or frame: no calibration, a malformed one, no frame folder, a missing image, a wrong size."""
    root = Path(folder)
    cal = calibration_path(root)
    cams = read_calibration(cal)
    frames = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not frames:
        raise FramesError(f"--frames {root}: no frame folders (expected {root}/<frame>/<camera>.jpg for the cameras "
                          f"{', '.join(c.name for c in cams)} of {cal.name})")
    images = {}
    for f in frames:
        paths = [image_of(root / f, c.name) for c in cams]
        for c, p in zip(cams, paths):
            h, w = stored_size(p)
            if (h, w) != c.image_size:
                raise FramesError(f"frame {f}: camera {c.name}: {p} is {w}x{h} pixels (W x H) but {cal.name} gives "
                                  f"image_size [H, W] = {list(c.image_size)}")
        images[f] = paths
    return FrameFolder(root, cal, cams, frames, images)


def check_camera_count(cams: list[Camera], trained: list[str], where: str) -> None:
    """A model takes the number of cameras it was trained with: FramesError naming both lists otherwise.
    ``trained``: the camera names of that dataset; ``where``: the file they come from."""
    if len(cams) != len(trained):
        raise FramesError(f"the calibration has {len(cams)} camera(s) ({', '.join(c.name for c in cams)}) but the model "
                          f"was trained with {len(trained)} ({', '.join(trained)}; {where})")


def dataset_image_size(root: str | Path, split: str) -> tuple[int, int]:
    """(H, W) of the images of a prepared dataset: the first camera of the first sample of ``split``, as its
    ``sample.json`` gives it (every camera of a sample has one size)."""
    token = read_split(root, split)[0]
    path = sample_dir(root, token) / "sample.json"
    try:
        h, w = json.loads(path.read_text())["cameras"][0]["image_size"]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as e:
        raise ValueError(f"{path}: no image_size of its first camera ({type(e).__name__}: {e})") from None
    return int(h), int(w)


def input_size(transform_size, stored: tuple[int, int]) -> tuple[int, int]:
    """(H, W) the model takes: ``data.transform.image_size`` where set, else ``stored``, the image size of
    the dataset it was trained on (a transform of [0, 0] kept that size)."""
    h, w = (int(v) for v in transform_size)
    return (h, w) if h > 0 and w > 0 else (int(stored[0]), int(stored[1]))


class FramesDataset(torch.utils.data.Dataset):
    """The frames of a ``FrameFolder`` in the sample contract, for ``h3o.eval.loading.predict_split``.

    Each camera is resized (and cropped) by ``transform`` on its own, so the cameras of a rig may differ in
    image size; the intrinsics follow. ``meta``: the trained model's dataset facts, whose grid gives the
    3D keys of the contract (``occ`` all 255, empty masks, ``has_occ`` False: there is no ground truth).

    Args:
        folder: from ``scan_frames``.
        transform: ``(raw, index) -> raw`` of ``h3o.data.transforms.Transform`` (evaluation mode), whose
            ``image_size`` is the model's input size.
    """

    def __init__(self, folder: FrameFolder, transform, meta: DatasetMeta):
        self.folder = folder
        self.transform = transform
        self.meta = meta
        self.tokens = list(folder.frames)

    def __len__(self) -> int:
        return len(self.tokens)

    def raw(self, index: int) -> dict:
        """One frame as given: ``images`` a list of N (H_i, W_i, 3) uint8, ``intrinsics`` (N, 3, 3) and
        ``cam2ego`` (N, 4, 4) float32, ``token`` the frame name."""
        f = self.tokens[index]
        images = [decode(p, f) for p in self.folder.images[f]]
        cams = self.folder.cameras
        return {"token": f, "images": images, "intrinsics": np.stack([c.intrinsics for c in cams]).astype(np.float32),
                "cam2ego": np.stack([c.cam2ego for c in cams]).astype(np.float32)}

    def __getitem__(self, index: int) -> dict:
        raw = self.raw(index)
        ims, Ks = [], []
        for i, im in enumerate(raw["images"]):
            one = self.transform({"token": raw["token"], "images": im[None], "intrinsics": raw["intrinsics"][i:i + 1]}, index)
            ims.append(one["images"][0])
            Ks.append(one["intrinsics"][0])
        occ = unlabelled_occ(self.meta)
        return to_contract({**raw, "images": np.stack(ims), "intrinsics": np.stack(Ks).astype(np.float32),
                            "occ": occ["semantics"], "mask_camera": occ["mask_camera"], "mask_lidar": occ["mask_lidar"],
                            "has_occ": False}, labels=())
