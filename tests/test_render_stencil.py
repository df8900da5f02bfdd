"""The renderer's stencil sampler (``sample_stencil``): trilinear reads equal to F.grid_sample's
(border padding, align_corners=False) in values and gradients, and the renderer's losses equal with
either sampler."""

import pytest
import torch
import torch.nn.functional as F

from h3o.model.heads import AuxConfig, build_heads
from h3o.model.renderer import RendererConfig, VolumeRenderer
from h3o.model.sampling import _stencil_transpose_product, batch_entries, sample_stencil, trilinear_stencil, volume_table

RMIN, RMAX, VOX = [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4  # 40 x 40 x 10 voxels


def reference(volume, grid):
    """F.grid_sample itself, (1, C, X, Y, Z), (1, P, 3) -> (1, P, C)."""
    out = F.grid_sample(volume, grid.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border", align_corners=False)
    return out.view(1, volume.shape[1], -1).transpose(1, 2)


def points(n, dtype=torch.float32, seed=0):
    """Normalised points inside the box, on each of its six faces, beyond it, and at voxel centres."""
    g = torch.Generator().manual_seed(seed)
    inside = torch.rand(n, 3, generator=g, dtype=dtype) * 2 - 1
    faces = torch.rand(6, n // 6, 3, generator=g, dtype=dtype) * 2 - 1
    for f in range(6):
        faces[f, :, f // 2] = -1.0 if f % 2 == 0 else 1.0
    outside = torch.rand(n, 3, generator=g, dtype=dtype) * 5 - 2.5
    return torch.cat([inside, faces.reshape(-1, 3), outside])[None]


@pytest.mark.parametrize("C", [1, 5])
def test_stencil_equals_grid_sample_inside_on_faces_and_outside(C):
    g = torch.Generator().manual_seed(C)
    vol = torch.randn(1, C, 7, 6, 4, generator=g).contiguous(memory_format=torch.channels_last_3d)
    grid = points(600)
    # voxel centres and the outermost centres exactly: (i + 0.5) / n * 2 - 1 per axis, (z, y, x) order
    centres = torch.tensor([[(0.5 / 4) * 2 - 1, (0.5 / 6) * 2 - 1, (6.5 / 7) * 2 - 1], [(3.5 / 4) * 2 - 1, (2.5 / 6) * 2 - 1, (3.5 / 7) * 2 - 1]])
    grid = torch.cat([grid, centres[None]], 1)
    out = sample_stencil(vol, grid)
    assert out.shape == (1, grid.shape[1], C) and out.dtype == torch.float32
    assert torch.allclose(out, reference(vol, grid), atol=1e-6, rtol=0)
    # at a voxel centre the value is the voxel's: volume index (x, y, z) = (6, 0, 0) and (3, 2, 3)
    assert torch.allclose(out[0, -2], vol[0, :, 6, 0, 0], atol=1e-6) and torch.allclose(out[0, -1], vol[0, :, 3, 2, 3], atol=1e-6)
    # a volume in the default (contiguous) layout reads the same
    assert torch.allclose(sample_stencil(vol.contiguous(), grid), out, atol=1e-7, rtol=0)


@pytest.mark.parametrize("C", [1, 5])
def test_stencil_volume_gradient_equals_grid_sample(C):
    g = torch.Generator().manual_seed(10 + C)
    vol = torch.randn(1, C, 7, 6, 4, generator=g, requires_grad=True)
    grid = points(600, seed=1)
    w = torch.randn(1, grid.shape[1], C, generator=g)
    (ga,) = torch.autograd.grad((sample_stencil(vol, grid) * w).sum(), vol)
    (gb,) = torch.autograd.grad((reference(vol, grid) * w).sum(), vol)
    assert torch.allclose(ga, gb, atol=1e-5, rtol=0)


@pytest.mark.parametrize("C", [1, 3])
def test_stencil_gradcheck_float64(C):
    """Values and the gradients of both the volume and the points (away from the kinks: the points'
    gradient jumps where a coordinate crosses a voxel centre or the border, as grid_sample's does)."""
    g = torch.Generator().manual_seed(20 + C)
    vol = torch.randn(1, C, 4, 3, 5, generator=g, dtype=torch.float64, requires_grad=True)
    grid = (torch.rand(1, 25, 3, generator=g, dtype=torch.float64) * 2.4 - 1.2).requires_grad_(True)
    assert torch.autograd.gradcheck(sample_stencil, (vol, grid))
    # the points' gradient equals grid_sample's too
    w = torch.randn(1, 25, C, generator=g, dtype=torch.float64)
    ga = torch.autograd.grad((sample_stencil(vol, grid) * w).sum(), grid)[0]
    gb = torch.autograd.grad((reference(vol, grid) * w).sum(), grid)[0]
    assert torch.allclose(ga, gb, atol=1e-10)


def test_stencil_corners_stay_inside_and_weights_sum_to_one():
    grid = torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, -1.0], [3.0, -7.0, 0.2], [float("nan"), 0.0, float("inf")]])
    index, weight = trilinear_stencil(grid, (7, 6, 4))
    assert index.shape == (8, 4) and index.dtype == torch.int32
    assert int(index.min()) >= 0 and int(index.max()) < 7 * 6 * 4
    assert torch.allclose(weight[:, :3].sum(0), torch.ones(3))
    # the upper face: every corner is the last voxel (x, y, z) = (6, 5, 3), its weight 1
    assert set(index[:, 0].tolist()) == {(6 * 6 + 5) * 4 + 3}


def test_transpose_product_scipy_equals_index_add():
    g = torch.Generator().manual_seed(3)
    index, weight = trilinear_stencil(torch.rand(300, 3, generator=g) * 2 - 1, (5, 4, 3))
    grad = torch.randn(300, 6, generator=g)
    rows_index, rows_weight = index.t().contiguous(), weight.t().contiguous()
    a = _stencil_transpose_product(rows_index, rows_weight, grad, 60, use_scipy=True)
    b = _stencil_transpose_product(rows_index, rows_weight, grad, 60, use_scipy=False)
    assert a.shape == (60, 6) and torch.allclose(a, b, atol=1e-5)


def test_volume_table_rows_and_batch_entries_gradient_layout():
    vol = torch.randn(2, 3, 4, 5, 6).contiguous(memory_format=torch.channels_last_3d).requires_grad_(True)
    a, b = batch_entries(vol)
    assert torch.equal(a, vol[:1]) and torch.equal(b, vol[1:])
    table = volume_table(b)
    assert table.shape == (120, 3) and torch.equal(table[(2 * 5 + 3) * 6 + 4], vol[1, :, 2, 3, 4])
    assert table.data_ptr() == b.data_ptr()  # a view: no copy for a channels-last volume
    w = torch.randn(120, 3)
    (g,) = torch.autograd.grad((table * w).sum(), vol)
    assert g.is_contiguous(memory_format=torch.channels_last_3d)
    assert torch.equal(g[0], torch.zeros_like(g[0])) and torch.equal(g[1].permute(1, 2, 3, 0).reshape(120, 3), w)


def make_renderer(sampler, **cfg):
    torch.manual_seed(0)  # the same weights for both samplers
    heads = build_heads(AuxConfig(), 4, 5)
    cfg.setdefault("beyond_grid", "supervise")  # every labelled pixel casts a ray (the samplers are compared here)
    rc = RendererConfig(jitter=False, checkpoint=False, near=0.0, sampler=sampler, rays_per_sample=0, ray_chunk=7, **cfg)
    return VolumeRenderer(rc, heads, 4, RMIN, RMAX, VOX)


def random_batch(B=2, N=2):
    g = torch.Generator().manual_seed(5)
    T = torch.eye(4).repeat(B, N, 1, 1)
    T[..., :3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:, 1, :3, :3] = T[:, 1, :3, :3] @ torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    T[..., :3, 3] = torch.rand(B, N, 3, generator=g) * 2 - 1
    K = torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]]).expand(B, N, 3, 3).clone()
    depth = torch.rand(B, N, 5, 5, generator=g) * 8
    depth[depth < 1.0] = 0.0  # some pixels without a LiDAR label
    return {
        "cam2ego": T, "label_intrinsics": K, "depth": depth,
        "semantics": torch.randint(0, 5, (B, N, 5, 5), generator=g),
        "normals": F.normalize(torch.randn(B, N, 3, 5, 5, generator=g), dim=2),
    }


