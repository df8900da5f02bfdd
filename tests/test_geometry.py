import pytest
import torch

from h3o.core.geometry import (
    check_cam2ego,
    grid_shape,
    invert_rigid,
    pixel_rays,
    pixel_to_grid_sample,
    project_points,
    scale_intrinsics,
    voxel_centres,
)

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def forward_camera(fx=100.0, cx=50.0, cy=40.0):
    """A camera at the ego origin looking along +x (cam z = ego x, cam x = ego -y, cam y = ego -z)."""
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
    return T[None], K[None]


def test_known_pixel_by_hand():
    T, K = forward_camera()
    pts = torch.tensor([[10.0, 0.0, 0.0], [10.0, -1.0, 0.0], [10.0, 0.0, 2.0], [-5.0, 0.0, 0.0]])
    uv, valid, z = project_points(pts, T, K, (80, 100), return_depth=True)
    # (10, 0, 0) -> principal point; 1 m to the right (ego -y) at 10 m -> +fx/10 px; 2 m up -> -20 px
    assert torch.allclose(uv[0, 0], torch.tensor([50.0, 40.0]))
    assert torch.allclose(uv[0, 1], torch.tensor([60.0, 40.0]))
    assert torch.allclose(uv[0, 2], torch.tensor([50.0, 20.0]))
    assert valid[0].tolist() == [True, True, True, False]  # behind the camera
    assert torch.allclose(z[0, :3], torch.tensor([10.0, 10.0, 10.0]))


def test_image_bounds_pixel_centre_convention():
    T, K = forward_camera(fx=100.0, cx=50.0, cy=40.0)
    # u = 50 - 10 y: choose y so that u = -0.49 (inside), -0.51 (outside), 99.49 (inside), 99.51 (outside)
    us = torch.tensor([-0.49, -0.51, 99.49, 99.51])
    pts = torch.stack([torch.full_like(us, 10.0), -(us - 50.0) / 10.0, torch.zeros_like(us)], dim=1)
    _, valid = project_points(pts, T, K, (80, 100))
    assert valid[0].tolist() == [True, False, True, False]


@pytest.mark.parametrize("cam", CAMS)
def test_project_points_real_rig_moving_car(nusc_sample, cam):
    """LiDAR points moved to the keyframe ego frame and projected with cam2keyego land where lidar2cam puts them."""
    meta, pts = nusc_sample
    c = meta["cameras"][cam]
    lidar2ego = torch.tensor(meta["lidar"]["lidar2ego"], dtype=torch.float64)
    p_l = torch.from_numpy(pts[:, :3]).double()
    p_ego = p_l @ lidar2ego[:3, :3].T + lidar2ego[:3, 3]
    K = torch.tensor(c["cam2img"], dtype=torch.float64)[None]
    cam2keyego = torch.tensor(c["cam2keyego"], dtype=torch.float64)[None]
    uv, valid = project_points(p_ego, cam2keyego, K, (900, 1600))
    # independent reference: lidar2cam then the pinhole model
    l2c = torch.tensor(c["lidar2cam"], dtype=torch.float64)
    pc = p_l @ l2c[:3, :3].T + l2c[:3, 3]
    ref = (pc @ K[0].T)
    ref_uv = ref[:, :2] / ref[:, 2:3]
    ref_valid = (pc[:, 2] > 1e-3) & (ref_uv[:, 0] >= -0.5) & (ref_uv[:, 0] < 1599.5) & (ref_uv[:, 1] >= -0.5) & (ref_uv[:, 1] < 899.5)
    assert ref_valid.sum() > 500
    assert torch.equal(valid[0], ref_valid)
    assert (uv[0][ref_valid] - ref_uv[ref_valid]).abs().max() < 1e-3
    # ignoring the ego motion (calibrated cam2ego) moves points noticeably for this moving car
    uv_static, _ = project_points(p_ego, torch.tensor(c["cam2ego"], dtype=torch.float64)[None], K, (900, 1600))
    assert (uv_static[0][ref_valid] - ref_uv[ref_valid]).norm(dim=-1).max() > 1.0


