"""Loss terms that put a LiDAR label where it belongs along its ray: ray termination and line of sight, direct
point supervision of the occupancy logits, and 2D semantics that do not move the density.

The one-ray toy: a camera at (0, 0.2, 0.2) looks along ego +x; its centre label pixel has a LiDAR return at
4.2 m, in voxel (30, 20, 5) of a 0.4 m grid from (-8, -8, -2) ([4.0, 4.4) along the ray). Samples every 0.2 m from
0, not jittered, nearest reads: 4.1 and 4.3 lie in that voxel. The "right" volume holds matter in that voxel only;
the "wrong" one holds a half-transparent voxel at 2.0-2.4 m and an opaque one at 6.0-6.4 m, whose expected depth
(4.14 m) is as near the label as the right one's: the depth L1 cannot tell them apart, the new terms must.
"""

import math

import pytest
import torch

from h3o.model.heads import AuxConfig, build_heads
from h3o.model.heads.depth import DepthHeadConfig
from h3o.model.heads.points import RayPointHeadConfig, draw_free_points
from h3o.model.heads.semantics import SemanticHeadConfig
from h3o.model.heads.termination import TerminationHeadConfig, termination_loss, termination_terms, window_masks
from h3o.model.raymarch import label_windows, voxel_exit
from h3o.model.renderer import RendererConfig, VolumeRenderer

RMIN, RMAX, VOX = [-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], 0.4
SHAPE = (40, 40, 10)
K, FREE = 3, 2


def camera():
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = torch.tensor([0.0, 0.2, 0.2])
    Kmat = torch.tensor([[5.0, 0.0, 2.0], [0.0, 5.0, 2.0], [0.0, 0.0, 1.0]])  # pixel (2, 2) on the axis
    return T.expand(1, 1, 4, 4).clone(), Kmat.expand(1, 1, 3, 3).clone()


def toy_batch(cls=0):
    T, Kmat = camera()
    depth = torch.zeros(1, 1, 5, 5)
    depth[0, 0, 2, 2] = 4.2
    sem = torch.full((1, 1, 5, 5), 255, dtype=torch.uint8)
    sem[0, 0, 2, 2] = cls
    return {"cam2ego": T, "label_intrinsics": Kmat, "depth": depth, "semantics": sem}


def volume(occupied: dict[int, float], cls=0):
    """(1, K, X, Y, Z) logits: free everywhere but the voxels (ix, 20, 5) of ``occupied`` {ix: p_free}, of class ``cls``."""
    lg = torch.full((1, K, *SHAPE), -12.0, dtype=torch.float64)
    lg[:, FREE] = 12.0
    for ix, p in occupied.items():
        lg[0, :, ix, 20, 5] = -30.0
        lg[0, FREE, ix, 20, 5] = math.log(p) if p > 0 else -30.0
        lg[0, cls, ix, 20, 5] = math.log1p(-p) if p < 1 else 0.0
    return lg


RIGHT = {30: 0.0}
WRONG = {25: 0.5, 35: 0.0}


def toy_renderer(aux: AuxConfig):
    r = VolumeRenderer(RendererConfig(jitter=False, checkpoint=False, near=0.0, interpolation="nearest", surface_closing=0,
                                      density_from="occupancy", beyond_grid="supervise", distortion_weight=0.0),
                       build_heads(aux, K, K), K, RMIN, RMAX, VOX, free_id=FREE)
    return r.double().train()


def toy_losses(aux: AuxConfig, occupied: dict, cls=0, label_cls=0):
    lg = volume(occupied, cls).requires_grad_(True)
    losses, info = toy_renderer(aux)(lg, toy_batch(label_cls), logits=lg)
    return losses, info, lg


def only(**heads) -> AuxConfig:
    return AuxConfig(**{"depth": None, "semantics": None, "normals": None, **heads})


