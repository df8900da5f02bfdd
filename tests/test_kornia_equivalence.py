"""Where h3o calls kornia it gives the numbers of the hand-written code it replaced; where h3o keeps its
own, kornia's convention differs and these tests show by how much (docs/MODEL.md, "kornia").

The references below are the formulas h3o used before it called kornia, written out again.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from kornia.augmentation import Resize
from kornia.core.check import ShapeError
from kornia.geometry.camera import project_points as kornia_project_points
from kornia.geometry.conversions import normalize_pixel_coordinates
from kornia.geometry.epipolar import scale_intrinsics as kornia_scale_intrinsics
from test_nuscenes_tables import matrix_to_quat

from h3o.core.geometry import invert_rigid, pixel_to_grid_sample, project_points, scale_intrinsics
from h3o.data.contract import IMAGENET_MEAN, IMAGENET_STD, to_contract
from h3o.data.lidar2d import densify_depth, label_intrinsics_for, project_lidar_labels
from h3o.data.nuscenes.tables import inv_rigid, pose_matrix, quat_to_matrix
from h3o.viz.figures import denormalise

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]

# CAM_FRONT's calibrated_sensor record of nuScenes v1.0 (scene-0061), as stored in calibrated_sensor.json:
# pyquaternion's Hamilton quaternion, real part first.
CAM_FRONT_ROTATION = [0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755]
CAM_FRONT_TRANSLATION = [1.70079118954, 0.0159456324149, 1.51095763913]


def rig(meta) -> np.ndarray:
    return np.asarray([meta["cameras"][c]["cam2ego"] for c in CAMS], np.float64)


# ------------------------------------------------------------------------------ the old formulas
def ref_invert_rigid(T: torch.Tensor) -> torch.Tensor:
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def ref_quat_to_matrix(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def ref_matrix_to_quat(R) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.asarray(R, np.float64)[:3, :3])
    R = U @ Vt
    t = np.trace(R)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        v = [0.0, 0.0, 0.0]
        v[i] = 0.25 * s
        v[j] = (R[j, i] + R[i, j]) / s
        v[k] = (R[k, i] + R[i, k]) / s
        q = [(R[k, j] - R[j, k]) / s] + v
    q = np.asarray(q)
    return q if q[0] >= 0 else -q


def ref_densify(depth: np.ndarray, sigma: float, min_weight: float = 0.05) -> np.ndarray:
    d = torch.as_tensor(np.asarray(depth, np.float32)).unsqueeze(1)
    m = (d > 0).float()
    r = max(1, int(round(3 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    g = g / g.sum()

    def blur(t):
        t = F.conv2d(F.pad(t, (r, r, 0, 0)), g.view(1, 1, 1, -1))
        return F.conv2d(F.pad(t, (0, 0, r, r)), g.view(1, 1, -1, 1))

    num, den = blur(d * m), blur(m)
    return torch.where(den > min_weight, num / den.clamp(min=1e-8), torch.zeros_like(num)).squeeze(1).numpy()


def axis_angle(axis, angle) -> np.ndarray:
    """Rodrigues' rotation (3, 3) about ``axis`` by ``angle`` radians."""
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


# ------------------------------------------------------------------------------ kornia where exact
def test_rigid_inverse_is_the_old_formula_bit_for_bit(nusc_sample):
    meta, _ = nusc_sample
    T = torch.as_tensor(rig(meta))
    assert torch.equal(invert_rigid(T), ref_invert_rigid(T))
    batched = torch.stack([T, T.flip(0)])  # (B, N, 4, 4): leading dimensions are flattened around kornia
    assert torch.equal(invert_rigid(batched), ref_invert_rigid(batched))
    assert torch.allclose(invert_rigid(T), torch.linalg.inv(T), atol=1e-6)  # rotations stored in float32
    assert np.array_equal(inv_rigid(T[0].numpy()), ref_invert_rigid(T[0]).numpy())
    assert torch.autograd.gradcheck(invert_rigid, (T[:2].clone().requires_grad_(),))


