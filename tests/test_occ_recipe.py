"""Options of the 3D side that go beyond the paper: Lovasz-softmax, voxel coordinates, a coarse level."""

import math

import pytest
import torch
import torch.nn.functional as F
from test_lifter import rig  # tests/ is on sys.path under pytest (rootdir-relative, no package)

from h3o.model.lifter import Lifter, LifterConfig
from h3o.model.losses import lovasz_grad, lovasz_softmax
from h3o.model.occ_head import OccHead, OccHeadConfig


def _miou_loss_by_hand(pred: torch.Tensor, target: torch.Tensor) -> float:
    """mean over the classes present in the target of 1 - IoU, from the benchmark's definition."""
    v = target != 255
    losses = []
    for c in target[v].unique().tolist():
        a, b = pred[v] == c, target[v] == c
        losses.append(1.0 - (a & b).sum().item() / (a | b).sum().item())
    return sum(losses) / len(losses)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lovasz_softmax_of_hard_predictions_is_one_minus_miou(seed):
    g = torch.Generator().manual_seed(seed)
    K = 6
    target = torch.randint(0, K, (2, 5, 4, 3), generator=g)
    target[target == 2] = 1  # a class absent from the target is not averaged
    target[0, 0, 0] = 255
    pred = torch.randint(0, K, target.shape, generator=g)
    logits = F.one_hot(pred, K).permute(0, 4, 1, 2, 3).double() * 60.0  # softmax = one-hot to 1e-26
    got = lovasz_softmax(logits, target).item()
    assert got == pytest.approx(_miou_loss_by_hand(pred, target), abs=1e-6)  # computed in fp32


def test_lovasz_softmax_mask_and_empty():
    logits = torch.randn(1, 3, 2, 2, 2, requires_grad=True)
    target = torch.zeros(1, 2, 2, 2, dtype=torch.long)
    mask = torch.zeros(1, 2, 2, 2, dtype=torch.bool)
    zero = lovasz_softmax(logits, target, mask)
    zero.backward()
    assert zero.item() == 0.0 and logits.grad.abs().sum() == 0
    # perfectly right where counted, wrong elsewhere: only the masked voxels count
    pred = torch.zeros(1, 2, 2, 2, dtype=torch.long)
    pred[0, 1] = 2
    target_wrong = target.clone()
    target_wrong[0, 1] = 1
    mask[0, 0] = True
    hard = F.one_hot(pred, 3).permute(0, 4, 1, 2, 3).double() * 60.0
    assert lovasz_softmax(hard, target_wrong, mask).item() == pytest.approx(0.0, abs=1e-12)


def test_lovasz_grad_by_hand():
    # errors sorted: pixels fg, bg, fg -> Jaccard after each prefix: 1 - (2-1)/2, 1 - 1/3, 1 - 0/3
    g = lovasz_grad(torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64))
    assert torch.allclose(g, torch.tensor([0.5, 2 / 3 - 0.5, 1 - 2 / 3], dtype=torch.float64))


def test_lovasz_softmax_gradcheck():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(1, 4, 3, 2, 2, dtype=torch.float64, generator=g, requires_grad=True)
    target = torch.randint(0, 4, (1, 3, 2, 2), generator=g)
    # lovasz_softmax computes in fp32 (logits.float()); check the float64 maths on a copy of its body
    assert torch.autograd.gradcheck(lambda x: _lovasz_f64(x, target), (logits,), eps=1e-6, atol=1e-5)


def _lovasz_f64(logits, target):
    labels = target.flatten()
    present = labels.unique()
    probs = logits.movedim(1, -1).reshape(-1, logits.shape[1]).softmax(-1)[:, present]
    fg = (labels[:, None] == present[None]).double()
    errors = (fg - probs).abs()
    es, perm = errors.sort(0, descending=True)
    return (es * lovasz_grad(fg.gather(0, perm))).sum(0).mean()


def test_lovasz_softmax_float_path_matches_float64_reference():
    g = torch.Generator().manual_seed(4)
    logits = torch.randn(2, 5, 4, 4, 2, generator=g)
    target = torch.randint(0, 5, (2, 4, 4, 2), generator=g)
    assert lovasz_softmax(logits, target).item() == pytest.approx(_lovasz_f64(logits.double(), target).item(), abs=1e-5)


