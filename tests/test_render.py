import math

import pytest
import torch

from h3o.model.heads import AuxConfig, build_heads
from h3o.model.heads.normals import NormalHeadConfig
from h3o.model.raymarch import (
    composite,
    distortion_loss,
    fixed_step_samples,
    points_to_grid_coords,
    ray_box_intersect,
    ray_points,
    rays_to_grid_coords,
    render_weights,
)
from h3o.model.renderer import RendererConfig, VolumeRenderer
from h3o.model.sampling import sample_grid, sample_stencil, snap_to_voxel_centres

RMIN, RMAX, VOX = [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4  # 40 x 40 x 10 voxels


def forward_camera(B=1, N=1):
    """Camera at the origin looking along ego +x; 5x5 label image with the centre pixel on the axis."""
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]])
    return T.expand(B, N, 4, 4).clone(), K.expand(B, N, 3, 3).clone()


def test_wall_depth_within_half_step_discrete():
    """A wall of huge density starting exactly at a sample boundary d renders depth d + step/2."""
    step, M = 0.2, 100
    t = (torch.arange(M) + 0.5) * step
    d = 37 * step
    tau = torch.where(t > d, 1e4, 0.0)[None]
    w, t_end = render_weights(tau, torch.full((1, M), step))
    depth = (w * t).sum()
    assert abs(depth.item() - d) <= step / 2 + 1e-5
    assert t_end.item() < 1e-6


def test_constant_density_analytic_depth():
    """Constant tau along [0, L]: discrete sum equals its closed form, and approaches the integral."""
    tau, L = 0.3, 20.0
    for step in (0.4, 0.01):
        M = int(round(L / step))
        t = (torch.arange(M, dtype=torch.float64) + 0.5) * step
        w, t_end = render_weights(torch.full((1, M), tau, dtype=torch.float64), torch.full((1, M), step, dtype=torch.float64))
        depth = (w * t).sum().item()
        a = math.exp(-tau * step)
        i = torch.arange(M, dtype=torch.float64)
        closed = ((a**i) * (1 - a) * (i + 0.5) * step).sum().item()
        assert abs(depth - closed) < 1e-9
        integral = 1 / tau - math.exp(-tau * L) * (L + 1 / tau)
        assert abs(depth - integral) < 0.06 * step + 1e-6
        assert abs(t_end.item() - math.exp(-tau * L)) < 1e-9


def test_weights_sum_to_one_minus_transmittance():
    tau = torch.rand(7, 50) * 3
    delta = torch.rand(7, 50) * 0.3
    w, t_end = render_weights(tau, delta)
    assert torch.allclose(w.sum(-1), 1 - t_end, atol=1e-6)
    assert (w >= 0).all()


def test_distortion_loss_matches_quadratic_definition():
    w = torch.rand(4, 30, dtype=torch.float64)
    t = torch.cumsum(torch.rand(4, 30, dtype=torch.float64), -1)
    delta = torch.rand(4, 30, dtype=torch.float64) * 0.5
    ref = (w[:, :, None] * w[:, None, :] * (t[:, :, None] - t[:, None, :]).abs()).sum((1, 2)) + (w**2 * delta).sum(-1) / 3
    assert torch.allclose(distortion_loss(w, t, delta), ref)


def test_rendering_gradcheck():
    tau = torch.rand(3, 12, dtype=torch.float64, requires_grad=True)
    delta = torch.rand(3, 12, dtype=torch.float64) * 0.5
    vals = torch.randn(3, 12, 4, dtype=torch.float64, requires_grad=True)
    t = torch.cumsum(torch.rand(3, 12, dtype=torch.float64), -1)

    def f(tau, vals):
        w, t_end = render_weights(tau, delta)
        return composite(w, vals), distortion_loss(w, t, delta), t_end

    assert torch.autograd.gradcheck(f, (tau, vals))


