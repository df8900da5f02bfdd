"""Model-based evaluation: a checkpoint (or a module) scored on a split with every metric.

Runs through ``Trainer.validate``, so it is exact under DDP (metric states are summed over
processes and the distributed sampler repeats no sample).
"""

from __future__ import annotations

import functools
import itertools
import sys
from pathlib import Path

import lightning as L
import torch
import torch.distributed as dist

from h3o.config import one_line
from h3o.data.classes import IGNORE_INDEX
from h3o.data.dataset import occ_budget_tokens
from h3o.data.prepared import has_occ_labels, load_labels2d, load_occ_labels, read_meta, read_split
from h3o.datamodule import H3ODataModule, occ_label_tokens
from h3o.hardware import describe_machine
from h3o.inference import dataset_for, load_module, prepare_for_inference, with_decision
from h3o.metrics.baseline import height_baseline_from_histograms, layer_histograms
from h3o.metrics.report import print_report
from h3o.runs import build_trainer


@functools.lru_cache(maxsize=8)
def _train_histograms(root: str, split: str, limit: int, occ_fraction: float = 1.0, occ_seed: int = 0, limit_train: int = 0) -> torch.Tensor:
    meta = read_meta(root)
    tokens = read_split(root, split)
    if occ_fraction < 1.0:  # a 3D-label budget: only the kept samples' labels may be read
        kept = occ_budget_tokens(tokens[:limit_train] if limit_train else tokens, occ_fraction, occ_seed)
        tokens = [t for t in tokens if t in kept]
    tokens = list(itertools.islice((t for t in tokens if has_occ_labels(root, t)), limit))

    def pairs():
        for t in tokens:
            occ = load_occ_labels(root, t, meta)
            yield occ["semantics"].astype("int64"), occ["mask_camera"].astype(bool)

    return layer_histograms(pairs(), meta.num_classes)


def train_histograms(data_cfg, limit: int = 200) -> torch.Tensor:
    """(Z, K) class counts per z layer inside mask_camera over up to ``limit`` training samples that
    have 3D labels (under a 3D-label budget, only the kept ones).

    Read once per process: the class weights at the start of training and the height baseline at the
    end share it (a copy is returned, so callers may modify theirs)."""
    return _train_histograms(
        str(data_cfg.root), data_cfg.train_split, limit, float(getattr(data_cfg, "occ_label_fraction", 1.0)),
        int(getattr(data_cfg, "occ_label_seed", 0)), int(getattr(data_cfg, "limit_train", 0)),
    ).clone()


def train_baseline_layers(data_cfg, limit: int = 200) -> torch.Tensor:
    """The height baseline (one class per z layer) fitted on up to ``limit`` training samples' GT."""
    return height_baseline_from_histograms(train_histograms(data_cfg, limit), read_meta(data_cfg.root).free_id)


def class_frequencies(data_cfg, limit: int = 200) -> torch.Tensor:
    """(K,) float64 frequency of each class inside mask_camera over up to ``limit`` training samples."""
    counts = train_histograms(data_cfg, limit).sum(0).double()
    return counts / counts.sum().clamp(min=1.0)


def log_inverse_weights(freq: torch.Tensor, c: float = 1.02) -> list[float]:
    """ENet's class weights ``1 / ln(c + f)`` for frequencies ``f`` (K,)."""
    return (1.0 / torch.log(c + freq)).tolist()


def train_label_counts(data_cfg) -> dict[str, int]:
    """{"samples": training samples, "with_3d_labels": those that train with 3D labels} (the split
    as ``data.limit_train`` cuts it, under the 3D-label budget ``data.occ_label_fraction``)."""
    tokens = read_split(data_cfg.root, data_cfg.train_split)
    if data_cfg.limit_train:
        tokens = tokens[: data_cfg.limit_train]
    kept = occ_label_tokens(data_cfg)
    labelled = sum(1 for t in tokens if (kept is None or t in kept) and has_occ_labels(data_cfg.root, t))
    return {"samples": len(tokens), "with_3d_labels": labelled}


