"""Synthetic inputs of the sample contract on the packaged nuScenes rig (no dataset needed).

Timing does not depend on pixel values, but the training step's cost does depend on how many pixels
carry labels (one ray each), so the 2D labels come from a simple scene seen by the real rig: a flat
ground at ego z = 0 and a cylindrical wall of radius ``wall_radius`` and height ``wall_height`` round
the ego car, sky above. Normals are dense (every pixel that hits the ground or the wall, as the
prepared datasets' rendered normals); depth and semantics are sparse like projected LiDAR: a random
``lidar_fraction`` of all pixels, drawn among the hit pixels. Each head's label comes from the scene
through its ``LabelSpec.synthetic_label`` (``h3o.data.aux_labels.SceneView``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from h3o.core.geometry import pixel_rays
from h3o.core.structured import dataclass_from_dict
from h3o.data.aux_labels import DEFAULT_LABELS, SceneView, label_keys
from h3o.data.contract import collate
from h3o.data.dataset import PreparedDataset
from h3o.data.rig import nuscenes_rig
from h3o.data.transforms import Transform, TransformConfig

GROUND_CLASS = 11  # Occ3D driveable_surface
WALL_CLASS = 15  # Occ3D manmade


def rig_tensors(n_cams: int, image_size: tuple[int, int], device="cpu"):
    """(intrinsics (N, 3, 3) at ``image_size``, cam2ego (N, 4, 4)) of the first ``n_cams`` rig cameras."""
    rig = nuscenes_rig(tuple(image_size))
    if not 1 <= n_cams <= len(rig.camera_names):
        raise ValueError(f"n_cams must be in 1..{len(rig.camera_names)}, got {n_cams}")
    K = torch.tensor(rig.cam2img[:n_cams], dtype=torch.float32, device=device)
    T = torch.tensor(rig.cam2ego[:n_cams], dtype=torch.float32, device=device)
    return K, T


def synthetic_inputs(n_cams: int, image_size: tuple[int, int], batch: int = 1, device="cpu", seed: int = 0):
    """Model inputs: images (B, N, 3, H, W) ~ N(0, 1), intrinsics (B, N, 3, 3), cam2ego (B, N, 4, 4)."""
    H, W = image_size
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(batch, n_cams, 3, H, W, generator=g).to(device)
    K, T = rig_tensors(n_cams, image_size, device)
    return images, K.expand(batch, -1, -1, -1).clone(), T.expand(batch, -1, -1, -1).clone()


def scene_view(cam2ego: Tensor, label_K: Tensor, label_size: tuple[int, int], wall_radius: float = 30.0,
               wall_height: float = 4.0) -> SceneView:
    """Ground + wall scene seen by each camera at ``label_size`` (h, w), every hit pixel in ``lidar``
    (``synthetic_train_batch`` thins it).

    Args:
        cam2ego: (N, 4, 4); label_K: (N, 3, 3) at ``label_size``.
    Returns:
        a ``SceneView``: depth (N, h, w) camera z (0 = sky), classes (N, h, w) (255 = sky), normals
        (N, 3, h, w) unit, camera frame, facing the camera (0 = sky), ego points (N, h, w, 3), hit.
    """
    N = cam2ego.shape[0]
    h, w = label_size
    o, d = pixel_rays(cam2ego, label_K, (h, w))  # (N, P, 3), t = camera z
    inf = torch.full_like(o[..., 0], float("inf"))
    t_ground = torch.where(d[..., 2] < -1e-6, -o[..., 2] / d[..., 2].clamp(max=-1e-6), inf)
    # |o_xy + t d_xy| = R, the positive root (the camera is inside the cylinder)
    a = (d[..., :2] ** 2).sum(-1).clamp(min=1e-12)
    b = 2 * (o[..., :2] * d[..., :2]).sum(-1)
    c = (o[..., :2] ** 2).sum(-1) - wall_radius**2
    t_wall = (-b + (b * b - 4 * a * c).clamp(min=0).sqrt()) / (2 * a)
    z_wall = o[..., 2] + t_wall * d[..., 2]
    t_wall = torch.where((z_wall >= 0) & (z_wall <= wall_height) & (t_wall > 0), t_wall, inf)
    on_ground = t_ground <= t_wall
    t = torch.minimum(t_ground, t_wall)
    hit = torch.isfinite(t)
    p = o + t.nan_to_num(posinf=0.0).unsqueeze(-1) * d
    n_ego = torch.zeros_like(p)
    n_ego[..., 2] = 1.0
    radial = torch.nn.functional.normalize(-p[..., :2], dim=-1)
    n_ego = torch.where(on_ground.unsqueeze(-1), n_ego, torch.cat([radial, torch.zeros_like(p[..., :1])], -1))
    n_cam = torch.einsum("nji,npj->npi", cam2ego[:, :3, :3], n_ego) * hit.unsqueeze(-1)
    depth = torch.where(hit, t, torch.zeros_like(t))
    sem = torch.where(on_ground, GROUND_CLASS, WALL_CLASS).masked_fill(~hit, 255)
    hit = hit.view(N, h, w)
    return SceneView(hit=hit, lidar=hit, depth=depth.view(N, h, w), points=p.view(N, h, w, 3),
                     normals=n_cam.permute(0, 2, 1).reshape(N, 3, h, w), classes=sem.view(N, h, w).long())


def synthetic_train_batch(model_cfg, n_cams: int, image_size: tuple[int, int], label_size: tuple[int, int],
                          lidar_fraction: float = 0.07, device="cpu", seed: int = 0, labels=DEFAULT_LABELS) -> dict:
    """A batch of 1 of the sample contract with scene-derived 2D labels (see the module docstring):
    one map per spec of ``labels`` (``LabelSpec.synthetic_label``), LiDAR-like heads on the random
    ``lidar`` subset of the hit pixels."""
    label_keys(labels)
    images, K, T = synthetic_inputs(n_cams, image_size, 1, device, seed)
    label_K, _ = rig_tensors(n_cams, label_size, device)
    view = scene_view(T[0], label_K, label_size)
    g = torch.Generator().manual_seed(seed + 1)
    hit = view.depth > 0
    p_hit = min(1.0, lidar_fraction * hit.numel() / max(1, int(hit.sum())))
    view.lidar = (torch.rand(hit.shape, generator=g) < p_hit).to(device) & hit
    grid = model_cfg.grid.shape
    return {
        "images": images,
        "intrinsics": K,
        "cam2ego": T,
        "label_intrinsics": label_K[None],
        **{s.key: s.synthetic_label(view)[None] for s in labels},
        "occ": torch.randint(0, model_cfg.num_classes, (1, *grid), generator=g).to(device),
        "mask_camera": (torch.rand(1, *grid, generator=g) > 0.3).to(device),
        "mask_lidar": torch.ones(1, *grid, dtype=torch.bool, device=device),
        "token": ["bench"],
    }


def label_stats(batch: dict, labels=DEFAULT_LABELS) -> dict:
    """Fractions of labelled pixels per label kind: ``<key>_fraction`` for each spec in the batch."""
    out = {}
    for s in labels:
        if s.key in batch:
            m = s.labelled(batch[s.key])
            out[f"{s.key}_fraction"] = float(m.sum()) / m.numel()
    return out


def dataset_train_batch(data: dict, labels, device="cpu") -> dict:
    """The first ``data["batch_size"]`` samples of a prepared dataset's ``data["split"]`` at ``data["root"]``,
    through the evaluation transform ``data["transform"]`` (a ``TransformConfig`` dict), collated and on
    ``device``: a training batch at the dataset's real label density. ``labels``: the 2D label maps to read
    (``H3OModule.data_label_specs()``); ``data["neighbours"]``: the neighbouring poses' label maps to read too."""
    tf = Transform(dataclass_from_dict(TransformConfig, data.get("transform"), "data.transform"), train=False, labels=labels)
    ds = PreparedDataset(data["root"], data["split"], tf, labels=labels, neighbours=int(data.get("neighbours", 0)),
                         drop_dynamic=bool(data.get("drop_dynamic", True)))
    batch = collate([ds[i] for i in range(min(int(data["batch_size"]), len(ds)))])
    return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}
