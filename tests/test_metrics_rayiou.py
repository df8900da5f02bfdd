"""RayIoU: the voxel traversal and the metric against independent numpy references."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from h3o.metrics import RayIoU, cast_rays, lidar_ray_directions
from h3o.metrics.rayiou import lidar_pitch_angles, rays_in_voxel_units

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "occ3d_sample" / "labels.npz"


def ref_first_hit(occ, o, d):
    """First occupied voxel along a ray from its sorted boundary crossings (not a DDA walk).

    All parameters t > 0 where the ray crosses a voxel plane are collected and sorted; the voxel of each
    interval is the one holding the interval's midpoint. Returns (exit depth, voxel, hit).
    """
    ts = [0.0]
    for a in range(3):
        if d[a] != 0:
            planes = np.arange(0, occ.shape[a] + 1)
            t = (planes - o[a]) / d[a]
            ts.extend(t[t > 0].tolist())
    ts = np.unique(ts)
    last = None
    for t0, t1 in zip(ts[:-1], ts[1:]):
        v = np.floor(o + d * (t0 + t1) / 2).astype(int)
        if np.any(v < 0) or np.any(v >= occ.shape):
            break
        last = (t1, tuple(v))
        if occ[tuple(v)]:
            return t1, tuple(v), True
    return last[0], last[1], False


def test_cast_rays_against_crossing_reference():
    rng = np.random.default_rng(0)
    occ = rng.random((12, 10, 6)) < 0.04
    n = 300
    o = rng.random((n, 3)) * np.array([12, 10, 6])
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    depth, index, hit = cast_rays(torch.from_numpy(occ), torch.from_numpy(o), torch.from_numpy(d))
    assert 50 < int(hit.sum()) < n - 50
    for i in range(n):
        t, v, h = ref_first_hit(occ, o[i], d[i])
        assert bool(hit[i]) == h and tuple(index[i].tolist()) == v, i
        assert depth[i].item() == pytest.approx(t, abs=1e-9)


def test_cast_rays_known_answers():
    occ = torch.zeros(10, 3, 3, dtype=torch.bool)
    occ[5] = True
    o = torch.tensor([[0.5, 1.5, 1.5], [0.5, 1.5, 1.5], [5.5, 1.5, 1.5]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]], dtype=torch.float64)
    depth, index, hit = cast_rays(occ, o, d)
    assert depth.tolist() == [5.5, 0.5, 0.5]  # leaves the wall voxel at x = 6; -x leaves the grid at 0
    assert hit.tolist() == [True, False, True] and index.tolist() == [[5, 1, 1], [0, 1, 1], [5, 1, 1]]
    with pytest.raises(ValueError, match="inside the grid"):
        cast_rays(occ, torch.tensor([[10.5, 1.0, 1.0]], dtype=torch.float64), d[:1])


def test_ray_pattern():
    pitches = lidar_pitch_angles()
    assert len(pitches) == 39 and pitches[0] == pytest.approx(-math.pi / 4)
    assert pitches[-2] < 0.21 <= pitches[-1]
    dirs = lidar_ray_directions()
    assert dirs.shape == (39 * 360, 3)
    torch.testing.assert_close(dirs.norm(dim=1), torch.ones(len(dirs)))
    assert lidar_ray_directions(36).shape == (39 * 36, 3)


def test_rayiou_hand_computed():
    # grid of 1 m voxels, classes 0, 1 and free = 2; rays along +x and -x from (2.5, 1.5, 1.5)
    gt = torch.full((10, 3, 3), 2)
    gt[5] = 1
    pred = torch.full((10, 3, 3), 2)
    pred[7] = 1
    pred[0, 1, 1] = 0  # hit by the -x ray, whose GT is free: that ray is not evaluated
    dirs = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]])
    m = RayIoU(num_classes=3, free_id=2, voxel_size=1.0, range_min=(0, 0, 0), origin=(2.5, 1.5, 1.5), ray_directions=dirs)
    m.update(pred[None], gt[None])
    out = m.compute()
    # depth 3.5 vs 5.5: error 2 m is a TP only below 4 m (strict); class 0 has no evaluated ray -> NaN
    assert out["rayiou_at"].tolist() == [0.0, 0.0, 1.0]
    assert out["rayiou"].item() == pytest.approx(1 / 3)
    assert np.isnan(out["per_class"][:, 0]).all()
    assert out["gt_count"].tolist() == [0, 1, 0] and out["pred_count"].tolist() == [0, 1, 0]


def ref_rayiou(preds, gts, origins, dirs, rmin, vs, C, free, thresholds=(1, 2, 4)):
    """SparseOcc's calc_rayiou with per-ray loops over the crossing-reference traversal."""
    gt_cnt, pr_cnt, tp = np.zeros(C), np.zeros(C), np.zeros((len(thresholds), C))
    for p, g, org in zip(preds, gts, origins):
        o, d = rays_in_voxel_units(torch.as_tensor(org, dtype=torch.float64), dirs, rmin, vs)
        for oi, di in zip(o.numpy(), d.numpy()):
            tg, vg, hg = ref_first_hit(g != free, oi, di)
            tp_, vp, hp = ref_first_hit(p != free, oi, di)
            cg = g[vg] if hg else free
            cp = p[vp] if hp else free
            if cg == free:
                continue
            gt_cnt[cg] += 1
            pr_cnt[cp] += 1
            for k, thr in enumerate(thresholds):
                if cg == cp and abs(tg - tp_) * vs < thr:
                    tp[k, cg] += 1
    iou = tp / (gt_cnt + pr_cnt - tp)
    iou = np.delete(iou, free, axis=1)
    return np.nanmean(iou), gt_cnt, pr_cnt, tp


