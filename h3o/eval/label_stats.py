"""Statistics of a training split's labels: the class frequencies behind ``model.class_weighting: log_inverse``
(the 3D labels that train), the per-layer histograms behind the
height baseline, and how many samples keep 3D labels under a budget."""

from __future__ import annotations

import functools
import itertools

import torch

from h3o.data.datamodule import occ_label_tokens
from h3o.data.dataset import occ_budget_tokens
from h3o.data.prepared import has_occ_labels, load_occ_labels, read_meta, read_split
from h3o.metrics.baseline import height_baseline_from_histograms, layer_histograms


@functools.lru_cache(maxsize=8)
def _train_histograms(root: str, split: str, limit: int, occ_fraction: float = 1.0, occ_seed: int = 0, limit_train: int = 0) -> torch.Tensor:
    meta = read_meta(root)
    tokens = read_split(root, split)
    if limit_train:  # the samples that train (data.limit_train), as the datamodule cuts the split
        tokens = tokens[:limit_train]
    if occ_fraction < 1.0:  # a 3D-label budget: only the kept samples' labels may be read
        kept = occ_budget_tokens(tokens, occ_fraction, occ_seed)
        tokens = [t for t in tokens if t in kept]
    tokens = list(itertools.islice((t for t in tokens if has_occ_labels(root, t)), limit))

    def pairs():
        for t in tokens:
            occ = load_occ_labels(root, t, meta)
            yield occ["semantics"].astype("int64"), occ["mask_camera"].astype(bool)

    return layer_histograms(pairs(), meta.num_classes)


def train_histograms(data_cfg, limit: int = 200) -> torch.Tensor:
    """(Z, K) class counts per z layer inside mask_camera over up to ``limit`` training samples that
    have 3D labels, among the first ``data.limit_train`` of the split (under a 3D-label budget, only the kept ones).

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


def log_inverse_weights(freq: torch.Tensor, c: float = 1.02, power: float = 1.0) -> list[float]:
    """ENet's class weights ``1 / ln(c + f)`` for frequencies ``f`` (K,), each raised to ``power``
    (``model.class_weight_power``)."""
    return (1.0 / torch.log(c + freq)).pow(power).tolist()


def train_label_counts(data_cfg) -> dict[str, int]:
    """{"samples": training samples, "with_3d_labels": those that train with 3D labels} (the split
    as ``data.limit_train`` cuts it, under the 3D-label budget ``data.occ_label_fraction``)."""
    tokens = read_split(data_cfg.root, data_cfg.train_split)
    if data_cfg.limit_train:
        tokens = tokens[: data_cfg.limit_train]
    kept = occ_label_tokens(data_cfg)
    labelled = sum(1 for t in tokens if (kept is None or t in kept) and has_occ_labels(data_cfg.root, t))
    return {"samples": len(tokens), "with_3d_labels": labelled}


def log_inverse_class_weights(data_cfg, power: float = 1.0) -> tuple[list[float] | None, str]:
    """``model.class_weighting: log_inverse``'s weights, counted on the classes of the 3D labels that train
    (inside mask_camera, the training samples as ``data.limit_train`` and ``data.occ_label_fraction``
    leave them), and what they were counted on; None when no training sample keeps 3D labels: no 3D
    loss trains then, and weights counted on anything else would only tilt the rendered density
    (``density_from: occupancy``'s logit adjustment) and the 2D losses by an arbitrary prior."""
    if not train_label_counts(data_cfg)["with_3d_labels"]:
        return None, "nothing: no training sample keeps 3D labels, so the model trains unweighted"
    return log_inverse_weights(class_frequencies(data_cfg), power=power), "the training samples' 3D labels"


def apply_class_weights(cfg) -> str | None:
    """Fill ``cfg.model.class_weights`` from ``model.class_weighting`` when it asks for weights and none are
    given (a checkpoint's config carries them): what ``fit`` trains with, and what every command that
    rebuilds the training objective (diagnostics, evaluation of a config) must use too. Returns what the
    weights were counted on, or None when nothing was filled."""
    if cfg.model.class_weighting != "log_inverse" or cfg.model.class_weights:
        return None
    weights, source = log_inverse_class_weights(cfg.data, power=float(cfg.model.class_weight_power))
    cfg.model.class_weights = weights
    return source