def render_and_grad(sampler, feats, batch, amp=False):
    """Losses, the features' gradient and the parameters' gradient of one all-heads step."""
    r = make_renderer(sampler).train()
    f = feats.clone().requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        losses, info = r(f, batch, class_weights=torch.rand(5, generator=torch.Generator().manual_seed(7)) + 0.5)
    sum(losses.values()).backward()
    assert info["num_rays"] == 100 and set(losses) == {"depth", "semantics", "normals", "distortion"}
    assert all(v.dtype == torch.float32 for v in losses.values())
    return {k: v.item() for k, v in losses.items()}, f.grad.float(), torch.cat([p.grad.flatten() for p in r.parameters()])


def test_renderer_losses_and_gradients_equal_with_either_sampler():
    """The same rays, samples and losses: the stencil sampler only changes how the volumes are read.
    In fp32 the losses and every gradient agree to float rounding. Under bf16 autocast both are
    within bf16 rounding of fp32, the stencil no further (it accumulates the volumes' gradients over
    the chunks in fp32; grid_sample's reach the bf16 volume chunk by chunk)."""
    batch = random_batch()
    feats = (torch.randn(2, 4, 40, 40, 10, generator=torch.Generator().manual_seed(6)) * 0.5).contiguous(memory_format=torch.channels_last_3d)
    ref = render_and_grad("grid_sample", feats, batch)
    new = render_and_grad("stencil", feats, batch)
    for k in ref[0]:
        assert abs(new[0][k] - ref[0][k]) <= 1e-5 * max(1.0, abs(ref[0][k])), (k, new[0][k], ref[0][k])
    for a, b in zip(new[1:], ref[1:]):
        assert (a - b).norm() <= 1e-5 * b.norm()
    low = {s: render_and_grad(s, feats, batch, amp=True) for s in ("grid_sample", "stencil")}
    err = {s: [(a - b).norm() / b.norm() for a, b in zip(low[s][1:], ref[1:])] for s in low}
    for k in ref[0]:
        assert abs(low["stencil"][0][k] - ref[0][k]) <= 2e-3 * max(1.0, abs(ref[0][k])), k
    for e_new, e_old in zip(err["stencil"], err["grid_sample"]):
        assert e_new <= 1.1 * e_old + 1e-3, (e_new, e_old)


