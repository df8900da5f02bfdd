"""Which rays and labels the renderer supervises, and how: density shift, ray drawing, labels beyond
the grid, class-weighted 2D cross-entropy."""

import math

import pytest
import torch
import torch.nn.functional as F

from h3o.model.heads import AuxConfig, build_heads
from h3o.model.heads.base import LossContext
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


def test_density_shift_starts_the_volume_nearly_empty():
    """Zero features: tau = softplus(shift) everywhere, so the axis ray (8 m inside the grid) keeps
    exp(-8 softplus(shift)) of its light: 95% at shift -5, 0.4% at shift 0 (the fog)."""
    feats = torch.zeros(1, 4, 40, 40, 10)
    T, K = camera()
    for shift in (-5.0, 0.0):
        r = renderer(AuxConfig(semantics=None, normals=None), density_shift=shift)
        with torch.no_grad():
            r.density_head.weight.zero_()
            r.density_head.bias.zero_()
        tau = math.log1p(math.exp(shift))
        step = 0.2
        a = math.exp(-tau * step)
        closed = sum(a**i * (1 - a) * (i + 0.5) * step for i in range(40))  # 40 steps of 0.2 m to x = 8
        depth = r.render_maps(feats, T, K, (5, 5))["depth"][0, 0, 2, 2, 0].item()
        assert abs(depth - closed) < 1e-4
        transmitted = math.exp(-tau * 8.0)
        assert (transmitted > 0.94) if shift == -5.0 else (transmitted < 0.01)


def test_draw_rays_most_labelled_first():
    g = torch.Generator().manual_seed(0)
    count = torch.tensor([0, 3, 1, 3, 2, 0, 1, 3, 2, 1])
    # k below the number of 3-label pixels: only those
    a = draw_rays(count, 2, priority=True, generator=g)
    assert a.numel() == 2 and set(a.tolist()) <= {1, 3, 7}
    # k = 5: all three 3-label pixels and both 2-label ones
    assert set(draw_rays(count, 5, priority=True, generator=g).tolist()) == {1, 3, 7, 4, 8}
    # k = 6: those and one of the 1-label pixels
    b = set(draw_rays(count, 6, priority=True, generator=g).tolist())
    assert {1, 3, 7, 4, 8} < b and len(b - {1, 3, 7, 4, 8} - {2, 6, 9}) == 0
    # uniform: any labelled pixel, each at most once
    u = draw_rays(count, 6, priority=False, generator=g)
    assert len(set(u.tolist())) == 6 and all(count[i] > 0 for i in u)
    # k = 0 or k >= labelled: every labelled pixel
    allp = [1, 2, 3, 4, 6, 7, 8, 9]
    assert draw_rays(count, 0, True).tolist() == allp and draw_rays(count, 20, False).tolist() == allp


def test_uniform_draw_is_unbiased_and_priority_draw_is_not():
    """Over many draws, 'uniform' picks each labelled pixel equally often; 'most_labelled' never picks a
    1-label pixel while enough 2-label ones exist."""
    g = torch.Generator().manual_seed(1)
    count = torch.tensor([2] * 50 + [1] * 50)
    hits = torch.zeros(100)
    for _ in range(400):
        hits[draw_rays(count, 50, priority=False, generator=g)] += 1
    assert abs(hits[:50].mean() / hits[50:].mean() - 1.0) < 0.05
    assert set(draw_rays(count, 50, priority=True, generator=g).tolist()) == set(range(50))


def test_renderer_draws_depth_labelled_rays_first():
    """Depth on the top row only, normals everywhere: 5 rays per sample all land on the top row."""
    r = renderer(AuxConfig(semantics=None), rays_per_sample=5).train()
    T, K = camera()
    depth = torch.zeros(1, 1, 5, 5)
    depth[..., 0, :] = 3.0
    normals = F.normalize(torch.ones(1, 1, 3, 5, 5), dim=2)
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "normals": normals}
    seen = []
    orig = r.heads["depth"].loss

    def spy(rendered, target, ctx=None):
        seen.append(target.clone())
        return orig(rendered, target, ctx)

    r.heads["depth"].loss = spy
    _, info = r(torch.zeros(1, 4, 40, 40, 10), batch)
    assert info["num_rays"] == 5 and torch.all(seen[0] == 3.0)
    r.cfg.ray_draw = "uniform"
    torch.manual_seed(0)
    for _ in range(5):
        r(torch.zeros(1, 4, 40, 40, 10), batch)
    assert any(bool((s == 0).any()) for s in seen[1:])  # the uniform draw also takes unlabelled-depth rays


def test_beyond_grid_labels_are_ignored():
    """Pixels whose LiDAR depth lies beyond the grid's far face do not count in the semantic and
    normal losses: equal to the losses with those pixels unlabelled; 'supervise' keeps them."""
    torch.manual_seed(0)
    aux = AuxConfig(semantics=SemanticHeadConfig(class_weighted=False))
    r = renderer(aux)
    feats = torch.randn(1, 4, 40, 40, 10) * 0.5
    T, K = camera()
    depth = torch.full((1, 1, 5, 5), 3.0)
    far = torch.zeros(1, 1, 5, 5, dtype=torch.bool)
    far[..., :, 0] = True  # the left column: labelled 40 m away, the grid ends within 9 m
    depth[far] = 40.0
    sem = torch.randint(0, 5, (1, 1, 5, 5))
    normals = F.normalize(torch.randn(1, 1, 3, 5, 5), dim=2)
    batch = {"cam2ego": T, "label_intrinsics": K, "depth": depth, "semantics": sem, "normals": normals}
    with torch.no_grad():
        lo, _ = r(feats, batch)
        ref_batch = dict(batch, semantics=sem.masked_fill(far, 255), normals=normals * (~far).unsqueeze(2), depth=depth * ~far)
        ref, _ = r(feats, ref_batch)
        r.cfg.beyond_grid = "supervise"
        sup, _ = r(feats, batch)
    for k in ("depth", "semantics", "normals"):
        assert torch.allclose(lo[k], ref[k], atol=1e-6), k
    assert not torch.allclose(sup["semantics"], lo["semantics"]) and not torch.allclose(sup["normals"], lo["normals"])
    assert torch.allclose(sup["depth"], lo["depth"])  # depth has its own inside_grid_only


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
