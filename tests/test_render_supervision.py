"""Which rays and labels the renderer supervises, and how: density shift, ray drawing, labels beyond
the grid, class-weighted 2D cross-entropy."""

import math

import pytest
import torch
import torch.nn.functional as F

from h3o.model.heads import AuxConfig, build_heads
from h3o.model.heads.base import LossContext
from h3o.model.heads.depth import DepthHeadConfig
from h3o.model.heads.semantics import SemanticHeadConfig
from h3o.model.rays import draw_rays
from h3o.model.renderer import RendererConfig, VolumeRenderer

RMIN, RMAX, VOX = [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4


def camera(N=1):
    """Camera at the origin looking along ego +x, 5x5 label image (the centre pixel on the axis)."""
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    K = torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]])
    return T.expand(1, N, 4, 4).clone(), K.expand(1, N, 3, 3).clone()


def renderer(aux: AuxConfig, K=5, **cfg):
    heads = build_heads(aux, 4, K)
    r = VolumeRenderer(RendererConfig(jitter=False, checkpoint=False, near=0.0, **cfg), heads, 4, RMIN, RMAX, VOX)
    return r.eval()


def test_density_shift_acts_on_features_and_is_refused_under_occupancy():
    """Zero features: tau = softplus(shift) everywhere, so the axis ray (8 m inside the grid) keeps
    exp(-8 softplus(shift)) of its light: 95% at shift -5, 0.4% at shift 0 (the fog). Under
    density_from=occupancy the shift would not act: it is refused, naming initial_density."""
    feats = torch.zeros(1, 4, 40, 40, 10)
    T, K = camera()
    for shift in (-5.0, 0.0):
        r = renderer(AuxConfig(semantics=None, normals=None, depth=DepthHeadConfig(free_rays=False)), density_shift=shift)
        with torch.no_grad():
            r.density_head.weight.zero_()
            r.density_head.bias.zero_()
        tau = math.log1p(math.exp(shift))
        step = 0.2
        a = math.exp(-tau * step)
        closed = sum(a**i * (1 - a) * (i + 0.5) * step for i in range(40))  # 40 steps of 0.2 m to x = 8
        depth = r.render_maps(feats, T, K, (5, 5))["depth"][0, 0, 2, 2, 0].item()
        assert abs(depth - closed) < 1e-4
    with pytest.raises(ValueError, match="initial_density"):
        RendererConfig(density_from="occupancy", density_shift=-5.0).check()


@pytest.mark.parametrize("weighted", [False, True])
def test_initial_density_starts_both_density_modes_nearly_empty(weighted):
    """``initial_density`` sets the density of zero features in either mode: the density head's bias
    (features) or the classifier's free bias (occupancy), there through the class weights' logit
    adjustment. With PyTorch's initialisation the occupancy volume would start at p_free ~ 1/K (fog)."""
    from h3o.model.density import occupancy_density, softplus_density, start_nearly_empty

    K, free, vs = 6, 5, 0.4
    cw = torch.tensor([3.0, 1.0, 2.5, 0.7, 4.0, 0.9]) if weighted else None
    dens_bias, cls_bias = torch.zeros(1), torch.randn(K)
    start_nearly_empty(dens_bias, cls_bias, 0.01, vs, free, cw)
    assert softplus_density(dens_bias).item() == pytest.approx(0.01, rel=1e-6)
    logits = cls_bias.double().view(1, K, 1, 1, 1).expand(1, K, 2, 2, 2)
    tau = occupancy_density(logits, free, vs, None if cw is None else cw.double())
    assert torch.allclose(tau, torch.full_like(tau, 0.01), rtol=1e-4)
    assert bool((cls_bias[:free] == 0).all())


