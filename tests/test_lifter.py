import numpy as np
import pytest
import torch

from h3o.core.geometry import project_points, scale_intrinsics
from h3o.model.lifter import Lifter, LifterConfig, lift_features, masked_view_mean

# the three ways lift_features reads the features: every camera for every point, the visible pairs
# through grid_sample, the visible pairs as one sparse matrix product
MODES = {"dense": {"sparse": False}, "pairs_grid_sample": {"sparse": True}, "pairs_stencil": {"sparse": True, "stencil": True}}

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]


def rig(meta, n, h, w):
    names = CAMS[:n]
    K = torch.tensor([meta["cameras"][c]["cam2img"] for c in names])
    T = torch.tensor([meta["cameras"][c]["cam2ego"] for c in names])
    return T, scale_intrinsics(K, w / 1600, h / 900)


@pytest.mark.parametrize("n", [1, 6])
@pytest.mark.parametrize("b", [1, 2])
@pytest.mark.parametrize("mode", MODES)
def test_constant_features_give_mean_over_seeing_cameras(nusc_sample, n, b, mode):
    meta, _ = nusc_sample
    h, w, C = 9, 16, 3
    T, K = rig(meta, n, h, w)
    # camera i of batch element j has the constant value 10*j + i + 1 in every channel
    vals = torch.tensor([[10.0 * j + i + 1 for i in range(n)] for j in range(b)])
    feats = vals.view(b, n, 1, 1, 1).expand(b, n, C, h, w).contiguous()
    pts = torch.rand(3000, 3) * torch.tensor([80.0, 80.0, 6.4]) - torch.tensor([40.0, 40.0, 1.0])
    vol, count = lift_features(feats, T.expand(b, n, 4, 4), K.expand(b, n, 3, 3), pts, chunk=1000, **MODES[mode])
    assert vol.shape == (b, C, 3000) and count.shape == (b, 3000)
    # reference: loop over cameras and points
    for j in range(b):
        for p in range(0, 3000, 97):
            seen = []
            for i in range(n):
                _, v = project_points(pts[p : p + 1], T[i : i + 1], K[i : i + 1], (h, w))
                if v.item():
                    seen.append(vals[j, i].item())
            assert count[j, p].item() == len(seen)
            expect = sum(seen) / len(seen) if seen else 0.0
            assert torch.allclose(vol[j, :, p], torch.full((C,), expect), atol=1e-4)
    if n == 6:
        assert (count >= 2).any() and (count == 0).any()


@pytest.mark.parametrize("mode", MODES)
def test_bilinear_sampling_known_value(mode):
    """A feature map equal to its column index u samples to exactly the projected u, one equal to its row
    index v to the projected v."""
    h, w = 8, 12
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[6.0, 0.0, 5.5], [0.0, 6.0, 3.5], [0.0, 0.0, 1.0]])
    u = torch.arange(w, dtype=torch.float32).view(1, 1, 1, 1, w).expand(1, 1, 1, h, w)
    pts = torch.tensor([[10.0, 0.3, 0.1], [5.0, -2.0, 0.5], [8.0, 4.0, -1.0]])
    uv, valid = project_points(pts, T[None], K[None], (h, w))
    v = torch.arange(h, dtype=torch.float32).view(1, 1, 1, h, 1).expand(1, 1, 1, h, w)
    vol, count = lift_features(torch.cat([u, v], 2).contiguous(), T.view(1, 1, 4, 4), K.view(1, 1, 3, 3), pts, **MODES[mode])
    assert valid.all()
    assert torch.allclose(vol[0, 0], uv[0, :, 0].clamp(0, w - 1), atol=1e-4)
    assert torch.allclose(vol[0, 1], uv[0, :, 1].clamp(0, h - 1), atol=1e-4)


@pytest.mark.parametrize("mode,chunk", [("pairs_grid_sample", 0), ("pairs_stencil", 0), ("dense", 0), ("dense", 1000)])
@pytest.mark.parametrize("autocast", [True, False])
def test_bf16_features_are_sampled_at_fp32_positions(nusc_sample, mode, chunk, autocast):
    """bf16 features (the backbone's output under bf16 autocast) are read at the projection's fp32
    pixel positions: a feature map equal to its column index u lifts to the projected u. The sparse
    path tiles B*N maps side by side (x up to 264 here), where bf16 positions were off by 1-2 pixels;
    the chunked dense path writes into buffers that must not be bf16 either."""
    meta, _ = nusc_sample
    b, n, h, w = 2, 6, 12, 22
    T, K = rig(meta, n, h, w)
    T, K = T.expand(b, n, 4, 4), K.expand(b, n, 3, 3)
    u = torch.arange(w, dtype=torch.bfloat16).view(1, 1, 1, 1, w).expand(b, n, 1, h, w).contiguous()  # exact in bf16
    pts = torch.rand(3000, 3) * torch.tensor([80.0, 80.0, 6.4]) - torch.tensor([40.0, 40.0, 1.0])
    with torch.autocast("cpu", torch.bfloat16, enabled=autocast):
        vol, count = lift_features(u, T, K, pts, chunk=chunk, **MODES[mode])
    uv, valid = project_points(pts.expand(b, -1, -1), T, K, (h, w))  # (B, N, P, 2), (B, N, P)
    ucl = uv[..., 0].clamp(0, w - 1)
    expect = (ucl * valid).sum(1) / valid.sum(1).clamp(min=1)  # mean over the seeing cameras: (B, P)
    seen = count > 0
    assert seen.sum() > 1000
    assert vol.dtype == torch.float32
    assert (vol[:, 0][seen] - expect[seen]).abs().max() < 1e-3


