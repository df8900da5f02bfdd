"""The assembled model: every head on and off, 1 and 6 cameras, batch 1 and 2."""

import itertools

import pytest
import torch
from omegaconf import OmegaConf

from h3o.core.geometry import scale_intrinsics
from h3o.lit.module import H3OModule, OptimConfig
from h3o.model.net import H3ONet, ModelConfig

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
HEADS = ["depth", "semantics", "normals"]


def tiny_model_cfg(enabled=HEADS) -> ModelConfig:
    cfg = OmegaConf.structured(ModelConfig)
    cfg = OmegaConf.merge(
        cfg,
        {
            "grid": {"range_min": [-12.8, -12.8, -1.0], "range_max": [12.8, 12.8, 5.4], "voxel_size": 1.6},
            "backbone": {"name": "resnet18", "channels": 8, "out_indices": [2, 3], "stride": 8},
            "occ_head": {"channels": 8, "num_blocks": 1},
            "renderer": {"rays_per_sample": 64, "ray_chunk": 40},
        },
    )
    for h in HEADS:
        if h not in enabled:
            cfg.aux[h] = None
    return OmegaConf.to_object(cfg)


def make_batch(meta, B, N, H=32, W=64, h=8, w=16, grid=(16, 16, 4)):
    names = CAMS[:N]
    K = torch.tensor([meta["cameras"][c]["cam2img"] for c in names])
    T = torch.tensor([meta["cameras"][c]["cam2ego"] for c in names])
    g = torch.Generator().manual_seed(0)
    return {
        "images": torch.randn(B, N, 3, H, W, generator=g),
        "intrinsics": scale_intrinsics(K, W / 1600, H / 900).expand(B, N, 3, 3).clone(),
        "cam2ego": T.expand(B, N, 4, 4).clone(),
        "label_intrinsics": scale_intrinsics(K, w / 1600, h / 900).expand(B, N, 3, 3).clone(),
        "depth": torch.rand(B, N, h, w, generator=g) * 10 * (torch.rand(B, N, h, w, generator=g) > 0.5),
        "semantics": torch.randint(0, 18, (B, N, h, w), generator=g),
        "normals": torch.nn.functional.normalize(torch.randn(B, N, 3, h, w, generator=g), dim=2),
        "occ": torch.randint(0, 18, (B, *grid), generator=g),
        "mask_camera": torch.rand(B, *grid, generator=g) > 0.3,
        "mask_lidar": torch.ones(B, *grid, dtype=torch.bool),
        "token": [f"t{i}" for i in range(B)],
    }


SUBSETS = [list(c) for r in range(4) for c in itertools.combinations(HEADS, r)]