def test_module_starts_nearly_empty_and_reports_it(tmp_path):
    """The module applies initial_density to the occupancy classifier under density_from=occupancy,
    rendered heads or not (the 3D-only arm of an ablation starts as the heads arm does); 0, the
    default, leaves PyTorch's initialisation."""
    from h3o.lit.module import H3OModule
    from h3o.lit.optim import OptimConfig
    from h3o.model.net import ModelConfig

    for aux in (AuxConfig(), AuxConfig(depth=None, semantics=None, normals=None)):
        mc = ModelConfig(num_classes=5, aux=aux)
        mc.renderer.density_from = "occupancy"
        mc.renderer.initial_density = 0.01
        m = H3OModule(mc, OptimConfig(), free_id=4, class_names=[str(i) for i in range(5)])
        bias = m.net.occ_head.classifier.bias.detach()
        p_free = torch.softmax(bias, 0)[4].item()
        assert p_free == pytest.approx(math.exp(-0.01 * mc.grid.voxel_size), rel=1e-6)
    torch.manual_seed(0)
    default = H3OModule(ModelConfig(num_classes=5), OptimConfig(), free_id=4, class_names=[str(i) for i in range(5)])
    assert 0.0 < float(torch.softmax(default.net.occ_head.classifier.bias.detach(), 0)[4]) < 0.5  # about 1/K: untouched


def test_draw_rays_modes():
    g = torch.Generator().manual_seed(0)
    # two heads: head 0 labels pixels 0..3, head 1 labels pixels 0..9 (4..9 are its own only)
    usable = torch.zeros(2, 12, dtype=torch.bool)
    usable[0, :4] = True
    usable[1, :10] = True
    # most_labelled: the doubly labelled pixels first, so k = 4 never reaches head 1's own pixels
    assert set(draw_rays(usable, 4, "most_labelled", generator=g).tolist()) == {0, 1, 2, 3}
    # per_head: each head gets k / 2 = 2 pixels of its own, so head 1's own pixels are drawn
    for _ in range(20):
        d = draw_rays(usable, 4, "per_head", generator=g)
        assert d.numel() == 4 and len(set(d.tolist())) == 4
        assert int(usable[0, d].sum()) >= 2 and int((usable[1, d] & ~usable[0, d]).sum()) >= 1
    # per_head, a head with fewer pixels than its share keeps them all; the rest goes to the other
    d = draw_rays(usable, 9, "per_head", generator=g)
    assert set(range(4)) <= set(d.tolist()) and d.numel() == 9
    # uniform: any usable pixel, each at most once; never an unusable one (10, 11)
    u = draw_rays(usable, 6, "uniform", generator=g)
    assert len(set(u.tolist())) == 6 and int(u.max()) < 10
    # k = 0 or k >= usable: every usable pixel, in index order
    assert draw_rays(usable, 0, "per_head").tolist() == list(range(10)) == draw_rays(usable, 20, "uniform").tolist()
    with pytest.raises(ValueError, match="ray_draw"):
        draw_rays(usable, 3, "balanced")


def test_uniform_draw_is_unbiased():
    g = torch.Generator().manual_seed(1)
    usable = torch.zeros(2, 100, dtype=torch.bool)
    usable[0, :50] = True
    usable[1] = True
    hits = torch.zeros(100)
    for _ in range(400):
        hits[draw_rays(usable, 50, "uniform", generator=g)] += 1
    assert abs(hits[:50].mean() / hits[50:].mean() - 1.0) < 0.05


def spy_on(r, name, seen):
    orig = r.heads[name].loss

    def spy(rendered, target, ctx=None):
        seen.append((target.clone(), None if ctx is None else ctx.keep.clone()))
        return orig(rendered, target, ctx)

    r.heads[name].loss = spy


def test_dense_only_pixels_are_drawn_beside_lidar_ones():
    """A wall 3 m away; LiDAR points (depth and semantics) in image columns 0, 2 and 4, dense semantics
    everywhere: the LiDAR surface, closed by one voxel, covers the wall, so the dense-only pixels of
    columns 1 and 3 are kept. With 6 rays, 'per_head' draws dense-only pixels; 'most_labelled' spends
    every ray on the LiDAR columns (labelled by both heads) and never draws one."""
    from h3o.model.heads.semantics import DenseSemanticHeadConfig

    aux = AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(class_weighted=False),
                    semantics_dense=DenseSemanticHeadConfig(class_weighted=False))
    T, K = camera()
    lidar = torch.zeros(1, 1, 5, 5, dtype=torch.bool)
    lidar[..., [0, 2, 4]] = True
    depth = torch.where(lidar, 3.0 / torch.ones(1), torch.zeros(1))
    sem = torch.full((1, 1, 5, 5), 255).masked_fill(lidar, 1)
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": sem, "semantics_dense": torch.full((1, 1, 5, 5), 2)}
    dense_only = {}
    for mode in ("per_head", "most_labelled"):
        r = renderer(aux, rays_per_sample=6, ray_draw=mode, surface_closing=1).train()
        assert bool(r.kept_pixels(batch).all())
        seen = []
        spy_on(r, "semantics", seen)
        dense_only[mode] = 0
        for _ in range(10):
            seen.clear()
            _, info = r(torch.zeros(1, 4, 40, 40, 10), batch)
            assert info["num_rays"] == 6 and info["rays/semantics_dense"] == 6
            dense_only[mode] += 6 - info["rays/semantics"]
        if mode == "per_head":
            assert info["rays/semantics"] >= 3
    assert dense_only["per_head"] > 0 and dense_only["most_labelled"] == 0


