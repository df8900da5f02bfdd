"""Camera and voxel-grid geometry shared by the lifter, the renderer and the datasets.

Conventions (used everywhere in h3o):
- Ego frame: x forward, y left, z up (nuScenes / Occ3D). Voxel ``[i, j, k]`` has its centre at
  ``range_min + (ijk + 0.5) * voxel_size``.
- Camera frame: x right, y down, z forward (OpenCV). ``cam2ego`` maps camera to ego points,
  ``p_ego = cam2ego @ p_cam`` (column vectors, homogeneous).
- Pixels: OpenCV convention, integer coordinates are pixel *centres*; an image of width W spans
  u in [-0.5, W - 0.5). For ``grid_sample(..., align_corners=False)`` the normalised coordinate is
  ``(u + 0.5) / W * 2 - 1``.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field

import torch
from kornia.core.check import KORNIA_CHECK_SHAPE
from kornia.geometry.linalg import inverse_transformation
from torch import Tensor


@dataclass
class GridConfig:
    """An axis-aligned voxel grid in the ego frame."""

    range_min: list[float] = field(default_factory=lambda: [-40.0, -40.0, -1.0])
    """Lower corner (x, y, z) of the grid in metres."""
    range_max: list[float] = field(default_factory=lambda: [40.0, 40.0, 5.4])
    """Upper corner (x, y, z) of the grid in metres."""
    voxel_size: float = 0.4
    """Edge length of one (cubic) voxel in metres."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if len(self.range_min) != 3 or len(self.range_max) != 3:
            raise ValueError(f"range_min/range_max take 3 values (x, y, z), got {list(self.range_min)}, {list(self.range_max)}")
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        grid_shape(self.range_min, self.range_max, self.voxel_size)  # whole, positive voxel counts

    @property
    def shape(self) -> tuple[int, int, int]:
        """(X, Y, Z) number of voxels per axis."""
        return grid_shape(self.range_min, self.range_max, self.voxel_size)


def grid_shape(range_min, range_max, voxel_size: float) -> tuple[int, int, int]:
    """Number of voxels per axis; raises if the range is not a whole number of voxels."""
    dims = []
    for axis, (lo, hi) in enumerate(zip(range_min, range_max)):
        n = (float(hi) - float(lo)) / float(voxel_size)
        if n < 1 or abs(n - round(n)) > 1e-4:
            raise ValueError(
                f"grid axis {'xyz'[axis]}: range [{lo}, {hi}] is not a positive whole number of "
                f"voxels of size {voxel_size}"
            )
        dims.append(int(round(n)))
    return tuple(dims)  # type: ignore[return-value]


def voxel_centres(range_min, voxel_size: float, shape, device=None, dtype=torch.float32) -> Tensor:
    """Centres of all voxels of a grid.

    Returns:
        (X, Y, Z, 3) ego-frame coordinates, ``[i, j, k] -> range_min + (i, j, k + 0.5) * voxel_size``.
    """
    axes = [
        float(range_min[a]) + (torch.arange(shape[a], device=device, dtype=dtype) + 0.5) * voxel_size
        for a in range(3)
    ]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def invert_rigid(T: Tensor) -> Tensor:
    """Inverse of rigid transforms (..., 4, 4) as [R^T | -R^T t] (exact for rigid T, not checked).

    kornia's ``inverse_transformation`` takes only (4, 4) or (M, 4, 4), so leading dimensions are
    flattened around it.
    """
    KORNIA_CHECK_SHAPE(T, ["*", "4", "4"], "invert_rigid: expected rigid transforms (..., 4, 4)")
    return inverse_transformation(T.reshape(-1, 4, 4)).reshape(T.shape)


def check_cam2ego(cam2ego: Tensor, name: str = "cam2ego", tol: float = 1e-3) -> None:
    """Raise a ValueError if ``cam2ego`` (..., 4, 4) is not finite and rigid (orthonormal rotation)."""
    KORNIA_CHECK_SHAPE(cam2ego, ["*", "4", "4"], f"{name}: expected camera-to-ego transforms (..., 4, 4)")
    if not torch.isfinite(cam2ego).all():
        raise ValueError(f"{name}: contains NaN or Inf")
    R = cam2ego[..., :3, :3].double()
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    err = (R.transpose(-1, -2) @ R - eye).abs().amax()
    det = torch.linalg.det(R)
    if err > tol or (det <= 0).any():
        raise ValueError(
            f"{name}: not a rigid transform (|R^T R - I| = {err.item():.3g}, det = "
            f"{det.flatten().tolist()[:6]}); it must be invertible with an orthonormal rotation"
        )


def ego_to_camera(points_ego: Tensor, cam2ego: Tensor) -> Tensor:
    """Move ego-frame points into every camera frame.

    Args:
        points_ego: (P, 3) or (B, P, 3) points in the ego frame.
        cam2ego: (N, 4, 4) or (B, N, 4, 4) camera-to-ego transforms.
    Returns:
        (N, P, 3) or (B, N, P, 3) points in each camera frame.
    """
    KORNIA_CHECK_SHAPE(points_ego, ["*", "3"], "ego_to_camera: expected points_ego (P, 3) or (B, P, 3)")
    ego2cam = invert_rigid(cam2ego)
    R = ego2cam[..., :3, :3]  # (..., N, 3, 3)
    t = ego2cam[..., :3, 3]  # (..., N, 3)
    return torch.einsum("...nij,...pj->...npi", R, points_ego) + t.unsqueeze(-2)


