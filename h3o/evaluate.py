"""Evaluation: ``python -m h3o.evaluate --pred-dir P --gt-dir G [--nusc-root R] [--json OUT]`` scores saved
predictions; ``python -m h3o.evaluate --conf FILE --ckpt CKPT [key=value ...] [--json OUT] [--viz N]`` scores a
checkpoint on the config's validation split (through ``Trainer.validate``, exact under DDP).

Scores a folder of predictions in the Occ3D submission format (``P/<token>.npz`` holding an integer
(200, 200, 16) array under ``semantics`` or ``arr_0``) against Occ3D ground truth
(``G/**/<token>/labels.npz`` with ``semantics`` and ``mask_camera``): per-class IoU and mIoU inside the
camera mask, reconstruction precision / recall / F-score (the official Occ3D definition), and RayIoU,
cast from SparseOcc's keyframe origins when ``--nusc-root`` gives the nuScenes tables and from one origin
otherwise (``rayiou_origins`` in the results says which). All inputs are scanned and their
array headers checked before any scoring starts, so a wrong shape, a missing token or a corrupt file
fails at once, naming the file or token.

The scoring itself is ``score_samples`` (an iterable of sample dicts -> results dict, values in
percent); ``results_from_metrics`` builds the same dict from the metrics of the model-based mode.
"""

from __future__ import annotations

import argparse
import math
import sys
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import torch

from h3o.data.classes import OCC3D_CLASSES, OCC3D_FREE
from h3o.data.io import atomic_write_json, load_npz
from h3o.geometry import grid_shape
from h3o.metrics import Occ3DMIoU, RayIoU, ReconstructionFScore, expand_baseline, height_baseline

PRED_KEYS = ("semantics", "arr_0")
RAY_ORIGIN_TEXT = {
    "sparseocc_keyframes": "SparseOcc's origins (LiDAR positions of up to 8 keyframes of the scene, "
    "from the nuScenes ego poses)",
    "one_origin": "one-origin variant (the current keyframe's LiDAR only; --nusc-root gives SparseOcc's origins)",
    "given": "origins given per sample",
    "mixed": "some samples from the one-origin variant, some from given origins",
}
"""Report text of ``results["rayiou_origins"]``."""
GT_KEYS = ("semantics", "mask_camera")


class EvaluationInputError(ValueError):
    """Bad evaluation input (missing folder or token, wrong shape or dtype, corrupt file)."""


# ---------------------------------------------------------------------------------------------- scoring