def test_beyond_grid_rule_for_lidar_and_dense_labels():
    """The left column's LiDAR points lie 40 m away (the grid ends within 9 m): semantics and normals
    ignore them, and the depth head takes them as free-space rays (target: where the ray leaves the
    grid). A dense pixel (no LiDAR point) is kept when its ray enters a voxel of the LiDAR surface:
    the middle column between two LiDAR columns of a 3 m wall, once the surface is closed by a voxel."""
    torch.manual_seed(0)
    aux = AuxConfig(semantics=SemanticHeadConfig(class_weighted=False))
    r = renderer(aux, surface_closing=0)
    feats = torch.randn(1, 4, 40, 40, 10) * 0.5
    T, K = camera()
    depth = torch.full((1, 1, 5, 5), 3.0)
    far = torch.zeros(1, 1, 5, 5, dtype=torch.bool)
    far[..., :, 0] = True
    depth[far] = 40.0
    sem = torch.randint(0, 5, (1, 1, 5, 5))
    normals = F.normalize(torch.randn(1, 1, 3, 5, 5), dim=2)
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": sem, "normals": normals}
    assert torch.equal(r.kept_pixels(batch), ~far)
    with torch.no_grad():
        lo, info = r(feats, batch)
        ref_batch = dict(batch, semantics=sem.masked_fill(far, 255), normals=normals * (~far).unsqueeze(2))
        ref, _ = r(feats, ref_batch)
    assert torch.allclose(lo["semantics"], ref["semantics"], atol=1e-6) and torch.allclose(lo["normals"], ref["normals"], atol=1e-6)
    assert info["rays/depth"] == 25 and info["rays/depth_free"] == 5 and info["rays/semantics"] == 20
    dense = dict(batch, depth=torch.zeros(1, 1, 5, 5))
    dense["depth"][..., [1, 3]] = 3.0  # LiDAR points in columns 1 and 3 only: column 2 and the outer ones are dense-only
    kept = r.kept_pixels(dense)
    assert not bool(kept[..., 2].any()) and not bool(kept[..., 0].any())  # their rays cross no LiDAR voxel
    r.cfg.surface_closing = 1
    kept = r.kept_pixels(dense)
    assert bool(kept[..., 2].all()) and not bool(kept[..., 0].any())  # the closed wall holds column 2's rays only
    r.cfg.beyond_grid = "supervise"
    assert r.kept_pixels(batch) is None


def test_label_geometry_is_walked_once_per_sample_and_again_when_the_labels_change():
    """With tokens the renderer keeps each sample's beyond-grid mask: a second batch of the same sample gives
    the same mask without a walk (a cache hit), a changed depth map or camera is walked again, and the cached
    mask equals the one computed without a cache."""
    aux = AuxConfig(semantics=SemanticHeadConfig(class_weighted=False))
    T, K = camera()
    depth = torch.zeros(1, 1, 5, 5)
    depth[..., [1, 3]] = 3.0
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "token": ["s0"]}
    plain = renderer(aux, surface_closing=1, geometry_cache=0).kept_pixels(batch)
    r = renderer(aux, surface_closing=1)
    first = r.kept_pixels(batch)
    assert torch.equal(first, plain) and (r.geometry.hits, r.geometry.misses) == (0, 1)
    assert torch.equal(r.kept_pixels(dict(batch)), plain) and (r.geometry.hits, r.geometry.misses) == (1, 1)
    moved = dict(batch, depth=torch.where(depth > 0, 40.0, 0.0))  # the same sample name, other labels: walked again
    assert not torch.equal(r.kept_pixels(moved), plain) and r.geometry.misses == 2
    T2 = T.clone()
    T2[..., 0, 3] += 1.0
    r.kept_pixels(dict(batch, cam2ego=T2))
    assert r.geometry.misses == 3
    small = renderer(aux, surface_closing=1, geometry_cache=1)
    small.kept_pixels(batch), small.kept_pixels(moved), small.kept_pixels(batch)
    assert (small.geometry.hits, small.geometry.misses, len(small.geometry.store)) == (0, 3, 1)  # bounded: the oldest goes