def test_batched_cameras_match_loop(nusc_sample):
    meta, _ = nusc_sample
    T = torch.tensor([meta["cameras"][c]["cam2ego"] for c in CAMS])
    K = torch.tensor([meta["cameras"][c]["cam2img"] for c in CAMS])
    g = torch.Generator().manual_seed(7)
    pts = torch.rand(500, 3, generator=g) * torch.tensor([80.0, 80.0, 6.4]) - torch.tensor([40.0, 40.0, 1.0])
    uv, valid = project_points(pts, T, K, (900, 1600))
    assert 50 < int(valid.sum()) < 6 * 500  # some points seen, some not
    for i in range(6):
        uv1, v1 = project_points(pts, T[i : i + 1], K[i : i + 1], (900, 1600))
        # the mask exactly; pixels where they count (inside the image, in front of the camera) to
        # 1/100 px. Points near the camera plane project to ~1e7 px, where float32 rounding of the
        # batched and single-camera products differs by more than any fixed tolerance.
        assert torch.equal(valid[i], v1[0])
        assert torch.allclose(uv[i][valid[i]], uv1[0][v1[0]], atol=1e-2, rtol=0)
    # batch dimension (B, N, ...)
    uvb, vb = project_points(pts, T.expand(2, 6, 4, 4), K.expand(2, 6, 3, 3), (900, 1600))
    assert uvb.shape == (2, 6, 500, 2) and torch.equal(vb[1], valid)


def test_scale_intrinsics_pixel_centres():
    T, K = forward_camera()
    pts = torch.tensor([[10.0, 1.3, -0.4], [20.0, -2.0, 0.7]])
    uv, _ = project_points(pts, T, K, (80, 100))
    K2 = scale_intrinsics(K, 0.5, 0.25)
    uv2, _ = project_points(pts, T, K2, (20, 50))
    expect = (uv + 0.5) * torch.tensor([0.5, 0.25]) - 0.5
    assert torch.allclose(uv2, expect, atol=1e-5)


def test_pixel_to_grid_sample_edges():
    g = pixel_to_grid_sample(torch.tensor([[-0.5, -0.5], [99.5, 79.5], [49.5, 39.5]]), (80, 100))
    assert torch.allclose(g, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))


def test_pixel_rays_reproject():
    T, K = forward_camera()
    o, d = pixel_rays(T, K, (8, 10))
    t = 7.0
    p = o[0] + t * d[0]
    uv, valid, z = project_points(p, T, K, (8, 10), return_depth=True)
    v, u = torch.meshgrid(torch.arange(8.0), torch.arange(10.0), indexing="ij")
    assert torch.allclose(uv[0], torch.stack([u, v], -1).reshape(-1, 2), atol=1e-4)
    assert torch.allclose(z[0], torch.full((80,), t))


def test_pixel_rays_stay_fp32_under_bf16_autocast(nusc_sample):
    """The renderer builds its rays inside the training step's autocast: the directions must come out
    as in fp32 (autocast would run the einsums in bf16: directions off by ~0.4 %, sample points 40 m
    out off by ~0.3 m)."""
    meta, _ = nusc_sample
    names = ["CAM_FRONT", "CAM_BACK_LEFT"]
    T = torch.tensor([meta["cameras"][c]["cam2ego"] for c in names])
    K = torch.tensor([meta["cameras"][c]["cam2img"] for c in names])
    ref = pixel_rays(T, K, (900, 1600))
    with torch.autocast("cpu", torch.bfloat16):
        got = pixel_rays(T, K, (900, 1600))
    assert got[1].dtype == torch.float32
    assert torch.equal(got[0], ref[0]) and torch.equal(got[1], ref[1])


def test_voxel_centres_and_grid_shape():
    assert grid_shape([-40, -40, -1], [40, 40, 5.4], 0.4) == (200, 200, 16)
    with pytest.raises(ValueError, match="axis z"):
        grid_shape([0, 0, 0], [0.8, 0.8, 0.5], 0.4)
    c = voxel_centres([-40, -40, -1], 0.4, (200, 200, 16))
    assert c.shape == (200, 200, 16, 3)
    assert torch.allclose(c[0, 0, 0], torch.tensor([-39.8, -39.8, -0.8]))
    assert torch.allclose(c[199, 10, 15], torch.tensor([39.8, -35.8, 5.2]))


def test_invert_and_check_rigid(nusc_sample):
    meta, _ = nusc_sample
    T = torch.tensor([meta["cameras"][c]["cam2ego"] for c in CAMS], dtype=torch.float64)
    assert torch.allclose(invert_rigid(T) @ T, torch.eye(4, dtype=torch.float64).expand(6, 4, 4), atol=1e-6)
    check_cam2ego(T)
    bad = T.clone()
    bad[0, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="not a rigid"):
        check_cam2ego(bad)
    nan = T.clone()
    nan[1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        check_cam2ego(nan)
    with pytest.raises(ValueError, match="expected cam2ego"):
        project_points(torch.zeros(3, 3), T[:, :3], torch.eye(3).expand(6, 3, 3), (10, 10))