def test_expected_depth_cannot_tell_matter_in_front_of_the_surface():
    """The reason for the terms below: both volumes render a depth within 0.1 m of the label (the right one at its
    first sample in the voxel, 4.1 m; the wrong one at 4.14 m)."""
    for occ in (RIGHT, WRONG):
        losses, _, _ = toy_losses(only(depth=DepthHeadConfig(free_rays=False)), occ)
        assert float(losses["depth"]) < 0.101


def test_termination_and_line_of_sight_on_the_one_ray_toy():
    """Right: the line of sight holds no matter (optical depth ~ 24 e-6 over 10 free voxels) and voxel 30 stops the
    ray (optical depth 2 x 0.2 m x 30/0.4 m = 30): loss ~ 0. Wrong: the line of sight crosses the half-transparent
    voxel (optical depth -ln 0.5), and voxel 30 is free: its optical depth is x = 0.4 m x (-ln p_free) / 0.4 m,
    its termination part -ln(1 - exp(-x)), about 23 for p_free = 1 - 7.6e-11."""
    losses, info, _ = toy_losses(only(termination=TerminationHeadConfig()), RIGHT)
    assert float(losses["termination"]) < 1e-3
    assert info["rays/termination_surface"] == 1 and info["rays/termination_free"] == 0 and info["termination/window_samples"] == 2
    losses, _, lg = toy_losses(only(termination=TerminationHeadConfig()), WRONG)
    x = -float(torch.log_softmax(lg.detach()[0, :, 30, 20, 5], 0)[FREE])
    assert float(losses["termination"]) == pytest.approx(math.log(2.0) - math.log(-math.expm1(-x)), rel=1e-6)
    losses["termination"].backward()
    g = lg.grad[0, FREE, :, 20, 5]
    assert g[25] < 0 and g[30] > 0  # the voxel in front pushed towards free, the surface voxel towards occupied
    assert g[35] == 0  # behind the surface: not read


def test_termination_free_space_ray():
    """A sky pixel (depth < 0): every sample in the grid is line of sight; a volume with one voxel of p_free 0.5 on
    the axis has optical depth ln 2."""
    aux = only(termination=TerminationHeadConfig())
    batch = toy_batch()
    batch["depth"][0, 0, 2, 2] = -1.0
    lg = volume({25: 0.5})
    losses, info = toy_renderer(aux)(lg, batch, logits=lg)
    assert float(losses["termination"]) == pytest.approx(math.log(2.0), rel=1e-4)
    assert info["rays/termination_free"] == 1 and info["rays/termination_surface"] == 0


def test_ray_points_on_the_one_ray_toy():
    """Right volume and class: ~0. The surface voxel of class 1 against the label's class 0 costs -ln p(0) there
    (p(0) = e^-30 / (1 + e^-30) ... ~ e^-30): about 30; the free points read only free voxels in both."""
    aux = only(ray_points=RayPointHeadConfig(free_points=8, target="pixel"))
    losses, info, _ = toy_losses(aux, RIGHT)
    assert float(losses["ray_points"]) < 1e-4
    assert info["rays/ray_points_free_points"] == 8 and info["rays/ray_points_surface_points"] == 2
    losses, _, _ = toy_losses(aux, RIGHT, cls=1)
    assert float(losses["ray_points"]) == pytest.approx(30.0, abs=0.01)
    losses, _, lg = toy_losses(only(ray_points=RayPointHeadConfig(free_points=40, target="pixel")), WRONG)
    losses["ray_points"].backward()
    assert lg.grad[0, FREE, 25, 20, 5] < 0  # the voxel in front is pushed to free
    assert lg.grad[0, 0, 30, 20, 5] < 0  # the empty surface voxel to the label's class


