"""The LightningModule: composes H3ONet (inference graph) with the training-only renderer."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import lightning as L
import torch

from torch import nn

from h3o.losses import occupancy_ce
from h3o.metrics import Occ3DMIoU, RayIoU, ReconstructionFScore, SSCMetric, expand_baseline
from h3o.metrics.reconstruction import build_reconstruction_metrics, reconstruction_results, update_from_maps
from h3o.model.net import H3ONet, ModelConfig, build_renderer


@dataclass
class OptimConfig:
    """AdamW with cosine decay (paper: lr 2e-4)."""

    lr: float = 2e-4
    """Peak learning rate."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    backbone_lr_mult: float = 1.0
    """Learning-rate multiplier of the image backbone."""
    warmup_steps: int = 0
    """Linear warm-up steps."""
    grad_clip: float = 35.0
    """Gradient-norm clip (0 = off)."""
    on_nonfinite: str = "raise"
    """What a NaN/Inf loss does: 'raise' (stop, naming the term) or 'skip' (skip the step with a warning)."""


class H3OModule(L.LightningModule):
    """H3O training/evaluation. ``cfg`` is the full config (``h3o.config.Config``) as a plain dict or object."""

    def __init__(self, model: ModelConfig, optim: OptimConfig, free_id: int, class_names: list[str]):
        super().__init__()
        from dataclasses import asdict

        self.save_hyperparameters({"model": asdict(model), "optim": asdict(optim), "free_id": free_id, "class_names": list(class_names)})
        if optim.on_nonfinite not in ("raise", "skip"):
            raise ValueError(f"optim.on_nonfinite must be 'raise' or 'skip', got {optim.on_nonfinite!r}")
        if model.occ_mask not in ("camera", "lidar", "none"):
            raise ValueError(f"model.occ_mask must be 'camera', 'lidar' or 'none', got {model.occ_mask!r}")
        self.model_cfg = model
        self.optim_cfg = optim
        self.free_id = free_id
        self.class_names = list(class_names)
        self.net = H3ONet(model)
        self.renderer = build_renderer(model)
        cw = torch.tensor(model.class_weights, dtype=torch.float32) if model.class_weights else None
        self.register_buffer("class_weights", cw, persistent=False)
        self.val_miou = Occ3DMIoU(num_classes=model.num_classes, free_id=free_id)
        # rendered maps of every enabled head scored against their labels at each validation
        self.val_recon = build_reconstruction_metrics(self.renderer.heads if self.renderer is not None else [], model.num_classes, free_id)
        self.eval_metrics: nn.ModuleDict | None = None
        self.baseline_layers: torch.Tensor | None = None
        self.eval_results: dict | None = None

    def enable_full_eval(self, rayiou: bool = True, baseline_layers: torch.Tensor | None = None) -> None:
        """Also compute F-score, RayIoU and the height baseline in the next validation run
        (results in ``self.eval_results``, the format of ``h3o.evaluate.score_samples``)."""
        g = self.model_cfg.grid
        K = self.model_cfg.num_classes
        metrics = nn.ModuleDict({"fscore": ReconstructionFScore(g.voxel_size, g.range_min, free_id=self.free_id)})
        if rayiou:
            metrics["rayiou"] = RayIoU(K, self.free_id, g.voxel_size, g.range_min)
        if self.free_id == 0:  # SemanticKITTI-style SSC labels: also the benchmark's own SSC metrics
            metrics["ssc"] = SSCMetric(num_classes=K, empty_id=0)
        if baseline_layers is not None:
            metrics["baseline"] = Occ3DMIoU(num_classes=K, free_id=self.free_id)
            self.baseline_layers = torch.as_tensor(baseline_layers).long()
        self.eval_metrics = metrics.to(self.device)

    # ------------------------------------------------------------------ steps
    def forward(self, images, intrinsics, cam2ego):
        return self.net(images, intrinsics, cam2ego)

    def compute_losses(self, batch: dict, render: bool = True) -> dict[str, torch.Tensor]:
        """Unweighted loss terms and the weighted total: {"occ": ..., head: ..., "total": ...}."""
        feats, logits = self.net.features(batch["images"], batch["intrinsics"], batch["cam2ego"])
        mask = {"camera": batch.get("mask_camera"), "lidar": batch.get("mask_lidar"), "none": None}[self.model_cfg.occ_mask]
        terms = {"occ": occupancy_ce(logits, batch["occ"], mask, self.class_weights)}
        total = terms["occ"]
        if render and self.renderer is not None:
            aux, info = self.renderer(feats, batch, class_weights=self.class_weights)
            weights = self.renderer.loss_weights()
            for name, value in aux.items():
                terms[name] = value
                total = total + weights[name] * value
        terms["total"] = total
        return terms

    def training_step(self, batch, batch_idx):
        terms = self.compute_losses(batch, render=True)
        bad = [k for k, v in terms.items() if not torch.isfinite(v)]
        if bad:
            msg = f"non-finite loss term(s) {bad} at step {self.global_step} (samples {batch.get('token')})"
            if self.optim_cfg.on_nonfinite == "raise":
                raise FloatingPointError(msg + "; set optim.on_nonfinite=skip to skip such steps")
            warnings.warn(msg + "; step skipped")
            return None
        bs = batch["images"].shape[0]
        for k, v in terms.items():
            self.log(f"train/{k}", v.detach(), batch_size=bs, prog_bar=k in ("total", "occ"))
        return terms["total"]

    def validation_step(self, batch, batch_idx):
        if "has_occ" in batch and not bool(batch["has_occ"].all()):
            bad = [t for t, h in zip(batch.get("token", []), batch["has_occ"].tolist()) if not h]
            raise ValueError(f"validation sample(s) {bad} have no 3D labels; the validation split must be fully labelled")
        feats, logits = self.net.features(batch["images"], batch["intrinsics"], batch["cam2ego"])
        if len(self.val_recon) and "label_intrinsics" in batch:
            self._update_reconstruction(feats, batch)
        pred, gt, mask = logits.argmax(1), batch["occ"], batch.get("mask_camera")
        self.val_miou.update(pred, gt, mask)
        if self.eval_metrics is not None:
            self.eval_metrics["fscore"].update(pred, gt, mask)
            if "ssc" in self.eval_metrics:  # mask_camera = not .invalid for SemanticKITTI
                self.eval_metrics["ssc"].update(pred, gt, None if mask is None else ~mask)
            if "rayiou" in self.eval_metrics:
                self.eval_metrics["rayiou"].update(pred, gt)
            if "baseline" in self.eval_metrics:
                base = expand_baseline(self.baseline_layers, gt.shape[1:]).to(gt.device)
                self.eval_metrics["baseline"].update(base.expand_as(gt), gt, mask)

    def _update_reconstruction(self, feats, batch) -> None:
        """Render every pixel of the label maps (renderer in eval mode: samples at step centres, no
        jitter and no ray subsampling) and score the labelled ones. Full maps cost about
        N x h x w rays per sample, more than a training step's ``rays_per_sample``."""
        h, w = batch["depth"].shape[-2:] if "depth" in batch else batch["semantics"].shape[-2:]
        was_training = self.renderer.training
        self.renderer.eval()
        maps = self.renderer.render_maps(feats, batch["cam2ego"], batch["label_intrinsics"], (h, w))
        self.renderer.train(was_training)
        depth_head = self.renderer.heads["depth"] if "depth" in self.renderer.heads else None
        inside = bool(getattr(getattr(depth_head, "cfg", None), "inside_grid_only", True))
        update_from_maps(self.val_recon, maps, batch, depth_inside_grid_only=inside)

    def on_validation_epoch_end(self):
        recon = {}
        if len(self.val_recon):
            with warnings.catch_warnings():  # no labelled pixel (compute before update): NaN scores
                warnings.filterwarnings("ignore", message=".*compute.*before.*update")
                recon = reconstruction_results(self.val_recon)
            for k, v in recon.items():
                if not math.isnan(v):
                    self.log(f"val/{k}", v, sync_dist=False)  # compute() already summed the states over ranks
            for metric in self.val_recon.values():
                metric.reset()
        if self.eval_metrics is not None:
            from h3o.evaluate import results_from_metrics

            m = self.eval_metrics
            self.eval_results = results_from_metrics(
                self.val_miou, m["fscore"], m["rayiou"] if "rayiou" in m else None, m["baseline"] if "baseline" in m else None,
                self.class_names, self.free_id, self.baseline_layers, int(m["fscore"].compute()["num_samples"]),
            )
            if "ssc" in m:
                s = m["ssc"].compute()
                self.eval_results["ssc"] = {
                    "miou": float(s["miou"]) * 100.0,
                    "completion_iou": float(s["completion_iou"]) * 100.0,
                    "completion_precision": float(s["completion_precision"]) * 100.0,
                    "completion_recall": float(s["completion_recall"]) * 100.0,
                }
            if recon:
                self.eval_results["reconstruction"] = recon
            for metric in m.values():
                metric.reset()
        res = self.val_miou.compute()
        self.log("val/miou", res["miou"] * 100.0, prog_bar=True, sync_dist=False)
        self.val_miou.reset()

    def on_save_checkpoint(self, checkpoint):
        for name, p in self.named_parameters():
            if not torch.isfinite(p).all():
                raise FloatingPointError(f"refusing to write a checkpoint: parameter {name} is not finite")

    # ------------------------------------------------------------------ optim
    def configure_optimizers(self):
        oc = self.optim_cfg
        bb = [p for p in self.net.backbone.parameters() if p.requires_grad]
        bb_ids = {id(p) for p in bb}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in bb_ids]
        opt = torch.optim.AdamW(
            [{"params": bb, "lr": oc.lr * oc.backbone_lr_mult}, {"params": rest, "lr": oc.lr}],
            lr=oc.lr,
            weight_decay=oc.weight_decay,
        )
        total = max(1, int(self.trainer.estimated_stepping_batches))
        warm = oc.warmup_steps

        def factor(step: int) -> float:
            if warm and step < warm:
                return (step + 1) / warm
            p = min(1.0, (step - warm) / max(1, total - warm))
            return 0.5 * (1.0 + math.cos(math.pi * p)) * 0.99 + 0.01

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}