def _pct(x) -> float:
    return float(x) * 100.0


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
        ``per_class_iou``, ``layer_classes``}.
    """
    num_classes = len(class_names)
    miou = Occ3DMIoU(num_classes, free_id)
    fscore = ReconstructionFScore(voxel_size, range_min, free_id=free_id)
    rayiou = RayIoU(num_classes, free_id, voxel_size, range_min) if compute_rayiou else None
    base = Occ3DMIoU(num_classes, free_id) if baseline_layers is not None else None
    n = 0
    it = samples
    if progress:
        from tqdm import tqdm

        it = tqdm(samples, desc="evaluate", unit="sample", file=sys.stderr)
    for s in it:
        pred = torch.as_tensor(np.asarray(s["pred"])).long()[None]
        gt = torch.as_tensor(np.asarray(s["gt"])).long()[None]
        mask = s.get("mask_camera")
        mask = None if mask is None else torch.as_tensor(np.asarray(mask)).bool()[None]
        try:
            miou.update(pred, gt, mask)
            fscore.update(pred, gt, mask)
            if rayiou is not None:
                rayiou.update(pred, gt, s.get("ray_origins"))
            if base is not None:
                base.update(expand_baseline(baseline_layers, gt.shape[1:])[None], gt, mask)
        except ValueError as e:
            raise EvaluationInputError(f"sample {s.get('token', n)}: {e}") from e
        n += 1
    if n == 0:
        raise EvaluationInputError("no samples to evaluate")
    return results_from_metrics(miou, fscore, rayiou, base, class_names, free_id, baseline_layers, n)


def results_from_metrics(miou, fscore, rayiou, base, class_names, free_id: int, baseline_layers, num_samples: int) -> dict:
    """The results dict (percent) of ``score_samples`` from updated metric objects (any may be None
    except ``miou``); shared with the model-based evaluation, whose metrics live in the LightningModule."""
    num_classes = len(class_names)
    keep = [c for c in range(num_classes) if c != free_id]
    m = miou.compute()
    results = {
        "miou": _pct(m["miou"]),
        "per_class_iou": {class_names[c]: _pct(v) for c, v in zip(keep, m["per_class_iou"])},
        "num_samples": int(num_samples),
    }
    if fscore is not None:
        f = fscore.compute()
        results.update(precision=_pct(f["precision"]), recall=_pct(f["recall"]), fscore=_pct(f["fscore"]))
    if rayiou is not None:
        r = rayiou.compute()
        results["rayiou"] = _pct(r["rayiou"])
        results["rayiou_at"] = {f"{t:g}": _pct(v) for t, v in zip(rayiou.thresholds, r["rayiou_at"])}
        results["rayiou_origins"] = rayiou.origins_used()
    if base is not None:
        b = base.compute()
        results["baseline"] = {
            "miou": _pct(b["miou"]),
            "per_class_iou": {class_names[c]: _pct(v) for c, v in zip(keep, b["per_class_iou"])},
            "layer_classes": [class_names[int(c)] for c in baseline_layers],
        }
    return results


def _fmt(v) -> str:
    return "   -" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:6.2f}"


def print_report(results: dict, class_names=OCC3D_CLASSES, file=None) -> None:
    """Print the per-class IoU table (one class per row, percent, 2 decimals) and the summary metrics.

    Classes absent from both prediction and GT show ``-`` and are left out of the mIoU.
    """
    file = file or sys.stdout
    base = results.get("baseline")
    names = [c for c in class_names if c in results["per_class_iou"]]
    width = max(len(c) for c in names + ["mIoU"]) + 2
    head = f"{'class':<{width}}{'IoU (%)':>8}" + (f"{'baseline':>10}" if base else "")
    lines = [f"Occ3D evaluation, {results['num_samples']} samples (IoU inside mask_camera)", head, "-" * len(head)]
    for c in names:
        row = f"{c:<{width}}{_fmt(results['per_class_iou'][c]):>8}"
        if base:
            row += f"{_fmt(base['per_class_iou'].get(c)):>10}"
        lines.append(row)
    lines.append("-" * len(head))
    row = f"{'mIoU':<{width}}{_fmt(results['miou']):>8}"
    if base:
        row += f"{_fmt(base['miou']):>10}"
    lines.append(row)
    lines.append(
        f"precision {_fmt(results['precision']).strip()}  recall {_fmt(results['recall']).strip()}  "
        f"F-score {_fmt(results['fscore']).strip()}"
    )
    if "rayiou" in results:
        at = "  ".join(f"@{k}m {_fmt(v).strip()}" for k, v in results.get("rayiou_at", {}).items())
        lines.append(f"RayIoU {_fmt(results['rayiou']).strip()}  ({at})")
        if "rayiou_origins" in results:
            lines.append("RayIoU rays: " + RAY_ORIGIN_TEXT.get(results["rayiou_origins"], results["rayiou_origins"]))
    if base:
        lines.append("baseline: one class per height: " + ", ".join(base["layer_classes"]))
    lines += reconstruction_lines(results.get("reconstruction"))
    print("\n".join(lines), file=file)


def reconstruction_lines(rec: dict | None) -> list[str]:
    """Report lines of the rendered maps' scores (``results["reconstruction"]``), one per head."""
    if not rec:
        return []
    out = ["rendered 2D maps vs their labels (labelled pixels of the split):"]
    if "depth_abs_rel" in rec:
        out.append(
            f"  depth     AbsRel {rec['depth_abs_rel']:.3f}  RMSE {_fmt(rec['depth_rmse']).strip()} m  "
            f"delta<1.25 {_fmt(rec['depth_delta1']).strip()} %  (labels inside the grid)"
        )
    if "semantics_miou" in rec:
        out.append(f"  semantics mIoU {_fmt(rec['semantics_miou']).strip()} %")
    if "normals_mean_angle_deg" in rec:
        out.append(
            f"  normals   mean angle {_fmt(rec['normals_mean_angle_deg']).strip()} deg  "
            f"within 30 deg {_fmt(rec['normals_within_30deg']).strip()} %"
        )
    return out


