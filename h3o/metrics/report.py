"""Results dicts of the Occ3D metrics (values in percent), their printed report and their JSON file.

``results_from_metrics`` is shared by the two evaluation modes: the saved-prediction scoring
(``h3o.metrics.saved.score_samples``) and the model-based evaluation, whose metrics live in the
LightningModule (``h3o.lit.module.H3OModule``).
"""

from __future__ import annotations

import math
import sys

from h3o.core.io import atomic_write_json
from h3o.data.classes import OCC3D_CLASSES

RAY_ORIGIN_TEXT = {
    "sparseocc_keyframes": "SparseOcc's origins (LiDAR positions of up to 8 keyframes of the scene, "
    "from the nuScenes ego poses)",
    "one_origin": "one-origin variant (the current keyframe's LiDAR only)",
    "given": "origins given per sample",
    "mixed": "some samples from the one-origin variant, some from given origins",
}
"""Report text of ``results["rayiou_origins"]``."""


def _pct(x) -> float:
    return float(x) * 100.0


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
        "voxel_errors": voxel_errors(m["confusion"], free_id),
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


def voxel_errors(confusion, free_id: int) -> dict[str, int]:
    """The scored voxels (inside ``mask_camera``) that are occupied in the ground truth or the prediction, by
    outcome, from a (K, K) confusion matrix (rows = GT, columns = prediction): ``correct`` (occupied, right
    class), ``wrong_class`` (occupied, another occupied class), ``false_occupied`` (free predicted occupied),
    ``missed`` (occupied predicted free). Voxels free in both are not counted."""
    c = confusion.long()
    occ = [k for k in range(c.shape[0]) if k != free_id]
    sub = c[occ][:, occ]
    correct = int(sub.diagonal().sum())
    return {"correct": correct, "wrong_class": int(sub.sum()) - correct, "false_occupied": int(c[free_id, occ].sum()),
            "missed": int(c[occ, free_id].sum())}


def ssc_results(ssc) -> dict:
    """The ``ssc`` block of the results (percent) from an updated ``SSCMetric`` (SemanticKITTI-style labels)."""
    s = ssc.compute()
    return {k: _pct(s[k]) for k in ("miou", "completion_iou", "completion_precision", "completion_recall")}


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
    ve = results.get("voxel_errors")
    if ve:
        lines.append(f"voxels occupied in GT or prediction: {ve['correct']} correct, {ve['wrong_class']} wrong class, "
                     f"{ve['false_occupied']} false occupied, {ve['missed']} missed")
    if "rayiou" in results:
        at = "  ".join(f"@{k}m {_fmt(v).strip()}" for k, v in results.get("rayiou_at", {}).items())
        lines.append(f"RayIoU {_fmt(results['rayiou']).strip()}  ({at})")
        if "rayiou_origins" in results:
            lines.append("RayIoU rays: " + RAY_ORIGIN_TEXT.get(results["rayiou_origins"], results["rayiou_origins"]))
    ssc = results.get("ssc")
    if ssc:
        lines.append(f"SSC (SemanticKITTI, valid voxels): mIoU {_fmt(ssc['miou']).strip()}  completion IoU "
                     f"{_fmt(ssc['completion_iou']).strip()}  (precision {_fmt(ssc['completion_precision']).strip()}, "
                     f"recall {_fmt(ssc['completion_recall']).strip()})")
    if base:
        lines.append("baseline: one class per height: " + ", ".join(base["layer_classes"]))
    lines += reconstruction_lines(results.get("reconstruction"))
    counts = results.get("train_samples")
    if counts:
        lines.append(f"training split: {counts['samples']} samples, {counts['with_3d_labels']} of them with 3D labels")
    dev = results.get("device")
    if dev:
        lines.append(f"computed in {dev['precision']} on {dev['accelerator'].upper()} \"{dev['name']}\" ({dev['isa']}, "
                     f"{dev['cores']} cores, {dev['torch_threads']} torch threads)")
    print("\n".join(lines), file=file)


def reconstruction_lines(rec: dict | None) -> list[str]:
    """Report lines of the rendered maps' scores (``results["reconstruction"]``): whatever keys the
    heads' ``score_results`` gave, one line per head, the keys grouped by their head's prefix (the
    text before the first ``_``: ``depth_abs_rel`` -> ``depth``), in the block's order."""
    if not rec:
        return []
    groups: dict[str, list[tuple[str, float]]] = {}
    for key, value in rec.items():
        head, _, score = key.partition("_")
        groups.setdefault(head, []).append((score or key, value))
    width = max(len(h) for h in groups) + 2
    out = ["rendered 2D maps vs their labels (labelled pixels of the split; as in results.json, shares in percent):"]
    for head, scores in groups.items():
        out.append(f"  {head:<{width}}" + "  ".join(f"{name} {_score(v)}" for name, v in scores))
    return out


def _score(v) -> str:
    """A reconstruction score: 3 decimals below 1 (AbsRel-like fractions), else 2; ``-`` for none."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3f}" if abs(v) < 1 else f"{v:.2f}"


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
