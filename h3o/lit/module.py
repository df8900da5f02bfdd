"""The LightningModule: H3ONet (the inference graph) with the training-only renderer, trained on
``h3o.lit.objective``'s loss under ``h3o.lit.guard``'s step guard, validated with ``h3o.metrics.suite``."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict

import lightning as L
import torch

from h3o.core.geometry import full_precision
from h3o.core.structured import check_values
from h3o.lit.checkpoints import nonfinite_tensors
from h3o.lit.ema import AVERAGE_PREFIX, WeightAverage, average_key, averaged_tensors, decay_at, swap_tensors, update_average
from h3o.lit.guard import (
    nonfinite_message,
    nonfinite_terms,
    restore_buffers,
    save_buffers,
    skip_verdict,
    summed_over_ranks,
    world_size,
    zero_loss,
)
from h3o.lit.objective import loss_terms, occupancy_terms
from h3o.lit.optim import OptimConfig, adamw_with_schedule, rebase_lrs
from h3o.metrics import lidar_origin
from h3o.metrics.reconstruction import build_reconstruction_metrics, reconstruction_results, update_from_maps
from h3o.metrics.suite import OccupancySuite
from h3o.model.decision import decide
from h3o.model.density import start_nearly_empty
from h3o.model.heads import data_label_specs, unique_specs
from h3o.model.net import H3ONet, ModelConfig, build_renderer


class H3OModule(L.LightningModule):
    """H3O training/evaluation. ``cfg`` is the full config (``h3o.config.schema.Config``) as a plain dict or object."""

    def __init__(self, model: ModelConfig, optim: OptimConfig, free_id: int, class_names: list[str],
                 extra_heads: dict | None = None):
        """``extra_heads``: {name: AuxHead} trained beside the enabled ``model.aux`` heads, composed in
        code (they are not in the saved hyper-parameters: a checkpoint of such a module loads only
        where the same heads are passed again)."""
        super().__init__()
        self.save_hyperparameters({"model": asdict(model), "optim": asdict(optim), "free_id": free_id, "class_names": list(class_names)})
        # the checks of a loaded config, so a module built from dataclasses directly (tests, notebooks,
        # a checkpoint's saved config) fails the same way, naming the key (ConfigError, a ValueError)
        check_values(model, "model")
        check_values(optim, "optim")
        self.model_cfg = model
        self.optim_cfg = optim
        self.free_id = free_id
        self.class_names = list(class_names)
        self.net = H3ONet(model)
        self.renderer = build_renderer(model, extra_heads, free_id)
        cw = torch.tensor(model.class_weights, dtype=torch.float32) if model.class_weights else None
        self.register_buffer("class_weights", cw, persistent=False)
        rc = model.renderer
        start_nearly_empty(  # the same start with or without rendered heads (a checkpoint overwrites it)
            self.renderer.density_head.bias if self.renderer is not None and self.renderer.density_head is not None else None,
            self.net.occ_head.classifier.bias if rc.density_from == "occupancy" else None,
            rc.initial_density, model.grid.voxel_size, free_id, cw)
        self.weight_average = WeightAverage(self._averaged()) if optim.ema_decay > 0 else None
        """The exponential moving average of the weights (``optim.ema_decay``), or None: what validations
        score; ``use_weight_average`` makes it the module's weights for inference."""
        self._average_in_place = False  # a validation runs on the averaged weights (they are swapped in)
        g = model.grid
        self.val_scores = OccupancySuite(model.num_classes, free_id, g.voxel_size, g.range_min, full=False)
        """The 3D scores of a validation: mIoU, and after ``enable_full_eval`` every score of the suite."""
        # rendered maps of every enabled head scored against their labels at each validation
        self.val_recon = build_reconstruction_metrics(self.renderer.heads if self.renderer is not None else {}, model.num_classes, free_id)
        self.full_eval = False
        self.eval_results: dict | None = None
        self._window_live = False  # a batch since the last optimiser step contributed a loss
        self.skipped_steps = 0
        """Training steps skipped as non-finite (``optim.on_nonfinite=skip``), over every resume."""
        self.updates = 0
        """Optimiser updates made (steps that changed the weights), over every resume: the learning-rate
        schedule advances on these only."""
        self.supervision: dict[str, int] = {}
        """What reached each loss over the updates made, summed: ``occ_voxels``,
        ``num_rays``, ``rays/<head>``, ... (``h3o.lit.objective.loss_terms``' counts); under DDP every rank's
        batches, so each rank (and each checkpoint) holds the global batch's totals."""
        self._stepped = False

    def _averaged(self) -> list[tuple[str, torch.Tensor]]:
        """The (name, tensor) pairs the weight average follows: the network's and the renderer's."""
        return averaged_tensors({"net": self.net, "renderer": self.renderer})

    def _swap_average(self) -> None:
        swap_tensors(self.weight_average.tensors(), [t for _, t in self._averaged()])
        self._average_in_place = not self._average_in_place

    def use_weight_average(self) -> H3OModule:
        """Make the weight average (if any) the module's weights and drop it: a loaded checkpoint's
        inference weights. Returns the module."""
        if self.weight_average is not None:
            if not self._average_in_place:
                self._swap_average()
            self.weight_average = None
            self._average_in_place = False
        return self

    def label_specs(self) -> list:
        """The ``LabelSpec`` of each auxiliary head, in the renderer's order."""
        return [] if self.renderer is None else unique_specs(head.labels for head in self.renderer.heads.values())

    def data_label_specs(self) -> list:
        """The 2D label maps its datamodule must read (``H3ODataModule(data, labels=module.data_label_specs())``):
        the heads' (``label_specs``) and what the renderer's rules need (``h3o.model.heads.data_label_specs``)."""
        entry = self.renderer is not None and self.renderer.needs_lidar_depth()
        return data_label_specs(self.label_specs(), self.model_cfg.renderer, entry_classes=entry)

    def enable_full_eval(self, rayiou: bool = True, baseline_layers: torch.Tensor | None = None) -> None:
        """Also compute F-score, RayIoU and the height baseline in the next validation run
        (results in ``self.eval_results``, the format of ``h3o.metrics.report.results_from_metrics``)."""
        g = self.model_cfg.grid
        self.val_scores = OccupancySuite(
            self.model_cfg.num_classes, self.free_id, g.voxel_size, g.range_min, full=True, rayiou=rayiou,
            ray_origin=lidar_origin(self.class_names), ssc=self.free_id == 0,  # SemanticKITTI-style labels: its SSC scores too
            baseline_layers=baseline_layers,
        ).to(self.device)
        self.full_eval = True

    # ------------------------------------------------------------------ steps
    def forward(self, images, intrinsics, cam2ego):
        return self.net(images, intrinsics, cam2ego)

    def occupancy_terms(self, logits: torch.Tensor, batch: dict) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """``h3o.lit.objective.occupancy_terms`` with this module's config and class weights."""
        return occupancy_terms(logits, batch, self.model_cfg, self.class_weights)

    def compute_losses(self, batch: dict, render: bool = True, counts: dict | None = None) -> dict[str, torch.Tensor]:
        """Unweighted loss terms and the weighted total: {"occ": ..., head: ..., "total": ...} (``h3o.lit.objective.loss_terms``);
        ``counts`` receives what reached each loss."""
        return loss_terms(self.net, self.renderer, batch, self.model_cfg, self.class_weights, render, counts)

    def training_step(self, batch, batch_idx):
        """The weighted loss of one batch, or a skipped step: on a 3D-only model a batch without any
        3D label (momentum and weight decay alone would otherwise still move the weights under a
        3D-label budget), and a non-finite loss or BatchNorm statistic with ``optim.on_nonfinite=skip``.
        A skipped step leaves the weights, the optimiser moments and the BatchNorm statistics as they
        were. Under DDP the decision is collective, taken on the global batch: the step is skipped
        when any rank's loss is non-finite, or (3D only) when no rank's batch has a 3D label; a rank
        without 3D labels in a step that others supervise backpropagates its zero 3D loss. A skipping
        rank backpropagates a zero loss over every parameter, so the gradient all-reduce stays matched."""
        unlabelled = self.renderer is None and "has_occ" in batch and not bool(batch["has_occ"].any())
        distributed = world_size() > 1
        if unlabelled and not distributed:
            return None  # nothing supervises this batch: no forward pass either
        saved = save_buffers(self)
        counts: dict = {}
        terms = self.compute_losses(batch, render=True, counts=counts)
        bad, bad_buffers = nonfinite_terms(terms, self)
        local_bad = bool(bad or bad_buffers)
        any_bad, any_unlabelled = skip_verdict(self.device, local_bad, unlabelled, distributed)
        if not (any_bad or any_unlabelled):
            bs = batch["images"].shape[0]
            for k, v in terms.items():
                self.log(f"train/{k}", v.detach(), batch_size=bs, prog_bar=k in ("total", "occ"))
            for k, v in counts.items():  # what reached each loss: rays per head, 3D voxels, the rendered depth
                self.log(f"train/{k}", float(v), batch_size=bs)
            # collective under DDP: every rank reaches this branch together (the verdict is shared)
            self._accumulate_counts(summed_over_ranks(counts))
            if self.global_step == 0 and "depth/rendered_m" in counts and not getattr(self, "_reported_start", False):
                self._reported_start = True
                print(f"[h3o] untrained volume: rendered depth {counts['depth/rendered_m']:.2f} m against LiDAR {counts['depth/lidar_m']:.2f} m "
                      f"on the first batch's depth rays (model.renderer.initial_density={self.model_cfg.renderer.initial_density:g})", flush=True)
            self._window_live = True
            return terms["total"]
        restore_buffers(self, saved)
        if any_bad:
            msg = nonfinite_message(bad, bad_buffers, local_bad, self.global_step, batch.get("token"))
            if self.optim_cfg.on_nonfinite == "raise":
                raise FloatingPointError(
                    msg + "; the last checkpoint is the last finite state: lower optim.lr and --resume, "
                    "or set optim.on_nonfinite=skip to skip such steps"
                )
            self.skipped_steps += 1
            warnings.warn(msg + "; step skipped")
        return zero_loss(self, self.device) if distributed else None

    def optimizer_step(self, epoch, batch_idx, optimizer, optimizer_closure=None):
        """Lightning's step, except when every batch since the last step was skipped (``training_step``;
        one batch unless ``trainer.accumulate_grad_batches`` > 1): the gradients (zeros under DDP) are
        dropped and the closure reports no loss, so neither AdamW (a parameter without a gradient is
        left alone, its moments included) nor a GradScaler steps."""

        def closure():
            result = optimizer_closure() if optimizer_closure is not None else None
            if not self._window_live:
                optimizer.zero_grad(set_to_none=True)
                return None
            return result

        optimizer.step(closure=closure)
        self._stepped = self._window_live
        if self._stepped and self.weight_average is not None:
            update_average(self.weight_average.tensors(), [t for _, t in self._averaged()], decay_at(self.optim_cfg.ema_decay, self.updates))
        self.updates += int(self._stepped)
        self._window_live = False

    def lr_scheduler_step(self, scheduler, metric):
        """The schedule advances on optimiser updates only: a skipped step (no 3D label on a 3D-only
        model, a non-finite loss) does not spend the learning rate of the update it did not make."""
        if self._stepped:
            scheduler.step() if metric is None else scheduler.step(metric)

    def _accumulate_counts(self, counts: dict[str, int]) -> None:
        for k, v in counts.items():
            self.supervision[k] = self.supervision.get(k, 0) + v

    def validation_step(self, batch, batch_idx):
        if "has_occ" in batch and not bool(batch["has_occ"].all()):
            bad = [t for t, h in zip(batch.get("token", []), batch["has_occ"].tolist()) if not h]
            raise ValueError(f"validation sample(s) {bad} have no 3D labels; the validation split must be fully labelled")
        if batch.get("mask_camera") is None:
            raise ValueError(f"validation sample(s) {list(batch.get('token', []))} have no mask_camera: Occ3D scores count "
                             "only the voxels inside it (give an all-True mask to count every voxel)")
        feats, logits = self.net.features(batch["images"], batch["intrinsics"], batch["cam2ego"])
        if len(self.val_recon) and "label_intrinsics" in batch:
            self._update_reconstruction(feats, batch, logits)
        pred, gt, mask = self.predict_labels(feats, logits), batch["occ"], batch["mask_camera"]
        self.val_scores.update(pred, gt, mask)

    def predict_labels(self, feats: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """Class ids (B, X, Y, Z) int64 of every voxel: ``model.decision`` on the fp32 scoring logits."""
        return decide(self.scoring_logits(feats, logits), self.free_id, self.model_cfg.decision, self.class_weights)

    def scoring_logits(self, feats: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """The logits (B, K, X, Y, Z) every score is computed from: in fp32. Under bf16 / fp16 autocast
        the final 1x1x1 classifier ran in the low precision, whose rounding ties close classes and
        flips argmax decisions; it is run again in fp32 on the same features (18 x C MACs per voxel)."""
        if logits.dtype == torch.float32:
            return logits
        conv = self.net.occ_head.classifier
        with full_precision(feats.device.type):  # weights in fp32 too (bf16-true keeps them in bf16)
            bias = None if conv.bias is None else conv.bias.float()
            return torch.nn.functional.conv3d(feats.float(), conv.weight.float(), bias)

    def _update_reconstruction(self, feats, batch, logits=None) -> None:
        """Render every pixel of the label maps (renderer in eval mode: samples at step centres, no
        jitter and no ray subsampling) and score the labelled ones. Full maps cost about
        N x h x w rays per sample, more than a training step's ``rays_per_sample``."""
        present = [batch[hd.label_key] for hd in self.renderer.heads.values() if hd.label_key in batch]
        if not present:
            return
        h, w = present[0].shape[-2:]
        was_training = self.renderer.training
        self.renderer.eval()
        maps = self.renderer.render_maps(feats, batch["cam2ego"], batch["label_intrinsics"], (h, w), logits, self.class_weights)
        self.renderer.train(was_training)
        update_from_maps(self.val_recon, maps, batch, self.renderer.heads, keep=self.renderer.kept_pixels(batch))

    def on_validation_epoch_start(self):
        if self.weight_average is not None and not self._average_in_place:
            self._swap_average()  # validation scores the averaged weights; training's come back at the end

    def on_validation_epoch_end(self):
        try:
            self._end_validation()
        finally:
            if self._average_in_place and self.weight_average is not None:
                self._swap_average()

    def _end_validation(self):
        recon = {}
        if len(self.val_recon):
            with warnings.catch_warnings():  # no labelled pixel (compute before update): NaN scores
                warnings.filterwarnings("ignore", message=".*compute.*before.*update")
                recon = reconstruction_results(self.val_recon, self.renderer.heads)
            for k, v in recon.items():
                if not math.isnan(v):
                    self.log(f"val/{k}", v, sync_dist=False)  # compute() already summed the states over ranks
            for metric in self.val_recon.values():
                metric.reset()
        if self.full_eval:
            self.eval_results = self.val_scores.results(self.class_names)
            if recon:
                self.eval_results["reconstruction"] = recon
        res = self.val_scores.miou.compute()
        self.log("val/miou", res["miou"] * 100.0, prog_bar=True, sync_dist=False)
        self.val_scores.reset()

    def on_fit_start(self):
        self._fit_started = time.monotonic()

    def train_time_s(self) -> float:
        """Training seconds so far, over every resume of the run."""
        started = getattr(self, "_fit_started", None)
        return getattr(self, "_train_time_before", 0.0) + (time.monotonic() - started if started is not None else 0.0)

    def on_save_checkpoint(self, checkpoint):
        if self._average_in_place and "state_dict" in checkpoint:  # saved inside a validation (a SIGTERM):
            sd = checkpoint["state_dict"]  # keep the live weights as the weights and the average as the average
            for i, (name, _) in enumerate(self._averaged()):
                sd[name], sd[average_key(i)] = sd[average_key(i)], sd[name]
        # parameters, buffers (BatchNorm statistics) and optimizer moments alike: a checkpoint must
        # stay a state training can resume from
        bad = nonfinite_tensors(checkpoint.get("state_dict", {})) + nonfinite_tensors(checkpoint.get("optimizer_states", []), "optimizer_states")
        if bad:
            raise FloatingPointError(f"refusing to write a checkpoint: {', '.join(bad[:5])} not finite")
        checkpoint["h3o_train_time_s"] = self.train_time_s()
        checkpoint["h3o_skipped_steps"] = self.skipped_steps
        checkpoint["h3o_updates"] = self.updates
        checkpoint["h3o_supervision"] = dict(self.supervision)

    def on_load_checkpoint(self, checkpoint):
        sd = checkpoint.get("state_dict")
        if sd is not None:  # a resume that turns optim.ema_decay on or off
            if self.weight_average is None:
                for k in [k for k in sd if k.startswith(AVERAGE_PREFIX)]:
                    del sd[k]
            elif not any(k.startswith(AVERAGE_PREFIX) for k in sd):
                for i, (name, _) in enumerate(self._averaged()):
                    sd[average_key(i)] = sd[name].clone()  # the average starts at the resumed weights
        self._train_time_before = float(checkpoint.get("h3o_train_time_s", 0.0))
        self.skipped_steps = int(checkpoint.get("h3o_skipped_steps", 0))
        self.updates = int(checkpoint.get("h3o_updates", checkpoint.get("global_step", 0)))
        self.supervision = {k: int(v) for k, v in checkpoint.get("h3o_supervision", {}).items()}
        rebase_lrs(checkpoint, self.optim_cfg)  # a resume trains with the current optim.lr / weight_decay

    def configure_optimizers(self):
        bb = [p for p in self.net.backbone.parameters() if p.requires_grad]
        bb_ids = {id(p) for p in bb}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in bb_ids]
        return adamw_with_schedule(bb, rest, self.optim_cfg, int(self.trainer.estimated_stepping_batches))