def _json_safe(obj):
    if isinstance(obj, float):
        return None if math.isnan(obj) else obj
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def write_json(results: dict, path) -> None:
    """Write ``results`` atomically as JSON; NaN (absent class) becomes null."""
    atomic_write_json(path, _json_safe(results))


# ----------------------------------------------------------------------------------- pred-dir scanning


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


def _listing(items, n: int = 5) -> str:
    items = sorted(items)
    more = f" and {len(items) - n} more" if len(items) > n else ""
    return ", ".join(items[:n]) + more


def scan_pred_dir(pred_dir, gt_dir, shape, limit: int | None = None) -> list[tuple[str, Path, str, Path]]:
    """Match and validate prediction and GT files; returns sorted (token, pred_path, pred_key, gt_path).

    Raises EvaluationInputError for a missing folder, an empty prediction folder, a prediction token
    without GT, a GT token without prediction (unless ``limit`` is set), duplicate GT tokens, or a file
    with a wrong shape, a non-integer dtype or a corrupt archive; every problem found is listed.
    """
    pred_dir, gt_dir = Path(pred_dir), Path(gt_dir)
    for what, d in (("prediction", pred_dir), ("ground-truth", gt_dir)):
        if not d.is_dir():
            raise EvaluationInputError(f"{what} folder {d} does not exist")
    preds = {p.stem: p for p in sorted(pred_dir.glob("*.npz"))}
    if not preds:
        raise EvaluationInputError(f"prediction folder {pred_dir} holds no <token>.npz file")
    gts: dict[str, Path] = {}
    for g in sorted(gt_dir.rglob("labels.npz")):
        tok = g.parent.name
        if tok in gts:
            raise EvaluationInputError(f"GT token {tok} appears twice: {gts[tok]} and {g}")
        gts[tok] = g
    no_gt = preds.keys() - gts.keys()
    if no_gt:
        raise EvaluationInputError(
            f"{len(no_gt)} prediction token(s) have no {gt_dir}/**/<token>/labels.npz: {_listing(no_gt)}"
        )
    tokens = sorted(preds)
    if limit is not None:
        tokens = tokens[:limit]
    else:
        no_pred = gts.keys() - preds.keys()
        if no_pred:
            raise EvaluationInputError(
                f"{len(no_pred)} GT token(s) under {gt_dir} have no prediction {pred_dir}/<token>.npz: "
                f"{_listing(no_pred)}"
            )
    problems, out = [], []
    shape = tuple(shape)
    for tok in tokens:
        try:
            key, s, dt = npz_header(preds[tok], PRED_KEYS)
            if tuple(s) != shape or dt.kind not in "ui":
                problems.append(f"{preds[tok]}: '{key}' is {dt} {tuple(s)}, expected uint8 {shape}")
            for gkey in GT_KEYS:
                _, gs, _ = npz_header(gts[tok], (gkey,))
                if tuple(gs) != shape:
                    problems.append(f"{gts[tok]}: '{gkey}' has shape {tuple(gs)}, expected {shape}")
            out.append((tok, preds[tok], key, gts[tok]))
        except EvaluationInputError as e:
            problems.append(str(e))
    if problems:
        more = f"\n  ... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise EvaluationInputError(
            f"{len(problems)} bad input file(s):\n  " + "\n  ".join(problems[:10]) + more
        )
    return out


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
    from h3o.data.nuscenes_poses import KeyframeOrigins

    try:
        origins_of = KeyframeOrigins.from_root(nusc_root, version)
        return {tok: origins_of(tok) for tok in tokens}
    except (FileNotFoundError, ValueError) as e:
        raise EvaluationInputError(f"--nusc-root: {e}") from e
    except KeyError as e:
        raise EvaluationInputError(f"--nusc-root {nusc_root}: a table record lacks the key {e}") from e