def test_nuscenes_quaternion_convention_on_the_real_record(nusc_sample):
    """nuScenes' [w, x, y, z] record of CAM_FRONT gives the fixture's calibration through kornia."""
    meta, _ = nusc_sample
    fixture = np.asarray(meta["cameras"]["CAM_FRONT"]["cam2ego"])  # stored in float32
    T = pose_matrix({"rotation": CAM_FRONT_ROTATION, "translation": CAM_FRONT_TRANSLATION})
    assert np.abs(T - fixture).max() < 1e-6
    assert np.abs(quat_to_matrix(CAM_FRONT_ROTATION) - ref_quat_to_matrix(CAM_FRONT_ROTATION)).max() < 1e-15
    # read in (x, y, z, w) order the same numbers are a different, valid-looking rotation
    xyzw = CAM_FRONT_ROTATION[1:] + CAM_FRONT_ROTATION[:1]
    assert np.abs(quat_to_matrix(xyzw) - fixture[:3, :3]).max() > 1e-2
    # unnormalised input is normalised first, as before
    assert np.abs(quat_to_matrix([2 * v for v in CAM_FRONT_ROTATION]) - quat_to_matrix(CAM_FRONT_ROTATION)).max() < 1e-15


def test_matrix_to_quaternion_matches_the_old_code(nusc_sample):
    """All six cameras and the LiDAR of the fixture, plus rotations that reach every branch (trace <= 0)."""
    meta, _ = nusc_sample
    rots = [m[:3, :3] for m in rig(meta)] + [np.asarray(meta["lidar"]["lidar2ego"])[:3, :3]]
    rots += [axis_angle(a, ang) for a in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 2, -3], [-2, 1, 0.5])
             for ang in (math.pi, 0.97 * math.pi, -2.5, 0.3)]
    for R in rots:
        q = np.asarray(matrix_to_quat(R))
        ref = ref_matrix_to_quat(R)
        assert q[0] >= 0
        assert np.abs(q - ref).max() < 1e-12 or (abs(q[0]) < 1e-12 and np.abs(q + ref).max() < 1e-12)
        assert np.abs(ref_quat_to_matrix(q) - R).max() < 1e-5


@pytest.mark.parametrize("sigma", [1.0, 2.0, 3.3])
def test_densify_blur_matches_the_old_separable_convolution(nusc_sample, sigma):
    meta, pts = nusc_sample
    size = (90, 160)
    K = np.stack([label_intrinsics_for(meta["cameras"][c]["cam2img"], (900, 1600), size) for c in CAMS[:2]])
    lidar2ego = np.asarray(meta["lidar"]["lidar2ego"])
    xyz = pts[:, :3].astype(np.float64) @ lidar2ego[:3, :3].T + lidar2ego[:3, 3]
    cam2ego = np.stack([np.asarray(meta["cameras"][c]["cam2keyego"]) for c in CAMS[:2]])
    depth, _, counts = project_lidar_labels(xyz, None, cam2ego, K, size)
    assert counts.min() > 500
    got, ref = densify_depth(depth, sigma), ref_densify(depth, sigma)
    assert np.array_equal(got > 0, ref > 0)
    assert np.allclose(got, ref, rtol=1e-6, atol=0)
    if sigma in (1.0, 2.0):
        assert np.array_equal(got, ref)  # the same float32 kernel: bit for bit


def test_imagenet_normalise_and_denormalise():
    rng = np.random.default_rng(0)
    levels = np.repeat(np.arange(256, dtype=np.uint8)[None, :, None, None], 3, axis=3)  # (1, 256, 1, 3)
    for raw in (levels, rng.integers(0, 256, (2, 6, 7, 3), dtype=np.uint8)):
        sample = {"token": "t", "images": raw, "intrinsics": np.eye(3)[None], "cam2ego": np.eye(4)[None],
                  "occ": np.zeros((1, 1, 1)), "mask_camera": np.ones((1, 1, 1)), "mask_lidar": np.ones((1, 1, 1))}
        img = torch.from_numpy(raw).permute(0, 3, 1, 2).float() / 255.0
        mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        images = to_contract(sample)["images"]
        assert torch.equal(images, (img - mean) / std)
        assert np.array_equal(denormalise(images), raw)  # every 8-bit level of every channel comes back


