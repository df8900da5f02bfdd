"""The bench result as a markdown report and a scaling plot."""

from __future__ import annotations

import io
from pathlib import Path

from h3o.core.io import atomic_write_bytes

# The paper's efficiency figures (A100, fp32, 6 x 352x704, 200x200x16).
PAPER = {"macs": 0.77e12, "latency_s": 0.12, "peak_mem_bytes": 4.9e9}


def bf16_summary(rows: dict) -> dict:
    """The bf16 summary keys from the inference results of one run (``rows``: amp -> result):
    ``bf16_agreement_vs_fp32`` and ``bf16_peak_mem_bytes`` when bf16 was measured, and
    ``bf16_speedup_vs_fp32`` (fp32 latency / bf16 latency) when both were; None where not measured."""
    bf, fp = rows.get("bf16"), rows.get("none")
    return {"bf16_agreement_vs_fp32": bf["agreement_vs_fp32"] if bf else None,
            "bf16_peak_mem_bytes": bf["peak_mem_bytes"] if bf else None,
            "bf16_speedup_vs_fp32": fp["latency_s"] / bf["latency_s"] if bf and fp else None}


def _g(x, unit=1e9, fmt="{:.1f}"):
    return "n/a" if x is None else fmt.format(x / unit)


def markdown(res: dict) -> str:
    share = res["stage_share"]
    tr = res.get("train") or {}
    lines = [
        f"# H3O efficiency: {res['name']}",
        "",
        f"Device: {res['device']}. Batch 1, inference only, {res['n_cams']} x {res['image_size'][0]}x{res['image_size'][1]} "
        f"images, {'x'.join(map(str, res['grid_shape']))} grid, amp={res['amp']}, compile={res['compile']}, "
        f"batch norms {'folded into the convolutions' if res.get('fold_bn') else 'unfolded'}, "
        f"median of {res['repeats']} runs after warm-up.",
        "",
        "| Backbone | MACs conv+matmul (T) | MACs sampling (G) | Params (M) | Latency (s) | Peak memory (GB) |",
        "|---|---|---|---|---|---|",
        f"| {res['backbone']} | {res['macs_conv'] / 1e12:.3f} | {res['macs_sampling'] / 1e9:.2f} | "
        f"{res['params'] / 1e6:.2f} | {res['latency_s']:.3f} | {res['peak_mem_bytes'] / 1e9:.2f} |",
        f"| paper (A100, fp32) | {PAPER['macs'] / 1e12:.2f} | | | {PAPER['latency_s']:.2f} | {PAPER['peak_mem_bytes'] / 1e9:.1f} |",
        "",
        f"Peak memory method: {res['peak_mem_method']}.",
        "",
        "| Stage | Time (s) | Share |",
        "|---|---|---|",
        *[f"| {k} | {res['stage_s'][k]:.3f} | {100 * share[k]:.1f}% |" for k in share],
        f"| other (intrinsics scaling, glue) | {max(0.0, res['latency_s'] - sum(res['stage_s'].values())):.3f} | "
        f"{100 * max(0.0, 1 - sum(share.values())):.1f}% |",
        "",
        f"Machine dense matmul ({res['matmul_size']}^3 {res.get('matmul_dtype', 'float32')}, the run's dtype): "
        f"{res['peak_matmul_macs_per_s'] / 1e9:.1f} GMAC/s; "
        f"model achieved {res['achieved_macs_per_s'] / 1e9:.1f} GMAC/s (macs_conv / latency) = "
        f"{100 * res['achieved_fraction_of_matmul']:.0f}% of it.",
        "",
    ]
    if res.get("bf16") not in (None, "measured", "not requested"):
        lines += [f"bf16: {res['bf16']} (emulated, not measured).", ""]
    if res.get("side_by_side"):
        lines += [side_by_side_markdown(res["side_by_side"]), ""]
    if tr:
        lab = tr.get("labels", {})  # {<label key>_fraction: share of pixels} of each head's labels
        heads = tr.get("heads") or [k.removesuffix("_fraction") for k in lab]  # results written before "heads"
        k = tr.get("rays_per_sample", 0)
        drawn = "every labelled pixel" if not k else f"{k} rays per sample"
        lines += [
            f"Training step on {tr.get('batch_from', 'a synthetic batch of 1')}:",
            "",
            f"| Training step (batch {tr.get('batch_size', 1)}, losses + backward) | Time (s) | Peak memory increase (GB) |",
            "|---|---|---|",
            f"| 3D loss only | {tr['train_step_s_3d']:.2f} | {_g(tr.get('train_peak_mem_bytes_3d'), fmt='{:.2f}')} |",
        ]
        if tr.get("train_step_ratio_aux_vs_3d") is not None:
            lines += [
                f"| + {', '.join(heads)}, {drawn} ({tr['num_rays']} rays"
                + (f", {tr['neighbour_rays']} of them from neighbouring poses" if tr.get("neighbour_rays") else "") + ") | "
                f"{tr['train_step_s_aux']:.2f} | {_g(tr.get('train_peak_mem_bytes_aux'), fmt='{:.2f}')} |",
                "",
                f"Ratio aux / 3D-only: **{tr['train_step_ratio_aux_vs_3d']:.2f}x**. Labels at "
                f"{tr['label_size'][0]}x{tr['label_size'][1]} per camera, labelled pixels: "
                + ", ".join(f"{k.removesuffix('_fraction')} {100 * v:.1f}%" for k, v in lab.items()) + ".",
            ]
        if tr.get("train_macs_conv"):
            lines += ["", f"The network's convolutions and matrix products in that step (forward and backward, renderer "
                      f"and losses not counted): {tr['train_macs_conv'] / 1e9:.1f} GMAC, {tr['train_step_floor_s']:.2f} s at "
                      f"this run's matmul rate; the 3D-only step runs at **{100 * tr['train_3d_fraction_of_matmul']:.0f}%** of it."]
        base = res.get("train_baseline")
        if base:
            speed = res.get("train_speedup", {})
            lines += ["", f"Against the baseline `{' '.join(base['overrides'])}` (same run, same batch, the two models' steps interleaved):", "",
                      "| Training step | Baseline (s) | Configured (s) | Speed-up (median over the step pairs) |", "|---|---|---|---|"]
            for m, name in (("3d", "3D loss only"), ("aux", "with the rendered heads")):
                if m in speed:
                    lines.append(f"| {name} | {base[f'train_step_s_{m}']:.2f} | {tr[f'train_step_s_{m}']:.2f} | **{speed[m]:.2f}x** |")
        lines.append("")
    if res.get("scaling"):
        lines += ["| Grid | Input | MACs conv (G) | Latency (s) | Peak memory (GB) |", "|---|---|---|---|---|"]
        for s in res["scaling"]:
            lines.append(f"| {'x'.join(map(str, s['grid_shape']))} | {s['n_cams']} x {s['image_size'][0]}x{s['image_size'][1]} | "
                         f"{s['macs_conv'] / 1e9:.1f} | {s['latency_s']:.3f} | {s['peak_mem_bytes'] / 1e9:.2f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def side_by_side_markdown(rows: list[dict]) -> str:
    """The fp32 / bf16 / ONNX Runtime table (same model, same input)."""
    lines = ["| Runtime (same input) | Latency (s) | Peak memory (GB) | Argmax agreement with fp32 | Max abs logit diff |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['runtime']} | {r['latency_s']:.3f} | {r['peak_mem_bytes'] / 1e9:.2f} | "
                     f"{100 * r['agreement_vs_fp32']:.3f}% | {r['max_abs_logit_diff_vs_fp32']:.3g} |")
    return "\n".join(lines)


def plot_scaling(res: dict, path: str | Path) -> None:
    """Latency and peak memory against grid size and input size (two panels), written atomically."""
    # deferred: matplotlib (heavy) is needed only for --plot; Agg, as no display is assumed
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # deferred: as matplotlib, after choosing the backend

    rows = res.get("scaling") or []
    base_img, base_grid = tuple(res["image_size"]), tuple(res["grid_shape"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    panels = [
        ("grid voxels (M)", [r for r in rows if tuple(r["image_size"]) == base_img],
         lambda r: r["grid_shape"][0] * r["grid_shape"][1] * r["grid_shape"][2] / 1e6),
        ("input pixels per camera (M)", [r for r in rows if tuple(r["grid_shape"]) == base_grid],
         lambda r: r["image_size"][0] * r["image_size"][1] / 1e6),
    ]
    for ax, (xlabel, pts, xf) in zip(axes, panels):
        pts = sorted(pts, key=xf)
        x = [xf(r) for r in pts]
        ax.plot(x, [r["latency_s"] for r in pts], "o-", color="tab:blue")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("latency (s)", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(x, [r["peak_mem_bytes"] / 1e9 for r in pts], "s--", color="tab:red")
        ax2.set_ylabel("peak memory (GB)", color="tab:red")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{res['name']}: {res['device']}", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _gb(x) -> str:
    return "n/a" if x is None else f"{x / 1e9:.2f}"


PAPER_STAGES = {"backbone": "backbone", "lifter": "lifter", "occ_head": "occupancy head", "renderer": "renderer + heads' losses",
                "backward": "backward", "other": "other (3D loss, glue)"}


def paper_markdown(res: dict, title: bool = True) -> str:
    """The ``--paper`` result (``h3o.bench.paper.run_paper``) as markdown: the step with and without the rendered
    heads (and, for a subset of the rays, the step extrapolated to all of them), time and peak memory per stage,
    the loader's cost per sample and the workers one device needs."""
    tr, ld = res["train"], res["loader"]
    h, w = tr["label_size"]
    k = tr["neighbours"]
    lines = [f"# H3O paper setting, measured: {res['name']}", ""] if title else []
    lines += [
        f"Device: {res['device']}. {res['backbone']}, {res['n_cams']} x {res['image_size'][0]}x{res['image_size'][1]} input, "
        f"{'x'.join(map(str, res['grid_shape']))} grid, amp={res['amp']}, batch 1, median of {res['repeats']} step(s) after a "
        f"warm-up. 2D labels {h}x{w} per camera for the sample's pose and {k} neighbouring poses "
        f"({tr['label_pixels'] / 1e6:.1f} M label pixels): depth and semantics on {100 * tr['lidar_fraction']:.2f} % of the "
        f"pixels (LiDAR-projected), normals {'dense' if tr['normals'] == 'dense' else 'on the same LiDAR pixels'}; "
        f"{tr['full_rays']} of the pixels are supervised (one ray each). Rendered: {res['rays_from']}, in chunks of "
        f"{tr['ray_chunk']} rays with activation checkpointing.",
        "",
        "The label geometry depends on the batch only: it is timed once and cached for the timed steps; "
        + ("the config recomputes it every step (`model.renderer.geometry_cache: 0`), so the full step adds it."
           if tr["geometry_cache"] == 0 else f"the config caches it too (`model.renderer.geometry_cache: {tr['geometry_cache']}`)."),
        "",
        "| Training step (losses + backward) | Rays | Time (s) | Peak memory (GB) |",
        "|---|---|---|---|",
        f"| 3D loss only | 0 | {tr['step_s_3d']:.2f} | {_gb(tr['peak_mem_bytes_3d'])} |",
        f"| + {', '.join(tr['heads'])}, measured | {tr['num_rays']} ({tr['neighbour_rays']} from neighbouring poses) | "
        f"{tr['step_s']:.2f} | {_gb(tr['peak_mem_bytes'])} |",
    ]
    if tr.get("extrapolated"):
        lines.append(f"| + {', '.join(tr['heads'])}, every supervised pixel, **extrapolated** | {tr['full_rays']} | "
                     f"{tr['step_s_extrapolated']:.2f} | not extrapolated |")
    walked = f", {tr['geometry_cameras']} cameras at a time" if tr.get("geometry_cameras") else ""
    lines += [f"| label geometry of every label pixel (LiDAR surface, beyond-grid mask), once{walked} | | {tr['geometry_s']:.2f} | "
              f"{_gb(tr.get('geometry_peak_mem_bytes'))} |",
              f"| **the step at every supervised pixel, its label geometry included**"
              f"{' (extrapolated)' if tr.get('extrapolated') else ''} | {tr['full_rays']} | **{tr['step_s_full']:.2f}** | |"]
    if tr.get("extrapolated"):
        lines += ["", f"Extrapolated: the measured step plus {1e6 * tr['renderer_s_per_ray']:.2f} µs for each ray more, the cost "
                  f"per ray of the steps at {tr['num_rays']} and at {tr['num_rays_small']} rays ({tr['step_s']:.2f} s against "
                  f"{tr['step_s_small']:.2f} s: their difference over their rays' difference). The rest of the step does not grow with "
                  "the rays."]
    peaks = tr.get("stage_peak_mem_bytes") or {}
    lines += ["", "| Stage (the step with the heads, measured) | Time (s) | Peak memory over the step's start (GB) |", "|---|---|---|"]
    for key, name in PAPER_STAGES.items():
        t = tr["stage_s"].get(key)
        if key == "other":
            t = max(0.0, tr["step_s"] - sum(tr["stage_s"].values()))
        lines.append(f"| {name} | {'n/a' if t is None else f'{t:.2f}'} | {_gb(peaks.get(key))} |")
    lines += ["", f"Peak memory method: {tr['peak_mem_method']}.", ""]
    b = ld["bytes_per_sample"]
    lines += [
        f"Loader, per sample, as one DataLoader worker (one torch thread) reads the prepared format: six "
        f"{ld['image_size'][1]}x{ld['image_size'][0]} JPEGs ({ld['images_from']}; {b['jpeg'] / 1e6:.2f} MB), labels2d.npz "
        f"({b['labels2d'] / 1e6:.1f} MB), neighbours.npz ({b['neighbours'] / 1e6:.1f} MB), labels.npz; median of {ld['reads']} "
        "reads, files in the page cache.",
        "",
        "| Loader, per sample | Time (s) |",
        "|---|---|",
        f"| decode the 6 JPEGs | {ld['decode_s']:.3f} |",
        f"| read the label files (.npz) | {ld['labels_s']:.3f} |",
        f"| transform (resize to {res['image_size'][0]}x{res['image_size'][1]}, augmentations) | {ld['transform_s']:.3f} |",
        f"| to tensors (to_contract) | {ld['contract_s']:.3f} |",
        f"| the rest of PreparedDataset[i] (neighbour views' movable-class pixels dropped) | {ld.get('other_s', 0.0):.3f} |",
        f"| total (PreparedDataset[i]) | {ld['total_s']:.3f} |",
        "",
        f"A worker's peak memory over one read: {_gb(ld.get('peak_mem_bytes'))} GB ({ld.get('peak_mem_method', 'not measured')}).",
        "",
        f"Loader workers one device needs: ceil({ld['total_s']:.3f} s x batch {res['batch_size']} / "
        f"{res['workers_step_s']:.2f} s, the full step{' (extrapolated)' if tr.get('extrapolated') else ''}) = **{res['workers_needed']}**.",
    ]
    return "\n".join(lines) + "\n"


PAPER_COMMAND = "python -m h3o.bench --paper --conf conf/occ3d_nuscenes.yaml --publish"
PAPER_RECORDS = "docs/results/bench/paper"
"""Where ``--publish`` keeps the ``--paper`` records, one per device kind (``cpu.json``, ``cuda.json``)."""


def paper_block(records: list[tuple[str, dict]], source: str) -> str:
    """The docs' block of the ``--paper`` records [(file stem, record)] in stem order; ``source`` names their folder."""
    if not records:
        return f"No record in `{PAPER_RECORDS}/` yet: `{PAPER_COMMAND}` writes one and this block."
    parts = [f"Generated by `{PAPER_COMMAND}` from [{source}]({source}), one record per device kind."]
    for stem, r in sorted(records, key=lambda x: x[0]):
        parts += ["", f"**{stem}** (`{r.get('command', PAPER_COMMAND)}`):", "", paper_markdown(r, title=False).rstrip("\n")]
    return "\n".join(parts)
