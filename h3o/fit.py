"""``python -m h3o.fit --conf FILE [--conf FILE2] [key=value ...] [--resume]``: train, then evaluate.

The run folder ``out_dir/name`` receives the resolved ``config.yaml``, CSV and TensorBoard logs,
``checkpoints/last.ckpt`` and ``checkpoints/best-*.ckpt`` (by val mIoU) and ``results.json``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from h3o.config import Config, add_config_args, parse_config_args, to_object
from h3o.data.io import atomic_write_json, atomic_write_text
from h3o.data.prepared import read_meta
from h3o.datamodule import H3ODataModule, prepare_data_root
from h3o.lit import H3OModule


def run_dir_of(cfg: Config) -> Path:
    return Path(cfg.out_dir) / cfg.name


def check_against_dataset(cfg: Config) -> None:
    """The model's grid and class count must equal the dataset's; say which key differs."""
    meta = read_meta(cfg.data.root)
    g = cfg.model.grid
    problems = []
    if meta.num_classes != cfg.model.num_classes:
        problems.append(f"model.num_classes={cfg.model.num_classes} but the dataset has {meta.num_classes} classes")
    for key, mine, theirs in [("range_min", g.range_min, meta.range_min), ("range_max", g.range_max, meta.range_max)]:
        if any(abs(float(a) - float(b)) > 1e-6 for a, b in zip(mine, theirs)):
            problems.append(f"model.grid.{key}={list(mine)} but the dataset's is {list(theirs)}")
    if abs(g.voxel_size - meta.voxel_size) > 1e-9:
        problems.append(f"model.grid.voxel_size={g.voxel_size} but the dataset's is {meta.voxel_size}")
    if problems:
        raise SystemExit(f"error: config does not match dataset {cfg.data.root}: " + "; ".join(problems))


def build_module(cfg: Config) -> H3OModule:
    meta = read_meta(cfg.data.root)
    return H3OModule(cfg.model, cfg.optim, free_id=meta.free_id, class_names=meta.class_names)


def check_checkpoint(ckpt_path: Path, cfg: Config) -> None:
    """Refuse a checkpoint whose model config differs from the current one (names the keys)."""
    if not ckpt_path.is_file():
        raise SystemExit(f"error: checkpoint {ckpt_path} does not exist")
    try:
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    except Exception as e:
        raise SystemExit(f"error: checkpoint {ckpt_path} is unreadable ({e})")
    theirs = (ck.get("hyper_parameters") or {}).get("model")
    if theirs is None:
        raise SystemExit(f"error: {ckpt_path} is not an h3o checkpoint (no model hyper-parameters)")
    mine = asdict(cfg.model)
    diffs = _diff(mine, theirs, "model")
    # training-only settings (losses, rendering, initial weights) may differ; the network may not
    loss_only = (
        "model.renderer", "model.aux", "model.class_weight", "model.occ_mask", "model.backbone.weights",
        "model.backbone.frozen_stages", "model.lifter.chunk", "model.lifter.sparse",
    )
    structural = [d for d in diffs if not d.startswith(loss_only)]
    if structural:
        raise SystemExit(f"error: checkpoint {ckpt_path} was trained with another model config: " + "; ".join(structural[:8]))


def _diff(a, b, prefix: str) -> list[str]:
    """Differences between config dicts ``a`` (now) and ``b`` (checkpoint). A key the checkpoint
    lacks was added to h3o after it was written: its default is what that checkpoint used."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(b):
            out += _diff(a.get(k), b[k], f"{prefix}.{k}")
        return out
    return [] if a == b else [f"{prefix}: {b!r} in checkpoint, {a!r} now"]


