"""Reconstruction precision / recall / F-score against a brute-force numpy reference."""

from pathlib import Path

import numpy as np
import pytest
import torch

from h3o.metrics import ReconstructionFScore

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "occ3d_sample" / "labels.npz"


def ref_prf(pred, gt, mask, thr, vs=0.4, free=17):
    """One sample, from the definition: occupied centres, all-pairs distances, strict threshold."""
    sel = np.ones(gt.shape, bool) if mask is None else mask.astype(bool)
    a = np.argwhere((pred != free) & sel).astype(float)
    b = np.argwhere((gt != free) & sel).astype(float)
    if len(a) == 0 or len(b) == 0:
        return 0.0, 0.0, 0.0
    # distances in voxel units are sqrt(integer): exact, compared with thr / vs
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    p = np.mean(d.min(1) < thr / vs)
    r = np.mean(d.min(0) < thr / vs)
    f = 0.0 if p == 0 or r == 0 else 2 * p * r / (p + r)
    return p, r, f


def run(preds, gts, masks, **kw):
    m = ReconstructionFScore(**kw)
    for p, g, k in zip(preds, gts, masks):
        m.update(torch.from_numpy(p)[None], torch.from_numpy(g)[None], None if k is None else torch.from_numpy(k)[None])
    return m.compute()


def test_hand_computed_2x2x1():
    free = np.full((2, 2, 1), 17)
    gt = free.copy()
    gt[0, 0] = 4
    pred = gt.copy()
    pred[1, 1] = 4
    out = run([pred], [gt], [None])
    # threshold 0.4 m strictly: only the shared voxel matches; P = 1/2, R = 1, F = 2/3
    assert out["precision"].item() == 0.5 and out["recall"].item() == 1.0
    assert out["fscore"].item() == pytest.approx(2 / 3, abs=1e-12)
    # 0.6 m covers the diagonal neighbour (0.566 m)
    out = run([pred], [gt], [None], threshold=0.6)
    assert out["fscore"].item() == 1.0
    # a face neighbour at exactly the threshold does not count (strict)
    shifted = free.copy()
    shifted[1, 0] = 4
    out = run([shifted], [gt], [None])
    assert out["fscore"].item() == 0.0
    out = run([shifted], [gt], [None], threshold=0.41)
    assert out["fscore"].item() == 1.0


@pytest.mark.parametrize("thr", [None, 0.5, 0.6])
def test_random_against_reference(thr):
    rng = np.random.default_rng(7)
    shape = (10, 9, 4)
    preds, gts, masks = [], [], []
    for _ in range(4):
        gts.append(np.where(rng.random(shape) < 0.15, rng.integers(0, 17, shape), 17))
        preds.append(np.where(rng.random(shape) < 0.15, rng.integers(0, 17, shape), 17))
        masks.append(rng.random(shape) < 0.8)
    out = run(preds, gts, masks, threshold=thr)
    ref = np.array([ref_prf(p, g, m, 0.4 if thr is None else thr) for p, g, m in zip(preds, gts, masks)])
    assert 0 < ref[:, 2].mean() < 1
    for i, k in enumerate(("precision", "recall", "fscore")):
        assert out[k].item() == pytest.approx(ref[:, i].mean(), abs=1e-10), k
    assert out["num_samples"].item() == 4


def test_edge_cases_and_averaging():
    shape = (3, 3, 2)
    free = np.full(shape, 17)
    one = free.copy()
    one[1, 1, 0] = 11
    # empty prediction scores 0; empty GT scores 0; both empty score 0; all count in the mean
    for p, g in ((free, one), (one, free), (free, free)):
        out = run([p], [g], [None])
        assert [out[k].item() for k in ("precision", "recall", "fscore")] == [0.0, 0.0, 0.0]
    out = run([one, free], [one, one], [None, None])
    assert out["fscore"].item() == 0.5 and out["num_samples"].item() == 2
    # mask all false: both sides empty -> 0
    out = run([one], [one], [np.zeros(shape, bool)])
    assert out["fscore"].item() == 0.0
    # the class does not matter, only occupancy
    other = one.copy()
    other[1, 1, 0] = 4
    assert run([other], [one], [None])["fscore"].item() == 1.0
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert np.isnan(ReconstructionFScore().compute()["fscore"].item())


def test_real_fixture_against_itself():
    z = np.load(FIXTURE)
    out = run([z["semantics"]], [z["semantics"]], [z["mask_camera"]])
    assert out["fscore"].item() == 1.0 and out["precision"].item() == 1.0 and out["recall"].item() == 1.0
    # occupied_points: metres, voxel centres
    pts = ReconstructionFScore().occupied_points(np.full((2, 2, 2), 17))
    assert pts.shape == (0, 3)
    g = np.full((2, 2, 2), 17)
    g[1, 0, 1] = 3
    np.testing.assert_allclose(ReconstructionFScore().occupied_points(g), [[-39.4, -39.8, -0.4]])
