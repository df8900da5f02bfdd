"""Headless pictures of occupancy, rendered maps and metrics, from arrays (``h3o.viz.model_figures`` runs a model and draws them).

Array functions (``bev_labels``, ``bev_errors``, ``colorize``, ``project_occupancy``, ...) are plain
numpy/torch; ``plot_*`` functions return a ``matplotlib.figure.Figure`` built without pyplot (no global
state, Agg canvas), which ``save_png`` writes. The ego frame is x forward, y left, z up; a BEV picture
puts forward (+x) at the top and left (+y) on the left, as seen from above.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from kornia.enhance import denormalize
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from h3o.core.geometry import project_points, voxel_centres
from h3o.core.io import make_dir
from h3o.data.aux_labels import DEFAULT_LABELS
from h3o.data.classes import IGNORE_INDEX, OCC3D_CLASSES
from h3o.data.colours import IGNORE_RGB, OCC3D_PALETTE, colorize, normals_rgb, palette  # noqa: F401 (re-exported)
from h3o.data.colours import as_numpy as _np
from h3o.data.contract import IMAGENET_MEAN, IMAGENET_STD
from h3o.data.lidar2d import zbuffer

ERROR_RGB = np.array([[255, 255, 255], [170, 170, 170], [230, 60, 40], [40, 90, 230], [250, 170, 0]], np.uint8)
"""Colours of the ``bev_errors`` codes: both free, correct, false positive, false negative, wrong class."""
ERROR_NAMES = ["both free", "correct", "false occupied", "missed", "wrong class"]


def bev_labels(occ, free_id: int, mask=None) -> np.ndarray:
    """The class seen from above: per (x, y) column the top-most non-free voxel, else ``free_id``.

    Args:
        occ: (X, Y, Z) class ids.
        mask: optional (X, Y, Z) bool; voxels outside it count as free (e.g. ``mask_camera``).
    Returns:
        (X, Y) int64 class ids.
    """
    occ = _np(occ).astype(np.int64)
    if occ.ndim != 3:
        raise ValueError(f"bev_labels: occ must be (X, Y, Z), got {occ.shape}")
    filled = occ != free_id
    if mask is not None:
        filled &= _np(mask).astype(bool)
    Z = occ.shape[2]
    top = Z - 1 - np.argmax(filled[:, :, ::-1], axis=2)  # highest filled z per column
    out = np.take_along_axis(occ, top[..., None], axis=2)[..., 0]
    return np.where(filled.any(axis=2), out, free_id)


def bev_errors(pred_bev, gt_bev, free_id: int) -> np.ndarray:
    """Per-column error codes of two BEV maps (X, Y): 0 both free, 1 correct, 2 false occupied
    (GT free), 3 missed (prediction free), 4 wrong class (see ``ERROR_RGB``)."""
    p, g = _np(pred_bev), _np(gt_bev)
    pf, gf = p == free_id, g == free_id
    codes = np.full(p.shape, 4, np.int64)
    codes[(p == g) & ~gf] = 1
    codes[pf & gf] = 0
    codes[~pf & gf] = 2
    codes[pf & ~gf] = 3
    return codes


def bev_image(labels_xy) -> np.ndarray:
    """(X, Y, ...) ego-grid array -> image rows/cols: +x (forward) up, +y (left) on the left."""
    return _np(labels_xy)[::-1, ::-1]


def denormalise(images) -> np.ndarray:
    """(N, 3, H, W) ImageNet-normalised images -> (N, H, W, 3) uint8 RGB."""
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    x = denormalize(torch.as_tensor(_np(images), dtype=torch.float32), mean, std).numpy()
    return (np.clip(x, 0, 1) * 255).round().astype(np.uint8).transpose(0, 2, 3, 1)


@torch.no_grad()
def project_occupancy(occ, cam2ego, intrinsics, image_size, range_min, voxel_size: float, free_id: int, mask=None,
                      max_radius: int = 4) -> np.ndarray:
    """Paint the occupied voxels into each camera, the nearest voxel winning each pixel (a z-buffer).

    Each voxel centre (through ``project_points``) is drawn as a square of half-width
    ``floor(fx * voxel_size / (2 * depth))`` pixels, at most ``max_radius``, so near voxels cover
    about their apparent size.

    Args:
        occ: (X, Y, Z) class ids.
        cam2ego: (N, 4, 4); intrinsics: (N, 3, 3) for images of ``image_size`` (H, W).
        mask: optional (X, Y, Z) bool; only voxels inside it are drawn.
    Returns:
        (N, H, W) int64 class ids, ``IGNORE_INDEX`` where no voxel projects.
    """
    occ_t = torch.as_tensor(_np(occ)).long()
    filled = occ_t != free_id
    if mask is not None:
        filled &= torch.as_tensor(_np(mask)).bool()
    centres = voxel_centres(range_min, voxel_size, occ_t.shape)[filled]  # (P, 3)
    classes = occ_t[filled].numpy()
    cam2ego = torch.as_tensor(_np(cam2ego)).float()
    intrinsics = torch.as_tensor(_np(intrinsics)).float()
    N = cam2ego.shape[0]
    H, W = image_size
    out = np.full((N, H, W), IGNORE_INDEX, np.int64)
    if centres.shape[0] == 0:
        return out
    uv, valid, depth = project_points(centres, cam2ego, intrinsics, (H, W), return_depth=True)
    for n in range(N):
        v = valid[n].numpy()
        px = uv[n].numpy()[v].round().astype(np.int64)
        d, c = depth[n].numpy()[v], classes[v]
        radius = np.minimum(np.floor(float(intrinsics[n, 0, 0]) * voxel_size / (2 * d)), max_radius).astype(np.int64)
        pix, dep, cls = [], [], []
        for dy in range(-max_radius, max_radius + 1):
            for dx in range(-max_radius, max_radius + 1):
                keep = radius >= max(abs(dx), abs(dy))
                x, y = px[keep, 0] + dx, px[keep, 1] + dy
                inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
                pix.append((y * W + x)[inside])
                dep.append(d[keep][inside])
                cls.append(c[keep][inside])
        out[n] = zbuffer(np.concatenate(pix), np.concatenate(dep), np.concatenate(cls), H * W)[1].reshape(H, W)
    return out


# ------------------------------------------------------------------------------------------ figures


def new_figure(w: float, h: float) -> Figure:
    """A Figure on an Agg canvas (headless; never touches pyplot)."""
    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path) -> Path:
    """Write ``fig`` as PNG (parent folders created) and return the path."""
    path = Path(path)
    make_dir(path.parent)
    fig.savefig(path, format="png")
    return path


def _legend(fig: Figure, names, colours, ncol: int = 6) -> None:
    handles = [Patch(facecolor=np.asarray(c) / 255.0, edgecolor="k", label=n) for n, c in zip(names, colours)]
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False)


def plot_bev(gt, pred, free_id: int, class_names=OCC3D_CLASSES, mask=None) -> Figure:
    """Ground truth, prediction and errors from above. gt, pred: (X, Y, Z) ids; mask: (X, Y, Z) or None
    (applied to both, e.g. ``mask_camera``)."""
    colours = palette(len(class_names))
    g, p = bev_labels(gt, free_id, mask), bev_labels(pred, free_id, mask)
    fig = new_figure(12, 4.8)
    panels = [("ground truth", colorize(g, colours)), ("prediction", colorize(p, colours)),
              ("errors", ERROR_RGB[bev_errors(p, g, free_id)])]
    for i, (title, img) in enumerate(panels):
        ax = fig.add_subplot(1, 3, i + 1)
        ax.imshow(bev_image(img), interpolation="nearest")
        ax.set_title(title, fontsize=10)
        ax.set_axis_off()
    present = sorted(set(np.unique(g)) | set(np.unique(p)))
    items = [(class_names[c], colours[c]) for c in present if c != free_id] + list(zip(ERROR_NAMES[2:], ERROR_RGB[2:]))
    _legend(fig, [n for n, _ in items], [c for _, c in items], ncol=8)
    fig.subplots_adjust(left=0.01, right=0.99, top=0.92, bottom=0.14, wspace=0.03)
    return fig


def plot_voxels_3d(occ, free_id: int, class_names=OCC3D_CLASSES, range_min=(0, 0, 0), voxel_size: float = 1.0,
                   mask=None, title: str = "occupancy", max_points: int = 40000) -> Figure:
    """A 3D scatter of the occupied voxel centres coloured by class. occ: (X, Y, Z); mask: (X, Y, Z) or None."""
    occ = _np(occ).astype(np.int64)
    filled = occ != free_id
    if mask is not None:
        filled &= _np(mask).astype(bool)
    idx = np.argwhere(filled)
    if len(idx) > max_points:  # keep the picture fast; a fixed subsample, not a random one
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(int)]
    xyz = np.asarray(range_min, np.float32) + (idx + 0.5) * voxel_size
    cls = occ[tuple(idx.T)]
    fig = new_figure(7, 6)
    ax = fig.add_subplot(1, 1, 1, projection="3d")
    ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=palette(len(class_names))[cls] / 255.0, marker="s",
               s=float(np.clip(20000 / max(len(xyz), 1), 3, 60)), depthshade=False)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=35, azim=200)
    if len(xyz):
        span = np.ptp(xyz[:, :2], axis=0).max() + voxel_size
        ax.set_box_aspect((1, 1, max(0.08, np.ptp(xyz[:, 2]) / span)))
    ax.set_title(title, fontsize=10)
    return fig


def plot_camera_overlay(images, projected, class_names=OCC3D_CLASSES, camera_names=None, alpha: float = 0.55) -> Figure:
    """The camera images with projected occupancy blended on top.

    Args:
        images: (N, 3, H, W) ImageNet-normalised (the sample contract) or (N, H, W, 3) uint8.
        projected: (N, H, W) class ids from ``project_occupancy`` (``IGNORE_INDEX`` = nothing drawn).
    """
    imgs = _np(images)
    imgs = denormalise(imgs) if imgs.dtype != np.uint8 else imgs
    proj = _np(projected)
    if imgs.shape[:3] != proj.shape:
        raise ValueError(f"plot_camera_overlay: images {imgs.shape} and projection {proj.shape} differ")
    colours = palette(len(class_names))
    N = imgs.shape[0]
    cols = 3 if N >= 3 else N
    rows = (N + cols - 1) // cols
    H, W = proj.shape[1:]
    fig = new_figure(4 * cols, 4 * rows * H / W + 0.4)
    for n in range(N):
        hit = proj[n] != IGNORE_INDEX
        blend = imgs[n].astype(np.float32)
        blend[hit] = (1 - alpha) * blend[hit] + alpha * colorize(proj[n], colours)[hit]
        ax = fig.add_subplot(rows, cols, n + 1)
        ax.imshow(blend.astype(np.uint8))
        ax.set_title(camera_names[n] if camera_names else f"camera {n}", fontsize=8)
        ax.set_axis_off()
    fig.subplots_adjust(left=0.01, right=0.99, top=0.94, bottom=0.01, wspace=0.02, hspace=0.12)
    return fig


def rendered_to_maps(rendered: dict, labels=DEFAULT_LABELS) -> dict:
    """``render_maps`` output of one sample {key: (N, h, w, D)} -> display maps {key: (N, h, w[, C])}
    through each ``LabelSpec.display_rendered`` (depth in metres, semantics argmax ids, normals in the
    camera frame). ``labels``: the specs of the heads, keyed as ``rendered`` by label key."""
    return {s.key: s.display_rendered(_np(rendered[s.key])) for s in labels if s.key in rendered}


def plot_rendered_maps(maps: dict, labels: dict, class_names=OCC3D_CLASSES, cameras=None, specs=DEFAULT_LABELS) -> Figure:
    """Label beside rendering for each head and camera, one row per spec of ``specs`` present in ``maps``.

    Args:
        maps: from ``rendered_to_maps``: {key: (N, h, w[, C])}.
        labels: the sample contract's label maps {key: (N, [C,] h, w)}; a head without its label gets
            an empty label panel.
        cameras: indices of the cameras to show (default all).
        specs: the heads' ``LabelSpec``s, which draw each map (``display_style``, ``image``).
    """
    rows = [s for s in specs if s.key in maps]
    if not rows:
        raise ValueError("plot_rendered_maps: no rendered map (the model has no auxiliary head)")
    N = maps[rows[0].key].shape[0]
    cams = list(range(N)) if cameras is None else list(cameras)
    fig = new_figure(2.2 * 2 * len(cams), 1.5 * len(rows) + 0.5)
    for r, spec in enumerate(rows):
        lab = _np(labels[spec.key]) if spec.key in labels else None
        style = spec.display_style(lab, len(class_names))
        shown = {"label": None if lab is None else spec.display_label(lab), "rendered": maps[spec.key]}
        for c, cam in enumerate(cams):
            for k, which in enumerate(("label", "rendered")):
                ax = fig.add_subplot(len(rows), 2 * len(cams), r * 2 * len(cams) + 2 * c + k + 1)
                if shown[which] is not None:
                    ax.imshow(spec.image(shown[which][cam], which == "label", style))
                ax.set_axis_off()
                if r == 0:
                    ax.set_title(f"cam {cam} {which}", fontsize=7)
                if c == 0 and k == 0:
                    ax.text(-0.08, 0.5, spec.name or spec.key, transform=ax.transAxes, rotation=90, va="center", ha="right", fontsize=8)
    fig.subplots_adjust(left=0.03, right=0.995, top=0.9, bottom=0.02, wspace=0.04, hspace=0.08)
    return fig


def plot_iou_bars(per_class_iou: dict, title: str = "per-class IoU (%)", reference: dict | None = None,
                  labels=("model", "reference"), class_names=OCC3D_CLASSES) -> Figure:
    """Horizontal bars of IoU per class (NaN/None = absent class, drawn empty); ``reference`` (e.g. the
    height baseline) drawn beside each bar."""
    names = list(per_class_iou)
    colours = palette(len(class_names))
    idx = {n: i for i, n in enumerate(class_names)}

    def vals(d):
        return np.array([np.nan if d.get(n) is None else float(d[n]) for n in names], np.float64)

    v = vals(per_class_iou)
    y = np.arange(len(names))
    fig = new_figure(6, 0.28 * len(names) + 1.2)
    ax = fig.add_subplot(1, 1, 1)
    h = 0.4 if reference is not None else 0.8
    ax.barh(y, np.nan_to_num(v), height=h, color=[colours[idx[n]] / 255.0 if n in idx else "C0" for n in names],
            edgecolor="k", linewidth=0.5, label=labels[0])
    if reference is not None:
        ax.barh(y + h, np.nan_to_num(vals(reference)), height=h, color="0.75", edgecolor="k", linewidth=0.5, label=labels[1])
        ax.legend(fontsize=7, loc="lower right")
    for yi, vi in zip(y, v):
        ax.text((0 if np.isnan(vi) else vi) + 0.5, yi, "-" if np.isnan(vi) else f"{vi:.1f}", va="center", fontsize=7)
    ax.set_yticks(y + (h / 2 if reference is not None else 0))
    ax.set_yticklabels(names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, max(100.0 if np.nanmax(np.nan_to_num(v)) > 60 else 60.0, 1.0))
    ax.set_xlabel("IoU (%)")
    ax.set_title(title, fontsize=10)
    fig.subplots_adjust(left=0.28, right=0.97, top=0.93, bottom=0.08)
    return fig
