"""Training a run: ``fit`` trains (or resumes) the run a config describes and evaluates its best
checkpoint. Called by the ``h3o.fit`` and ``h3o.sweep`` commands and the notebooks.

The run folder ``out_dir/name`` receives the resolved ``config.yaml``, CSV and TensorBoard logs,
``checkpoints/last.ckpt`` and ``checkpoints/best-*.ckpt`` (by val mIoU) and ``results.json``.
"""

from __future__ import annotations

import resource
import sys
import warnings
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from h3o.config.dataset_match import check_against_dataset
from h3o.config.schema import Config, to_object
from h3o.core.hardware import resolve_and_report
from h3o.core.io import atomic_write_json, atomic_write_text, make_dir
from h3o.data.datamodule import H3ODataModule, prepare_data_root
from h3o.data.prepared import read_meta
from h3o.eval.label_stats import apply_class_weights
from h3o.eval.validate import evaluate_module_on_split
from h3o.lit.checkpoints import read_compatible
from h3o.lit.module import H3OModule
from h3o.train.compile import FirstStepsTimer, compile_stages
from h3o.train.folder import code_version, drop_untracked_best, run_dir_of, training_code
from h3o.train.trainer import LastCheckpoint, build_trainer


class Preempted(SystemExit):
    """Training stopped by SIGTERM (a scheduler's preemption notice): ``last.ckpt`` holds a state to
    resume from and no evaluation ran. Exit status 143 (128 + SIGTERM), also where nothing catches it."""

    def __init__(self, step: int | None, ckpt_path: Path):
        super().__init__(143)
        self.step = step
        self.ckpt_path = ckpt_path

    def __str__(self) -> str:
        if self.step is None:
            return "[h3o] stopped by SIGTERM before any checkpoint was written: run the same command again"
        return (f"[h3o] stopped by SIGTERM: {self.ckpt_path} holds step {self.step} (no final evaluation); "
                "continue with the same command and --resume")


def _preempted(trainer: L.Trainer, ckpt_path: Path, resume_step: int | None) -> Preempted:
    """The ``Preempted`` of a trainer that received SIGTERM: the step its LastCheckpoint last wrote,
    else the resumed checkpoint's (still on disk), else none."""
    written = next((cb.written_step for cb in trainer.callbacks if isinstance(cb, LastCheckpoint)), None)
    step = written if written is not None else resume_step if ckpt_path.is_file() else None
    return Preempted(step, ckpt_path)


def build_module(cfg: Config) -> H3OModule:
    """A freshly initialised module for ``cfg``, with the dataset's free id and class names."""
    meta = read_meta(cfg.data.root)
    return H3OModule(cfg.model, cfg.optim, free_id=meta.free_id, class_names=meta.class_names)


def fit(dcfg: DictConfig, resume: bool = False, evaluate: bool = True) -> dict:
    """Train (or resume) the run described by ``dcfg`` and evaluate its best checkpoint.

    Returns the evaluation results (see ``h3o.metrics.report``), also written to ``results.json``.
    """
    cfg = to_object(dcfg)
    # once, before any work: 'auto' becomes the device's precision, an emulated bf16 warns
    requested = cfg.trainer.precision
    cfg.trainer.precision, _ = resolve_and_report(requested, cfg.trainer.accelerator)
    sized = cfg.trainer.by_precision.get(cfg.trainer.precision) if requested == "auto" else None
    if sized:  # already merged by h3o.config.load.load_config
        print(f"[h3o] trainer.by_precision.{cfg.trainer.precision} applies: "
              + ", ".join(f"{k}={v}" for k, v in sized.items()) + " (command-line overrides win)", flush=True)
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
    source = apply_class_weights(cfg)
    if source is not None:
        shown = [round(w, 2) for w in cfg.model.class_weights] if cfg.model.class_weights else "none"
        print(f"[h3o] class weights (log_inverse, from {source}): {shown}", flush=True)
    resume_step = int(ck["global_step"]) if ck else None
    if ck is not None:
        drop_untracked_best(ck, ckpt_path.parent)
    del ck
    # A step-0 last.ckpt is the initial state (written before the first step, see LastCheckpoint):
    # the seed rebuilds it, and Lightning's loop restore assumes a checkpoint written after a step
    # (it would number the steps from 1), so such a resume starts afresh.
    from_ckpt = str(ckpt_path) if resume and resume_step else None
    module = build_module(cfg)
    timers = ()
    if cfg.trainer.compile:
        compiled = compile_stages(module.net, cfg.trainer.compile, cfg.trainer.compile_backend)
        timers = (FirstStepsTimer(f"torch.compile ({cfg.trainer.compile_backend}) of {', '.join(compiled) or 'no stage'}"),)
    trainer = build_trainer(cfg, run_dir, extra_callbacks=timers, resume_step=resume_step)
    if trainer.is_global_zero:
        make_dir(run_dir)
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(dcfg))
    # the 2D labels of the module's heads; a 3D-only model draws its batches from the 3D-labelled samples
    dm = H3ODataModule(cfg.data, labels=module.data_label_specs(), only_3d_labelled=module.renderer is None)
    with warnings.catch_warnings():
        # H3OModule.training_step returns None on purpose (a 3D-only batch without 3D labels, or a
        # non-finite loss it warns about itself); Lightning's generic warning about it would mislead
        warnings.filterwarnings("ignore", message="`training_step` returned `None`")
        # weights_only=True: Lightning's own torch.load of the resumed file unpickles no objects either
        try:
            trainer.fit(module, datamodule=dm, ckpt_path=from_ckpt, weights_only=True)
        except SIGTERMException:  # Lightning's stop on SIGTERM (a SystemExit with status 0): see below
            pass
    if trainer.received_sigterm:  # preempted: LastCheckpoint kept the state; no evaluation
        raise _preempted(trainer, ckpt_path, resume_step)
    train_time = module.train_time_s()
    if not evaluate:
        return {}
    best = trainer.checkpoint_callback.best_model_path
    if not best or not Path(best).is_file():
        # a kill between writing a new best-*.ckpt (removing the old one) and last.ckpt leaves a
        # last.ckpt that names the removed file: take the newest best on disk instead
        on_disk = sorted(ckpt_path.parent.glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
        best = str(on_disk[-1] if on_disk else ckpt_path)
    results = evaluate_module_on_split(cfg, best, trainer=trainer)
    results["train_time_s"] = train_time
    results["skipped_steps"] = module.skipped_steps
    results["train_steps"] = module.updates  # optimiser updates made; batches that changed nothing are not steps
    results["train_batches"] = int(trainer.global_step)
    results["supervision"] = dict(module.supervision)
    results["peak_mem_bytes"] = _peak_memory_bytes()
    results["code_version"] = code_version()  # of the code that finished it (a resumed run may have started on older code)
    results["training_code"] = training_code()  # of its part that trains (h3o.train.folder.training_sources)
    if trainer.is_global_zero:
        atomic_write_json(run_dir / "results.json", results)
        if module.skipped_steps:  # the last word of the run, so no sweep or reader misses it
            print(f"[h3o] warning: {module.skipped_steps} of {int(trainer.global_step)} training steps were "
                  "skipped as non-finite (optim.on_nonfinite=skip): these scores come from a model that trained on the rest only; "
                  "lower optim.lr or inspect the warnings above", file=sys.stderr, flush=True)
    return results


def _peak_memory_bytes() -> int:
    if torch.cuda.is_available():
        return int(torch.cuda.max_memory_allocated())
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
