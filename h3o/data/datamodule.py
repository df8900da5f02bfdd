"""LightningDataModule over prepared datasets (generating the synthetic benchmark when asked to)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import lightning as L
import torch
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler

from h3o.core.io import atomic_write_text
from h3o.data.aux_labels import DEFAULT_LABELS
from h3o.data.contract import collate
from h3o.data.dataset import PreparedDataset, occ_budget_tokens
from h3o.data.prepared import has_occ_labels, read_meta, read_split
from h3o.data.synthetic import SyntheticConfig, ensure_dataset
from h3o.data.transforms import Transform, TransformConfig


@dataclass
class DataConfig:
    """Where the data comes from and how it is batched."""

    root: str = "data/synthetic_cpu"
    """Prepared-dataset folder (see docs/FORMAT.md)."""
    train_split: str = "train"
    """Split used for training."""
    val_split: str = "val"
    """Split used for validation and evaluation."""
    synthetic: Optional[SyntheticConfig] = None
    """If set, the synthetic benchmark with these settings is generated at ``root`` when missing."""
    transform: TransformConfig = field(default_factory=TransformConfig)
    """Image pipeline (resize, augmentation)."""
    batch_size: int = 1
    """Samples per training batch (per device)."""
    val_batch_size: int = 1
    """Samples per validation batch (per device)."""
    num_workers: int = 0
    """DataLoader worker processes."""
    cache_mib: int = 0
    """Keep decoded training and validation samples in memory, up to this many MiB per split (0 = read
    every sample from disk at each use). Skipped for training under a random augmentation. A split
    that fits is decoded once: with ``num_workers: 0`` the loading then leaves the training cores
    after the first epoch (each worker would hold its own cache)."""
    limit_train: int = 0
    """Use only the first N training samples (0 = all)."""
    limit_val: int = 0
    """Use only the first N validation samples (0 = all)."""
    occ_label_fraction: float = 1.0
    """3D-label budget: the share of training samples that keep their 3D labels (a seeded choice,
    ``h3o.data.dataset.occ_budget_tokens``); the others train on their 2D labels only. Validation is
    unaffected. 1.0 = all."""
    occ_label_seed: int = 0
    """Seed of the choice of ``occ_label_fraction``'s kept training samples."""
    occ_labelled_share: float = 0.0
    """Under a 3D-label budget, a model with rendered heads: the share of each epoch's samples drawn from
    the 3D-labelled ones, spread evenly over the epoch (0.5 at batch 2: one of each in every batch),
    the rest from the others; the epoch keeps its length. 0 = every sample once an epoch, as they come
    (a batch then holds a 3D label about as often as the fraction says). A 3D-only model draws from the
    3D-labelled samples only, whatever this says."""
    neighbour_views: int = 0
    """Training only: also read the 2D labels of this many neighbouring poses per sample (the nearest in
    time; docs/FORMAT.md, ``neighbours.npz``), which the renderer casts through the current volume
    (``model.renderer.neighbour_weight``). 0 = the current cameras only."""
    neighbour_drop_dynamic: bool = True
    """In the neighbour views, clear the labels of pixels whose 2D semantics name a movable class (car,
    pedestrian, ...): such an object may have moved between the frames. The LiDAR semantics decide even
    when no semantic head is on (they are then read for this rule only)."""

    train_occ: str = "exact"
    """The training samples' 3D labels: 'exact' (as stored) or 'accumulated' (built as Occ3D builds its ground
    truth, ``h3o.data.accumulate``: the LiDAR 2D labels of the sample's cameras and of ``accumulate_poses``
    neighbouring poses back-projected and voxelized; a voxel crossed by a ray before its return is free, one
    holding points takes their majority class, every other is unlabelled: occluded and unscanned space teaches
    nothing). Validation is scored on the exact labels either way. Needs the dataset's neighbour views."""
    accumulate_poses: int = 6
    """Neighbouring poses whose LiDAR labels ``train_occ: accumulated`` adds to the sample's own (0 = its own only);
    their movable-class pixels are dropped under ``neighbour_drop_dynamic``, else they smear."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        if self.train_occ not in ("exact", "accumulated"):
            raise ValueError(f"train_occ must be 'exact' or 'accumulated', got {self.train_occ!r}")
        if self.accumulate_poses < 0:
            raise ValueError(f"accumulate_poses must be >= 0, got {self.accumulate_poses}")
        if self.cache_mib < 0 or self.num_workers < 0 or self.neighbour_views < 0:
            raise ValueError(f"cache_mib, num_workers and neighbour_views must be >= 0, got {self.cache_mib}, {self.num_workers}, "
                             f"{self.neighbour_views}")
        if not 0.0 <= self.occ_labelled_share <= 1.0:
            raise ValueError(f"occ_labelled_share must be in [0, 1], got {self.occ_labelled_share}")
        if self.neighbour_views and self.transform.flip_prob > 0:
            raise ValueError("neighbour_views: the horizontal flip (transform.flip_prob > 0) does not mirror neighbour views; "
                             "set one of them to 0")


def occ_label_tokens(cfg: DataConfig) -> set[str] | None:
    """The training tokens that keep their 3D labels under ``cfg.occ_label_fraction`` (None = all)."""
    if float(cfg.occ_label_fraction) >= 1.0:
        return None
    tokens = read_split(cfg.root, cfg.train_split)
    if cfg.limit_train:
        tokens = tokens[: cfg.limit_train]
    return occ_budget_tokens(tokens, cfg.occ_label_fraction, cfg.occ_label_seed)


def prepare_data_root(cfg: DataConfig) -> Path:
    """Make sure the dataset exists (generating the synthetic one if configured) and return its root."""
    root = Path(cfg.root)
    if cfg.synthetic is not None:
        ensure_dataset(cfg.synthetic, root)
    elif not (root / "meta.json").is_file():
        raise FileNotFoundError(
            f"data.root={cfg.root}: no prepared dataset there (missing meta.json). Prepare it with a "
            f"converter (docs/DATASETS.md) or set data.synthetic to generate the synthetic benchmark."
        )
    return root


class EpochSampler(torch.utils.data.Sampler):
    """Yields ``(epoch, index)`` pairs, shuffled per epoch from ``(seed, epoch)`` when ``shuffle``.

    The epoch travels with each index, so the dataset's seeded augmentations vary per epoch in every
    DataLoader worker, persistent or not (workers hold copies of the dataset: a ``set_epoch`` on the
    main process's copy would not reach them). Lightning calls ``set_epoch`` before every epoch.

    Under DDP each process takes every ``world``-th index of the shared order (padded by repetition to
    a multiple of ``world``, as DistributedSampler), so the Trainer must not wrap it
    (``use_distributed_sampler=False``: Lightning's wrapper would not forward ``set_epoch``)."""

    def __init__(self, n: int, shuffle: bool, seed: int, pool: list[int] | None = None, share: float = 1.0):
        """``pool``: draw the epoch's ``n`` indices from these only (a shuffled pass over the pool, then
        another, until ``n``), e.g. the 3D-labelled samples of a 3D-only model under a 3D-label
        budget: its epoch then has as many batches, so as many optimiser updates, as a model that
        learns from every sample. ``share`` < 1: only that share of the positions (spread evenly:
        position i when ``floor((i + 1) share) > floor(i share)``) comes from the pool, the others
        from the indices outside it, drawn the same way."""
        if pool is not None and not pool:
            raise ValueError("EpochSampler: the pool to draw from is empty")
        if not 0.0 < share <= 1.0:
            raise ValueError(f"EpochSampler: share must be in (0, 1], got {share}")
        self.n, self.shuffle, self.seed, self.epoch = n, shuffle, seed, 0
        self.pool = None if pool is None else list(pool)
        self.share = share
        self.rest = None
        if self.pool is not None and share < 1.0:
            inside = set(self.pool)
            self.rest = [i for i in range(n) if i not in inside]
            if not self.rest:
                raise ValueError("EpochSampler: every index is in the pool, so no position can come from outside it")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    @staticmethod
    def _world() -> tuple[int, int]:
        d = torch.distributed
        if d.is_available() and d.is_initialized():
            return d.get_rank(), d.get_world_size()
        return 0, 1

    def __len__(self) -> int:
        return -(-self.n // self._world()[1])

    def __iter__(self):
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        if self.pool is not None and self.rest is not None:
            from_pool = [math.floor((i + 1) * self.share) > math.floor(i * self.share) for i in range(self.n)]
            drawn = iter(self._passes(self.pool, sum(from_pool), g))
            other = iter(self._passes(self.rest, self.n - sum(from_pool), g))
            order = [next(drawn) if p else next(other) for p in from_pool]
        elif self.pool is not None:
            order = self._passes(self.pool, self.n, g)
        elif self.shuffle:
            order = torch.randperm(self.n, generator=g).tolist()
        else:
            order = list(range(self.n))
        rank, world = self._world()
        order += order[: len(self) * world - self.n]
        epoch = self.epoch
        return iter([(epoch, i) for i in order[rank::world]])

    def _passes(self, pool: list[int], k: int, g: torch.Generator) -> list[int]:
        """``k`` indices of ``pool``: shuffled passes over it (in order without ``shuffle``), one after another."""
        order: list[int] = []
        while len(order) < k:
            perm = torch.randperm(len(pool), generator=g).tolist() if self.shuffle else range(len(pool))
            order += [pool[i] for i in perm]
        return order[:k]


class EpochDataset(torch.utils.data.Dataset):
    """A training set read with ``(epoch, index)`` keys (from ``EpochSampler``): sets the transform's
    epoch before reading the sample."""

    def __init__(self, ds: PreparedDataset):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, key):
        epoch, index = key
        if self.ds.transform is not None and hasattr(self.ds.transform, "set_epoch"):
            self.ds.transform.set_epoch(epoch)
        return self.ds[index]


class H3ODataModule(L.LightningDataModule):
    """The training and validation sets of ``cfg``. ``labels``: the ``LabelSpec`` of each auxiliary head
    of the model (``H3OModule.label_specs()``, or ``h3o.model.heads.label_specs(model.aux)`` from a
    config), the 2D label maps the reader loads and the transforms flip; the default reads the paper's
    three."""

    def __init__(self, cfg: DataConfig, labels=DEFAULT_LABELS, only_3d_labelled: bool = False):
        """``only_3d_labelled``: the training batches come from the samples that keep 3D labels (a model
        that learns from 3D labels only, under ``data.occ_label_fraction`` < 1), an epoch as long as
        the whole split's: every batch then trains, and such a model makes as many optimiser updates
        as one trained on every sample for the same epochs."""
        super().__init__()
        self.cfg = cfg
        self.labels = tuple(labels)
        self.only_3d_labelled = only_3d_labelled
        self.meta = None
        self.train_pool: list[int] | None = None

    def prepare_data(self) -> None:
        prepare_data_root(self.cfg)

    def setup(self, stage: str | None = None) -> None:
        self.meta = read_meta(self.cfg.root)
        c = self.cfg
        if stage in (None, "fit"):
            grid_range = (self.meta.range_min, self.meta.range_max)  # a flip needs a grid symmetric in y
            kept = occ_label_tokens(c)
            train_tf = Transform(c.transform, train=True, grid_range=grid_range, labels=self.labels)
            self.train_set = PreparedDataset(c.root, c.train_split, train_tf, c.limit_train, occ_tokens=kept, labels=self.labels,
                                             cache_mib=c.cache_mib, neighbours=c.neighbour_views,
                                             drop_dynamic=c.neighbour_drop_dynamic,
                                             accumulate_poses=c.accumulate_poses if c.train_occ == "accumulated" else None)
            if kept is not None:
                self._record_budget(kept)
            self.train_pool, self.pool_share = None, 1.0
            wants_pool = self.only_3d_labelled or c.occ_labelled_share > 0
            labelled = ([i for i, t in enumerate(self.train_set.tokens) if t in kept and has_occ_labels(c.root, t)]
                        if kept is not None and wants_pool else None)
            if self.only_3d_labelled and labelled is not None:
                if not labelled:
                    raise ValueError(f"data.occ_label_fraction={c.occ_label_fraction}: no training sample keeps 3D labels, "
                                     "and the model learns from 3D labels only")
                self.train_pool = labelled
                print(f"[h3o] 3D labels only: each epoch draws its {len(self.train_set)} training samples from the "
                      f"{len(self.train_pool)} with 3D labels (as many updates as a model learning from every sample)", flush=True)
            elif labelled and len(labelled) < len(self.train_set):
                self.train_pool, self.pool_share = labelled, float(c.occ_labelled_share)
                print(f"[h3o] data.occ_labelled_share={c.occ_labelled_share:g}: that share of each epoch's {len(self.train_set)} "
                      f"training samples comes from the {len(labelled)} with 3D labels, the rest from the others", flush=True)
        self.val_set = PreparedDataset(c.root, c.val_split, Transform(c.transform, train=False, labels=self.labels), c.limit_val,
                                       require_occ=True, labels=self.labels, cache_mib=c.cache_mib)

    def _record_budget(self, kept: set[str]) -> None:
        """Say which training samples keep their 3D labels, and write them to the run folder."""
        n = len(self.train_set.tokens)
        print(f"[h3o] 3D-label budget {self.cfg.occ_label_fraction:g}: {len(kept)} of {n} training samples keep their 3D labels (seed {self.cfg.occ_label_seed})", flush=True)
        trainer = getattr(self, "trainer", None)
        if trainer is not None and trainer.is_global_zero and trainer.default_root_dir:
            path = Path(trainer.default_root_dir) / "occ_label_tokens.txt"
            atomic_write_text(path, "".join(t + "\n" for t in sorted(kept)))

    def _loader(self, ds, batch_size: int, shuffle: bool, sampler=None):
        return torch.utils.data.DataLoader(
            ds,
            batch_size=batch_size,
            shuffle=shuffle,
            sampler=sampler,
            num_workers=self.cfg.num_workers,
            collate_fn=collate,
            persistent_workers=self.cfg.num_workers > 0,
            drop_last=False,
        )

    def train_dataloader(self):
        sampler = EpochSampler(len(self.train_set), shuffle=True, seed=torch.initial_seed() % (2**31), pool=self.train_pool,
                               share=self.pool_share)
        return self._loader(EpochDataset(self.train_set), self.cfg.batch_size, False, sampler)

    def val_dataloader(self):
        # Lightning's default DistributedSampler pads the split with repeated samples, which would
        # count them twice in the metrics; this sampler splits the samples without repeating any.
        sampler = None
        if torch.distributed.is_available() and torch.distributed.is_initialized() and torch.distributed.get_world_size() > 1:
            sampler = UnrepeatedDistributedSampler(self.val_set, shuffle=False)
        return self._loader(self.val_set, self.cfg.val_batch_size, False, sampler)
