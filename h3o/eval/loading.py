"""Loading trained models and running them over a split (shared by evaluate, predict, viz and notebooks)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterator

import torch
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from h3o.core.hardware import amp_of_precision, autocast_ctx
from h3o.core.structured import dataclass_from_dict
from h3o.data.contract import collate
from h3o.data.dataset import PreparedDataset
from h3o.data.transforms import Transform
from h3o.lit.checkpoints import CheckpointError, check_compatible, read_checkpoint
from h3o.lit.ema import AVERAGE_PREFIX
from h3o.lit.module import H3OModule
from h3o.lit.optim import OptimConfig
from h3o.model.fold import fold_batchnorm
from h3o.model.net import ModelConfig


def load_module(ckpt: str | Path | dict, map_location: str = "cpu") -> H3OModule:
    """Rebuild an H3OModule from a checkpoint written by ``h3o.fit`` (its own saved config).

    ``ckpt``: a path, or a dict already returned by ``h3o.lit.checkpoints.read_checkpoint`` (so a command
    reads each file once). Raises ``CheckpointError`` (a ValueError) for a missing, unsafe, non-finite or
    foreign checkpoint.
    """
    ck = ckpt if isinstance(ckpt, dict) else read_checkpoint(ckpt, map_location)
    hp = ck["hyper_parameters"]
    what = f"checkpoint {ckpt}" if not isinstance(ckpt, dict) else "checkpoint"
    model = dataclass_from_dict(ModelConfig, hp["model"], f"{what}: model")
    optim = dataclass_from_dict(OptimConfig, hp.get("optim"), f"{what}: optim")
    module = H3OModule(model, optim, free_id=hp["free_id"], class_names=hp["class_names"])
    module.load_state_dict(ck["state_dict"])
    return module.use_weight_average().eval()  # optim.ema_decay: the averaged weights are the model


def with_decision(module: H3OModule, decision) -> H3OModule:
    """``module`` deciding its voxels' classes by ``decision`` (a ``DecisionConfig``: the command's
    ``model.decision``, which may differ from the one it was trained with; weights unchanged)."""
    module.model_cfg.decision = decision
    return module


def load_weights_into(module: H3OModule, ckpt: str | Path) -> list[str]:
    """Load a checkpoint's weights into ``module`` built from another config that differs from the
    checkpoint's only in training-only keys (``h3o.lit.checkpoints.TRAINING_ONLY_KEYS``: loss weights,
    renderer settings, which auxiliary heads are on), e.g. to diagnose a trained model under other
    loss weights. A head enabled in ``module`` but absent from the checkpoint is refused (its weights
    would stay random); a head of the checkpoint that ``module`` lacks is dropped.

    Returns the training-only differences, ``"<key>: <value> in checkpoint, <value> now"``.
    Raises ``CheckpointError`` for a structural difference or missing weights, naming them.
    """
    ck = read_checkpoint(ckpt)
    training_only = check_compatible(ck, ckpt, module.model_cfg)
    missing, _ = module.load_state_dict(ck["state_dict"], strict=False)
    missing = [k for k in missing if not k.startswith(AVERAGE_PREFIX)]  # the live weights are the ones diagnosed
    if missing:
        raise CheckpointError(f"checkpoint {ckpt} has no weights for {len(missing)} parameter(s) of this config, e.g. "
                              f"{', '.join(missing[:4])} (a head or density head enabled now that was off when it was trained?)")
    return training_only


def prepare_for_inference(module: H3OModule) -> H3OModule:
    """``module`` in eval mode with the batch norms of its network folded into the convolutions
    before them (``h3o.model.fold``: one pass fewer per norm, same values up to rounding). In place:
    only for a module that will not train again. The backbone and 3D head keep their channels-last
    layout (``model.backbone.channels_last``, ``model.occ_head.channels_last``)."""
    module.eval()
    fold_batchnorm(module.net)
    return module


@torch.no_grad()
def predict_split(module: H3OModule, dataset: PreparedDataset, batch_size: int = 1, device: str = "cpu", num_workers: int = 0,
                  precision: str = "32-true") -> Iterator[dict]:
    """Yield ``{"token", "pred" (X, Y, Z) uint8 class ids, "gt", "mask_camera"}`` per sample, the
    network run under ``precision`` (a resolved Lightning precision: see ``h3o.core.hardware``)."""
    module = module.to(device).eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate)
    for batch in loader:
        with autocast_ctx(device, amp_of_precision(precision)):
            feats, logits = module.net.features(batch["images"].to(device), batch["intrinsics"].to(device), batch["cam2ego"].to(device))
            pred = module.predict_labels(feats, logits)  # from fp32 logits, as validation scores them
        pred = pred.to(torch.uint8).cpu()
        for i, tok in enumerate(batch["token"]):
            yield {"token": tok, "pred": pred[i], "gt": batch["occ"][i], "mask_camera": batch["mask_camera"][i]}


TRAINING_DATA_KEYS = ("train_split", "limit_train", "occ_label_fraction", "occ_label_seed")
"""The ``data.*`` keys that say which training labels a model learnt from (the split, its cut, the 3D-label budget)."""


def run_config_path(ckpt: str | Path) -> Path | None:
    """The ``config.yaml`` of the run folder that wrote ``ckpt`` (``<run>/checkpoints/<file>.ckpt``, or a
    checkpoint beside it), or None."""
    p = Path(ckpt)
    for folder in (p.parent.parent, p.parent) if p.parent.name == "checkpoints" else (p.parent,):
        if (folder / "config.yaml").is_file():
            return folder / "config.yaml"
    return None


def training_data_of(ckpt: str | Path, data_cfg) -> tuple[object, list[str], Path | None]:
    """``data_cfg`` (a ``DataConfig``) with the training-label settings (``TRAINING_DATA_KEYS``) of the run that
    wrote ``ckpt``, read from that run's ``config.yaml``: what the model was trained on, which the training-split
    counts and the height baseline of an evaluation describe. A checkpoint outside a run folder keeps ``data_cfg``.

    Returns (data config, the keys that differ from ``data_cfg`` as ``"data.<key>=<value>"``, the run config
    read or None). Raises ValueError naming the run config when it does not parse or holds a wrong type.
    """
    path = run_config_path(ckpt)
    if path is None:
        return data_cfg, [], None
    try:
        data = OmegaConf.load(path).get("data") or {}
        given = {k: data[k] for k in TRAINING_DATA_KEYS if k in data}
        trained = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(data_cfg), given))
    except (OmegaConfBaseException, ValueError, AttributeError) as e:
        raise ValueError(f"{path} (the config of the run that wrote checkpoint {ckpt}): {e}") from None
    changes = {k: getattr(trained, k) for k in TRAINING_DATA_KEYS if getattr(trained, k) != getattr(data_cfg, k)}
    return dataclasses.replace(data_cfg, **changes), [f"data.{k}={v}" for k, v in changes.items()], path


def dataset_for(data_cfg, split: str | None = None, limit: int = 0) -> PreparedDataset:
    """The evaluation dataset of a data config (no augmentation)."""
    return PreparedDataset(data_cfg.root, split or data_cfg.val_split, Transform(data_cfg.transform, train=False), limit)