@pytest.mark.parametrize("mode", MODES)
def test_float64_features_stay_float64_with_float32_cameras(nusc_sample, mode):
    meta, _ = nusc_sample
    T, K = rig(meta, 6, 9, 16)
    feats = torch.randn(1, 6, 3, 9, 16, dtype=torch.float64)
    pts = torch.rand(2000, 3) * torch.tensor([80.0, 80.0, 6.4]) - torch.tensor([40.0, 40.0, 1.0])
    vol, _ = lift_features(feats, T[None], K[None], pts, chunk=700, **MODES[mode])
    ref, _ = lift_features(feats.float(), T[None], K[None], pts, chunk=700, **MODES[mode])
    assert vol.dtype == torch.float64 and torch.allclose(vol.float(), ref, atol=1e-4)  # ref: fp32 rounding


def test_chunking_is_exact(nusc_sample):
    meta, _ = nusc_sample
    T, K = rig(meta, 6, 9, 16)
    feats = torch.randn(2, 6, 4, 9, 16)
    pts = torch.rand(1000, 3) * 60 - 30
    a = lift_features(feats, T.expand(2, 6, 4, 4), K.expand(2, 6, 3, 3), pts, chunk=0)
    b = lift_features(feats, T.expand(2, 6, 4, 4), K.expand(2, 6, 3, 3), pts, chunk=333)
    assert torch.allclose(a[0], b[0]) and torch.equal(a[1], b[1])


def test_lifter_gradcheck(nusc_sample):
    meta, _ = nusc_sample
    T, K = rig(meta, 2, 5, 7)
    feats = torch.randn(1, 2, 2, 5, 7, dtype=torch.float64, requires_grad=True)
    # points in front of the two front cameras, away from the view borders
    pts = torch.tensor([[8.0, 0.5, 0.5], [6.0, -3.0, 1.0], [10.0, -6.0, 0.0]], dtype=torch.float64)
    f = lambda x: lift_features(x, T.double()[None], K.double()[None], pts)[0]
    assert torch.autograd.gradcheck(f, (feats,))


def test_masked_view_mean_by_hand():
    samples = torch.tensor([[[[1.0, 2.0]], [[3.0, 5.0]]]])  # (B=1, N=2, C=1, P=2)
    valid = torch.tensor([[[True, False], [True, True]]])
    mean, count = masked_view_mean(samples, valid)
    assert torch.allclose(mean, torch.tensor([[[2.0, 5.0]]])) and count.tolist() == [[2.0, 1.0]]


def test_lifter_module_shapes_and_errors(nusc_sample):
    meta, _ = nusc_sample
    T, K = rig(meta, 6, 9, 16)
    lifter = Lifter(LifterConfig(chunk=500, append_count=True), [-4.0, -4.0, -1.0], 0.8, (10, 10, 8))
    assert sum(p.numel() for p in lifter.parameters()) == 0
    vol = lifter(torch.randn(1, 6, 5, 9, 16), T[None], K[None])
    assert vol.shape == (1, 6, 10, 10, 8)
    with pytest.raises(ValueError, match="cam2ego"):
        lifter(torch.randn(1, 6, 5, 9, 16), T[None, :5], K[None, :5])


@pytest.mark.parametrize("b", [1, 2])
@pytest.mark.parametrize("mode", ["pairs_grid_sample", "pairs_stencil"])
@pytest.mark.parametrize("channels_last", [False, True])
def test_sparse_pairs_equal_dense(nusc_sample, b, mode, channels_last):
    """Values and feature gradients of the visible-pair paths against every camera for every point, in
    float64 (so only a wrong term can differ), with the backbone's channels-last maps too."""
    meta, _ = nusc_sample
    T, K = rig(meta, 6, 9, 16)
    feats = torch.randn(b * 6, 5, 9, 16, dtype=torch.float64)
    if channels_last:
        feats = feats.contiguous(memory_format=torch.channels_last)
    feats = feats.view(b, 6, 5, 9, 16).requires_grad_()
    pts = (torch.rand(4000, 3) * torch.tensor([80.0, 80.0, 6.4]) - torch.tensor([40.0, 40.0, 1.0])).double()
    args = (feats, T.double().expand(b, 6, 4, 4), K.double().expand(b, 6, 3, 3), pts)
    dense = lift_features(*args, chunk=1500, sparse=False)
    pairs = lift_features(*args, chunk=1500, **MODES[mode])
    assert (dense[1] >= 2).any() and (dense[1] == 0).any()
    assert torch.allclose(dense[0], pairs[0], atol=1e-10) and torch.equal(dense[1], pairs[1])
    up = torch.randn(dense[0].shape, dtype=torch.float64)
    g_dense, g_pairs = (torch.autograd.grad(out[0], feats, up)[0] for out in (dense, pairs))
    assert g_dense.abs().max() > 1 and torch.allclose(g_dense, g_pairs, atol=1e-10)


