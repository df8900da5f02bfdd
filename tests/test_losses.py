"""The rendered-supervision losses and the 3D class weights, against values computed by hand."""

import math

import numpy as np
import pytest
import torch
from PIL import Image

from h3o.data.datamodule import DataConfig
from h3o.data.prepared import DatasetMeta, sample_dir, write_labels2d, write_meta, write_occ_labels, write_sample_json, write_split
from h3o.eval.label_stats import class_frequencies, log_inverse_class_weights, log_inverse_weights, train_label_counts
from h3o.model.losses import depth_l1, normal_loss


def test_depth_l1_by_hand():
    pred = torch.tensor([1.0, 2.0, 3.0, 4.0, 9.0])
    target = torch.tensor([1.5, 0.0, 2.0, 8.0, 1.0])
    valid = torch.tensor([True, False, True, True, False])
    assert depth_l1(pred, target, valid).item() == pytest.approx((0.5 + 1.0 + 4.0) / 3)
    none = depth_l1(pred.requires_grad_(), target, torch.zeros(5, dtype=torch.bool))
    none.backward()
    assert none.item() == 0.0 and torch.equal(pred.grad, torch.zeros(5))


def test_normal_loss_by_hand():
    pred = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.6, 0.8, 0.0]])
    target = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    valid = torch.tensor([True, True, False, True])
    # per ray: L1 = |n - n*|_1, angular = 1 - <n, n*>
    l1 = [2.0, 0.0, 0.6 + 0.2]
    ang = [1.0, 0.0, 1.0 - 0.8]
    assert normal_loss(pred, target, valid).item() == pytest.approx(sum(l1) / 3 + sum(ang) / 3)
    got = normal_loss(pred, target, valid, angular_weight=0.5, l1_weight=2.0).item()
    assert got == pytest.approx(2.0 * sum(l1) / 3 + 0.5 * sum(ang) / 3)


def tiny_dataset(root):
    """4 classes (3 = free), a (4, 4, 2) grid; two labelled training samples and one without labels;
    every sample has a (1, 2, 3) 2D semantic map."""
    write_meta(root, DatasetMeta("tiny", ["c0", "c1", "c2", "free"], 3, [-2.0, -2.0, -1.0], [2.0, 2.0, 1.0], 1.0, ["CAM"]))
    write_split(root, "train", ["a", "b", "c"])
    write_split(root, "val", ["a"])
    a = np.zeros((4, 4, 2), np.uint8)
    mask_a = np.zeros((4, 4, 2), np.uint8)
    mask_a[:2] = 1  # 16 voxels of class 0 inside mask_camera
    b = np.ones((4, 4, 2), np.uint8)
    b[0, 0, :] = 255  # unknown: not counted
    b[3] = 3  # 8 free voxels; 32 - 2 - 8 = 22 of class 1
    sem2d = {"a": [[0, 0, 1], [255, 2, 2]], "b": [[1, 1, 1], [1, 255, 0]], "c": [[2, 2, 2], [2, 2, 2]]}
    for t, occ in (("a", (a, mask_a)), ("b", (b, np.ones_like(b))), ("c", None)):
        d = sample_dir(root, t)
        d.mkdir(parents=True)
        write_labels2d(d / "labels2d.npz", np.zeros((1, 2, 3)), np.array([sem2d[t]]), np.zeros((1, 3, 2, 3)), np.eye(3)[None])
        Image.fromarray(np.zeros((8, 12, 3), np.uint8)).save(d / "CAM.png")
        if occ is not None:
            write_occ_labels(d / "labels.npz", occ[0], np.ones_like(occ[0]), occ[1])
        cam = {"name": "CAM", "image": "CAM.png", "image_size": [8, 12], "cam2img": np.eye(3).tolist(), "cam2ego": np.eye(4).tolist()}
        write_sample_json(root, t, [cam], occ_path="labels.npz" if occ is not None else None)


def test_class_frequencies_and_log_inverse_weights_by_hand(tmp_path):
    tiny_dataset(tmp_path)
    freq = class_frequencies(DataConfig(root=str(tmp_path)))
    want = [16 / 46, 22 / 46, 0.0, 8 / 46]
    assert freq.tolist() == pytest.approx(want)
    w = log_inverse_weights(freq)
    assert w == pytest.approx([1 / math.log(1.02 + f) for f in want])
    assert w[2] == pytest.approx(50.4983, abs=1e-4)  # an absent class: 1 / ln 1.02


def test_class_weights_count_the_3d_labels_that_train_and_none_without(tmp_path):
    """The weights count the 3D labels of the training samples that keep them; with
    data.occ_label_fraction=0 no 3D loss trains and there are no weights (no 2D-counted prior that
    would tilt the rendered density and the 2D losses); data.limit_train cuts the samples counted."""
    from h3o.eval.label_stats import apply_class_weights
    from h3o.model.net import ModelConfig

    tiny_dataset(tmp_path)
    assert train_label_counts(DataConfig(root=str(tmp_path))) == {"samples": 3, "with_3d_labels": 2}
    w3d, source = log_inverse_class_weights(DataConfig(root=str(tmp_path)))
    assert "3D" in source and w3d == pytest.approx([1 / math.log(1.02 + f) for f in [16 / 46, 22 / 46, 0.0, 8 / 46]])
    cfg = DataConfig(root=str(tmp_path), occ_label_fraction=0.0)
    assert train_label_counts(cfg) == {"samples": 3, "with_3d_labels": 0}
    w, source = log_inverse_class_weights(cfg)
    assert w is None and "no training sample keeps 3D labels" in source

    class C:
        model = ModelConfig(num_classes=4, class_weighting="log_inverse")
        data = cfg

    assert apply_class_weights(C) is not None and C.model.class_weights is None


def test_class_weight_power_tempers_the_weights(tmp_path):
    """``model.class_weight_power`` raises each ENet weight to its power: 0.5 gives their square roots, 0 no
    weighting; a negative or NaN power is refused by name when the config is checked."""
    from h3o.eval.label_stats import apply_class_weights
    from h3o.model.net import ModelConfig

    tiny_dataset(tmp_path)
    enet = [1 / math.log(1.02 + f) for f in [16 / 46, 22 / 46, 0.0, 8 / 46]]
    for power, want in ((0.5, [math.sqrt(w) for w in enet]), (0.0, [1.0] * 4), (1.0, enet)):
        class C:
            model = ModelConfig(num_classes=4, class_weighting="log_inverse", class_weight_power=power)
            data = DataConfig(root=str(tmp_path))

        assert apply_class_weights(C) is not None
        assert C.model.class_weights == pytest.approx(want)
        if power == 0.5:
            assert C.model.class_weights[2] == pytest.approx(7.1063, abs=1e-4)  # the absent class: 50.4983 ** 0.5
    for bad in (-0.5, float("nan")):
        with pytest.raises(ValueError, match="class_weight_power"):
            ModelConfig(num_classes=4, class_weight_power=bad).check()
