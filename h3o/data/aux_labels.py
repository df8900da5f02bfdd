"""What the data side knows about each auxiliary head's 2D label map: a ``LabelSpec``.

A spec says everything the reader, the transforms, the pictures and the benchmark need from a head,
without building its nn.Module (the reader and the transforms run in dataloader workers): the label
key (in ``labels2d.npz`` and in the sample contract), its shape and dtypes, the value meaning "no
label", its behaviour under the horizontal flip, how a label or a rendered map is drawn, and how the
benchmark's synthetic scene turns into a label. Each head class (``h3o.model.heads``) refers to its
spec (``AuxHead.labels``); the data-side callers take a sequence of specs (the enabled heads', or
``DEFAULT_LABELS``) and loop over it instead of naming heads.

Why the specs live here and not in ``h3o.model.heads``: importing any module of that package imports
the heads (torch modules, losses), and the data layer must not depend on the model layer. The model
depends on the data (a head names its spec), never the other way round.

Shapes: a label map of ``channels == 0`` is (N, h, w) per sample, one of ``channels == C`` is
(N, C, h, w); a rendered map of any head is (N, h, w, D) (pixels last, as ``render_maps`` returns it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from h3o.data.classes import IGNORE_INDEX
from h3o.data.colours import colorize, normals_rgb, palette, scalar_rgba


@dataclass
class SceneView:
    """A synthetic scene seen by N cameras at the label resolution (h, w): what ``synthetic_label``
    turns into a head's label map (``h3o.bench.inputs``).

    Attributes:
        hit: (N, h, w) bool, the pixel's ray hits a surface (not sky).
        lidar: (N, h, w) bool, the sparse LiDAR-like subset of ``hit`` (depth / semantics are labelled there).
        depth: (N, h, w) camera-z metres of the hit (0 where no hit).
        points: (N, h, w, 3) ego-frame hit point (undefined where no hit).
        normals: (N, 3, h, w) unit surface normals in the camera frame (0 where no hit).
        classes: (N, h, w) int64 class ids of the hit (255 where no hit).
    """

    hit: Tensor
    lidar: Tensor
    depth: Tensor
    points: Tensor
    normals: Tensor
    classes: Tensor


class LabelSpec:
    """One head's 2D label map. Subclasses set the class attributes and override what differs.

    Attributes:
        key: the map's key in ``labels2d.npz``, in the raw sample and in the sample contract.
        channels: 0 for an (N, h, w) map, C for an (N, C, h, w) map.
        stored_dtype: numpy dtype in ``labels2d.npz``.
        dtype: numpy dtype in the sample contract (converted by ``to_tensor``).
        no_label: the value of a pixel without a label (NaN allowed; for C channels, all C equal it).
        flip_negate: channels whose sign flips under the horizontal flip (camera-frame x components).
        name: row title in the pictures.
    """

    key: str = ""
    channels: int = 0
    stored_dtype = np.float32
    dtype = np.float32
    no_label: float = 0.0
    flip_negate: tuple[int, ...] = ()
    name: str = ""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(key={self.key!r})"

    # ------------------------------------------------------------------ format
    def check(self, array: np.ndarray, num_cameras: int, where: str) -> None:
        """Raise ValueError (prefixed ``where``) unless ``array`` is (num_cameras, [C,] h, w)."""
        if array.ndim < 1 or array.shape[0] != num_cameras:
            raise ValueError(f"{where}2D labels for {array.shape[0] if array.ndim else 0} cameras, sample has {num_cameras}")
        want = 4 if self.channels else 3
        if array.ndim != want or (self.channels and array.shape[1] != self.channels):
            layout = f"(N, {self.channels}, h, w)" if self.channels else "(N, h, w)"
            raise ValueError(f"{where}2D label '{self.key}' has shape {array.shape}, expected {layout}")

    def to_stored(self, array) -> np.ndarray:
        """The array as written to ``labels2d.npz``."""
        return np.asarray(array, self.stored_dtype)

    def to_tensor(self, array) -> Tensor:
        """The raw (numpy) map as the sample contract's tensor."""
        return torch.as_tensor(np.asarray(array).astype(self.dtype, copy=False))

    def labelled(self, labels):
        """(..., h, w) bool of the pixels with a label, for (..., [C,] h, w) labels (numpy or torch)."""
        lib = torch if torch.is_tensor(labels) else np
        has = ~lib.isnan(labels) if np.isnan(self.no_label) else labels != self.no_label
        return has.any(-3) if self.channels else has

    def drop(self, labels: Tensor, keep: Tensor) -> Tensor:
        """``labels`` (..., [C,] h, w) with every pixel outside ``keep`` (..., h, w) bool set to
        ``no_label``."""
        k = keep.unsqueeze(-3) if self.channels else keep
        return torch.where(k, labels, torch.full_like(labels, self.no_label))

    # ------------------------------------------------------------------ augmentation
    def flip(self, array: np.ndarray) -> np.ndarray:
        """The map of the horizontally mirrored image: (N, [C,] h, w), mirrored along w and the
        ``flip_negate`` channels negated."""
        out = np.array(array[..., ::-1], copy=True)
        for c in self.flip_negate:
            out[:, c] = -out[:, c]
        return out

    # ------------------------------------------------------------------ pictures
    def display_label(self, labels: np.ndarray) -> np.ndarray:
        """(N, [C,] h, w) label maps -> (N, h, w[, C]) maps in the layout of ``display_rendered``."""
        return np.moveaxis(labels, 1, -1) if self.channels > 1 else labels[:, 0] if self.channels else labels

    def display_rendered(self, rendered: np.ndarray) -> np.ndarray:
        """(N, h, w, D) rendered values -> (N, h, w[, C]) maps to draw (default: channel 0 of a scalar
        head, every channel of a vector head)."""
        return rendered[..., 0] if self.channels <= 1 else rendered[..., : self.channels]

    def display_style(self, labels: np.ndarray | None, num_classes: int) -> dict:
        """Settings shared by every picture of one sample (colour range, palette), from its (N, [C,] h, w)
        labels. Default (a scalar map): the 2nd to 98th percentile of the labelled values."""
        if labels is None:
            return {}
        d = np.asarray(self.display_label(np.asarray(labels)), np.float64)
        vals = d[~self._missing(d)]
        if vals.size == 0:
            return {}
        return {"vmin": float(np.percentile(vals, 2)), "vmax": float(np.percentile(vals, 98))}

    def image(self, display: np.ndarray, label: bool, style: dict) -> np.ndarray:
        """One camera's display map (h, w[, C]) -> (h, w, 3 or 4) uint8 RGB(A); ``label``: it is a label
        map (its pixels without a label are drawn transparent). Default, for a scalar map (channels 0
        or 1): the turbo colour map over ``style``'s range; a vector head overrides this."""
        img = np.asarray(display, np.float32)
        if img.ndim != 2:
            raise ValueError(f"label '{self.key}': the default drawing takes a scalar map, got {img.shape}; override image()")
        return scalar_rgba(img, style.get("vmin"), style.get("vmax"), self._missing(img) if label else None)

    def _missing(self, display: np.ndarray) -> np.ndarray:
        """Pixels of a scalar display map equal to ``no_label``."""
        return np.isnan(display) if np.isnan(self.no_label) else display == self.no_label

    # ------------------------------------------------------------------ benchmark
    def synthetic_label(self, view: SceneView) -> Tensor:
        """The label map (N, [C,] h, w) of the benchmark's synthetic scene."""
        raise NotImplementedError(f"label '{self.key}' ({type(self).__name__}) defines no synthetic_label for the benchmark")