def project_points(
    points_ego: Tensor,
    cam2ego: Tensor,
    intrinsics: Tensor,
    image_size: tuple[int, int],
    eps: float = 1e-3,
    return_depth: bool = False,
):
    """Project ego-frame points into N pinhole cameras (one batched matmul for all cameras).

    Args:
        points_ego: (P, 3) points in the ego frame (or (B, P, 3) with batched cameras).
        cam2ego: (N, 4, 4) camera-to-ego transforms (or (B, N, 4, 4)).
        intrinsics: (N, 3, 3) pinhole matrices in pixels of an image of ``image_size`` (or (B, N, 3, 3)).
        image_size: (H, W) of the image the intrinsics refer to.
        eps: points with camera z <= eps (behind or on the camera plane) are invalid.
        return_depth: also return the camera-z depth of every point.
    Returns:
        uv: (N, P, 2) pixel coordinates (u right, v down; integer = pixel centre); finite everywhere.
        valid: (N, P) bool, in front of the camera and inside [-0.5, W - 0.5) x [-0.5, H - 0.5).
        depth: (N, P) camera z, only if ``return_depth``.
    """
    KORNIA_CHECK_SHAPE(points_ego, ["*", "3"], "project_points: expected points_ego (P, 3) or (B, P, 3)")
    KORNIA_CHECK_SHAPE(cam2ego, ["*", "4", "4"], "project_points: expected cam2ego (N, 4, 4) or (B, N, 4, 4)")
    KORNIA_CHECK_SHAPE(intrinsics, ["*", "3", "3"], "project_points: expected intrinsics (N, 3, 3) or (B, N, 3, 3)")
    if cam2ego.shape[:-2] != intrinsics.shape[:-2]:
        raise ValueError(
            f"project_points: {cam2ego.shape[-3]} cam2ego for {intrinsics.shape[-3]} intrinsics"
        )
    H, W = image_size
    pc = ego_to_camera(points_ego, cam2ego)  # (..., N, P, 3)
    z = pc[..., 2]
    pix = torch.einsum("...nij,...npj->...npi", intrinsics, pc)
    zs = z.clamp(min=eps)
    uv = pix[..., :2] / zs.unsqueeze(-1)
    u, v = uv[..., 0], uv[..., 1]
    valid = (z > eps) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    if return_depth:
        return uv, valid, z
    return uv, valid


def pixel_to_grid_sample(uv: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Pixel coordinates (..., 2) -> normalised [-1, 1] coordinates for ``grid_sample(align_corners=False)``."""
    KORNIA_CHECK_SHAPE(uv, ["*", "2"], "pixel_to_grid_sample: expected pixel coordinates (..., 2)")
    H, W = image_size
    scale = uv.new_tensor([2.0 / W, 2.0 / H])
    return (uv + 0.5) * scale - 1.0


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics (..., 3, 3) after resizing the image by (sx, sy), pixel-centre convention.

    A pixel centre u maps to (u + 0.5) * sx - 0.5.
    """
    KORNIA_CHECK_SHAPE(K, ["*", "3", "3"], "scale_intrinsics: expected intrinsics (..., 3, 3)")
    K = K.clone()
    K[..., 0, 0] *= sx
    K[..., 0, 1] *= sx
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 1] *= sy
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


@contextmanager
def full_precision(device_type: str):
    """Autocast off inside (when it is on) for coordinate arithmetic: autocast runs einsum / matmul in
    bf16, where a 40 m coordinate is only good to 0.25 m and a ray direction to about 0.4 %."""
    if device_type in ("cpu", "cuda") and torch.is_autocast_enabled(device_type):
        with torch.autocast(device_type, enabled=False):
            yield
    else:
        yield


def pixel_rays(cam2ego: Tensor, intrinsics: Tensor, image_size: tuple[int, int]):
    """One ray per pixel centre of every camera, in the ego frame.

    Args:
        cam2ego: (N, 4, 4); intrinsics: (N, 3, 3) for an image of ``image_size`` (h, w).
    Returns:
        origins: (N, h*w, 3) camera centres; dirs: (N, h*w, 3) ray directions scaled so that the
        ray parameter t equals camera-z depth (``p = o + t * d`` has camera z = t).
        Pixels are in row-major order (v, u).
    """
    KORNIA_CHECK_SHAPE(cam2ego, ["N", "4", "4"], "pixel_rays: expected cam2ego (N, 4, 4)")
    KORNIA_CHECK_SHAPE(intrinsics, ["N", "3", "3"], "pixel_rays: expected intrinsics (N, 3, 3)")
    h, w = image_size
    dev, dt = cam2ego.device, cam2ego.dtype
    v, u = torch.meshgrid(
        torch.arange(h, device=dev, dtype=dt), torch.arange(w, device=dev, dtype=dt), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3)  # (hw, 3)
    with full_precision(dev.type):  # in the cameras' precision, autocast or not (the renderer's rays)
        dirs_cam = torch.einsum("nij,pj->npi", torch.linalg.inv(intrinsics), pix)  # z = 1
        R = cam2ego[:, :3, :3]
        dirs = torch.einsum("nij,npj->npi", R, dirs_cam)
    origins = cam2ego[:, :3, 3].unsqueeze(1).expand_as(dirs)
    return origins, dirs
