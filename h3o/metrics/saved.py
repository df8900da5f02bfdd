"""Scoring saved Occ3D predictions: ``score_samples`` (sample dicts -> results dict, percent) and the
reader of a prediction folder it is fed from (``python -m h3o.evaluate --pred-dir``); the ground truth beside
it is ``h3o.metrics.ground_truth``'s.

All inputs are scanned and their array headers checked before any scoring starts (``scan_pred_dir``),
so a wrong shape, a missing token or a corrupt file fails at once, naming the file or token.
"""

from __future__ import annotations

import sys
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from h3o.core.io import load_npz
from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE
from h3o.data.nuscenes.poses import KeyframeOrigins
from h3o.metrics import height_baseline
from h3o.metrics.ground_truth import EvaluationInputError, GroundTruth, listing
from h3o.metrics.suite import evaluation_suite

PRED_KEYS = ("semantics", "arr_0")
GT_KEYS = ("semantics", "mask_camera")

__all__ = ["EvaluationInputError", "score_samples", "scan_pred_dir", "load_pred_dir_samples", "keyframe_ray_origins",
           "baseline_from_ground_truth", "npz_header", "PRED_KEYS", "GT_KEYS"]


def score_samples(
    samples: Iterable[dict],
    *,
    class_names=OCC3D_CLASSES,
    free_id: int = OCC3D_FREE,
    voxel_size: float = 0.4,
    range_min=(-40.0, -40.0, -1.0),
    compute_rayiou: bool = True,
    baseline_layers=None,
    progress: bool = False,
) -> dict:
    """Score samples with all Occ3D metrics.

    Args:
        samples: dicts with ``pred`` (X, Y, Z) int, ``gt`` (X, Y, Z) int, ``mask_camera`` (X, Y, Z) bool
            or None, ``token``; optionally ``ray_origins`` (T, 3) metres for RayIoU.
        class_names: all class names, free included (``len`` = number of classes).
        baseline_layers: (Z,) class per height from ``height_baseline``; if given, the baseline is
            scored on the same GT and reported under ``baseline``.
    Returns:
        dict, values in percent: ``miou``, ``per_class_iou`` {name: IoU or NaN for an absent class}
        (free excluded), ``precision``, ``recall``, ``fscore``, ``num_samples``, and when computed
        ``rayiou``, ``rayiou_at`` {"1": ..., "2": ..., "4": ...}, ``baseline`` {``miou``,
        ``per_class_iou``, ``layer_classes``}, and for SemanticKITTI-style labels (``free_id`` 0) ``ssc``
        {``miou``, ``completion_iou``, ``completion_precision``, ``completion_recall``}.
    """
    # as validation: RayIoU from the benchmark's LiDAR, SemanticKITTI's SSC scores for its labels (free id 0)
    suite = evaluation_suite(class_names, free_id, voxel_size, range_min, rayiou=compute_rayiou, baseline_layers=baseline_layers)
    n = 0
    it = samples
    if progress:
        it = tqdm(samples, desc="evaluate", unit="sample", file=sys.stderr)
    for s in it:
        pred = torch.as_tensor(np.asarray(s["pred"])).long()[None]
        gt = torch.as_tensor(np.asarray(s["gt"])).long()[None]
        mask = s.get("mask_camera")
        mask = None if mask is None else torch.as_tensor(np.asarray(mask)).bool()[None]
        try:
            suite.update(pred, gt, mask, s.get("ray_origins"))
        except ValueError as e:
            raise EvaluationInputError(f"sample {s.get('token', n)}: {e}") from e
        n += 1
    if n == 0:
        raise EvaluationInputError("no samples to evaluate")
    return suite.results(class_names, n)


def npz_header(path: Path, keys) -> tuple[str, tuple, np.dtype]:
    """(key, shape, dtype) of the first of ``keys`` in an .npz, reading only the array header."""
    try:
        with zipfile.ZipFile(path) as zf:
            members = set(zf.namelist())
            for key in keys:
                if f"{key}.npy" in members:
                    with zf.open(f"{key}.npy") as f:
                        version = np.lib.format.read_magic(f)
                        reader = (
                            np.lib.format.read_array_header_1_0
                            if version == (1, 0)
                            else np.lib.format.read_array_header_2_0
                        )
                        shape, _, dtype = reader(f)
                    return key, shape, dtype
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise EvaluationInputError(f"{path}: corrupt or unreadable npz ({e})") from e
    raise EvaluationInputError(f"{path}: no array named {' or '.join(keys)} (has {sorted(members)})")


