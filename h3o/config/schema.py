"""The config schema: `Config` and `TrainerConfig`, the typed dataclasses a run's YAML files and overrides fill."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import DictConfig, OmegaConf

from h3o.core.hardware import PRECISIONS, resolve_and_report
from h3o.data.datamodule import DataConfig
from h3o.lit.optim import OptimConfig
from h3o.model.net import ModelConfig
from h3o.model.stages import check_stages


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
    without bf16: ``h3o.core.hardware``), or a Lightning precision: '32-true', 'bf16-mixed', '16-mixed', ...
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
    compile: list[str] = field(default_factory=list)
    """Model stages compiled with ``torch.compile`` before training (any of 'backbone', 'lifter', 'occ_head';
    in place, so checkpoints keep their keys; ``h3o.train.compile``). The first two steps' times are
    printed, the first with the compiling. A stage the compiler cannot take runs eager with a warning.
    Off by default: on a 2-core AVX2 CPU inductor made the demo's step no faster (docs/EFFICIENCY.md)."""
    compile_backend: str = "inductor"
    """``torch.compile`` backend of ``compile`` ('inductor'; 'eager' or 'aot_eager' to debug)."""

    def check(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision={self.precision!r} is not one of {list(PRECISIONS)}")
        for key, sets in self.by_precision.items():
            if key not in PRECISIONS or key == "auto":
                raise ValueError(f"by_precision: {key!r} is not a precision ({list(PRECISIONS[1:])})")
            bad = sorted(set(sets) - _TRAINER_FIELDS)
            if bad:
                raise ValueError(f"by_precision.{key}: {bad} are not trainer settings")
        check_stages(self.compile, "compile")
        if self.ckpt_every_n_steps < 0:
            raise ValueError(f"ckpt_every_n_steps must be >= 0, got {self.ckpt_every_n_steps}")
        if self.log_every_n_steps < 1 or self.accumulate_grad_batches < 1 or self.check_val_every_n_epoch < 1:
            raise ValueError("log_every_n_steps, accumulate_grad_batches and check_val_every_n_epoch must be >= 1")


def trainer_device_args(tc: TrainerConfig) -> dict:
    """The Lightning ``Trainer`` arguments that training and evaluation share: devices, strategy, the
    precision (``auto`` resolved for this machine, and reported), the validation limit, the progress bar."""
    precision, _ = resolve_and_report(tc.precision, tc.accelerator)  # 'auto' -> the device's precision
    return dict(
        accelerator=tc.accelerator,
        devices=tc.devices,
        num_nodes=tc.num_nodes,
        strategy=tc.strategy,
        precision=precision,
        limit_val_batches=tc.limit_val_batches,
        enable_progress_bar=tc.progress_bar,
        enable_model_summary=False,
    )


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


def to_object(cfg: DictConfig) -> Config:
    """The validated config as dataclass instances."""
    return OmegaConf.to_object(cfg)  # type: ignore[return-value]
