"""Reconstruction scores inside validation: the rendered maps reach the metrics pixel for pixel."""

import math

import pytest
import torch
from omegaconf import OmegaConf

from h3o.lit.module import H3OModule, OptimConfig
from h3o.metrics.report import print_report
from h3o.model.net import ModelConfig

HEADS = ["depth", "semantics", "normals"]
# camera 1 m above the ego origin looking along ego +x: columns = camera x, y, z axes in the ego frame
CAM2EGO = torch.tensor([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]])


def tiny_cfg(enabled=HEADS) -> ModelConfig:
    cfg = OmegaConf.merge(
        OmegaConf.structured(ModelConfig),
        {
            "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
            "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
            "occ_head": {"channels": 8, "num_blocks": 1},
            "renderer": {"rays_per_sample": 64, "ray_chunk": 64},
        },
    )
    for h in HEADS:
        if h not in enabled:
            cfg.aux[h] = None
    return OmegaConf.to_object(cfg)


def batch(B=1, h=4, w=6):
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[8.0, 0.0, 16.0], [0.0, 8.0, 8.0], [0.0, 0.0, 1.0]])
    Kl = torch.tensor([[w / 4, 0.0, w / 2 - 0.5], [0.0, h / 2, h / 2 - 0.5], [0.0, 0.0, 1.0]])
    sem = torch.randint(0, 17, (B, 1, h, w), generator=g)
    sem[..., 0, :] = 255  # the top row is sky: no label
    depth = torch.rand(B, 1, h, w, generator=g) * 8 + 1
    depth[..., 1, 0] = 0.0
    return {
        "images": torch.randn(B, 1, 3, 16, 32, generator=g),
        "intrinsics": K.expand(B, 1, 3, 3).clone(),
        "cam2ego": CAM2EGO.expand(B, 1, 4, 4).clone(),
        "label_intrinsics": Kl.expand(B, 1, 3, 3).clone(),
        "depth": depth,
        "semantics": sem,
        "normals": torch.nn.functional.normalize(torch.randn(B, 1, 3, h, w, generator=g), dim=2),
        "occ": torch.randint(0, 18, (B, 16, 16, 4), generator=g),
        "mask_camera": torch.ones(B, 16, 16, 4, dtype=torch.bool),
        "has_occ": torch.ones(B, dtype=torch.bool),
        "token": [f"t{i}" for i in range(B)],
    }


def module(enabled=HEADS):
    m = H3OModule(tiny_cfg(enabled), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    logged = {}
    m.log = lambda k, v, **kw: logged.__setitem__(k, float(v))
    return m, logged


def test_perfect_maps_score_perfectly(monkeypatch):
    """Rendered maps equal to the labels (through the real wiring) give AbsRel 0, mIoU 100, 0 degrees."""
    m, logged = module()
    b = batch()
    K = 18
    sem_scores = torch.nn.functional.one_hot(b["semantics"].clamp(max=K - 1), K).float()

    def fake_maps(feats, cam2ego, label_intrinsics, size, logits=None, class_weights=None):
        assert tuple(size) == (4, 6) and not m.renderer.training
        t_far = torch.full_like(b["depth"], 100.0)
        return {"depth": torch.stack([b["depth"], t_far], -1), "semantics": sem_scores, "normals": b["normals"].permute(0, 1, 3, 4, 2)}

    monkeypatch.setattr(m.renderer, "render_maps", fake_maps)
    m.enable_full_eval(rayiou=False)
    with torch.no_grad():
        m.validation_step(b, 0)
    m.on_validation_epoch_end()
    rec = m.eval_results["reconstruction"]
    assert rec["depth_abs_rel"] == 0.0 and rec["depth_rmse"] == 0.0 and rec["depth_delta1"] == 100.0
    assert rec["semantics_miou"] == pytest.approx(100.0)
    assert rec["normals_mean_angle_deg"] == pytest.approx(0.0, abs=1e-4) and rec["normals_within_30deg"] == 100.0
    for k, v in rec.items():
        assert logged[f"val/{k}"] == pytest.approx(v)


def test_real_render_scores_the_labelled_pixels_inside_the_grid():
    m, logged = module()
    b = batch(B=2)
    with torch.no_grad():
        m.validation_step(b, 0)
    d = m.val_recon["depth"].compute()
    with torch.no_grad():
        feats, _ = m.net.features(b["images"], b["intrinsics"], b["cam2ego"])
        maps = m.renderer.render_maps(feats, b["cam2ego"], b["label_intrinsics"], (4, 6))
    inside = (b["depth"] > 0) & (b["depth"] <= maps["depth"][..., 1])
    assert 0 < d["count"] == int(inside.sum()) < b["depth"].numel()
    want = ((maps["depth"][..., 0] - b["depth"]).abs() / b["depth"])[inside].mean()
    assert d["abs_rel"] == pytest.approx(float(want), rel=1e-5)
    # semantics and normals are scored on the pixels training supervises (beyond_grid: ignore):
    # those without a LiDAR point, or with their point inside the grid
    kept = (b["depth"] <= 0) | inside
    assert not kept.all()
    assert int(m.val_recon["semantics"].confusion.sum()) == int(((b["semantics"] != 255) & kept).sum())
    assert m.val_recon["normals"].compute()["count"] == int(kept.sum())
    m.on_validation_epoch_end()
    assert {"val/depth_abs_rel", "val/depth_rmse", "val/depth_delta1", "val/semantics_miou", "val/normals_mean_angle_deg", "val/normals_within_30deg", "val/miou"} <= set(logged)
    assert all(math.isfinite(v) for v in logged.values())


def test_only_enabled_heads_and_none_for_3d_only(capsys):
    m, logged = module(["depth"])
    m.enable_full_eval(rayiou=False)
    with torch.no_grad():
        m.validation_step(batch(), 0)
    m.on_validation_epoch_end()
    assert set(m.eval_results["reconstruction"]) == {"depth_abs_rel", "depth_rmse", "depth_delta1"}
    print_report(m.eval_results, m.class_names)
    out = capsys.readouterr().out
    lines = out.splitlines()[out.splitlines().index(next(ln for ln in out.splitlines() if ln.startswith("rendered 2D maps"))) + 1:]
    assert [ln.split()[0] for ln in lines] == ["depth"]  # one line, the enabled head's
    rec = m.eval_results["reconstruction"]
    def fmt(v):  # 3 decimals below 1, else 2
        return f"{v:.3f}" if abs(v) < 1 else f"{v:.2f}"
    assert lines[0].split()[1:] == ["abs_rel", fmt(rec["depth_abs_rel"]), "rmse", fmt(rec["depth_rmse"]), "delta1", fmt(rec["depth_delta1"])]
    m3, logged3 = module([])
    m3.enable_full_eval(rayiou=False)
    with torch.no_grad():
        m3.validation_step(batch(), 0)
    m3.on_validation_epoch_end()
    assert "reconstruction" not in m3.eval_results and not any(k.startswith("val/depth") for k in logged3)


def test_validation_refuses_a_batch_without_3d_labels():
    m, _ = module([])
    b = batch(B=2)
    b["has_occ"] = torch.tensor([True, False])
    with pytest.raises(ValueError, match=r"\['t1'\] have no 3D labels"):
        m.validation_step(b, 0)