def test_free_space_rays_pull_the_volume_empty():
    """A sky pixel (depth -1) and a LiDAR point beyond the grid: the rendered depth with the background
    term equals t_far for an empty volume (zero loss), and a volume with density along the ray gets a
    positive loss whose gradient lowers the density. With free_rays off neither ray is supervised."""
    T, K = camera()
    depth = torch.zeros(1, 1, 5, 5)
    depth[..., 2, 2] = -1.0  # the axis pixel: sky
    depth[..., 2, 3] = 50.0  # beside it: a point beyond the grid
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth}
    r = renderer(AuxConfig(semantics=None, normals=None), distortion_weight=0.0).train()
    feats = torch.zeros(1, 4, 40, 40, 10)
    with torch.no_grad():
        r.density_head.weight.zero_()
        r.density_head.bias.fill_(-30.0)
    losses, info = r(feats, batch)
    assert info["rays/depth"] == 2 and info["rays/depth_free"] == 2 and losses["depth"].item() < 1e-9
    with torch.no_grad():
        r.density_head.bias.fill_(-1.0)
    losses, _ = r(feats, batch)
    assert losses["depth"].item() > 1.0
    (gb,) = torch.autograd.grad(losses["depth"], r.density_head.bias)
    assert gb.item() > 0  # descending the loss lowers the density
    off = renderer(AuxConfig(semantics=None, normals=None, depth=DepthHeadConfig(free_rays=False)))
    _, info = off(feats, batch)
    assert info["num_rays"] == 0


def test_drawn_rays_all_reach_a_loss():
    """Rays are drawn after the beyond-grid rule: no drawn ray is masked out of every loss."""
    torch.manual_seed(0)
    r = renderer(AuxConfig(semantics=SemanticHeadConfig(class_weighted=False), depth=DepthHeadConfig(free_rays=False)),
                 rays_per_sample=10).train()
    T, K = camera()
    depth = torch.full((1, 1, 5, 5), 3.0)
    depth[..., :, :3] = 40.0  # 15 of 25 pixels beyond the grid
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": torch.randint(0, 5, (1, 1, 5, 5)),
             "normals": F.normalize(torch.randn(1, 1, 3, 5, 5), dim=2)}
    for _ in range(5):
        _, info = r(torch.randn(1, 4, 40, 40, 10), batch)
        assert info["num_rays"] == 10 and info["rays/semantics"] == 10 and info["rays/normals"] == 10 and info["rays/depth"] == 10


def test_semantic_loss_uses_class_weights():
    """With class weights the 2D CE is the weighted mean sum_r w_y(r) CE_r / sum_r w_y(r); with
    class_weighted false (or no weights) the plain mean."""
    torch.manual_seed(0)
    logits = torch.randn(6, 4, dtype=torch.float64)
    target = torch.tensor([0, 1, 2, 255, 3, 1])
    cw = torch.tensor([0.5, 1.0, 2.0, 4.0], dtype=torch.float64)
    head = build_heads(AuxConfig(depth=None, normals=None), 4, 4)["semantics"]
    per = -logits.log_softmax(-1)
    lab = target != 255
    ce = per[lab.nonzero().squeeze(1), target[lab]]
    weighted = (cw[target[lab]] * ce).sum() / cw[target[lab]].sum()
    assert torch.allclose(head.loss(logits, target, LossContext(class_weights=cw)), weighted)
    assert torch.allclose(head.loss(logits, target, LossContext()), ce.mean())
    head.cfg.class_weighted = False
    assert torch.allclose(head.loss(logits, target, LossContext(class_weights=cw)), ce.mean())
    # keep masks rays out like a missing label
    head.cfg.class_weighted = True
    keep = torch.tensor([True, False, True, True, True, True])
    m = lab & keep
    ce2 = per[m.nonzero().squeeze(1), target[m]]
    ref = (cw[target[m]] * ce2).sum() / cw[target[m]].sum()
    assert torch.allclose(head.loss(logits, target, LossContext(keep=keep, class_weights=cw)), ref)