def baseline_from_gt_dir(gt_dir, shape, num_classes: int, free_id: int):
    """Height-baseline layer classes from every ``labels.npz`` under a training GT folder."""
    files = sorted(Path(gt_dir).rglob("labels.npz"))
    if not files:
        raise EvaluationInputError(f"baseline GT folder {gt_dir} holds no **/labels.npz")

    def pairs():
        for f in files:
            try:
                g = load_npz(f, list(GT_KEYS))
            except (KeyError, ValueError, FileNotFoundError) as e:
                raise EvaluationInputError(str(e)) from e
            if g["semantics"].shape != tuple(shape):
                raise EvaluationInputError(f"{f}: semantics has shape {g['semantics'].shape}, expected {shape}")
            yield g["semantics"], g["mask_camera"].astype(bool)

    return height_baseline(pairs(), num_classes, free_id)


# ---------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m h3o.evaluate",
        description="Score Occ3D-format predictions (mIoU, precision/recall/F-score, RayIoU).",
    )
    p.add_argument("--pred-dir", type=Path, help="folder of <token>.npz predictions (uint8 X x Y x Z)")
    p.add_argument("--gt-dir", type=Path, help="Occ3D GT folder holding **/<token>/labels.npz")
    p.add_argument("--conf", action="append", default=[], help="config of the run (model-based mode; repeatable, then key=value overrides)")
    p.add_argument("--ckpt", type=Path, help="checkpoint written by h3o.fit (model-based mode)")
    p.add_argument("--json", type=Path, help="also write the results (percent) to this JSON file")
    p.add_argument("--no-rayiou", action="store_true", help="skip RayIoU (the slowest metric)")
    p.add_argument("--nusc-root", type=Path,
                   help="nuScenes root with the JSON tables: RayIoU from SparseOcc's keyframe origins (else one origin)")
    p.add_argument("--nusc-version", help="table folder under --nusc-root (default: the only <version>/sample.json)")
    p.add_argument("--limit", type=int, help="score only the first N prediction tokens (sorted)")
    p.add_argument("--baseline-gt-dir", type=Path, help="training GT folder: also score the height baseline")
    p.add_argument("--range-min", type=float, nargs=3, default=[-40.0, -40.0, -1.0], metavar=("X", "Y", "Z"))
    p.add_argument("--range-max", type=float, nargs=3, default=[40.0, 40.0, 5.4], metavar=("X", "Y", "Z"))
    p.add_argument("--voxel-size", type=float, default=0.4)
    p.add_argument("--viz", type=int, default=0, metavar="N", help="model-based mode: also write h3o.viz pictures of the first N samples")
    p.add_argument("--viz-dir", type=Path, help="folder of the --viz pictures (default: viz/ in the checkpoint's run folder)")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    return p