def test_render_maps_equal_with_either_sampler():
    batch = random_batch(B=1)
    feats = torch.randn(1, 4, 40, 40, 10, generator=torch.Generator().manual_seed(8)) * 0.5
    maps = {s: make_renderer(s).eval().render_maps(feats, batch["cam2ego"], batch["label_intrinsics"], (5, 5)) for s in ("grid_sample", "stencil")}
    for name in maps["stencil"]:
        assert torch.allclose(maps["stencil"][name], maps["grid_sample"][name], atol=1e-5), name


def test_sampler_choice_is_checked():
    with pytest.raises(ValueError, match="sampler"):
        make_renderer("nearest")
    r = make_renderer("auto")
    assert r._uses_stencil(torch.device("cpu")) and not r._uses_stencil(torch.device("cuda"))
    assert not make_renderer("grid_sample")._uses_stencil(torch.device("cpu"))


@pytest.mark.parametrize("sampler", ["grid_sample", "stencil"])
def test_no_kept_sample_and_non_finite_features(sampler):
    """A chunk where no sample reaches min_weight (an empty volume) composites zeros, and non-finite
    features give non-finite losses (the training step's check reports them) rather than an error."""
    batch = random_batch(B=1)
    r = make_renderer(sampler).train()
    with torch.no_grad():
        r.density_head.weight.zero_()
        r.density_head.bias.fill_(-30.0)  # softplus(-30): no light absorbed, every weight ~0
    losses, info = r(torch.zeros(1, 4, 40, 40, 10), batch)
    assert info["num_rays"] == 50 and all(torch.isfinite(v) for v in losses.values())
    bad = torch.zeros(1, 4, 40, 40, 10)
    bad[0, :, 20] = float("nan")
    losses, _ = r(bad, batch)
    assert not all(torch.isfinite(v) for v in losses.values())


def test_stencil_with_chunk_checkpointing_equals_without():
    """``renderer.checkpoint`` (recompute each chunk in the backward pass, the paper setting's memory
    bound) gives the same losses and gradients with the stencil sampler."""
    batch = random_batch()
    feats = (torch.randn(2, 4, 40, 40, 10, generator=torch.Generator().manual_seed(9)) * 0.5).contiguous(memory_format=torch.channels_last_3d)
    plain = render_and_grad("stencil", feats, batch)
    r = make_renderer("stencil").train()
    r.cfg.checkpoint = True
    f = feats.clone().requires_grad_(True)
    losses, _ = r(f, batch, class_weights=torch.rand(5, generator=torch.Generator().manual_seed(7)) + 0.5)
    sum(losses.values()).backward()
    for k, v in plain[0].items():
        assert abs(losses[k].item() - v) <= 1e-6 * max(1.0, abs(v)), k
    assert torch.allclose(f.grad, plain[1], atol=1e-7, rtol=1e-5)
