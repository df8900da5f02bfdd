"""The built-in synthetic driving benchmark: procedural street scenes with exact 2D and 3D ground truth.

``python -m h3o.data.synthetic --out DIR`` writes a prepared dataset (docs/FORMAT.md) with splits
``train`` and ``val``. Scenes are analytic primitives rendered by exact ray casting from the nuScenes
rig (six cameras, a 32-beam LiDAR at LIDAR_TOP); labels follow Occ3D-nuScenes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import torch
from tqdm import tqdm

from h3o.core.geometry import GridConfig
from h3o.core.io import make_dir
from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE
from h3o.data.prepared import DatasetMeta, is_sample_complete, write_meta, write_split
from h3o.data.rig import nuscenes_rig
from h3o.data.synthetic.sample import simulate, token_of, write_sample

GRID_PRESETS = {
    "cpu": dict(range_min=[-25.6, -25.6, -1.0], range_max=[25.6, 25.6, 5.4], voxel_size=0.8),
    "occ3d": dict(range_min=[-40.0, -40.0, -1.0], range_max=[40.0, 40.0, 5.4], voxel_size=0.4),
}

GENERATOR_VERSION = 4
"""Stored in ``meta.json`` (``extra.generator_version``); bumped whenever the same config would give
other scenes or files. 2: objects placed on their road (version 1 rotated road-frame positions the
wrong way, putting kerbs, vehicles and poles up to ~4 m off their road and sidewalk). 3: labels2d.npz
also holds ``semantics_dense``, segmenter-like dense 2D semantics (same scenes as version 2). 4: the depth
map marks sky pixels (no surface along the ray) with -1 (same scenes)."""


@dataclass
class SyntheticConfig:
    """What to generate; stored in ``meta.json`` (``extra``) so that a dataset knows how it was made."""

    train: int = 64
    """Number of training scenes."""
    val: int = 16
    """Number of validation scenes (their 3D labels are never corrupted)."""
    seed: int = 0
    """Base seed; sample i of a split uses a generator seeded with (seed, split, i)."""
    grid: str = "cpu"
    """Voxel grid preset: "cpu" (+-25.6 m, -1..5.4 m, 0.8 m voxels, 64x64x8) or "occ3d" (+-40 m, 0.4 m, 200x200x16)."""
    image_size: list[int] = field(default_factory=lambda: [96, 176])
    """(H, W) of every camera image."""
    label_size: list[int] = field(default_factory=lambda: [48, 88])
    """(h, w) of the 2D label maps (depth, semantics, normals)."""
    label_noise: float = 0.0
    """Strength in [0, 1] of the corruption of the training 3D labels (0 = exact)."""
    jitter_rig: bool = False
    """Perturb the camera calibration per sample (<= 1 deg, 3 cm, 2 % focal)."""
    seg_boundary_px: float = 2.0
    """Dense 2D semantics (``semantics_dense``, as a 2D segmenter labels every pixel): largest
    displacement, in label pixels, of its class boundaries (``h3o.data.synthetic.segmenter``)."""
    seg_confusion: float = 0.05
    """Dense 2D semantics: probability that a region (an object, or a stuff class in one camera) is
    labelled as the class a segmenter confuses it with (car as truck, terrain as vegetation, ...)."""
    neighbours: int = 0
    """Neighbouring poses per sample whose 2D labels are rendered too (``neighbours.npz``,
    ``h3o.data.synthetic.neighbours``): an even number, as many poses behind as ahead (6: t-3 .. t+3).
    0 = none. The current pose's files do not change with it."""
    neighbour_step_m: float = 2.5
    """Metres the ego drives along its street between two neighbouring poses (2.5: 0.5 s at 18 km/h)."""

    def check(self) -> None:
        """Value checks run when the config is loaded (``h3o.config.load.load_config``)."""
        validate(self)


def grid_preset(name: str) -> GridConfig:
    """The GridConfig of a preset name ("cpu" or "occ3d")."""
    if name not in GRID_PRESETS:
        raise ValueError(f"grid: unknown preset '{name}', expected one of {sorted(GRID_PRESETS)}")
    p = GRID_PRESETS[name]
    return GridConfig(range_min=list(p["range_min"]), range_max=list(p["range_max"]), voxel_size=p["voxel_size"])


def validate(cfg: SyntheticConfig) -> None:
    """Raise ValueError naming the field for a config that cannot be generated."""
    for name in ("train", "val"):
        v = getattr(cfg, name)
        if not isinstance(v, int) or v < 0:
            raise ValueError(f"{name}: must be a non-negative integer, got {v!r}")
    if cfg.train + cfg.val == 0:
        raise ValueError("train/val: at least one sample is needed")
    grid_preset(cfg.grid)
    for name, lo in (("image_size", 16), ("label_size", 4)):
        v = list(getattr(cfg, name))
        if len(v) != 2 or not all(isinstance(x, int) and lo <= x <= 4096 for x in v):
            raise ValueError(f"{name}: expected two integers (H W) in [{lo}, 4096], got {v!r}")
    if any(l > i for l, i in zip(cfg.label_size, cfg.image_size)):
        raise ValueError(f"label_size: {cfg.label_size} is larger than image_size {cfg.image_size}")
    if not 0.0 <= float(cfg.label_noise) <= 1.0:
        raise ValueError(f"label_noise: must lie in [0, 1], got {cfg.label_noise!r}")
    if not 0.0 <= float(cfg.seg_confusion) <= 1.0:
        raise ValueError(f"seg_confusion: must lie in [0, 1], got {cfg.seg_confusion!r}")
    if not 0.0 <= float(cfg.seg_boundary_px) <= 32.0:
        raise ValueError(f"seg_boundary_px: must lie in [0, 32] pixels, got {cfg.seg_boundary_px!r}")
    if not isinstance(cfg.neighbours, int) or cfg.neighbours < 0 or cfg.neighbours % 2 or cfg.neighbours > 12:
        raise ValueError(f"neighbours: an even integer in [0, 12] (as many poses behind as ahead), got {cfg.neighbours!r}")
    if not 0.0 < float(cfg.neighbour_step_m) <= 10.0:
        raise ValueError(f"neighbour_step_m: must lie in (0, 10] metres, got {cfg.neighbour_step_m!r}")


