"""``python -m h3o.fit --conf FILE [--conf FILE2] [key=value ...] [--resume]``: train, then evaluate.

The run folder ``out_dir/name`` receives the resolved ``config.yaml``, CSV and TensorBoard logs,
``checkpoints/last.ckpt`` and ``checkpoints/best-*.ckpt`` (by val mIoU) and ``results.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from h3o.checkpoints import read_compatible
from h3o.config import Config, add_config_args, parse_config_args, to_object, user_errors
from h3o.data.io import atomic_write_json, atomic_write_text
from h3o.data.prepared import read_meta
from h3o.datamodule import H3ODataModule, prepare_data_root
from h3o.lit import H3OModule
from h3o.runs import LastCheckpoint, ResumableCSVLogger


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


def drop_untracked_best(ck: dict, ckpt_dir: Path) -> None:
    """Remove the best-*.ckpt files that the resumed checkpoint does not know: they were written after
    it (before a kill), the resume redoes that work, and the best callback would otherwise save its
    own copy beside them (``best-...-v1.ckpt``)."""
    if int(os.environ.get("LOCAL_RANK", "0")) != 0 or int(os.environ.get("NODE_RANK", "0")) != 0:
        return
    known = set()
    for key, state in (ck.get("callbacks") or {}).items():
        if "val/miou" in str(key) and isinstance(state, dict):
            known |= {Path(p).name for p in (state.get("best_k_models") or {})}
            known.add(Path(str(state.get("best_model_path") or "")).name)
    for p in ckpt_dir.glob("best-*.ckpt"):
        if p.name not in known:
            p.unlink(missing_ok=True)


def build_trainer(cfg: Config, run_dir: Path, extra_callbacks=(), resume_step: int | None = None) -> L.Trainer:
    """The Trainer of a run; ``resume_step``: the global step of the checkpoint being resumed (the CSV
    history is kept up to it)."""
    tc = cfg.trainer
    ckpt_dir = run_dir / "checkpoints"
    callbacks = [
        ModelCheckpoint(dirpath=ckpt_dir, filename="best-{epoch:03d}-{step:06d}", monitor="val/miou", mode="max", save_top_k=1),
        LastCheckpoint(ckpt_dir, tc.ckpt_every_n_steps),  # the only writer of last.ckpt
        *extra_callbacks,
    ]
    if tc.progress_bar:
        callbacks.append(TQDMProgressBar(refresh_rate=1))
    loggers = [
        ResumableCSVLogger(run_dir, name="", version="csv", resume_step=resume_step),
        TensorBoardLogger(run_dir, name="", version="tb", default_hp_metric=False),
    ]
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
        use_distributed_sampler=False,  # the training sampler shards itself (EpochSampler), validation's is set by the datamodule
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
    ck = read_compatible(ckpt_path, cfg.model) if resume else None  # before any work: refuse an unsafe or foreign file
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    prepare_data_root(cfg.data)
    check_against_dataset(cfg)
    if cfg.model.class_weighting == "log_inverse" and not cfg.model.class_weights:
        from h3o.evaluation import class_frequencies, log_inverse_weights

        cfg.model.class_weights = log_inverse_weights(class_frequencies(cfg.data))
        print(f"[h3o] class weights (log_inverse): {[round(w, 2) for w in cfg.model.class_weights]}", flush=True)
    resume_step = int(ck["global_step"]) if ck else None
    if ck is not None:
        drop_untracked_best(ck, ckpt_path.parent)
    del ck
    # A step-0 last.ckpt is the initial state (written before the first step, see LastCheckpoint):
    # the seed rebuilds it, and Lightning's loop restore assumes a checkpoint written after a step
    # (it would number the steps from 1), so such a resume starts afresh.
    from_ckpt = str(ckpt_path) if resume and resume_step else None
    trainer = build_trainer(cfg, run_dir, resume_step=resume_step)
    if trainer.is_global_zero:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(dcfg))
    module = build_module(cfg)
    dm = H3ODataModule(cfg.data, labels=module.label_specs())  # the 2D labels of the module's heads
    # weights_only=True: Lightning's own torch.load of the resumed file unpickles no objects either
    trainer.fit(module, datamodule=dm, ckpt_path=from_ckpt, weights_only=True)
    train_time = module.train_time_s()
    if not evaluate:
        return {}
    from h3o.evaluation import evaluate_module_on_split

    best = trainer.checkpoint_callback.best_model_path
    if not best or not Path(best).is_file():
        # a kill between writing a new best-*.ckpt (removing the old one) and last.ckpt leaves a
        # last.ckpt that names the removed file: take the newest best on disk instead
        on_disk = sorted(ckpt_path.parent.glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
        best = str(on_disk[-1] if on_disk else ckpt_path)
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
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    args, dcfg = parse_config_args(parser, argv)
    print(OmegaConf.to_yaml(dcfg), flush=True)
    with user_errors(parser, args.debug):
        fit(dcfg, resume=args.resume, evaluate=not args.no_eval)
    return 0


if __name__ == "__main__":
    sys.exit(main())
