"""Reconstruction scores of the rendered 2D maps: hand-computed answers and summable (DDP-style) state."""

import math

import pytest
import torch

from h3o.metrics import DepthScores, NormalScores, SemanticScores2D
from h3o.metrics.reconstruction import build_reconstruction_metrics, reconstruction_results, update_from_maps
from h3o.model.heads import AuxConfig, build_heads
from h3o.model.heads.depth import DepthHeadConfig


def heads_of(*names, **depth):
    """The built heads of ``names`` (each head declares its score); ``depth``: DepthHeadConfig options."""
    aux = AuxConfig(**{f: (DepthHeadConfig(**depth) if f == "depth" else getattr(AuxConfig(), f)) if f in names else None
                       for f in ("depth", "semantics", "normals")})
    return build_heads(aux, feat_channels=4, num_classes=4)


def test_depth_known_answer():
    m = DepthScores()
    # labels 10, 20, 4, 0 (no label), 5; predictions 11, 15, 4, 7, 0
    pred = torch.tensor([11.0, 15.0, 4.0, 7.0, 0.0])
    target = torch.tensor([10.0, 20.0, 4.0, 0.0, 5.0])
    m.update(pred, target)
    r = m.compute()
    # |d-d*|/d*: 0.1, 0.25, 0, 1 (pred 0)  -> mean 1.35 / 4
    assert r["count"] == 4
    assert r["abs_rel"] == pytest.approx(1.35 / 4)
    # squared errors 1, 25, 0, 25 -> sqrt(51 / 4)
    assert r["rmse"] == pytest.approx(math.sqrt(51 / 4))
    # ratios 1.1 (in), 1.333 (out), 1 (in), pred 0 (out) -> 2 / 4
    assert r["delta1"] == pytest.approx(0.5)


def test_depth_valid_mask_and_empty():
    m = DepthScores()
    with pytest.warns(UserWarning):  # torchmetrics: compute before update
        assert math.isnan(m.compute()["abs_rel"])
    m.reset()
    m.update(torch.tensor([2.0, 100.0]), torch.tensor([2.0, 1.0]), torch.tensor([True, False]))
    r = m.compute()
    assert r["count"] == 1 and r["abs_rel"] == 0.0 and r["delta1"] == 1.0


def test_semantics_known_answer():
    # 3 classes + free (id 3); label 255 = no label
    m = SemanticScores2D(num_classes=4, free_id=3)
    target = torch.tensor([0, 0, 1, 1, 255, 0])
    pred = torch.tensor([0, 1, 1, 3, 2, 0])
    m.update(pred, target)
    r = m.compute()
    # class 0: TP 2, FN 1 -> 2/3; class 1: TP 1, FP 1, FN 1 -> 1/3; class 2: absent (the 255 pixel
    # does not count) -> NaN, left out; free: not averaged. mIoU = (2/3 + 1/3) / 2
    assert r["per_class_iou"][0] == pytest.approx(2 / 3)
    assert r["per_class_iou"][1] == pytest.approx(1 / 3)
    assert math.isnan(float(r["per_class_iou"][2]))
    assert r["miou"] == pytest.approx(0.5)


def test_semantics_scores_are_argmaxed():
    m = SemanticScores2D(num_classes=3, free_id=2)
    scores = torch.tensor([[5.0, 0.0, 0.0], [0.0, 0.0, 9.0]])
    m.update(scores, torch.tensor([0, 1]))
    cm = m.compute()["confusion"]
    assert cm[0, 0] == 1 and cm[1, 2] == 1 and cm.sum() == 2


def test_normals_known_answer():
    m = NormalScores()
    target = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0]])
    s = math.sin(math.radians(20.0))
    c = math.cos(math.radians(20.0))
    pred = torch.tensor([[0.0, 0.0, 3.0], [1.0, 0.0, 0.0], [0.0, 2 * s, 2 * c], [1.0, 0.0, 0.0]])
    m.update(pred, target)
    r = m.compute()
    # angles 0, 90, 20 degrees (the zero label does not count); within 30: 2 of 3
    assert r["count"] == 3
    assert r["mean_angle_deg"] == pytest.approx(110.0 / 3, abs=1e-6)
    assert r["within_30deg"] == pytest.approx(2 / 3)


def _random_maps(seed, B=2, N=2, h=3, w=4, K=4):
    g = torch.Generator().manual_seed(seed)
    depth = torch.rand(B, N, h, w, generator=g) * 10
    depth[..., 0] = 0.0
    sem = torch.randint(0, K - 1, (B, N, h, w), generator=g)
    sem[..., 1] = 255
    normals = torch.randn(B, N, 3, h, w, generator=g)
    normals[..., 2] = 0.0
    batch = {"depth": depth, "semantics": sem, "normals": normals}
    maps = {
        "depth": torch.stack([torch.rand(B, N, h, w, generator=g) * 10, torch.full((B, N, h, w), 8.0)], -1),
        "semantics": torch.randn(B, N, h, w, K, generator=g),
        "normals": torch.randn(B, N, h, w, 3, generator=g),
    }
    return maps, batch


def test_two_instances_summed_equal_one_over_all_data():
    """What DDP does (states summed over ranks) equals one process over all the samples."""
    heads, K = heads_of("depth", "semantics", "normals"), 4
    data = [_random_maps(s) for s in range(4)]
    single = build_reconstruction_metrics(heads, K, free_id=3)
    for maps, batch in data:
        update_from_maps(single, maps, batch, heads)
    ranks = [build_reconstruction_metrics(heads, K, free_id=3) for _ in range(2)]
    for i, (maps, batch) in enumerate(data):
        update_from_maps(ranks[i % 2], maps, batch, heads)
    half = reconstruction_results(ranks[0], heads)
    merged = build_reconstruction_metrics(heads, K, free_id=3)
    for name, metric in merged.items():
        for state in metric._defaults:
            setattr(metric, state, getattr(ranks[0][name], state) + getattr(ranks[1][name], state))
        metric._update_count = 1
    want, got = reconstruction_results(single, heads), reconstruction_results(merged, heads)
    assert set(want) == {"depth_abs_rel", "depth_rmse", "depth_delta1", "semantics_miou", "normals_mean_angle_deg", "normals_within_30deg"}
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-12), k
    assert any(half[k] != pytest.approx(want[k]) for k in want)  # one rank alone differs


def test_depth_inside_grid_only_uses_t_far():
    maps = {"depth": torch.tensor([[[[[5.0, 8.0], [30.0, 8.0]]]]])}  # (1, 1, 1, 2, 2)
    batch = {"depth": torch.tensor([[[[5.0, 20.0]]]])}
    heads = heads_of("depth")
    m = build_reconstruction_metrics(heads, 4, 3)
    update_from_maps(m, maps, batch, heads)
    assert m["depth"].compute()["count"] == 1  # the label at 20 m lies beyond the grid (t_far 8 m)
    outside = heads_of("depth", inside_grid_only=False, free_rays=False)
    m2 = build_reconstruction_metrics(outside, 4, 3)
    update_from_maps(m2, maps, batch, outside)
    assert m2["depth"].compute()["count"] == 2
    assert reconstruction_results(m2, outside)["depth_abs_rel"] == pytest.approx(0.5 * 10 / 20)
