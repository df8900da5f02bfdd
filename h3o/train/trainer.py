"""The training Trainer of a run folder (checkpoints, CSV and TensorBoard logs), and the pieces that make a
killed run resumable.

- ``ResumableCSVLogger``: Lightning's CSVLogger deletes ``metrics.csv`` when its folder is not empty
  ("Previous log files in this directory will be deleted"), so a resume lost every row logged before
  the kill. This one keeps the rows up to the checkpoint's step and appends; rows of steps after the
  checkpoint (logged before the kill, run again after the resume) are dropped, so every logged step
  appears once. Rows are flushed as they are logged, so a kill loses none that a checkpoint covers.
- ``LastCheckpoint``: the single callback writing ``last.ckpt`` (so two ``save_last`` callbacks no
  longer leave a stale ``last-v1.ckpt``), and only with states that trained (see its docstring).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter

from h3o.config.schema import Config, trainer_device_args
from h3o.core.io import atomic_write_bytes, atomic_write_text

TRAIN_PREFIX = "train/"


class _ResumingWriter(ExperimentWriter):
    def __init__(self, log_dir: str, resume_step: int | None) -> None:
        self._resume_step = resume_step
        self._kept_at_resume: set[tuple[int, frozenset]] = set()
        super().__init__(log_dir)

    def _check_log_dir_exists(self) -> None:
        path = Path(self.metrics_file_path)
        if self._resume_step is None or not path.is_file():
            return super()._check_log_dir_exists()  # a fresh run: Lightning's behaviour
        G = self._resume_step
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            fields = list(reader.fieldnames or [])
            rows = list(reader)
        kept = []
        for r in rows:
            try:
                step = int(r.get("step") or -1)
            except ValueError:
                continue  # a row cut by the kill
            keys = frozenset(k for k, v in r.items() if v not in ("", None) and k not in ("step", "epoch"))
            # The checkpoint at step G follows the training rows of steps < G. Validation rows are
            # logged at step G - 1 of the epoch's last batch: one there may come from a validation
            # that Lightning runs again after the resume (a checkpoint written just before it), so
            # it is kept and the repeat is not written.
            train = any(k.startswith(TRAIN_PREFIX) for k in keys)
            if step < G or (step == G and not train):
                kept.append(r)
                if not train and step >= G - 1:
                    self._kept_at_resume.add((step, keys))
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=fields)
        w.writeheader()
        w.writerows(kept)
        atomic_write_text(path, buf.getvalue())
        self.metrics_keys = sorted(fields)

    def log_metrics(self, metrics_dict: dict, step: int | None = None) -> None:
        keys = frozenset(k for k in metrics_dict if k not in ("step", "epoch"))
        if step is not None and (step, keys) in self._kept_at_resume:
            return
        super().log_metrics(metrics_dict, step)


class ResumableCSVLogger(CSVLogger):
    """A CSVLogger that, given ``resume_step`` (the checkpoint's global step), appends to the existing
    ``metrics.csv`` instead of deleting it (see the module docstring)."""

    def __init__(self, save_dir, name: str = "", version: str = "csv", resume_step: int | None = None):
        super().__init__(save_dir, name=name, version=version, flush_logs_every_n_steps=1)
        self._resume_step = resume_step

    @property
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            self._fs.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _ResumingWriter(self.log_dir, self._resume_step)
        return self._experiment


class LastCheckpoint(L.Callback):
    """The only writer of ``last.ckpt``: every ``every_n_train_steps`` steps (if > 0), after every
    validation and at the start, each written only once the next training step has proved it.

    A state is trainable when its forward pass is finite, which is known only at the next step: an
    optimizer step with a far too large learning rate leaves finite but useless weights whose next
    forward overflows. So the checkpoint is serialised when due and written when the next step is
    accepted (or training ends); a step rejected as non-finite (``optim.on_nonfinite=raise``) leaves
    on disk the last state that trained, which ``--resume`` with a saner setting continues. The
    pending copy costs one checkpoint of host memory; a kill loses at most the last step.

    SIGTERM (preemption; Lightning sets ``trainer.received_sigterm`` and stops after the current
    step): the state after that step is written at once, at the usual save point (the step's end,
    where Lightning's loops resume from), without waiting for a next step to prove it: the steps
    since the last checkpoint are worth more than the proof (a non-finite state is still refused,
    and the last written one kept). A SIGTERM during a validation writes the pending state, if any;
    one that lands after this hook at a step's end and before Lightning's check writes that step's state.
    ``written_step`` is the global step of the state last written (None before any).
    """

    def __init__(self, dirpath: Path, every_n_train_steps: int = 0):
        self.path = Path(dirpath) / "last.ckpt"
        self.every = int(every_n_train_steps)
        self._pending: bytes | None = None
        self._pending_step: int | None = None
        self.written_step: int | None = None

    def _dump(self, trainer: L.Trainer) -> None:
        ck = trainer._checkpoint_connector.dump_checkpoint(weights_only=False)
        if trainer.is_global_zero:
            buf = io.BytesIO()
            torch.save(ck, buf)
            self._pending = buf.getvalue()
            self._pending_step = int(ck["global_step"])

    def _write(self, trainer: L.Trainer) -> None:
        if self._pending is None or not trainer.is_global_zero:
            return
        atomic_write_bytes(self.path, self._pending)
        self._pending = None
        self.written_step = self._pending_step

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.global_step == 0:  # the initial state: what a run diverging at once resumes from
            self._dump(trainer)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx) -> None:
        self._write(trainer)  # this step was accepted: the pending state trained
        if trainer.received_sigterm:  # Lightning stops after this step: keep it now
            try:
                self._dump(trainer)
            except FloatingPointError:  # H3OModule.on_save_checkpoint refused a non-finite state
                return
            self._write(trainer)
        elif self.every > 0 and trainer.global_step % self.every == 0:
            self._dump(trainer)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        self._dump(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._dump(trainer)  # training ended normally: its final state is the one to keep
        self._write(trainer)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if not trainer.received_sigterm:
            return
        # Stopped by SIGTERM outside a step's end: in a validation, or just after this hook's
        # on_train_batch_end and before Lightning's own check at the batch's end. A state dumped at
        # a save point and not yet written is written; where the steps since the last written one
        # were never dumped (the signal came in that window), the state after them is dumped now.
        # Lightning raises its SIGTERMException only between steps, so that state is a step's.
        if self._pending is None and (self.written_step or 0) < trainer.global_step:
            try:
                self._dump(trainer)
            except FloatingPointError:  # a non-finite state: the last written one is kept
                return
        self._write(trainer)


def build_trainer(cfg: Config, run_dir: Path, extra_callbacks=(), resume_step: int | None = None) -> L.Trainer:
    """The training Trainer of the run folder ``run_dir`` (checkpoints, CSV and TensorBoard logs); devices,
    strategy, precision and validation limit as ``cfg.trainer`` says (``trainer_device_args``).

    ``resume_step``: the global step of the checkpoint being resumed (the CSV history is kept up to it).
    """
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
        check_val_every_n_epoch=tc.check_val_every_n_epoch,
        log_every_n_steps=tc.log_every_n_steps,
        limit_train_batches=tc.limit_train_batches,
        accumulate_grad_batches=tc.accumulate_grad_batches,
        gradient_clip_val=cfg.optim.grad_clip or None,
        deterministic=tc.deterministic,
        callbacks=callbacks,
        logger=loggers,
        use_distributed_sampler=False,  # the training sampler shards itself (EpochSampler), validation's is set by the datamodule
        **trainer_device_args(tc),
    )