def semantic_frequencies_2d(data_cfg, limit: int = 200) -> torch.Tensor:
    """(K,) float64 frequency of each class among the labelled pixels of the 2D semantic maps
    (``semantics`` in labels2d.npz; 255 = no label) of up to ``limit`` training samples."""
    meta = read_meta(data_cfg.root)
    counts = torch.zeros(meta.num_classes, dtype=torch.float64)
    tokens = read_split(data_cfg.root, data_cfg.train_split)[:limit]
    for t in tokens:
        maps = load_labels2d(data_cfg.root, t, ["semantics"])
        if maps is None:
            continue
        sem = torch.as_tensor(maps["semantics"].astype("int64")).flatten()
        sem = sem[sem != IGNORE_INDEX]
        if sem.numel() and int(sem.max()) >= meta.num_classes:
            raise ValueError(f"sample {t}: 2D semantic label {int(sem.max())} is not a class (dataset has {meta.num_classes})")
        counts += torch.bincount(sem, minlength=meta.num_classes).double()
    if counts.sum() == 0:
        raise ValueError(f"data.root={data_cfg.root}: no training sample has 3D labels nor labelled 2D semantic pixels "
                         "to weight the classes by; set model.class_weighting=none")
    return counts / counts.sum()


def log_inverse_class_weights(data_cfg) -> tuple[list[float], str]:
    """``model.class_weighting: log_inverse``'s weights and what they were counted on: the classes of the
    training samples' 3D labels (inside mask_camera), or, when no training sample keeps 3D labels
    (``data.occ_label_fraction: 0``), of their 2D semantic pixels. No pixel is ever labelled free,
    so free then gets the smallest weight of the other classes: it fills most of any grid, and its
    weight tilts the occupancy logits of ``density_from: occupancy`` (the logit adjustment)."""
    if train_label_counts(data_cfg)["with_3d_labels"]:
        return log_inverse_weights(class_frequencies(data_cfg)), "the training samples' 3D labels"
    free_id = read_meta(data_cfg.root).free_id
    w = log_inverse_weights(semantic_frequencies_2d(data_cfg))
    w[free_id] = min(v for c, v in enumerate(w) if c != free_id)
    return w, "the 2D semantic labels (no training sample keeps 3D labels; free takes the smallest weight)"


def evaluate_module_on_split(cfg, ckpt_path: str | Path | None, trainer: L.Trainer | None = None, module=None, rayiou: bool = True, baseline: bool = True) -> dict:
    """Score a checkpoint (or ``module``) on ``cfg.data.val_split``; returns the results dict (percent).

    ``trainer``: an existing Trainer to reuse (e.g. the one that trained); otherwise one is built from
    ``cfg.trainer`` without loggers or checkpoints (``h3o.runs.build_trainer(cfg, None)``).
    """
    if module is None:  # loaded here, so nobody trains it again: norms folded for inference
        module = prepare_for_inference(load_module(ckpt_path))
    with_decision(module, cfg.model.decision)  # the command's decision rule (weights unchanged)
    layers = None
    try:  # scoring the validation split must not depend on the training split being intact
        counts = train_label_counts(cfg.data)
    except (FileNotFoundError, ValueError) as e:
        counts = None
        print(f"[h3o] warning: training split unreadable ({one_line(e)})", file=sys.stderr, flush=True)
    if baseline and counts is not None and not counts["with_3d_labels"]:
        print(f"[h3o] height baseline skipped: none of the {counts['samples']} training samples has 3D labels to fit it on "
              f"(data.occ_label_fraction={cfg.data.occ_label_fraction:g})", flush=True)
    elif baseline:
        try:
            layers = train_baseline_layers(cfg.data)
        except (FileNotFoundError, ValueError) as e:
            print(f"[h3o] warning: height baseline skipped (training labels unreadable: {one_line(e)})", file=sys.stderr, flush=True)
    module.enable_full_eval(rayiou=rayiou, baseline_layers=layers)
    if trainer is None:
        trainer = build_trainer(cfg, None)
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
    """The ``--viz N`` pictures (h3o.pictures.visualise_dataset), written by rank 0 only."""
    if dist.is_available() and dist.is_initialized() and dist.get_rank() != 0:
        return
    # deferred: matplotlib, needed only for --viz
    from h3o.pictures import visualise_dataset

    if viz_dir is None:
        ckpt = Path(ckpt)
        viz_dir = (ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent) / "viz"
    paths = visualise_dataset(module if module is not None else load_module(ckpt), dataset_for(cfg.data), n, viz_dir, results)
    print(f"wrote {len(paths)} pictures to {viz_dir}")