def test_rayiou_random_against_reference():
    rng = np.random.default_rng(1)
    shape, C, free, vs, rmin = (14, 12, 5), 4, 3, 0.5, (-3.5, -3.0, -1.0)
    preds, gts, origins = [], [], []
    for _ in range(2):
        g = np.where(rng.random(shape) < 0.08, rng.integers(0, 3, shape), free)
        g[:, :, 0] = 2  # a ground layer
        p = g.copy()
        flip = rng.random(shape) < 0.3
        p[flip] = np.where(rng.random(shape) < 0.1, rng.integers(0, 3, shape), free)[flip]
        p = np.roll(p, 1, axis=0) if rng.random() < 0.5 else p
        preds.append(p)
        gts.append(g)
        origins.append(rng.uniform([-1, -1, 0.5], [1, 1, 1.0], size=(2, 3)))
    dirs = lidar_ray_directions(24)
    m = RayIoU(num_classes=C, free_id=free, voxel_size=vs, range_min=rmin, ray_directions=dirs)
    for p, g, org in zip(preds, gts, origins):
        m.update(torch.from_numpy(p)[None], torch.from_numpy(g)[None], [torch.from_numpy(org)])
    out = m.compute()
    ref, gt_cnt, pr_cnt, tp = ref_rayiou(preds, gts, origins, dirs, rmin, vs, C, free)
    assert out["gt_count"].tolist() == gt_cnt.tolist()
    assert out["pred_count"].tolist() == pr_cnt.tolist()
    assert out["tp_count"].tolist() == tp.tolist()
    assert 0.05 < ref < 0.95
    assert out["rayiou"].item() == pytest.approx(ref, abs=1e-12)


def test_rayiou_real_fixture():
    g = torch.from_numpy(np.load(FIXTURE)["semantics"]).long()
    m = RayIoU()
    m.update(g[None], g[None])
    out = m.compute()
    assert out["rayiou"].item() == 1.0 and out["gt_count"].sum() > 10000
    m.reset()
    m.update(torch.full_like(g, 17)[None], g[None])  # empty prediction
    assert m.compute()["rayiou"].item() == 0.0
    with pytest.raises(ValueError, match="labels must be in"):
        m.update(torch.full_like(g, 18)[None], g[None])
