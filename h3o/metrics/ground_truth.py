"""The ground truth that saved predictions are scored against (``python -m h3o.evaluate --pred-dir P --gt-dir G``,
``python -m h3o.view --pred-dir P --gt-dir G``): a prepared dataset or a bare Occ3D ``gts/`` folder, with its
grid, classes and splits.

- A **prepared dataset** (``G/meta.json``, docs/FORMAT.md): the grid, the classes and the free id come from
  ``meta.json``, the splits from ``G/splits/<split>.txt``, each sample's 3D labels from the file its
  ``sample.json`` names.
- An **Occ3D folder** (``G/**/<token>/labels.npz``): Occ3D-nuScenes' classes, and the grid given (by default
  Occ3D's). When every file sits at ``G/<scene>/<token>/labels.npz`` under an official nuScenes scene name (as
  Occ3D-nuScenes' ``gts/`` does), the scene lists of nuScenes name its splits (``h3o.data.nuscenes.splits``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from h3o.core.geometry import grid_shape
from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE, OCC3D_RANGE_MAX, OCC3D_RANGE_MIN, OCC3D_VOXEL_SIZE
from h3o.data.nuscenes.splits import SCENE_SPLITS
from h3o.data.prepared import occ_labels_path, read_meta, read_split, sample_dir

DEFAULT_SPLIT = "val"
"""The split scored when none is named and the layout names splits (what the official Occ3D script scores)."""


class EvaluationInputError(ValueError):
    """Bad evaluation input (missing folder or token, wrong shape or dtype, corrupt file)."""


def listing(items, n: int = 5) -> str:
    """The first ``n`` of ``items`` (sorted), then how many more."""
    items = sorted(items)
    more = f" and {len(items) - n} more" if len(items) > n else ""
    return ", ".join(items[:n]) + more


@dataclass
class GroundTruth:
    """A ground-truth folder: what it holds and where each sample's ``labels.npz`` is."""

    where: str
    """The folder, as messages name it."""
    class_names: list[str]
    free_id: int
    range_min: list[float]
    range_max: list[float]
    voxel_size: float
    splits: dict[str, list[str]] | None
    """Split name -> its tokens, or None where the layout names no split."""
    prepared_root: Path | None = None
    """The prepared dataset's root (labels found through ``sample.json``), or None for an Occ3D folder."""
    files: dict[str, Path] = field(default_factory=dict)
    """Occ3D folder: token -> its labels.npz."""
    dataset: str = "occ3d-nuscenes"
    """The dataset's name: a prepared dataset's ``meta.json`` name; an Occ3D folder is Occ3D-nuScenes."""

    @property
    def shape(self) -> tuple[int, int, int]:
        return grid_shape(self.range_min, self.range_max, self.voxel_size)

    def has(self, token: str) -> bool:
        """Whether the folder holds a sample ``token``."""
        if self.prepared_root is not None:
            return (sample_dir(self.prepared_root, token) / "sample.json").is_file()
        return token in self.files

    def tokens(self) -> list[str]:
        """Every sample of the folder (a prepared dataset: those of its splits), sorted."""
        if self.prepared_root is not None:
            return sorted({t for toks in (self.splits or {}).values() for t in toks})
        return sorted(self.files)

    def labels_path(self, token: str, required: bool = True) -> Path | None:
        """The ``labels.npz`` of ``token``. A sample without 3D labels (a prepared dataset's sample.json
        "occ" null) raises EvaluationInputError, or gives None where not ``required``."""
        if self.prepared_root is None:
            return self.files[token]
        try:
            path = occ_labels_path(self.prepared_root, token)
        except (FileNotFoundError, ValueError) as e:
            raise EvaluationInputError(str(e)) from e
        if path is None and required:
            raise EvaluationInputError(f"sample {token} of {self.where} has no 3D labels (sample.json \"occ\" is null)")
        return path


