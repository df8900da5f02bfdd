"""Run-folder pieces that make a killed run resumable without losing its history.

- ``ResumableCSVLogger``: Lightning's CSVLogger deletes ``metrics.csv`` when its folder is not empty
  ("Previous log files in this directory will be deleted"), so a resume lost every row logged before
  the kill. This one keeps the rows up to the checkpoint's step and appends; rows of steps after the
  checkpoint (logged before the kill, run again after the resume) are dropped, so every logged step
  appears once. Rows are flushed as they are logged, so a kill loses none that a checkpoint covers.
- ``LastCheckpoint``: the single callback writing ``last.ckpt`` (every N steps and at every
  validation), so two ``save_last`` callbacks no longer leave a stale ``last-v1.ckpt``.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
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
            # the checkpoint at step G holds the training rows of steps < G; a validation row at G
            # (logged just before an epoch-end checkpoint) is kept too and not written twice
            if step < G or (step == G and not any(k.startswith(TRAIN_PREFIX) for k in keys)):
                kept.append(r)
                if step == G:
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


class LastCheckpoint(ModelCheckpoint):
    """Writes ``last.ckpt`` every ``every_n_train_steps`` steps (if > 0) and after every validation."""

    def __init__(self, dirpath: Path, every_n_train_steps: int = 0):
        super().__init__(dirpath=dirpath, save_last=True, save_top_k=0, every_n_train_steps=every_n_train_steps or None)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        if self._every_n_train_steps > 0 and not trainer.sanity_checking and not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