def test_descending_order_by_hand_and_against_a_float_sort():
    """The radix-sortable order: rows independent, decreasing values, equal values in index order."""
    from h3o.model.losses import descending_order

    v = torch.tensor([[0.2, 0.9, 0.2, 1.0, 0.0], [0.5, 0.25, 0.75, 0.0, 1.0]])
    assert descending_order(v).tolist() == [[3, 1, 0, 2, 4], [4, 2, 0, 1, 3]]
    g = torch.Generator().manual_seed(5)
    r = torch.rand(7, 1000, generator=g)
    assert torch.equal(descending_order(r), r.sort(dim=1, descending=True, stable=True).indices)
    # a transposed (non-contiguous) input, out-of-range values and NaN (first, as 1) keep every index in its row
    t = torch.tensor([[0.5, float("nan")], [1.5, 0.2], [-1.0, 0.7]]).T
    assert descending_order(t).tolist() == [[1, 0, 2], [0, 2, 1]]
    with pytest.raises(ValueError, match="expected"):
        descending_order(torch.rand(5))


def test_lovasz_softmax_of_a_nan_logit_is_nan_not_an_index_error():
    logits = torch.randn(1, 3, 4, 2, 2)
    logits[0, 1, 2, 1, 0] = float("nan")
    assert torch.isnan(lovasz_softmax(logits, torch.randint(0, 3, (1, 4, 2, 2))))


def test_lovasz_softmax_value_and_gradient_equal_the_float_sort_version():
    g = torch.Generator().manual_seed(6)
    logits = torch.randn(2, 7, 9, 8, 3, generator=g, requires_grad=True)
    target = torch.randint(0, 7, (2, 9, 8, 3), generator=g)
    mask = torch.rand(2, 9, 8, 3, generator=g) < 0.7
    ref = _lovasz_f64(logits.double().movedim(1, -1)[mask].T[None, :, :, None, None], target[mask][None, :, None, None])
    got = lovasz_softmax(logits, target, mask)
    assert got.item() == pytest.approx(ref.item(), abs=1e-6)
    (g_got,) = torch.autograd.grad(got, logits)
    (g_ref,) = torch.autograd.grad(ref, logits)
    assert torch.allclose(g_got.double(), g_ref.double(), atol=1e-7)


def test_lifter_coordinate_channels(nusc_sample):
    meta, _ = nusc_sample
    T, K = rig(meta, 6, 9, 16)
    lifter = Lifter(LifterConfig(append_coords=True, append_count=True), [-4.0, -4.0, -1.0], 0.8, (10, 10, 8))
    assert lifter.extra_channels == 4
    vol = lifter(torch.randn(2, 6, 5, 9, 16), T[None].expand(2, -1, -1, -1), K[None].expand(2, -1, -1, -1))
    assert vol.shape == (2, 5 + 4, 10, 10, 8)
    coords = vol[:, -3:]
    # voxel (i, j, k) centre at range_min + (i + 0.5) * 0.8, scaled over the 8 m x 8 m x 6.4 m grid
    assert torch.allclose(coords[0, :, 0, 0, 0], torch.tensor([-0.9, -0.9, -0.875]))
    assert torch.allclose(coords[1, :, 9, 4, 7], torch.tensor([0.9, -0.1, 0.875]))


def test_occ_head_coarse_level_shapes_gradient_and_odd_grid():
    head = OccHead(OccHeadConfig(channels=8, num_blocks=1, coarse_blocks=1), 5, 4)
    vol = torch.randn(2, 5, 6, 4, 2, requires_grad=True)
    feats, logits = head(vol)
    assert feats.shape == (2, 8, 6, 4, 2) and logits.shape == (2, 4, 6, 4, 2)
    logits.sum().backward()
    assert head.coarse[0].weight.grad is not None and head.coarse[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="coarse_blocks needs even grid dimensions"):
        head(torch.randn(1, 5, 5, 4, 2))


def test_density_from_occupancy_makes_a_voxel_as_opaque_as_it_is_occupied():
    from test_render_supervision import RMAX, RMIN, VOX, camera

    from h3o.model.density import occupancy_density
    from h3o.model.heads import AuxConfig, build_heads
    from h3o.model.renderer import RendererConfig, VolumeRenderer

    K, free = 5, 4
    q = 0.8  # p_free of every voxel
    logits = torch.zeros(1, K, 40, 40, 10, dtype=torch.float64)
    logits[:, free] = math.log(q * (K - 1) / (1 - q))  # softmax gives p_free = q
    tau = occupancy_density(logits, free, VOX)
    assert torch.allclose(torch.exp(-tau * VOX), torch.full_like(tau, q))
    # the axis ray of `camera` crosses 8 m of the grid: samples at the centres of 0.2 m steps, each
    # keeps sqrt(q) of the light, so w_i = sqrt(q)^i (1 - sqrt(q)) at t_i = (i + 0.5) 0.2
    heads = build_heads(AuxConfig(semantics=None, normals=None), 4, K)
    cfg = RendererConfig(jitter=False, checkpoint=False, near=0.0, density_from="occupancy")
    r = VolumeRenderer(cfg, heads, 4, RMIN, RMAX, VOX, free_id=free).eval()
    T, Kc = camera()
    feats = torch.zeros(1, 4, 40, 40, 10, dtype=torch.float64)
    depth = r.double().render_maps(feats, T.double(), Kc.double(), (5, 5), logits)["depth"][0, 0, 2, 2, 0].item()
    s = math.sqrt(q)
    want = sum(s**i * (1 - s) * (i + 0.5) * 0.2 for i in range(40))
    want += s**40 * 8.0  # free_rays' background term: the light left where the ray leaves the grid (t = 8)
    assert depth == pytest.approx(want, rel=1e-9)
    with pytest.raises(ValueError, match="needs the occupancy logits"):
        r.render_maps(feats, T.double(), Kc.double(), (5, 5))


