"""The label-efficiency curves: mIoU and RayIoU against the 3D-label fraction, one line per supervision, from a
sweep's ``results.csv`` whose variants are named ``f<fraction>_<supervision>`` (``conf/sweeps/label_efficiency.yaml``:
``f0.2_3d_only``, ``f0.2_lidar2d``, ...). Each point is the mean over the variant's finished seeds, its error
bar the std; a variant without finished seeds is left out. ``bars`` draws any sweep's variants side by side
(the sweep file's ``plot: true``)."""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path

from h3o.core.io import atomic_write_bytes

VARIANT = re.compile(r"^f(?P<fraction>[0-9.]+)_(?P<kind>.+)$")


LABELS = {"3d_only": "3D labels only", "lidar2d": "+ rendered heads, LiDAR 2D semantics",
          "dense2d": "+ rendered heads, dense 2D semantics", "lidar2d_mix": "+ rendered heads (LiDAR), half of every batch 3D-labelled",
          "lidar2d_b4": "+ rendered heads (LiDAR), batch 4: two 3D-labelled + two more"}
"""Legend text of the sweep's supervision names (others are shown as named)."""


def series(csv_path: str | Path, metric: str) -> dict[str, list[tuple[float, float, float, int]]]:
    """{supervision: [(fraction, mean, std, seeds), ...] sorted by fraction} of ``metric`` (a
    results.csv column stem such as ``miou`` or ``rayiou``)."""
    out: dict[str, list[tuple[float, float, float, int]]] = {}
    for variant, mean, std, seeds in variant_scores(csv_path, metric):
        m = VARIANT.match(variant)
        if m is not None:
            out.setdefault(m["kind"], []).append((float(m["fraction"]), mean, std, seeds))
    return {k: sorted(v) for k, v in out.items()}


def _save_png(fig, out: str | Path) -> None:
    """Write ``fig`` to ``out`` as a PNG, atomically, and close it."""
    import matplotlib.pyplot as plt  # deferred: the callers have selected the Agg backend

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(Path(out), buf.getvalue())


def plot(csv_path: str | Path, out: str | Path, metrics=(("miou", "mIoU (%)"), ("rayiou", "RayIoU (%)"))) -> dict:
    """Write the plot (PNG) of ``metrics`` side by side; returns {metric: series}."""
    import matplotlib  # deferred: only to draw

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after matplotlib.use('Agg')

    data = {m: series(csv_path, m) for m, _ in metrics}
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 3.8), squeeze=False)
    for ax, (m, title) in zip(axes[0], metrics):
        for kind, pts in data[m].items():
            x, y, e = [p[0] for p in pts], [p[1] for p in pts], [p[2] for p in pts]
            ax.errorbar(x, y, yerr=e, marker="o", capsize=3, label=LABELS.get(kind, kind))
        ax.set_xscale("symlog", linthresh=0.05)
        ax.set_xticks([0, 0.05, 0.2, 1.0], ["0", "0.05", "0.2", "1"])
        ax.set_xlabel("share of training scenes with 3D labels")
        ax.set_ylabel(title)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    _save_png(fig, out)
    return data


def variant_scores(csv_path: str | Path, metric: str) -> list[tuple[str, float, float, int]]:
    """[(variant, mean, std, seeds), ...] of ``metric`` in the file's order, variants without a finished seed left out."""
    out = []
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            mean = row.get(f"{metric}_mean", "")
            if not mean or int(row.get("seeds_ok") or 0) == 0:
                continue
            std = float(row.get(f"{metric}_std") or "nan")
            out.append((row["variant"], float(mean), 0.0 if math.isnan(std) else std, int(row["seeds_ok"])))
    return out


def bars(csv_path: str | Path, out: str | Path, title: str = "",
         metrics=(("miou", "mIoU (%)"), ("rayiou", "RayIoU (%)"))) -> Path:
    """Write a PNG of horizontal bars, one per variant of a sweep's ``results.csv`` (mean, error bar the std
    over its finished seeds, the seed count beside it), ``metrics`` side by side; returns ``out``."""
    import matplotlib  # deferred: only to draw

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: after matplotlib.use('Agg')

    data = {m: variant_scores(csv_path, m) for m, _ in metrics}
    n = max((len(v) for v in data.values()), default=0)
    if n == 0:
        raise ValueError(f"{csv_path}: no variant has a finished seed to plot")
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 0.9 + 0.32 * n), squeeze=False)
    for ax, (m, label) in zip(axes[0], metrics):
        rows = data[m][::-1]  # the file's first variant on top
        y = list(range(len(rows)))
        ax.barh(y, [r[1] for r in rows], xerr=[r[2] for r in rows], capsize=3, color="tab:blue", alpha=0.8)
        ax.set_yticks(y, [f"{r[0]} ({r[3]})" for r in rows], fontsize=8)
        ax.set_xlabel(label)
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(f"{title}: mean ± std over the finished seeds (their count in brackets)", fontsize=9)
    fig.tight_layout()
    _save_png(fig, out)
    return Path(out)
