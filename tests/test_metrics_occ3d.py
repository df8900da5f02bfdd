"""Occ3D mIoU and SemanticKITTI SSC metrics against independent numpy references."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torchmetrics.classification import MulticlassJaccardIndex

from h3o.metrics import Occ3DMIoU, SSCMetric

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "occ3d_sample" / "labels.npz"


def ref_occ3d(preds, gts, masks, C=18, free=17):
    """Per-class IoU and mIoU written from the Occ3D definition with plain per-class loops."""
    tp, fp, fn = np.zeros(C), np.zeros(C), np.zeros(C)
    for p, g, m in zip(preds, gts, masks):
        sel = np.ones(g.shape, bool) if m is None else m.astype(bool)
        p, g = p[sel], g[sel]
        for c in range(C):
            tp[c] += np.sum((p == c) & (g == c))
            fp[c] += np.sum((p == c) & (g != c))
            fn[c] += np.sum((p != c) & (g == c))
    iou = [tp[c] / (tp[c] + fp[c] + fn[c]) if tp[c] + fp[c] + fn[c] > 0 else np.nan for c in range(C)]
    iou = np.array([v for c, v in enumerate(iou) if c != free])
    miou = np.nan if np.all(np.isnan(iou)) else np.nanmean(iou)
    return iou, miou


def run_occ3d(preds, gts, masks, C=18, free=17):
    m = Occ3DMIoU(C, free)
    for p, g, k in zip(preds, gts, masks):
        m.update(torch.from_numpy(p)[None], torch.from_numpy(g)[None], None if k is None else torch.from_numpy(k)[None])
    return m.compute()


def test_occ3d_hand_computed_2x2x1():
    # classes: 0 car, 1 road, 2 free
    gt = np.array([[[0], [2]], [[1], [1]]])
    pred = np.array([[[0], [0]], [[2], [1]]])
    out = run_occ3d([pred], [gt], [None], C=3, free=2)
    # car: TP 1, FP 1 (car predicted on free) -> 1/2; road: TP 1, FN 1 (free predicted on road) -> 1/2
    assert out["per_class_iou"].tolist() == [0.5, 0.5]
    assert out["miou"].item() == 0.5
    mask = np.array([[[True], [False]], [[True], [True]]])
    out = run_occ3d([pred], [gt], [mask], C=3, free=2)
    assert out["per_class_iou"].tolist() == [1.0, 0.5]
    assert out["miou"].item() == 0.75
    assert out["confusion"].tolist() == [[1, 0, 0], [0, 1, 1], [0, 0, 0]]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_occ3d_random_against_reference_and_torchmetrics(seed):
    rng = np.random.default_rng(seed)
    shape = (12, 10, 4)
    probs = np.r_[rng.random(17) * 0.03, 0.0]
    probs[17] = 1 - probs.sum()
    preds = [rng.choice(18, size=shape, p=probs) for _ in range(3)]
    gts = [rng.choice(18, size=shape, p=probs) for _ in range(3)]
    masks = [rng.random(shape) < 0.7 for _ in range(3)]
    for a in preds + gts:  # class 5 absent from prediction and GT
        a[a == 5] = 17
    iou, miou = ref_occ3d(preds, gts, masks)
    out = run_occ3d(preds, gts, masks)
    np.testing.assert_allclose(out["per_class_iou"].numpy(), iou, rtol=0, atol=1e-12)
    assert np.isnan(out["per_class_iou"][5].item())  # absent class left out, not 0
    assert out["miou"].item() == pytest.approx(miou, abs=1e-12)
    # second reference: the torchmetrics recipe (outside the mask -> 255)
    jac = MulticlassJaccardIndex(num_classes=18, average="none", ignore_index=255, zero_division=float("nan"))
    for p, g, m in zip(preds, gts, masks):
        g = g.copy()
        g[~m] = 255
        jac.update(torch.from_numpy(p), torch.from_numpy(g))
    tm = jac.compute()[:17].double()
    np.testing.assert_allclose(out["per_class_iou"].numpy(), tm.numpy(), atol=1e-6)


def test_occ3d_edge_cases():
    shape = (3, 3, 2)
    free = np.full(shape, 17)
    cars = free.copy()
    cars[0, 0, 0] = 4
    # all free in pred and GT: every class absent -> NaN
    out = run_occ3d([free], [free], [None])
    assert torch.isnan(out["per_class_iou"]).all() and torch.isnan(out["miou"])
    # empty prediction (all free) against a car: car IoU 0, mIoU 0
    out = run_occ3d([free], [cars], [None])
    assert out["per_class_iou"][4].item() == 0.0 and out["miou"].item() == 0.0
    # free GT voxels predicted as car are false positives (the ignore_index=17 pitfall)
    out = run_occ3d([cars], [free], [None])
    assert out["miou"].item() == 0.0
    # mask all false: nothing counts
    out = run_occ3d([cars], [cars], [np.zeros(shape, bool)])
    assert torch.isnan(out["miou"]) and out["confusion"].sum() == 0
    # one class only, perfect
    out = run_occ3d([cars], [cars], [None])
    assert out["miou"].item() == 1.0 and int((~torch.isnan(out["per_class_iou"])).sum()) == 1


def test_occ3d_bad_input():
    m = Occ3DMIoU()
    with pytest.raises(ValueError, match="pred and target"):
        m.update(torch.zeros(1, 2, 2, 2, dtype=torch.long), torch.zeros(1, 2, 2, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="predicted labels"):
        m.update(torch.full((1, 2, 2, 2), 18), torch.zeros(1, 2, 2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="integer"):
        m.update(torch.zeros(1, 2, 2, 2), torch.zeros(1, 2, 2, 2))


def test_occ3d_real_fixture_against_itself():
    z = np.load(FIXTURE)
    g, m = z["semantics"], z["mask_camera"]
    out = run_occ3d([g], [g], [m])
    assert out["miou"].item() == 1.0
    present = set(np.unique(g[m.astype(bool)])) - {17}
    assert {i for i in range(17) if not np.isnan(out["per_class_iou"][i].item())} == present


# ------------------------------------------------------------------------------------------- SSC


def ref_ssc(preds, gts, invalids, C=20):
    tp, fp, fn = np.zeros(C), np.zeros(C), np.zeros(C)
    ctp = cfp = cfn = 0
    for p, g, inv in zip(preds, gts, invalids):
        valid = (g != 255) & ~inv
        p, g = p[valid], g[valid]
        for c in range(1, C):
            tp[c] += np.sum((p == c) & (g == c))
            fp[c] += np.sum((p == c) & (g != c))
            fn[c] += np.sum((p != c) & (g == c))
        ctp += np.sum((p > 0) & (g > 0))
        cfp += np.sum((p > 0) & (g == 0))
        cfn += np.sum((p == 0) & (g > 0))
    union = tp + fp + fn
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)[1:]
    return {
        "per_class_iou": iou,
        "miou": np.mean(np.nan_to_num(iou)),  # semantic-kitti-api: absent classes count 0
        "miou_present": np.nanmean(iou),
        "completion_iou": ctp / (ctp + cfp + cfn),
        "completion_precision": ctp / (ctp + cfp),
        "completion_recall": ctp / (ctp + cfn),
    }


def test_ssc_random_against_reference():
    rng = np.random.default_rng(3)
    shape = (10, 10, 4)
    preds, gts, invs = [], [], []
    for _ in range(3):
        g = rng.choice(20, size=shape, p=np.r_[0.62, np.full(19, 0.02)])
        g[rng.random(shape) < 0.1] = 255
        g[g == 7] = 0  # class 7 absent from GT and pred
        p = rng.choice(20, size=shape)
        p[p == 7] = 0
        preds.append(p)
        gts.append(g)
        invs.append(rng.random(shape) < 0.1)
    m = SSCMetric()
    for p, g, i in zip(preds, gts, invs):
        m.update(torch.from_numpy(p)[None], torch.from_numpy(g)[None], torch.from_numpy(i)[None])
    out = m.compute()
    ref = ref_ssc(preds, gts, invs)
    np.testing.assert_allclose(out["per_class_iou"].numpy(), ref["per_class_iou"], atol=1e-12)
    assert np.isnan(out["per_class_iou"][6].item())  # class 7
    for k in ("miou", "miou_present", "completion_iou", "completion_precision", "completion_recall"):
        assert out[k].item() == pytest.approx(ref[k], abs=1e-12), k


def test_ssc_hand_computed():
    # 0 empty, 1 car, 2 road; a 2x2x1 grid with one ignored (255) and one invalid voxel
    gt = np.array([[[1], [0]], [[2], [255]]])
    pred = np.array([[[1], [2]], [[0], [1]]])
    inv = np.zeros_like(gt, bool)
    m = SSCMetric(num_classes=3)
    m.update(torch.from_numpy(pred)[None], torch.from_numpy(gt)[None], torch.from_numpy(inv)[None])
    out = m.compute()
    # valid voxels: (car, car), (empty, road), (road, empty)
    assert out["per_class_iou"].tolist() == [1.0, 0.0]
    assert out["miou"].item() == 0.5
    # completion: TP 1 (car), FP 1 (road on empty), FN 1 (empty on road) -> IoU 1/3, P = R = 1/2
    assert out["completion_iou"].item() == pytest.approx(1 / 3)
    assert out["completion_precision"].item() == 0.5 and out["completion_recall"].item() == 0.5
    inv[0, 1, 0] = inv[1, 0, 0] = True  # only the car voxel remains
    m.reset()
    m.update(torch.from_numpy(pred)[None], torch.from_numpy(gt)[None], torch.from_numpy(inv)[None])
    out = m.compute()
    assert out["completion_iou"].item() == 1.0 and np.isnan(out["per_class_iou"][1].item())
    assert out["miou"].item() == 0.5 and out["miou_present"].item() == 1.0


def test_iou_from_counts_known_answer():
    """The shared IoU helper: tp / (gt + pred - tp), NaN for 0/0, broadcasting over thresholds."""
    from h3o.metrics.iou import iou_from_counts
    from h3o.metrics.occ3d import iou_from_confusion

    tp = torch.tensor([[2, 0, 0], [1, 0, 0]])  # (K=2 thresholds, C=3 classes)
    gt = torch.tensor([4, 3, 0])
    pred = torch.tensor([3, 0, 0])
    iou = iou_from_counts(tp, gt[None], pred[None])
    assert iou.dtype == torch.float64 and iou.shape == (2, 3)
    assert iou[0, 0] == 2 / 5 and iou[1, 0] == 1 / 6 and iou[0, 1] == 0.0
    assert torch.isnan(iou[:, 2]).all()
    # a confusion matrix C[true, pred]: class 0 has tp 1, gt 2, pred 1 -> 1/2; class 2 is absent
    cm = torch.tensor([[1, 1, 0], [0, 3, 0], [0, 0, 0]])
    got = iou_from_confusion(cm)
    assert got[0] == 0.5 and got[1] == 0.75 and torch.isnan(got[2])


def test_voxel_errors_by_hand_and_in_the_report():
    """Voxels inside the mask by outcome: classes 0 car, 1 road, 2 free; one masked-out voxel is not counted."""
    import io

    from h3o.metrics.report import print_report, results_from_metrics, voxel_errors

    gt = torch.tensor([[[[0], [0], [1], [2]], [[2], [1], [2], [0]]]])      # (1, 2, 4, 1)
    pred = torch.tensor([[[[0], [1], [2], [0]], [[2], [1], [1], [2]]]])
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[0, 1, 3, 0] = False                                               # gt car, pred free: not counted
    m = Occ3DMIoU(3, 2)
    m.update(pred, gt, mask)
    # correct: (0,0) car, (1,1) road; wrong class: (0,1) car->road; missed: (0,2) road->free;
    # false occupied: (0,3) free->car, (1,2) free->road; both free: (1,0)
    assert voxel_errors(m.compute()["confusion"], 2) == {"correct": 2, "wrong_class": 1, "false_occupied": 2, "missed": 1}
    res = results_from_metrics(m, None, None, None, ["car", "road", "free"], 2, None, 1) | {"precision": 0.0, "recall": 0.0, "fscore": 0.0}
    out = io.StringIO()
    print_report(res, ["car", "road", "free"], file=out)
    assert "voxels occupied in GT or prediction: 2 correct, 1 wrong class, 2 false occupied, 1 missed" in out.getvalue()


def test_geometry_scores_and_pooled_miou_by_hand():
    """Three classes, free = 2. Confusion C[true, pred]:
    true 0: 6 right, 2 called 1, 2 called free; true 1: 1 called 0, 3 right, 4 called free; true free: 3 called 0, 9 right.
    Occupied (0 or 1): true 18, predicted 15, both 12 -> IoU 12 / 21, precision 12 / 15, recall 12 / 18; of the 12
    hits, 9 of the right class. Pooling two scenes sums their matrices: class 0 over both 7 / (11 + 11 - 7)."""
    import math

    from h3o.metrics.occ3d import geometry_scores, pooled_miou

    c = torch.tensor([[6, 2, 2], [1, 3, 4], [3, 0, 9]])
    g = geometry_scores(c, free_id=2)
    assert g["geo_iou"] == pytest.approx(100 * 12 / 21) and g["geo_precision"] == pytest.approx(100 * 12 / 15)
    assert g["geo_recall"] == pytest.approx(100 * 12 / 18) and g["class_acc_hits"] == pytest.approx(100 * 9 / 12)
    # one scene: class 0 IoU 6 / (10 + 10 - 6), class 1 3 / (8 + 5 - 3)
    assert pooled_miou([c], 2) == pytest.approx(100 * (6 / 14 + 3 / 10) / 2)
    other = torch.tensor([[1, 0, 0], [0, 0, 0], [0, 0, 5]])  # a scene with one voxel of class 0, found
    assert pooled_miou([c, other], 2) == pytest.approx(100 * (7 / 15 + 3 / 10) / 2)
    assert math.isnan(geometry_scores(torch.tensor([[0, 0, 0], [0, 0, 0], [0, 0, 4]]), 2)["geo_iou"])