def test_density_from_occupancy_needs_the_free_id_and_trains_the_logits():
    from test_render_supervision import RMAX, RMIN, VOX, camera

    from h3o.model.heads import AuxConfig, build_heads
    from h3o.model.renderer import RendererConfig, VolumeRenderer

    heads = build_heads(AuxConfig(semantics=None, normals=None), 4, 5)
    with pytest.raises(ValueError, match="free class id"):
        VolumeRenderer(RendererConfig(density_from="occupancy"), heads, 4, RMIN, RMAX, VOX)
    r = VolumeRenderer(RendererConfig(density_from="occupancy", checkpoint=False, jitter=False), heads, 4, RMIN, RMAX, VOX, free_id=4)
    assert r.density_head is None
    T, Kc = camera()
    logits = torch.randn(1, 5, 40, 40, 10, requires_grad=True)
    batch = {"cam2ego": T, "label_intrinsics": Kc, "depth": torch.full((1, 1, 5, 5), 3.0)}
    losses, info = r(torch.zeros(1, 4, 40, 40, 10), batch, logits=logits)
    losses["depth"].backward()
    assert info["num_rays"] == 25 and logits.grad.abs().sum() > 0


def test_semantics_from_occupancy_composites_the_occupancy_logits():
    from test_render_supervision import RMAX, RMIN, VOX, camera

    from h3o.model.heads import AuxConfig, build_heads
    from h3o.model.heads.semantics import SemanticHeadConfig
    from h3o.model.renderer import RendererConfig, VolumeRenderer

    K = 5
    aux = AuxConfig(depth=None, normals=None, semantics=SemanticHeadConfig(from_occupancy=True))
    heads = build_heads(aux, 4, K)
    assert sum(p.numel() for p in heads.parameters()) == 0  # no separate semantic head
    r = VolumeRenderer(RendererConfig(jitter=False, checkpoint=False, near=0.0, density_from="occupancy"), heads, 4, RMIN, RMAX, VOX, free_id=4).eval()
    # free space (p_free ~ 1) up to a wall 4 m ahead of the camera; class 2's logit is 10 everywhere
    logits = torch.zeros(1, K, 40, 40, 10, dtype=torch.float64)
    logits[:, 4] = 30.0
    logits[:, 4, 30:] = -30.0
    logits[:, 2] = 10.0
    T, Kc = camera()
    sem = r.double().render_maps(torch.zeros(1, 4, 40, 40, 10, dtype=torch.float64), T.double(), Kc.double(), (5, 5), logits)["semantics"]
    centre = sem[0, 0, 2, 2]
    # the wall absorbs all the light (weights sum to 1): the composite of class 2 is 10, the others 0
    assert torch.allclose(centre[:4], torch.tensor([0.0, 0.0, 10.0, 0.0], dtype=torch.float64), atol=1e-6)
    with pytest.raises(ValueError, match="needs the occupancy logits"):
        r.render_maps(torch.zeros(1, 4, 40, 40, 10, dtype=torch.float64), T.double(), Kc.double(), (5, 5))


def test_occupancy_density_undoes_the_class_weights_tilt():
    from h3o.model.density import occupancy_density

    # true posterior (free 0.9, a 0.1); a CE weighted (1, 9) is minimised by the tilted softmax
    # p_w(c) = w_c p(c) / sum = (0.5, 0.5): the adjusted density must give back p_free = 0.9
    w = torch.tensor([1.0, 9.0])
    tilted = torch.log(torch.tensor([0.5, 0.5])).view(1, 2, 1, 1, 1)
    tau = occupancy_density(tilted, 0, 0.5, w)
    assert torch.exp(-tau * 0.5).item() == pytest.approx(0.9, abs=1e-6)
    assert torch.exp(-occupancy_density(tilted, 0, 0.5) * 0.5).item() == pytest.approx(0.5, abs=1e-6)
