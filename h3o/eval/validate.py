"""Model-based evaluation: a checkpoint (or a module) scored on a split with every metric.

Runs through ``Trainer.validate``, so it is exact under DDP (metric states are summed over
processes and the distributed sampler repeats no sample).
"""

from __future__ import annotations

import sys
from pathlib import Path

import lightning as L
import torch.distributed as dist

from h3o.config.cli import one_line
from h3o.config.schema import trainer_device_args
from h3o.core.hardware import describe_machine
from h3o.data.datamodule import H3ODataModule
from h3o.eval.label_stats import train_baseline_layers, train_label_counts
from h3o.eval.loading import dataset_for, load_module, prepare_for_inference, with_decision
from h3o.metrics.report import print_report


def evaluation_trainer(cfg) -> L.Trainer:
    """A Trainer for ``Trainer.validate`` on ``cfg.trainer``'s devices and precision: no loggers, checkpoints or callbacks."""
    return L.Trainer(**trainer_device_args(cfg.trainer), logger=False, enable_checkpointing=False)


def evaluate_module_on_split(cfg, ckpt_path: str | Path | None, trainer: L.Trainer | None = None, module=None, rayiou: bool = True,
                             baseline: bool = True, train_data=None) -> dict:
    """Score a checkpoint (or ``module``) on ``cfg.data.val_split``; returns the results dict (percent).

    ``trainer``: an existing Trainer to reuse (e.g. the one that trained); otherwise one is built from
    ``cfg.trainer`` without loggers or checkpoints (``evaluation_trainer``).
    ``train_data``: the data config the model was trained with (``h3o.eval.loading.training_data_of``), which
    the training-split counts and the height baseline describe; default ``cfg.data``.
    """
    train_data = cfg.data if train_data is None else train_data
    if module is None:  # loaded here, so nobody trains it again: norms folded for inference
        module = prepare_for_inference(load_module(ckpt_path))
    with_decision(module, cfg.model.decision)  # the command's decision rule (weights unchanged)
    layers = None
    try:  # scoring the validation split must not depend on the training split being intact
        counts = train_label_counts(train_data)
    except (FileNotFoundError, ValueError) as e:
        counts = None
        print(f"[h3o] warning: training split unreadable ({one_line(e)})", file=sys.stderr, flush=True)
    if baseline and counts is not None and not counts["with_3d_labels"]:
        print(f"[h3o] height baseline skipped: none of the {counts['samples']} training samples has 3D labels to fit it on "
              f"(data.occ_label_fraction={train_data.occ_label_fraction:g})", flush=True)
    elif baseline:
        try:
            layers = train_baseline_layers(train_data)
        except (FileNotFoundError, ValueError) as e:
            print(f"[h3o] warning: height baseline skipped (training labels unreadable: {one_line(e)})", file=sys.stderr, flush=True)
    module.enable_full_eval(rayiou=rayiou, baseline_layers=layers)
    if trainer is None:
        trainer = evaluation_trainer(cfg)
    trainer.validate(module, datamodule=H3ODataModule(cfg.data, labels=module.data_label_specs()), verbose=False)
    results = dict(module.eval_results)
    results["split"] = cfg.data.val_split
    if counts is not None:  # what the configured training split gives the model to learn from
        results["train_samples"] = counts
    results["checkpoint"] = str(ckpt_path) if ckpt_path else None
    # what it ran on, and in which precision as resolved (config.yaml may say 'auto')
    results["device"] = {"precision": str(trainer.precision), **describe_machine(cfg.trainer.accelerator).as_dict()}
    if trainer.is_global_zero:
        print_report(results, module.class_names)
    return results


def write_viz(cfg, ckpt: Path, n: int, viz_dir: Path | None, results: dict, module=None) -> None:
    """The ``--viz N`` pictures (h3o.viz.model_figures.visualise_dataset), written by rank 0 only."""
    if dist.is_available() and dist.is_initialized() and dist.get_rank() != 0:
        return
    # deferred: matplotlib, needed only for --viz
    from h3o.viz.model_figures import visualise_dataset

    if viz_dir is None:
        ckpt = Path(ckpt)
        viz_dir = (ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent) / "viz"
    paths = visualise_dataset(module if module is not None else load_module(ckpt), dataset_for(cfg.data), n, viz_dir, results)
    print(f"wrote {len(paths)} pictures to {viz_dir}")