def tokens(cfg: SyntheticConfig) -> dict[str, list[str]]:
    return {"train": [token_of("train", i) for i in range(cfg.train)],
            "val": [token_of("val", i) for i in range(cfg.val)]}


def _config_dict(cfg: SyntheticConfig) -> dict:
    d = asdict(cfg)
    d["image_size"] = [int(x) for x in d["image_size"]]
    d["label_size"] = [int(x) for x in d["label_size"]]
    d["label_noise"] = float(d["label_noise"])
    d["seg_boundary_px"] = float(d["seg_boundary_px"])
    d["seg_confusion"] = float(d["seg_confusion"])
    d["neighbour_step_m"] = float(d["neighbour_step_m"])
    d["generator_version"] = GENERATOR_VERSION
    return d


def differing_fields(root: str | Path, cfg: SyntheticConfig) -> list[str] | None:
    """None if ``root`` holds no dataset; else the config fields in which the stored dataset differs.

    Raises ValueError if ``root`` is a non-empty folder that is not a synthetic dataset.
    """
    root = Path(root)
    meta = root / "meta.json"
    if not meta.is_file():
        if root.is_dir() and any(root.iterdir()):
            raise ValueError(f"out: {root} is not empty and holds no synthetic dataset (no meta.json)")
        return None
    try:
        d = json.loads(meta.read_text())
        stored = d["extra"] if d.get("name") == "synthetic" and "grid" in d["extra"] else None
    except (json.JSONDecodeError, KeyError, TypeError):
        stored = None
    if stored is None:
        raise ValueError(f"out: {root} holds a dataset that was not made by the synthetic generator")
    want = _config_dict(cfg)
    # a field added since a dataset was written holds its default there (what that dataset was made with)
    default = _config_dict(SyntheticConfig())
    differ = [f.name for f in fields(SyntheticConfig) if stored.get(f.name, default[f.name]) != want[f.name]]
    if stored.get("generator_version", 1) != GENERATOR_VERSION:
        differ.append(f"generator_version ({stored.get('generator_version', 1)}, this code writes {GENERATOR_VERSION})")
    return differ


def _work(args):
    cfg, root, split, index, token = args
    write_sample(Path(root), token, simulate(cfg, split, index, grid_preset(cfg.grid)))
    return token


def generate(cfg: SyntheticConfig, out: str | Path, progress: bool = True, workers: int = 1) -> None:
    """Write (or complete) the dataset ``cfg`` describes at ``out``.

    Resumable: complete samples (those with a ``sample.json``) are skipped, partial ones are rewritten.
    Raises ValueError if ``out`` holds something else (another config: the message names the fields).
    """
    validate(cfg)
    if workers < 1:
        raise ValueError(f"workers: must be >= 1, got {workers}")
    root = Path(out)
    diff = differing_fields(root, cfg)
    if diff:
        raise ValueError(f"out: {root} holds a synthetic dataset made with different {', '.join(diff)}; "
                         f"choose another folder or the same settings")
    make_dir(root)
    grid = grid_preset(cfg.grid)
    split_tokens = tokens(cfg)
    if diff is None:
        write_meta(root, DatasetMeta(
            name="synthetic", class_names=list(OCC3D_CLASSES), free_id=OCC3D_FREE,
            range_min=list(grid.range_min), range_max=list(grid.range_max), voxel_size=grid.voxel_size,
            camera_names=nuscenes_rig().camera_names, extra=_config_dict(cfg),
        ))
        for split, toks in split_tokens.items():
            write_split(root, split, toks)
    todo = [(cfg, str(root), split, i, t) for split, toks in split_tokens.items() for i, t in enumerate(toks)
            if not is_sample_complete(root, t)]
    bar = None
    if progress:
        bar = tqdm(total=cfg.train + cfg.val, initial=cfg.train + cfg.val - len(todo), unit="scene",
                   desc="synthetic")
    try:
        if workers == 1 or len(todo) <= 1:
            for job in todo:
                _work(job)
                if bar:
                    bar.update()
        else:
            with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
                for _ in pool.imap_unordered(_work, todo):
                    if bar:
                        bar.update()
    finally:
        if bar:
            bar.close()


def _init_worker():
    torch.set_num_threads(1)


def ensure_dataset(cfg: SyntheticConfig, root: str | Path) -> Path:
    """The dataset ``cfg`` describes at ``root``, generating or completing it if needed.

    Raises ValueError naming the differing fields if ``root`` holds a dataset made with another config.
    """
    root = Path(root)
    diff = differing_fields(root, cfg)
    if diff:
        raise ValueError(f"{root}: existing synthetic dataset was made with different {', '.join(diff)} "
                         f"(stored in meta.json extra); delete it or use another root")
    if diff is None or not all(is_sample_complete(root, t) for ts in tokens(cfg).values() for t in ts):
        generate(cfg, root, progress=True, workers=min(2, os.cpu_count() or 1))
    return root


__all__ = ["SyntheticConfig", "grid_preset", "generate", "ensure_dataset", "GRID_PRESETS"]
