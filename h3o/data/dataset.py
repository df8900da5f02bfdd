"""The Dataset of a prepared split: samples read from disk (``h3o.data.prepared``), transformed
(``h3o.data.transforms``) and returned in the sample contract (``h3o.data.contract``); and the seeded
choice of the samples that keep their 3D labels under a 3D-label budget."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np
import torch

from h3o.data.accumulate import accumulated_sample_labels
from h3o.data.aux_labels import DEFAULT_LABELS, DEPTH_LABELS, SEMANTIC_LABELS, label_keys
from h3o.data.classes import movable_ids
from h3o.data.contract import to_contract
from h3o.data.prepared import load_raw_sample, read_meta, read_split


def occ_budget_tokens(tokens: list[str], fraction: float, seed: int = 0) -> set[str]:
    """The tokens that keep their 3D labels under a 3D-label budget: ``round(fraction * n)`` of the
    ``n`` tokens, drawn without replacement by a seeded permutation of the sorted tokens (so the
    choice depends only on the set of tokens, the fraction and the seed, not on the split's order)."""
    if not 0.0 <= float(fraction) <= 1.0:
        raise ValueError(f"data.occ_label_fraction must lie in [0, 1], got {fraction!r}")
    ordered = sorted(set(tokens))
    k = int(round(float(fraction) * len(ordered)))
    perm = np.random.default_rng(int(seed)).permutation(len(ordered))
    return {ordered[i] for i in perm[:k]}


def drop_neighbour_pixels(sample: dict, labels, class_ids: torch.Tensor) -> dict:
    """``sample`` with every label of the neighbour-view pixels whose semantics (any semantic map among
    ``labels``: LiDAR-projected or dense) hold one of ``class_ids`` cleared (``LabelSpec.drop``)."""
    sem_keys = [f"nb_{s.key}" for s in labels if s.key in ("semantics", "semantics_dense") and f"nb_{s.key}" in sample]
    if not sem_keys:
        return sample
    moving = torch.zeros(sample[sem_keys[0]].shape, dtype=torch.bool)
    for k in sem_keys:
        moving |= torch.isin(sample[k], class_ids)
    out = dict(sample)
    for s in labels:
        if f"nb_{s.key}" in out:
            out[f"nb_{s.key}"] = s.drop(out[f"nb_{s.key}"], ~moving)
    return out


def movable_rule_labels(labels) -> tuple:
    """The label maps the neighbour views' movable-class rule reads beyond ``labels`` (the heads'): the LiDAR
    semantics when ``labels`` hold no semantic map, so that a run without a semantic head (depth only) drops
    the moving objects' pixels too. Read for the decision only, never handed to the heads."""
    return () if any(s.key in ("semantics", "semantics_dense") for s in labels) else (SEMANTIC_LABELS,)


class PreparedDataset(torch.utils.data.Dataset):
    """Reads a prepared dataset split and returns samples in the sample contract.

    Args:
        root: prepared-dataset folder.
        split: split name (``splits/<split>.txt``).
        transform: optional ``f(raw_sample, index) -> raw_sample`` applied before conversion to tensors
            (resize, crop, flip, colour jitter: see ``h3o.data.transforms``); it must keep images,
            intrinsics, extrinsics and labels consistent.
        limit: keep only the first ``limit`` samples (0 = all).
        occ_tokens: if given, only these tokens keep their 3D labels (a 3D-label budget; the others
            load as samples without 3D labels).
        require_occ: refuse (ValueError naming it) a sample without 3D labels, e.g. in validation.
        labels: the ``LabelSpec`` of each 2D label map to read (the enabled heads'; default the three
            of the paper); empty reads no 2D labels.
        neighbours: also read the labels of this many neighbouring poses per sample (``load_neighbours``;
            the sample contract's ``nb_*`` keys).
        drop_dynamic: in the neighbour views, clear every label of a pixel whose 2D semantics (LiDAR or
            dense) name a movable class (``h3o.data.classes.movable_ids``): the object may have moved. When
            ``labels`` hold no semantic map, the neighbours' LiDAR semantics are read for this decision only
            (``movable_rule_labels``).
        accumulate_poses: None (the stored 3D labels), or the neighbouring poses whose LiDAR labels a labelled sample's
            3D labels are rebuilt from, with its own (``h3o.data.accumulate``; ``data.train_occ: accumulated``),
            once per sample (kept by token).
        cache_mib: keep decoded samples in memory, up to this many MiB (0 = read every sample from disk
            each time). Only where ``transform`` draws no randomness (``Transform.is_random``): an
            augmented sample differs at each read. Each DataLoader worker holds its own cache.
    """

    def __init__(
        self, root: str | Path, split: str, transform: Callable | None = None, limit: int = 0,
        occ_tokens: set[str] | None = None, require_occ: bool = False, labels=DEFAULT_LABELS, cache_mib: float = 0,
        neighbours: int = 0, drop_dynamic: bool = True, accumulate_poses: int | None = None,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset folder {self.root} does not exist")
        self.meta = read_meta(self.root)
        self.split = split
        self.tokens = read_split(self.root, split)
        if limit:
            self.tokens = self.tokens[:limit]
        if not self.tokens:
            raise ValueError(f"{self.root}: split '{split}' is empty")
        self.transform = transform
        self.occ_tokens = None if occ_tokens is None else set(occ_tokens)
        self.require_occ = require_occ
        self.labels = tuple(labels)
        label_keys(self.labels)
        self.neighbours = int(neighbours)
        self.dynamic_ids = torch.tensor(movable_ids(self.meta.class_names) if drop_dynamic else [], dtype=torch.int64)
        self.rule_labels = movable_rule_labels(self.labels) if self.neighbours and len(self.dynamic_ids) else ()
        """Label maps of the neighbour views read for the movable-class rule only (dropped from the sample)."""
        random = transform is not None and getattr(transform, "is_random", lambda: True)()
        self.cache_bytes = 0 if random else int(cache_mib * 2**20)
        self.accumulate_poses = accumulate_poses
        self.accumulated: dict[str, object] = {}
        """Each labelled sample's accumulated 3D labels (token -> (X, Y, Z) uint8), built at its first read."""
        self.cache: dict[int, dict] = {}
        """Decoded samples kept in memory (index -> sample), filled as they are read."""
        self._cached_bytes = 0

    def __len__(self) -> int:
        return len(self.tokens)

    def raw(self, index: int) -> dict:
        token = self.tokens[index]
        drop = self.occ_tokens is not None and token not in self.occ_tokens
        raw = load_raw_sample(self.root, token, self.meta, drop_occ=drop, labels=self.labels, neighbours=self.neighbours,
                              neighbour_labels=self.labels + self.rule_labels)
        if self.require_occ and not raw["has_occ"]:
            raise ValueError(
                f"sample {token} of split '{self.split}' has no 3D labels (sample.json \"occ\" is null); "
                f"the {self.split} split must be fully labelled"
            )
        if self.accumulate_poses is not None and raw["has_occ"]:
            raw["occ"] = self._accumulated_occ(token)
        return raw

    def _accumulated_occ(self, token: str):
        """The sample's 3D labels rebuilt from its and its neighbours' LiDAR labels (``accumulated_sample_labels``)."""
        if token not in self.accumulated:
            m = self.meta
            src = load_raw_sample(self.root, token, m, labels=(DEPTH_LABELS, SEMANTIC_LABELS), neighbours=self.accumulate_poses)
            self.accumulated[token] = accumulated_sample_labels(src, m.range_min, m.range_max, m.voxel_size, m.num_classes,
                                                                m.free_id, self.dynamic_ids.tolist())
        return self.accumulated[token]

    def __getitem__(self, index: int) -> dict:
        if index in self.cache:
            return dict(self.cache[index])  # its tensors are shared: collate copies them into the batch
        raw = self.raw(index)
        if self.transform is not None:
            raw = self.transform(raw, index)
        sample = to_contract(raw, self.labels + self.rule_labels)
        if self.neighbours and len(self.dynamic_ids):
            sample = drop_neighbour_pixels(sample, self.labels + self.rule_labels, self.dynamic_ids)
            for spec in self.rule_labels:
                sample.pop(f"nb_{spec.key}", None)
        if self.cache_bytes:
            size = sum(v.nbytes for v in sample.values() if isinstance(v, torch.Tensor))
            if self._cached_bytes + size <= self.cache_bytes:
                self.cache[index] = sample
                self._cached_bytes += size
                return dict(sample)
        return sample
