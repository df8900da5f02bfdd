"""The height-only baseline against brute force over all layer assignments."""

import itertools
import math

import numpy as np
import pytest
import torch

from h3o.metrics import baseline_miou, expand_baseline, height_baseline, layer_histograms


def ref_miou(pred, gt, mask, C, free):
    """Occ3D mIoU of one grid, straight from the definition."""
    sel = mask.astype(bool)
    ious = []
    for c in range(C):
        if c == free:
            continue
        tp = np.sum((pred[sel] == c) & (gt[sel] == c))
        union = np.sum((pred[sel] == c) | (gt[sel] == c))
        if union:
            ious.append(tp / union)
    return np.mean(ious) if ious else np.nan


def test_known_answer():
    # classes 0 car, 1 road, 2 free; layer 0 all road, layer 1 free with 4 cars out of 16
    gt = np.full((4, 4, 2), 2)
    gt[:, :, 0] = 1
    gt[:2, :2, 1] = 0
    mask = np.ones_like(gt, bool)
    layers = height_baseline([(gt, mask)], num_classes=3, free_id=2)
    # majority would be (road, free): mIoU (1 + 0) / 2; (road, car) gives (1 + 4/16) / 2 = 0.625
    assert layers.tolist() == [1, 0]
    pred = expand_baseline(layers, gt.shape).numpy()
    assert pred.shape == gt.shape and (pred[:, :, 1] == 0).all()
    assert ref_miou(pred, gt, mask, 3, 2) == pytest.approx(0.625)
    assert baseline_miou(layer_histograms([(gt, mask)], 3), layers, 2) == pytest.approx(0.625)


def test_random_is_local_optimum_and_beats_majority():
    rng = np.random.default_rng(5)
    C, free, shape = 4, 3, (6, 5, 3)
    data = []
    for _ in range(3):
        g = rng.choice(C, size=shape, p=[0.1, 0.2, 0.2, 0.5])
        g[:, :, 0] = np.where(rng.random(shape[:2]) < 0.8, 2, 1)
        g[rng.random(shape) < 0.05] = 255
        data.append((g, rng.random(shape) < 0.8))
    layers = height_baseline(data, num_classes=C, free_id=free).tolist()

    def score(assign):
        # the dataset mIoU needs the summed confusion, so concatenate the samples along x
        g = np.concatenate([d[0] for d in data])
        m = np.concatenate([d[1] & (d[0] != 255) for d in data])
        p = np.broadcast_to(np.array(assign)[None, None], g.shape)
        return ref_miou(p, g, m, C, free)

    best = score(layers)
    g_all = np.concatenate([d[0] for d in data])
    m_all = np.concatenate([d[1] & (d[0] != 255) for d in data])
    majority = [np.bincount(g_all[:, :, z][m_all[:, :, z]], minlength=C).argmax() for z in range(shape[2])]
    assert best >= score(majority) - 1e-12
    for z, c in itertools.product(range(shape[2]), range(C)):
        trial = list(layers)
        trial[z] = c
        assert score(trial) <= best + 1e-12
    brute = max(score(a) for a in itertools.product(range(C), repeat=shape[2]))
    assert best == pytest.approx(brute)  # on this instance the local optimum is the global one


def test_bad_input():
    with pytest.raises(ValueError, match="no training samples"):
        height_baseline([])
    with pytest.raises(ValueError, match="layer classes"):
        expand_baseline(torch.zeros(3, dtype=torch.long), (2, 2, 4))


def test_baseline_miou_equals_the_confusion_built_layer_by_layer():
    """The one-product confusion against the definition: each layer's histogram added to its class's column."""
    from h3o.metrics.occ3d import iou_from_confusion

    g = torch.Generator().manual_seed(3)
    Z, C, free = 6, 5, 4
    hist = torch.randint(0, 50, (Z, C), generator=g)
    for classes in ([0, 1, 2, 3, 4, 0], [4, 4, 4, 4, 4, 4], torch.tensor([2, 2, 1, 0, 3, 3])):
        conf = torch.zeros(C, C, dtype=torch.float64)
        for z, c in enumerate(classes):
            conf[:, int(c)] += hist[z].double()
        iou = iou_from_confusion(conf)
        expect = float(iou[[c for c in range(C) if c != free]].nanmean())
        got = baseline_miou(hist, classes, free)
        assert got == expect or (math.isnan(got) and math.isnan(expect))
