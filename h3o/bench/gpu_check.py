"""``python -m h3o.bench.gpu_check`` (``make gpu-check``): the paper-setting numbers on one GPU, one table.

Runs, on ``--device`` (default cuda) at the configured setting (default conf/occ3d_nuscenes.yaml:
ResNet101, 6 x 352x704, 200x200x16):

1. the bench's batch-1 inference in fp32 and in bf16 autocast: median latency and peak memory, beside
   the paper's 0.12 s and 4.9 GB on an A100;
2. ``--steps`` (30) AdamW training steps with all auxiliary heads on every labelled pixel
   (``renderer.rays_per_sample=0``), in fp32 and in bf16 autocast: median time per step (first step
   excluded) and peak memory.

Each measurement runs in a fresh worker process (``--no-isolate``: in this one). Sized to finish in
minutes on a recent GPU; ``--quick`` and a tiny config run it on a CPU in seconds (the test does). ``--json OUT`` writes every number.
"""

from __future__ import annotations

import sys
import time

from h3o.bench.markdown import PAPER
from h3o.bench.measure import device_info, run_job, spec_for
from h3o.bench.options import check_measurement_args, measurement_parser
from h3o.bench.run import input_size
from h3o.config.cli import parse_config_args
from h3o.config.schema import to_object
from h3o.core.io import atomic_write_json

AMPS = {"none": "fp32", "bf16": "bf16 autocast"}


def gpu_check(cfg, device: str = "cuda", steps: int = 30, repeats: int = 5, quick: bool = False,
              isolate: bool = True, label_size=None, log=print) -> dict:
    """Inference (fp32, bf16) and ``steps`` training steps (fp32, bf16) of ``cfg``; returns the rows."""
    t0 = time.perf_counter()
    image_size = input_size(cfg)
    label_size = tuple(label_size) if label_size else (image_size[0] // 4, image_size[1] // 4)
    rows = []
    for amp, name in AMPS.items():
        log(f"[gpu-check] inference, {name}")
        r = run_job("inference", spec_for(cfg.model, n_cams=6, image_size=list(image_size), device=device, amp=amp,
                                          repeats=1 if quick else repeats, warmup=1), isolate)
        rows.append({"what": f"inference, batch 1, {name}", "amp": amp, "time_s": r["latency_s"],
                     "peak_mem_bytes": r["peak_mem_bytes"], "paper_time_s": PAPER["latency_s"],
                     "paper_peak_mem_bytes": PAPER["peak_mem_bytes"], "stage_s": r["stage_s"],
                     "agreement_vs_fp32": r["agreement_vs_fp32"],
                     "max_abs_logit_diff_vs_fp32": r["max_abs_logit_diff_vs_fp32"]})
    spec = dict(n_cams=6, image_size=list(image_size), label_size=list(label_size), lidar_fraction=0.07,
                device=device, steps=steps)
    for amp, name in AMPS.items():
        log(f"[gpu-check] {steps} training steps, all heads on every labelled pixel, {name}")
        r = run_job("train_steps", spec_for(cfg.model, **spec, amp=amp), isolate)
        rows.append({"what": f"training step, batch 1, all heads, every labelled pixel, {name}", "amp": amp,
                     "time_s": r["train_step_s"], "peak_mem_bytes": r["train_peak_mem_bytes"],
                     "paper_time_s": None, "paper_peak_mem_bytes": None, "steps": r["train_steps"],
                     "loss_first": r["train_loss_first"], "loss_last": r["train_loss_last"]})
    return {"name": cfg.name, "device": device_info(device), "image_size": list(image_size),
            "label_size": list(label_size), "grid_shape": list(cfg.model.grid.shape),
            "backbone": cfg.model.backbone.name, "rows": rows, "wall_s": time.perf_counter() - t0}


def table(res: dict) -> str:
    """The result as one markdown table."""
    lines = [
        f"# H3O GPU check: {res['name']} on {res['device']}",
        "",
        f"{res['backbone']}, 6 x {res['image_size'][0]}x{res['image_size'][1]} images, "
        f"{'x'.join(map(str, res['grid_shape']))} grid, labels {res['label_size'][0]}x{res['label_size'][1]} "
        f"per camera; {res['wall_s']:.0f} s in all.",
        "",
        "| Measurement | Time (s) | Peak memory (GB) | Paper (A100, fp32) |",
        "|---|---|---|---|",
    ]
    for r in res["rows"]:
        paper = "" if r["paper_time_s"] is None else f"{r['paper_time_s']:.2f} s, {r['paper_peak_mem_bytes'] / 1e9:.1f} GB"
        what = r["what"] + (f" (median of {r['steps'] - 1} steps after the first)" if "steps" in r else "")
        lines.append(f"| {what} | {r['time_s']:.3f} | {r['peak_mem_bytes'] / 1e9:.2f} | {paper} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = measurement_parser("python -m h3o.bench.gpu_check", __doc__, "cuda", "cuda[:i] (or cpu, for a smoke run)", 5,
                           "timed inference runs after one warm-up", "1 timed inference run (smoke runs)", "measure in this process")
    p.add_argument("--steps", type=int, default=30, help="training steps per precision (>= 2)")
    argv = list(sys.argv[1:] if argv is None else argv)
    if not any(a == "--conf" or a.startswith("--conf=") for a in argv):
        argv = ["--conf", "conf/occ3d_nuscenes.yaml", *argv]
    args, dcfg = parse_config_args(p, argv)
    check_measurement_args(p, args, " (use --device cpu for a smoke run)")
    if args.steps < 2:
        p.error("--steps must be >= 2 (the first step is a warm-up)")
    cfg = to_object(dcfg)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    res = gpu_check(cfg, args.device, args.steps, args.repeats, args.quick, not args.no_isolate, args.label_size, log)
    res["command"] = "python -m h3o.bench.gpu_check " + " ".join(argv)
    print(table(res))
    if args.json:
        atomic_write_json(args.json, res)
    return res


if __name__ == "__main__":
    main()
