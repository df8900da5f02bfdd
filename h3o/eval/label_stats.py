"""Statistics of a training split's labels: the class frequencies behind ``model.class_weighting: log_inverse``
(3D labels, or 2D semantic pixels when no sample keeps 3D labels), the per-layer histograms behind the
height baseline, and how many samples keep 3D labels under a budget."""

from __future__ import annotations

import functools
import itertools

import torch

from h3o.data.classes import IGNORE_INDEX
from h3o.data.datamodule import occ_label_tokens
from h3o.data.dataset import occ_budget_tokens
from h3o.data.prepared import has_occ_labels, load_labels2d, load_occ_labels, read_meta, read_split
from h3o.metrics.baseline import height_baseline_from_histograms, layer_histograms


@functools.lru_cache(maxsize=8)
def _train_histograms(root: str, split: str, limit: int, occ_fraction: float = 1.0, occ_seed: int = 0, limit_train: int = 0) -> torch.Tensor:
    meta = read_meta(root)
    tokens = read_split(root, split)
    if occ_fraction < 1.0:  # a 3D-label budget: only the kept samples' labels may be read
        kept = occ_budget_tokens(tokens[:limit_train] if limit_train else tokens, occ_fraction, occ_seed)
        tokens = [t for t in tokens if t in kept]
    tokens = list(itertools.islice((t for t in tokens if has_occ_labels(root, t)), limit))

    def pairs():
        for t in tokens:
            occ = load_occ_labels(root, t, meta)
            yield occ["semantics"].astype("int64"), occ["mask_camera"].astype(bool)

    return layer_histograms(pairs(), meta.num_classes)


def train_histograms(data_cfg, limit: int = 200) -> torch.Tensor:
    """(Z, K) class counts per z layer inside mask_camera over up to ``limit`` training samples that
    have 3D labels (under a 3D-label budget, only the kept ones).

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


def log_inverse_weights(freq: torch.Tensor, c: float = 1.02) -> list[float]:
    """ENet's class weights ``1 / ln(c + f)`` for frequencies ``f`` (K,)."""
    return (1.0 / torch.log(c + freq)).tolist()


def train_label_counts(data_cfg) -> dict[str, int]:
    """{"samples": training samples, "with_3d_labels": those that train with 3D labels} (the split
    as ``data.limit_train`` cuts it, under the 3D-label budget ``data.occ_label_fraction``)."""
    tokens = read_split(data_cfg.root, data_cfg.train_split)
    if data_cfg.limit_train:
        tokens = tokens[: data_cfg.limit_train]
    kept = occ_label_tokens(data_cfg)
    labelled = sum(1 for t in tokens if (kept is None or t in kept) and has_occ_labels(data_cfg.root, t))
    return {"samples": len(tokens), "with_3d_labels": labelled}


def semantic_frequencies_2d(data_cfg, limit: int = 200) -> torch.Tensor:
    """(K,) float64 frequency of each class among the labelled pixels of the 2D semantic maps
    (``semantics`` in labels2d.npz; 255 = no label) of up to ``limit`` training samples."""
    meta = read_meta(data_cfg.root)
    counts = torch.zeros(meta.num_classes, dtype=torch.float64)
    tokens = read_split(data_cfg.root, data_cfg.train_split)[:limit]
    for t in tokens:
        maps = load_labels2d(data_cfg.root, t, ["semantics"])
        if maps is None:
            continue
        sem = torch.as_tensor(maps["semantics"].astype("int64")).flatten()
        sem = sem[sem != IGNORE_INDEX]
        if sem.numel() and int(sem.max()) >= meta.num_classes:
            raise ValueError(f"sample {t}: 2D semantic label {int(sem.max())} is not a class (dataset has {meta.num_classes})")
        counts += torch.bincount(sem, minlength=meta.num_classes).double()
    if counts.sum() == 0:
        raise ValueError(f"data.root={data_cfg.root}: no training sample has 3D labels nor labelled 2D semantic pixels "
                         "to weight the classes by; set model.class_weighting=none")
    return counts / counts.sum()


def log_inverse_class_weights(data_cfg) -> tuple[list[float], str]:
    """``model.class_weighting: log_inverse``'s weights and what they were counted on: the classes of the
    training samples' 3D labels (inside mask_camera), or, when no training sample keeps 3D labels
    (``data.occ_label_fraction: 0``), of their 2D semantic pixels. No pixel is ever labelled free,
    so free then gets the smallest weight of the other classes: it fills most of any grid, and its
    weight tilts the occupancy logits of ``density_from: occupancy`` (the logit adjustment)."""
    if train_label_counts(data_cfg)["with_3d_labels"]:
        return log_inverse_weights(class_frequencies(data_cfg)), "the training samples' 3D labels"
    free_id = read_meta(data_cfg.root).free_id
    w = log_inverse_weights(semantic_frequencies_2d(data_cfg))
    w[free_id] = min(v for c, v in enumerate(w) if c != free_id)
    return w, "the 2D semantic labels (no training sample keeps 3D labels; free takes the smallest weight)"


def apply_class_weights(cfg) -> str | None:
    """Fill ``cfg.model.class_weights`` from ``model.class_weighting`` when it asks for weights and none are
    given (a checkpoint's config carries them): what ``fit`` trains with, and what every command that
    rebuilds the training objective (diagnostics, evaluation of a config) must use too. Returns what the
    weights were counted on, or None when nothing was filled."""
    if cfg.model.class_weighting != "log_inverse" or cfg.model.class_weights:
        return None
    cfg.model.class_weights, source = log_inverse_class_weights(cfg.data)
    return source
