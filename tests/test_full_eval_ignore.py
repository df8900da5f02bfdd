"""The final evaluation of a SemanticKITTI-style module (free = empty = 0, GT with 255) through
``H3OModule.validation_step``: every metric accepts 255 and scores a prediction equal to the known GT as
perfect where the benchmark says so."""

import math

import pytest
import torch
from omegaconf import OmegaConf

from h3o.data.classes import SEMANTICKITTI_CLASSES
from h3o.lit.module import H3OModule, OptimConfig
from h3o.model.net import ModelConfig


def kitti_module() -> H3OModule:
    """SemanticKITTI's grid frame at 0.8 m voxels (64 x 64 x 8), a tiny network (its output is replaced)."""
    cfg = OmegaConf.merge(
        OmegaConf.structured(ModelConfig),
        {
            "num_classes": 20,
            "grid": {"range_min": [0.0, -25.6, -2.0], "range_max": [51.2, 25.6, 4.4], "voxel_size": 0.8},
            "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
            "occ_head": {"channels": 8, "num_blocks": 1},
        },
    )
    for h in ("depth", "semantics", "normals"):
        cfg.aux[h] = None
    return H3OModule(OmegaConf.to_object(cfg), OptimConfig(), free_id=0, class_names=SEMANTICKITTI_CLASSES).eval()


def test_semantickitti_full_eval_with_unknown_voxels(monkeypatch):
    """GT: empty, a building wall (13) at voxel x = 10 (8-8.8 m), an unknown (255) block of 2 x 2 voxels at
    x = 5 just ahead of the velodyne (inside mask_camera, like SemanticKITTI's ignored raw ids), and
    unknown invalid voxels behind the wall (outside mask_camera). The prediction is the GT with class 13
    at every unknown voxel. Known answers: mIoU 100 (one present class); SSC mIoU 1/19 (absent classes 0),
    completion 100; RayIoU 100 (rays that meet the block first are not evaluated: were 255 free, their GT
    would be the wall and the prediction's block 5 voxels short); F-score: the 4 block voxels are
    predicted points without a GT neighbour (the official Occ3D rule counts them), so P = 512 / 516;
    the height baseline's mIoU ignores the same voxels."""
    m = kitti_module()
    m.enable_full_eval(rayiou=True, baseline_layers=torch.tensor([0, 0, 0, 13, 0, 0, 0, 0]))
    assert m.val_scores.rayiou.default_origins.tolist() == [[0.0, 0.0, 0.0]]  # the velodyne
    gt = torch.zeros(1, 64, 64, 8, dtype=torch.long)
    gt[0, 10] = 13
    gt[0, 5, 31:33, 2:4] = 255
    invalid = torch.zeros_like(gt, dtype=torch.bool)
    invalid[0, 20:30] = True
    gt[invalid] = 255
    pred = torch.where(gt == 255, 13, gt)
    logits = torch.nn.functional.one_hot(pred, 20).permute(0, 4, 1, 2, 3).float()
    monkeypatch.setattr(m.net, "features", lambda *a: (None, logits))
    monkeypatch.setattr(m, "log", lambda *a, **k: None)
    batch = {"images": torch.zeros(1, 1, 3, 8, 8), "intrinsics": torch.eye(3)[None, None],
             "cam2ego": torch.eye(4)[None, None], "occ": gt, "mask_camera": ~invalid}
    with torch.no_grad():
        m.validation_step(batch, 0)
        ray = m.val_scores.rayiou.compute()
        m.on_validation_epoch_end()
    assert ray["gt_count"][13] > 1000 and ray["gt_count"].sum() == ray["gt_count"][13]
    res = m.eval_results
    assert res["rayiou"] == 100.0 and res["rayiou_origins"] == "one_origin"
    assert res["miou"] == 100.0
    assert res["ssc"]["miou"] == pytest.approx(100 / 19) and res["ssc"]["completion_iou"] == 100.0
    p = 512 / 516
    assert res["recall"] == 100.0 and res["precision"] == pytest.approx(100 * p)
    assert res["fscore"] == pytest.approx(100 * 2 / (1 / (p + 1e-8) + 1 / (1 + 1e-8)))
    assert not any(math.isnan(v) for v in res["rayiou_at"].values())
    # baseline (building on layer 3, empty elsewhere): layer 3 has 54 x 64 voxels outside the invalid
    # x = 20..29, less 2 of the 255 block = 3454 predicted building, 64 of them the wall's; GT building
    # = the wall's 512: IoU 64 / (512 + 3454 - 64), the only class present
    assert res["baseline"]["miou"] == pytest.approx(100 * 64 / 3902)