def main(argv=None) -> dict:
    parser = build_parser()
    args, overrides = parser.parse_known_args(argv)
    if args.pred_dir is None and args.gt_dir is None:
        if args.conf or args.ckpt:
            return evaluate_checkpoint_cli(parser, args, overrides)
        parser.error("give --pred-dir P --gt-dir G, or --conf FILE --ckpt CKPT")
    if overrides:
        parser.error(f"unrecognised arguments: {' '.join(overrides)}")
    if args.pred_dir is None or args.gt_dir is None:
        parser.error("--pred-dir and --gt-dir go together")
    if args.limit is not None and args.limit < 1:
        parser.error("--limit must be >= 1")
    try:
        shape = grid_shape(args.range_min, args.range_max, args.voxel_size)
    except ValueError as e:
        parser.error(str(e))
    class_names, free_id = OCC3D_CLASSES, OCC3D_FREE
    try:
        pairs = scan_pred_dir(args.pred_dir, args.gt_dir, shape, args.limit)
        origins = None
        if args.nusc_root is not None and not args.no_rayiou:
            origins = keyframe_ray_origins(args.nusc_root, args.nusc_version, [t for t, *_ in pairs])
        layers = None
        if args.baseline_gt_dir is not None:
            layers = baseline_from_gt_dir(args.baseline_gt_dir, shape, len(class_names), free_id)
        results = score_samples(
            load_pred_dir_samples(pairs, len(class_names), origins),
            class_names=class_names,
            free_id=free_id,
            voxel_size=args.voxel_size,
            range_min=args.range_min,
            compute_rayiou=not args.no_rayiou,
            baseline_layers=layers,
            progress=sys.stderr.isatty(),
        )
    except EvaluationInputError as e:
        parser.error(str(e))
    if origins is not None and results.get("rayiou_origins") == "given":
        results["rayiou_origins"] = "sparseocc_keyframes"
    print_report(results, class_names)
    if args.json is not None:
        write_json(results, args.json)
    return results


def evaluate_checkpoint_cli(parser, args, overrides) -> dict:
    """Model-based mode: score ``--ckpt`` on the config's validation split (DDP-capable)."""
    from h3o.checkpoints import read_compatible
    from h3o.config import ConfigError, load_config, to_object, user_errors
    from h3o.evaluation import evaluate_module_on_split
    from h3o.fit import check_against_dataset
    from h3o.inference import load_module

    if not args.conf or args.ckpt is None:
        parser.error("the model-based mode needs both --conf FILE and --ckpt CKPT")
    bad = [o for o in overrides if o.startswith("-")]
    if bad:
        parser.error(f"unrecognised arguments: {' '.join(bad)}")
    try:
        cfg = to_object(load_config(args.conf, overrides))
    except ConfigError as e:
        parser.exit(2, f"error: {e}\n")
    from h3o.data.prepared import read_meta

    try:
        read_meta(cfg.data.root)
    except (FileNotFoundError, ValueError) as e:
        parser.exit(2, f"error: data.root: {e}\n")
    with user_errors(parser, args.debug):
        check_against_dataset(cfg)
        module = load_module(read_compatible(args.ckpt, cfg.model))  # the file is read once, safely
        results = evaluate_module_on_split(cfg, args.ckpt, module=module, rayiou=not args.no_rayiou)
        if args.json is not None:
            import torch.distributed as dist

            if not (dist.is_available() and dist.is_initialized()) or dist.get_rank() == 0:
                write_json(results, args.json)
        if args.viz > 0:
            write_viz(cfg, args.ckpt, args.viz, args.viz_dir, results, module=module)
    return results


def write_viz(cfg, ckpt: Path, n: int, viz_dir: Path | None, results: dict, module=None) -> None:
    """The ``--viz N`` pictures (h3o.viz.visualise_dataset), written by rank 0 only."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized() and dist.get_rank() != 0:
        return
    from h3o.inference import dataset_for, load_module
    from h3o.viz import visualise_dataset

    if viz_dir is None:
        ckpt = Path(ckpt)
        viz_dir = (ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent) / "viz"
    paths = visualise_dataset(module if module is not None else load_module(ckpt), dataset_for(cfg.data), n, viz_dir, results)
    print(f"wrote {len(paths)} pictures to {viz_dir}")


if __name__ == "__main__":
    main()