def test_renderer_passes_class_weights_and_gradcheck():
    """The renderer hands its class_weights to the semantic head; the weighted loss is differentiable
    (float64 gradcheck on a crop of the feature volume)."""
    r = renderer(AuxConfig(depth=None, normals=None)).double()
    T, K = camera()
    sem = torch.full((1, 1, 5, 5), 255)
    sem[0, 0, 2, 2], sem[0, 0, 1, 2] = 3, 1
    batch = {"cam2ego": T.double(), "label_intrinsics": K.double(), "semantics": sem}
    cw = torch.tensor([1.0, 0.3, 1.0, 3.0, 1.0], dtype=torch.float64)
    base = torch.randn(1, 4, 40, 40, 10, dtype=torch.float64) * 0.3
    base[:, 0] += 5.0  # some density despite the shift
    with torch.no_grad():
        plain, _ = r(base, batch)
        weighted, _ = r(base, batch, class_weights=cw)
    assert not torch.allclose(plain["semantics"], weighted["semantics"])
    idx = (slice(None), slice(None), slice(20, 26), slice(19, 21), slice(4, 6))
    crop = base[idx].clone().requires_grad_(True)

    def f(c):
        full = base.clone()
        full[idx] = c
        return r(full, batch, class_weights=cw)[0]["semantics"]

    assert torch.autograd.gradcheck(f, (crop,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("key,value", [("beyond_grid", "drop"), ("ray_draw", "first")])
def test_bad_options_are_named(key, value):
    with pytest.raises(ValueError, match=key):
        renderer(AuxConfig(), **{key: value})


def test_leading_samples_use_each_rays_own_count():
    """alpha = 0.5 of 10, 3, 1 and 0 valid samples (padded to 12): the first 5, 2, 1 and none."""
    from h3o.model.heads.semantics import leading_samples

    valid = torch.arange(12)[None] < torch.tensor([10, 3, 1, 0])[:, None]
    keep = leading_samples(valid, 0.5)
    assert keep.sum(1).tolist() == [5, 2, 1, 0]
    assert (keep <= valid).all() and keep[0, :5].all() and keep[1, :2].all()
    assert leading_samples(valid, 1.0).equal(valid)


@pytest.mark.parametrize("sampler", ["stencil", "grid_sample"])
def test_semantics_alpha_per_ray_independent_of_chunk(sampler):
    """Rays along +x from x = 0 (8 m inside the grid: 40 samples of 0.2 m) and x = 5.95 (2.05 m: 10
    samples) in one chunk (padded to 40) render the same semantics as each ray alone: the short ray
    composites its own first 5 samples, not min(20, 10) of the padded chunk."""
    g = torch.Generator().manual_seed(0)
    r = renderer(AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(alpha=0.5)), min_weight=0.0,
                 sampler=sampler)
    feats = torch.randn(1, 4, 40, 40, 10, generator=g)
    with torch.no_grad():
        r.density_head.bias.fill_(1.0)  # every sample carries weight, the far ones too
        density, volumes = r._volumes(feats)[0]
        origins = torch.tensor([[0.0, 0.1, 0.1], [5.95, -0.3, 0.2]])
        dirs = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
        rot, jitter = torch.eye(3).expand(2, 3, 3), torch.full((2,), 0.5)
        both = r._render_chunk(origins, dirs, rot, jitter, density, *volumes)[0]
        alone = [r._render_chunk(origins[i : i + 1], dirs[i : i + 1], rot[:1], jitter[:1], density, *volumes)[0]
                 for i in range(2)]
        # the same short ray over all its 10 samples (alpha = 1) differs: the count matters
        r1 = renderer(AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(alpha=1.0)), min_weight=0.0,
                      sampler=sampler)
        r1.load_state_dict(r.state_dict())
        density1, volumes1 = r1._volumes(feats)[0]
        full = r1._render_chunk(origins[1:], dirs[1:], rot[:1], jitter[:1], density1, *volumes1)[0]
    torch.testing.assert_close(both, torch.cat(alone), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(alone[1], full, atol=1e-3)


def test_supervision_counts_by_hand():
    """``h3o.eval.supervision.sample_supervision`` on the 5x5 camera: LiDAR points in columns 1 and 3 at a
    3 m wall, one of them moved beyond the grid, a sky pixel, dense labels everywhere else; the exact depth
    says column 0 lies beyond the grid."""
    from h3o.eval.supervision import sample_supervision

    T, K = camera()
    depth = torch.zeros(1, 1, 5, 5)
    depth[..., [1, 3]] = 3.0
    depth[..., 4, 3] = 40.0  # beyond the grid
    depth[..., 0, 0] = -1.0  # sky
    dense = torch.full((1, 1, 5, 5), 2)
    dense[..., 0, 0] = 255
    truth = torch.full((1, 5, 5), 3.0)
    truth[:, :, 0] = 40.0
    s = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics_dense": dense}
    c = sample_supervision(s, RMIN, RMAX, VOX, closing=1, true_depth=truth.numpy())
    assert (c["pixels"], c["lidar"], c["sky"], c["lidar_beyond_grid"]) == (25, 10, 1, 1)
    assert (c["dense"], c["dense_only"]) == (24, 14)
    # the closed wall holds column 2's rays except the bottom row's, whose layer lost column 3's point to
    # beyond the grid (4 pixels); columns 0 and 4 see no LiDAR voxel
    assert c["dense_only_kept"] == 4 and c["dense_only_inside"] == 10 and c["dense_only_kept_inside"] == 4


def test_class_balanced_draw_weights_and_prefers_rare_classes():
    """RenderOcc's weights exp(0.005 (max N_c / N_c - 1)) by hand, and a class 1000 times rarer than the road
    weighing e^(0.005 * 999) = 148 times as much per pixel (uniform: the same)."""
    from h3o.model.rays import class_balanced_weights

    classes = torch.tensor([0, 0, 0, 1, 255, 1])
    cand = torch.tensor([True, True, True, True, True, False])
    w = class_balanced_weights(classes, cand)
    assert torch.allclose(w, torch.tensor([1.0, 1.0, 1.0, math.exp(0.005 * 2), 1.0, 0.0], dtype=torch.float64))
    classes = torch.cat([torch.zeros(10000, dtype=torch.long), torch.ones(10, dtype=torch.long)])
    usable = torch.ones(1, classes.numel(), dtype=torch.bool)
    g = torch.Generator().manual_seed(0)
    rare = {m: sum(int((draw_rays(usable, 100, m, g, classes) >= 10000).sum()) for _ in range(40)) for m in ("balanced", "uniform")}
    # a rare pixel's share of the weight is e^(0.005 * 999) / (10000 + 10 e^(0.005 * 999)) = 1.29 %: drawn in 100
    # draws without replacement with probability about 1 - (1 - 0.0129)^100 = 0.72, so ~7.2 of the 10 per draw
    # (uniform: 100 / 10010 each, 0.1 per draw)
    assert 230 < rare["balanced"] < 350 and rare["uniform"] < 20
    idx = draw_rays(usable, 100, "balanced", g, classes)
    assert idx.numel() == 100 and idx.unique().numel() == 100  # without replacement
    with pytest.raises(ValueError, match="balanced needs a semantic"):
        draw_rays(usable, 10, "balanced")
    r = renderer(AuxConfig(semantics=SemanticHeadConfig(class_weighted=False)), rays_per_sample=8, ray_draw="balanced").train()
    T, K = camera()
    sem = torch.zeros(1, 1, 5, 5, dtype=torch.long)
    sem[..., 0, 0] = 3  # one pixel of a rare class
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": torch.full((1, 1, 5, 5), 3.0), "semantics": sem,
             "normals": F.normalize(torch.randn(1, 1, 3, 5, 5), dim=2)}
    _, info = r(torch.zeros(1, 4, 40, 40, 10), batch)
    assert info["num_rays"] == 8 and info["rays/semantics"] == 8