# ------------------------------------------------------------------------------ shape guards
def test_shape_guards_say_what_was_expected_and_what_came():
    T, K = torch.eye(4)[None], torch.eye(3)[None]
    with pytest.raises(ShapeError, match=r"(?s)expected 3, got 4.*Actual shape: \[5, 4\].*points_ego \(P, 3\)"):
        project_points(torch.zeros(5, 4), T, K, (8, 8))
    with pytest.raises(ValueError, match=r"(?s)Actual shape: \[1, 3, 4\].*expected rigid transforms"):
        invert_rigid(torch.zeros(1, 3, 4))
    with pytest.raises(ValueError, match=r"(?s)Actual shape: \[3, 2\].*pixel_rays: expected intrinsics"):
        from h3o.core.geometry import pixel_rays

        pixel_rays(T, torch.zeros(3, 2), (2, 2))


# ------------------------------------------------------------------------------ where h3o keeps its own
def test_grid_sample_coordinates_are_not_kornias_corner_aligned_ones():
    """h3o samples pixel centres with grid_sample(align_corners=False); kornia normalises corner-aligned."""
    H, W = 2, 4
    uv = torch.tensor([[0.0, 0.0], [3.0, 1.0]])
    assert torch.allclose(pixel_to_grid_sample(uv, (H, W)), torch.tensor([[-0.75, -0.5], [0.75, 0.5]]))
    assert torch.allclose(normalize_pixel_coordinates(uv, H, W), torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    # h3o's coordinates read the pixel values back exactly under align_corners=False
    img = torch.arange(H * W, dtype=torch.float64).view(1, 1, H, W)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    pix = torch.stack([u, v], -1).view(1, 1, -1, 2)
    got = F.grid_sample(img, pixel_to_grid_sample(pix, (H, W)), align_corners=False).flatten()
    assert torch.allclose(got, img.flatten())
    off = F.grid_sample(img, normalize_pixel_coordinates(pix, H, W), align_corners=False).flatten()
    assert not torch.allclose(off, img.flatten())


def test_intrinsics_scaling_keeps_the_half_pixel_shift():
    """Halving a 4-pixel-wide image: the principal point at the image centre (u = 1.5) must go to the new
    centre (u = 0.5). kornia's scale_intrinsics scales cx to 0.75 and its Resize matrix is corner-aligned."""
    K = torch.tensor([[[10.0, 0.0, 1.5], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    ours = scale_intrinsics(K, 0.5, 0.5)
    theirs = kornia_scale_intrinsics(K, 0.5)
    assert ours[0, 0, 2] == 0.5 and ours[0, 1, 2] == 0.5
    assert theirs[0, 0, 2] == 0.75
    assert torch.equal(ours[..., :2, :2], theirs[..., :2, :2])  # focal lengths agree
    # F.interpolate(align_corners=False) of a ramp image shows where a new pixel centre samples the old image,
    # and h3o's mapping u' = (u + 0.5) * s - 0.5 agrees with it
    ramp = torch.arange(8, dtype=torch.float64).view(1, 1, 1, 8).expand(1, 1, 2, 8)
    small = F.interpolate(ramp, size=(2, 4), mode="bilinear", align_corners=False)[0, 0, 0]
    assert torch.allclose(small, (torch.arange(4, dtype=torch.float64) + 0.5) / 0.5 - 0.5)
    resize = Resize((2, 4))
    resize(torch.zeros(1, 3, 4, 8))
    sx = float(resize.transform_matrix[0, 0, 0])
    assert abs(sx - 3 / 7) < 1e-6  # (W' - 1) / (W - 1), not W' / W = 0.5


def test_projection_masks_points_behind_the_camera_and_otherwise_agrees_with_kornia():
    K = torch.tensor([[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    pts_cam = torch.tensor([[1.0, 0.5, 10.0], [-2.0, 1.0, 5.0], [1.0, 0.5, -10.0]], dtype=torch.float64)
    uv, valid = project_points(pts_cam, torch.eye(4, dtype=torch.float64)[None], K[None], (80, 100))
    theirs = kornia_project_points(pts_cam, K.expand(3, 3, 3))
    assert torch.allclose(uv[0, :2], theirs[:2], atol=1e-12)
    assert valid[0].tolist() == [True, True, False]
    # kornia puts the point behind the camera at a finite pixel mirrored through the principal point
    assert torch.isfinite(theirs[2]).all() and torch.allclose(theirs[2], torch.tensor([40.0, 35.0], dtype=torch.float64))
