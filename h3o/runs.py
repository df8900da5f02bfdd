"""Run-folder pieces that make a killed run resumable without losing its history.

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
import os
from pathlib import Path

import lightning as L
from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter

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
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, path)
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
    """

    def __init__(self, dirpath: Path, every_n_train_steps: int = 0):
        self.path = Path(dirpath) / "last.ckpt"
        self.every = int(every_n_train_steps)
        self._pending: bytes | None = None

    def _dump(self, trainer: L.Trainer) -> None:
        import io

        import torch

        ck = trainer._checkpoint_connector.dump_checkpoint(weights_only=False)
        if trainer.is_global_zero:
            buf = io.BytesIO()
            torch.save(ck, buf)
            self._pending = buf.getvalue()

    def _write(self, trainer: L.Trainer) -> None:
        if self._pending is None or not trainer.is_global_zero:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as f:
            f.write(self._pending)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)
        self._pending = None

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.global_step == 0:  # the initial state: what a run diverging at once resumes from
            self._dump(trainer)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs, batch, batch_idx) -> None:
        self._write(trainer)  # this step was accepted: the pending state trained
        if self.every > 0 and trainer.global_step % self.every == 0:
            self._dump(trainer)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        self._dump(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._dump(trainer)  # training ended normally: its final state is the one to keep
        self._write(trainer)