def test_semantics_without_geometry_gradient_leaves_the_density_alone():
    """``geometry_grad: false``: the 2D semantic loss's gradient reaches the class logits at the samples, never the
    free logit through the weights. With it (the paper's), the free logit of the voxel in front moves too."""
    grads = {}
    for geo in (True, False):
        aux = only(semantics=SemanticHeadConfig(from_occupancy=True, class_weighted=False, geometry_grad=geo))
        losses, _, lg = toy_losses(aux, WRONG, cls=1)
        losses["semantics"].backward()
        grads[geo] = lg.grad[0, :, :, 20, 5]
    # without it, every sample's gradient is its weight times the one gradient of the composited logits: voxels 25 and
    # 35 get parallel gradients (weights 0.5 and 0.5 of the ray); with it, voxel 25's also carries the density path
    def cos(g):
        return float(torch.nn.functional.cosine_similarity(g[:, 25], g[:, 35], dim=0))

    assert cos(grads[False]) == pytest.approx(1.0, abs=1e-9)
    assert float(grads[False][:, 25].norm()) == pytest.approx(float(grads[False][:, 35].norm()), rel=1e-6)
    assert cos(grads[True]) < 0.99  # 0.94 here
    assert torch.allclose(grads[False][:, :25], torch.zeros(K, 25, dtype=torch.float64), atol=1e-12)  # no weight there


def test_label_windows_and_voxel_exit_by_hand():
    """Rays along +x from (0, 0.2, 0.2): a return at 4.2 m whose ray first enters another return's voxel at 2.0 m
    (voxel 25): its entry span [2.0, 2.4), its point's voxel's [4.0, 4.4); sky, no label, a point beyond the grid."""
    o = torch.tensor([[0.0, 0.2, 0.2]] * 4, dtype=torch.float64)
    d = torch.tensor([[1.0, 0.0, 0.0]] * 4, dtype=torch.float64)
    voxel = torch.tensor([(25 * 40 + 20) * 10 + 5] * 4)
    assert torch.allclose(voxel_exit(o, d, voxel, RMIN, VOX, SHAPE), torch.full((4,), 2.4, dtype=torch.float64))
    t_hit = torch.tensor([2.0, 2.0, float("inf"), 2.0], dtype=torch.float64)
    hit = torch.tensor([True, True, False, True])
    depth = torch.tensor([4.2, -1.0, 0.0, 9.0], dtype=torch.float64)  # surface, sky, no label, beyond the grid (t_far 8)
    w = label_windows(o, d, t_hit, hit, voxel, depth, torch.full((4,), 8.0, dtype=torch.float64), RMIN, VOX, SHAPE)
    assert w[0].tolist() == [2.0, pytest.approx(2.4), pytest.approx(4.0), pytest.approx(4.4)]
    assert torch.isinf(w[1]).all() and torch.isnan(w[2]).all() and torch.isinf(w[3]).all()


def test_termination_terms_gradcheck():
    torch.manual_seed(0)
    t = torch.linspace(0.1, 3.9, 20, dtype=torch.float64).expand(3, 20)
    valid = torch.ones(3, 20, dtype=torch.bool)
    window = torch.tensor([[1.0, 1.4], [float("inf"), float("inf")], [2.0, 2.4]], dtype=torch.float64)
    before, within = window_masks(t, valid, window)
    assert within.sum(1).tolist() == [2, 0, 2] and before.sum(1).tolist() == [5, 20, 10]
    keep = torch.tensor([True, True, True])

    def f(optical):
        return termination_loss(termination_terms(optical, before, within), window, keep, 0.7)[0]

    optical = (torch.rand(3, 20, dtype=torch.float64) * 0.3 + 0.01).requires_grad_(True)
    assert torch.autograd.gradcheck(f, (optical,))
    # by hand: the mean over rays of 0.7 x (before) - ln(1 - exp(-within)); the free ray has only its first part
    o = optical.detach()
    by_hand = [0.7 * o[0, :5].sum() - math.log(1 - math.exp(-o[0, 5:7].sum())), 0.7 * o[1].sum(),
               0.7 * o[2, :10].sum() - math.log(1 - math.exp(-o[2, 10:12].sum()))]
    assert float(f(o)) == pytest.approx(sum(float(x) for x in by_hand) / 3, rel=1e-10)