class DepthLabels(LabelSpec):
    """Camera-z depth in metres from projected LiDAR; 0 (or anything <= 0) = no label."""

    key = "depth"
    name = "depth"

    def labelled(self, labels):
        return labels > 0

    def display_style(self, labels, num_classes):
        lab = None if labels is None else np.asarray(labels)
        ok = lab is not None and (lab > 0).any()
        return {"vmax": float(np.percentile(lab[lab > 0], 98)) if ok else None}

    def image(self, display, label, style):
        img = np.asarray(display, np.float32)
        vmax = style.get("vmax") or float(img.max() or 1)
        return scalar_rgba(img, 0.0, vmax, (img <= 0) if label else None)

    def synthetic_label(self, view):
        return view.depth * view.lidar


class SemanticLabels(LabelSpec):
    """Class ids of projected LiDAR points; 255 = no label. Rendered: class scores (D = K), drawn by argmax."""

    key = "semantics"
    name = "semantics"
    stored_dtype = np.uint8
    dtype = np.int64
    no_label = IGNORE_INDEX

    def display_rendered(self, rendered):
        return rendered.argmax(-1)

    def display_style(self, labels, num_classes):
        return {"colours": palette(num_classes)}

    def image(self, display, label, style):
        return colorize(display, style["colours"])

    def synthetic_label(self, view):
        return view.classes.masked_fill(~view.lidar, IGNORE_INDEX)


class DenseSemanticLabels(SemanticLabels):
    """Class ids of every pixel, as a 2D segmenter gives them (the synthetic benchmark's
    ``semantics_dense``, or ``--seg-dir`` maps for nuScenes); 255 = no label (sky)."""

    key = "semantics_dense"
    name = "dense semantics"

    def synthetic_label(self, view):
        return view.classes  # every pixel that hits a surface (255 = sky)


class NormalLabels(LabelSpec):
    """Unit surface normals in the camera frame (x right, y down, z forward), facing the camera; the
    zero vector = no label; stored as float16. A horizontal flip negates the camera-x component."""

    key = "normals"
    name = "normals"
    channels = 3
    stored_dtype = np.float16
    flip_negate = (0,)

    def display_style(self, labels, num_classes):
        return {}

    def image(self, display, label, style):
        return normals_rgb(display)

    def synthetic_label(self, view):
        return view.normals  # dense: every pixel that hits a surface, as rendered foundation-model normals


DEPTH_LABELS = DepthLabels()
SEMANTIC_LABELS = SemanticLabels()
NORMAL_LABELS = NormalLabels()
DENSE_SEMANTIC_LABELS = DenseSemanticLabels()
"""Not in ``DEFAULT_LABELS``: only datasets made with a dense source store it."""
DEFAULT_LABELS: tuple[LabelSpec, ...] = (DEPTH_LABELS, SEMANTIC_LABELS, NORMAL_LABELS)
"""The three heads of the paper, in ``AuxConfig`` order: what the readers and pictures use when not
told which heads are enabled (every prepared dataset stores these three)."""


def label_keys(labels) -> list[str]:
    """The keys of a sequence of specs, refusing two specs of one key."""
    keys = [s.key for s in labels]
    if len(set(keys)) != len(keys) or "" in keys or "label_intrinsics" in keys:
        raise ValueError(f"auxiliary label keys must be unique, non-empty and not 'label_intrinsics', got {keys}")
    return keys