@pytest.mark.parametrize("enabled", SUBSETS, ids=lambda e: "+".join(e) or "3d_only")
def test_heads_on_off_losses_and_parameters(nusc_sample, enabled):
    meta, _ = nusc_sample
    module = H3OModule(tiny_model_cfg(enabled), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    if not enabled:
        assert module.renderer is None
    else:
        assert list(module.renderer.heads) == enabled
        # disabled heads build no parameters: the renderer holds the density head + the enabled heads only
        own = {n.split(".")[1] for n, _ in module.renderer.named_parameters() if n.startswith("heads.")}
        assert own <= set(enabled)
        assert ("semantics" in own) == ("semantics" in enabled) and ("normals" in own) == ("normals" in enabled)
    for B, N in itertools.product([1, 2], [1, 6]):
        batch = make_batch(meta, B, N)
        terms = module.compute_losses(batch)
        expected = {"occ", "total", *enabled} | ({"distortion"} if enabled else set())
        assert set(terms) == expected
        assert all(torch.isfinite(v) for v in terms.values())
        w = module.renderer.loss_weights() if enabled else {}
        recomposed = terms["occ"] + sum(w[k] * terms[k] for k in w)
        assert torch.allclose(terms["total"], recomposed)
        terms["total"].backward()
        g = module.net.backbone.fpn.inner_blocks[0][0].weight.grad
        assert g is not None and g.abs().sum() > 0
        module.zero_grad()


def test_aux_loss_alone_reaches_the_backbone(nusc_sample):
    meta, _ = nusc_sample
    module = H3OModule(tiny_model_cfg(["depth"]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    batch = make_batch(meta, 1, 6)
    terms = module.compute_losses(batch)
    terms["depth"].backward()
    assert module.net.backbone.body.conv1.weight.grad.abs().sum() > 0


def test_inference_path_calls_no_renderer(nusc_sample, monkeypatch):
    meta, _ = nusc_sample
    module = H3OModule(tiny_model_cfg(), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])

    def boom(*a, **k):
        raise AssertionError("renderer called at inference")

    render_maps = module.renderer.render_maps
    monkeypatch.setattr(module.renderer, "forward", boom)
    monkeypatch.setattr(module.renderer, "render_maps", boom)
    batch = make_batch(meta, 2, 6)
    module.eval()
    with torch.no_grad():
        logits = module(batch["images"], batch["intrinsics"], batch["cam2ego"])
        # validation renders the label maps for the reconstruction scores, never the training losses
        monkeypatch.setattr(module.renderer, "render_maps", render_maps)
        module.validation_step(batch, 0)
    assert logits.shape == (2, 18, 16, 16, 4)
    # validation scores the inference graph's own argmax (the default decision), inside mask_camera
    from h3o.metrics import Occ3DMIoU

    ref = Occ3DMIoU(18, 17)
    ref.update(logits.argmax(1), batch["occ"], batch["mask_camera"])
    assert torch.equal(module.val_scores.miou.confusion, ref.confusion) and ref.confusion.sum() == batch["mask_camera"].sum()


def test_shape_errors_name_the_input(nusc_sample):
    meta, _ = nusc_sample
    net = H3ONet(tiny_model_cfg([]))
    b = make_batch(meta, 1, 6)
    with pytest.raises(ValueError, match="intrinsics: expected"):
        net(b["images"], b["intrinsics"][:, :5], b["cam2ego"])
    with pytest.raises(ValueError, match="cam2ego: expected"):
        net(b["images"], b["intrinsics"], b["cam2ego"][:, :, :3])
    with pytest.raises(ValueError, match="images: expected"):
        net(b["images"][0], b["intrinsics"], b["cam2ego"])


def test_nonfinite_loss_raises_naming_the_term_or_skips(nusc_sample):
    meta, _ = nusc_sample
    batch = make_batch(meta, 1, 1)
    module = H3OModule(tiny_model_cfg(["depth"]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    with torch.no_grad():  # a diverged density head: only the rendered terms go non-finite
        module.renderer.density_head.bias.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match=r"\['depth', 'distortion', 'total'\]"):
        module.training_step(batch, 0)
    module.optim_cfg.on_nonfinite = "skip"
    assert module.skipped_steps == 0
    for n in (1, 2):
        with pytest.warns(UserWarning, match="skipped"):
            assert module.training_step(batch, 0) is None
        assert module.skipped_steps == n  # counted (results.json, the end-of-run warning, sweep tables)
    ck = {"state_dict": {}, "optimizer_states": []}
    module.on_save_checkpoint(ck)
    assert ck["h3o_skipped_steps"] == 2
    resumed = H3OModule(tiny_model_cfg(["depth"]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    resumed.on_load_checkpoint(ck)
    assert resumed.skipped_steps == 2  # a resume keeps the count
    with pytest.raises(ValueError, match="on_nonfinite"):
        H3OModule(tiny_model_cfg([]), OptimConfig(on_nonfinite="ignore"), free_id=17, class_names=["a"] * 18)


def test_checkpoint_refuses_nan_weights():
    module = H3OModule(tiny_model_cfg([]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    with torch.no_grad():
        module.net.occ_head.classifier.weight[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="classifier"):
        module.on_save_checkpoint({"state_dict": module.state_dict()})


def test_paper_preset_macs_budget():
    """The paper-size model's conv+matmul MACs at 6 x 352x704, 200x200x16 stay within 0.77 TMACs."""
    from pathlib import Path

    from torch.utils.flop_counter import FlopCounterMode

    from h3o.config.load import load_config
    from h3o.config.schema import to_object

    root = Path(__file__).resolve().parents[1]
    cfg = to_object(load_config([str(root / "conf/occ3d_nuscenes.yaml")]))
    with torch.device("meta"):
        net = H3ONet(cfg.model).eval()
        images = torch.zeros(1, 6, 3, 352, 704)
        K = torch.eye(3).expand(1, 6, 3, 3)
        T = torch.eye(4).expand(1, 6, 4, 4)
    with FlopCounterMode(display=False) as fc, torch.no_grad():
        net.features(images, K, T)
    macs = fc.get_total_flops() / 2
    # ResNet101 at 6 x 352x704 alone is 231 GMACs; one 64-ch 3x3x3 conv over the grid 70.8
    assert 0.6e12 < macs <= 0.77e12


def test_backbone_loads_a_local_torchvision_state_dict(tmp_path):
    """A torchvision/mmdet-style ResNet state dict (``backbone.`` prefix, as in FCOS3D) loads key for key."""
    import torchvision

    from h3o.model.backbone import Backbone, BackboneConfig

    ref = torchvision.models.resnet18(weights=None)
    sd = {f"backbone.{k}": v for k, v in ref.state_dict().items()}
    path = tmp_path / "r18.pth"
    torch.save({"state_dict": sd}, path)
    bb = Backbone(BackboneConfig(name="resnet18", out_indices=[2, 3], channels=8, stride=8, weights=str(path)))
    assert torch.equal(bb.body.conv1.weight, ref.conv1.weight)
    assert torch.equal(bb.body.layer3[1].conv2.weight, ref.layer3[1].conv2.weight)
    with pytest.raises(FileNotFoundError, match="model.backbone.weights"):
        Backbone(BackboneConfig(name="resnet18", out_indices=[2, 3], channels=8, stride=8, weights=str(tmp_path / "none.pth")))
    torch.save({"foo.weight": torch.zeros(3)}, tmp_path / "other.pth")
    with pytest.raises(ValueError, match="matches none"):
        Backbone(BackboneConfig(name="resnet18", out_indices=[2, 3], channels=8, stride=8, weights=str(tmp_path / "other.pth")))


def test_ssc_metrics_for_empty_id_zero(nusc_sample):
    """With SemanticKITTI-style labels (free = 0), the full evaluation adds the SSC metrics."""
    meta, _ = nusc_sample
    cfg = tiny_model_cfg([])
    cfg.num_classes = 20
    module = H3OModule(cfg, OptimConfig(), free_id=0, class_names=[str(i) for i in range(20)]).eval()
    module.enable_full_eval(rayiou=False)
    batch = make_batch(meta, 1, 1)
    batch["occ"] = torch.where(batch["occ"] < 9, 0, batch["occ"] % 20)  # half empty
    batch["occ"][0, 0] = 255  # unknown voxels inside the mask
    with torch.no_grad():
        module.validation_step(batch, 0)
        pred = module.predict_labels(*module.net.features(batch["images"], batch["intrinsics"], batch["cam2ego"]))
    module.log = lambda *a, **k: None
    module.on_validation_epoch_end()
    ssc = module.eval_results["ssc"]
    assert set(ssc) == {"miou", "completion_iou", "completion_precision", "completion_recall"}
    # completion by hand: occupied = not empty, over the valid voxels (inside the mask, GT known)
    gt, p = batch["occ"][0], pred[0]
    valid = batch["mask_camera"][0] & (gt != 255)
    g_occ, p_occ = (gt != 0) & valid, (p != 0) & valid
    tp = (g_occ & p_occ).sum().item()
    assert ssc["completion_iou"] == pytest.approx(100 * tp / (g_occ | p_occ).sum().item())
    assert ssc["completion_precision"] == pytest.approx(100 * tp / p_occ.sum().item())
    # the saved-prediction path scores the same prediction the same way
    from h3o.metrics.saved import score_samples

    saved = score_samples([{"pred": p.numpy(), "gt": gt.numpy(), "mask_camera": batch["mask_camera"][0].numpy(), "token": "t0"}],
                          class_names=[str(i) for i in range(20)], free_id=0, voxel_size=cfg.grid.voxel_size,
                          range_min=cfg.grid.range_min, compute_rayiou=False)
    assert saved["ssc"] == pytest.approx(ssc) and saved["miou"] == pytest.approx(module.eval_results["miou"])


# ------------------------------------------------------------------ bf16 on CPU against fp32
def _bench_batch(cfg):
    from h3o.bench.inputs import synthetic_train_batch

    return synthetic_train_batch(cfg, 2, (32, 64), (8, 16), lidar_fraction=0.2)


def test_backbone_channels_last_equals_nchw():
    """Same weights, NHWC vs NCHW: the same feature map up to float rounding; weights stored NHWC."""
    from h3o.model.backbone import Backbone, BackboneConfig

    torch.manual_seed(0)
    a = Backbone(BackboneConfig(name="resnet18", channels=8, out_indices=[2, 3], stride=8, channels_last=True)).eval()
    b = Backbone(BackboneConfig(name="resnet18", channels=8, out_indices=[2, 3], stride=8, channels_last=False)).eval()
    b.load_state_dict(a.state_dict())
    assert a.body.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    assert b.body.conv1.weight.is_contiguous()
    x = torch.randn(2, 3, 32, 64)
    with torch.no_grad():
        fa, fb = a(x), b(x)
    assert fa.is_contiguous(memory_format=torch.channels_last)
    assert torch.allclose(fa, fb, atol=1e-5, rtol=1e-4)


def test_bf16_training_losses_fp32_and_close_to_fp32():
    """Under CPU bf16 autocast every loss term is fp32 and within a few percent of the fp32 step's;
    the logits are bf16 (the convolutions ran in bf16); gradients reach the backbone."""
    cfg = tiny_model_cfg()
    cfg.renderer.rays_per_sample = 0
    torch.manual_seed(0)
    module = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    batch = _bench_batch(cfg)
    with torch.no_grad():
        ref = module.compute_losses(batch)
    seen = {}
    hook = module.net.occ_head.register_forward_hook(lambda m, a, out: seen.update(logits=out[1].dtype))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = module.compute_losses(batch)
    hook.remove()
    assert seen["logits"] == torch.bfloat16
    assert set(low) == set(ref)
    for k in ref:
        assert low[k].dtype == torch.float32, k
        assert abs(low[k].item() - ref[k].item()) <= 0.05 * abs(ref[k].item()) + 1e-3, (k, low[k], ref[k])
    low["total"].backward()
    assert module.net.backbone.body.conv1.weight.grad.abs().sum() > 0


def test_bf16_inference_agrees_with_fp32_on_seeded_model():
    """Seeded random init, same input: bf16 argmax equals fp32's on most voxels, logits close."""
    from h3o.bench.inputs import synthetic_inputs
    from h3o.bench.measure import agreement, build_net

    net = build_net(tiny_model_cfg([]))
    x = synthetic_inputs(2, (32, 64))
    with torch.no_grad():
        ref = net(*x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = net(*x)
    a = agreement(low, ref)
    assert a["agreement_vs_fp32"] > 0.95
    assert a["max_abs_logit_diff_vs_fp32"] < 0.1 * ref.abs().max()


def test_bf16_conv3d_head_on_a_one_voxel_thick_grid():
    """oneDNN once computed bf16 Conv3d wrongly for an output width of 1 (pytorch#169688, strided
    case): the 3D head on a Z = 1 grid in bf16 must match fp32."""
    from h3o.model.occ_head import OccHead, OccHeadConfig

    torch.manual_seed(0)
    head = OccHead(OccHeadConfig(channels=16, num_blocks=2), 8, 18).eval()
    for shape in [(12, 10, 1), (7, 1, 5), (1, 1, 1)]:
        v = torch.randn(1, 8, *shape)
        with torch.no_grad():
            ref = head(v)[1]
            with torch.autocast("cpu", dtype=torch.bfloat16):
                low = head(v)[1]
        assert (low.float() - ref).abs().max() < 0.05 * ref.abs().max() + 0.02, shape


def test_lightning_bf16_mixed_on_cpu_trains(tmp_path):
    """``trainer.precision=bf16-mixed`` on CPU through Lightning: two optimiser steps run under bf16
    autocast (bf16 logits), with finite fp32 losses and fp32 weights that change."""
    import lightning as L

    cfg = tiny_model_cfg()
    torch.manual_seed(0)
    module = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    batch = _bench_batch(cfg)
    seen = []
    module.net.occ_head.register_forward_hook(lambda m, a, out: seen.append(out[1].dtype))
    before = module.net.occ_head.classifier.weight.detach().clone()
    trainer = L.Trainer(accelerator="cpu", devices=1, precision="bf16-mixed", max_steps=2, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        default_root_dir=tmp_path)
    loader = torch.utils.data.DataLoader([batch, batch], batch_size=None)
    trainer.fit(module, train_dataloaders=loader)
    assert seen and all(d == torch.bfloat16 for d in seen)
    w = module.net.occ_head.classifier.weight
    assert w.dtype == torch.float32 and not torch.equal(w.detach(), before)
    assert torch.isfinite(w).all()


@pytest.mark.parametrize("enabled, beyond, expected", [
    (["depth", "semantics", "normals"], "ignore", ["depth", "semantics", "normals"]),
    (["semantics"], "ignore", ["semantics", "depth"]),  # depth read for the beyond-grid filter only
    (["normals"], "ignore", ["normals", "depth"]),
    (["semantics"], "supervise", ["semantics"]),
    ([], "ignore", []),
])
def test_every_head_combination_reads_what_its_label_filter_needs(enabled, beyond, expected):
    """The ablation's variants filter the same pixels: a run without the depth head still reads the
    LiDAR depth map when beyond-grid labels are ignored (the renderer drops them by it)."""
    cfg = tiny_model_cfg(enabled)
    cfg.renderer.beyond_grid = beyond
    module = H3OModule(cfg, OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)])
    assert [s.key for s in module.data_label_specs()] == expected
    assert [s.key for s in module.label_specs()] == [k for k in expected if k in enabled]


def test_scores_come_from_fp32_logits_under_bf16_autocast(nusc_sample):
    """Validation (and h3o.predict) score the argmax of fp32 logits: under bf16 autocast the classifier
    runs again in fp32 on the same features, equal to the fp32 classifier applied to them by hand."""
    meta, _ = nusc_sample
    module = H3OModule(tiny_model_cfg([]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    batch = make_batch(meta, 1, 6)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        feats, logits = module.net.features(batch["images"], batch["intrinsics"], batch["cam2ego"])
        scored = module.scoring_logits(feats, logits)
    assert logits.dtype == torch.bfloat16 and scored.dtype == torch.float32
    w = module.net.occ_head.classifier.weight.double()[:, :, 0, 0, 0]
    by_hand = torch.einsum("kc,bcxyz->bkxyz", w, feats.double()) + module.net.occ_head.classifier.bias.double().view(1, -1, 1, 1, 1)
    assert torch.allclose(scored.double(), by_hand, atol=1e-5)
    assert module.scoring_logits(feats.float(), scored) is scored  # fp32 already: unchanged


def test_validation_without_mask_camera_names_the_sample(nusc_sample):
    meta, _ = nusc_sample
    module = H3OModule(tiny_model_cfg([]), OptimConfig(), free_id=17, class_names=[str(i) for i in range(18)]).eval()
    batch = make_batch(meta, 1, 6)
    batch.pop("mask_camera")
    batch["token"] = ["tok_a"]
    with pytest.raises(ValueError, match=r"\['tok_a'\] have no mask_camera"):
        module.validation_step(batch, 0)