def test_trilinear_sampling_at_ego_points_and_gradcheck():
    X, Y, Z = 40, 40, 10
    ii = torch.arange(X, dtype=torch.float64).view(X, 1, 1).expand(X, Y, Z)
    vol = (2.0 * ii + 1.0)[None, None]  # linear in x: value 2 i + 1 at voxel centre i
    pts = torch.tensor([[[-8.0 + 0.4 * 10.5, 0.1, 0.3], [-8.0 + 0.4 * 20.25, -3.0, 1.1]]], dtype=torch.float64)  # centre-index 19.75
    out = sample_grid(vol, points_to_grid_coords(pts, RMIN, RMAX))
    assert torch.allclose(out[0, :, 0], torch.tensor([21.0, 40.5], dtype=torch.float64))
    v = torch.randn(1, 2, 4, 4, 3, dtype=torch.float64, requires_grad=True)
    p = (torch.rand(1, 5, 3, dtype=torch.float64) * 0.8 - 0.4).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v, p: sample_grid(v, points_to_grid_coords(p, [-1, -1, -0.6], [1, 1, 0.6])), (v, p))


def test_ray_box_intersect():
    o = torch.tensor([[0.0, 0.0, 0.0], [-20.0, 0.0, 0.0], [-20.0, 30.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    tn, tf = ray_box_intersect(o, d, RMIN, RMAX)
    assert torch.allclose(tn[:2], torch.tensor([0.0, 6.0])) and torch.allclose(tf[:2], torch.tensor([8.0, 14.0]))
    assert tf[2] <= tn[2]  # misses
    t, delta, valid = fixed_step_samples(tn[:1], tf[:1], torch.tensor([0.5]), 20)
    assert valid.sum() == 16 and torch.allclose(t[0, :2], torch.tensor([0.25, 0.75]))


def make_renderer(heads_cfg: AuxConfig, C=4, K=5, step_ratio=0.5, interpolation="trilinear"):
    heads = build_heads(heads_cfg, C, K)
    cfg = RendererConfig(step_ratio=step_ratio, jitter=False, checkpoint=False, near=0.0, interpolation=interpolation)
    r = VolumeRenderer(cfg, heads, C, RMIN, RMAX, VOX)
    return r.eval()


def set_density(r: VolumeRenderer, field: torch.Tensor):
    """Make the density head output softplus^-1(field) exactly (feature channel 0 carries it)."""
    with torch.no_grad():
        r.density_head.weight.zero_()
        r.density_head.weight[0, 0] = 1.0
        r.density_head.bias.zero_()
    inv = torch.where(field > 20, field, torch.log(torch.expm1(field.clamp(min=1e-6))))
    return inv - r.cfg.density_shift


def labels(B=1, N=1, depth=1.0):
    return {
        "depth": torch.full((B, N, 5, 5), depth),
        "semantics": torch.zeros(B, N, 5, 5, dtype=torch.long),
        "normals": torch.nn.functional.normalize(torch.ones(B, N, 3, 5, 5), dim=2),
    }


def test_renderer_wall_depth_known_answer():
    """Voxels with x index >= 30 (x >= 4.0 m) are dense: the axis pixel renders depth 3.9 m exactly."""
    r = make_renderer(AuxConfig(semantics=None, normals=None))
    X, Y, Z = 40, 40, 10
    dens = torch.zeros(X, Y, Z)
    dens[30:] = 1e4
    feats = torch.zeros(1, 4, X, Y, Z)
    feats[0, 0] = set_density(r, dens)
    T, K = forward_camera()
    maps = r.render_maps(feats, T, K, (5, 5))
    depth = maps["depth"][0, 0, 2, 2, 0].item()
    # the trilinear density rises from 0 at the last empty voxel's centre (3.8 m) to 1e4 at the first
    # dense one's (4.2 m); the samples sit at step centres (0.1, 0.3, ... m, step 0.2): the one at
    # 3.7 m sees density 0, the one at 3.9 m 2500 /m, so tau * step = 500 absorbs the whole ray there
    assert depth == pytest.approx(3.9, abs=1e-5)


def test_renderer_wall_depth_nearest_known_answer():
    """The same wall read voxel by voxel (interpolation: nearest): the samples at 3.7 and 3.9 m lie in
    the empty voxel 29 (3.6-4.0 m), the one at 4.1 m in the dense voxel 30, which absorbs the ray
    there: depth 4.1 m, the first sample inside the wall, where trilinear reads stop it at 3.9 m."""
    r = make_renderer(AuxConfig(semantics=None, normals=None), interpolation="nearest")
    dens = torch.zeros(40, 40, 10)
    dens[30:] = 1e4
    feats = torch.zeros(1, 4, 40, 40, 10)
    feats[0, 0] = set_density(r, dens)
    T, K = forward_camera()
    depth = r.render_maps(feats, T, K, (5, 5))["depth"][0, 0, 2, 2, 0].item()
    assert depth == pytest.approx(4.1, abs=1e-5)


@pytest.mark.parametrize("size", [(40, 40, 10), (7, 5, 3)])
def test_snapped_reads_return_the_voxel_each_point_lies_in(size):
    """After snap_to_voxel_centres both samplers return the value of the voxel holding each ego point
    (index floor((p - range_min) / voxel), clamped to the grid for points outside it), in value and in
    the gradient, which reaches that voxel only."""
    torch.manual_seed(0)
    X, Y, Z = size
    lo = torch.tensor([-2.0, -1.0, -0.5], dtype=torch.float64)
    vox = 0.25
    hi = lo + vox * torch.tensor([X, Y, Z], dtype=torch.float64)
    vol = torch.randn(1, 3, X, Y, Z, dtype=torch.float64, requires_grad=True)
    pts = lo + (torch.rand(200, 3, dtype=torch.float64) * 1.2 - 0.1) * (hi - lo)  # some outside the grid
    idx = torch.floor((pts - lo) / vox).long()
    idx = torch.minimum(idx.clamp_min(0), torch.tensor([X - 1, Y - 1, Z - 1]))
    want = vol[0][:, idx[:, 0], idx[:, 1], idx[:, 2]].t()
    g = snap_to_voxel_centres(points_to_grid_coords(pts, lo.tolist(), hi.tolist()), size)
    for read in (sample_grid, sample_stencil):
        got = read(vol, g[None])[0]
        assert torch.allclose(got, want, atol=1e-9)
        (grad,) = torch.autograd.grad(got.sum(), vol)
        count = torch.zeros(X, Y, Z, dtype=torch.float64).index_put_((idx[:, 0], idx[:, 1], idx[:, 2]), torch.ones(200, dtype=torch.float64), accumulate=True)
        assert torch.allclose(grad[0], count.expand(3, X, Y, Z), atol=1e-9)


def crop_gradcheck(renderer, batch, idx, names) -> bool:
    """float64 gradcheck of the renderer's losses ``names`` with respect to the crop ``idx`` of a random
    (1, 4, 40, 40, 10) feature volume (the rest held fixed), so the check stays small."""
    small = torch.randn(1, 4, 40, 40, 10, dtype=torch.float64) * 0.1
    crop = small[idx].clone().requires_grad_(True)

    def f(c):
        full = small.clone()
        full[idx] = c
        lo, _ = renderer(full, batch)
        return tuple(lo[n] for n in names)

    return torch.autograd.gradcheck(f, (crop,), eps=1e-6, atol=1e-4, nondet_tol=1e-7)


def test_nearest_rendering_gradcheck():
    """float64 gradcheck of the rendered depth and distortion losses with respect to the density
    volume under nearest-voxel reads (the volume's values enter linearly through each read)."""
    r = make_renderer(AuxConfig(semantics=None, normals=None), interpolation="nearest").double().train()
    r.cfg.rays_per_sample = 0
    T, K = forward_camera()
    depth = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
    depth[0, 0, 2, 2] = 3.0
    batch = {"cam2ego": T.double(), "label_intrinsics": K.double(), "depth": depth}
    idx = (slice(None), slice(0, 1), slice(18, 30), slice(19, 21), slice(4, 6))
    assert crop_gradcheck(r, batch, idx, ("depth", "distortion"))


def test_interpolation_is_checked():
    with pytest.raises(ValueError, match="interpolation"):
        make_renderer(AuxConfig(semantics=None, normals=None), interpolation="cubic")


@pytest.mark.parametrize("free_rays", [False, True])
def test_renderer_constant_density_expected_depth(free_rays):
    """Constant density: the closed-form expected depth; with free-space rays the light that leaves the
    grid (exp(-tau L)) adds the background depth L, where the ray leaves the grid."""
    from h3o.model.heads.depth import DepthHeadConfig

    r = make_renderer(AuxConfig(depth=DepthHeadConfig(free_rays=free_rays), semantics=None, normals=None))
    tau = 0.25
    feats = torch.zeros(1, 4, 40, 40, 10)
    feats[0, 0] = set_density(r, torch.full((40, 40, 10), tau))
    T, K = forward_camera()
    depth = r.render_maps(feats, T, K, (5, 5))["depth"][0, 0, 2, 2, 0].item()
    L = 8.0  # the axis ray leaves the grid at x = 8
    step = 0.2
    a = math.exp(-tau * step)
    closed = sum(a**i * (1 - a) * (i + 0.5) * step for i in range(int(L / step)))
    if free_rays:
        closed += a ** int(L / step) * L
    assert abs(depth - closed) < 1e-3


def test_renderer_constant_normal_field():
    r = make_renderer(AuxConfig(depth=None, semantics=None, normals=NormalHeadConfig(top_k=4)))
    n_ego = torch.nn.functional.normalize(torch.tensor([-1.0, 0.5, 0.2]), dim=0)
    mlp = r.heads["normals"].mlp
    with torch.no_grad():
        for m in mlp:
            if isinstance(m, torch.nn.Linear):
                m.weight.zero_()
                m.bias.zero_()
        mlp[0].bias.fill_(1.0)
        mlp[2].bias.copy_(n_ego)
    feats = torch.zeros(1, 4, 40, 40, 10)
    feats[0, 0] = set_density(r, torch.full((40, 40, 10), 0.5))
    T, K = forward_camera()
    n = r.render_maps(feats, T, K, (5, 5))["normals"][0, 0].reshape(-1, 3)
    n_cam = T[0, 0, :3, :3].T @ n_ego
    assert torch.allclose(n, n_cam.expand_as(n), atol=1e-5)


@pytest.mark.parametrize("ratio", [0.5, 1.0, 2.0])
def test_renderer_losses_and_gradcheck(ratio):
    """Losses at every ablation step; the float64 gradcheck (slow) at the paper's step only."""
    r = make_renderer(AuxConfig(), step_ratio=ratio).double().train()
    r.cfg.rays_per_sample = 0
    feats = (torch.randn(1, 4, 40, 40, 10, dtype=torch.float64) * 0.1).requires_grad_(True)
    T, K = forward_camera()
    batch = {"cam2ego": T.double(), "label_intrinsics": K.double(), **labels(depth=3.0)}
    batch["normals"] = batch["normals"].double()
    batch["depth"] = batch["depth"].double()
    losses, info = r(feats, batch)
    assert set(losses) == {"depth", "semantics", "normals", "distortion"}
    assert info["num_rays"] == 25
    assert all(torch.isfinite(v) for v in losses.values())
    if ratio != 0.5:
        return
    # gradient of the rendered depth w.r.t. the volume, in float64 on a small crop of rays
    batch_small = dict(batch)
    for k in ("depth", "semantics", "normals"):
        m = torch.zeros_like(batch[k]) if k != "semantics" else torch.full_like(batch[k], 255)
        sl = (0, 0, slice(None), 2, 2) if k == "normals" else (0, 0, 2, 2)
        m[sl] = batch[k][sl]
        batch_small[k] = m
    idx = (slice(None), slice(0, 2), slice(18, 28), slice(18, 22), slice(3, 7))
    assert crop_gradcheck(r, batch_small, idx, ("depth", "semantics", "normals", "distortion"))


def test_label_shape_mismatch_is_reported():
    r = make_renderer(AuxConfig())
    T, K = forward_camera()
    batch = {"cam2ego": T, "label_intrinsics": K, **labels()}
    batch["semantics"] = torch.zeros(1, 1, 4, 5, dtype=torch.long)
    with pytest.raises(ValueError, match="semantics"):
        r(torch.zeros(1, 4, 40, 40, 10), batch)


def test_sample_grid_split_over_threads_matches_plain():
    """The CPU path that splits many points over threads gives the plain grid_sample's values and gradients."""
    from h3o.model.sampling import sample_grid

    vol = torch.randn(1, 3, 20, 20, 8, dtype=torch.float64, requires_grad=True)
    grid = torch.rand(1, 70001, 3, dtype=torch.float64) * 2 - 1
    torch.set_num_threads(2)
    a = sample_grid(vol, grid)
    ga, = torch.autograd.grad(a.square().sum(), vol)
    plain = torch.nn.functional.grid_sample(vol, grid.view(1, -1, 1, 1, 3), padding_mode="border", align_corners=False)
    b = plain.view(1, 3, -1).transpose(1, 2)
    gb, = torch.autograd.grad(b.square().sum(), vol)
    assert torch.allclose(a, b) and torch.allclose(ga, gb)


def test_min_weight_skips_only_negligible_samples():
    r_exact = make_renderer(AuxConfig(depth=None, normals=None))
    r_fast = make_renderer(AuxConfig(depth=None, normals=None))
    r_fast.load_state_dict(r_exact.state_dict())
    r_exact.cfg.min_weight, r_fast.cfg.min_weight = 0.0, 1e-4
    feats = torch.randn(1, 4, 40, 40, 10) * 0.5
    feats[0, 0] += 1.0
    T, K = forward_camera()
    a = r_exact.render_maps(feats, T, K, (5, 5))["semantics"]
    b = r_fast.render_maps(feats, T, K, (5, 5))["semantics"]
    scale = a.abs().max()
    assert (a - b).abs().max() <= 1e-3 * scale


def test_ray_grid_coords_equal_points_grid_coords():
    """The renderer's per-ray affine form ``o_g + t d_g`` equals mapping every point ``o + t d``."""
    g = torch.Generator().manual_seed(0)
    o = torch.randn(7, 3, generator=g, dtype=torch.float64)
    d = torch.randn(7, 3, generator=g, dtype=torch.float64)
    t = torch.rand(7, 11, generator=g, dtype=torch.float64) * 20
    pts = o[:, None, :] + t[..., None] * d[:, None, :]
    ref = points_to_grid_coords(pts, RMIN, RMAX)
    assert torch.allclose(ray_points(*rays_to_grid_coords(o, d, RMIN, RMAX), t), ref, atol=1e-12)
    # the box's corners map to -1 / +1 in (z, y, x) order
    corners = points_to_grid_coords(torch.tensor([RMIN, RMAX], dtype=torch.float64), RMIN, RMAX)
    assert corners.tolist() == [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def test_render_weights_stay_fp32_under_bf16_autocast():
    """bf16 densities in, fp32 weights out under autocast: equal to the fp32 computation on the same
    (bf16-representable) values, whereas a bf16 cumulative sum would be off by far more."""
    g = torch.Generator().manual_seed(0)
    tau = (torch.rand(64, 150, generator=g) * 0.5).bfloat16()
    delta = torch.full((64, 150), 0.2).bfloat16()
    ref_w, ref_t = render_weights(tau.float(), delta.float())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        w, t_end = render_weights(tau, delta)
    assert w.dtype == torch.float32 and t_end.dtype == torch.float32
    assert torch.equal(w, ref_w) and torch.equal(t_end, ref_t)
    bf16_cum = torch.cumsum(tau * delta, dim=-1)  # what bf16 throughout would have used
    assert (bf16_cum.float() - torch.cumsum(tau.float() * delta.float(), -1)).abs().max() > 1e-2


def test_renderer_losses_fp32_and_close_under_bf16_autocast():
    """All heads under CPU bf16 autocast: fp32 loss terms within 0.5 % of the fp32 ones."""
    r = make_renderer(AuxConfig())
    r.cfg.rays_per_sample = 0
    feats = torch.randn(1, 4, 40, 40, 10, generator=torch.Generator().manual_seed(1)) * 0.5
    T, K = forward_camera()
    batch = {"cam2ego": T, "label_intrinsics": K, **labels(depth=3.0)}
    with torch.no_grad():
        ref, _ = r(feats, batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low, info = r(feats, batch)
    assert info["num_rays"] == 25 and set(low) == set(ref)
    for k in ref:
        assert low[k].dtype == torch.float32, k
        # measured at most 0.09 % on an AVX2 CPU (AMD EPYC); the guard exists for errors above that
        assert abs(low[k].item() - ref[k].item()) <= 0.005 * abs(ref[k].item()) + 1e-6, (k, low[k], ref[k])


def test_render_maps_are_in_pixel_order():
    """render_maps casts its rays in length order and puts the results back: equal to rendering each
    camera alone and to a renderer whose chunks hold one ray each."""
    r = make_renderer(AuxConfig())
    feats = torch.randn(1, 4, 40, 40, 10, generator=torch.Generator().manual_seed(2)) * 0.5
    T, K = forward_camera(N=2)
    T[0, 1, :3, :3] = T[0, 1, :3, :3] @ torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    both = r.render_maps(feats, T, K, (5, 5))
    r.cfg.ray_chunk = 1
    for n in range(2):
        one = r.render_maps(feats, T[:, n : n + 1], K[:, n : n + 1], (5, 5))
        for name in both:
            assert torch.allclose(both[name][:, n], one[name][:, 0], atol=1e-5), (name, n)


def test_first_occupied_depth_meets_the_ground_layer_before_the_point():
    """A flat road at z = 0 on the demo grid (0.8 m voxels, z from -1 m): its LiDAR points fill the
    layer z in [-0.2, 0.6). A ray from 2 m height descending 0.1 per metre meets the road at t = 20 but
    crosses into that layer at t = 14; a ray to a wall point with free space before it keeps its depth."""
    from h3o.model.raymarch import first_occupied_depth, point_voxel_grid

    rmin, rmax, vs = [-25.6, -25.6, -1.0], [25.6, 25.6, 5.4], 0.8
    xy = torch.stack(torch.meshgrid(torch.linspace(-25.2, 25.2, 64), torch.linspace(-25.2, 25.2, 64), indexing="ij"), -1).reshape(-1, 2)
    occ = point_voxel_grid(torch.cat([xy, torch.zeros(len(xy), 1)], 1), rmin, vs, (64, 64, 8))
    assert int(occ.sum()) == 64 * 64 and bool(occ[:, :, 1].all())
    wall = torch.tensor([[10.1, 0.4, 2.0]])  # a point at x = 10.1, 2 m up: voxel x in [9.6, 10.4)
    occ = occ | point_voxel_grid(wall, rmin, vs, (64, 64, 8))
    o = torch.tensor([[0.0, 0.4, 2.0], [0.0, 0.4, 2.0], [0.0, 0.4, 2.0]])
    d = torch.tensor([[1.0, 0.0, -0.1], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    depth = torch.tensor([20.0, 10.1, 0.0])
    t = first_occupied_depth(o, d, depth, occ, rmin, rmax, vs)
    assert t[0].item() == pytest.approx(14.0, abs=1e-4)  # the ground layer's top, z = 0.6, exactly (voxel walk)
    assert t[1].item() == pytest.approx(9.6, abs=1e-4)  # the wall voxel's front face
    assert t[2].item() == 0.0  # no label


def test_entry_voxel_classes_known_answer():
    """The road and wall of the test above: the descending ray enters the ground layer at t = 14 in voxel
    (49, 32, 1), the level ray the wall voxel (44, 32, 3); each is taught that voxel's class; a ray without a
    label, one entering a voxel without a class (-1) and one whose point lies before any occupied voxel get -1."""
    from h3o.model.raymarch import entry_voxel_classes, point_voxel_grid

    rmin, rmax, vs = [-25.6, -25.6, -1.0], [25.6, 25.6, 5.4], 0.8
    xy = torch.stack(torch.meshgrid(torch.linspace(-25.2, 25.2, 64), torch.linspace(-25.2, 25.2, 64), indexing="ij"), -1).reshape(-1, 2)
    occ = point_voxel_grid(torch.cat([xy, torch.zeros(len(xy), 1)], 1), rmin, vs, (64, 64, 8))
    occ = occ | point_voxel_grid(torch.tensor([[10.1, 0.4, 2.0]]), rmin, vs, (64, 64, 8))
    cls = torch.full((64, 64, 8), -1, dtype=torch.long)
    cls[49, 32, 1], cls[44, 32, 3] = 7, 3
    o = torch.tensor([[0.0, 0.4, 2.0]] * 5)
    d = torch.tensor([[1.0, 0.0, -0.1], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, -0.1], [1.0, 0.0, 0.0]])
    depth = torch.tensor([20.0, 10.1, 0.0, 20.0, 5.0])
    got = entry_voxel_classes(o, d, depth, occ, cls.reshape(-1), rmin, rmax, vs)
    assert got.tolist() == [7, 3, -1, -1, -1]  # the last ray's point (t = 5) lies before the wall it would enter



def test_majority_classes_known_answer_and_reference():
    """Grid 2 x 1 x 1 of 1 m voxels from the origin: voxel 0 holds classes 3, 3, 1 (majority 3), voxel 1
    holds 2 and 0 (a tie: the lower id, 0); a point outside is dropped; an empty grid gives -1. Then random
    points against the vote written from its definition, voxel by voxel."""
    from h3o.model.raymarch import majority_classes, voxel_index

    pts = torch.tensor([[0.1, 0.5, 0.5], [0.9, 0.5, 0.5], [0.5, 0.2, 0.2], [1.5, 0.5, 0.5], [1.2, 0.1, 0.9],
                        [5.0, 0.5, 0.5]])
    cls = torch.tensor([3, 3, 1, 2, 0, 4])
    assert majority_classes(pts, cls, 5, [0.0, 0.0, 0.0], 1.0, (2, 1, 1)).tolist() == [3, 0]
    assert majority_classes(pts[5:], cls[5:], 5, [0.0, 0.0, 0.0], 1.0, (2, 1, 1)).tolist() == [-1, -1]

    g = torch.Generator().manual_seed(0)
    shape, K = (6, 5, 3), 7
    pts = torch.rand(400, 3, generator=g) * torch.tensor([7.0, 6.0, 4.0]) - 0.5  # some outside the grid
    cls = torch.randint(0, K, (400,), generator=g)
    got = majority_classes(pts, cls, K, [0.0, 0.0, 0.0], 1.0, shape)
    flat, inside = voxel_index(pts, [0.0, 0.0, 0.0], 1.0, shape)
    want = []
    for v in range(6 * 5 * 3):
        held = cls[inside][flat == v].tolist()
        counts = [held.count(c) for c in range(K)]
        want.append(counts.index(max(counts)) if held else -1)
    assert got.tolist() == want

def test_semantic_target_voxel_entry_teaches_each_voxel_its_points_majority_class():
    """A camera at (0, 0.2, 0.2) looking along +x with focal 50: the 25 LiDAR points at depth 3 lie in one
    0.4 m voxel (x 2.8-3.2, y and z 0.05-0.29 m). 24 pixels say class 2 and the centre one 4: with
    ``target: voxel_entry`` every ray is taught 2, so the loss equals the pixel target's with all 25 labelled
    2, and the counts say 25 rays took their voxel's class, one of them changed."""
    from h3o.model.heads.semantics import SemanticHeadConfig

    T, K = forward_camera()
    T[..., 1, 3], T[..., 2, 3] = 0.2, 0.2
    K[..., 0, 0], K[..., 1, 1] = 50.0, 50.0
    depth = torch.full((1, 1, 5, 5), 3.0)
    sem = torch.full((1, 1, 5, 5), 2, dtype=torch.long)
    feats = torch.randn(1, 4, 40, 40, 10, generator=torch.Generator().manual_seed(0)) * 0.5

    def run(target, labels):
        r = make_renderer(AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(target=target)))
        torch.manual_seed(0)
        r.load_state_dict(base.state_dict())
        with torch.no_grad():
            return r(feats, {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": labels, "token": ["a"]})

    base = make_renderer(AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig()))
    odd = sem.clone()
    odd[0, 0, 2, 2] = 4
    entry, info = run("voxel_entry", odd)
    plain, plain_info = run("pixel", sem)
    changed, _ = run("pixel", odd)
    assert info["rays/semantics"] == 25 and info["rays/semantics_entry_class"] == 25 and info["rays/semantics_relabelled"] == 1
    assert "rays/semantics_entry_class" not in plain_info
    assert torch.allclose(entry["semantics"], plain["semantics"], atol=1e-6)
    assert not torch.allclose(changed["semantics"], plain["semantics"], atol=1e-4)
    # a second step on the sample takes its surface and its classes from the geometry cache, to the same loss
    r = make_renderer(AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(target="voxel_entry")))
    r.load_state_dict(base.state_dict())
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": odd, "token": ["a"]}
    with torch.no_grad():
        first, again = r(feats, batch)[0], r(feats, batch)[0]
    assert (r.geometry.misses, r.geometry.hits) == (2, 2) and torch.equal(first["semantics"], again["semantics"])
    assert r.kept_pixels(batch) is not None and r.geometry.misses == 2  # the validation's mask: no classes computed
    # without the LiDAR depth there is no entry voxel: refused, and the datamodule is asked for the depth
    from h3o.model.heads import data_label_specs, label_specs, wants_entry_classes

    with pytest.raises(ValueError, match="voxel_entry needs the LiDAR 'depth'"):
        r(feats, {k: v for k, v in batch.items() if k != "depth"})
    aux = AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(target="voxel_entry"))
    supervise = RendererConfig(beyond_grid="supervise")
    assert wants_entry_classes(aux) and not wants_entry_classes(AuxConfig(depth=None, normals=None))
    assert [sp.key for sp in data_label_specs(label_specs(aux), supervise, wants_entry_classes(aux))] == ["semantics", "depth"]
    assert [sp.key for sp in data_label_specs(label_specs(aux), supervise)] == ["semantics"]


def test_depth_target_is_checked():
    with pytest.raises(ValueError, match="target"):
        from h3o.model.heads.depth import DepthHeadConfig

        DepthHeadConfig(target="surface").check()
    from h3o.model.heads.semantics import SemanticHeadConfig

    with pytest.raises(ValueError, match="target"):
        SemanticHeadConfig(target="surface").check()
