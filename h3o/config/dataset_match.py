"""The check that a config's model fits its dataset (grid and class count), naming the key that differs."""

from __future__ import annotations

from h3o.config.schema import Config
from h3o.data.prepared import read_meta


def check_against_dataset(cfg: Config) -> None:
    """The model's grid and class count must equal the dataset's; say which key differs."""
    meta = read_meta(cfg.data.root)
    g = cfg.model.grid
    problems = []
    if meta.num_classes != cfg.model.num_classes:
        problems.append(f"model.num_classes={cfg.model.num_classes} but the dataset has {meta.num_classes} classes")
    for key, mine, theirs in [("range_min", g.range_min, meta.range_min), ("range_max", g.range_max, meta.range_max)]:
        if any(abs(float(a) - float(b)) > 1e-6 for a, b in zip(mine, theirs)):
            problems.append(f"model.grid.{key}={list(mine)} but the dataset's is {list(theirs)}")
    if abs(g.voxel_size - meta.voxel_size) > 1e-9:
        problems.append(f"model.grid.voxel_size={g.voxel_size} but the dataset's is {meta.voxel_size}")
    if problems:
        raise SystemExit(f"error: config does not match dataset {cfg.data.root}: " + "; ".join(problems))
