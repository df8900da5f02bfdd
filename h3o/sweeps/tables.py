"""A sweep's tables: ``results.md`` (mean ± std per variant, per-class IoU), ``results.csv`` and ``runs.csv``
(one row per run), written atomically."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from h3o.core.io import atomic_write_text
from h3o.sweeps.plan import Run, Sweep
from h3o.sweeps.stats import SUMMARY_TITLES, aggregate, class_order, digits_of, flat_metrics, metric_keys
from h3o.train.folder import code_version


def fmt_mean_std(ms: tuple[float, float, int], digits: int = 2) -> str:
    m, s, n = ms
    if n == 0:
        return "-"
    return f"{m:.{digits}f}" if n == 1 else f"{m:.{digits}f} ± {s:.{digits}f}"


def markdown_table(sweep: Sweep, rows: list[dict]) -> str:
    """results.md: the summary table, the per-class IoU table (classes x variants) and the failures."""
    lines = [f"# Sweep `{sweep.name}`", ""]
    if sweep.description:
        lines += [sweep.description.strip(), ""]
    lines += [f"Seeds {sweep.seeds}; mean ± sample std over the seeds that finished (percent unless noted).", "",
              "Base config(s): " + ", ".join(f"`{b}`" for b in sweep.base) + "; common overrides: "
              + (" ".join(f"`{o}`" for o in sweep.overrides) or "none") + ".", ""]
    cols = [(k, SUMMARY_TITLES.get(k, k)) for k in metric_keys(r["metrics"] for r in rows)]
    lines.append("| variant | seeds ok | " + " | ".join(t for _, t in cols) + " |")
    lines.append("|---|---|" + "---|" * len(cols))
    for r in rows:
        cells = [fmt_mean_std(r["metrics"].get(k, (math.nan, math.nan, 0)), digits_of(k)) for k, _ in cols]
        pending = f" ({r['pending']} pending)" if r.get("pending") else ""
        lines.append(f"| {r['variant']} | {r['seeds_ok']}/{r['seeds_total']}{pending} | " + " | ".join(cells) + " |")
    classes = class_order(c for r in rows for c in r["per_class"])
    if classes:
        lines += ["", "Per-class IoU:", "", "| class | " + " | ".join(r["variant"] for r in rows) + " |",
                  "|---|" + "---|" * len(rows)]
        for c in classes:
            lines.append(f"| {c} | " + " | ".join(fmt_mean_std(r["per_class"].get(c, (math.nan, math.nan, 0))) for r in rows) + " |")
    versions = sorted({v for r in rows for v in r.get("code_versions", ())})
    if versions:
        now = code_version()
        lines += ["", "Code versions of the finished runs (`h3o.train.folder.code_version`): "
                  + ", ".join(f"`{v}`" + (" (now)" if v == now else "") for v in versions)
                  + ("" if versions == [now] else f"; the code now is `{now}`") + "."]
    failures = [(r["variant"], s, e) for r in rows for s, e in r["failed"]]
    if failures:
        lines += ["", "Failed runs:", ""] + [f"- {v} seed {s}: {e.replace('|', '/')}" for v, s, e in failures]
    return "\n".join(lines) + "\n"


def _num(x: float) -> str:
    return "" if x is None or not math.isfinite(x) else f"{x:.6g}"


def csv_table(rows: list[dict]) -> str:
    """results.csv: one row per variant; ``<metric>_mean``, ``<metric>_std`` and ``iou_<class>_mean/std``."""
    keys = metric_keys(r["metrics"] for r in rows)
    classes = class_order(c for r in rows for c in r["per_class"])
    head = ["variant", "seeds_ok", "seeds_total"]
    head += [f"{k}_{s}" for k in keys for s in ("mean", "std")]
    head += [f"iou_{c}_{s}" for c in classes for s in ("mean", "std")]
    head += ["failed"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    nan = (math.nan, math.nan, 0)
    for r in rows:
        row = [r["variant"], r["seeds_ok"], r["seeds_total"]]
        row += [_num(r["metrics"].get(k, nan)[i]) for k in keys for i in (0, 1)]
        row += [_num(r["per_class"].get(c, nan)[i]) for c in classes for i in (0, 1)]
        row += ["; ".join(f"seed {s}: {e}" for s, e in r["failed"])]
        w.writerow(row)
    return buf.getvalue()


def runs_csv(runs: list[Run]) -> str:
    """runs.csv: one row per run (variant, seed, status, error, summary metrics, run folder)."""
    flats = [flat_metrics(r.results) if r.results else {} for r in runs]
    keys = list(SUMMARY_TITLES) + [k for k in metric_keys(flats) if k not in SUMMARY_TITLES]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["variant", "seed", "status", "error", *keys, "code_version", "run_dir"])
    for r, flat in zip(runs, flats):
        code = (r.results or {}).get("code_version", "")
        w.writerow([r.variant, r.seed, r.status, r.error, *[_num(flat.get(k, math.nan)) for k in keys], code, str(r.run_dir)])
    return buf.getvalue()


def write_tables(sweep: Sweep, runs: list[Run], out_dir: str | Path) -> None:
    """Write results.md, results.csv and runs.csv under ``out_dir``, each atomically."""
    out = Path(out_dir)
    rows = aggregate(runs)
    atomic_write_text(out / "results.md", markdown_table(sweep, rows))
    atomic_write_text(out / "results.csv", csv_table(rows))
    atomic_write_text(out / "runs.csv", runs_csv(runs))


# ---------------------------------------------------------------------------------------------- CLI
