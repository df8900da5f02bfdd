"""A sweep's statistics: each finished run's summary numbers, and their mean ± sample std over seeds per variant."""

from __future__ import annotations

import math

from h3o.data.classes import OCC3D_CLASSES
from h3o.sweeps.plan import Run


def mean_std(values) -> tuple[float, float, int]:
    """(mean, sample std (ddof 1; NaN for one value), count) of the finite values; (NaN, NaN, 0) if none."""
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return math.nan, math.nan, 0
    m = sum(xs) / len(xs)
    if len(xs) == 1:
        return m, math.nan, 1
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1)), len(xs)


def flat_metrics(results: dict) -> dict[str, float]:
    """The summary numbers of one results.json (percent, seconds, MiB)."""
    out = {k: results.get(k) for k, _ in SUMMARY_METRICS if k in results}
    if results.get("peak_mem_bytes") is not None:
        out["peak_mem_mib"] = results["peak_mem_bytes"] / 2**20
    if isinstance(results.get("baseline"), dict):
        out["baseline_miou"] = results["baseline"].get("miou")
    if isinstance(results.get("train_samples"), dict):
        out["train_3d_labelled"] = results["train_samples"].get("with_3d_labels")
    # what reached each loss, per optimiser update (h3o.lit.objective.loss_terms' counts, summed over training)
    updates = results.get("train_steps")
    if isinstance(results.get("supervision"), dict) and updates:
        for k, v in results["supervision"].items():
            if k == "occ_voxels" or k.startswith("rays/"):
                out[f"{k} per update"] = v / updates
    # the rendered maps' scores: whatever keys the enabled heads' score_results gave (results.json
    # "reconstruction"), a column each, titled by its key
    rec = results.get("reconstruction") or {}
    out.update({k: v for k, v in rec.items() if k not in SUMMARY_TITLES and (v is None or isinstance(v, (int, float)))})
    return {k: (math.nan if v is None else float(v)) for k, v in out.items()}


def metric_keys(dicts) -> list[str]:
    """The summary keys present in any of ``dicts``: ``SUMMARY_METRICS``' in its order, then the
    reconstruction scores in the order they first appear."""
    present = list(dict.fromkeys(k for d in dicts for k in d))
    return [k for k, _ in SUMMARY_METRICS if k in present] + [k for k in present if k not in SUMMARY_TITLES]


def digits_of(key: str) -> int:
    """Decimals of a summary column: 1 for seconds and MiB, 3 for the reconstruction scores (AbsRel
    is a fraction near 0.1), 2 for the percentages."""
    return 0 if key in ("skipped_steps", "train_3d_labelled", "train_steps") or key.endswith(" per update") else 1 if key in ("train_time_s", "peak_mem_mib") else 2 if key in SUMMARY_TITLES else 3


def aggregate(runs: list[Run]) -> list[dict]:
    """Per variant (file order): ``variant``, ``seeds_ok``, ``seeds_total``, ``failed`` [(seed, error)],
    ``metrics`` {key: (mean, std, n)} and ``per_class`` {class: (mean, std, n)} over its finished runs."""
    rows = []
    for vname in dict.fromkeys(r.variant for r in runs):
        mine = [r for r in runs if r.variant == vname]
        ok = [r.results for r in mine if r.results is not None]
        flat = [flat_metrics(res) for res in ok]
        keys = metric_keys(flat)
        classes = class_order(c for res in ok for c in (res.get("per_class_iou") or {}))
        rows.append({
            "variant": vname,
            "seeds_ok": len(ok),
            "seeds_total": len(mine),
            "pending": sum(r.status == "pending" for r in mine),
            "failed": [(r.seed, r.error) for r in mine if r.status == "failed"],
            "metrics": {k: mean_std(f.get(k) for f in flat) for k in keys},
            "per_class": {c: mean_std((res.get("per_class_iou") or {}).get(c) for res in ok) for c in classes},
            "code_versions": sorted({res.get("code_version") or "unknown" for res in ok}),
        })
    return rows


SUMMARY_METRICS = [  # (results.json key, column title); then the heads' reconstruction scores (``metric_keys``)
    ("miou", "mIoU"),
    ("fscore", "F-score"),
    ("precision", "precision"),
    ("recall", "recall"),
    ("rayiou", "RayIoU"),
    ("train_time_s", "train time (s)"),
    ("train_steps", "updates"),
    ("skipped_steps", "skipped steps"),
    ("train_3d_labelled", "3D-labelled samples"),
    ("peak_mem_mib", "peak mem (MiB)"),
    ("baseline_miou", "baseline mIoU"),
]


SUMMARY_TITLES = dict(SUMMARY_METRICS)


def class_order(names) -> list[str]:
    """Unique class names, in the Occ3D id order when they are all Occ3D classes (results.json sorts keys)."""
    names = list(dict.fromkeys(names))
    return [c for c in OCC3D_CLASSES if c in names] if set(names) <= set(OCC3D_CLASSES) else names