@pytest.mark.parametrize("mode", ["pairs_grid_sample", "pairs_stencil"])
def test_sparse_lifter_gradcheck(nusc_sample, mode):
    meta, _ = nusc_sample
    T, K = rig(meta, 2, 5, 7)
    feats = torch.randn(1, 2, 2, 5, 7, dtype=torch.float64, requires_grad=True)
    pts = torch.tensor([[8.0, 0.5, 0.5], [6.0, -3.0, 1.0], [10.0, -6.0, 0.0], [-9.0, 0.0, 0.0]], dtype=torch.float64)
    f = lambda x: lift_features(x, T.double()[None], K.double()[None], pts, **MODES[mode])[0]
    assert torch.autograd.gradcheck(f, (feats,))


def test_the_lifters_sampler_setting(nusc_sample, monkeypatch):
    """'auto' reads through the sparse product on CPU, 'grid_sample' never; a typo names the key."""
    import h3o.model.lifter as lifter_mod
    from h3o.config.load import ConfigError, load_config

    calls = []
    real = lifter_mod.sample_visible_pairs_stencil
    monkeypatch.setattr(lifter_mod, "sample_visible_pairs_stencil", lambda *a: calls.append(1) or real(*a))
    meta, _ = nusc_sample
    T, K = rig(meta, 6, 9, 16)
    for sampler, expect in (("auto", [1]), ("grid_sample", [1]), ("stencil", [1, 1])):
        Lifter(LifterConfig(sampler=sampler), [-4.0, -4.0, -1.0], 0.8, (10, 10, 8))(torch.randn(1, 6, 5, 9, 16), T[None], K[None])
        assert calls == expect, sampler
    with pytest.raises(ConfigError, match=r"model\.lifter\.sampler must be one of"):
        load_config(["conf/synthetic.yaml"], ["model.lifter.sampler=stencl"])


def test_append_count_is_the_fraction_of_cameras_seeing_each_voxel():
    """Two cameras at the ego origin, A looking along +x and B along -x (9x16 images, f = 4 px):
    values by hand at three voxels, and over the whole grid against a numpy projection."""
    A = torch.eye(4)
    A[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera z -> ego +x
    B = A.clone()
    B[:3, :3] = torch.diag(torch.tensor([-1.0, -1.0, 1.0])) @ A[:3, :3]  # turned half-way round z
    K = torch.tensor([[4.0, 0.0, 7.5], [0.0, 4.0, 4.0], [0.0, 0.0, 1.0]])
    lifter = Lifter(LifterConfig(append_count=True), [-4.0, -4.0, -1.0], 0.8, (10, 10, 4))
    feats = torch.randn(1, 2, 3, 9, 16)

    def count(cams):
        vol = lifter(feats, torch.stack(cams)[None], K.expand(1, 2, 3, 3))
        assert vol.shape == (1, 4, 10, 10, 4)
        return vol[0, 3]

    c = count([A, B])
    # voxel centres x, y = -3.6 + 0.8 i, z = -0.6 + 0.8 k: (3.6, 0.4, 0.2) is at camera-A (u, v, z) =
    # (7.06, 3.78, 3.6), inside the image, and behind B; (-3.6, 0.4, 0.2) the mirror case;
    # (0.4, 3.6, 0.2) projects to u = -28.5 in A and lies behind B
    assert c[9, 5, 1] == 0.5 and c[0, 5, 1] == 0.5 and c[5, 9, 1] == 0.0
    assert count([A, A])[9, 5, 1] == 1.0
    P = lifter.points.numpy()
    seen = np.zeros(len(P))
    for T in (A, B):
        R, t = T[:3, :3].numpy(), T[:3, 3].numpy()
        pc = (P - t) @ R  # R^T (p - t), row-wise
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = 4.0 * pc[:, 0] / z + 7.5, 4.0 * pc[:, 1] / z + 4.0
        seen += (z > 1e-3) & (u >= -0.5) & (u < 15.5) & (v >= -0.5) & (v < 8.5)
    assert 0 < (seen > 0).sum() < len(P)
    assert np.array_equal(c.reshape(-1).numpy(), seen / 2)
