"""Reconstruction precision / recall / F-score against a brute-force numpy reference of the official Occ3D
definition (float64 centres ``i * 0.4 + 0.2 + range_min``, strict threshold, eps in the harmonic mean)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from h3o.metrics import ReconstructionFScore

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "occ3d_sample" / "labels.npz"


def ref_prf(pred, gt, mask, thr, vs=0.4, free=17, rmin=(-40.0, -40.0, -1.0)):
    """One sample, from the definition: float centres, all-pairs distances, strict threshold."""
    sel = np.ones(gt.shape, bool) if mask is None else mask.astype(bool)

    def centres(lab):
        i = np.argwhere((lab != free) & (lab != 255) & sel)
        return np.stack([i[:, a] * vs + vs / 2 + rmin[a] for a in range(3)], 1)

    a, b = centres(pred), centres(gt)
    if len(a) == 0:
        return 0.0, 0.0, 0.0
    if len(b) == 0:
        p = r = 0.0
    else:
        d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
        p = np.mean(d.min(1) < thr)
        r = np.mean(d.min(0) < thr)
    f = 2.0 / (1.0 / (p + 1e-8) + 1.0 / (r + 1e-8))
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
    # threshold 0.4 m strictly: the diagonal neighbour (0.566 m) does not match; P = 1/2, R = 1
    assert out["precision"].item() == 0.5 and out["recall"].item() == 1.0
    assert out["fscore"].item() == pytest.approx(2 / (1 / (0.5 + 1e-8) + 1 / (1 + 1e-8)), abs=1e-12)
    # 0.6 m covers the diagonal neighbour
    out = run([pred], [gt], [None], threshold=0.6)
    assert out["fscore"].item() == pytest.approx(1.0, abs=1e-8)


def test_float_centres_decide_face_neighbours():
    """Face neighbours 0.4 m apart match or not depending on how the float64 centres round, as in the
    official script: along x from -40, centres -39.8 and -39.4 differ by 0.39999999999999858 (< 0.4,
    counts); along z from -1, centres -0.8 and -0.3999999999999999 (k = 0, 1) differ by 0.40000000000000013
    (does not count), while k = 1, 2 differ by 0.3999999999999999 (counts)."""
    x0, x1 = 0 * 0.4 + 0.2 + -40.0, 1 * 0.4 + 0.2 + -40.0
    assert x1 - x0 < 0.4
    z0, z1, z2 = (k * 0.4 + 0.2 + -1.0 for k in (0, 1, 2))
    assert z2 - z1 < 0.4 < z1 - z0
    free = np.full((2, 1, 8), 17)
    a, b = free.copy(), free.copy()
    a[0, 0, 0], b[1, 0, 0] = 4, 4  # x face neighbours: match
    assert run([a], [b], [None])["fscore"].item() == pytest.approx(1.0, abs=1e-7)
    a, b = free.copy(), free.copy()
    a[0, 0, 1], b[0, 0, 2] = 4, 4  # z 1 -> 2: match
    assert run([a], [b], [None])["fscore"].item() == pytest.approx(1.0, abs=1e-7)
    a, b = free.copy(), free.copy()
    a[0, 0, 0], b[0, 0, 1] = 4, 4  # z 0 -> 1: no match
    out = run([a], [b], [None])
    assert out["precision"].item() == 0.0 and out["recall"].item() == 0.0 and out["fscore"].item() < 1e-7
    # and a threshold a little above the voxel size matches every face neighbour
    assert run([a], [b], [None], threshold=0.41)["fscore"].item() == pytest.approx(1.0, abs=1e-7)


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
    # empty prediction scores exactly 0; empty GT scores P = R = 0 and F = eps; all count in the mean
    for p, g in ((free, one), (free, free)):
        out = run([p], [g], [None])
        assert [out[k].item() for k in ("precision", "recall", "fscore")] == [0.0, 0.0, 0.0]
    out = run([one], [free], [None])
    assert out["precision"].item() == 0.0 and out["recall"].item() == 0.0
    assert out["fscore"].item() == pytest.approx(1e-8, rel=1e-6)
    out = run([one, free], [one, one], [None, None])
    assert out["fscore"].item() == pytest.approx(0.5, abs=1e-8) and out["num_samples"].item() == 2
    # mask all false: both sides empty -> 0; 255 is void like free
    assert run([one], [one], [np.zeros(shape, bool)])["fscore"].item() == 0.0
    assert run([np.where(one == 17, 255, one)], [one], [None])["fscore"].item() == pytest.approx(1.0, abs=1e-7)
    # the class does not matter, only occupancy
    other = one.copy()
    other[1, 1, 0] = 4
    assert run([other], [one], [None])["fscore"].item() == pytest.approx(1.0, abs=1e-7)
    with pytest.warns(UserWarning, match="before the ``update``"):
        assert np.isnan(ReconstructionFScore().compute()["fscore"].item())


def test_real_fixture_against_itself():
    z = np.load(FIXTURE)
    out = run([z["semantics"]], [z["semantics"]], [z["mask_camera"]])
    assert out["precision"].item() == 1.0 and out["recall"].item() == 1.0
    assert out["fscore"].item() == pytest.approx(1.0, abs=1e-8)
    # occupied_points: metres, voxel centres
    pts = ReconstructionFScore().occupied_points(np.full((2, 2, 2), 17))
    assert pts.shape == (0, 3)
    g = np.full((2, 2, 2), 17)
    g[1, 0, 1] = 3
    np.testing.assert_allclose(ReconstructionFScore().occupied_points(g), [[-39.4, -39.8, -0.4]])