def read_ground_truth(gt_dir, range_min=None, range_max=None, voxel_size: float | None = None) -> GroundTruth:
    """The ``GroundTruth`` of a prepared dataset or an Occ3D folder (see the module docstring).

    ``range_min``, ``range_max``, ``voxel_size``: the grid of an Occ3D folder (None: Occ3D's); a prepared
    dataset's grid is its ``meta.json``'s, and a given value that differs from it is refused.
    """
    gt_dir = Path(gt_dir)
    if not gt_dir.is_dir():
        raise EvaluationInputError(f"ground-truth folder {gt_dir} does not exist")
    if (gt_dir / "meta.json").is_file():
        return _prepared(gt_dir, range_min, range_max, voxel_size)
    files: dict[str, Path] = {}
    for g in sorted(gt_dir.rglob("labels.npz")):
        tok = g.parent.name
        if tok in files:
            raise EvaluationInputError(f"GT token {tok} appears twice: {files[tok]} and {g}")
        files[tok] = g
    if not files:
        raise EvaluationInputError(f"ground-truth folder {gt_dir} holds no **/<token>/labels.npz and no meta.json")
    rmin = list(range_min) if range_min is not None else list(OCC3D_RANGE_MIN)
    rmax = list(range_max) if range_max is not None else list(OCC3D_RANGE_MAX)
    vs = float(voxel_size) if voxel_size is not None else OCC3D_VOXEL_SIZE
    return GroundTruth(str(gt_dir), list(OCC3D_CLASSES), OCC3D_FREE, rmin, rmax, vs, _scene_splits(gt_dir, files), files=files)


def _prepared(root: Path, range_min, range_max, voxel_size) -> GroundTruth:
    try:
        meta = read_meta(root)
    except (FileNotFoundError, ValueError) as e:
        raise EvaluationInputError(str(e)) from e
    for flag, given, theirs in (("--range-min", range_min, meta.range_min), ("--range-max", range_max, meta.range_max),
                                ("--voxel-size", None if voxel_size is None else [voxel_size], [meta.voxel_size])):
        if given is not None and any(abs(float(a) - float(b)) > 1e-6 for a, b in zip(given, theirs)):
            raise EvaluationInputError(f"{flag} {' '.join(f'{v:g}' for v in given)} differs from the grid of {root / 'meta.json'} "
                                       f"({' '.join(f'{float(v):g}' for v in theirs)}); a prepared dataset's grid is its meta.json's")
    splits = {p.stem: read_split(root, p.stem) for p in sorted((root / "splits").glob("*.txt"))}
    return GroundTruth(str(root), list(meta.class_names), int(meta.free_id), list(meta.range_min), list(meta.range_max),
                       float(meta.voxel_size), splits or None, prepared_root=root, dataset=meta.name)


def _scene_splits(gt_dir: Path, files: dict[str, Path]) -> dict[str, list[str]] | None:
    """The nuScenes splits of an Occ3D folder whose files all sit at ``<scene>/<token>/labels.npz`` under
    official scene names; None otherwise."""
    scene_split = {s: name for name in ("train", "val", "test") for s in SCENE_SPLITS[name]}
    out: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for tok, path in files.items():
        rel = path.relative_to(gt_dir).parts
        if len(rel) != 3 or rel[0] not in scene_split:
            return None
        out[scene_split[rel[0]]].append(tok)
    return {k: sorted(v) for k, v in out.items()}


def choose_tokens(gt: GroundTruth, split: str | None = None, tokens_file=None) -> tuple[list[str], str]:
    """The tokens to score and how to name them: those listed in ``tokens_file`` (one a line), else those
    of ``split``, else of the default split ``val`` where the layout names splits, else every sample.

    Raises EvaluationInputError for an unreadable token file, a listed token the folder lacks, a split
    the layout does not name, or an empty choice.
    """
    if tokens_file is not None:
        p = Path(tokens_file)
        if not p.is_file():
            raise EvaluationInputError(f"--tokens {p}: no such file")
        toks = list(dict.fromkeys(t for t in p.read_text().split() if t))
        if not toks:
            raise EvaluationInputError(f"--tokens {p} lists no token")
        unknown = [t for t in toks if not gt.has(t)]
        if unknown:
            raise EvaluationInputError(f"{len(unknown)} token(s) of --tokens {p} have no ground truth in {gt.where}: {listing(unknown)}")
        return toks, f"the {len(toks)} token(s) of {p}"
    if split is None and gt.splits is None:
        return gt.tokens(), f"every sample of {gt.where}"
    name = split or DEFAULT_SPLIT
    if gt.splits is None:
        raise EvaluationInputError(
            f"--split {name}: {gt.where} names no splits (neither a prepared dataset with splits/*.txt nor an Occ3D folder of "
            "nuScenes scene folders); give --tokens FILE, or leave --split out to score every sample")
    if name not in gt.splits:
        raise EvaluationInputError(f"--split {name}: {gt.where} has no split '{name}' (it has {', '.join(sorted(gt.splits))})")
    toks = gt.splits[name]
    if not toks:
        have = ", ".join(f"{k} {len(v)}" for k, v in sorted(gt.splits.items()) if v)
        raise EvaluationInputError(f"split '{name}' of {gt.where} holds no sample (samples per split: {have}); name one with --split")
    return list(toks), f"split '{name}' of {gt.where}"