def test_free_points_drawn_evenly_or_at_random():
    before = torch.zeros(2, 10, dtype=torch.bool)
    before[0, :8] = True
    before[1, :2] = True
    even = draw_free_points(before, 4, random=False)
    assert even.sum(1).tolist() == [4, 2] and not (even & ~before).any()
    assert even[0].nonzero().flatten().tolist() == [0, 2, 4, 6]
    torch.manual_seed(0)
    rand = draw_free_points(before, 3, random=True)
    assert rand.sum(1).tolist() == [3, 2] and not (rand & ~before).any()


def test_occupied_voxels_are_never_line_of_sight():
    """``samples_on_surface``: a sample's voxel read from its grid_sample coordinates ((z, y, x) in [-1, 1]); a sample
    in a voxel holding a LiDAR point is not ``before`` its ray's window (the return there says occupied)."""
    from h3o.model.raymarch import points_to_grid_coords
    from h3o.model.renderer import samples_on_surface

    surface = torch.zeros(SHAPE, dtype=torch.bool)
    surface[25, 20, 5] = True
    ego = torch.tensor([[[2.1, 0.2, 0.2], [2.3, 0.2, 0.2], [2.5, 0.2, 0.2], [2.1, 0.6, 0.2]]], dtype=torch.float64)
    on = samples_on_surface(points_to_grid_coords(ego, RMIN, RMAX), surface)
    assert on.tolist() == [[True, True, False, False]]
    t = torch.tensor([[2.1, 2.3, 2.5, 4.1]], dtype=torch.float64)
    window = torch.tensor([[4.0, 4.4]], dtype=torch.float64)
    before, within = window_masks(t, torch.ones_like(on), window, on)
    assert before.tolist() == [[False, False, True, False]] and within.tolist() == [[False, False, False, True]]


def test_point_window_places_every_return_where_entry_stops_at_the_first():
    """Two cameras on the axis, at x = 0 and x = -2, each with a return at 4.2 m: in voxels 30 and 25. Camera A's ray
    enters voxel 25 (B's return) first. A volume with voxel 25 alone occupied satisfies the 'entry' windows (both rays
    stop at their first surface voxel) but not the 'point' ones, which ask A's return voxel (30) to be occupied too;
    with both occupied, the 'point' loss is ~0: under ``occupied_wins`` A's line of sight does not cross voxel 25 as free."""
    T, Kmat = camera()
    TB = T.clone()
    TB[0, 0, 0, 3] = -2.0
    depth = torch.zeros(1, 2, 5, 5)
    depth[0, :, 2, 2] = 4.2
    batch = {"cam2ego": torch.cat([T, TB], 1), "label_intrinsics": Kmat.expand(1, 2, 3, 3).clone(), "depth": depth}
    losses = {}
    for window in ("entry", "point"):
        for name, occ in (("front", {25: 0.0}), ("both", {25: 0.0, 30: 0.0})):
            lg = volume(occ)
            out, info = toy_renderer(only(termination=TerminationHeadConfig(window=window)))(lg, batch, logits=lg)
            losses[window, name] = float(out["termination"])
            assert info["rays/termination_surface"] == 2
    assert losses["entry", "front"] < 1e-3 and losses["point", "front"] > 10.0
    assert losses["point", "both"] < 1e-3


def test_full_maps_render_without_label_windows():
    """``render_maps`` (validation's reconstruction maps, the pictures) casts every pixel without labels: the terms
    render zeros there and the other heads their maps."""
    aux = only(depth=DepthHeadConfig(), termination=TerminationHeadConfig(), ray_points=RayPointHeadConfig())
    T, Kmat = camera()
    lg = volume(RIGHT)
    maps = toy_renderer(aux).eval().render_maps(lg, T, Kmat, (5, 5), logits=lg)
    assert maps["termination"].shape == (1, 1, 5, 5, 3) and not maps["termination"].any()
    assert maps["ray_points"].shape == (1, 1, 5, 5, 2 * K + 2) and not maps["ray_points"].any()
    assert float(maps["depth"][0, 0, 2, 2, 0]) == pytest.approx(4.1, abs=1e-6)