def build_trainer(cfg: Config, run_dir: Path, extra_callbacks=()) -> L.Trainer:
    tc = cfg.trainer
    ckpt_dir = run_dir / "checkpoints"
    callbacks = [
        ModelCheckpoint(dirpath=ckpt_dir, filename="best-{epoch:03d}-{step:06d}", monitor="val/miou", mode="max", save_last=True, save_top_k=1),
        *extra_callbacks,
    ]
    if tc.ckpt_every_n_steps > 0:
        callbacks.append(ModelCheckpoint(dirpath=ckpt_dir, filename="step", every_n_train_steps=tc.ckpt_every_n_steps, save_last=True, save_top_k=0))
    if tc.progress_bar:
        callbacks.append(TQDMProgressBar(refresh_rate=1))
    loggers = [CSVLogger(run_dir, name="", version="csv"), TensorBoardLogger(run_dir, name="", version="tb", default_hp_metric=False)]
    return L.Trainer(
        default_root_dir=run_dir,
        max_epochs=tc.max_epochs,
        max_steps=tc.max_steps,
        accelerator=tc.accelerator,
        devices=tc.devices,
        num_nodes=tc.num_nodes,
        strategy=tc.strategy,
        precision=tc.precision,
        check_val_every_n_epoch=tc.check_val_every_n_epoch,
        log_every_n_steps=tc.log_every_n_steps,
        limit_train_batches=tc.limit_train_batches,
        limit_val_batches=tc.limit_val_batches,
        accumulate_grad_batches=tc.accumulate_grad_batches,
        gradient_clip_val=cfg.optim.grad_clip or None,
        deterministic=tc.deterministic,
        callbacks=callbacks,
        logger=loggers,
        enable_progress_bar=tc.progress_bar,
        enable_model_summary=False,
    )


def fit(dcfg: DictConfig, resume: bool = False, evaluate: bool = True) -> dict:
    """Train (or resume) the run described by ``dcfg`` and evaluate its best checkpoint.

    Returns the evaluation results (see ``h3o.evaluate``), also written to ``results.json``.
    """
    cfg = to_object(dcfg)
    run_dir = run_dir_of(cfg)
    ckpt_path = run_dir / "checkpoints" / "last.ckpt"
    if resume and not ckpt_path.is_file():
        raise SystemExit(f"error: --resume: no checkpoint at {ckpt_path}")
    if not resume and ckpt_path.is_file():
        raise SystemExit(f"error: run folder {run_dir} already has a checkpoint; pass --resume to continue it or choose another name=...")
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    prepare_data_root(cfg.data)
    check_against_dataset(cfg)
    if cfg.model.class_weighting not in ("none", "log_inverse"):
        raise SystemExit(f"error: model.class_weighting must be 'none' or 'log_inverse', got {cfg.model.class_weighting!r}")
    if cfg.model.class_weighting == "log_inverse" and not cfg.model.class_weights:
        from h3o.evaluation import class_frequencies, log_inverse_weights

        cfg.model.class_weights = log_inverse_weights(class_frequencies(cfg.data))
        print(f"[h3o] class weights (log_inverse): {[round(w, 2) for w in cfg.model.class_weights]}", flush=True)
    if resume:
        check_checkpoint(ckpt_path, cfg)
    trainer = build_trainer(cfg, run_dir)
    if trainer.is_global_zero:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(dcfg))
    module = build_module(cfg)
    dm = H3ODataModule(cfg.data, labels=module.label_specs())  # the 2D labels of the module's heads
    t0 = time.time()
    trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt_path) if resume else None)
    train_time = time.time() - t0
    if not evaluate:
        return {}
    from h3o.evaluation import evaluate_module_on_split

    best = trainer.checkpoint_callback.best_model_path or str(ckpt_path)
    results = evaluate_module_on_split(cfg, best, trainer=trainer)
    results["train_time_s"] = train_time
    results["peak_mem_bytes"] = _peak_memory_bytes()
    if trainer.is_global_zero:
        atomic_write_json(run_dir / "results.json", results)
    return results


def _peak_memory_bytes() -> int:
    if torch.cuda.is_available():
        return int(torch.cuda.max_memory_allocated())
    import resource

    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m h3o.fit", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_args(parser)
    parser.add_argument("--resume", action="store_true", help="continue the run from its checkpoints/last.ckpt")
    parser.add_argument("--no-eval", action="store_true", help="skip the final evaluation")
    args, dcfg = parse_config_args(parser, argv)
    print(OmegaConf.to_yaml(dcfg), flush=True)
    try:
        fit(dcfg, resume=args.resume, evaluate=not args.no_eval)
    except FileNotFoundError as e:  # a missing dataset, split, image or checkpoint: no traceback needed
        parser.exit(2, f"error: {e}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
