"""Typed configuration: structured dataclasses merged from YAML files and key=value overrides."""

from __future__ import annotations

import argparse
import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from h3o.datamodule import DataConfig
from h3o.hardware import PRECISIONS, choose_precision, describe_machine
from h3o.model.net import ModelConfig
from h3o.optim import OptimConfig
from h3o.structured import ConfigError, check_values, describe_config_error


@dataclass
class TrainerConfig:
    """Lightning Trainer settings."""

    max_epochs: int = 24
    """Training epochs (paper: 24)."""
    max_steps: int = -1
    """Stop after this many optimiser steps (-1 = by epochs)."""
    accelerator: str = "auto"
    """'cpu', 'gpu' or 'auto'."""
    devices: Any = "auto"
    """Devices per node (an int, a list, or 'auto'); >1 uses DDP."""
    num_nodes: int = 1
    """Nodes for multi-node DDP."""
    strategy: str = "auto"
    """Lightning strategy ('auto', 'ddp', ...)."""
    precision: str = "auto"
    """'auto' (bf16-mixed where the device computes bf16 natively, else 32-true, or 16-mixed on a CUDA GPU
    without bf16: ``h3o.hardware``), or a Lightning precision: '32-true', 'bf16-mixed', '16-mixed', ...
    An explicit bf16 on a CPU without native bf16 warns: it is emulated there, tens of times slower."""
    by_precision: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Trainer settings for one precision that ``auto`` resolves to, e.g. ``{"32-true": {max_epochs: 5}}``:
    a recipe sized for the machine (a CPU without native bf16 runs fp32 steps several times slower).
    Applied over the config files when ``precision`` is ``auto``; command-line overrides still win."""
    check_val_every_n_epoch: int = 1
    """Validate every N epochs."""
    log_every_n_steps: int = 10
    """Logging interval in steps."""
    ckpt_every_n_steps: int = 0
    """Also refresh last.ckpt every N steps (0 = at epoch ends only)."""
    limit_train_batches: float = 1.0
    """Fraction (or number, if > 1) of training batches per epoch."""
    limit_val_batches: float = 1.0
    """Fraction (or number, if > 1) of validation batches."""
    accumulate_grad_batches: int = 1
    """Gradient accumulation."""
    deterministic: bool = False
    """torch deterministic algorithms (slower)."""
    progress_bar: bool = True
    """Show the TQDM progress bar."""

    def check(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision={self.precision!r} is not one of {list(PRECISIONS)}")
        for key, sets in self.by_precision.items():
            if key not in PRECISIONS or key == "auto":
                raise ValueError(f"by_precision: {key!r} is not a precision ({list(PRECISIONS[1:])})")
            bad = sorted(set(sets) - _TRAINER_FIELDS)
            if bad:
                raise ValueError(f"by_precision.{key}: {bad} are not trainer settings")
        if self.ckpt_every_n_steps < 0:
            raise ValueError(f"ckpt_every_n_steps must be >= 0, got {self.ckpt_every_n_steps}")
        if self.log_every_n_steps < 1 or self.accumulate_grad_batches < 1 or self.check_val_every_n_epoch < 1:
            raise ValueError("log_every_n_steps, accumulate_grad_batches and check_val_every_n_epoch must be >= 1")


_TRAINER_FIELDS = {f for f in TrainerConfig.__dataclass_fields__ if f not in ("precision", "by_precision")}


@dataclass
class Config:
    """Everything a run needs."""

    name: str = "h3o"
    """Run name; the run folder is ``out_dir/name``."""
    out_dir: str = "runs"
    """Parent folder of run folders."""
    seed: int = 0
    """Global seed (torch, numpy, python, dataloader workers)."""
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    def check(self) -> None:
        lo, hi = float(self.model.grid.range_min[1]), float(self.model.grid.range_max[1])
        if self.data.transform.flip_prob > 0 and abs(lo + hi) > 1e-6:
            raise ValueError(f"data.transform.flip_prob > 0 needs a grid y range symmetric about 0 (model.grid: [{lo}, {hi}])")


def load_config(conf_files: list[str] | None = None, overrides: list[str] | None = None) -> DictConfig:
    """Merge the schema, YAML files (in order) and ``key=value`` overrides; validate types and keys.

    Raises:
        ConfigError naming the offending file, key or value.
    """
    cfg = OmegaConf.structured(Config)
    for f in conf_files or []:
        p = Path(f)
        if not p.is_file():
            raise ConfigError(f"config file {f} does not exist")
        try:
            loaded = OmegaConf.load(p)
        except Exception as e:  # yaml errors
            raise ConfigError(f"config file {f}: cannot parse ({e})") from e
        try:
            cfg = OmegaConf.merge(cfg, loaded)
        except OmegaConfBaseException as e:
            raise ConfigError(f"config file {f}: {describe_config_error(e)}") from e
    bad = [o for o in overrides or [] if "=" not in o]
    if bad:
        raise ConfigError(f"override(s) {bad} are not of the form key=value")
    try:
        dotlist = OmegaConf.from_dotlist(list(overrides or []))
        full = OmegaConf.merge(cfg, dotlist)
        sized = _by_precision(full)
        if sized is not None:  # the files, then the machine's trainer settings, then the overrides
            full = OmegaConf.merge(cfg, {"trainer": sized}, dotlist)
        cfg = full
    except OmegaConfBaseException as e:
        raise ConfigError(f"override: {describe_config_error(e)}") from e
    try:
        obj = OmegaConf.to_object(cfg)  # resolves interpolations and runs every type check
    except OmegaConfBaseException as e:
        raise ConfigError(describe_config_error(e)) from e
    check_values(obj)
    return cfg


def _by_precision(cfg: DictConfig) -> dict | None:
    """The ``trainer.by_precision`` entry of the precision ``auto`` picks on this machine, if any."""
    tc = cfg.trainer
    if tc.precision != "auto" or not tc.by_precision:
        return None
    chosen = choose_precision(describe_machine(tc.accelerator))
    entry = tc.by_precision.get(chosen)
    return None if entry is None else OmegaConf.to_container(entry)


@contextlib.contextmanager
def user_errors(parser: argparse.ArgumentParser, debug: bool = False):
    """Report a user-facing error (bad data, checkpoint, config) as one ``error:`` line and exit.

    Exit code 2 for something missing (FileNotFoundError), 1 for bad content. ``debug`` re-raises, so
    the traceback shows. Errors raised in DataLoader workers arrive with the worker's traceback in
    their message: only its last line (the original message) is shown.
    """
    try:
        yield
    except (FileNotFoundError, ValueError, FloatingPointError, OSError) as e:
        if debug:
            raise
        parser.exit(2 if isinstance(e, FileNotFoundError) else 1, f"error: {one_line(e)}\n")


def one_line(e: BaseException) -> str:
    msg = str(e).strip()
    if "Original Traceback" in msg:  # re-raised from a DataLoader worker: "...\nValueError: <message>"
        last = msg.splitlines()[-1]
        msg = last.split(": ", 1)[1] if ": " in last else last
    lines = msg.splitlines()
    return lines[0] if lines else type(e).__name__


def to_object(cfg: DictConfig) -> Config:
    """The validated config as dataclass instances."""
    return OmegaConf.to_object(cfg)  # type: ignore[return-value]


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--conf", action="append", default=[], metavar="FILE", help="YAML config (repeatable; later files win)")


def parse_config_args(parser: argparse.ArgumentParser, argv=None):
    """Parse ``--conf`` files plus free ``key=value`` overrides; returns (args, DictConfig)."""
    args, rest = parser.parse_known_args(argv)
    unknown_flags = [r for r in rest if r.startswith("-")]
    if unknown_flags:
        parser.error(f"unrecognised arguments: {' '.join(unknown_flags)}")
    try:
        cfg = load_config(args.conf, rest)
    except ConfigError as e:
        parser.exit(2, f"error: {e}\n")
    return args, cfg