def scan_pred_dir(pred_dir, gt: GroundTruth, tokens: list[str] | None = None,
                  limit: int | None = None) -> tuple[list[tuple[str, Path, str, Path]], list[str]]:
    """Match and validate prediction and GT files of the samples ``tokens`` (None: every sample of ``gt``).

    Returns the sorted (token, pred_path, pred_key, gt_path) of the samples scored, and the prediction
    tokens left out because they are not among ``tokens``. With ``limit`` only the first ``limit``
    (sorted) tokens that have a prediction are scored, and the others may lack one.

    Raises EvaluationInputError for a missing or empty prediction folder, a prediction token without GT,
    a token of ``tokens`` without prediction (unless ``limit`` is set), or a file with a wrong shape, a
    non-integer dtype or a corrupt archive; every problem found is listed.
    """
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise EvaluationInputError(f"prediction folder {pred_dir} does not exist")
    preds = {p.stem: p for p in sorted(pred_dir.glob("*.npz"))}
    if not preds:
        raise EvaluationInputError(f"prediction folder {pred_dir} holds no <token>.npz file")
    no_gt = [t for t in preds if not gt.has(t)]
    if no_gt:
        raise EvaluationInputError(f"{len(no_gt)} prediction token(s) have no ground truth in {gt.where}: {listing(no_gt)}")
    chosen = gt.tokens() if tokens is None else list(tokens)
    wanted = set(chosen)
    scored = sorted(t for t in wanted if t in preds)
    if limit is not None:
        scored = scored[:limit]
    else:
        no_pred = [t for t in chosen if t not in preds]
        if no_pred:
            raise EvaluationInputError(
                f"{len(no_pred)} of the {len(chosen)} sample(s) to score have no prediction {pred_dir}/<token>.npz: {listing(no_pred)}")
    if not scored:
        raise EvaluationInputError(f"none of the {len(preds)} prediction(s) in {pred_dir} is among the samples to score")
    problems, out = [], []
    shape = tuple(gt.shape)
    for tok in scored:
        try:
            key, s, dt = npz_header(preds[tok], PRED_KEYS)
            if tuple(s) != shape or dt.kind not in "ui":
                problems.append(f"{preds[tok]}: '{key}' is {dt} {tuple(s)}, expected uint8 {shape} (the grid of {gt.where})")
            gpath = gt.labels_path(tok)
            for gkey in GT_KEYS:
                _, gs, _ = npz_header(gpath, (gkey,))
                if tuple(gs) != shape:
                    problems.append(f"{gpath}: '{gkey}' has shape {tuple(gs)}, expected {shape}")
            out.append((tok, preds[tok], key, gpath))
        except EvaluationInputError as e:
            problems.append(str(e))
    if problems:
        more = f"\n  ... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise EvaluationInputError(
            f"{len(problems)} bad input file(s):\n  " + "\n  ".join(problems[:10]) + more
        )
    return out, sorted(set(preds) - wanted)


def load_pred_dir_samples(pairs, num_classes: int, ray_origins: dict | None = None) -> Iterator[dict]:
    """Yield the sample dicts of ``score_samples`` for the validated (token, pred, key, gt) tuples;
    ``ray_origins``: token -> (T, 3) RayIoU origins (metres), or None for the one-origin variant."""
    for tok, pred_path, key, gt_path in pairs:
        try:
            pred = load_npz(pred_path, [key])[key]
            gt = load_npz(gt_path, list(GT_KEYS))
        except (KeyError, ValueError, FileNotFoundError) as e:
            raise EvaluationInputError(str(e)) from e
        if pred.size and (pred.min() < 0 or pred.max() >= num_classes):
            raise EvaluationInputError(
                f"{pred_path}: labels must be in [0, {num_classes}), got [{pred.min()}, {pred.max()}]"
            )
        sample = {"token": tok, "pred": pred, "gt": gt["semantics"], "mask_camera": gt["mask_camera"].astype(bool)}
        if ray_origins is not None:
            sample["ray_origins"] = torch.as_tensor(ray_origins[tok], dtype=torch.float64)
        yield sample


def keyframe_ray_origins(nusc_root, version, tokens) -> dict:
    """token -> SparseOcc's RayIoU origins (T, 3) from the nuScenes tables, all computed before scoring."""
    try:
        origins_of = KeyframeOrigins.from_root(nusc_root, version)
        return {tok: origins_of(tok) for tok in tokens}
    except (FileNotFoundError, ValueError) as e:
        raise EvaluationInputError(f"--nusc-root: {e}") from e
    except KeyError as e:
        raise EvaluationInputError(f"--nusc-root {nusc_root}: a table record lacks the key {e}") from e


def baseline_from_ground_truth(gt: GroundTruth, shape):
    """Height-baseline layer classes fitted on the training samples of a GT folder: its ``train`` split where
    the layout names splits, else every sample."""
    if gt.splits is not None and "train" not in gt.splits:
        raise EvaluationInputError(f"baseline GT folder {gt.where} has no split 'train' to fit the baseline on "
                                   f"(it has {', '.join(sorted(gt.splits))})")
    tokens = gt.splits["train"] if gt.splits is not None else gt.tokens()
    if not tokens:
        raise EvaluationInputError(f"baseline GT folder {gt.where} holds no training sample")
    if tuple(gt.shape) != tuple(shape):
        raise EvaluationInputError(f"baseline GT folder {gt.where} has grid {gt.shape}, the scored samples {tuple(shape)}")

    def pairs():
        for tok in tokens:
            f = gt.labels_path(tok, required=False)
            if f is None:  # a training sample with 2D labels only
                continue
            try:
                g = load_npz(f, list(GT_KEYS))
            except (KeyError, ValueError, FileNotFoundError) as e:
                raise EvaluationInputError(str(e)) from e
            if g["semantics"].shape != tuple(shape):
                raise EvaluationInputError(f"{f}: semantics has shape {g['semantics'].shape}, expected {tuple(shape)}")
            yield g["semantics"], g["mask_camera"].astype(bool)

    return height_baseline(pairs(), len(gt.class_names), gt.free_id)
